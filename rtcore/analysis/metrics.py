"""Figures of a run, computed from its per-cycle records (so a log gives the same numbers)."""

from __future__ import annotations

import numpy as np

from rtcore.records import RecordLayout


def tracking_error(rows: np.ndarray, layout: RecordLayout) -> np.ndarray:
    """e = q_r - q per cycle, shape (N, 2): the true angle where known (simulation), else the encoder's."""
    q = layout.pair(rows, "q", "true_rad")
    if np.isnan(q).all():
        q = layout.pair(rows, "q", "meas_rad")
    return layout.pair(rows, "q", "ref_rad") - q


def summary(rows: np.ndarray, layout: RecordLayout, tolerance_rad) -> dict:
    """The per-run figures of ``rtcore sim --json`` (errors in rad, torques in N*m)."""
    e = tracking_error(rows, layout)
    tau = layout.pair(rows, "tau", "nm")
    clamp = layout.col(rows, "clamp_mask").astype(int)
    tol = np.asarray(tolerance_rad, float)
    abs_e = np.abs(e)
    return {
        "max_abs_error_rad": abs_e.max(axis=0).tolist(),
        "rms_error_rad": np.sqrt((e ** 2).mean(axis=0)).tolist(),
        "within_tolerance": bool((abs_e <= tol).all()),
        "cycles_outside_tolerance": int((abs_e > tol).any(axis=1).sum()),
        "max_abs_torque_nm": np.abs(tau).max(axis=0).tolist(),
        "clamped_cycles": int((clamp != 0).sum()),
        "clamped_cycles_per_joint": [int((clamp & 1).sum()), int(((clamp >> 1) & 1).sum())],
    }


def accommodation_delay_s(t_s: np.ndarray, abs_error: np.ndarray, tolerance_rad, fault_time_s: float,
                          period_s: float, hold_s: float = 0.0) -> float | None:
    """Time from the fault until every joint's |e| is back inside its tolerance and stays
    there to the end of the run; 0 if it never left. None if it is outside at the end, or
    was back for less than ``hold_s`` (one work cycle: a periodic excursion may be due)."""
    after = t_s >= fault_time_s
    outside = (abs_error > np.asarray(tolerance_rad, float)).any(axis=1) & after
    if not outside.any():
        return 0.0 if t_s[-1] + period_s - fault_time_s >= hold_s else None
    last = int(np.nonzero(outside)[0][-1])
    back_s = t_s[last] + period_s
    if t_s[-1] + period_s - back_s < max(hold_s, period_s):
        return None
    return float(back_s - fault_time_s)


def fault_summary(rows: np.ndarray, layout: RecordLayout, tolerance_rad, fault_time_s: float,
                  period_s: float, hold_s: float = 0.0) -> dict:
    """Detection and accommodation figures of a run with a fault at ``fault_time_s``;
    ``hold_s``: how long the error must have stayed inside before the run ends for the
    accommodation to count (see ``accommodation_delay_s``)."""
    t = layout.col(rows, "t_s")
    abs_e = np.abs(tracking_error(rows, layout))
    alarm = (layout.col(rows, "alarm_mask").astype(int) & 4) != 0
    alarm_idx = np.nonzero(alarm)[0]
    alarm_t = float(t[alarm_idx[0]]) if len(alarm_idx) else None
    mode = layout.col(rows, "mode").astype(int)
    reconf_idx = np.nonzero((mode & 1) == 1)[0]
    reconf_t = float(t[reconf_idx[0]]) if len(reconf_idx) else None
    over = (layout.col(rows, "alarm_mask").astype(int) & 3) != 0
    delay = accommodation_delay_s(t, abs_e, tolerance_rad, fault_time_s, period_s, hold_s)
    pre, post = t < fault_time_s, t >= fault_time_s
    start_acc = None
    if delay is not None:
        start_acc = fault_time_s + delay
        if reconf_t is not None:
            start_acc = max(start_acc, reconf_t)
    acc_phase = t >= start_acc if start_acc is not None else np.zeros_like(post)

    def peak(mask):
        return abs_e[mask].max(axis=0).tolist() if mask.any() else None

    return {
        "fault_time_s": fault_time_s,
        "detected": alarm_t is not None and alarm_t >= fault_time_s,
        "detection_time_s": alarm_t,
        "detection_delay_s": (alarm_t - fault_time_s) if alarm_t is not None else None,
        "false_alarms": int(alarm_t is not None and alarm_t < fault_time_s),
        "over_threshold_cycles_pre_fault": int((over & pre).sum()),
        "reconfiguration_time_s": reconf_t,
        "accommodation_delay_s": delay,
        "error_by_phase_rad": {"pre_fault": peak(pre), "post_fault_peak": peak(post),
                               "post_accommodation": peak(acc_phase)},
    }
