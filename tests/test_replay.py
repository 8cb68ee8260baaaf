"""Replay: recorded measurements through the same loop give the recorded commands back exactly."""

import dataclasses
import itertools

import pytest
import yaml
from rtcore.drivers.base import HalError, create_backend

from rtcore.cli.main import main as rtcore_main
from rtcore.cli.replay_cmd import replay
from rtcore.cli.wiring import Scenario, run_sim
from rtcore.config import CONFIG_DIR, parse
from rtcore.log.reader import read_log
from rtcore.records import DriveStatus
from tests import strict_json

FAULT_SCENARIO = {
    # The estimator arms at estimator.arm_after_s (3 s): the fault comes after it.
    "name": "mass_fault_short", "duration_s": 4.0, "seed": 3,
    "path": {"kind": "bump", "start_deg": [0.0, 0.0], "amplitude_deg": [20.0, 20.0], "period_s": 1.0},
    "plant": {"mass_scale": [1.0, 1.03], "viscous_scale": [1.05, 1.0], "coulomb_scale": [1.05, 1.0]},
    "sensors": {"ideal": False},
    "faults": [{"kind": "link_mass", "time_s": 3.3, "scale": 1.3, "link": 3}],
}


@pytest.fixture(scope="module")
def fault_log(tmp_path_factory, cfg):
    path = tmp_path_factory.mktemp("replay") / "fault.mcap"
    run = run_sim(cfg, parse(Scenario, FAULT_SCENARIO), log_path=path)
    return run, path


def test_replay_with_the_recorded_config_reproduces_every_command(fault_log):
    run, path = fault_log
    r = replay(path)
    assert r["cycles"] == r["recorded_cycles"] == len(run.rows) == 4000
    assert r["max_abs_torque_diff_nm"] == 0.0
    assert r["first_divergence_cycle"] is None
    assert r["identical"] and r["first_difference_by_column"] == {}
    assert r["stop_reason"] == "requested"          # the backend reported ENDED
    # The run is not trivial: the estimator ran (its residual raised alarms) on a faulted plant.
    assert r["recorded"]["first_alarm_t_s"] is not None


def test_replay_cli_json_fields(fault_log, capsys):
    _, path = fault_log
    assert rtcore_main(["replay", str(path), "--json"]) == 0
    r = strict_json.loads(capsys.readouterr().out)
    assert {"cycles", "max_abs_torque_diff_nm", "first_divergence_cycle", "timing"} <= set(r)
    assert r["max_abs_torque_diff_nm"] == 0 and r["first_divergence_cycle"] is None
    assert {"wall_s", "realtime_factor", "tasks"} <= set(r["timing"])


def test_what_if_config_acts_differently(fault_log, tmp_path):
    _run, path = fault_log
    plain = yaml.safe_load((CONFIG_DIR / "rtcore.yaml").read_text())
    plain["control"]["robot"] = str(CONFIG_DIR / plain["control"]["robot"])
    est = plain.get("estimator", {})
    if est.get("threshold_file"):
        est["threshold_file"] = str(CONFIG_DIR / est["threshold_file"])
    plain["control"]["kp"] = [120.0, 600.0]
    plain["control"]["kv"] = [22.0, 49.0]
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump(plain))
    r = replay(path, config=other)
    assert r["what_if"] and not r["identical"]
    assert r["max_abs_torque_diff_nm"] > 0.1
    assert r["first_divergence_cycle"] is not None
    assert r["gains"] == {"kp": [120.0, 600.0], "kv": [22.0, 49.0]}
    # Same measurements: the commanded torque differs exactly by the PD terms' change.
    data = read_log(path)
    assert r["cycles"] == len(data.rows)


def test_replay_backend_serves_rows_then_reports_ended(fault_log):
    _, path = fault_log
    data = read_log(path)
    rows = data.rows[:3]
    hal = create_backend("replay", rows=rows, columns=data.layout.columns, torque_limit_nm=(90.0, 90.0))
    with hal:
        got = [hal.read() for _ in range(4)]
    assert [m.status for m in got] == [DriveStatus.ENABLED] * 3 + [DriveStatus.ENDED]
    i = data.layout.index
    for m, row in zip(got, rows):
        assert m.counts == (int(row[i["counts2"]]), int(row[i["counts3"]]))
        assert m.position_rad == (row[i["q2_meas_rad"]], row[i["q3_meas_rad"]])
        assert m.torque_actual_nm == (row[i["tau2_actual_nm"]], row[i["tau3_actual_nm"]])
        assert m.stamp_ns == int(row[i["stamp_ns"]]) and m.velocity_rad_s is None
    assert got[3].position_rad == got[2].position_rad


