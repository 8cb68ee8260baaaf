"""rtcore's NN residual against the momentum observer on the same runs (issue 25).

    python -m rtcore.tools.residual_table --cal paper-fault --test paper-fault [--runs 10]
        [--test-runs 10] [--fault-scale 1.10] [--fault-time 4.0] [--config FILE] [--json]

Both residuals' thresholds are calibrated as ``rtcore calibrate`` does (1.5 x the max over
``--runs`` healthy robots per ``--cal`` scenario, seeds from 1000), then every ``--test``
scenario runs on ``--test-runs`` other healthy robots (seeds from 5000): healthy, for false
alarms, and with +``--fault-scale`` link-3 mass at ``--fault-time``, for each residual's
first crossing after the fault. Accommodation is off in the fault runs, and the NN's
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


def table(cfg, cal, tests, *, runs, test_runs, fault_scale, fault_time_s, progress=None) -> dict:
    from rtcore.cli import wiring
    from rtcore.cli.calibrate_cmd import calibrate, healthy_variants
    from rtcore.sim_plant.faults import FaultKind, FaultSpec

    cfg = dataclasses.replace(cfg, momentum_observer=dataclasses.replace(cfg.momentum_observer, enabled=True))
    c = calibrate(cfg, cal, runs=runs, seed=1000, progress=progress)
    cfg = dataclasses.replace(
        cfg, estimator=dataclasses.replace(cfg.estimator, threshold_rad_s=tuple(c["threshold_rad_s"])),
        momentum_observer=dataclasses.replace(cfg.momentum_observer, threshold_nm=tuple(c["momentum_threshold_nm"])))
    nn_only = dataclasses.replace(cfg, momentum_observer=dataclasses.replace(cfg.momentum_observer, enabled=False))
    rows = []
    for base in tests:
        false_nn = false_mo = 0
        nn_t, mo_t = [], []
        for sc in healthy_variants(base, test_runs, 0.05, 5000):
            traj, kp, kv = wiring.planned_trajectory(cfg, sc)
            run = wiring.run_sim(cfg, sc, trajectory=traj, kp=kp, kv=kv)
            false_nn += run.loop.nn_crossing_s is not None
            false_mo += run.loop.momentum_observer.alarm_time_s is not None
            faulty = dataclasses.replace(sc, faults=(FaultSpec(FaultKind.LINK_MASS, time_s=fault_time_s,
                                                               scale=fault_scale, link=3),))
            dur = fault_time_s + 1.0
            run = wiring.run_sim(cfg, faulty, trajectory=traj, kp=kp, kv=kv, duration_s=dur, accommodation=False)
            mo_t.append(run.loop.momentum_observer.alarm_time_s)
            run = wiring.run_sim(nn_only, faulty, trajectory=traj, kp=kp, kv=kv, duration_s=dur, accommodation=False)
            nn_t.append(run.loop.nn_crossing_s)
            if progress:
                progress(base.name, len(nn_t), test_runs)
        rows.append({"scenario": base.name, "robots": test_runs,
                     "false_alarms": {"nn_estimator": false_nn, "momentum_observer": false_mo},
                     "delay_ms": {"nn_estimator": _delays(nn_t, fault_time_s),
                                  "momentum_observer": _delays(mo_t, fault_time_s)}})
    return {"calibration": {k: c[k] for k in ("threshold_rad_s", "momentum_threshold_nm", "runs", "scenario",
                                              "identified_model")},
            "observer": {"order": cfg.momentum_observer.order, "gain_1_s": cfg.momentum_observer.gain_1_s},
            "fault": {"link": 3, "scale": fault_scale, "time_s": fault_time_s}, "rows": rows}


def _worst(ds):
    return "missed" if any(d is None for d in ds) else f"{np.median(ds):.0f} / {max(ds):.0f}"


def main(argv=None) -> int:
    from rtcore.cli.wiring import load_scenario
    from rtcore.config import load_config

    p = argparse.ArgumentParser(prog="python -m rtcore.tools.residual_table", description=__doc__.split("\n\n")[1])
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--cal", action="append", metavar="SCENARIO", help="calibration scenario (repeatable)")
    p.add_argument("--test", action="append", metavar="SCENARIO", help="test scenario (repeatable)")
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--test-runs", type=int, default=10)
    p.add_argument("--fault-scale", type=float, default=1.10)
    p.add_argument("--fault-time", type=float, default=4.0)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    cfg = load_config(a.config, require_thresholds=False)
    cal = [load_scenario(s) for s in (a.cal or ["paper-fault"])]
    tests = [load_scenario(s) for s in (a.test or ["paper-fault"])]
    res = table(cfg, cal, tests, runs=a.runs, test_runs=a.test_runs, fault_scale=a.fault_scale,
                fault_time_s=a.fault_time, progress=lambda *x: print("residual_table:", *x, file=sys.stderr))
    if a.json:
        print(jsonout.dumps(res, indent=2))
        return 0
    print(f"| path (+{100 * (a.fault_scale - 1):.0f} % link-3 mass at {a.fault_time:g} s) | robots | "
          "false alarms NN / observer | NN delay median / max, ms | observer delay median / max, ms |")
    print("|---|---|---|---|---|")
    for r in res["rows"]:
        fa, d = r["false_alarms"], r["delay_ms"]
        print(f"| {r['scenario']} | {r['robots']} | {fa['nn_estimator']} / {fa['momentum_observer']} | "
              f"{_worst(d['nn_estimator'])} | {_worst(d['momentum_observer'])} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
