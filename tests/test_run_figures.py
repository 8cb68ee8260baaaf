"""One definition of a run's figures (rtcore.analysis.fault_figures, rtcore.log.summary.RunFigures):
detection, remedies, accommodation and the timing table, the same whether folded from a
whole trace (``rtcore sim --json``) or row batch by row batch (the log writer, ``rtlog info``).

Oracles: hand-made row sequences with the figures worked out by hand; the executive's own
statistics (rtcore.runtime.executive) of the same run; and, for the same run recorded with
``--log``, ``rtcore sim --json`` against ``rtlog info --json``.
"""

import dataclasses
import json
import math

import numpy as np
import pytest
from rtcore.tools.rtlog.cli import main as rtlog_main
from rtcore.tools.rtlog.info import log_info

from rtcore.analysis import metrics
from rtcore.analysis.fault_figures import DECISION_NAMES, FaultFigures
from rtcore.cli.main import main as rtcore_main
from rtcore.cli.report import sim_report
from rtcore.cli.wiring import load_scenario, run_sim
from rtcore.log.summary import RunFigures, SummarySpec, TaskSchedule, TaskSpec, TaskTiming
from rtcore.records import RecordLayout
from rtcore.runtime.executive import Executive, OverrunPolicy, Task
from rtcore.runtime.timing import Histogram
from tests import strict_json
from tests.clocks import ScriptedLateClock

PERIOD = 1e-3
LAYOUT = RecordLayout(("read", "supervise", "record"))


def _rows(n, **cols):
    """n rows of LAYOUT: seq = k, t_s = k * period, the given columns (lists), NaN elsewhere
    but the masks, mode and decision (0)."""
    rows = np.full((n, LAYOUT.width), np.nan)
    ix = LAYOUT.index
    rows[:, ix["seq"]] = np.arange(n)
    rows[:, ix["t_s"]] = np.arange(n) * PERIOD
    rows[:, ix["stamp_ns"]] = np.arange(n) * 1_000_000
    for c in ("alarm_mask", "mode", "decision", "overrun_mask", "skipped_mask", "q2_ref_rad", "q3_ref_rad"):
        rows[:, ix[c]] = 0.0
    for c, v in cols.items():
        rows[:, ix[c]] = v
    return rows


# A fault at t = 5 ms. Alarm bit: a false alarm at 2 ms (cleared at 3 ms), the detection at 6 ms;
# over delta only (bits 0-1) at 4 ms, pre-fault. Reconfigured at 7 ms, replanned at 9 ms.
# |e| of joint 2 (tolerance 1): outside at 6 and 8 ms, back from 9 ms on.
FAULT_S = 0.005
ALARM = [0, 0, 4, 0, 1, 0, 5, 4, 4, 4, 4, 4]
MODE = [0, 0, 0, 0, 0, 0, 0, 1, 1, 3, 3, 3]
DECISION = [0, 0, 0, 0, 0, 0, 1, 2, 2, 3, 3, 3]
ERR2 = [0.1, 0.1, 0.1, 0.1, 0.1, 0.5, 2.0, 0.3, 1.5, 0.9, 0.4, 0.1]


def _fault_rows(mode=MODE, true=True):
    n = len(ALARM)
    q = [-e for e in ERR2]             # e = q_ref - q with q_ref = 0
    cols = {"alarm_mask": ALARM, "mode": mode, "decision": DECISION, "q3_meas_rad": 0.0}
    if true:
        cols.update(q2_true_rad=q, q3_true_rad=0.0, q2_meas_rad=[0.0] * n)   # the encoder's: not used
    else:
        cols.update(q2_meas_rad=q)
    return _rows(n, **cols)


def _fold(rows, fault_s=FAULT_S, split=None, hold_s=0.002):
    f = FaultFigures(LAYOUT.columns, fault_s, (1.0, 1.0), PERIOD)
    for i in range(0, len(rows), split or len(rows)):
        f.add_rows(rows[i:i + (split or len(rows))])
    return f.result(hold_s)


