"""The record row is filled by column name: compile_row checks its table against the layout."""

from __future__ import annotations

import pytest

from rtcore.records import BASE_COLUMNS, RecordLayout, compile_row


class Box:
    def __init__(self, **kw):
        self.__dict__.update(kw)


def _layout():
    return RecordLayout(("a", "b"))


def _sources(layout):
    # Every base column from one attribute of `x` named as the column, the tasks from a pair.
    return [*((c, f"x.{c}") for c in BASE_COLUMNS), (("a_us", "b_us"), "*t")]


def test_the_row_follows_the_layout_whatever_the_order_of_the_table():
    layout = _layout()
    x = Box(**{c: float(i) for i, c in enumerate(BASE_COLUMNS)})
    sources = _sources(layout)
    forwards = compile_row(layout, sources, ("x", "t"))
    backwards = compile_row(layout, sources[::-1], ("x", "t"))
    want = (*(float(i) for i in range(len(BASE_COLUMNS))), 7.0, 8.0)
    assert forwards(x, (7.0, 8.0)) == backwards(x, (7.0, 8.0)) == want
    assert len(want) == layout.width


def test_a_table_that_misses_or_repeats_a_column_is_refused():
    layout = _layout()
    sources = _sources(layout)
    with pytest.raises(ValueError, match=r"never filled \['mode'\]"):
        compile_row(layout, [s for s in sources if s[0] != "mode"], ("x", "t"))
    with pytest.raises(ValueError, match=r"filled twice \['mode'\]"):
        compile_row(layout, [*sources, ("mode", "0")], ("x", "t"))
    with pytest.raises(ValueError, match="unknown columns"):
        compile_row(layout, [*sources, ("eta2_rad_s2", "0")], ("x", "t"))


def test_a_group_must_stand_together_and_be_starred():
    layout = _layout()
    base = [s for s in _sources(layout) if s[0] not in ("seq", "t_s", "mode")]
    with pytest.raises(ValueError, match="not adjacent"):
        compile_row(layout, [*base, (("seq", "mode"), "*x.p"), ("t_s", "0")], ("x", "t"))
    with pytest.raises(ValueError, match="starred"):
        compile_row(layout, [*base, (("seq", "t_s"), "x.p"), ("mode", "0")], ("x", "t"))


def test_the_loop_fills_every_column_of_its_layout(cfg):
    # The loop compiles its table when it is built: a column added to the layout without a
    # source fails there, not in a run.
    from rtcore.cli.wiring import load_scenario, run_sim

    run = run_sim(cfg, load_scenario("ideal"), duration_s=0.05)
    rows = run.rows
    assert rows.shape == (50, run.loop.layout.width)
    lay = run.loop.layout
    assert (lay.col(rows, "seq") == range(50)).all()
    assert (lay.pair(rows, "q", "ref_rad")[:, 0] == run.loop.trajectory.q[:50, 0]).all()
