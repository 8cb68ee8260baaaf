"""Every numeric command-line value is validated where it enters: one line, exit 2."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from rtcore.cli import main as cli
from rtcore.cli.args import number

FAULT_TREE = str(cli.__file__).rsplit("/rtcore/", 1)[0] + "/config/fault_tree.yaml"
POSITIONAL = {"fault-tree": [FAULT_TREE], "replay": ["no-such.mcap"]}


def _options():
    """(command, option string, its argparse type) for every option of every rtcore command,
    and of the sim-plant and rtlog commands."""
    from rtcore.tools.rtlog import cli as rtlog_cli

    from rtcore.cli import sim_plant_cmd

    for name in cli.COMMANDS:
        parser = cli.build_parser([name])
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        for action in sub.choices[name]._actions:
            if action.option_strings:
                yield name, action.option_strings[-1], action.type
    for action in sim_plant_cmd.build_parser()._actions:
        if action.option_strings:
            yield "sim-plant", action.option_strings[-1], action.type
    sub = next(a for a in rtlog_cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    for name, parser in sub.choices.items():
        for action in parser._actions:
            if action.option_strings:
                yield f"rtlog {name}", action.option_strings[-1], action.type


def _main(command: str):
    """The program's main and the words before the option (rtcore's and rtlog's sub-command)."""
    from rtcore.tools.rtlog import cli as rtlog_cli

    from rtcore.cli import sim_plant_cmd

    if command == "sim-plant":
        return sim_plant_cmd.main, [], "sim-plant"
    if command.startswith("rtlog "):
        return rtlog_cli.main, [command.split()[1], "no-such.mcap"], command
    return cli.main, [command, *POSITIONAL.get(command, [])], f"rtcore {command}"


def _refused(tp: number):
    """Values the option must refuse: not numbers, not finite, and past each of its bounds."""
    out = ["nan", "inf", "-inf", "abc", ""]
    b = tp.bounds
    if "gt" in b:
        out.append(repr(b["gt"]))
    if "min" in b:
        out.append(str(b["min"] - 1))
    if "max" in b:
        out.append(str(b["max"] + 1))
    if tp.tp is int:
        out.append("2.5")
    return out


OPTIONS = list(_options())
NUMERIC = [(c, o, t) for c, o, t in OPTIONS if isinstance(t, number)]


def test_every_typed_option_is_validated_by_rtcore_cli_args():
    # A number is a `number`; other typed values are paths (an output) or existing files. A bare int or float, or a
    # converter of the command's own, would let through what the config refuses.
    from rtcore.cli.args import existing_file, live_address, node_ids

    other = [(c, o, t) for c, o, t in OPTIONS
             if t is not None and not isinstance(t, number) and t not in (str, Path, existing_file, node_ids, live_address)]
    assert not other, f"options parsed without the shared validation: {other}"
    assert len(NUMERIC) >= 14


@pytest.mark.parametrize("command, option, tp", NUMERIC, ids=[f"{c} {o}" for c, o, _ in NUMERIC])
def test_every_numeric_option_refuses_bad_values_in_one_line(command, option, tp, capsys):
    main, before, prog = _main(command)
    for value in _refused(tp):
        code = main([*before, option, value])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2, (option, value)
        assert len(err) == 1 and err[0].startswith(f"{prog}: error: argument {option}"), err


def test_a_number_reads_as_the_config_reads_it():
    assert number(float, gt=0.0)("1e3") == 1000.0
    assert number(int, min=1)("1_000") == 1000
    with pytest.raises(argparse.ArgumentTypeError, match="expected an integer"):
        number(int, min=1)("1e3")
    with pytest.raises(argparse.ArgumentTypeError, match="below the minimum 1"):
        number(int, min=1)("0")


def test_the_four_durations_of_the_issue(capsys):
    for value in ("nan", "-1", "0", "inf"):
        assert cli.main(["sim", "--duration", value]) == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1
