"""rtcore bench: the cyclictest parser, the baselines, the report's shape and the CLI's errors.

The benchmark runs here for fractions of a second, to check the wiring and the report;
no test asserts a latency or a compute time (docs/results.md reports those, measured).
"""

import contextlib
import gc
import math
import random
import shutil
import time

import numpy as np
import pytest

from rtcore.cli import main as cli
from rtcore.cli.bench_baseline import BaselineProcess, choose_baseline, other_cpus, parse_cyclictest
from rtcore.config import RealtimeConfig
from tests import strict_json

FIGURES = {"min", "median", "p99", "p999", "max"}
BIN = 10 ** (1 / 40) - 1           # the Histogram's bin width (relative)

# `cyclictest -q -h 7` as rt-tests 2.4 prints it (one thread), trimmed to 7 us of range.
CYCLICTEST_OUT = """\
# /dev/cpu_dma_latency set to 0us
# Histogram
000000 000000
000001 000000
000002 000003
000003 000010
000004 000005
000005 000000
000006 000001
# Total: 000000020
# Min Latencies: 00002
# Avg Latencies: 00003
# Max Latencies: 00250
# Histogram Overflows: 00001
# Histogram Overflow at cycle number:
# Thread 0: 00017
"""


def test_cyclictest_histogram_is_parsed_with_its_overflows():
    h, note = parse_cyclictest(CYCLICTEST_OUT, hist_max_us=7)
    # Row v holds latencies in [v, v + 1) us (cyclictest truncates); the overflow is > 7 us.
    samples = np.array([2.5] * 3 + [3.5] * 10 + [4.5] * 5 + [6.5] + [7.0])
    assert h.n == 20 and h.lo == 2.5 and h.hi == 250.0
    assert h.total == pytest.approx(samples.sum())
    for p in (50, 90, 95):
        assert h.percentile(p) == pytest.approx(np.percentile(samples, p, method="inverted_cdf"),
                                                rel=BIN)
    assert h.summary().max == 250.0
    assert "1 samples over 7 us" in note


def test_cyclictest_threads_are_summed_and_garbage_is_an_error():
    text = "# Histogram\n000003 000002 000001\n000004 000000 000004\n# Histogram Overflows: 00000 00000\n"
    h, note = parse_cyclictest(text, hist_max_us=10)
    assert h.n == 7 and note == ""
    assert h.lo == 3.5 and h.hi == 4.5
    with pytest.raises(ValueError, match="no histogram"):
        parse_cyclictest("cyclictest: unable to set priority\n")


def test_baseline_choice_and_cpus():
    assert choose_baseline("none") is None
    assert choose_baseline("python") == "python"
    assert choose_baseline("auto") == ("cyclictest" if shutil.which("cyclictest") else "python")
    import os

    allowed = sorted(os.sched_getaffinity(0))
    assert other_cpus(()) == ()
    if len(allowed) > 1:
        assert other_cpus((allowed[0],)) == tuple(allowed[1:])
    assert other_cpus(tuple(allowed)) == tuple(allowed)      # no other CPU: the same ones


def test_python_baseline_runs_in_a_subprocess_and_reports_its_histogram():
    b = BaselineProcess("python", 0.2, 1_000_000, 150.0, RealtimeConfig(), ())
    b.start()
    base = b.finish(timeout_s=60)
    assert base.error == ""
    assert 1 <= base.wake_latency_us.n <= 200
    assert base.wake_latency_us.lo >= 0.0
    assert {i["name"] for i in base.realtime} >= {"sched_fifo", "gc_disable"}
    assert "deadline misses" in base.detail


@pytest.mark.skipif(shutil.which("cyclictest") is None, reason="cyclictest (rt-tests) not installed")
def test_cyclictest_baseline_runs_and_parses():
    b = BaselineProcess("cyclictest", 1.0, 1_000_000, 150.0, RealtimeConfig(), ())
    b.start()
    base = b.finish(timeout_s=60)
    assert base.error == "", base.error
    assert 100 <= base.wake_latency_us.n <= 1000
    assert base.as_dict()["command"].split()[1:3] == ["-q", "-i"]


