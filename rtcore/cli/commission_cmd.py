"""``rtcore commission``: identify the healthy robot's dynamics from a trial run.

The scenario's robot (its plant, without faults) runs the excitation trial of the config's
``identification`` section (a multi-sine from rest at the path's start, under computed
torque on the nominal model); its encoder angles and the applied torques give the 15 base
parameters of tau = Y(q, q', q'') pi by weighted least squares, with the nominal model as
prior (rtcore.control.identification). With ``--out`` the model is written with its
provenance (command, date, scenario, trial, fit residual); the controller uses it when
``identification.enabled`` (rtcore run reads ``identification.model_file``; simulated
scenarios commission their own robot the same way, automatically).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import sys
from pathlib import Path

import yaml

from rtcore import jsonout
from rtcore.config import load_config


def add_parser(sub) -> None:
    p = sub.add_parser("commission", help="identify the robot's own dynamics from a trial run",
                       description=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", metavar="FILE", help="controller config (default: config/rtcore.yaml)")
    p.add_argument("--scenario", default="nominal", metavar="NAME|FILE",
                   help="the robot to commission: this scenario's plant (default: nominal)")
    p.add_argument("--out", metavar="FILE", help="write the identified model YAML here (default: print only)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args) -> int:
    from rtcore.cli.wiring import commission, load_scenario, nominal_model
    from rtcore.sim_plant.model import BASE_PARAMETERS

    cfg = load_config(args.config, require_thresholds=False)
    cfg = dataclasses.replace(cfg, identification=dataclasses.replace(cfg.identification, enabled=True))
    scenario = load_scenario(args.scenario)
    try:
        _, fit, trial_s = commission(cfg, scenario, use_cache=False)
    except ValueError as exc:
        print(f"rtcore commission: {scenario.name}: {exc}", file=sys.stderr)
        return 2
    result = fit.as_dict(BASE_PARAMETERS)
    ic = cfg.identification
    result.update({
        "command": "rtcore " + " ".join(sys.argv[1:]) if sys.argv[0].endswith("rtcore") else "rtcore commission",
        "date": datetime.date.today().isoformat(), "scenario": scenario.name, "trial_s": trial_s,
        "excitation": {"period_s": ic.excitation_period_s, "periods": ic.excitation_periods,
                       "amplitude_rad": [list(a) for a in ic.excitation_amplitude_rad]},
        "prior_rel_std": ic.prior_rel_std, "robot": str(cfg.resolve(cfg.control.robot)),
    })
    if args.out:
        doc = {"base_parameters": result["base_parameters"],
               "provenance": {k: v for k, v in result.items() if k != "base_parameters"}}
        Path(args.out).write_text("# Written by `rtcore commission`; do not edit by hand.\n"
                                  + yaml.safe_dump(jsonout.json_safe(doc), sort_keys=False))
        result["out"] = args.out
    if args.json:
        print(jsonout.dumps(result, indent=2))
    else:
        nominal = dict(zip(BASE_PARAMETERS, nominal_model(cfg).base_parameters()))
        print(f"commissioned {scenario.name}: {trial_s:g}-s trial, fit residual "
              f"({fit.residual_rms_nm[0]:.3g}, {fit.residual_rms_nm[1]:.3g}) N m rms, trial rank {fit.trial_rank}")
        for n, v in result["base_parameters"].items():
            print(f"  {n:<14}{v:12.5g}   nominal {nominal[n]:12.5g}")
        if args.out:
            print(f"  -> {args.out}")
    return 0
