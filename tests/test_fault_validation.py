"""A scenario's faults are validated: keys by kind, and a time before the run's end.

Every refusal goes through the command line in-process (``main([...])``): one line on
stderr naming the file and the key, exit 2, before anything runs.
"""

from __future__ import annotations

import types

import pytest
import yaml
from rtcore.sim_plant.faults import FaultKind, FaultSpec, Profile

from rtcore.cli.main import main as rtcore_main
from rtcore.cli.replay_cmd import _recorded_scenario
from rtcore.cli.wiring import SCENARIO_DIR, Scenario, load_scenario, run_end_s
from rtcore.log.schemas import META_SCENARIO
from rtcore.schema import ConfigError, parse, to_plain
from tests import strict_json

PAPER = SCENARIO_DIR / "paper-fault.yaml"


def _scenario_file(tmp_path, faults, duration_s=0.3, name="s"):
    data = {"name": name, "duration_s": duration_s, "seed": 1,
            "path": {"kind": "bump", "start_deg": [0.0, 0.0], "amplitude_deg": [20.0, 20.0], "period_s": 10.0},
            "sensors": {"ideal": False}, "faults": faults}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _refused(capsys, argv, *needles):
    assert rtcore_main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    for n in needles:
        assert n in err, err
    return err


BAD_KEYS = [
    ({"kind": "torque_derating", "joint": 2, "link": 3, "scale": 0.6, "time_s": 0.1}, "faults[0].link",
     "torque_derating"),
    ({"kind": "viscous_friction", "joint": 3, "link": 2, "scale": 1.5, "time_s": 0.1}, "faults[0].link",
     "viscous_friction"),
    ({"kind": "coulomb_friction", "link": 3, "scale": 1.5, "time_s": 0.1}, "faults[0].link", "coulomb_friction"),
    ({"kind": "link_mass", "link": 3, "joint": 3, "scale": 1.2, "time_s": 0.1}, "faults[0].joint", "link_mass"),
    ({"kind": "payload", "joint": 3, "scale": 2.0, "time_s": 0.1}, "faults[0].joint", "payload"),
    ({"kind": "payload", "link": 3, "scale": 2.0, "time_s": 0.1}, "faults[0].link", "payload"),
    # tau_s without `profile: incipient` leaves the fault abrupt: a mistake, refused.
    ({"kind": "link_mass", "scale": 1.2, "time_s": 0.1, "tau_s": 0.3}, "faults[0].tau_s", "abrupt link_mass"),
    ({"kind": "link_mass", "scale": 0.0, "time_s": 0.1}, "faults[0].scale", "> 0"),
    ({"kind": "payload", "scale": -1.0, "time_s": 0.1}, "faults[0].scale", "minimum"),
    ({"kind": "torque_derating", "scale": 1.5, "time_s": 0.1}, "faults[0].scale", "(0, 1]"),
]


@pytest.mark.parametrize("fault, key, what", BAD_KEYS, ids=[f"{b[0]['kind']}-{b[1]}" for b in BAD_KEYS])
def test_a_key_the_fault_does_not_take_is_refused(tmp_path, capsys, fault, key, what):
    path = _scenario_file(tmp_path, [{"kind": "link_mass", "scale": 1.1, "time_s": 0.05}, fault])
    key = key.replace("faults[0]", "faults[1]")        # the first fault is fine: the index is named
    _refused(capsys, ["sim", "--scenario", str(path)], str(path), key, what)


def test_the_refusal_lists_the_keys_the_fault_takes(tmp_path, capsys):
    path = _scenario_file(tmp_path, [{"kind": "torque_derating", "joint": 2, "link": 3, "scale": 0.6,
                                      "time_s": 0.1}])
    err = _refused(capsys, ["sim", "--scenario", str(path)])
    assert "(its keys: joint, kind, profile, scale, time_s)" in err


@pytest.mark.parametrize("time_s", [0.3, 0.5])
def test_a_fault_at_or_after_the_scenarios_end_is_refused(tmp_path, capsys, time_s):
    path = _scenario_file(tmp_path, [{"kind": "link_mass", "scale": 1.1, "time_s": 0.1},
                                     {"kind": "link_mass", "scale": 1.1, "time_s": time_s}])
    err = _refused(capsys, ["sim", "--scenario", str(path)], str(path), "faults[1].time_s", "duration_s, 0.3 s")
    assert "--duration" not in err


@pytest.mark.parametrize("argv", [
    ["sim", "--scenario", "paper-fault", "--duration", "3"],
    ["sim", "--scenario", "paper-fault", "--duration", "4"],             # at the end: never acts
    ["bench", "--scenario", "paper-fault", "--duration", "2", "--no-log"],
    ["run", "--sim-plant", "--scenario", "paper-fault", "--duration", "1.5"],
], ids=["sim-before", "sim-at", "bench", "run"])
def test_a_duration_option_that_ends_the_run_before_the_fault_is_named(capsys, argv):
    d = argv[argv.index("--duration") + 1]
    _refused(capsys, argv, str(PAPER), "faults[0].time_s", f"--duration {d} s")


