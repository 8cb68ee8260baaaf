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
    """Preallocated (cycles, width) rows for a bounded run; put() never allocates."""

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
