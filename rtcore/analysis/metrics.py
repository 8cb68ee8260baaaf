"""Figures of a run, computed from its per-cycle records (so a log gives the same numbers)."""

from __future__ import annotations

import numpy as np

from rtcore.analysis.fault_figures import FaultFigures, _ErrorTrack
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
    was back for less than ``hold_s`` (one work cycle: a periodic excursion may be due).
    The fold of ``rtcore.analysis.fault_figures`` over the whole run (the one definition)."""
    t_s = np.asarray(t_s, float)
    if len(t_s) == 0:
        return None
    track = _ErrorTrack(fault_time_s, tolerance_rad)
    track.add(t_s, np.asarray(abs_error, float), None)
    return track.delay(float(t_s[-1]), period_s, hold_s)


def fault_summary(rows: np.ndarray, layout: RecordLayout, tolerance_rad, fault_time_s: float | None,
                  period_s: float, hold_s: float = 0.0) -> dict:
    """Detection, remedy and accommodation figures of a run with a fault at ``fault_time_s``
    (None: a healthy run, every alarm a false one); ``hold_s``: how long the error must have
    stayed inside before the run ends for the accommodation to count (see
    ``accommodation_delay_s``). ``rtcore.analysis.fault_figures.FaultFigures`` over the whole
    run: the log writer folds the same rows through it one batch at a time."""
    return FaultFigures(layout.columns, fault_time_s, tolerance_rad, period_s).add_rows(rows).result(hold_s)
