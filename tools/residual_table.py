"""rtcore's NN residual against the momentum observer on the same runs (issue 25).

    python -m rtcore.tools.residual_table [--cal SCENARIO ...] --test SCENARIO [--test SCENARIO ...]
        [--runs 10] [--test-runs 10] [--seed 7000] [--fault-scale 1.10 ...] [--fault-time 4.0]
        [--config FILE] [--json]

Both residuals' thresholds are the config's (its threshold file, written by ``rtcore
calibrate``), or, with ``--cal``, calibrated here as ``rtcore calibrate`` does (1.5 x the max
over ``--runs`` healthy robots per scenario, seeds from 1000). Every ``--test`` scenario then
runs on ``--test-runs`` other healthy robots (seeds from ``--seed``, +-5 % on every
parameter, each commissioned and planned as on site): healthy, for false alarms, and with
each +``--fault-scale`` link-3 mass at ``--fault-time``, for each residual's first crossing
after the fault. "either" is the first of the two: the controller's detection, since before
it the two do not interact. Accommodation is off in the fault runs, and the NN's
crossing comes from a run without the observer (whose crossing would declare the fault to
the network and change what it learns). The config's ``identification`` and
``momentum_observer`` settings apply (the observer is switched on).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np

from rtcore import jsonout


def _delays(times, fault_s):
    return [None if t is None else round(1e3 * (t - fault_s), 1) for t in times]


def table(cfg, cal, tests, *, runs, test_runs, fault_scales, fault_time_s, seed=7000, progress=None) -> dict:
    from rtcore.sim_plant.faults import FaultKind, FaultSpec

    from rtcore.cli import wiring
    from rtcore.cli.calibrate_cmd import calibrate, healthy_variants, with_thresholds

    cfg = dataclasses.replace(cfg, momentum_observer=dataclasses.replace(cfg.momentum_observer, enabled=True))
    if cal:
        c = calibrate(cfg, cal, runs=runs, seed=1000)
        cfg = with_thresholds(cfg, c)
        calibration = {k: c[k] for k in ("threshold_rad_s", "plain_threshold_rad_s", "momentum_threshold_nm",
                                         "momentum_baseline_threshold_nm", "runs", "scenario") if k in c}
    else:
        calibration = {"threshold_file": cfg.estimator.threshold_file}
    calibration.update(threshold_rad_s=cfg.estimator.threshold_rad_s,
                       plain_threshold_rad_s=cfg.estimator.plain_threshold_rad_s,
                       momentum_threshold_nm=cfg.momentum_observer.threshold_nm,
                       momentum_baseline_threshold_nm=cfg.momentum_observer.baseline_threshold_nm)
    nn_only = dataclasses.replace(cfg, momentum_observer=dataclasses.replace(cfg.momentum_observer, enabled=False))
    rows = []
    for base in tests:
        false = {"nn_estimator": 0, "momentum_observer": 0, "either": 0}
        delays = {f: {"nn_estimator": [], "momentum_observer": [], "either": []} for f in fault_scales}
        for i, sc in enumerate(healthy_variants(base, test_runs, 0.05, seed)):
            traj, kp, kv = wiring.planned_trajectory(cfg, sc)
            run = wiring.run_sim(cfg, sc, trajectory=traj, kp=kp, kv=kv)
            nn, mo = run.loop.nn_crossing_s, run.loop.momentum_observer.alarm_time_s
            false["nn_estimator"] += nn is not None
            false["momentum_observer"] += mo is not None
            false["either"] += nn is not None or mo is not None
            for f in fault_scales:
                faulty = dataclasses.replace(sc, faults=(FaultSpec(FaultKind.LINK_MASS, time_s=fault_time_s,
                                                                   scale=f, link=3),))
                dur = fault_time_s + 1.0
                run = wiring.run_sim(cfg, faulty, trajectory=traj, kp=kp, kv=kv, duration_s=dur,
                                     accommodation=False)
                mo = run.loop.momentum_observer.alarm_time_s
                run = wiring.run_sim(nn_only, faulty, trajectory=traj, kp=kp, kv=kv, duration_s=dur,
                                     accommodation=False)
                nn = run.loop.nn_crossing_s
                first = min((t for t in (nn, mo) if t is not None), default=None)
                for key, t in (("nn_estimator", nn), ("momentum_observer", mo), ("either", first)):
                    delays[f][key].append(None if t is None else round(1e3 * (t - fault_time_s), 1))
            if progress:
                progress(base.name, i + 1, test_runs)
        rows.append({"scenario": base.name, "robots": test_runs, "false_alarms": false,
                     "delay_ms": {f"{f:g}": d for f, d in delays.items()}})
    return {"calibration": calibration, "seed": seed,
            "observer": {"order": cfg.momentum_observer.order, "gain_1_s": cfg.momentum_observer.gain_1_s},
            "identified_model": cfg.identification.enabled,
            "fault": {"link": 3, "scales": list(fault_scales), "time_s": fault_time_s}, "rows": rows}


def _worst(ds):
    """'median / max' of the delays, or how many were missed."""
    missed = sum(d is None for d in ds)
    if missed:
        return f"missed {missed} of {len(ds)}"
    return f"{np.median(ds):.0f} / {max(ds):.0f}"


def main(argv=None) -> int:
    from rtcore.cli.wiring import load_scenario
    from rtcore.config import load_config

    p = argparse.ArgumentParser(prog="python -m rtcore.tools.residual_table", description=__doc__.split("\n\n")[1])
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--cal", action="append", metavar="SCENARIO", help="calibrate on it here (repeatable)")
    p.add_argument("--test", action="append", metavar="SCENARIO", help="test scenario (repeatable)")
    p.add_argument("--runs", type=int, default=10, help="calibration robots per --cal scenario")
    p.add_argument("--test-runs", type=int, default=10)
    p.add_argument("--seed", type=int, default=7000, help="first seed of the test robots")
    p.add_argument("--fault-scale", type=float, action="append", help="link-3 mass scale (repeatable; 1.10)")
    p.add_argument("--fault-time", type=float, default=4.0)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    cfg = load_config(a.config, require_thresholds=not a.cal)
    cal = [load_scenario(s) for s in (a.cal or [])]
    tests = [load_scenario(s) for s in (a.test or ["paper-fault"])]
    scales = a.fault_scale or [1.10]
    res = table(cfg, cal, tests, runs=a.runs, test_runs=a.test_runs, fault_scales=scales,
                fault_time_s=a.fault_time, seed=a.seed,
                progress=lambda *x: print("residual_table:", *x, file=sys.stderr, flush=True))
    if a.json:
        print(jsonout.dumps(res, indent=2))
        return 0
    print("| path | robots | false alarms NN / observer / either | "
          + " | ".join(f"+{100 * (f - 1):.0f} % link 3 at {a.fault_time:g} s: NN / observer / either, "
                       "median / max ms" for f in scales) + " |")
    print("|---|---|---|" + "---|" * len(scales))
    for r in res["rows"]:
        fa = r["false_alarms"]
        cells = [" ; ".join(_worst(d[k]) for k in ("nn_estimator", "momentum_observer", "either"))
                 for d in r["delay_ms"].values()]
        print(f"| {r['scenario']} | {r['robots']} | {fa['nn_estimator']} / {fa['momentum_observer']} / "
              f"{fa['either']} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
