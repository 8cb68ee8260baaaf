"""``rtcore fault-tree FILE [--json] [--plot PNG]``: evaluate a fuzzy fault tree (paper §V).

Prints the top event's trapezoid (Eq. 30) and each basic event's importance
V(P_Ai, P_A) (Eqs. 36-39) with the ranking, ties shown as ties. Exit status: 0 on success,
2 for a bad file, key or plot path (one line on stderr, no traceback).
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from pathlib import Path

import numpy as np

from rtcore import jsonout
from rtcore.cli.args import existing_file
from rtcore.config import ConfigError, load_yaml
from rtcore.fuzzy.tree import FaultTree

EXIT_OK = 0
EXIT_USAGE = 2

_EPILOG = """\
FILE holds a section
  fault_tree:
    label: accommodation signal            # optional
    top: "X3 | (X1 & X2)"                  # | OR, & AND, ~ NOT, parentheses
    events:
      X1: {label: path-tracking error, probability: [qL, pL, pR, qR]}
      ...
(other top-level keys are ignored, so a controller config can be given directly).

importance V(P_Ai, P_A) is the sum of the top event's corners minus those of the top event
with event i set to 0: how much eliminating X_i helps (negative for a protective, negated
event). Events whose importance agrees to a relative 1e-9 are ranked as a tie.

examples:
  rtcore fault-tree config/fault_tree.yaml
  rtcore fault-tree config/fault_tree.yaml --json
  rtcore fault-tree config/fault_tree.yaml --plot fault_tree.png
"""


def add_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "fault-tree",
        help="evaluate a fuzzy fault tree: top event, importance and ranking of its events",
        description="Evaluate a fuzzy fault tree (paper Section V): the top event's "
                    "trapezoidal fuzzy probability and the importance ranking of its events.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("file", metavar="FILE", type=existing_file, help="YAML file with a fault_tree section")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON object instead of the table")
    parser.add_argument("--plot", metavar="PNG", type=Path,
                        help="draw the events' membership functions and the top event's exact "
                             "(alpha-cut) membership beside its trapezoid")
    parser.set_defaults(func=run)
    return parser


def load_tree(path: str | Path) -> FaultTree:
    """The ``fault_tree`` section of a YAML file (other top-level keys are ignored)."""
    data = load_yaml(path)
    if "fault_tree" not in data:
        raise ConfigError(path, "fault_tree", "missing required key")
    return FaultTree.from_mapping(data["fault_tree"], file=path)


def _report(tree: FaultTree, file: Path) -> dict:
    return {
        "file": str(file),
        "top": tree.top,
        "label": tree.label,
        "top_event": list(tree.top_event().corners),
        "importance": tree.importance(),
        "ranking": tree.ranking(),
        "events": {e.name: {"label": e.label, "probability": list(e.probability.corners)}
                   for e in tree.events},
    }


def _table(report: dict) -> str:
    width = max(len(n) for n in report["events"])
    lines = [
        f"fault tree  {report['file']}",
        f"top event   {report['label']}: {report['top']}",
        "P_A         (qL, pL, pR, qR) = ("
        + ", ".join(f"{c:.6f}" for c in report["top_event"]) + ")",
        "",
        f"{'rank':<5} {'event':<{width}}  {'V(P_Ai, P_A)':>12}  label",
    ]
    place = 1
    for group in report["ranking"]:
        mark = f"{place}=" if len(group) > 1 else f"{place}"
        for name in group:
            lines.append(f"{mark:<5} {name:<{width}}  {report['importance'][name]:>12.6f}  "
                         f"{report['events'][name]['label']}")
        place += len(group)
    return "\n".join(lines)


def _plot(tree: FaultTree, path: Path) -> None:
    # Figure + Agg canvas, not pyplot: no global backend state, safe in any process.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 5), layout="constrained")
    FigureCanvasAgg(fig)
    ax_events, ax_top = fig.subplots(1, 2)

    p_max = max(e.probability.qR for e in tree.events)
    grid = np.linspace(0.0, min(1.0, 1.1 * p_max + 1e-3), 1200)
    for e in tree.events:
        ax_events.plot(grid, e.probability.membership(grid), label=f"{e.name}: {e.label}")
    ax_events.set(title="basic events (Eq. 32, cf. Fig. 3)", xlabel="probability p",
                  ylabel="membership", ylim=(-0.02, 1.05))
    ax_events.legend(fontsize="small", loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=2)

    top = tree.top_event()
    span = max(top.qR - top.qL, 1e-6)
    grid = np.linspace(max(0.0, top.qL - 0.1 * span), min(1.0, top.qR + 0.1 * span), 600)
    ax_top.plot(grid, tree.top_membership(grid), label="exact (alpha-cuts)")
    ax_top.plot(grid, top.membership(grid), "--", label="trapezoid (corners, Eq. 30)")
    title = "\n".join(textwrap.wrap(f"{tree.label}: {tree.top}", 48))
    ax_top.set(title=title, xlabel="probability p", ylabel="membership", ylim=(-0.02, 1.05))
    ax_top.legend(fontsize="small", loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=2)
    fig.savefig(path, dpi=120)


def run(args: argparse.Namespace) -> int:
    try:
        tree = load_tree(args.file)
    except ConfigError as exc:
        print(f"rtcore fault-tree: {exc}", file=sys.stderr)
        return EXIT_USAGE
    report = _report(tree, args.file)
    if args.plot is not None:
        try:
            _plot(tree, args.plot)
        except (OSError, ValueError) as exc:  # ValueError: an image format matplotlib lacks
            reason = getattr(exc, "strerror", None) or exc
            print(f"rtcore fault-tree: {args.plot}: cannot write plot: {reason}", file=sys.stderr)
            return EXIT_USAGE
        report["plot"] = str(args.plot)
    if args.json:
        print(jsonout.dumps(report))
    else:
        print(_table(report))
        if args.plot is not None:
            print(f"\nplot        {args.plot}")
    return EXIT_OK