def test_detection_and_remedies_of_a_hand_made_sequence():
    r = _fold(_fault_rows())
    assert r["alarm_time_s"] == pytest.approx(0.002) and r["alarm_onsets"] == 2
    assert r["false_alarms"] == 1                       # the onset at 2 ms, before the fault
    assert r["detected"] and r["detection_time_s"] == pytest.approx(0.006)
    assert r["detection_delay_s"] == pytest.approx(0.001)
    assert r["over_threshold_cycles"] == 2 and r["over_threshold_cycles_pre_fault"] == 1   # bits 0-1 only
    assert r["reconfiguration_time_s"] == pytest.approx(0.007)
    assert r["replanning_time_s"] == pytest.approx(0.009)
    assert [(m["remedy"], m["cycle"]) for m in r["remedies"]] == [("reconfiguration", 7), ("replanning", 9)]
    assert r["first_remedy"]["remedy"] == "reconfiguration" and r["remedy_delay_s"] == pytest.approx(0.002)
    assert [(d["cycle"], d["name"]) for d in r["decision_changes"]] == \
        [(6, "trigger"), (7, "apply_reconfiguration"), (9, "apply_replanning")]
    # Back inside from 9 ms (the last cycle outside: 8 ms), for 3 ms before the end.
    assert r["accommodation_delay_s"] == pytest.approx(0.004)
    ph = r["error_by_phase_rad"]
    assert ph["pre_fault"] == [0.1, 0.0] and ph["post_fault_peak"] == [2.0, 0.0]
    assert ph["post_accommodation"] == [0.9, 0.0]     # from 9 ms on (reconfigured before that)


def test_a_fault_never_back_or_back_too_briefly_has_no_accommodation_delay():
    assert _fold(_fault_rows(), hold_s=0.005)["accommodation_delay_s"] is None
    rows = _fault_rows()
    rows[-1, LAYOUT.index["q2_true_rad"]] = -3.0        # outside at the end
    r = _fold(rows)
    assert r["accommodation_delay_s"] is None and r["error_by_phase_rad"]["post_accommodation"] is None


def test_post_accommodation_starts_at_a_later_reconfiguration():
    late = [0] * 10 + [1, 1]                             # Eq. 27 from 10 ms, after the error was back
    assert _fold(_fault_rows(mode=late))["error_by_phase_rad"]["post_accommodation"] == [0.4, 0.0]


def test_the_encoder_angle_when_the_record_has_no_true_one():
    assert _fold(_fault_rows(true=False)) == _fold(_fault_rows())


def test_a_false_alarm_latched_through_the_fault_leaves_it_undetected():
    rows = _fault_rows()
    rows[2:, LAYOUT.index["alarm_mask"]] = 4
    r = _fold(rows)
    assert r["false_alarms"] == 1 and not r["detected"] and r["detection_delay_s"] is None


def test_without_a_fault_every_alarm_is_false():
    r = _fold(_fault_rows(), fault_s=None)
    assert r["false_alarms"] == 2 and "detected" not in r and "accommodation_delay_s" not in r


@pytest.mark.parametrize("split", [1, 2, 5])
def test_any_split_of_the_rows_gives_the_same_figures(split):
    rows = _fault_rows()
    assert _fold(rows, split=split) == _fold(rows)


def test_decision_names_are_the_supervisors():
    from rtcore.control.supervisor import Decision

    assert DECISION_NAMES == {d.value: d.name.lower() for d in Decision}


def _old_accommodation_delay_s(t_s, abs_error, tol, fault_s, period_s, hold_s):
    """The array form the fold replaced (rtcore.analysis.metrics before the fold), as an oracle."""
    after = t_s >= fault_s
    outside = (abs_error > np.asarray(tol, float)).any(axis=1) & after
    if not outside.any():
        return 0.0 if t_s[-1] + period_s - fault_s >= hold_s else None
    last = int(np.nonzero(outside)[0][-1])
    back_s = t_s[last] + period_s
    if t_s[-1] + period_s - back_s < max(hold_s, period_s):
        return None
    return float(back_s - fault_s)


def test_accommodation_delay_is_the_array_definition_on_random_runs():
    rng = np.random.default_rng(16)
    for _ in range(300):
        n = int(rng.integers(5, 400))
        t = np.arange(n) * PERIOD
        e = np.abs(rng.normal(0.0, 1.0, (n, 2))) * rng.choice([0.3, 1.0])
        fault, hold = float(t[int(rng.integers(0, n))]), float(rng.choice([0.0, 0.01, 0.05]))
        want = _old_accommodation_delay_s(t, e, (1.5, 2.0), fault, PERIOD, hold)
        assert metrics.accommodation_delay_s(t, e, (1.5, 2.0), fault, PERIOD, hold) == want


# -- the timing table ---------------------------------------------------------------------------
TASKS = (TaskSpec("read", 10.0), TaskSpec("supervise", 10.0, every=2), TaskSpec("record", 10.0))


def _timing_rows():
    # read: over budget at k = 2 (bit 0). supervise (every 2nd cycle): runs at k = 0, 2, 4; over
    # at k = 2 (bit 1), skipped at k = 4 (its skipped bit, time 0). record: each row holds the
    # previous cycle's time (k = 1's, 20 us, over budget), the first row none.
    return _rows(6, read_us=[1, 2, 30, 3, 4, 5], supervise_us=[5, 0, 50, 0, 0, 0],
                 record_us=[0, 4, 20, 6, 8, 9], overrun_mask=[0, 0, 3, 0, 0, 0],
                 skipped_mask=[0, 0, 0, 0, 2, 0])


