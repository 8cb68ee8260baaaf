"""SHA-256 of the lockstep records of shipped scenarios, timing columns left out.

A refactor that must not change behaviour keeps these digests: run it before and after
(``python -m rtcore.tools.lockstep_digest``) and compare. Timing columns (``wake_latency_us``,
``compute_us``, every ``<task>_us``, the overrun and skipped masks) depend on the host and
are not hashed; every other column of every cycle is, as its float64 bytes.
"""

from __future__ import annotations

import argparse
import hashlib
import json

import numpy as np

HOST_DEPENDENT = {"wake_latency_us", "compute_us", "overrun_mask", "skipped_mask"}


def digest(rows: np.ndarray, columns) -> str:
    keep = [i for i, c in enumerate(columns) if c not in HOST_DEPENDENT and not c.endswith("_us")]
    return hashlib.sha256(np.ascontiguousarray(rows[:, keep]).tobytes()).hexdigest()


def main(argv=None) -> int:
    from rtcore.cli.wiring import load_scenario, planned_trajectory, run_sim
    from rtcore.config import load_config

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", default=["nominal", "paper-fault", "derating"])
    ap.add_argument("--duration", type=float, default=8.0, help="seconds of each run (default 8)")
    args = ap.parse_args(argv)
    cfg = load_config()
    out = {}
    for name in args.scenarios:
        scenario = load_scenario(name)
        traj, kp, kv = planned_trajectory(cfg, scenario)
        run = run_sim(cfg, scenario, trajectory=traj, kp=kp, kv=kv, duration_s=args.duration)
        out[name] = {"cycles": len(run.rows), "sha256": digest(run.rows, run.loop.layout.columns)}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
