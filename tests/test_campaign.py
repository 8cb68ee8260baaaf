"""`rtcore campaign`: the file, its runs, the table, the statistics, and the Dask engine.

The engine's tests run one small campaign (paper-fault cut to 4.3 s: two healthy robots and
two link-3 mass faults on robot 0, so two commissionings) on a real ``dask scheduler`` with
two ``dask worker`` processes on 127.0.0.1 and on the default local cluster, and on each of
them with a worker killed in the middle, and interrupted (SIGINT) then resumed. Each gives
the same table row for row, every column that is not a wall-clock measurement, and each row
is what the run's own ``rtcore sim --campaign FILE --run ID --json`` reports. ``rtcore
calibrate`` on that cluster gives the thresholds of its runs computed here, one after
another, from their whole traces.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import binom

from rtcore.campaign import summary
from rtcore.campaign.spec import load_campaign
from rtcore.campaign.table import Table, flatten, measured, read_table, to_table
from rtcore.cli import main as cli

RTCORE = [sys.executable, "-m", "rtcore.cli.main"]

SMALL = """\
name: small
scenario: paper-fault
seed: 7
duration_s: 4.3
healthy_robots: 2
fault_robots: 1
faults:
  kind: [link_mass]
  link: [3]
  scale: [1.15, 1.4]
  time_s: [3.6]
# A coarser commissioning than the shipped one: a fifth of its time.
factors:
  config: [{planner: {trial_traversals: 1, margin_rounds: 0, grid_intervals: 100}}]
