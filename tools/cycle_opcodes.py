"""Where the interpreter's work in a cycle goes: CPython opcodes per cycle, by function.

    .venv/bin/python -m rtcore.tools.cycle_opcodes [--scenario nominal] [--from-cycle 4000]
                                            [--cycles 200] [--top 30] [--json]

Runs the lockstep cycle (``rtcore.cli.wiring.run_sim``) under ``sys.settrace`` with
``frame.f_trace_opcodes`` and counts, for cycles ``--from-cycle`` .. + ``--cycles``, every
opcode executed, by the function it ran in. It is the interpreted part of
``rtcore.tools.cycle_instructions``'s figure (C functions - numpy, math, struct - count as the one
CALL that reached them) and, like it, the same on any machine. Tracing slows the run ~50x;
under tracing every task overruns its budget, so the executive's warning path counts in
``_warn_allowed``, and every duration is beyond the histograms' table, so the fold of a
batch of times (``SampleBatch``, in the slack) takes its per-value ``_bin_of_us`` path:
both appear here and not in a real run. The fold runs once every 512 cycles, so the whole
window's count depends on whether it holds such a boundary (the default 4000..4199 holds
the one after cycle 4095). This tool's own wrappers
(around the first and the last task, to open and close the counting windows) are not counted.

Two windows: the whole cycle (from its first task to the next cycle's first task: the
executive's sleep, the HAL's ``between_cycles`` - the sim backend's plant - and the slack's
histogram folding included) and the cycle compute (the first task's start to the last
task's end: what ``cycle_compute_us`` times).
"""

from __future__ import annotations

import argparse
import collections
import sys
from dataclasses import dataclass
from pathlib import Path

from rtcore import jsonout

REPO = Path(__file__).resolve().parents[1]


@dataclass
class OpcodeCounts:
    """Opcodes by function ("path:function"), summed over the counted cycles."""

    whole: collections.Counter        # the whole cycle, first task to the next one's
    compute: collections.Counter      # the first task's start to the last task's end


def count_opcodes(scenario: str, from_cycle: int, cycles: int) -> OpcodeCounts:
    from rtcore.cli.wiring import load_scenario, run_sim
    from rtcore.config import load_config

    cfg = load_config()
    out = OpcodeCounts(collections.Counter(), collections.Counter())
    window = {"on": False, "compute": False}

    def tracer(frame, event, arg):
        frame.f_trace_opcodes = True
        if event == "opcode" and window["on"] and frame.f_code.co_filename != __file__:
            code = frame.f_code
            name = code.co_filename
            if name.startswith(str(REPO)):
                name = name[len(str(REPO)) + 1:]
            key = f"{name}:{code.co_name}"
            out.whole[key] += 1
            if window["compute"]:
                out.compute[key] += 1
        return tracer

    def on_loop(loop):
        tasks = loop.executive.tasks
        first, last = tasks[0], tasks[-1]
        run_first, run_last = first.run, last.run

        def opening(k):
            window["on"] = window["compute"] = from_cycle <= k < from_cycle + cycles
            return run_first(k)

        def closing(k):
            run_last(k)
            window["compute"] = False

        # Task is frozen; this wraps the first and the last task only.
        object.__setattr__(first, "run", opening)
        object.__setattr__(last, "run", closing)

    sys.settrace(tracer)
    try:
        run_sim(cfg, load_scenario(scenario), duration_s=(from_cycle + cycles + 1) / cfg.timing.rate_hz,
                on_loop=on_loop)
    finally:
        sys.settrace(None)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m rtcore.tools.cycle_opcodes", description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="nominal")
    p.add_argument("--from-cycle", type=int, default=4000, help="first counted cycle (default 4000: armed)")
    p.add_argument("--cycles", type=int, default=200, help="cycles counted (default 200)")
    p.add_argument("--top", type=int, default=30, help="functions listed (default 30)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.from_cycle < 0 or args.cycles < 1:
        p.error("--from-cycle must be >= 0 and --cycles >= 1")
    counts = count_opcodes(args.scenario, args.from_cycle, args.cycles)
    n = args.cycles
    whole, compute = sum(counts.whole.values()), sum(counts.compute.values())
    per = {k: v / n for k, v in counts.whole.most_common()}
    if args.json:
        print(jsonout.dumps({"scenario": args.scenario, "from_cycle": args.from_cycle, "cycles": n,
                          "opcodes_per_cycle": whole / n, "compute_opcodes_per_cycle": compute / n,
                          "by_function": per,
                          "compute_by_function": {k: v / n for k, v in counts.compute.most_common()}},
                         indent=2))
        return 0
    print(f"{whole / n:.0f} opcodes per cycle, {compute / n:.0f} of them in the cycle compute "
          f"({args.scenario}, cycles {args.from_cycle}..{args.from_cycle + n - 1})")
    print(f"  {'whole':>8} {'':>7}  {'compute':>8}")
    for name, v in list(per.items())[: args.top]:
        print(f"  {v:8.1f} {100 * v * n / whole:5.1f} %  {counts.compute[name] / n:8.1f}  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