@pytest.fixture(autouse=True)
def no_safe_stop_on_a_busy_machine(monkeypatch):
    """These tests check the wiring and the report; a loaded test machine must not end a run
    with DEADLINE_MISSES (the policy itself is tested on the fake clock)."""
    import dataclasses

    from rtcore.cli import bench_cmd
    from rtcore.config import load_config

    def load(path=None):
        cfg = load_config(path)
        return dataclasses.replace(cfg, timing=dataclasses.replace(cfg.timing,
                                                                   max_consecutive_misses=10**6))

    monkeypatch.setattr(bench_cmd, "load_config", load)


def _bench_json(capsys, *argv):
    rc = cli.main(["bench", "--json", *argv])
    out = capsys.readouterr()
    return rc, strict_json.loads(out.out), out.err


def test_bench_report_has_every_figure(capsys, tmp_path):
    png = tmp_path / "bench.png"
    rc, r, err = _bench_json(capsys, "--duration", "0.4", "--baseline", "python", "--plot", str(png))
    assert rc == 0 and r["stop_reason"] == "completed"
    assert 1 <= r["cycles"] <= 400 and r["cycles"] + r["skipped_periods"] == 400
    for key in ("wake_latency_us", "response_time_us", "cycle_compute_us"):
        assert FIGURES <= set(r[key]) and r[key]["count"] == r["cycles"]
        assert r[key]["min"] <= r[key]["median"] <= r[key]["p99"] <= r[key]["p999"] <= r[key]["max"]
    assert {"read", "estimate", "control", "write", "record"} <= set(r["tasks"])
    # The sim backend's plant after every cycle but the last, outside the cycle compute.
    assert FIGURES <= set(r["between_cycles_us"]) and r["between_cycles_us"]["count"] == r["cycles"] - 1
    # Fewer than 512 cycles: no batch filled, its rows were folded when the run ended (untimed).
    assert FIGURES <= set(r["accounting_us"]) and r["accounting_us"]["count"] == 0
    for t in r["tasks"].values():
        assert FIGURES <= set(t) and "budget_us" in t and "overruns" in t
    assert r["baseline"]["name"] == "python" and FIGURES <= set(r["baseline"]["wake_latency_us"])
    assert isinstance(r["deadline_misses"], int)
    assert r["detection"] == {"armed_at_s": None, "rows_without_baseline": 0, "alarm_time_s": None,
                              "reconfigured_at_s": None, "scenario_faults": 0,
                              "false_alarm": False}          # nominal, 0.4 s
    assert r["alarm_cycle"] is None and r["supervisor_cycles"] == []     # no decision: the fields say so
    assert 0 <= r["wake_later_than_period"] <= r["deadline_misses"] + r["cycles"]
    assert 0 <= r["baseline"]["wake_later_than_period"] <= r["baseline"]["wake_latency_us"]["count"]
    assert {i["name"] for i in r["realtime"]} >= {"sched_fifo", "affinity", "mlockall", "timer_slack",
                                                  "cpu_dma_latency", "gc_freeze", "gc_disable"}
    assert all(i["grant"] in ("granted", "refused", "not requested", "unavailable") for i in r["realtime"])
    assert {"kernel", "cpu_model", "python"} <= set(r["machine"]) and r["date"]
    assert r["recording"]["on"] and r["recording"]["recorder"]
    assert r["recording"]["rows"] == r["cycles"] - r["recording"]["dropped"]
    assert not math.isnan(r["load"]["cpu_busy_pct"])
    ref = r["cpu_reference_us"]
    assert ref["before"] > 0 and ref["after"] > 0
    assert r["cycle_compute_per_reference"] == pytest.approx(
        r["cycle_compute_us"]["median"] / (0.5 * (ref["before"] + ref["after"])), rel=0.07)
    lk = r["lockstep_reference"]                      # the same cycles, back to back, before and after
    assert lk["cycles"] == 800 and lk["cycle_compute_us"]["count"] == 800
    assert set(lk["tasks"]) == set(r["tasks"]) and lk["recorder"].startswith("TraceBuffer")
    lo, hi = sorted((lk["median_before_us"], lk["median_after_us"]))
    assert lo * 0.94 <= lk["cycle_compute_us"]["median"] <= hi * 1.06   # the pooled median lies between
    assert r["compute_wall_to_lockstep"] == pytest.approx(
        r["cycle_compute_us"]["median"] / lk["cycle_compute_us"]["median"])
    assert png.stat().st_size > 10_000
    assert "realtime sched_fifo" in err               # the set-up is shown at the start