timeout_s: 120
"""


def _write(tmp_path, text, name="c.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


# -- the file -----------------------------------------------------------------------------------
@pytest.mark.parametrize("text, key, words", [
    (SMALL.replace("seed: 7", "seeds: 7"), "seeds", "unknown key"),
    (SMALL.replace("[link_mass]", "[link_massive]"), "faults.kind[0]", "is not one of"),
    (SMALL.replace("healthy_robots: 2", "healthy_robots: -1"), "healthy_robots", "below the minimum"),
    (SMALL.replace("kind: [link_mass]", "kind: [torque_derating]"), "faults.scale", "derating factor"),
    (SMALL.replace("{planner:", "{estimator: {learnin_rate: 2}, planner:"), "factors.config[0].estimator.learnin_rate",
     "unknown key"),
    (SMALL.replace("factors:\n", "factors:\n  priority: [sometimes]\n"), "factors.priority[0]", "is not one of"),
])
def test_a_bad_campaign_file_is_one_line_naming_file_and_key(tmp_path, capsys, text, key, words):
    p = _write(tmp_path, text)
    assert cli.main(["campaign", str(p), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert f"{p}: {key}: " in err and words in err, err
    assert not (tmp_path / "out").exists()


def test_runs_follow_from_the_file_and_a_faulted_run_is_its_healthy_robot_with_the_fault(tmp_path):
    c = load_campaign(_write(tmp_path, SMALL))
    runs = c.runs()
    assert [r["run_id"] for r in runs] == [0, 1, 2, 3]
    assert [r["kind"] for r in runs] == ["healthy", "healthy", "faulted", "faulted"]
    assert [r["fault"] and r["fault"]["scale"] for r in runs] == [None, None, 1.15, 1.4]
    assert runs == load_campaign(_write(tmp_path, SMALL, "again.yaml")).runs()     # the file alone
    # Robot k: seed + k and the k-th draw of numpy's uniform(-e, e) from the campaign's seed,
    # six at a time (what rtcore calibrate drew, one robot after another).
    rng = np.random.default_rng(7)
    draws = [rng.uniform(-0.05, 0.05, 6).tolist() for _ in range(2)]
    assert [r["model_error_draw"] for r in runs] == [draws[0], draws[1], draws[0], draws[0]]
    assert [r["seed"] for r in runs] == [7, 8, 7, 7]
    more = load_campaign(_write(tmp_path, SMALL.replace("healthy_robots: 2", "healthy_robots: 5"), "more.yaml"))
    assert [r["model_error_draw"] for r in more.runs()[:2]] == draws           # a longer campaign, the same robots


def test_factors_cross_and_irrelevant_fault_keys_do_not(tmp_path):
    text = SMALL.replace("kind: [link_mass]", "kind: [link_mass, viscous_friction]").replace(
        "link: [3]", "link: [2, 3]\n  joint: [2, 3]").replace("factors:\n", "factors:\n  priority: [auto, dynamics]\n")
    runs = load_campaign(_write(tmp_path, text)).runs()
    faults = {json.dumps(r["fault"], sort_keys=True) for r in runs if r["fault"]}
    # link_mass on links 2, 3 and viscous friction on joints 2, 3, each at two scales.
    assert len(faults) == 8
    assert len(runs) == 2 * (2 + 8)
    assert {r["priority"] for r in runs} == {"auto", "dynamics"}


# -- the table ------------------------------------------------------------------------------------
def test_flatten_names_every_field_and_keeps_lists_of_records_as_json():
    flat = flatten({"a": 1, "pair": [0.5, None], "nested": {"x": {"y": True}}, "events": [{"t": 1}],
                    "names": ["dynamics"], "empty": [], "nan": float("nan")})
    assert flat == {"a": 1, "pair.0": 0.5, "pair.1": None, "nested.x.y": True, "events": '[{"t": 1}]',
                    "names": '["dynamics"]', "empty": "[]", "nan": None}


def test_a_table_takes_the_union_of_the_rows_columns(tmp_path):
    t = to_table([{"run.id": 0, "a": 1}, {"run.id": 1, "b": "x", "a": 2.5}, {"run.id": 2, "a": True}])
    assert t.column_names == ["run.id", "a", "b"]
    assert t.column("b").to_pylist() == [None, "x", None]
    assert t.column("a").to_pylist() == ["1", "2.5", "true"]     # mixed kinds: JSON text, not a failure
    table = Table(tmp_path)
    table.write_row({"run.id": 3, "a": 1.0})
    table.write_row({"run.id": 1, "a": 2.0})
    table.write_row({"run.id": 1, "a": 3.0})                     # a run written again replaces its row
    table.combine()
    assert [(r["run.id"], r["a"]) for r in read_table(tmp_path)] == [(1, 3.0), (3, 1.0)]
    assert not list(table.parts.glob("*.tmp"))


# -- the statistics -------------------------------------------------------------------------------
def _cp_oracle(k, n, a=0.05):
    """Clopper-Pearson by its definition: the p at which the binomial tail is a/2, bisected."""
    def solve(f):
        lo, hi = 0.0, 1.0
        for _ in range(200):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if f(mid) > 0 else (lo, mid)
        return (lo + hi) / 2
    upper = 1.0 if k == n else solve(lambda p: binom.cdf(k, n, p) - a / 2)
    lower = 0.0 if k == 0 else solve(lambda p: a / 2 - binom.sf(k - 1, n, p))
    return lower, upper


@pytest.mark.parametrize("k, n", [(0, 1000), (0, 20), (3, 1000), (7, 40), (20, 20)])
def test_clopper_pearson_against_its_definition(k, n):
    assert summary.clopper_pearson(k, n) == pytest.approx(_cp_oracle(k, n), abs=1e-9)


def test_no_alarm_in_1000_runs_bounds_the_rate_below_0_37_percent():
    assert summary.clopper_pearson(0, 1000)[1] == pytest.approx(1 - 0.025 ** (1 / 1000))
    assert 0.00368 < summary.clopper_pearson(0, 1000)[1] < 0.00369


def _row(kind, peak, alarm=None, passage=None, **kw):
    r = {"run.status": "ok", "run.kind": kind, "run.fault_class": "healthy" if kind == "healthy" else "f",
         "peak_detection_ratio_pre_fault": peak, "alarm_time_s": alarm, "stop_reason": "completed"}
    for level, t in (passage or {}).items():
        r[f"first_passage_after_fault_s.x{level:g}"] = t
    return r | kw


def test_the_sweep_counts_what_a_threshold_would_do_and_what_it_cannot_say():
    rows = [_row("healthy", 0.4), _row("healthy", 0.9),
            _row("healthy", 1.3, alarm=5.0, false_alarms=1),           # alarmed: unknown above 1.3
            _row("faulted", 0.6, alarm=4.1, passage={0.25: 0.01, 0.5: 0.02, 0.7071: 0.03, 1: 0.05})]
    sw = {w["threshold_scale"]: w for w in summary.sweep(rows)}
    assert (sw[0.25]["healthy_alarms"], sw[0.25]["faulted_pre_fault_alarms"], sw[0.25]["detected"]) == (3, 1, 0)
    assert (sw[0.5]["healthy_alarms"], sw[0.5]["faulted_pre_fault_alarms"]) == (2, 1)
    w = sw[0.7071]
    assert (w["healthy_alarms"], w["detected"], w["detection_delay_s"]["p50"]) == (2, 1, 0.03)
    assert w["by_fault_class"]["f"]["detected"] == 1 and w["by_fault_class"]["f"]["detection_delay_s"]["max"] == 0.03
    w = sw[1.0]
    assert (w["healthy_alarms"], w["false_alarm_rate"], w["detected"]) == (1, 1 / 3, 1)
    w = sw[2.0]
    assert (w["healthy_alarms"], w["healthy_undetermined"], w["faulted_undetermined"]) == (0, 1, 1)
    assert w["false_alarm_rate"] == 0.0 and w["false_alarm_rate_upper_95"] == summary.clopper_pearson(0, 2)[1]


# -- the engine -----------------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(args, **kw):
    return subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True, **kw)


def _stop(proc):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)


@pytest.fixture(scope="module")
def dask_cluster():
    """A ``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1: (address, workers)."""
    from distributed import Client

    address = f"tcp://127.0.0.1:{_free_port()}"
    dask = [sys.executable, "-m", "dask"]
    scheduler = _start([*dask, "scheduler", "--host", "127.0.0.1", "--port", address.rsplit(":", 1)[1],
                        "--no-dashboard"])
    workers = [_start([*dask, "worker", address, "--host", "127.0.0.1", "--nthreads", "1", "--no-dashboard"])
               for _ in range(2)]
    try:
        with Client(address, timeout="30s") as c:
            c.wait_for_workers(2, timeout=60)
        yield address, workers
    finally:
        for p in (*workers, scheduler):
            _stop(p)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return _write(tmp_path_factory.mktemp("campaign"), SMALL)


def _results(rows):
    """Each run's columns that the simulation decides (not wall-clock measurements), by id."""
    return {r["run.id"]: {k: v for k, v in r.items() if not measured(k)} for r in rows}


