"""Histogram: the one serialised form (to_dict / from_dict: MCAP run summary, bench baseline), add_ns."""

import json
import random

import pytest

from rtcore.timing import Histogram


def test_round_trip_keeps_every_statistic():
    h = Histogram()
    for us in (0.005, 1.0, 3.3, 3.3, 47.0, 1200.0, 5e6):
        h.add(us)
    g = Histogram.from_dict(json.loads(json.dumps(h.to_dict())))
    assert g.counts == h.counts and (g.n, g.total, g.lo, g.hi) == (h.n, h.total, h.lo, h.hi)
    assert g.summary() == h.summary()
    empty = Histogram.from_dict(Histogram().to_dict())
    assert empty.n == 0 and sum(empty.counts) == 0


def test_a_bin_outside_the_layout_is_refused():
    with pytest.raises(ValueError, match="outside the layout"):
        Histogram.from_dict({"n": 1, "total": 1.0, "lo": 1.0, "hi": 1.0, "bins": {"100000": 1}})


def test_add_ns_bins_as_add_does():
    from rtcore import timing as T

    # The lookup tables are the scalar formula, entry by entry.
    assert T._FINE == [T._bin_of_us(ns * 1e-3) for ns in range(T._FINE_NS)]
    assert T._CELLS == [T._bin_of_us((c << T._CELL_SHIFT) * 1e-3)
                        for c in range(T._TABLE_NS >> T._CELL_SHIFT)]
    rng = random.Random(7)
    values = [0, 1, 4095, 4096, 999_999, 1_000_000, T._TABLE_NS - 1, T._TABLE_NS, 10**10, -3]
    values += [int(10 ** rng.uniform(0, 8)) for _ in range(20_000)]
    a, b = Histogram(), Histogram()
    for ns in values:
        a.add(ns * 1e-3)
        b.add_ns(ns)
    assert (a.n, a.lo, a.hi) == (b.n, b.lo, b.hi) and a.total == pytest.approx(b.total)
    # A value at most 16 ns above a bin edge may land one bin low: never more than that.
    moved = sum(abs(x - y) for x, y in zip(a.counts, b.counts))
    assert moved <= 0.01 * len(values)
    for ns in (999_999, 1_000_000, 1_000_015):   # the 1000-us edge (count_over's) stays exact
        x, y = Histogram(), Histogram()
        x.add(ns * 1e-3)
        y.add_ns(ns)
        assert x.counts == y.counts
