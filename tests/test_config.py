"""Every kind of config mistake gives one clear error naming the file and key, exit status 2."""

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from rtcore.cli.main import main
from rtcore.cli.wiring import load_scenario
from rtcore.config import DEFAULT_CONFIG, ConfigError, load_config

BASE = yaml.safe_load(DEFAULT_CONFIG.read_text())


def _write(tmp_path, data, name="bad.yaml"):
    p = tmp_path / name
    p.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    # The config names the robot file relative to itself: keep it resolvable.
    (tmp_path / "puma560.yaml").write_text((DEFAULT_CONFIG.parent / "puma560.yaml").read_text())
    return p


def _mutate(path, value=None, delete=False):
    data = yaml.safe_load(yaml.safe_dump(BASE))
    node = data
    for k in path[:-1]:
        node = node[k]
    if delete:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return data


CASES = [
    ("missing key", _mutate(["control", "state_filter"], delete=True), "control.state_filter", "missing"),
    ("unknown key", _mutate(["control", "kpp"], [1, 2]), "control.kpp", "unknown key"),
    ("wrong type", _mutate(["timing", "rate_hz"], "fast"), "timing.rate_hz", "expected a number"),
    ("wrong length", _mutate(["control", "kp"], [1.0]), "control.kp", "expected 2 items"),
    ("out of range", _mutate(["control", "torque_limit_nm"], [90.0, -5.0]), "control.torque_limit_nm[1]",
     "greater than 0"),
    ("bool for int", _mutate(["timing", "max_consecutive_misses"], True), "timing.max_consecutive_misses",
     "expected an integer"),
    ("missing task budget", _mutate(["timing", "tasks", "record"], delete=True), "timing.tasks.record",
     "missing budget"),
    ("nested wrong type", _mutate(["timing", "tasks", "read", "budget_us"], [1]),
     "timing.tasks.read.budget_us", "expected a number"),
    ("thinned estimator", _mutate(["timing", "tasks", "detect", "every"], 2), "timing.tasks.detect",
     "must run every cycle"),
    ("optional write", _mutate(["timing", "tasks", "write", "optional"], True), "timing.tasks.write",
     "must run every cycle"),
    ("drive mode", _mutate(["bus", "drives"], [{}, {"mode_of_operation": "sett"}]),
     "bus.drives[1].mode_of_operation", "'sett' is not one of 'set', 'check'"),
    ("drive heartbeat", _mutate(["bus", "drives"], [{"heartbeat_consumer_ms": 100}, {}]),
     "bus.drives[0].heartbeat_consumer_ms", "100 ms must exceed heartbeat_producer_ms (100 ms)"),
    ("one drive", _mutate(["bus", "drives"], [{}]), "bus.drives", "expected 2 items"),
    ("drive key", _mutate(["bus", "drives"], [{"mapping": "set"}, {}]), "bus.drives[0].mapping", "unknown key"),
    ("old heartbeat key", _mutate(["bus", "heartbeat_timeout_s"], 0.5), "bus.heartbeat_timeout_s",
     "unknown key"),
]


@pytest.mark.parametrize("label,data,key,words", CASES, ids=[c[0] for c in CASES])
def test_bad_config_names_file_and_key(tmp_path, label, data, key, words):
    p = _write(tmp_path, data)
    with pytest.raises(ConfigError) as info:
        load_config(p)
    msg = str(info.value)
    assert msg.startswith(str(p)), msg
    assert f": {key}: " in msg, msg
    assert words in msg, msg


def test_not_yaml_and_not_a_mapping_and_missing(tmp_path):
    with pytest.raises(ConfigError, match=r"not valid YAML at line 3, column 1"):
        load_config(_write(tmp_path, "control:\n  kp: [1, 2\n"))
    with pytest.raises(ConfigError, match="expected a mapping at the top level"):
        load_config(_write(tmp_path, "- 1\n- 2\n"))
    with pytest.raises(ConfigError, match="file not found"):
        load_config(tmp_path / "nope.yaml")