def test_bench_without_recording_or_baseline(capsys):
    rc, r, _ = _bench_json(capsys, "--duration", "0.2", "--no-log", "--baseline", "none", "--no-lockstep")
    assert rc == 0 and r["recording"] == {"on": False, "recorder": "off", "rows": 0, "dropped": 0}
    assert r["baseline"] is None and "wake_p99_ratio" not in r
    assert r["lockstep_reference"] is None and r["compute_wall_to_lockstep"] is None


def test_bench_summary_is_printed(capsys):
    assert cli.main(["bench", "--duration", "0.2", "--no-log", "--baseline", "none"]) == 0
    out = capsys.readouterr().out
    assert "wake-up latency" in out and "cycle compute" in out and "deadline misses" in out
    assert "back to back" in out


@pytest.mark.parametrize("argv", [["--duration", "0"], ["--duration", "abc"], ["--backend", "bogus"]])
def test_bad_arguments_exit_2(argv, capsys):
    assert cli.main(["bench", *argv]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_missing_can_backend_is_one_line_exit_2(capsys, monkeypatch):
    from rtcore.drivers import base

    # The CAN backend's module cannot be imported (python-can missing, say).
    monkeypatch.setitem(base.BACKENDS, "can", "rtcore.drivers.can.no_such_backend:create_can_backend")
    rc = cli.main(["bench", "--duration", "0.1", "--backend", "can", "--no-log", "--baseline", "none"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and "--backend can: HAL backend 'can': cannot import rtcore.drivers.can.no_such_backend" in err[0]


def test_the_cycle_makes_no_reference_cycles():
    """gc.disable() in the loop is safe only if the cycle leaves no cyclic garbage behind."""
    from rtcore.cli.wiring import load_scenario, run_sim
    from rtcore.config import load_config

    found = []

    @contextlib.contextmanager
    def collector_off():
        gc.collect()
        gc.disable()
        try:
            yield
        finally:
            found.append(gc.collect())
            gc.enable()

    run = run_sim(load_config(), load_scenario("nominal"), duration_s=2.5, around_run=collector_off)
    assert run.result.cycles == 2500
    assert found == [0]


def test_cpu_reference_times_a_fixed_workload():
    from rtcore.cli.bench_baseline import _reference_workload, cpu_reference_us

    assert _reference_workload() == pytest.approx(1.0001 * sum(math.sin(i * 1e-3) for i in range(1000)))
    t = time.perf_counter()
    us = cpu_reference_us(repeats=21)
    took_us = (time.perf_counter() - t) * 1e6
    assert 0 < us < took_us   # the median of 21 runs is less than all 21 together


def test_count_over_a_bin_edge_is_exact():
    from rtcore.cli.bench import count_over
    from rtcore.runtime.timing import Histogram

    h = Histogram()
    for us in (10.0, 999.0, 1000.5, 1200.0, 5e4, 2e5):
        h.add(us)
    assert count_over(h, 1000.0) == 4
    assert count_over(h, 1e5) == 1
    assert count_over(Histogram(), 1000.0) == 0


def test_spin_and_realtime_overrides(capsys):
    rc, r, _ = _bench_json(capsys, "--duration", "0.2", "--no-log", "--baseline", "none",
                           "--spin-us", "0", "--no-realtime")
    assert rc == 0 and r["spin_us"] == 0.0
    assert {i["grant"] for i in r["realtime"] if i["name"] != "threads"} == {"not requested"}
    # Plain sleeping: every sleep that ran returned after its release.
    assert r["late_sleeps"] == r["sleep_overshoot_us"]["count"]


def test_recording_switch_is_abba_and_attributes_each_cycle():
    from rtcore.cli.bench_compare import RecordingSwitch
    from rtcore.runtime.clock import FakeClock
    from rtcore.runtime.executive import Executive, OverrunPolicy, Task

    assert [RecordingSwitch.is_on(i) for i in range(8)] == [True, False, False, True] * 2
    clock = FakeClock()
    ex = Executive([Task("record", lambda k: None, budget_us=100.0)], 1_000_000, clock, OverrunPolicy(1000.0))
    sw = RecordingSwitch(ex, segment_cycles=3, segments=4)
    for k in range(12):
        ex.wake_latency_ns = 1000 * (k + 1)
        ex.stats.tasks["record"].last_ns = 10_000 if k and RecordingSwitch.is_on((k - 1) // 3) else 500
        assert sw(k) is RecordingSwitch.is_on(k // 3)
    assert [h.n for h in sw.wake_us] == [3, 3, 3, 3]
    assert [(h.lo, h.hi) for h in sw.wake_us] == [(1.0, 3.0), (4.0, 6.0), (7.0, 9.0), (10.0, 12.0)]
    # The record task's time of cycle k-1 goes to cycle k-1's segment: cycles 0-10.
    assert [h.n for h in sw.record_us] == [3, 3, 3, 2]
    assert [(h.lo, h.hi) for h in sw.record_us] == [(10.0, 10.0), (0.5, 0.5), (0.5, 0.5), (10.0, 10.0)]
    assert sw.last_k == 11 and sw.complete_blocks() == [0, 1]
    assert [sw.segment_of(b, on) for b in (0, 1) for on in (True, False)] == [0, 1, 3, 2]


def test_p99_change_interval_brackets_a_known_shift():
    from rtcore.cli.bench_compare import p99_change_interval
    from rtcore.runtime.timing import Histogram

    rng = random.Random(1)
    on, off = [], []
    for _ in range(20):
        a, b = Histogram(), Histogram()
        for _ in range(500):
            x = rng.lognormvariate(3.0, 0.5)
            a.add(1.5 * x)   # "on" is 50 % later throughout
            b.add(x)
        on.append(a)
        off.append(b)
    lo, hi = p99_change_interval(on, off, resamples=300)
    assert lo < 50.0 < hi and hi - lo < 40.0
    lo, hi = p99_change_interval(off, off, resamples=50)
    assert lo == hi == 0.0


def test_segment_p99_median_change_ignores_where_the_stalls_fell():
    from rtcore.cli.bench_compare import segment_p99_median_change

    rng = random.Random(3)
    off = [rng.uniform(0.5, 0.7) for _ in range(40)]
    on = [1.2 * x for x in off]                       # 20 % later in every segment
    for i in (3, 11, 25):
        on[i] = 900.0                                  # host stalls, all in "on" segments
    mid, lo, hi = segment_p99_median_change(on, off, resamples=400)
    assert mid == pytest.approx(20.0, abs=6.0) and lo < 20.0 < hi and hi - lo < 25.0


def test_an_early_stop_leaves_only_complete_blocks_compared():
    from rtcore.cli.bench_compare import RecordingSwitch
    from rtcore.runtime.clock import FakeClock
    from rtcore.runtime.executive import Executive, OverrunPolicy, Task

    ex = Executive([Task("record", lambda k: None, budget_us=100.0)], 1_000_000, FakeClock(), OverrunPolicy(1000.0))
    sw = RecordingSwitch(ex, segment_cycles=10, segments=8)
    for k in [*range(20), *range(24, 47)]:   # 4 periods skipped; the stop in cycle 46
        sw(k)
    # Blocks 0 (cycles 0-19) and 1 (20-39, its first periods skipped) ran to their end; block 2
    # was cut in its first segment, block 3 never began.
    assert sw.complete_blocks() == [0, 1]
    sw(49)                                             # the last cycle of block 2's first segment
    assert sw.complete_blocks() == [0, 1]              # its second segment has no cycle
    sw(59)
    assert sw.complete_blocks() == [0, 1, 2]


def test_recording_switch_times_the_tasks_before_the_record_per_segment():
    from rtcore.cli.bench_compare import RecordingSwitch
    from rtcore.runtime.clock import FakeClock
    from rtcore.runtime.executive import Executive, OverrunPolicy, Task

    tasks = [Task(n, lambda k: None, budget_us=100.0) for n in ("read", "control", "record")]
    ex = Executive(tasks, 1_000_000, FakeClock(), OverrunPolicy(1000.0))
    sw = RecordingSwitch(ex, segment_cycles=10, segments=2)
    st = ex.stats.tasks
    for k in range(20):
        st["read"].last_ns, st["control"].last_ns, st["record"].last_ns = 1000 * (k + 1), 500, 10**6
        sw(k)
    # Segment 0: cycles 0-9, read 1..10 us + control 0.5 us each; the record's time not in it.
    assert sw.before_record_us[0].n == sw.before_record_us[1].n == 10
    assert (sw.before_record_us[0].lo, sw.before_record_us[0].hi) == (1.5, 10.5)
    assert (sw.before_record_us[1].lo, sw.before_record_us[1].hi) == (11.5, 20.5)


def test_compare_recording_interleaves_within_one_run(capsys):
    rc = cli.main(["bench", "--duration", "0.4", "--segment-s", "0.1", "--compare-recording", "--json"])
    out = strict_json.loads(capsys.readouterr().out)
    assert rc == 0 and out["blocks"] == 2
    assert out["on"]["cycles"] + out["off"]["cycles"] == out["cycles"]
    assert out["cycles"] + out["skipped_periods"] == 400
    assert len(out["on"]["segment_wake_p99_us"]) == len(out["off"]["segment_wake_p99_us"]) == 2
    assert out["blocks_compared"] == 2
    # Off, the record task returns at once; on, it builds and puts the row.
    assert out["off"]["record_task_us"]["median"] < out["on"]["record_task_us"]["median"]
    for m in ("on", "off"):                           # the tasks before the record, every cycle
        assert out[m]["compute_before_record_us"]["count"] == out[m]["cycles"]
    lo, hi = out["wake_p99_change_ci95_pct"]
    assert lo <= hi and "wake_p99_change_pct" in out
    lo, hi = out["segment_p99_median_change_ci95_pct"]
    assert lo <= hi and "segment_p99_median_change_pct" in out
    # Every recorded row is one of an "on" segment's cycles.
    assert out["recording"]["dropped"] == 0
    assert cli.main(["bench", "--duration", "0.2", "--compare-recording", "--no-log"]) == 2
    assert cli.main(["bench", "--duration", "0.2", "--segment-s", "0.2", "--compare-recording"]) == 2


def test_cycle_instructions_reads_callgrinds_total():
    from rtcore.tools.cycle_instructions import collected_instructions, main

    err = ("==614== Callgrind, a call-graph generating cache profiler\n"
           "==614== Events    : Ir\n"
           "==614== Collected : 5349521519\n"
           "==614== \n"
           "==614== I   refs:      5,349,521,519\n")
    assert collected_instructions(err) == 5_349_521_519
    with pytest.raises(ValueError, match="Collected"):
        collected_instructions("==1== Events    : Ir\n")
    with pytest.raises(SystemExit):
        main(["--cycles", "500", "500"])


def test_cycle_opcodes_counts_each_cycle_alike():
    # The lockstep cycle is deterministic: a task that takes the same path every cycle
    # (write) executes the same opcodes each time, so twice the cycles count twice as many.
    from rtcore.tools.cycle_opcodes import count_opcodes, main

    four, eight = count_opcodes("nominal", 40, 4), count_opcodes("nominal", 40, 8)
    for c4, c8 in ((four.whole, eight.whole), (four.compute, eight.compute)):
        assert c4["rtcore/control/loop.py:_write"] > 0
        assert c8["rtcore/control/loop.py:_write"] == 2 * c4["rtcore/control/loop.py:_write"]
    assert {"rtcore/control/loop.py:_read", "rtcore/control/loop.py:_control", "sim_plant/model.py:accel_f"} <= set(four.whole)
    # The plant moves between cycles (drivers/sim.py): in the whole cycle, not in its compute.
    assert four.compute["sim_plant/model.py:accel_f"] == 0 < four.whole["sim_plant/model.py:accel_f"]
    assert {"rtcore/control/loop.py:_read", "rtcore/control/loop.py:_record"} <= set(four.compute)
    assert four.compute.total() < four.whole.total()
    with pytest.raises(SystemExit):
        main(["--cycles", "0"])


def test_idle_cost_idles_before_every_piece_in_every_mode():
    from rtcore.tools import idle_cost

    out = idle_cost.measure(gap_us=50.0, rounds=5)
    assert set(out) == {"nn_forward", "plant_accel_f", "model_dynamics_f", "numpy_dot_35x5",
                        "histogram_fold_batch"}
    for modes in out.values():
        assert tuple(modes) == idle_cost.MODES
        assert all(v["samples"] == 5 and v["median_us"] > 0 for v in modes.values())
    # Each idling mode takes at least its gap; back_to_back none.
    calls = []
    t0 = time.perf_counter_ns()
    idle_cost._idle("back_to_back", 10**9)
    for mode in ("spin", "sliced_sleep", "sleep"):
        t1 = time.perf_counter_ns()
        idle_cost._idle(mode, 3_000_000)
        calls.append(time.perf_counter_ns() - t1)
    assert time.perf_counter_ns() - t0 < 10**9 and all(c >= 3_000_000 for c in calls)


def _stats_with(samples_us: dict, budgets_us: dict):
    from rtcore.runtime.executive import ExecutiveStats, TaskStats

    stats = ExecutiveStats({n: TaskStats(n, budgets_us[n]) for n in budgets_us})
    for n, xs in samples_us.items():
        for x in xs:
            stats.tasks[n].time_us.add(x)
    return stats


def test_suggested_budgets_follow_the_measured_percentile():
    from rtcore.cli.bench import suggest_budgets

    rng = np.random.default_rng(7)
    samples = {"read": rng.lognormal(3.0, 0.4, 20_000), "detect": rng.lognormal(4.0, 0.6, 20_000),
               "supervise": []}
    stats = _stats_with(samples, {"read": 150.0, "detect": 80.0, "supervise": 100.0})
    s = suggest_budgets(stats, 1000.0)
    for name in ("read", "detect"):
        got = s["tasks"][name]
        p999 = np.percentile(samples[name], 99.9)       # numpy's, on the raw samples
        assert got["measured_us"] == pytest.approx(p999, rel=2 * BIN)
        # Rounded up to 10 us from p99.9 x 1.25: never below it, less than one step above.
        assert got["budget_us"] % 10 == 0
        assert got["measured_us"] * 1.25 <= got["budget_us"] < got["measured_us"] * 1.25 + 10
        # Measured that way, a budget is overrun in well under 0.1 % of runs.
        assert np.mean(samples[name] > got["budget_us"]) < 1e-3
    assert s["tasks"]["supervise"]["budget_us"] is None          # never ran: no suggestion
    assert s["tasks"]["detect"]["configured_us"] == 80.0
    assert s["sum_us"] == s["tasks"]["read"]["budget_us"] + s["tasks"]["detect"]["budget_us"]
    assert s["fits_period"] == (s["sum_us"] <= 1000.0)
    tight = suggest_budgets(stats, 50.0, margin=1.0, step_us=1.0)
    assert not tight["fits_period"] and tight["rule"] == "p99.9 x 1, rounded up to 1 us"
    with pytest.raises(ValueError):
        suggest_budgets(stats, 1000.0, margin=0.5)


def test_suggested_budgets_block_loads_as_the_config(tmp_path):
    """The printed timing.tasks block, pasted into the config, parses and gives those budgets;
    every / optional are kept, a task without a suggestion keeps its budget."""
    import yaml

    from rtcore.cli.bench import budgets_yaml, suggest_budgets
    from rtcore.config import DEFAULT_CONFIG, load_config

    cfg = load_config()
    names = list(cfg.timing.tasks)
    samples = {n: [10.0 + i] * 100 for i, n in enumerate(names) if n != "supervise"}
    stats = _stats_with({**samples, "supervise": []}, {n: tb.budget_us for n, tb in cfg.timing.tasks.items()})
    s = suggest_budgets(stats, cfg.timing.period_ns / 1000.0)
    block = yaml.safe_load("timing:\n" + budgets_yaml(s, cfg.timing.tasks))["timing"]["tasks"]
    data = yaml.safe_load(DEFAULT_CONFIG.read_text())
    data["timing"]["tasks"] = block
    path = tmp_path / "rtcore.yaml"
    path.write_text(yaml.safe_dump(data))
    thresholds = data["estimator"]["threshold_file"]      # a file beside the config
    (tmp_path / thresholds).write_text((DEFAULT_CONFIG.parent / thresholds).read_text())
    got = load_config(path).timing.tasks
    for n in names:
        want = s["tasks"][n]["budget_us"] or cfg.timing.tasks[n].budget_us
        assert got[n].budget_us == want
        assert (got[n].every, got[n].optional) == (cfg.timing.tasks[n].every, cfg.timing.tasks[n].optional)


def test_bench_prints_budgets_on_request(capsys):
    assert cli.main(["bench", "--duration", "0.2", "--no-log", "--baseline", "none", "--no-lockstep",
                     "--suggest-budgets"]) == 0
    out = capsys.readouterr().out
    assert "budgets measured in this run (p99.9 x 1.25, rounded up to 10 us)" in out
    assert "\ntiming:\n  tasks:\n    read:" in out and "every: 10, optional: true" in out
    assert "note: recording was off" in out
    assert cli.main(["bench", "--duration", "0.2", "--compare-recording", "--suggest-budgets"]) == 2
    assert "not with --compare-recording" in capsys.readouterr().err


def test_summary_says_when_the_estimator_alarmed(capsys):
    from rtcore.cli.bench_cmd import print_summary

    rc, r, _ = _bench_json(capsys, "--duration", "0.2", "--no-log", "--baseline", "none", "--no-lockstep")
    assert rc == 0
    print_summary(r)
    out = capsys.readouterr().out
    assert "fault alarm" not in out and "never armed" in out
    r["detection"].update(armed_at_s=0.1)
    print_summary(r)
    out = capsys.readouterr().out
    assert "fault estimator armed at 0.100 s\n" in out
    r["detection"].update(rows_without_baseline=7)
    print_summary(r)
    assert "armed at 0.100 s; 7 rows of the work cycle, skipped while it learned" in capsys.readouterr().out
    r["detection"].update(alarm_time_s=0.125, false_alarm=True)
    print_summary(r)
    assert "fault alarm at 0.125 s (a FALSE alarm: the robot had no fault then)" in capsys.readouterr().out
    r["detection"].update(alarm_time_s=4.03, false_alarm=False, scenario_faults=1)
    print_summary(r)
    assert "fault alarm at 4.030 s (the scenario's fault)" in capsys.readouterr().out


# --- the alarm cycle: the cycle in which the supervisor triggered ----------------------------

def _paper_fault_run(cfg, duration_s, probe=None):
    from rtcore.cli.wiring import load_scenario, planned_trajectory, run_sim

    sc = load_scenario("paper-fault")
    traj, kp, kv = planned_trajectory(cfg, sc)
    seen = {}

    def on_loop(loop):
        seen["hal"] = loop.hal
        if probe is not None:
            probe.install(loop)

    run = run_sim(cfg, sc, trajectory=traj, kp=kp, kv=kv, duration_s=duration_s, on_loop=on_loop)
    if probe is not None:
        probe.finish()
    return run, seen["hal"]


def test_decision_cycles_take_the_alarm_cycle_and_change_nothing(cfg):
    from rtcore.tools.lockstep_digest import digest

    from rtcore.cli.bench import DecisionCycles

    probe = DecisionCycles()
    run, hal = _paper_fault_run(cfg, 4.2, probe)
    plain, _ = _paper_fault_run(cfg, 4.2)
    cols = run.loop.layout.columns
    assert digest(run.rows, cols) == digest(plain.rows, cols)        # the probe changes no record
    assert run.loop.hal is hal                                       # and gave the HAL back
    ac = probe.alarm_cycle
    trigger = run.loop.supervisor_events[0]
    assert ac is probe.cycles[0] and ac["cycle"] == round(trigger.t_s * 1000) and ac["t_s"] == trigger.t_s
    assert ac["decisions"] == ["trigger", "apply_reconfiguration"]
    assert list(ac["tasks_us"]) == list(run.loop.TASK_ORDER) and ac["tasks_us"]["supervise"] > 0
    assert ac["compute_us"] == pytest.approx(sum(ac["tasks_us"].values()))
    assert ac["deadline_missed"] is False and ac["period_us"] == 1000.0  # lockstep: no deadline
    assert set(ac) >= {"wake_latency_us", "end_after_release_us", "over_budget"}


def test_a_decision_in_the_last_cycle_is_taken_when_the_run_ends(cfg):
    from rtcore.cli.bench import DecisionCycles

    probe = DecisionCycles()
    full, _ = _paper_fault_run(cfg, 4.2)
    k = round(full.loop.supervisor_events[0].t_s * 1000)
    run, hal = _paper_fault_run(cfg, (k + 1) / 1000.0, probe)        # the trigger's cycle is the last
    assert run.result.last_cycle == k and run.loop.hal is hal
    assert [c["cycle"] for c in probe.cycles] == [k] and probe.alarm_cycle["decisions"][0] == "trigger"


def test_summary_shows_the_alarm_cycle(capsys):
    from rtcore.cli.bench_cmd import print_summary

    rc, r, _ = _bench_json(capsys, "--duration", "0.2", "--no-log", "--baseline", "none", "--no-lockstep")
    assert rc == 0 and r["alarm_cycle"] is None
    print_summary(r)
    assert "alarm cycle" not in capsys.readouterr().out
    r["alarm_cycle"] = {"cycle": 4030, "t_s": 4.03, "decisions": ["trigger", "apply_reconfiguration"],
                        "wake_latency_us": 3.0, "tasks_us": dict.fromkeys(r["tasks"], 10.0) | {"supervise": 300.0},
                        "compute_us": 360.0, "end_after_release_us": 363.0, "period_us": 1000.0,
                        "over_budget": ["supervise"], "deadline_missed": False}
    print_summary(r)
    out = capsys.readouterr().out
    assert "alarm cycle 4030 (the supervisor triggered at 4.030 s: trigger, apply_reconfiguration): " \
           "supervise 300.0 us, tasks 360.0 us, ended 363.0 us after its release, deadline met; " \
           "over budget: supervise" in out
