"""Soaks (issue 23, slow): memory does not grow with a run's length, and the log of a long run
is complete and indexed.

``rtcore sim --duration 3600 --log`` (lockstep, every cycle recorded losslessly), ``rtcore
replay`` of that log (read as the replay goes) and ``rtcore run --sim-plant --duration 600
--log`` (the daemon on the wall clock, the in-process CAN drives), each against the same
command for 60 s (the replay: of the 60-s sim's log): peak RSS (``rtcore.tools.peak_rss``,
the largest process of the run's tree) within 50 MB. The figures are printed (``-s``) for
docs/results.md. Nice'd: they take ~20 min together on the 2-core development machine.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from rtcore.tools.peak_rss import measure

pytestmark = pytest.mark.slow

RSS_GROWTH_MB = 50.0


def _bin(name: str) -> str:
    return os.path.join(os.path.dirname(sys.executable), name)


def _run(tmp_path, label: str, argv: list[str]) -> tuple[dict, dict]:
    out = tmp_path / f"{label}.json"
    err = tmp_path / f"{label}.err"
    with open(out, "w") as fo, open(err, "w") as fe:
        r = measure(["nice", "-n", "10", *argv], stdout=fo, stderr=fe)
    report = json.loads(out.read_text()) if out.stat().st_size else {}
    print(f"{' '.join(argv)}: exit {r['exit_status']}, {r['wall_s']:.0f} s wall, peak RSS "
          f"{r['peak_rss_mb']:.1f} MB (main {r['main_peak_rss_mb']:.1f} MB)")
    assert r["exit_status"] == 0, err.read_text()[-2000:]
    return r, report


def _log_complete(path, *, lossy: bool = False) -> dict:
    """rtlog doctor (exit 0: the file is whole and indexed, every record there) and rtlog info of
    a log. ``lossy``: a wall-clock run's recorder drops rows when its writer falls behind (it
    never makes the loop wait); the only problems doctor may name are those drops and the
    sequence gaps they leave."""
    doctor = subprocess.run([_bin("rtlog"), "doctor", str(path), "--json"], capture_output=True, text=True,
                            check=False)
    report = json.loads(doctor.stdout)
    info = json.loads(subprocess.run([_bin("rtlog"), "info", str(path), "--json"], capture_output=True,
                                     text=True, check=True).stdout)
    if lossy and doctor.returncode == 1:
        print(f"{path.name}: rtlog doctor: {report['problems']}")
        assert all("(ring full)" in p or "sequence gap" in p for p in report["problems"]), report["problems"]
        assert info["missing_records"] == info["dropped"]["dropped_rows"]
    else:
        assert doctor.returncode == 0, doctor.stdout[-2000:]
    assert report["truncated_at"] is None and info["indexed"]
    return {"doctor": report, "info": info}


def _growth(name: str, runs: dict, long_s: int) -> float:
    """Peak RSS of the ``long_s`` run less the 60-s run's (``runs``: seconds -> ``_run``'s), printed."""
    short, long = runs[60][0], runs[long_s][0]
    growth = long["peak_rss_mb"] - short["peak_rss_mb"]
    print(f"{name}: peak RSS 60 s {short['peak_rss_mb']:.1f} MB, {long_s} s {long['peak_rss_mb']:.1f} MB "
          f"(+{growth:.1f} MB)")
    return growth


def _soak(tmp_path, name: str, argv: list[str], long_s: int, *, lossy: bool = False) -> tuple[dict, dict]:
    """``argv`` for 60 s, then for ``long_s``, each recording a log (``tmp_path / f"{name}{s}.mcap"``):
    the long run's report and its log's ``rtlog info`` (its peak RSS held against the 60-s run's)."""
    runs = {}
    for seconds in (60, long_s):
        log = tmp_path / f"{name}{seconds}.mcap"
        runs[seconds] = _run(tmp_path, f"{name}{seconds}", [_bin("rtcore"), *argv, "--duration", str(seconds),
                                                            "--log", str(log), "--json"])
    assert _growth(name, runs, long_s) < RSS_GROWTH_MB
    return runs[long_s][1], _log_complete(tmp_path / f"{name}{long_s}.mcap", lossy=lossy)["info"]


@pytest.fixture(scope="module")
def sim_hour(tmp_path_factory):
    """The sim soak: the hour's report, its log's rtlog info, and the directory of both logs."""
    tmp = tmp_path_factory.mktemp("sim_soak")
    report, info = _soak(tmp, "sim", ["sim"], 3600)
    return report, info, tmp


def test_sim_for_an_hour_in_the_memory_of_a_minute(sim_hour):
    report, info, _ = sim_hour
    assert report["cycles"] == 3_600_000 and report["stop_reason"] == "completed"
    assert report["trace"]["complete"] is False and report["trace"]["kept_cycles"] <= report["trace"]["keep_rows"]
    assert info["indexed"] and info["records"] == 3_600_000 and info["missing_records"] == 0
    assert info["dropped"]["dropped_rows"] == 0


def test_the_replay_of_an_hour_in_the_memory_of_a_minute(sim_hour):
    """The hour's log replayed: every cycle, every command the recorded one."""
    _, _, tmp = sim_hour
    runs = {s: _run(tmp, f"replay{s}", [_bin("rtcore"), "replay", str(tmp / f"sim{s}.mcap"), "--json"])
            for s in (60, 3600)}
    assert _growth("replay", runs, 3600) < RSS_GROWTH_MB
    report = runs[3600][1]
    assert report["identical"] and report["cycles"] == report["recorded_cycles"] == 3_600_000
    assert report["stop_reason"] == "requested" and report["sequence_gaps"] == 0


def _memory_soak_config(tmp_path) -> str:
    """The shipped config with the deadline safe stop out of reach: this soak measures memory
    and the log, and a busy CI host missing ten periods in a row is not what it is about (the
    deadline rule has its fake-clock tests and the benchmark)."""
    import yaml

    config_dir = Path(__file__).resolve().parents[1] / "config"
    data = yaml.safe_load((config_dir / "rtcore.yaml").read_text())
    data["control"]["robot"] = str(config_dir / data["control"].get("robot", "puma560.yaml"))
    if data.get("estimator", {}).get("threshold_file"):
        data["estimator"]["threshold_file"] = str(config_dir / data["estimator"]["threshold_file"])
    data["timing"]["max_consecutive_misses"] = 1 << 30
    path = tmp_path / "soak.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def test_the_daemon_for_ten_minutes_in_the_memory_of_one(tmp_path):
    report, info = _soak(tmp_path, "run", ["run", "--sim-plant", "--scenario", "nominal", "--status-interval", "0",
                                           "--config", _memory_soak_config(tmp_path)], 600, lossy=True)
    assert report["stop_reason"] == "requested" and report["trace"]["cycles"] >= 600_000
    print(f"run: deadline misses {report['executive']['deadline_misses']}; log {info['records']} records, "
          f"{info['missing_records']} missing, dropped {info['dropped']['dropped_rows']}")
    # A wall-clock run's ring may drop rows under load; the log says so, and holds the rest.
    assert info["indexed"] and info["records"] + info["dropped"]["dropped_rows"] >= 600_000
