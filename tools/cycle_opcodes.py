"""Where the interpreter's work in a cycle goes: CPython opcodes per cycle, by function.

    .venv/bin/python -m tools.cycle_opcodes [--scenario nominal] [--from-cycle 4000]
                                            [--cycles 200] [--top 30] [--json]

Runs the lockstep cycle (``rtcore.app.run_sim``) under ``sys.settrace`` with
``frame.f_trace_opcodes`` and counts, for cycles ``--from-cycle`` .. + ``--cycles``, every
opcode executed, by the function it ran in. It is the interpreted part of
``tools.cycle_instructions``'s figure (C functions - numpy, math, struct - count as the one
CALL that reached them) and, like it, the same on any machine. Tracing slows the run ~50x;
under tracing every task overruns its budget, so the executive's warning path counts in
``_warn_allowed``, and every duration is beyond the histograms' table, so ``add_ns`` falls
back to ``_bin_of_us``: both appear here and not in a real run. This tool's own wrapper
(around the first task, to open the counting window) is not counted.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def count_opcodes(scenario: str, from_cycle: int, cycles: int) -> collections.Counter:
    from rtcore.app import load_scenario, run_sim
    from rtcore.config import load_config

    cfg = load_config()
    counts: collections.Counter = collections.Counter()
    window = {"on": False}

    def tracer(frame, event, arg):
        frame.f_trace_opcodes = True
        if event == "opcode" and window["on"] and frame.f_code.co_filename != __file__:
            code = frame.f_code
            name = code.co_filename
            if name.startswith(str(REPO)):
                name = name[len(str(REPO)) + 1:]
            counts[f"{name}:{code.co_name}"] += 1
        return tracer

    def on_loop(loop):
        first = loop.executive.tasks[0]
        run = first.run

        def gated(k, run=run):
            window["on"] = from_cycle <= k < from_cycle + cycles
            return run(k)

        object.__setattr__(first, "run", gated)    # Task is frozen; this wraps the first task only

    sys.settrace(tracer)
    try:
        run_sim(cfg, load_scenario(scenario), duration_s=(from_cycle + cycles + 1) / cfg.timing.rate_hz,
                on_loop=on_loop)
    finally:
        sys.settrace(None)
    return counts


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.cycle_opcodes", description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="nominal")
    p.add_argument("--from-cycle", type=int, default=4000, help="first counted cycle (default 4000: armed)")
    p.add_argument("--cycles", type=int, default=200, help="cycles counted (default 200)")
    p.add_argument("--top", type=int, default=30, help="functions listed (default 30)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.from_cycle < 0 or args.cycles < 1:
        p.error("--from-cycle must be >= 0 and --cycles >= 1")
    counts = count_opcodes(args.scenario, args.from_cycle, args.cycles)
    total = sum(counts.values())
    per = {k: v / args.cycles for k, v in counts.most_common()}
    if args.json:
        print(json.dumps({"scenario": args.scenario, "from_cycle": args.from_cycle, "cycles": args.cycles,
                          "opcodes_per_cycle": total / args.cycles, "by_function": per}, indent=2))
        return 0
    print(f"{total / args.cycles:.0f} opcodes per cycle ({args.scenario}, cycles {args.from_cycle}.."
          f"{args.from_cycle + args.cycles - 1})")
    for name, v in list(per.items())[: args.top]:
        print(f"  {v:8.1f} {100 * v * args.cycles / total:5.1f} %  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
