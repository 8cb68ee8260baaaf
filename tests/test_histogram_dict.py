"""Histogram: the one serialised form (to_dict / from_dict: MCAP run summary, bench baseline), add_ns."""

import json
import random

import pytest

from rtcore.runtime.timing import Histogram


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
    from rtcore.runtime import timing as T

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


def _values(seed):
    import numpy as np

    rng = np.random.default_rng(seed)
    return np.concatenate([
        rng.integers(-5_000, 5_000, 300),                       # negative, 0 and the fine table
        rng.integers(0, 1 << 21, 3_000),                        # the cell table and past it
        rng.lognormal(11.0, 1.5, 1_000).astype(np.int64),       # us .. s
        np.array([0, 4095, 4096, (1 << 20) - 1, 1 << 20, 10**12, 10**15]),
    ]).astype(np.int64)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_add_many_ns_is_add_ns_of_each(seed):
    v = _values(seed)
    one, many = Histogram(), Histogram()
    for x in v.tolist():
        one.add_ns(x)
    for part in (v[:1000], v[1000:1001], v[1001:1001], v[1001:]):
        many.add_many_ns(part)
    assert many.counts == one.counts
    assert (many.n, many.lo, many.hi) == (one.n, one.lo, one.hi)
    assert many.total == pytest.approx(one.total, rel=1e-12)
    assert many.total == pytest.approx(int(v.sum()) * 1e-3, rel=1e-15)   # exact sums per call


@pytest.mark.parametrize("capacity, rows", [(1, 7), (3, 10), (512, 1300), (512, 511)])
def test_sample_batch_folds_every_row_into_its_series(capacity, rows):
    """A scripted loop: rows where some series have no sample, fold steps at odd times."""
    import numpy as np

    from rtcore.runtime.timing import SampleBatch

    rng = np.random.default_rng(capacity + rows)
    series = 4
    samples = rng.integers(0, 2_000_000, (rows, series))
    present = rng.random((rows, series)) < 0.7
    batched = [Histogram() for _ in range(series)]
    batch = SampleBatch(batched, capacity=capacity)
    buf, base = batch.rows, 0
    for r in range(rows):
        mask = 0
        for j in range(series):
            if present[r, j]:
                buf[base + 1 + j] = int(samples[r, j])
                mask |= 1 << j
            else:
                buf[base + 1 + j] = -1        # a stale value the mask must hide
        buf[base] = mask
        base += batch.stride
        if base == batch.capacity * batch.stride:
            buf, base = batch.full(), 0
        if r % 3 == 0:
            batch.fold_step()
    batch.flush(base)
    assert not batch.pending
    for j, h in enumerate(batched):
        want = Histogram()
        for x in samples[present[:, j], j].tolist():
            want.add_ns(x)
        assert h.counts == want.counts and h.n == want.n == int(present[:, j].sum())
        assert (h.lo, h.hi) == (want.lo, want.hi)