def test_bench_refuses_by_its_default_duration(tmp_path, capsys):
    path = _scenario_file(tmp_path, [{"kind": "link_mass", "scale": 1.1, "time_s": 12.0}], duration_s=20.0)
    _refused(capsys, ["bench", "--scenario", str(path), "--no-log"], str(path), "faults[0].time_s",
             "--duration 10 s")


ACCEPTED = [
    {"kind": "link_mass", "link": 2, "scale": 1.2, "time_s": 0.1},
    {"kind": "link_mass", "scale": 1.2, "time_s": 0.1, "profile": "incipient", "tau_s": 0.05},
    {"kind": "viscous_friction", "joint": 3, "scale": 1.5, "time_s": 0.15},
    {"kind": "coulomb_friction", "scale": 0.0, "time_s": 0.15},
    {"kind": "payload", "scale": 2.0, "time_s": 0.2, "profile": "incipient", "tau_s": 0.1},
    {"kind": "payload", "scale": 0.0, "time_s": 0.2},
    {"kind": "torque_derating", "joint": 3, "scale": 0.5, "time_s": 0.25, "profile": "abrupt"},
]


def test_every_kind_with_its_own_keys_runs(tmp_path, capsys):
    path = _scenario_file(tmp_path, ACCEPTED)
    assert rtcore_main(["sim", "--scenario", str(path), "--json"]) == 0
    out = strict_json.loads(capsys.readouterr().out)
    assert out["cycles"] == 300 and out["fault_in_run"] and out["fault_time_s"] == 0.1


def test_a_longer_duration_option_lets_a_later_fault_act(tmp_path, capsys):
    # The run's end is the option's, not the scenario's: a fault after duration_s is fine.
    path = _scenario_file(tmp_path, [{"kind": "link_mass", "scale": 1.1, "time_s": 0.35}], duration_s=0.3)
    assert rtcore_main(["sim", "--scenario", str(path), "--duration", "0.4", "--json"]) == 0
    out = strict_json.loads(capsys.readouterr().out)
    assert out["cycles"] == 400 and out["fault_in_run"] and out["fault_time_s"] == 0.35


def test_run_end_is_the_option_or_the_scenario():
    sc = load_scenario("paper-fault")
    assert run_end_s(sc) == 7.0
    assert run_end_s(sc, 4.5) == 4.5
    with pytest.raises(ConfigError, match=r"--rate-free 4 s"):
        run_end_s(sc, 4.0, option="--rate-free")


@pytest.mark.parametrize("fault", ACCEPTED, ids=[f["kind"] for f in ACCEPTED])
def test_what_to_plain_writes_parses_again(fault):
    f = parse(FaultSpec, fault, file="x.yaml", key="faults[0]")
    plain = to_plain(f)
    assert set(plain) == FaultSpec.keys_of(f.kind, f.profile)
    assert parse(FaultSpec, plain) == f


def test_a_derating_is_written_without_a_link():
    f = FaultSpec(FaultKind.TORQUE_DERATING, time_s=1.0, scale=0.5, joint=3)
    assert to_plain(f) == {"kind": "torque_derating", "time_s": 1.0, "scale": 0.5, "joint": 3,
                           "profile": "abrupt"}
    g = FaultSpec(FaultKind.PAYLOAD, time_s=1.0, scale=2.0, profile=Profile.INCIPIENT, tau_s=0.3)
    assert to_plain(g) == {"kind": "payload", "time_s": 1.0, "scale": 2.0, "profile": "incipient", "tau_s": 0.3}


def test_a_log_written_before_the_check_still_replays_its_scenario():
    """Logs recorded every key of every fault (``link`` and ``tau_s`` on a derating); the
    replay drops the ones the fault does not take, which that run ignored."""
    old = {"name": "old", "duration_s": 7.0,
           "faults": [{"kind": "torque_derating", "time_s": 4.0, "scale": 0.75, "link": 3, "joint": 2,
                       "profile": "abrupt", "tau_s": 0.1},
                      {"kind": "payload", "time_s": 5.0, "scale": 2.0, "link": 3, "joint": 2,
                       "profile": "incipient", "tau_s": 0.2}]}
    data = types.SimpleNamespace(metadata={META_SCENARIO: {"yaml": yaml.safe_dump(old)}}, path="old.mcap")
    sc = _recorded_scenario(data)
    assert isinstance(sc, Scenario)
    assert sc.faults == (FaultSpec(FaultKind.TORQUE_DERATING, time_s=4.0, scale=0.75, joint=2),
                         FaultSpec(FaultKind.PAYLOAD, time_s=5.0, scale=2.0, profile=Profile.INCIPIENT,
                                   tau_s=0.2))
