"""Machine-independent cost of the controller cycle: CPU instructions per cycle (callgrind).

    .venv/bin/python -m rtcore.tools.cycle_instructions [--scenario NAME] [--cycles A B] [--json]

Runs the full lockstep cycle (``rtcore.cli.wiring.run_sim``: plant, estimator, supervisor, recording
to the in-memory TraceBuffer) twice under ``valgrind --tool=callgrind``, for A and for B
cycles, and reports (I_B - I_A) / (B - A): the instructions one cycle costs, start-up and
imports cancelled out. Callgrind counts instructions, not seconds, so the figure is the same
whatever else the machine is doing; on a shared virtual machine whose CPython speed varies
two- to three-fold by the hour (docs/realtime.md) it is what compares one version of the
code with another. Both runs go in parallel (one per CPU) and take several minutes: valgrind
runs Python about 50 times slower. Defaults: nominal, 4000 and 6000 cycles, i.e. the armed
estimator (no adaptation) as in ``rtcore bench``; give --cycles 500 2500 for the learning phase.

valgrind is a Debian package (``apt-get install valgrind``).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

from rtcore import jsonout

REPO = Path(__file__).resolve().parents[1]

_COLLECTED = re.compile(r"^==\d+== Collected : (\d+)\s*$", re.MULTILINE)

# The program valgrind runs: a lockstep run of argv[2] cycles of scenario argv[1].
# The collector off, as in the real-time loop (timing.realtime.gc_disable): a collection
# falls in one run and not the other by chance (one full one is millions of instructions).
_RUN = (
    "import gc, sys\n"
    "from rtcore.cli.wiring import load_scenario, run_sim\n"
    "from rtcore.config import load_config\n"
    "cfg = load_config()\n"
    "n = int(sys.argv[2])\n"
    "gc.collect(); gc.freeze(); gc.disable()\n"
    "run = run_sim(cfg, load_scenario(sys.argv[1]), duration_s=n / cfg.timing.rate_hz)\n"
    "assert run.result.cycles == n, run.result\n"
)


def collected_instructions(valgrind_stderr: str) -> int:
    """The total of callgrind's "Collected : N" line (ValueError when it is missing)."""
    m = _COLLECTED.findall(valgrind_stderr)
    if not m:
        raise ValueError("no 'Collected :' line in valgrind's output")
    return int(m[-1])


def _start(scenario: str, cycles: int) -> subprocess.Popen:
    cmd = ["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null",
           sys.executable, "-c", _RUN, scenario, str(cycles)]
    env = dict(os.environ, PYTHONHASHSEED="0")      # the same dict and set layouts in both runs
    return subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)


def measure(scenario: str, cycles_a: int, cycles_b: int) -> dict:
    procs = {n: _start(scenario, n) for n in (cycles_a, cycles_b)}
    totals = {}
    for n, proc in procs.items():
        _, err = proc.communicate()
        if proc.returncode != 0:
            raise RuntimeError(f"the {n}-cycle run failed (exit {proc.returncode}): "
                               f"{(err.strip().splitlines() or ['?'])[-1]}")
        totals[n] = collected_instructions(err)
    per_cycle = (totals[cycles_b] - totals[cycles_a]) / (cycles_b - cycles_a)
    return {"scenario": scenario, "cycles": [cycles_a, cycles_b],
            "instructions": [totals[cycles_a], totals[cycles_b]],
            "instructions_per_cycle": per_cycle}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m rtcore.tools.cycle_instructions", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="nominal", help="shipped scenario (default: nominal)")
    p.add_argument("--cycles", type=int, nargs=2, default=(4000, 6000), metavar=("A", "B"),
                   help="the two run lengths, A < B (default: 4000 6000)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    a, b = args.cycles
    if not 0 < a < b:
        p.error("--cycles: need 0 < A < B")
    if shutil.which("valgrind") is None:
        print("cycle_instructions: valgrind is not installed (apt-get install valgrind)", file=sys.stderr)
        return 2
    print(f"cycle_instructions: {a} and {b} cycles of {args.scenario} under callgrind "
          f"(several minutes)...", file=sys.stderr)
    try:
        r = measure(args.scenario, a, b)
    except (RuntimeError, ValueError) as exc:
        print(f"cycle_instructions: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(jsonout.dumps(r))
    else:
        print(f"{r['instructions_per_cycle']:,.0f} instructions per cycle "
              f"({args.scenario}, cycles {a}..{b}: {r['instructions'][0]:,} -> {r['instructions'][1]:,})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