def _hist_of(us):
    h = Histogram()
    for v in us:
        h.add_ns(round(v * 1000))
    return h


def _timing(rows, end=None, split=None):
    sched, tm = TaskSchedule(LAYOUT.columns, TASKS, PERIOD), TaskTiming(TASKS)
    for i in range(0, len(rows), split or len(rows)):
        tm.fold(sched.attribute(rows[i:i + (split or len(rows))]))
    tm.fold(sched.finish(end))
    return tm


def test_timing_table_of_a_hand_made_sequence():
    tm = _timing(_timing_rows(), end={"last_task_us": {"record": 11.0}, "cycles": 6})
    t = tm.table()
    assert (t["read"]["runs"], t["read"]["overruns"]) == (6, 1)
    assert (t["supervise"]["runs"], t["supervise"]["overruns"], t["supervise"]["skipped"]) == (2, 1, 1)
    assert t["supervise"]["median_us"] == _hist_of([5, 50]).percentile(50)   # not the 0 us of k = 1, 3, 5
    # record: k = 0..4 from the next rows, k = 5 from the end of the run; over at k = 1 and 5.
    assert (t["record"]["runs"], t["record"]["overruns"]) == (6, 2)
    assert t["record"]["median_us"] == _hist_of([4, 20, 6, 8, 9, 11]).percentile(50)
    assert t["record"]["max_us"] == 20.0
    assert tm.overrun_cycles == 3                        # k = 1 (record), 2 (read, supervise), 5 (record)
    assert t["read"]["median_us"] == _hist_of([1, 2, 30, 3, 4, 5]).percentile(50)


def test_timing_without_the_end_of_the_run_lacks_the_last_record():
    t = _timing(_timing_rows()).table()
    assert (t["record"]["runs"], t["record"]["overruns"]) == (5, 1)


@pytest.mark.parametrize("split", [1, 4])
def test_timing_of_any_split_is_the_same(split):
    end = {"last_task_us": {"record": 11.0}, "cycles": 6}
    a, b = _timing(_timing_rows(), end, split), _timing(_timing_rows(), end)
    assert a.table() == b.table() and a.overrun_cycles == b.overrun_cycles
    assert all(a.hist[n].counts == b.hist[n].counts for n in a.hist)


def test_timing_folded_from_rows_is_the_executives_own():
    """The real executive on a FakeClock, tasks taking scripted times, a record task that puts
    the row as ControlLoop's does (the masks, each task's last_ns): the fold of those rows
    gives the executive's histograms and overrun counts, the record task's included."""
    rng = np.random.default_rng(3)
    cost = {n: rng.integers(1_000, 40_000, 400) for n in ("read", "supervise", "record")}
    layout = RecordLayout(("read", "supervise", "record"))
    got = []

    def work(name):
        def run(k):
            clock.advance(int(cost[name][k]))
            if name == "record":
                row = np.full(layout.width, np.nan)
                ix = layout.index
                row[ix["seq"]], row[ix["t_s"]] = ex.stats.cycles, k * PERIOD
                row[ix["overrun_mask"]], row[ix["skipped_mask"]] = ex.cycle_overrun_mask, ex.cycle_skipped_mask
                for n in layout.task_names:
                    row[ix[f"{n}_us"]] = ex.stats.tasks[n].last_ns * 1e-3
                got.append(row)
        return run

    class Late(ScriptedLateClock):
        def late_ns(self, k):
            return 700_000 if k % 30 == 0 and k else 0      # past the cycle budget: supervise skipped

    clock = Late(1_000_000)
    tasks = [Task("read", work("read"), 20.0), Task("supervise", work("supervise"), 25.0, every=3, optional=True),
             Task("record", work("record"), 30.0)]
    ex = Executive(tasks, 1_000_000, clock, OverrunPolicy(600.0))
    res = ex.run(max_cycles=400)
    rows = np.array(got)
    spec = SummarySpec(PERIOD, tuple(TaskSpec(t.name, t.budget_us, t.every) for t in tasks))
    fig = RunFigures(layout.columns, spec)
    fig.add_rows(rows)
    fig.finish({"last_task_us": {"record": ex.stats.tasks["record"].last_ns * 1e-3}, "cycles": res.cycles})
    table = fig.result()["timing"]
    for n, s in ex.stats.tasks.items():
        assert table[n]["overruns"] == s.overruns > 0, n
        assert table[n]["runs"] == s.time_us.n and table[n]["skipped"] == s.skipped, n
        assert fig.timing.hist[n].counts == s.time_us.counts, n
        assert table[n]["median_us"] == s.time_us.percentile(50) and table[n]["max_us"] == s.time_us.hi, n
    assert ex.stats.tasks["supervise"].skipped > 0