@pytest.fixture(scope="module")
def reference(dask_cluster, small, tmp_path_factory):
    """The small campaign through --scheduler on the two-worker cluster: its JSON and table."""
    out = tmp_path_factory.mktemp("on-cluster")
    r = subprocess.run([*RTCORE, "campaign", str(small), "--scheduler", dask_cluster[0], "--out", str(out),
                        "--json"], capture_output=True, text=True, timeout=300, check=False)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout), read_table(out)


def test_a_campaign_on_a_dask_cluster_is_its_runs_own_rtcore_sim(reference, small, capsys):
    result, rows = reference
    assert {k: result[k] for k in ("runs", "completed", "failed", "healthy_runs")} == \
        {"runs": 4, "completed": 4, "failed": 0, "healthy_runs": 2}
    assert result["false_alarms"] == 0 and result["false_alarm_rate_upper_95"] == pytest.approx(
        summary.clopper_pearson(0, 2)[1])
    assert Path(result["table"]).is_file() and all(Path(p).is_file() for p in result["plots"])
    assert [r["run.id"] for r in rows] == [0, 1, 2, 3]
    assert {r["run.worker"] for r in rows} and all(r["run.status"] == "ok" for r in rows)
    for row in rows:
        assert row["run.command"] == f"rtcore sim --campaign {small} --run {row['run.id']}"
        assert cli.main(row["run.command"].split()[1:] + ["--json"]) == 0
        own = {k: v for k, v in flatten(json.loads(capsys.readouterr().out)).items() if not measured(k)}
        assert len(own) > 50
        assert {k: row[k] for k in own} == own, row["run.id"]
    faulted = [r for r in rows if r["run.kind"] == "faulted"]
    assert all(r["detected"] and r["param.fault.time_s"] == 3.6 for r in faulted)


def test_the_default_local_cluster_gives_the_same_table(reference, small, tmp_path, capsys):
    assert cli.main(["campaign", str(small), "--workers", "2", "--out", str(tmp_path), "--json",
                     "--no-plots"]) == 0
    assert json.loads(capsys.readouterr().out)["completed"] == 4
    assert _results(read_table(tmp_path)) == _results(reference[1])


def _wait_for_a_finished_run(proc, parts: Path) -> None:
    deadline = time.monotonic() + 120
    while not list(parts.glob("run-*.parquet")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)


