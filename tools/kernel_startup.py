"""Start-up time of the daemon with a cold and a warm numba cache.

    .venv/bin/python -m rtcore.tools.kernel_startup [--runs 3] [--json]

Runs ``rtcore run --sim-plant --duration 1 --json`` (the daemon on the wall clock, its drives
simulated in-process) with ``NUMBA_CACHE_DIR`` set to a fresh empty folder: the first run
compiles every kernel (cold), the next ones load them from that cache (warm). Reports each
run's ``startup_s`` (process start to the first cycle's release, interpreter, imports,
planning and the kernels included), the kernels' own load time, and the process's wall time;
then the medians of cold and warm over ``--runs`` fresh caches.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

from rtcore import jsonout


def one_run(cache_dir: str) -> dict:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "rtcore.cli.main", "run", "--sim-plant", "--duration", "1", "--json"],
                         env=env, capture_output=True, text=True, timeout=900, check=False)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise RuntimeError(f"rtcore run exited {out.returncode}: {out.stderr.strip().splitlines()[-1:]}")
    report = json.loads(out.stdout)
    return {"startup_s": report["startup_s"], "kernels": report["kernels"], "process_wall_s": wall}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="fresh caches, each a cold and a warm run (default 3)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    cold, warm = [], []
    for i in range(args.runs):
        with tempfile.TemporaryDirectory(prefix="rtcore-numba-") as cache:
            cold.append(one_run(cache))
            warm.append(one_run(cache))
        print(f"kernel_startup: {i + 1}/{args.runs}: cold {cold[-1]['startup_s']:.2f} s "
              f"(kernels {cold[-1]['kernels']['seconds']:.2f} s), warm {warm[-1]['startup_s']:.2f} s "
              f"(kernels {warm[-1]['kernels']['seconds']:.2f} s)", file=sys.stderr)
    out = {"cold": cold, "warm": warm,
           "cold_startup_s_median": statistics.median(r["startup_s"] for r in cold),
           "warm_startup_s_median": statistics.median(r["startup_s"] for r in warm),
           "cold_kernels_s_median": statistics.median(r["kernels"]["seconds"] for r in cold),
           "warm_kernels_s_median": statistics.median(r["kernels"]["seconds"] for r in warm)}
    if args.json:
        print(jsonout.dumps(out, indent=2))
    else:
        print(f"start-up of rtcore run --sim-plant, median of {args.runs}: cold cache {out['cold_startup_s_median']:.2f} s "
              f"(kernels {out['cold_kernels_s_median']:.2f} s), warm {out['warm_startup_s_median']:.2f} s "
              f"(kernels {out['warm_kernels_s_median']:.2f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
