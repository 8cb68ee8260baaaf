"""Constant-memory timing statistics: running moments plus a log-spaced histogram.

Percentiles come from the histogram (40 bins per decade, 0.01 us .. 1 s), so the
error of a reported percentile is below 6 % of its value whatever the run length.
"""

from __future__ import annotations

import array
import math
from dataclasses import dataclass

import numpy as np

_BINS_PER_DECADE = 40
_MIN_US = 0.01
_DECADES = 8
_NBINS = _BINS_PER_DECADE * _DECADES + 2       # + underflow and overflow bins
_LOG_MIN = math.log10(_MIN_US)
_TOP = _NBINS - 1
_log10 = math.log10


def _bin_of_us(us: float) -> int:
    if us <= _MIN_US:
        return 0
    i = int((_log10(us) - _LOG_MIN) * _BINS_PER_DECADE) + 1
    return min(_TOP, i)


# add_ns looks the bin up: every ns below 4.096 us, then cells of 16 ns up to 1.049 ms (an
# edge inside a cell puts at most 16 ns of values one bin low: 0.4 % of a value there; the
# cells start on 1000 us, so that edge stays exact). Beyond, it computes the bin as add().
_FINE_NS, _CELL_SHIFT, _TABLE_NS = 1 << 12, 4, 1 << 20


def _bins_of_ns(start_ns: np.ndarray) -> list[int]:
    """_bin_of_us of each value, vectorised (an import-time table: 2 ms instead of 90)."""
    us = start_ns * 1e-3
    with np.errstate(divide="ignore", invalid="ignore"):   # log10(0) for the 0-ns entry
        i = ((np.log10(us) - _LOG_MIN) * _BINS_PER_DECADE).astype(np.int64, copy=False) + 1
    i = np.where(us <= _MIN_US, 0, np.minimum(i, _TOP))
    return i.tolist()


_FINE = _bins_of_ns(np.arange(_FINE_NS, dtype=np.float64))
_CELLS = _bins_of_ns(np.arange(0, _TABLE_NS, 1 << _CELL_SHIFT, dtype=np.float64))
_FINE_ARR = np.asarray(_FINE, dtype=np.intp)
_CELLS_ARR = np.asarray(_CELLS, dtype=np.intp)


def _edge_us(i: int) -> float:
    """Upper edge of bin i (i >= 1; bin 0 is underflow)."""
    return 10.0 ** (_LOG_MIN + i / _BINS_PER_DECADE)


@dataclass(frozen=True, slots=True)
class Summary:
    """Percentile summary in microseconds (the shape the CLI and the log report)."""

    count: int
    min: float
    median: float
    p99: float
    p999: float
    max: float
    mean: float

    def as_dict(self) -> dict:
        return {"count": self.count, "min": self.min, "median": self.median, "p99": self.p99,
                "p999": self.p999, "max": self.max, "mean": self.mean}


