"""The detection statistic of a run, kept so that another threshold can be judged without
re-running it (the threshold sweep of ``rtcore campaign``).

The statistic is the estimator's ``Edet`` (E less its healthy per-row mean, low-passed;
compared with delta_j, Sec. IV). Until the first alarm the run does not depend on delta:
the alarm is what makes the supervisor act. So over the *unperturbed window*, the armed
rows up to and including the first alarm's sample (the whole armed run when none came),
the statistic is what it would have been under any threshold, and:

- a threshold ``k * delta`` alarms before the fault iff the peak of max_j |Edet_j| / delta_j
  over the window's pre-fault rows reaches ``k`` (``peak_detection_ratio_pre_fault``);
- it detects the fault ``first_passage_after_fault_s[xK]`` after it: the first post-fault
  sample of the window whose ratio reaches ``k``.

A ratio never reached inside a window that ended with an alarm is undetermined (the run
after the alarm is another run); one never reached in a run without alarm is never reached.
With ``estimator.debounce_cycles`` > 1 an alarm needs that many samples over the threshold
in a row, which the peak alone does not say: the sweep is then an upper bound on alarms.
"""

from __future__ import annotations

import numpy as np

# Thresholds of the sweep, as multiples of the run's delta: 0.25 ... 4 in steps of 2^(1/4).
RATIO_LEVELS = tuple(float(f"{x:.4g}") for x in np.geomspace(0.25, 4.0, 17))


def level_key(level: float) -> str:
    """The name of a level in ``first_passage_after_fault_s`` (``x0.25``, ``x1``)."""
    return f"x{level:g}"


def detection_statistics(rows: np.ndarray, layout, threshold_rad_s, armed_at_s: float | None,
                         fault_s: float | None, alarm_time_s: float | None) -> dict:
    """The run's detection statistic over its unperturbed window (module docstring).

    ``rows``: the run's records, shape (cycles, columns) of ``layout``; ``threshold_rad_s``:
    delta_j, shape (2,); ``armed_at_s``: when the estimator armed (None: never);
    ``fault_s``: the first fault's time (None: a healthy robot); ``alarm_time_s``: the
    first alarm (None: none). Returns ``armed_at_s``, ``peak_detection_statistic_rad_s``
    (max |Edet_j| per joint over the window's pre-fault rows; shape (2,); None when never
    armed), ``peak_detection_ratio_pre_fault`` (max over j of that / delta_j),
    ``unperturbed_until_s`` (the window's last sample) and, with a fault,
    ``first_passage_after_fault_s`` (level name -> s after the fault, or None).
    """
    out = {"armed_at_s": armed_at_s, "peak_detection_statistic_rad_s": None,
           "peak_detection_ratio_pre_fault": None, "unperturbed_until_s": None}
    if fault_s is not None:
        out["first_passage_after_fault_s"] = {level_key(k): None for k in RATIO_LEVELS}
    if armed_at_s is None or len(rows) == 0:
        return out
    t = layout.col(rows, "t_s")
    stat = np.abs(layout.pair(rows, "Edet", "rad_s"))
    window = t >= armed_at_s
    if alarm_time_s is not None:
        window &= t <= alarm_time_s
    if not window.any():
        return out
    out["unperturbed_until_s"] = float(t[window][-1])
    pre = window & (t < fault_s) if fault_s is not None else window
    if pre.any():
        peak = stat[pre].max(axis=0)
        out["peak_detection_statistic_rad_s"] = peak.tolist()
        out["peak_detection_ratio_pre_fault"] = float((peak / np.asarray(threshold_rad_s)).max())
    if fault_s is not None:
        post = window & (t >= fault_s)
        if post.any():
            ratio = (stat[post] / np.asarray(threshold_rad_s)).max(axis=1)
            running = np.maximum.accumulate(ratio)
            t_post = t[post]
            for k in RATIO_LEVELS:
                i = int(np.searchsorted(running, k))        # running is non-decreasing
                if i < len(running):
                    out["first_passage_after_fault_s"][level_key(k)] = float(t_post[i] - fault_s)
    return out
