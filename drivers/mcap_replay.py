"""Replay backend: recorded measurements fed back as if from the drives (hardware-in-the-loop style).

``ReplayJointIO`` serves the per-cycle rows of an MCAP log (``rtcore.log.read_log``)
one ``read()`` per cycle (row k at cycle k): the encoder counts and angles, the drives' actual torque, the
time stamps, the plant's true state where the log has it and, for a run with an ideal
velocity sensor, the velocity it read. Commands written are kept for comparison with
the recorded ones. After the last row, ``read()`` reports ``DriveStatus.ENDED`` (the loop
then stops); the measurement of that read repeats the last row's values.

Columns are taken by name from the recorded layout, so a log written by a loop with
more or fewer columns still replays as long as the measurement columns are there.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from rtcore.drivers.base import (
    Command,
    DriveStatus,
    HalError,
    JointIO,
    Measurement,
)

MEASUREMENT_COLUMNS = ("seq", "stamp_ns", "counts2", "counts3", "q2_meas_rad", "q3_meas_rad",
                       "tau2_actual_nm", "tau3_actual_nm")
REFERENCE_COLUMNS = ("q2_ref_rad", "q3_ref_rad", "qd2_ref_rad_s", "qd3_ref_rad_s", "qdd2_ref_rad_s2",
                     "qdd3_ref_rad_s2")


class ReplayJointIO(JointIO):
    """Serves ``rows`` (shape (N, width), columns named by ``columns``) one per read.

    ``velocity_sensor``: the recorded run had an ideal velocity sensor, so each
    measurement carries the recorded velocity (column ``qd*_est_rad_s``, which is then
    the sensor's reading)."""

    name = "replay"

    def __init__(self, rows: np.ndarray, columns, torque_limit_nm, *, velocity_sensor: bool = False,
                 **_ignored):
        super().__init__(torque_limit_nm)
        index = {c: i for i, c in enumerate(columns)}
        missing = [c for c in MEASUREMENT_COLUMNS if c not in index]
        if missing:
            raise HalError(f"replay: the log has no column {missing[0]!r} (has: {', '.join(columns)})")
        if len(rows) == 0:
            raise HalError("replay: the log has no cycles")

        def col(name):
            return rows[:, index[name]].tolist()

        def pairs(a, b, conv=float):
            return [(conv(x), conv(y)) for x, y in zip(col(a), col(b))]

        def optional_pairs(a, b):
            if a not in index or b not in index:
                return [None] * len(rows)
            return [None if math.isnan(x) or math.isnan(y) else (x, y) for x, y in zip(col(a), col(b))]

        # Plain Python values, prepared once: read() only indexes lists.
        self._seq = [int(s) for s in col("seq")]
        self._stamp = [int(s) for s in col("stamp_ns")]
        self._counts = pairs("counts2", "counts3", int)
        self._q = pairs("q2_meas_rad", "q3_meas_rad")
        self._tau = pairs("tau2_actual_nm", "tau3_actual_nm")
        self._qd = optional_pairs("qd2_est_rad_s", "qd3_est_rad_s") if velocity_sensor else [None] * len(rows)
        self._q_true = optional_pairs("q2_true_rad", "q3_true_rad")
        self._qd_true = optional_pairs("qd2_true_rad_s", "qd3_true_rad_s")
        # Periods each row's sample spans (a log from before the column: 1, as it was run),
        # summed so that a read that skips rows spans theirs too.
        spans = col("sample_periods") if "sample_periods" in index else [1] * len(rows)
        bad = next((i for i, v in enumerate(spans) if not (math.isfinite(v) and v >= 1 and v == int(v))), None)
        if bad is not None:
            raise HalError(f"replay: row {bad} has sample_periods {spans[bad]!r} (a whole number >= 1 expected)")
        spans = [int(v) for v in spans]
        self._periods_to = list(itertools.accumulate(spans))
        self._last_row: int | None = None
        self.cycles = len(rows)
        self.k = 0
        # Under a wall clock the executive may skip periods; ``cycle_of()`` (the executive's
        # cycle index) then keeps row and cycle together, as lost periods lose their samples.
        self.cycle_of = None
        self.commands = np.full((self.cycles, 2), np.nan)
        self.enabled = np.zeros(self.cycles, dtype=bool)

    def _start(self) -> None:
        self.k = 0
        self._last_row = None

    def _measurement(self, i: int, status: DriveStatus, detail: str = "") -> Measurement:
        last, self._last_row = self._last_row, i
        periods = self._periods_to[i] - self._periods_to[last] if last is not None and i > last else 1
        return Measurement(seq=self._seq[i], stamp_ns=self._stamp[i], counts=self._counts[i],
                           position_rad=self._q[i], torque_actual_nm=self._tau[i], status=status,
                           velocity_rad_s=self._qd[i], true_position_rad=self._q_true[i],
                           true_velocity_rad_s=self._qd_true[i], detail=detail, sample_periods=periods)

    def _read(self) -> Measurement:
        k = self.k if self.cycle_of is None else max(self.cycle_of(), self.k)
        if k >= self.cycles:
            return self._measurement(self.cycles - 1, DriveStatus.ENDED, f"end of log after {self.cycles} cycles")
        self.k = k + 1
        return self._measurement(k, DriveStatus.ENABLED)

    def _write(self, command: Command) -> None:
        i = self.k - 1
        if 0 <= i < self.cycles and self.k <= self.cycles:
            self.commands[i] = command.torque_nm
            self.enabled[i] = command.enable


def reference_rows(rows: np.ndarray, columns) -> np.ndarray:
    """The recorded reference (q_r, q_r', q_r''), shape (N, 6) in Trajectory.row order."""
    index = {c: i for i, c in enumerate(columns)}
    missing = [c for c in REFERENCE_COLUMNS if c not in index]
    if missing:
        raise HalError(f"replay: the log has no reference column {missing[0]!r}")
    return rows[:, [index[c] for c in REFERENCE_COLUMNS]]