class Histogram:
    """Running statistics of a duration in microseconds; add() is O(1), no allocation."""

    __slots__ = ("counts", "hi", "lo", "n", "total")

    def __init__(self):
        self.counts = [0] * _NBINS
        self.n = 0
        self.total = 0.0
        self.lo = math.inf
        self.hi = -math.inf

    def add(self, us: float) -> None:
        self.n += 1
        self.total += us
        self.lo = min(self.lo, us)
        self.hi = max(self.hi, us)
        self.counts[_bin_of_us(us)] += 1

    def add_ns(self, ns: int) -> None:
        """``add(ns / 1000)`` for an integer duration in ns, the bin from a table: about a
        third of add()'s cost, for the executive's ~10 samples a cycle."""
        us = ns * 1e-3
        self.n += 1
        self.total += us
        # Compares, not min()/max(): ~10 times a cycle on the control thread.
        if us < self.lo:  # noqa: PLR1730
            self.lo = us
        if us > self.hi:  # noqa: PLR1730
            self.hi = us
        # Task times (4 us .. 1 ms) first: nine of the executive's ten samples a cycle.
        if _FINE_NS <= ns < _TABLE_NS:
            self.counts[_CELLS[ns >> _CELL_SHIFT]] += 1
        elif 0 <= ns < _FINE_NS:
            self.counts[_FINE[ns]] += 1
        else:
            self.counts[_bin_of_us(us)] += 1

    def add_many_ns(self, ns: np.ndarray) -> None:
        """``add_ns`` of each integer duration in ``ns`` (1-D int64), vectorised: the same bins,
        n, min and max; ``total`` gains the exact integer sum once (add_ns rounds per sample)."""
        if ns.size == 0:
            return
        bins = self._add_moments_many_ns(ns)
        # One vector add and back to the list (add_ns increments list items): a loop over the
        # non-empty bins costs more, by numpy scalar access, than the three calls.
        self.add_bin_counts(np.bincount(bins, minlength=_NBINS))

    def _add_moments_many_ns(self, ns: np.ndarray) -> np.ndarray:
        """n, total, min and max of a non-empty int64 array of ns; returns each one's bin."""
        mn, mx = int(ns.min()), int(ns.max())
        lo, hi = mn * 1e-3, mx * 1e-3
        self.n += int(ns.size)
        self.total += int(ns.sum()) * 1e-3
        if lo < self.lo:  # noqa: PLR1730
            self.lo = lo
        if hi > self.hi:  # noqa: PLR1730
            self.hi = hi
        if _FINE_NS <= mn and mx < _TABLE_NS:    # the usual case: task times
            return _CELLS_ARR[ns >> _CELL_SHIFT]
        bins = np.empty(ns.size, dtype=np.intp)
        cell = (ns >= _FINE_NS) & (ns < _TABLE_NS)
        fine = (ns >= 0) & (ns < _FINE_NS)
        bins[cell] = _CELLS_ARR[ns[cell] >> _CELL_SHIFT]
        bins[fine] = _FINE_ARR[ns[fine]]
        for i in np.flatnonzero(~(cell | fine)).tolist():
            bins[i] = _bin_of_us(int(ns[i]) * 1e-3)
        return bins

    def add_bin_counts(self, tally: np.ndarray) -> None:
        """Add per-bin counts (length ``_NBINS``) to ``counts``; n and the moments not touched."""
        self.counts[:] = (tally + np.array(self.counts, dtype=np.int64)).tolist()

    def merge(self, other: Histogram) -> None:
        for i, c in enumerate(other.counts):
            self.counts[i] += c
        self.n += other.n
        self.total += other.total
        self.lo = min(self.lo, other.lo)
        self.hi = max(self.hi, other.hi)

    def percentile(self, p: float) -> float:
        """The p-th percentile (0..100), geometric interpolation inside its bin, clipped to [min, max]."""
        if self.n == 0:
            return math.nan
        rank = p / 100.0 * self.n
        acc = 0
        for i, c in enumerate(self.counts):
            if c and acc + c >= rank:
                if i == 0:
                    return self.lo
                lo_edge = _edge_us(i - 1)
                frac = (rank - acc) / c
                value = lo_edge * (10.0 ** (frac / _BINS_PER_DECADE))
                return min(max(value, self.lo), self.hi)
            acc += c
        return self.hi

    def summary(self) -> Summary:
        if self.n == 0:
            nan = math.nan
            return Summary(0, nan, nan, nan, nan, nan, nan)
        return Summary(self.n, self.lo, self.percentile(50), self.percentile(99),
                       self.percentile(99.9), self.hi, self.total / self.n)

    def to_dict(self) -> dict:
        """The state as JSON-able data, sparse bin counts (the log's and the bench's format)."""
        return {"n": self.n, "total": self.total, "lo": self.lo if self.n else None,
                "hi": self.hi if self.n else None,
                "bins": {str(i): c for i, c in enumerate(self.counts) if c}}

    @classmethod
    def from_dict(cls, d: dict) -> Histogram:
        h = cls()
        h.n, h.total = int(d["n"]), float(d["total"])
        if h.n:
            h.lo, h.hi = float(d["lo"]), float(d["hi"])
        for i, c in d["bins"].items():
            if not 0 <= int(i) < _NBINS:
                raise ValueError(f"histogram bin {i} outside the layout")
            h.counts[int(i)] = int(c)
        return h

    @classmethod
    def from_counts(cls, counts, lo: float, hi: float, total: float = math.nan) -> Histogram:
        """A histogram of this layout from its bin counts (e.g. sums of others' counts)."""
        if len(counts) != _NBINS:
            raise ValueError(f"{len(counts)} bin counts, the layout has {_NBINS}")
        h = cls()
        h.counts = [int(c) for c in counts]
        h.n = sum(h.counts)
        h.total, h.lo, h.hi = float(total), float(lo), float(hi)
        return h

    def bins(self) -> tuple[list[float], list[int]]:
        """(upper edges in us, counts) of the non-empty range, for plots."""
        nz = [i for i, c in enumerate(self.counts) if c]
        if not nz:
            return [], []
        r = range(nz[0], nz[-1] + 1)
        return [_edge_us(max(i, 1)) for i in r], [self.counts[i] for i in r]


