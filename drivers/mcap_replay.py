"""Replay backend: recorded measurements fed back as if from the drives (hardware-in-the-loop style).

``ReplayJointIO`` serves the per-cycle rows of an MCAP log one ``read()`` per cycle (row k at
cycle k): the encoder counts and angles, the drives' actual torque, the time stamps, the
plant's true state where the log has it and, for a run with an ideal velocity sensor, the
velocity it read. After the last row, ``read()`` reports ``DriveStatus.ENDED`` (the loop then
stops); the measurement of that read repeats the last row's values.

The rows come as ``RecordedRows``: read forward batch by batch from the log
(``rtcore.log.reader.LogStream.batches``) and forgotten once served, so a log of any length
replays in constant memory; or one array (a short log read whole, ``read_log``).

Columns are taken by name from the recorded layout, so a log written by a loop with
more or fewer columns still replays as long as the measurement columns are there.
"""

from __future__ import annotations

import collections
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


READ_AHEAD_ROWS = 512       # rows ``ReplayJointIO.read_ahead`` keeps ready: two batches of a log


class _Feed:
    """One pass over the batches, shared by the readers of a ``RecordedRows`` family: each
    batch is decoded once and handed to every reader, which holds it until it forgets it."""

    def __init__(self, batches):
        self._batches = iter(batches)
        self.readers: list[RecordedRows] = []

    def pull(self) -> bool:
        b = next(self._batches, None)
        if b is None:
            return False
        for r in self.readers:
            r._held.append(b)
        return True


class RecordedRows:
    """Rows 0 .. ``count`` - 1 of a recording, read forward: ``batches`` yields (index of the
    first row, rows (n, width)) in order. A row is read when first asked for and held until
    ``forget_before`` passes it, so the rows held are those between the oldest a reader still
    needs and the newest it asked for. ``reader()``: another reader of the same pass (its own
    forgetting; each batch decoded once for all)."""

    def __init__(self, batches, count: int, *, _feed: _Feed | None = None):
        self.count = count
        self._held: collections.deque = collections.deque()
        self._feed = _feed if _feed is not None else _Feed(batches)
        self._feed.readers.append(self)

    @classmethod
    def of(cls, rows: np.ndarray) -> RecordedRows:
        """All the rows of one array (shape (N, width))."""
        return cls([(0, rows)] if len(rows) else [], len(rows))

    def __len__(self) -> int:
        return self.count

    def reader(self) -> RecordedRows:
        """Another reader, from the oldest row this one holds."""
        other = RecordedRows(None, self.count, _feed=self._feed)
        other._held.extend(self._held)
        return other

    def batch(self, i: int) -> tuple[int, np.ndarray]:
        """(index of its first row, rows) of the batch that holds row ``i`` (0 <= i < count)."""
        held = self._held
        while not held or held[-1][0] + len(held[-1][1]) <= i:
            if not self._feed.pull():
                raise IndexError(f"recorded row {i}: the recording ends at {self.count} rows")
        for first, rows in held:
            if i < first:
                break
            if i < first + len(rows):
                return first, rows
        raise IndexError(f"recorded row {i} was forgotten (rows from {held[0][0]} are held)")

    def row(self, i: int) -> np.ndarray:
        first, rows = self.batch(i)
        return rows[i - first]

    def rows(self, start: int, stop: int) -> np.ndarray:
        """Rows ``start`` .. ``stop`` - 1, shape (stop - start, width) (a copy across batches)."""
        return self.take(np.arange(start, stop))

    def take(self, index: np.ndarray) -> np.ndarray:
        """Rows ``index`` (ascending), shape (len(index), width)."""
        if len(index) == 0:
            return np.empty((0, self._held[0][1].shape[1] if self._held else 0))
        self.batch(int(index[-1]))
        parts = [(first, rows) for first, rows in self._held
                 if first + len(rows) > index[0] and first <= index[-1]]
        if not parts or parts[0][0] > index[0]:
            self.batch(int(index[0]))          # raises: forgotten
        first = parts[0][0]
        block = parts[0][1] if len(parts) == 1 else np.concatenate([r for _, r in parts])
        return block[index - first]

    def read_ahead(self, i: int) -> bool:
        """Read the next batch if the rows held end before row ``i``; whether it did."""
        held = self._held
        return (not held or held[-1][0] + len(held[-1][1]) < min(i, self.count)) and self._feed.pull()

    def forget_before(self, i: int) -> None:
        """Rows before ``i`` will not be asked for again: the batches wholly before it go."""
        held = self._held
        while held and held[0][0] + len(held[0][1]) <= i:
            held.popleft()


def check_columns(columns) -> None:
    """HalError naming the first measurement column ``columns`` lack."""
    missing = [c for c in MEASUREMENT_COLUMNS if c not in columns]
    if missing:
        raise HalError(f"replay: the log has no column {missing[0]!r} (has: {', '.join(columns)})")


def check_spans(rows: np.ndarray, columns, first: int = 0) -> None:
    """HalError naming the first of ``rows`` (row ``first`` on) whose ``sample_periods`` is not a
    whole number >= 1 (a log from before the column has none: every sample then spans 1)."""
    if "sample_periods" not in columns:
        return
    spans = rows[:, list(columns).index("sample_periods")]
    bad = np.flatnonzero(~(np.isfinite(spans) & (spans >= 1) & (spans == np.floor(spans))))
    if len(bad):
        raise HalError(f"replay: row {first + int(bad[0])} has sample_periods {float(spans[bad[0]])!r} "
                       f"(a whole number >= 1 expected)")


