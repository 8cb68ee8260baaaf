"""The data that crosses the HAL, and the per-cycle record (what the log holds).

The HAL types are defined here, in the controller, so that rtcore depends on no
backend: ``drivers`` implements this interface (dependency inversion).

The per-cycle record is a flat row of float64 in a fixed column order
(``RecordLayout``): the record task writes one preallocated row per cycle with a
single tuple assignment, and everything downstream (trace analysis, the MCAP
writer, replay) reads columns by name.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

import numpy as np


class DriveStatus(enum.Enum):
    """The drives as the controller sees them (a summary of the CiA 402 states)."""

    DISABLED = "disabled"
    ENABLED = "enabled"              # operation enabled, torque follows the command
    FAULT = "fault"                  # a drive reported a fault (EMCY / statusword)
    LOST = "lost"                    # no fresh data from a drive
    ENDED = "ended"                  # replay: the log has no more cycles


# Members the per-cycle code compares with, as module constants: EnumType defines __getattr__,
# so CPython 3.11 looks up every attribute of an enum class through its slow generic hook
# (DriveStatus.ENABLED ~0.3 us; a module global ~15 ns).
DRIVE_ENABLED, DRIVE_DISABLED = DriveStatus.ENABLED, DriveStatus.DISABLED


# Built every cycle: slotted, not frozen (a frozen dataclass costs ~2 us more to build,
# one object.__setattr__ per field). Never mutated after construction.
@dataclass(slots=True)
class Measurement:
    """One sampling instant of joints 2 and 3.

    ``velocity_rad_s`` is None unless the backend has a velocity sensor (the ideal
    simulated sensor); the controller then estimates it from ``position_rad``.
    ``true_*`` are the plant's true values, known only in simulation (else None).
    ``sample_periods``: control periods between the previous sample and this one, as the
    drives count time: more than 1 when releases were skipped and the drives held the
    torque meanwhile (the loop's filters span them). The CAN emulation's drives step one
    period per SYNC, so a CAN sample is always 1.
    """

    seq: int
    stamp_ns: int
    counts: tuple[int, int]
    position_rad: tuple[float, float]
    torque_actual_nm: tuple[float, float]
    status: DriveStatus
    velocity_rad_s: tuple[float, float] | None = None
    true_position_rad: tuple[float, float] | None = None
    true_velocity_rad_s: tuple[float, float] | None = None
    detail: str = ""
    sample_periods: int = 1


@dataclass(slots=True)   # built every cycle, as Measurement
class Command:
    torque_nm: tuple[float, float]
    enable: bool = True


class Mode(enum.IntEnum):
    """Supervisor mode, recorded every cycle: bit 0 = Eq. 27 in force, bit 1 = a replanned
    trajectory in use, bit 2 = the work cycle slowed (the supervisor's fallback), 8 = safe stop."""

    NOMINAL = 0
    RECONFIGURED = 1
    REPLANNED = 2
    RECONFIGURED_REPLANNED = 3
    SLOWED = 4
    RECONFIGURED_SLOWED = 5
    REPLANNED_SLOWED = 6
    RECONFIGURED_REPLANNED_SLOWED = 7
    SAFE_STOP = 8


def _pair(name: str, unit: str) -> tuple[str, str]:
    return f"{name}2_{unit}", f"{name}3_{unit}"


BASE_COLUMNS: tuple[str, ...] = (
    "seq", "t_s", "stamp_ns", "sample_periods", "wake_latency_us",
    "counts2", "counts3",
    *_pair("q", "meas_rad"), *_pair("qd", "est_rad_s"), *_pair("qdd", "est_rad_s2"),
    *_pair("q", "ref_rad"), *_pair("qd", "ref_rad_s"), *_pair("qdd", "ref_rad_s2"),
    *_pair("tau", "cmd_nm"), *_pair("tau", "nm"), *_pair("tau", "actual_nm"), *_pair("tau", "cm_nm"),
    "clamp_mask",
    # E: residual of Eqs. 22-24; Edet: the detection statistic (E less its per-row healthy
    # mean, low-passed) compared with delta; beta_hat: the network output (Eq. 20), which Eq. 27
    # applies as eta once the control law is reconfigured (mode bit 0).
    *_pair("E", "rad_s"), *_pair("Edet", "rad_s"), *_pair("beta_hat", "rad_s2"), "alarm_mask", "mode", "decision",
    *_pair("q", "true_rad"), *_pair("qd", "true_rad_s"),
    "overrun_mask", "skipped_mask", "compute_us",
)


class RecordLayout:
    """Column order of the per-cycle record: the base columns, then one ``<task>_us`` per task."""

    def __init__(self, task_names):
        self.task_names = tuple(task_names)
        self.columns = BASE_COLUMNS + tuple(f"{t}_us" for t in self.task_names)
        self.index = {c: i for i, c in enumerate(self.columns)}

    @property
    def width(self) -> int:
        return len(self.columns)

    def col(self, rows: np.ndarray, name: str) -> np.ndarray:
        return rows[:, self.index[name]]

    def pair(self, rows: np.ndarray, name: str, unit: str) -> np.ndarray:
        """Columns ``<name>2_<unit>``, ``<name>3_<unit>`` as an (N, 2) array."""
        a, b = _pair(name, unit)
        return rows[:, [self.index[a], self.index[b]]]


def compile_row(layout: RecordLayout, sources, args: tuple[str, ...], names: dict | None = None):
    """A function ``row(*args) -> tuple`` that builds one record row in ``layout``'s column order.

    ``sources``: ``(column or tuple of columns, expression)`` pairs, the expression written in
    terms of ``args`` and ``names`` (constants it may use; a tuple of columns takes a starred
    expression, ``"*m.counts"``, that yields them in that order). Checked once, here: every column of the layout is filled
    exactly once, and each tuple of columns stands together in the layout. The row is then
    one tuple display, as fast as one written out by hand, but kept in step with the layout
    by name instead of by position.
    """
    by_first: dict[str, tuple[tuple[str, ...], str]] = {}
    filled: list[str] = []
    for cols, expr in sources:
        cols = (cols,) if isinstance(cols, str) else tuple(cols)
        unknown = [c for c in cols if c not in layout.index]
        if unknown:
            raise ValueError(f"record source {expr!r} fills unknown columns {unknown}")
        start = layout.index[cols[0]]
        if list(layout.columns[start:start + len(cols)]) != list(cols):
            raise ValueError(f"record source {expr!r}: columns {list(cols)} are not adjacent in the layout")
        if (len(cols) > 1) != expr.startswith("*"):
            raise ValueError(f"record source {expr!r}: a tuple of columns takes a starred expression, one column a plain one")
        by_first[cols[0]] = (cols, expr)
        filled.extend(cols)
    twice = sorted({c for c in filled if filled.count(c) > 1})
    missing = [c for c in layout.columns if c not in filled]
    if twice or missing:
        raise ValueError(f"record sources: columns filled twice {twice}, never filled {missing}")
    exprs, i = [], 0
    while i < layout.width:
        cols, expr = by_first[layout.columns[i]]
        exprs.append(expr)
        i += len(cols)
    code = f"lambda {', '.join(args)}: ({', '.join(exprs)},)"
    return eval(compile(code, "<record row>", "eval"), dict(names or {}))  # noqa: S307  (our table, checked)


def row_writer(width: int):
    """``write(buffer, byte_offset, *values)``: one row of ``width`` float64 values, native
    order, into a writable buffer (a C-contiguous float64 array's or shared memory's).
    ``struct.pack_into`` converts a row about twice as fast as assigning the tuple to a
    numpy row, and the record task does it every cycle."""
    return struct.Struct(f"={width}d").pack_into


class TraceBuffer:
    """Preallocated (cycles, width) rows for a run of known, short length; put() never
    allocates. A run of any length records into a ``BoundedTrace``."""

    def __init__(self, layout: RecordLayout, capacity: int):
        self.layout = layout
        self.rows = np.full((capacity, layout.width), np.nan)
        self.count = 0
        self.dropped = 0
        self._write = row_writer(layout.width)
        self._buf = memoryview(self.rows).cast("B")
        self._row_bytes = 8 * layout.width

    def put(self, row: tuple) -> None:
        if self.count < len(self.rows):
            self._write(self._buf, self.count * self._row_bytes, *row)
            self.count += 1
        else:
            self.dropped += 1

    def view(self) -> np.ndarray:
        return self.rows[: self.count]


# Rows a BoundedTrace keeps at most: 65.5 s of every cycle at 1 kHz, 26.7 MB of float64 rows.
TRACE_KEEP_ROWS = 1 << 16
TRACE_PENDING_ROWS = 4096       # rows put and not yet folded, at most
# Rows a fold step takes in a wall-clock run's slack: ~0.3 ms of a run's figures (rtcore.cli.report's
# RunFolds) on the 2-core development machine; a lockstep run folds the whole ring at once (0.7 us a row).
WALL_CLOCK_STEP_ROWS = 64


class BoundedTrace:
    """The record sink of a run of any length, in constant memory: every row goes through
    ``folds`` (objects with ``add_rows(rows)``: the figures computed as the run goes), and at
    most ``keep_rows`` rows are kept for the figures drawn from the trace. Up to ``keep_rows``
    cycles every row is kept; past that the kept rows are thinned to every 2nd, then every
    4th, ... row put (``every``), so the kept trace spans the whole run uniformly.

    ``put(row)`` (the record task) only copies the row into a ring of ``TRACE_PENDING_ROWS``;
    ``fold_step()`` folds ``step_rows`` of them once that many are pending: the executive
    calls it in the slack between cycles (``Executive(slack=...)``). A ring found full by
    ``put`` is folded there (``forced_folds`` counts it); ``view``, ``flush`` fold the rest.
    ``count``: rows put; ``view()``: the kept rows, shape (kept, width), in order.
    """

    def __init__(self, layout: RecordLayout, capacity: int | None = None, *, keep_rows: int | None = None,
                 pending_rows: int = TRACE_PENDING_ROWS, step_rows: int | None = None, folds=()):
        # ``capacity`` (the run's planned cycles, as TraceBuffer takes it) only sizes a short run's arrays.
        keep_rows = TRACE_KEEP_ROWS if keep_rows is None else keep_rows
        if capacity is not None:
            keep_rows = min(keep_rows, max(2, capacity))
            pending_rows = min(pending_rows, max(1, capacity))
        keep_rows = max(2, keep_rows + keep_rows % 2)
        self.layout = layout
        self.folds = list(folds)
        self.step_rows = min(step_rows or pending_rows, pending_rows)
        self.dropped = 0               # TraceBuffer's field: a BoundedTrace drops no row
        self.forced_folds = 0
        self._every = 1                # the kept rows are those with index % every == 0
        self._kept = np.full((keep_rows, layout.width), np.nan)
        self._n_kept = 0
        self._ring = np.full((pending_rows, layout.width), np.nan)
        self._written = 0              # rows put (ring slot: index % pending_rows)
        self._folded = 0               # rows folded
        self._write = row_writer(layout.width)
        self._buf = memoryview(self._ring).cast("B")
        self._row_bytes = 8 * layout.width

    @property
    def count(self) -> int:
        return self._written

    @property
    def keep_rows(self) -> int:
        return len(self._kept)

    @property
    def every(self) -> int:
        """The kept rows are those whose index (of all rows put) is a multiple of this."""
        self.flush()
        return self._every

    @property
    def complete(self) -> bool:
        """Whether every row put is kept."""
        return self.every == 1

    def put(self, row: tuple) -> None:
        w = self._written
        if w - self._folded == len(self._ring):
            self.forced_folds += 1
            self._fold(self.step_rows)
        self._write(self._buf, (w % len(self._ring)) * self._row_bytes, *row)
        self._written = w + 1

    def fold_step(self) -> bool:
        """Fold ``step_rows`` rows if that many are pending; whether it did."""
        if self._written - self._folded < self.step_rows:
            return False
        self._fold(self.step_rows)
        return True

    def flush(self) -> None:
        """Fold every pending row."""
        while self._written > self._folded:
            self._fold(self._written - self._folded)

    def _fold(self, n: int) -> None:
        """Fold up to ``n`` pending rows (those contiguous in the ring) and keep what the thinning keeps."""
        first, size = self._folded, len(self._ring)
        n = min(n, self._written - first, size - first % size)
        rows = self._ring[first % size:first % size + n]
        for fold in self.folds:
            fold.add_rows(rows)
        while True:
            take = rows[(-first) % self._every::self._every]
            if self._n_kept + len(take) <= len(self._kept):
                break
            # Full: keep every other kept row (those with index % (2 * every) == 0).
            half = self._kept[0:self._n_kept:2]
            self._kept[:len(half)] = half
            self._n_kept = len(half)
            self._every *= 2
        self._kept[self._n_kept:self._n_kept + len(take)] = take
        self._n_kept += len(take)
        self._folded = first + n

    def view(self) -> np.ndarray:
        """The kept rows (after folding any rows still pending)."""
        self.flush()
        return self._kept[: self._n_kept]

    def row_at(self, index: int) -> np.ndarray | None:
        """Row ``index`` (of all rows put) if it is kept, else None."""
        self.flush()
        if not 0 <= index < self._written or index % self._every:
            return None
        return self._kept[index // self._every]

    def describe(self) -> dict:
        """What the trace kept, for a report: ``cycles`` put, ``kept_cycles``, ``every_nth_cycle``."""
        self.flush()
        return {"cycles": self._written, "kept_cycles": self._n_kept, "every_nth_cycle": self._every,
                "complete": self.complete, "keep_rows": self.keep_rows}