def _where(cluster: str, dask_cluster) -> list[str]:
    """The options of a campaign on the default local cluster (two workers) or on the
    module's ``dask scheduler`` cluster."""
    return ["--workers", "2"] if cluster == "local" else ["--scheduler", dask_cluster[0]]


def _kill_a_busy_worker(address: str) -> str:
    """SIGKILL a worker process that is running a task (its pid as the worker itself says,
    ``Client.run``); its nanny starts another. Returns the task it ran."""
    from distributed import Client

    with Client(address, timeout="20s") as c:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            busy = {w: keys for w, keys in c.processing().items() if keys}
            if busy:
                worker, keys = next(iter(busy.items()))
                os.kill(c.run(os.getpid, workers=[worker])[worker], signal.SIGKILL)
                return keys[0]
            time.sleep(0.02)
    raise AssertionError("no worker was running a task")


def _no_run_lost_or_repeated(out: Path, reference_rows) -> list[dict]:
    """The table after the campaign: each run once, all there, each row the run's own result
    (less how many tries it took: a try lost with its worker is recorded as the row's error)."""
    rows = read_table(out)
    assert [r["run.id"] for r in rows] == [0, 1, 2, 3]
    assert sorted(p.name for p in (out / "parts").glob("run-*.parquet")) == [f"run-{i:06d}.parquet" for i in range(4)]

    def result(rows):
        return {i: {k: v for k, v in r.items() if k not in ("run.attempts", "run.error")}
                for i, r in _results(rows).items()}

    assert result(rows) == result(reference_rows)
    return rows