class ReplayJointIO(JointIO):
    """Serves ``rows`` (``RecordedRows``, or an array of shape (N, width); columns named by
    ``columns``) one per read; the rows before the one served last are forgotten.

    ``velocity_sensor``: the recorded run had an ideal velocity sensor, so each
    measurement carries the recorded velocity (column ``qd*_est_rad_s``, which is then
    the sensor's reading)."""

    name = "replay"

    def __init__(self, rows, columns, torque_limit_nm, *, velocity_sensor: bool = False, **_ignored):
        super().__init__(torque_limit_nm)
        check_columns(columns)
        index = {c: i for i, c in enumerate(columns)}
        self._rows = rows if isinstance(rows, RecordedRows) else RecordedRows.of(np.asarray(rows))
        if len(self._rows) == 0:
            raise HalError("replay: the log has no cycles")
        self._columns, self._index, self._velocity_sensor = tuple(columns), index, velocity_sensor
        self.cycles = len(self._rows)
        self._first = self._end = 0              # the rows [first, end) prepared as lists
        self._periods_before = 0                 # periods spanned by the rows before ``first``
        self._last_row: int | None = None
        self._prepare_next()
        self._rewind = (self._first, self._end, self._periods_before, self._prepared)
        self._last_periods = 0
        self.k = 0
        # Under a wall clock the executive may skip periods; ``cycle_of()`` (the executive's
        # cycle index) then keeps row and cycle together, as lost periods lose their samples.
        self.cycle_of = None

    def _prepare_next(self) -> None:
        """The next batch's values as plain Python lists (read() only indexes them)."""
        first, rows = self._rows.batch(self._end)
        check_spans(rows, self._columns, first)
        # The row served last stays: the loop may look its reference up again (``rows`` is the
        # replay's reference too).
        self._rows.forget_before(first if self._last_row is None else min(first, self._last_row))
        index = self._index

        def col(name):
            return rows[:, index[name]].tolist()

        def pairs(a, b, conv=float):
            return [(conv(x), conv(y)) for x, y in zip(col(a), col(b))]

        def optional_pairs(a, b):
            if a not in index or b not in index:
                return [None] * len(rows)
            return [None if math.isnan(x) or math.isnan(y) else (x, y) for x, y in zip(col(a), col(b))]

        spans = [int(v) for v in col("sample_periods")] if "sample_periods" in index else [1] * len(rows)
        before = self._periods_before + (self._prepared[-1][-1] if self._end else 0)
        self._prepared = (
            [int(s) for s in col("seq")], [int(s) for s in col("stamp_ns")], pairs("counts2", "counts3", int),
            pairs("q2_meas_rad", "q3_meas_rad"), pairs("tau2_actual_nm", "tau3_actual_nm"),
            optional_pairs("qd2_est_rad_s", "qd3_est_rad_s") if self._velocity_sensor else [None] * len(rows),
            optional_pairs("q2_true_rad", "q3_true_rad"), optional_pairs("qd2_true_rad_s", "qd3_true_rad_s"),
            # Periods the rows up to each span (summed, so that a read that skips rows spans theirs too).
            list(itertools.accumulate(spans)))
        self._periods_before, self._first, self._end = before, first, first + len(rows)

    def read_ahead(self) -> bool:
        """Read the next batch of rows if fewer than ``READ_AHEAD_ROWS`` are held past the one
        served last; whether it did (an executive's ``slack``: a paced replay reads its log
        there, not in the read task)."""
        return self._rows.read_ahead(self.k + READ_AHEAD_ROWS)

    def _start(self) -> None:
        if self._first != self._rewind[0]:
            raise HalError("replay: a streamed log replays once (its first rows are forgotten)")
        self._first, self._end, self._periods_before, self._prepared = self._rewind
        self.k = 0
        self._last_row = None

    def _measurement(self, i: int, status: DriveStatus, detail: str = "") -> Measurement:
        while i >= self._end:
            self._prepare_next()
        seq, stamp, counts, q, tau, qd, q_true, qd_true, periods_to = self._prepared
        j = i - self._first
        periods_now = self._periods_before + periods_to[j]
        last, self._last_row = self._last_row, i
        periods = periods_now - self._last_periods if last is not None and i > last else 1
        self._last_periods = periods_now
        return Measurement(seq=seq[j], stamp_ns=stamp[j], counts=counts[j], position_rad=q[j],
                           torque_actual_nm=tau[j], status=status, velocity_rad_s=qd[j],
                           true_position_rad=q_true[j], true_velocity_rad_s=qd_true[j], detail=detail,
                           sample_periods=periods)

    def _read(self) -> Measurement:
        k = self.k if self.cycle_of is None else max(self.cycle_of(), self.k)
        if k >= self.cycles:
            return self._measurement(self.cycles - 1, DriveStatus.ENDED, f"end of log after {self.cycles} cycles")
        self.k = k + 1
        return self._measurement(k, DriveStatus.ENABLED)

    def _write(self, command: Command) -> None:
        pass            # open loop: the measurements do not answer the commands


def reference_columns(columns) -> list[int]:
    """Where the recorded reference (q_r, q_r', q_r'') is among ``columns``, in Trajectory.row order."""
    index = {c: i for i, c in enumerate(columns)}
    missing = [c for c in REFERENCE_COLUMNS if c not in index]
    if missing:
        raise HalError(f"replay: the log has no reference column {missing[0]!r}")
    return [index[c] for c in REFERENCE_COLUMNS]
