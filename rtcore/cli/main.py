"""The ``rtcore`` command: simulate, plan, calibrate, replay, run the daemon, benchmark.

Each sub-command lives in a module of its own with ``add_parser(subparsers)``; the module is
imported only when its command runs (or its ``--help`` is asked for), as python-can imports a
backend only when it is named: ``rtcore fault-tree`` loads neither toppra nor the log writer,
and a command whose module cannot be imported fails with one line that names it and why.
Every sub-command validates its config once, at the start; a bad file or key prints one line
naming it and exits with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from rtcore.cli.args import OneLineParser, parse
from rtcore.config import ConfigError

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2

# Command -> (module, the one-line help `rtcore --help` lists; the module's parser says the same).
COMMANDS: dict[str, tuple[str, str]] = {
    "sim": ("rtcore.cli.sim_cmd", "run a scenario in lockstep simulation"),
    "demo": ("rtcore.cli.demo_cmd", "the main job on its embedded default (what `make demo` runs)"),
    "plan": ("rtcore.cli.plan_cmd", "time-optimal planning to a prescribed tolerance (Cahill's Steps 1-4)"),
    "calibrate": ("rtcore.cli.calibrate_cmd", "choose the fault-detection threshold from healthy runs"),
    "commission": ("rtcore.cli.commission_cmd", "identify the robot's own dynamics from a trial run"),
    "campaign": ("rtcore.cli.campaign_cmd", "thousands of seeded runs on a Dask cluster, with statistics and plots"),
    "fault-tree": ("rtcore.cli.fault_tree_cmd",
                   "evaluate a fuzzy fault tree: top event, importance and ranking of its events"),
    "replay": ("rtcore.cli.replay_cmd", "replay a log's measurements through the controller and compare commands"),
    "run": ("rtcore.cli.run_cmd", "the controller daemon on a CAN bus (CiA 402 drives, e.g. sim-plant)"),
    "bench": ("rtcore.cli.bench_cmd", "benchmark the controller cycle on the wall clock against a baseline"),
}


class CommandUnavailable(Exception):
    """A command's module could not be imported."""


def _chosen(argv) -> str | None:
    """The command named on the command line (the first word that is not an option)."""
    return next((a for a in argv if not a.startswith("-")), None)


def build_parser(argv=()) -> argparse.ArgumentParser:
    """The parser with the full sub-parser of the command in ``argv`` and a one-line entry
    for every other command."""
    parser = OneLineParser(
        prog="rtcore",
        description="Real-time fault-tolerant computed-torque controller for PUMA 560 joints 2-3 "
                    "(time-optimal path tracking, NN fault estimation, fuzzy supervisor).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    sub.required = True
    chosen = _chosen(argv)
    for name, (module, summary) in COMMANDS.items():
        if name != chosen:
            sub.add_parser(name, help=summary, add_help=False)
            continue
        try:
            mod = importlib.import_module(module)
        except ImportError as exc:
            raise CommandUnavailable(f"command {name!r} is unavailable: cannot import {module}: {exc}") from exc
        mod.add_parser(sub)
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        parser = build_parser(argv)
    except CommandUnavailable as exc:
        print(f"rtcore: {exc}", file=sys.stderr)
        return EXIT_FAILED
    args = parse(parser, argv)
    if isinstance(args, int):
        return args
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"rtcore: config error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("rtcore: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
