"""One assembly: every entry point builds its controller through rtcore.cli.wiring.build_controller."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest

from rtcore.cli import wiring

REPO = Path(__file__).resolve().parents[1]


def test_only_the_assembly_constructs_a_control_loop():
    # Statically: no module but the assembly calls ControlLoop(...) (tests may build their own).
    callers = []
    for path in [*(REPO / "rtcore").rglob("*.py"), *(REPO / "tools").rglob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", None)) == "ControlLoop":
                fn = next((f.name for f in ast.walk(ast.parse(path.read_text()))
                           if isinstance(f, ast.FunctionDef) and f.lineno <= node.lineno <= f.end_lineno), None)
                callers.append((str(path.relative_to(REPO)), fn))
    assert callers == [("rtcore/cli/wiring.py", "build_controller")]


@pytest.fixture
def assemblies(monkeypatch):
    """Every controller built during the test, by the entry point that asked for it."""
    built = []
    real = wiring.build_controller

    def counting(*a, **kw):
        ctl = real(*a, **kw)
        built.append(ctl)
        return ctl

    monkeypatch.setattr(wiring, "build_controller", counting)
    from rtcore.control import loop as loop_module

    real_init = loop_module.ControlLoop.__init__
    inits = []

    def init(self, *a, **kw):
        inits.append(self)
        real_init(self, *a, **kw)

    monkeypatch.setattr(loop_module.ControlLoop, "__init__", init)
    return built, inits


def _whole(ctl):
    loop = ctl.loop
    return loop.fault_estimator is not None and loop.supervisor is not None and loop.replanner is not None


def test_sim_replay_run_and_bench_build_the_whole_controller_through_the_assembly(assemblies, tmp_path, capsys):
    from rtcore.cli.main import main

    built, inits = assemblies
    log = tmp_path / "run.mcap"
    assert main(["sim", "--scenario", "nominal", "--duration", "0.3", "--log", str(log), "--json"]) == 0
    assert main(["replay", str(log), "--json"]) == 0
    assert main(["run", "--sim-plant", "--scenario", "nominal", "--duration", "0.3", "--json",
                 "--status-interval", "0"]) == 0
    assert main(["bench", "--duration", "0.3", "--no-log", "--baseline", "none", "--json"]) == 0
    capsys.readouterr()
    # One ControlLoop per controller, each built by the assembly, each the whole controller
    # but for the commissioning trials (rtcore.cli.wiring.commission: no estimator, no supervisor).
    assert len(built) >= 4 and len(inits) == len(built)
    assert [c.loop for c in built] == inits
    runs = [c for c in built if c.loop.trajectory.metadata.get("kind") != "excitation"]
    assert len(runs) >= 4 and all(_whole(c) for c in runs)


def test_the_daemon_reports_what_the_simulation_reports(tmp_path, capsys):
    # rtcore run --json carries rtcore sim --json's summary fields, computed by the same code.
    from rtcore.cli.main import main

    assert main(["sim", "--scenario", "nominal", "--duration", "0.5", "--json"]) == 0
    sim = json.loads(capsys.readouterr().out)
    assert main(["run", "--sim-plant", "--scenario", "nominal", "--duration", "0.5", "--json",
                 "--status-interval", "0"]) == 0
    run = json.loads(capsys.readouterr().out)
    for key in ("alarm_time_s", "false_alarms", "supervisor_events", "timing", "max_abs_error_rad",
                "accommodation", "priority"):
        assert key in sim and key in run, key
    assert set(run["timing"]) == set(sim["timing"])
    assert run["drives_final"] == {"2": "READY_TO_SWITCH_ON", "3": "READY_TO_SWITCH_ON"}
    assert 0.0 < run["sim_plant_us"]["share_of_period_median"] < 1.0
    assert run["stop_reason"] == "requested" and run["exit_status"] == 0