def test_ideal_velocity_sensor_run_replays_exactly(tmp_path, cfg):
    sc = dict(FAULT_SCENARIO, name="ideal_short", duration_s=0.6, sensors={"ideal": True}, faults=[])
    path = tmp_path / "ideal.mcap"
    run_sim(cfg, parse(Scenario, sc), log_path=path)
    r = replay(path)
    assert r["identical"] and r["max_abs_torque_diff_nm"] == 0.0


def test_paced_replay_runs_on_the_wall_clock(fault_log, tmp_path, cfg):
    sc = dict(FAULT_SCENARIO, name="short", duration_s=0.2, faults=[])
    path = tmp_path / "short.mcap"
    # Pacing is under test, not the overrun policy: a loaded machine misses 250-us periods
    # in a row, and the recorded config is the one the replay runs.
    patient = dataclasses.replace(cfg, timing=dataclasses.replace(cfg.timing, max_consecutive_misses=1 << 30))
    run_sim(patient, parse(Scenario, sc), log_path=path)
    r = replay(path, speed=4.0)
    assert r["timing"]["clock"] == "wall x4" and r["stop_reason"] == "requested"
    # A period the machine could not keep is lost with its sample, as on the real drives.
    skipped = r["timing"]["skipped_periods"]
    assert r["cycles"] <= 200 <= r["cycles"] + skipped
    if skipped == 0:
        assert r["identical"]