# -- the same run: rtcore sim --json and rtlog info --json -------------------------------------
def _agree(sim: dict, info: dict) -> None:
    for k in ("detected", "detection_time_s", "detection_delay_s", "false_alarms", "alarm_time_s",
              "reconfiguration_time_s", "replanning_time_s", "accommodation_delay_s", "error_by_phase_rad",
              "remedies", "first_remedy", "decision_changes", "supervisor_events", "overrun_cycles"):
        assert (k in sim) == (k in info), k
        assert sim.get(k) == info.get(k), k
    assert set(sim["timing"]) == set(info["timing"]["tasks"])
    for n, row in sim["timing"].items():
        it = info["timing"]["tasks"][n]
        for f in ("median_us", "p99_us", "max_us", "budget_us", "overruns", "runs", "skipped"):
            assert row[f] == it[f], (n, f)
        assert it["median"] == row["median_us"] and it["overruns"] == row["overruns"]


@pytest.mark.parametrize(("scenario", "duration"), [("paper-fault", 5.0), ("derating", 5.5), ("nominal", 2.0)])
def test_rtcore_sim_json_and_rtlog_info_agree_on_the_same_run(scenario, duration, tmp_path, capsys):
    path = tmp_path / "run.mcap"
    assert rtcore_main(["sim", "--scenario", scenario, "--duration", str(duration), "--json",
                        "--log", str(path)]) == 0
    sim = strict_json.loads(capsys.readouterr().out)
    assert rtlog_main(["info", str(path), "--json"]) == 0
    info = strict_json.loads(capsys.readouterr().out)
    _agree(sim, info)
    cycles = round(duration * 1000)
    # supervise runs every 10th cycle: its median is over those, in both.
    assert sim["timing"]["supervise"]["runs"] == info["timing"]["tasks"]["supervise"]["runs"] == cycles // 10
    assert sim["timing"]["record"]["runs"] == cycles
    if scenario == "nominal":
        assert sim["false_alarms"] == info["false_alarms"] == 0 and sim["remedies"] == []
    else:
        assert sim["detected"] and sim["false_alarms"] == 0
        want = {"paper-fault": "reconfiguration", "derating": "replanning"}[scenario]
        assert info["first_remedy"]["remedy"] == want
        assert info["faults"][0]["detected_t_s"] == sim["detection_time_s"]
        assert info["faults"][0]["remedy_t_s"] == sim["first_remedy"]["t_s"]


def test_agreement_with_overruns_skips_and_a_thinned_task(tmp_path, cfg):
    """A scripted clock (not lockstep): tasks take scripted times, some past a budget (the
    record task's too), late wake-ups past the cycle budget skip the supervisor; a tiny
    supervise budget makes it overrun whenever it runs. The report, the log and the
    executive agree."""

    class Ticking(ScriptedLateClock):
        calls = 0

        def now_ns(self):
            self.calls += 1
            self._now += 15_000 + (95_000 if self.calls % 13 == 0 else 0)
            return self._now

        def late_ns(self, k):
            return 700_000 if k % 50 == 0 and k else 0

    tasks = dict(cfg.timing.tasks)
    tasks["supervise"] = dataclasses.replace(tasks["supervise"], budget_us=1.0)
    tcfg = dataclasses.replace(cfg, timing=dataclasses.replace(cfg.timing, tasks=tasks))
    path = tmp_path / "late.mcap"
    run = run_sim(tcfg, load_scenario("nominal"), duration_s=1.0, clock=Ticking(tcfg.timing.period_ns),
                  log_path=path)
    sim = json.loads(json.dumps(sim_report(run)))
    info = log_info(path)
    assert info["dropped"]["dropped_rows"] == 0
    _agree(sim, json.loads(json.dumps(info)))
    stats = run.loop.executive.stats
    for n, s in stats.tasks.items():
        assert sim["timing"][n]["overruns"] == s.overruns, n
        assert sim["timing"][n]["median_us"] == s.time_us.percentile(50), n
    assert stats.tasks["record"].overruns > 0 and stats.tasks["supervise"].skipped > 0
    sup = sim["timing"]["supervise"]
    assert sup["overruns"] == sup["runs"] == 100 - sup["skipped"]
    assert not math.isnan(sup["median_us"])
    # The writer's per-second /rtcore/timing windows fold the same attribution: they add up.
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as fh:
        windows = [m for _, _, _, m in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            topics=["/rtcore/timing"])]
    assert len(windows) == 1 or sum(w.cycles for w in windows) == len(run.rows)
    for n in stats.tasks:
        assert sum(t.overruns for w in windows for t in w.tasks if t.name == n) == stats.tasks[n].overruns, n
    assert sum(w.overrun_cycles for w in windows) == sim["overrun_cycles"] > 0
