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


class DetectionStatistics:
    """``detection_statistics`` folded batch by batch as the run goes (a ``BoundedTrace``'s
    fold): ``armed_at_s()`` and ``alarm_time_s()`` are asked at each batch, which is folded
    after its rows were put, so the estimator has armed (or alarmed) by then if it did at or
    before the batch's last row."""

    def __init__(self, layout, threshold_rad_s, fault_s: float | None, armed_at_s, alarm_time_s):
        self._t = layout.index["t_s"]
        self._e = [layout.index["Edet2_rad_s"], layout.index["Edet3_rad_s"]]
        # delta_j, (2,), or a callable giving the delta in force (the estimator's delta_now:
        # threshold_rad_s on a baselined path, plain_threshold_rad_s on one without a
        # baseline), asked at each batch; the window ends at the first alarm, before any
        # remedy could swap the path and so change it.
        fixed = None if callable(threshold_rad_s) else np.asarray(threshold_rad_s, float)
        self._delta_of = threshold_rad_s if fixed is None else (lambda: fixed)
        self._delta = np.asarray(self._delta_of(), float)
        self.fault_s = fault_s
        self._armed_at, self._alarm_at = armed_at_s, alarm_time_s
        self._peak = None
        self._running = 0.0
        self._until = None
        self._passage = {k: None for k in RATIO_LEVELS}

    def add_rows(self, rows: np.ndarray) -> None:
        armed_at = self._armed_at()
        if armed_at is None or len(rows) == 0:
            return
        if self._until is None:             # the window's first rows: the delta it is judged by
            self._delta = np.asarray(self._delta_of(), float)
        t = rows[:, self._t]
        window = t >= armed_at
        alarm = self._alarm_at()
        if alarm is not None:
            window &= t <= alarm
        if not window.any():
            return
        stat = np.abs(rows[:, self._e])
        self._until = float(t[window][-1])
        fault = self.fault_s
        pre = window & (t < fault) if fault is not None else window
        if pre.any():
            peak = stat[pre].max(axis=0)
            self._peak = peak if self._peak is None else np.maximum(self._peak, peak)
        if fault is not None:
            post = window & (t >= fault)
            if post.any():
                running = np.maximum.accumulate(np.maximum((stat[post] / self._delta).max(axis=1), self._running))
                t_post = t[post]
                for k, v in self._passage.items():
                    if v is None:
                        i = int(np.searchsorted(running, k))    # running is non-decreasing
                        if i < len(running):
                            self._passage[k] = float(t_post[i] - fault)
                self._running = float(running[-1])

    def result(self) -> dict:
        out = {"armed_at_s": self._armed_at(), "peak_detection_statistic_rad_s": None,
               "peak_detection_ratio_pre_fault": None, "unperturbed_until_s": self._until}
        if self._peak is not None:
            out["peak_detection_statistic_rad_s"] = self._peak.tolist()
            out["peak_detection_ratio_pre_fault"] = float((self._peak / self._delta).max())
        if self.fault_s is not None:
            out["first_passage_after_fault_s"] = {level_key(k): v for k, v in self._passage.items()}
        return out


def detection_statistics(rows: np.ndarray, layout, threshold_rad_s, armed_at_s: float | None,
                         fault_s: float | None, alarm_time_s: float | None) -> dict:
    """The run's detection statistic over its unperturbed window (module docstring), from
    all its rows at once.

    ``rows``: the run's records, shape (cycles, columns) of ``layout``; ``threshold_rad_s``:
    delta_j, shape (2,) (the one the statistic was held against); ``armed_at_s``: when the estimator armed (None: never);
    ``fault_s``: the first fault's time (None: a healthy robot); ``alarm_time_s``: the
    first alarm (None: none). Returns ``armed_at_s``, ``peak_detection_statistic_rad_s``
    (max |Edet_j| per joint over the window's pre-fault rows; shape (2,); None when never
    armed), ``peak_detection_ratio_pre_fault`` (max over j of that / delta_j),
    ``unperturbed_until_s`` (the window's last sample) and, with a fault,
    ``first_passage_after_fault_s`` (level name -> s after the fault, or None).
    """
    fold = DetectionStatistics(layout, threshold_rad_s, fault_s, lambda: armed_at_s, lambda: alarm_time_s)
    fold.add_rows(rows)
    return fold.result()
