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