def test_replay_errors_are_one_line(tmp_path, capsys):
    assert rtcore_main(["replay", str(tmp_path / "missing.mcap")]) == 2
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    assert rtcore_main(["replay", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "no such file" in err[0] and "not an MCAP file" in err[1]



def test_the_replay_serves_the_recorded_spans_of_skipped_releases(cfg):
    """Run on a clock that misses deadlines: each sample spans the periods since the last (the
    sample_periods column), and the replay backend serves them with those spans, summed over
    the rows a paced replay skips; a log from before the column serves every sample as one
    period, as it ran."""
    import numpy as np

    from tests.clocks import LateWakeClock

    sc = dict(FAULT_SCENARIO, name="late_short", duration_s=2.0)
    run = run_sim(cfg, parse(Scenario, sc), clock=LateWakeClock(cfg.timing.period_ns, 137))
    lay, rows = run.loop.layout, run.rows
    periods = lay.col(rows, "sample_periods")
    assert periods.max() == 2 and (periods > 1).sum() >= 5
    steps = np.diff(lay.col(rows, "t_s")) * cfg.timing.rate_hz
    assert np.array_equal(steps.round(), periods[1:])          # the spans are the skipped releases
    old_cols = [c for c in lay.columns if c != "sample_periods"]
    old_rows = rows[:, [lay.index[c] for c in old_cols]]
    for cols, data, want in ((lay.columns, rows, periods.tolist()), (old_cols, old_rows, [1] * len(rows))):
        hal = create_backend("replay", rows=data, columns=cols, torque_limit_nm=(90.0, 90.0))
        with hal:
            got = [hal.read().sample_periods for _ in range(len(rows))]
        assert got == [1] + want[1:]
    # Paced, the executive's cycle may run ahead of the rows: a read that skips rows spans theirs,
    # here across the first row that spans two periods.
    first = int(np.flatnonzero(periods > 1)[0])
    at = [0, first - 3, first + 2, first + 3, first + 140]
    hal = create_backend("replay", rows=rows, columns=lay.columns, torque_limit_nm=(90.0, 90.0))
    cycle = iter(at)
    hal.cycle_of = lambda: next(cycle)
    with hal:
        got = [hal.read().sample_periods for _ in range(len(at))]
    want = [1] + [int(periods[a + 1:b + 1].sum()) for a, b in itertools.pairwise(at)]
    assert got == want and want[2] == 5 + 1          # five rows, one of them two periods
    broken = rows.copy()
    broken[3, lay.index["sample_periods"]] = np.nan
    with pytest.raises(HalError, match="row 3 has sample_periods nan"):
        create_backend("replay", rows=broken, columns=lay.columns, torque_limit_nm=(90.0, 90.0))


def test_the_lockstep_replay_of_a_late_run_reproduces_its_state_estimate(tmp_path, cfg):
    """The encoder filter depends on the recorded measurements, references and spans only: a
    lockstep replay of a run with skipped releases gives its velocity estimate back exactly
    (the estimator's time-driven logic drifts by the skipped periods: not compared here)."""
    from tests.clocks import LateWakeClock

    sc = dict(FAULT_SCENARIO, name="late_log", duration_s=2.0, faults=[])
    path = tmp_path / "late.mcap"
    run = run_sim(cfg, parse(Scenario, sc), log_path=path, clock=LateWakeClock(cfg.timing.period_ns, 137))
    assert (run.loop.layout.col(run.rows, "sample_periods") > 1).sum() >= 5
    assert len(read_log(path).rows) == len(run.rows) == 2000 - run.loop.executive.stats.skipped_periods
    r = replay(path)
    assert r["cycles"] == len(run.rows)
    assert "qd2_est_rad_s" not in r["first_difference_by_column"]
    assert "qd3_est_rad_s" not in r["first_difference_by_column"]


def test_a_streamed_log_gives_the_rows_read_whole_from_any_row(fault_log, monkeypatch):
    """open_log's batches are read_log's rows, in order, from any row on (its seek table)."""
    import numpy as np

    from rtcore.log import reader
    from rtcore.log.reader import open_log

    _, path = fault_log
    whole = read_log(path).rows
    monkeypatch.setattr(reader, "STREAM_BATCH_ROWS", 256)
    monkeypatch.setattr(reader, "SEEK_ROWS", 256)
    log = open_log(path)
    assert log.cycles == len(whole) == 4000 and len(log.seek) > 4
    assert log.layout.columns == read_log(path).layout.columns
    for start in (0, 1, 255, 256, 1999, 3999, 4000):
        got = [(first, rows) for first, rows in log.batches(start)]
        assert [f for f, _ in got] == sorted(f for f, _ in got) and (not got or got[0][0] == start)
        rows = np.concatenate([r for _, r in got]) if got else np.empty((0, whole.shape[1]))
        assert np.array_equal(rows, whole[start:], equal_nan=True)


def test_the_replay_holds_a_bounded_window_of_the_log(cfg, tmp_path, monkeypatch):
    """A replay reads its log as it goes: the recorded rows held at once (the backend's and the
    comparison's, which lags by at most the trace's ring) stay far below the log's length."""
    from rtcore.drivers import mcap_replay

    from rtcore.log import reader
    from rtcore.records import TRACE_PENDING_ROWS

    sc = dict(FAULT_SCENARIO, name="longer", duration_s=12.0, faults=[])
    path = tmp_path / "longer.mcap"
    run_sim(cfg, parse(Scenario, sc), log_path=path)
    monkeypatch.setattr(reader, "STREAM_BATCH_ROWS", 64)
    monkeypatch.setattr(mcap_replay, "READ_AHEAD_ROWS", 128)
    held = [0]
    pull = mcap_replay._Feed.pull

    def counting_pull(feed):
        got = pull(feed)
        batches = {id(rows): len(rows) for r in feed.readers for _, rows in r._held}
        held[0] = max(held[0], sum(batches.values()))
        return got

    monkeypatch.setattr(mcap_replay._Feed, "pull", counting_pull)
    r = replay(path)
    assert r["identical"] and r["cycles"] == r["recorded_cycles"] == 12000
    # The ring's 4096 rows, the batches at its two ends (64 rows each, to a chunk's end) and
    # those read ahead.
    assert 0 < held[0] <= TRACE_PENDING_ROWS + 1024 < 12000 / 2


def test_a_replanned_run_replays_exactly(tmp_path, capsys):
    """The supervisor's replan is reproduced: the recorded reference from the swap on (read from
    the log at the swap) is what the replay's replanner gives, so every command is the recorded one."""
    import numpy as np

    from rtcore.records import Mode

    path = tmp_path / "derating.mcap"
    assert rtcore_main(["sim", "--scenario", "derating", "--log", str(path), "--json"]) == 0
    assert strict_json.loads(capsys.readouterr().out)["replanned_at_s"] is not None
    r = replay(path)
    assert r["identical"] and r["max_abs_torque_diff_nm"] == 0.0 and r["cycles"] == 7000
    assert r["replayed"]["first_mode_change_t_s"] == r["recorded"]["first_mode_change_t_s"] is not None
    data = read_log(path)
    assert Mode.REPLANNED in set(np.nan_to_num(data.layout.col(data.rows, "mode")).astype(int).tolist())