def test_bad_scenario_names_key(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text(yaml.safe_dump({"name": "x", "duration_s": 1.0,
                                 "faults": [{"kind": "link_mass", "time_s": 1.0, "scale": 1.1, "link": 4}]}))
    with pytest.raises(ConfigError, match=r"faults\[0\]\.link: 4 is above the maximum 3"):
        load_scenario(str(p))
    p.write_text(yaml.safe_dump({"name": "x", "duration_s": 1.0, "faults": [{"kind": "melt", "time_s": 1,
                                                                             "scale": 1}]}))
    with pytest.raises(ConfigError, match=r"faults\[0\]\.kind: 'melt' is not one of"):
        load_scenario(str(p))
    with pytest.raises(ConfigError, match="no scenario named 'nope'"):
        load_scenario("nope")


def test_cli_exit_2_and_no_traceback(tmp_path):
    p = _write(tmp_path, _mutate(["control", "kv"], "x"))
    assert main(["sim", "--config", str(p), "--duration", "0.01"]) == 2
    proc = subprocess.run([sys.executable, "-m", "rtcore.cli", "sim", "--config", str(p)],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert f"{p}: control.kv: expected a list" in proc.stderr


def test_shipped_configs_load():
    load_config()
    for name in [p.stem for p in (Path(DEFAULT_CONFIG).parent / "scenarios").glob("*.yaml")]:
        load_scenario(name)


def test_commands_are_imported_on_demand_and_their_help_is_the_tables():
    import importlib

    from rtcore.cli import main as cli

    for name, (module, summary) in cli.COMMANDS.items():
        parser = cli.build_parser([name])
        action = next(a for a in parser._subparsers._group_actions)
        choices = {c.dest: c.help for c in action._choices_actions}
        assert choices[name] == summary, name          # the module's own help line matches the table
        assert importlib.import_module(module).add_parser


def test_a_command_whose_module_fails_to_import_is_one_line_naming_it(monkeypatch, capsys):
    from rtcore.cli import main as cli

    monkeypatch.setitem(cli.COMMANDS, "sim", ("rtcore.cli.no_such_cmd", "x"))
    assert cli.main(["sim"]) == cli.EXIT_FAILED
    err = capsys.readouterr().err.strip()
    assert err == ("rtcore: command 'sim' is unavailable: cannot import rtcore.cli.no_such_cmd: "
                   "No module named 'rtcore.cli.no_such_cmd'")
    assert cli.main(["fault-tree", "config/fault_tree.yaml", "--json"]) == cli.EXIT_OK   # the others still work


def test_numbers_are_read_as_people_write_them(tmp_path):
    # YAML 1.1 (PyYAML's default) reads 1e6 and 1.0e12 as strings, 013 as octal 11, 1:30 as 90.
    from rtcore.schema import parse_yaml

    got = parse_yaml("a: 1e6\nb: 1.0e12\nc: 1_000\nd: -2E-3\ne: .5\nf: 0x1F\ng: .inf\nh: 7\n"
                     "i: 013\nj: 1:30\nk: 2.5e+3\nl: yes\n")
    assert got == {"a": 1e6, "b": 1e12, "c": 1000, "d": -0.002, "e": 0.5, "f": 31, "g": float("inf"),
                   "h": 7, "i": "013", "j": "1:30", "k": 2500.0, "l": True}
    assert isinstance(got["c"], int) and isinstance(got["a"], float)
    text = (DEFAULT_CONFIG.read_text().replace("robot: puma560.yaml", f"robot: {DEFAULT_CONFIG.parent / 'puma560.yaml'}")
            .replace("threshold_file: thresholds.yaml", f"threshold_file: {DEFAULT_CONFIG.parent / 'thresholds.yaml'}"))
    assert "  rate_hz: 1000\n" in text
    p = tmp_path / "rtcore.yaml"
    p.write_text(text.replace("  rate_hz: 1000\n", "  rate_hz: 1e3\n", 1))
    assert load_config(p).timing.rate_hz == 1000.0
    p.write_text(text.replace("  rate_hz: 1000\n", "  rate_hz: 013\n", 1))
    with pytest.raises(ConfigError, match="rate_hz"):
        load_config(p)


def test_the_anypath_config_is_the_shipped_one_but_for_issue_25s_keys():
    """config/anypath.yaml turns issue 25's detection on; everything else is config/rtcore.yaml."""
    from rtcore.config import CONFIG_DIR, load_yaml

    shipped, anypath = load_yaml(CONFIG_DIR / "rtcore.yaml"), load_yaml(CONFIG_DIR / "anypath.yaml")
    differ = {"momentum_observer", "identification", "fault_tree"}
    for section in set(shipped) | set(anypath):
        if section in differ:
            continue
        a, b = dict(shipped.get(section) or {}), dict(anypath.get(section) or {})
        if section == "estimator":
            for key in ("threshold_file", "baseline_band_rad_s", "judge_without_baseline"):
                a.pop(key, None), b.pop(key, None)
        if section == "supervisor":
            for key in ("hypotheses", "evidence"):
                a.pop(key), b.pop(key)
        assert a == b, section
    assert anypath["momentum_observer"]["enabled"] and anypath["identification"]["enabled"]
    assert not shipped["momentum_observer"]["enabled"] and not shipped["identification"]["enabled"]
    assert {k: v for k, v in anypath["momentum_observer"].items() if k != "enabled"} == \
        {k: v for k, v in shipped["momentum_observer"].items() if k != "enabled"}
