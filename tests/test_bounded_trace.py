"""Constant memory for any duration (issue 23): the BoundedTrace sink keeps at most its
``keep_rows`` rows, thinned uniformly over the run, and folds every row into the run's
figures as the run goes; a run longer than it keeps reports the same figures as the same run
recorded whole (TraceBuffer), and says what it kept; the bench's in-memory recording is one."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rtcore.records import BoundedTrace, RecordLayout, TraceBuffer

LAYOUT = RecordLayout(("a", "b"))


class Collect:
    """A fold that keeps what it is given (the oracle: every row, once, in order)."""

    def __init__(self):
        self.batches = []

    def add_rows(self, rows):
        self.batches.append(rows.copy())

    @property
    def rows(self):
        return np.concatenate(self.batches) if self.batches else np.zeros((0, LAYOUT.width))


def _row(i: int) -> tuple:
    return (float(i),) * LAYOUT.width


@pytest.mark.parametrize("n", [0, 1, 7, 8, 9, 100, 1000, 4097])
def test_kept_rows_are_every_nth_of_all_put_and_the_folds_see_each_once(n):
    fold = Collect()
    tr = BoundedTrace(LAYOUT, keep_rows=8, pending_rows=5, step_rows=3, folds=[fold])
    for i in range(n):
        tr.put(_row(i))
        if i % 4 == 0:
            tr.fold_step()
    kept = tr.view()[:, 0]
    assert tr.count == n
    assert fold.rows[:, 0].tolist() == list(range(n))
    every = tr.every
    assert kept.tolist() == list(range(0, n, every))
    assert len(kept) <= 8
    # The thinning is no coarser than it must be: at half the stride it would not fit.
    assert every == 1 or len(range(0, n, every // 2)) > 8
    assert tr.complete == (every == 1)
    d = tr.describe()
    assert (d["cycles"], d["kept_cycles"], d["every_nth_cycle"]) == (n, len(kept), every)


def test_row_at_gives_a_kept_row_by_its_index_and_none_otherwise():
    tr = BoundedTrace(LAYOUT, keep_rows=4)
    for i in range(10):
        tr.put(_row(i))
    assert tr.every == 4
    assert tr.row_at(8)[0] == 8.0 and tr.row_at(4)[0] == 4.0
    assert tr.row_at(5) is None and tr.row_at(10) is None and tr.row_at(-1) is None


def test_a_full_ring_is_folded_by_put_and_counted():
    fold = Collect()
    tr = BoundedTrace(LAYOUT, pending_rows=4, step_rows=2, folds=[fold])
    for i in range(9):
        tr.put(_row(i))          # nobody calls fold_step: the ring fills
    assert tr.forced_folds > 0
    assert tr.view()[:, 0].tolist() == list(range(9)) == fold.rows[:, 0].tolist()


def test_fold_step_waits_for_a_whole_step():
    fold = Collect()
    tr = BoundedTrace(LAYOUT, pending_rows=16, step_rows=4, folds=[fold])
    for i in range(3):
        tr.put(_row(i))
    assert tr.fold_step() is False and fold.batches == []
    tr.put(_row(3))
    assert tr.fold_step() is True and fold.rows[:, 0].tolist() == [0, 1, 2, 3]


def test_memory_does_not_grow_with_the_planned_length():
    tr = BoundedTrace(LAYOUT, 10 ** 9)          # a 1e6-s run at 1 kHz: TraceBuffer would need 400 GB
    assert tr._kept.nbytes + tr._ring.nbytes < 40 * 2 ** 20
    with pytest.raises(MemoryError):
        TraceBuffer(LAYOUT, 10 ** 9)


def test_tracking_figures_fold_in_any_split_as_over_the_whole_trace(cfg):
    from rtcore.analysis.metrics import TrackingFigures, summary
    from rtcore.cli.wiring import load_scenario, run_sim

    run = run_sim(cfg, load_scenario("paper-fault"), duration_s=5.0, make_sink=TraceBuffer)
    rows, lay = run.rows, run.loop.layout
    whole = summary(rows, lay, cfg.control.tolerance_rad)
    # The definition it replaces, written out (e = q_r - q_true; rms by numpy's mean).
    e = lay.pair(rows, "q", "ref_rad") - lay.pair(rows, "q", "true_rad")
    assert whole["max_abs_error_rad"] == np.abs(e).max(axis=0).tolist()
    assert whole["rms_error_rad"] == np.sqrt((e ** 2).mean(axis=0)).tolist()
    assert whole["cycles_outside_tolerance"] == int((np.abs(e) > cfg.control.tolerance_rad).any(axis=1).sum())
    for split in (1, 7, 333, 4096):
        f = TrackingFigures(lay.columns, cfg.control.tolerance_rad)
        for i in range(0, len(rows), split):
            f.add_rows(rows[i:i + split])
        got = f.result()
        assert got["rms_error_rad"] == pytest.approx(whole["rms_error_rad"], rel=1e-12)
        assert {k: v for k, v in got.items() if k != "rms_error_rad"} == \
               {k: v for k, v in whole.items() if k != "rms_error_rad"}


def test_the_largest_error_of_the_last_rows_in_any_split(cfg):
    from rtcore.analysis.metrics import TrackingFigures, tracking_error
    from rtcore.cli.wiring import load_scenario, run_sim

    run = run_sim(cfg, load_scenario("paper-fault"), duration_s=5.0, make_sink=TraceBuffer)
    rows, lay = run.rows, run.loop.layout
    abs_e = np.abs(tracking_error(rows, lay))
    for split in (1, 333, 512, 5000):
        f = TrackingFigures(lay.columns, cfg.control.tolerance_rad, tail_rows=700)
        for i in range(0, 2000, split):
            f.add_rows(rows[i:min(i + split, 2000)])
        f.keep_tail(1500)          # a longer work cycle from here: the 700 rows kept stay
        for i in range(2000, len(rows), split):
            f.add_rows(rows[i:i + split])
        for n in (1, 699, 700, 1500):
            assert f.last_rows_max_rad(n) == abs_e[-n:].max(axis=0).tolist(), (split, n)
        assert f.last_rows_max_rad(1501) is None
    g = TrackingFigures(lay.columns, (1, 1), tail_rows=700).add_rows(rows[:300])
    assert g.last_rows_max_rad(700) == abs_e[:300].max(axis=0).tolist()      # shorter than a cycle: all
    assert TrackingFigures(lay.columns, (1, 1), tail_rows=700).last_rows_max_rad(700) is None


def _report_figures(report: dict) -> dict:
    drop = {"wall_time_s", "realtime_factor", "timing", "cycle_compute_us", "between_cycles_us",
            "overrun_cycles", "swap_cycle_task_us", "trace", "rms_error_rad", "replanning"}
    return {k: v for k, v in report.items() if k not in drop}


@pytest.mark.parametrize("scenario", ["paper-fault", "derating"])
def test_a_run_longer_than_its_trace_reports_what_the_whole_trace_reports(cfg, scenario):
    from rtcore.cli.report import sim_report
    from rtcore.cli.wiring import load_scenario, planned_trajectory, run_sim

    sc = load_scenario(scenario)
    traj, kp, kv = planned_trajectory(cfg, sc)
    whole = run_sim(cfg, sc, trajectory=traj, kp=kp, kv=kv, make_sink=TraceBuffer)
    small = run_sim(cfg, sc, trajectory=traj, kp=kp, kv=kv,
                    make_sink=lambda layout, cycles: BoundedTrace(layout, cycles, keep_rows=1000))
    assert len(whole.rows) == round(sc.duration_s * cfg.timing.rate_hz)
    assert not small.trace.complete and len(small.rows) <= 1000
    same = [i for i, c in enumerate(whole.loop.layout.columns)     # not the timing
            if not c.endswith("_us") and c != "overrun_mask"]
    assert np.array_equal(small.rows[:, same], whole.rows[::small.trace.every, same], equal_nan=True)
    a, b = sim_report(whole), sim_report(small)
    assert _report_figures(a) == _report_figures(b)
    assert b["rms_error_rad"] == pytest.approx(a["rms_error_rad"], rel=1e-12)
    assert set(a["timing"]) == set(b["timing"])
    assert b["trace"] == {"cycles": len(whole.rows), "kept_cycles": len(small.rows),
                          "every_nth_cycle": small.trace.every, "complete": False, "keep_rows": 1000}
    assert "trace" not in a


def test_sim_says_what_its_trace_kept(monkeypatch, tmp_path, capsys):
    import rtcore.records
    from rtcore.cli.main import main

    monkeypatch.setattr(rtcore.records, "TRACE_KEEP_ROWS", 256)
    png = tmp_path / "t.png"
    assert main(["sim", "--duration", "1.5", "--json", "--plot", str(png)]) == 0
    out = capsys.readouterr()
    r = json.loads(out.out)
    assert r["cycles"] == 1500 and r["trace"]["every_nth_cycle"] == 8 and r["trace"]["kept_cycles"] == 188
    assert out.err.strip().splitlines() == [(
        "rtcore sim: the run's 1500 cycles are more than the 256 a trace keeps: its plot shows every 8th "
        "cycle (188 kept); every figure is of all the cycles")]
    assert png.stat().st_size > 0
    assert main(["sim", "--duration", "0.2", "--json"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["trace"]["complete"] is True and out.err == ""


def test_the_daemon_folds_its_trace_in_the_slack(monkeypatch, capsys):
    import rtcore.records
    from rtcore.cli.main import main

    monkeypatch.setattr(rtcore.records, "TRACE_KEEP_ROWS", 64)
    assert main(["run", "--sim-plant", "--scenario", "nominal", "--duration", "0.5", "--json",
                 "--status-interval", "0"]) == 0
    out = capsys.readouterr()
    r = json.loads(out.out)
    assert r["trace"]["cycles"] == 500 and r["trace"]["every_nth_cycle"] == 8
    assert r["cycles"] >= 500 and r["max_abs_error_rad"][0] > 0
    assert "more than the 64 a trace keeps" in out.err


def test_replay_compares_every_cycle_without_keeping_the_replayed_trace(tmp_path, capsys):
    from rtcore.cli.main import main

    log = tmp_path / "run.mcap"
    assert main(["sim", "--scenario", "paper-fault", "--duration", "5", "--log", str(log)]) == 0
    capsys.readouterr()
    assert main(["replay", str(log), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["identical"] is True and r["cycles"] == r["recorded_cycles"] == 5000
    assert r["recorded"] == r["replayed"] and r["replayed"]["first_alarm_t_s"] is not None
    assert r["max_abs_torque_diff_nm"] == 0.0 and r["rms_torque_diff_nm"] == [0.0, 0.0]


def test_bench_without_the_log_package_records_into_a_bounded_trace(capsys, monkeypatch):
    """Without rtcore/log/ the bench records in memory, into the BoundedTrace that sim and run
    use (at most TRACE_KEEP_ROWS rows kept for any --duration), every row put."""
    import importlib.util

    from rtcore.cli.main import main
    from rtcore.records import TRACE_KEEP_ROWS

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "rtcore.log.writer" else find_spec(name, *a))
    assert main(["bench", "--json", "--duration", "0.2", "--baseline", "none", "--no-lockstep"]) == 0
    r = json.loads(capsys.readouterr().out)
    rec = r["recording"]
    assert rec["recorder"] == "BoundedTrace (in memory)" and rec["dropped"] == 0
    assert rec["trace"]["cycles"] == rec["rows"] == r["cycles"] > 0
    assert rec["trace"]["complete"] and rec["trace"]["keep_rows"] <= TRACE_KEEP_ROWS
