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


class TrackingFigures:
    """The tracking and torque figures of ``rtcore sim --json`` (``summary``), folded from record
    rows batch by batch in constant memory (``add_rows``; ``columns``: the record's column
    names). Every figure is a running maximum or count, except the RMS error, whose sum of
    squares is added batch by batch (the same batches give the same bits; another split
    agrees to rounding).

    The tracking error is taken from the true angle where the record has one (simulation),
    else from the encoder's, as ``tracking_error``: both are folded until a row has a true
    angle. The |e| of the last ``tail_rows`` rows are kept (``keep_tail``, 32 B a row), for
    ``last_rows_max_rad(n)``: the largest |e| per joint over the last n rows folded (the last
    work cycle of a run, ``rtcore sim --json``'s ``max_abs_error_last_cycle_rad``).
    """

    def __init__(self, columns, tolerance_rad, period_s: float = 1e-3, tail_rows: int = 0):
        ix = {c: i for i, c in enumerate(columns)}
        self._ref = [ix["q2_ref_rad"], ix["q3_ref_rad"]]
        self._src = {"true": [ix["q2_true_rad"], ix["q3_true_rad"]],
                     "meas": [ix["q2_meas_rad"], ix["q3_meas_rad"]]}
        self._tau = [ix["tau2_nm"], ix["tau3_nm"]]
        self._clamp, self._t = ix["clamp_mask"], ix["t_s"]
        self.tol = np.asarray(tolerance_rad, float)
        self.period_s = float(period_s)
        self.cycles = 0
        self._true_seen = False
        self._err = {s: _ErrorFold() for s in self._src}
        self._tau_max = None
        self._clamped = np.zeros(2, np.int64)
        self._clamped_cycles = 0
        self._tail = {s: np.zeros((0, 2)) for s in self._src}   # ring of |e|, row i at i % len
        self.keep_tail(tail_rows)

    def keep_tail(self, rows: int) -> TrackingFigures:
        """Keep the |e| of at least the last ``rows`` rows from now on (the ring only grows: a
        longer work cycle swapped in keeps the rows before it that are still kept)."""
        rows = int(rows)
        for src, ring in self._tail.items():
            if rows > len(ring):
                grown = np.full((rows, 2), np.nan)
                if len(ring):
                    old = min(self.cycles, len(ring))        # the last ``old`` rows, oldest first
                    order = (np.arange(self.cycles - old, self.cycles)) % len(ring)
                    grown[(np.arange(self.cycles - old, self.cycles)) % rows] = ring[order]
                self._tail[src] = grown
        return self

    def add_rows(self, rows: np.ndarray) -> TrackingFigures:
        if len(rows) == 0:
            return self
        self.cycles += len(rows)
        ref = rows[:, self._ref]
        for src, cols in self._src.items():
            if src == "meas" and self._true_seen:
                continue          # the true angle counts from now on: the encoder's is not needed
            q = rows[:, cols]
            if src == "true" and not self._true_seen and not np.isnan(q).all():
                self._true_seen = True
            e = ref - q
            self._err[src].add(e, self.tol)
            ring = self._tail[src]
            if len(ring):
                take = min(len(rows), len(ring))
                ring[np.arange(self.cycles - take, self.cycles) % len(ring)] = np.abs(e[-take:])
        tau = np.abs(rows[:, self._tau]).max(axis=0)
        self._tau_max = tau if self._tau_max is None else np.maximum(self._tau_max, tau)
        clamp = rows[:, self._clamp].astype(int)
        self._clamped_cycles += int((clamp != 0).sum())
        self._clamped += ((clamp & 1).sum(), ((clamp >> 1) & 1).sum())
        return self

    @property
    def error_source(self) -> str:
        """Which angle the tracking error is taken from: ``true`` where any row had one."""
        return "true" if self._true_seen else "meas"

    def last_rows_max_rad(self, n: int) -> list[float] | None:
        """max |e| per joint over the last ``n`` rows folded (all of them if fewer; None if
        none, or if ``n`` is more than the kept tail while more rows than that were folded)."""
        n = min(int(n), self.cycles)
        ring = self._tail[self.error_source]
        if n <= 0 or n > len(ring):
            return None
        return ring[np.arange(self.cycles - n, self.cycles) % len(ring)].max(axis=0).tolist()

    def result(self) -> dict:
        e = self._err[self.error_source]
        if self.cycles == 0:
            nan2 = [float("nan")] * 2
            return {"max_abs_error_rad": nan2, "rms_error_rad": nan2, "within_tolerance": True,
                    "cycles_outside_tolerance": 0, "max_abs_torque_nm": nan2, "clamped_cycles": 0,
                    "clamped_cycles_per_joint": [0, 0]}
        return {
            "max_abs_error_rad": e.max_abs.tolist(),
            "rms_error_rad": np.sqrt(e.sum_sq / e.n).tolist(),
            "within_tolerance": e.outside == 0 and not np.isnan(e.max_abs).any(),
            "cycles_outside_tolerance": e.outside,
            "max_abs_torque_nm": self._tau_max.tolist(),
            "clamped_cycles": self._clamped_cycles,
            "clamped_cycles_per_joint": [int(x) for x in self._clamped],
        }


class _ErrorFold:
    __slots__ = ("max_abs", "n", "outside", "sum_sq")

    def __init__(self):
        self.max_abs = None
        self.sum_sq = np.zeros(2)
        self.n = 0
        self.outside = 0

    def add(self, e: np.ndarray, tol: np.ndarray) -> None:
        abs_e = np.abs(e)
        m = abs_e.max(axis=0)
        self.max_abs = m if self.max_abs is None else np.maximum(self.max_abs, m)
        self.sum_sq = self.sum_sq + (e ** 2).sum(axis=0)
        self.n += len(e)
        self.outside += int((abs_e > tol).any(axis=1).sum())


def summary(rows: np.ndarray, layout: RecordLayout, tolerance_rad) -> dict:
    """The per-run figures of ``rtcore sim --json`` (errors in rad, torques in N*m):
    ``TrackingFigures`` over the whole trace in one batch."""
    return TrackingFigures(layout.columns, tolerance_rad).add_rows(rows).result()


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