@pytest.mark.parametrize("cluster", ["local", "scheduler"])
def test_a_worker_killed_in_the_middle_loses_no_run_and_runs_none_twice(dask_cluster, reference, small, tmp_path,
                                                                        cluster):
    proc = subprocess.Popen([*RTCORE, "campaign", str(small), *_where(cluster, dask_cluster), "--out", str(tmp_path),
                             "--no-plots"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if cluster == "local":
        line = ""
        while " scheduler " not in line and proc.poll() is None:
            line = proc.stderr.readline()            # the campaign's first line names its scheduler
        address = line.split(" scheduler ", 1)[1].split(",", 1)[0]
    _wait_for_a_finished_run(proc, tmp_path / "parts")
    written_when_killed = len(list((tmp_path / "parts").glob("run-*.parquet")))
    if cluster == "local":
        killed_task = _kill_a_busy_worker(address)
    else:
        _stop(dask_cluster[1][1])                   # the nanny and its worker, for good
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert written_when_killed < 4, "the campaign ended before the kill: nothing was tested"
    rows = _no_run_lost_or_repeated(tmp_path, reference[1])
    if cluster == "local":
        # What the dead worker ran (a run, or a commissioning its robot's runs wait for) is
        # the failure that is retried: its run's row says so.
        retried = [r for r in rows if r["run.attempts"] == 2]
        assert retried and all("KilledWorker" in r["run.error"] for r in retried), (killed_task, err)
        assert all(r["run.attempts"] == 1 and r["run.error"] is None for r in rows if r not in retried)


@pytest.mark.parametrize("cluster", ["local", "scheduler"])
def test_an_interrupted_campaign_resumes_without_losing_or_repeating_a_run(dask_cluster, reference, small, tmp_path,
                                                                          capsys, cluster):
    where = ["--workers", "1"] if cluster == "local" else _where(cluster, dask_cluster)
    proc = subprocess.Popen([*RTCORE, "campaign", str(small), *where, "--out", str(tmp_path), "--no-plots"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for_a_finished_run(proc, tmp_path / "parts")
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    before = {r["run.id"]: r for r in Table(tmp_path).rows().values()}
    assert 1 <= len(before) < 4, "the interrupt came after the last run: nothing was tested"
    # Without --resume the folder is refused, not overwritten; nor is another campaign resumed into it.
    assert cli.main(["campaign", str(small), *where, "--out", str(tmp_path)]) == 2
    assert "--resume" in capsys.readouterr().err
    other = _write(tmp_path.parent, SMALL.replace("seed: 7", "seed: 8"), "other.yaml")
    assert cli.main(["campaign", str(other), "--out", str(tmp_path), "--resume"]) == 2
    assert "another campaign" in capsys.readouterr().err
    assert cli.main(["campaign", str(small), *where, "--out", str(tmp_path), "--resume", "--json",
                     "--no-plots"]) == 0
    out, err = capsys.readouterr()
    assert f"({len(before)} already in" in err and json.loads(out)["completed"] == 4
    rows = _no_run_lost_or_repeated(tmp_path, reference[1])
    after = {x["run.id"]: x for x in rows}
    for rid, row in before.items():             # kept as written, not run again
        assert after[rid]["run.finished_at"] == row["run.finished_at"]
    assert all(x["run.attempts"] == 1 for x in rows)


def test_a_run_over_its_time_limit_is_retried_once_and_kept_as_a_failed_row(tmp_path, capsys):
    p = _write(tmp_path, "name: slow\nscenario: nominal\nduration_s: 2.0\nhealthy_robots: 2\ntimeout_s: 0.001\n")
    rc = cli.main(["campaign", str(p), "--workers", "1", "--out", str(tmp_path / "out"), "--json", "--no-plots"])
    result = json.loads(capsys.readouterr().out)
    assert rc == 1 and (result["runs"], result["completed"], result["failed"]) == (2, 0, 2)
    for row in read_table(tmp_path / "out"):
        assert row["run.status"] == "failed" and row["run.attempts"] == 2
        assert "RunTimeout: the run went on longer than its 0.001 s (timeout_s)" in row["run.error"]
        assert row["run.first_error"] == row["run.error"]
    assert [f["run"] for f in result["failures"]] == [0, 1]


def test_the_shipped_campaigns_and_the_help_show_the_papers_question(capsys):
    smoke = load_campaign("smoke").runs()
    assert len(smoke) <= 12 and {r["kind"] for r in smoke} == {"healthy", "faulted"}
    sweep = load_campaign("paper-mass-sweep").runs()
    scales = sorted({r["fault"]["scale"] for r in sweep if r["fault"]})
    assert scales[0] == 1.02 and scales[-1] == 1.50
    assert {(r["fault"]["kind"], r["fault"]["link"]) for r in sweep if r["fault"]} == {("link_mass", 3)}
    big = load_campaign("false-alarm-bound").runs()
    assert sum(r["kind"] == "healthy" for r in big) == 1000 and sum(r["kind"] == "faulted" for r in big) == 200
    assert cli.main(["campaign", "--help"]) == 0
    text = capsys.readouterr().out
    assert "paper-mass-sweep" in text and "scale: [1.02, 1.05" in text and "--scheduler" in text


def test_the_detection_statistic_folded_in_batches_is_the_whole_runs():
    from rtcore.analysis.detection_stats import DetectionStatistics, detection_statistics
    from rtcore.control.loop import ControlLoop
    from rtcore.records import RecordLayout

    layout = RecordLayout(ControlLoop.TASK_ORDER)
    rng = np.random.default_rng(3)
    rows = np.zeros((3000, len(layout.columns)))
    rows[:, layout.index["t_s"]] = np.arange(3000) * 1e-3
    rows[:, layout.index["Edet2_rad_s"]] = rng.normal(0, 0.01, 3000) * np.linspace(0.5, 3, 3000)
    rows[:, layout.index["Edet3_rad_s"]] = rng.normal(0, 0.02, 3000)
    whole = detection_statistics(rows, layout, (0.05, 0.08), 1.0, 2.0, 2.7)
    fold = DetectionStatistics(layout, (0.05, 0.08), 2.0, lambda: 1.0, lambda: 2.7)
    for i in range(0, 3000, 7):
        fold.add_rows(rows[i:i + 7])
    assert fold.result() == whole
    assert whole["unperturbed_until_s"] == pytest.approx(2.7)
    pre = np.abs(rows[1000:2000][:, [layout.index["Edet2_rad_s"], layout.index["Edet3_rad_s"]]]).max(axis=0)
    assert whole["peak_detection_statistic_rad_s"] == pre.tolist()
    assert any(v is not None for v in whole["first_passage_after_fault_s"].values())


def test_the_pre_fault_ratio_is_to_the_delta_the_statistic_was_held_against():
    """On a path without a per-row baseline the estimator holds Edet against
    plain_threshold_rad_s: the report's ratio (and so the campaign's delta sweep) is to that
    delta, not to threshold_rad_s."""
    import dataclasses

    from rtcore.cli.report import sim_report
    from rtcore.cli.wiring import load_scenario, planned_trajectory, run_sim
    from rtcore.config import load_config

    base = load_config()
    cfg = dataclasses.replace(base, estimator=dataclasses.replace(
        base.estimator, plain_threshold_rad_s=tuple(4.0 * d for d in base.estimator.threshold_rad_s),
        judge_without_baseline=True))
    for name, baselined in (("waypoints-once", False), ("paper-fault", True)):
        sc = dataclasses.replace(load_scenario(name), faults=())
        traj, kp, kv = planned_trajectory(cfg, sc)
        run = run_sim(cfg, sc, trajectory=traj, kp=kp, kv=kv)
        est, report = run.loop.fault_estimator, sim_report(run)
        assert (est._base_n is not None) is baselined
        delta = np.array(cfg.estimator.threshold_rad_s if baselined else cfg.estimator.plain_threshold_rad_s)
        peak = np.array(report["peak_detection_statistic_rad_s"])
        assert peak.shape == (2,) and report["alarm_time_s"] is None
        assert report["peak_detection_ratio_pre_fault"] == pytest.approx(float((peak / delta).max()), rel=1e-12)


# -- rtcore calibrate as a campaign ----------------------------------------------------------------
def _sequential_calibration(cfg, scenarios, *, runs, seed, duration_s):
    """Per run, in this process, from its whole trace: max |Edet_j| over the rows from the
    estimator's arming on, whether it was baselined, the observer's max plain and baselined
    excess (rtcore calibrate's figures, not its code)."""
    from rtcore.cli import wiring
    from rtcore.cli.calibrate_cmd import healthy_variants, quiet_config

    quiet = quiet_config(cfg)
    peaks, baselined, excess = [], [], []
    for base in scenarios:
        for sc in healthy_variants(base, runs, 0.05, seed):
            traj, kp, kv = wiring.planned_trajectory(quiet, sc)
            run = wiring.run_sim(quiet, sc, trajectory=traj, kp=kp, kv=kv, duration_s=duration_s)
            rows, index, est = run.rows, run.loop.layout.index, run.loop.fault_estimator
            assert len(rows) == round(duration_s * cfg.timing.rate_hz)        # every cycle's row
            armed = rows[:, index["t_s"]] >= est.armed_at_s
            peaks.append(np.abs(rows[armed][:, [index["Edet2_rad_s"], index["Edet3_rad_s"]]]).max(axis=0).tolist())
            baselined.append(est._base_n is not None)
            obs = run.loop.momentum_observer
            excess.append(list(obs.max_excess_nm) + list(obs.max_baselined_excess_nm))
    return peaks, baselined, np.array(excess)


def test_calibrate_on_a_dask_cluster_gives_the_thresholds_of_its_runs_one_after_another(dask_cluster, capsys):
    from rtcore.cli.wiring import load_scenario
    from rtcore.config import load_config
    from rtcore.schema import CONFIG_DIR

    config = CONFIG_DIR / "anypath.yaml"            # the momentum observer on, beside the NN estimator
    # A repeating path (the NN statistic baselined) and one that is not (the plain statistic).
    names = ["paper-fault", "waypoints-once"]
    assert cli.main(["calibrate", "--config", str(config), *[a for n in names for a in ("--scenario", n)],
                     "--runs", "2", "--duration", "3.5", "--seed", "40", "--scheduler", dask_cluster[0],
                     "--json"]) == 0
    out, err = capsys.readouterr()
    got = json.loads(out)
    assert "calibrate: healthy run 4/4" in err
    peaks, baselined, excess = _sequential_calibration(
        load_config(config, require_thresholds=False), [load_scenario(n) for n in names], runs=2, seed=40,
        duration_s=3.5)
    assert baselined == [True, True, False, False]
    assert got["per_run_max_abs_residual_rad_s"] == peaks and got["per_run_baselined"] == baselined
    assert got["threshold_rad_s"] == (1.5 * np.max(peaks[:2], axis=0)).tolist()
    assert got["per_run_momentum_max_excess_nm"] == excess[:, :2].tolist()
    assert got["momentum_threshold_nm"] == (1.5 * excess[:, :2].max(axis=0)).tolist()
    assert got["momentum_baseline_threshold_nm"] == (1.5 * excess[:, 2:].max(axis=0)).tolist()
    assert np.all(excess[:2, 2:] > 0.0)             # the repeating path's baselined excess was judged
