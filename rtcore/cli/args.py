"""Command-line values, validated where they enter with the rules and messages of config keys.

``number(float, gt=0.0)`` is an argparse ``type``: the option's text is read as the config
files read a number (``1e3``, ``1_000``: ``rtcore.schema.parse_yaml``) and checked as a config
key of that type and bounds would be (``rtcore.schema``: finite, ``min``, ``max``, ``gt``).
``OneLineParser`` reports a refused value as one line, ``prog: error: argument --x: why``,
with exit status 2, as a bad config key is reported.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from pathlib import Path

import yaml

from rtcore.schema import ConfigError, _convert, parse_yaml


class UsageError(Exception):
    """A command line that ``OneLineParser`` refused: ``prog`` and why."""

    def __init__(self, prog: str, message: str):
        self.prog, self.message = prog, message
        super().__init__(f"{prog}: error: {message} (see --help)")


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors raise ``UsageError`` (``parse`` reports it in one line)."""

    def error(self, message: str):
        raise UsageError(self.prog, message)


def parse(parser: argparse.ArgumentParser, argv) -> argparse.Namespace | int:
    """``parser.parse_args(argv)``, or the exit status when it ends there: 2 after a refused
    command line was reported in one line on stderr (a JSON event line when the command
    line asks for ``--log-format json``, else text), 0 after ``--help``."""
    try:
        return parser.parse_args(argv)
    except UsageError as exc:
        argv = list(argv)
        if "--log-format=json" in argv or any(a == "--log-format" and b == "json" for a, b in itertools.pairwise(argv)):
            from rtcore.cli.eventlog import EventLog

            EventLog(f"{exc.prog}:", fmt="json")(f"{exc.message} (see --help)", event="usage_error", level="error")
        else:
            print(exc, file=sys.stderr)
        return 2
    except SystemExit as exc:          # --help, --version
        return exc.code if isinstance(exc.code, int) else 0


class number:  # noqa: N801  (an argparse type, named as int and float are)
    """An argparse type: a number of type ``tp`` within ``bounds`` (``min``, ``max``, ``gt``).

    ``bounds`` are kept on the object, so a test can generate the values each option refuses."""

    def __init__(self, tp: type = float, **bounds):
        self.tp = tp
        self.bounds = bounds
        self.__name__ = tp.__name__         # argparse names the type in its messages

    def __call__(self, text: str):
        try:
            probe = float(text)
        except ValueError:
            probe = None
        if probe is not None and not math.isfinite(probe):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        try:
            value = parse_yaml(text) if text.strip() else text
        except yaml.YAMLError:          # control characters, unbalanced quotes: not a number
            value = text
        if self.tp is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        try:
            return _convert(self.tp, value, self.bounds, None, "")
        except ConfigError as exc:
            raise argparse.ArgumentTypeError(exc.message) from None

    def __repr__(self) -> str:
        return f"number({self.tp.__name__}, {', '.join(f'{k}={v}' for k, v in self.bounds.items())})"


def existing_file(text: str) -> Path:
    """An argparse type: a path to a file that exists."""
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"no such file: {text}" if not path.exists() else f"not a file: {text}")
    return path


_NODE_ID = number(int, min=1, max=127)       # CiA 301: node ids 1..127


def node_ids(text: str) -> tuple[int, int]:
    """An argparse type: the joint 2 and joint 3 drives' CANopen node ids, ``2,3``."""
    parts = text.split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected two node ids (joints 2 and 3), got {text!r}")
    ids = tuple(_NODE_ID(p.strip()) for p in parts)
    if ids[0] == ids[1]:
        raise argparse.ArgumentTypeError(f"the two node ids must differ, got {text!r}")
    return ids


def live_address(text: str) -> tuple[str, int]:
    """An argparse type: ``[HOST:]PORT`` of the live view (``--live``): loopback (127.0.0.1)
    unless a host is given; port 0 takes any free one."""
    host, sep, port = text.rpartition(":")
    host = (host.strip("[]") if sep else "") or "127.0.0.1"
    p = _PORT(port)
    return host, p


_PORT = number(int, min=0, max=65535)


# The values options take most often.
SECONDS = number(float, gt=0.0)
CONTROL_RATE_HZ = number(float, min=1.0, max=20000.0)
COUNT = number(int, min=1)
