"""Histogram.to_dict / from_dict: the one serialised form (MCAP run summary, bench baseline)."""

import json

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