class SampleBatch:
    """Integer durations (ns) of several series, one row per cycle, kept raw where they are
    measured and folded into their ``Histogram``s later, a series at a time.

    For a loop whose cycle should not pay for its own statistics: the cycle stores a row
    into ``rows`` (a preallocated ``array('q')``: slot ``base`` the mask of the series sampled
    this row, bit j for series j, slots ``base + 1 + j`` the samples) and moves ``base`` on
    by ``stride``; when ``base`` reaches ``capacity * stride`` it calls ``full()`` and goes on
    in the other array it returns. ``fold_step()`` (while ``pending``) then folds one series
    of the full array, with numpy on a view of it (no conversion), wherever the loop has
    slack: the histogram's n, total, min and max at once, its bin counts into an
    accumulator that ``flush(base)`` adds to the histograms, after folding everything, the
    partial array included. The histograms are complete after ``flush`` (their counts lag
    until then). Constant memory: two arrays and the accumulator.
    """

    __slots__ = ("_acc", "_arrays", "_current", "_fold_all", "_fold_next", "_fold_view", "_views",
                 "capacity", "first_row", "histograms", "pending", "rows", "stride")

    def __init__(self, histograms, capacity: int = 512):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.histograms = tuple(histograms)
        self.stride = 1 + len(self.histograms)
        self.capacity = int(capacity)
        self._arrays = [array.array("q", bytes(8 * self.capacity * self.stride)) for _ in range(2)]
        self._views = [np.frombuffer(a, dtype=np.int64).reshape(self.capacity, self.stride)
                       for a in self._arrays]
        self._acc = np.zeros((len(self.histograms), _NBINS), dtype=np.int64)
        self._current = 0               # rows is _arrays[_current]
        self.rows = self._arrays[0]
        self.pending = False
        self._fold_view = self._fold_all = None
        self._fold_next = 0
        # The first row ever stored (mask, then the series' samples), kept when its array is
        # folded: the first cycle's times against the run's percentiles.
        self.first_row: tuple[int, ...] | None = None

    def full(self) -> array.array:
        """The current array is full: schedule it for folding, return the other one. (What
        the slack did not fold of the one before is folded first, here.)"""
        self._finish()
        i = self._current
        view, fresh = self._views[i][:self.capacity], self._arrays[1 - i]
        if self.first_row is None:
            self.first_row = tuple(int(v) for v in view[0])
        # The new state in one statement, no call inside it: a signal handler that raises
        # (Ctrl-C) cannot leave the array both scheduled and current, to be folded twice.
        self._fold_view, self._fold_next, self._fold_all, self.rows, self._current, self.pending = (
            view, 0, None, fresh, 1 - i, bool(self.histograms))
        return fresh

    def fold_step(self) -> None:
        """Fold the next series of the scheduled array (nothing when none is pending)."""
        if not self.pending:
            return
        rows, j = self._fold_view, self._fold_next
        if self._fold_all is None:      # the series sampled in every row: no selection needed
            self._fold_all = int(np.bitwise_and.reduce(rows[:, 0])) if len(rows) else 0
        all_rows = self._fold_all
        # On to the next series before this one reaches its histogram: interrupted halfway
        # (Ctrl-C), a series is lost in part rather than counted twice by the final flush.
        self._fold_next = j + 1
        if self._fold_next == len(self.histograms):
            self.pending = False
            self._fold_view = self._fold_all = None
        bit = 1 << j
        col = rows[:, 1 + j] if all_rows & bit else rows[rows[:, 0] & bit != 0, 1 + j]
        if col.size:
            self._acc[j] += np.bincount(self.histograms[j]._add_moments_many_ns(col), minlength=_NBINS)

    def flush(self, base: int) -> None:
        """Fold everything: what is pending, and the first ``base // stride`` rows of ``rows``;
        then the accumulated bin counts go into the histograms."""
        self._finish()
        if base:
            if self.first_row is None:
                self.first_row = tuple(int(v) for v in self._views[self._current][0])
            self._schedule(self._views[self._current], base // self.stride)
            self._finish()
        for h, tally in zip(self.histograms, self._acc):
            h.add_bin_counts(tally)
        self._acc[:] = 0

    def _schedule(self, view: np.ndarray, n: int) -> None:
        self._fold_view, self._fold_next, self._fold_all = view[:n], 0, None
        self.pending = bool(self.histograms)

    def _finish(self) -> None:
        while self.pending:
            self.fold_step()
