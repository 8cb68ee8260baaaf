"""Tabulate fault detection and accommodation (the table of docs/results.md).

    python -m rtcore.tools.fault_table [--config FILE] [--json]

Runs, in lockstep simulation through the same wiring as ``rtcore sim``:

1. the paper's scenario (``paper-fault``) with link-3 mass faults of +5, +10, +25 % and an
   incipient +10 % (gamma = 1 - exp(-(t - T) / 0.2 s)), with and without accommodation;
2. both supervisor scenarios (``paper-fault``, ``derating``) with ``--priority auto``,
   ``dynamics`` and ``saturation``;

and prints markdown tables (or one JSON object). Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from rtcore.sim_plant.faults import FaultKind, FaultSpec, Profile

from rtcore import jsonout
from rtcore.cli.report import sim_report
from rtcore.cli.wiring import load_scenario, planned_trajectory, run_sim
from rtcore.config import load_config


def _run(cfg, sc, **kw) -> dict:
    traj, kp, kv = planned_trajectory(cfg, sc)
    return sim_report(run_sim(cfg, sc, trajectory=traj, kp=kp, kv=kv, **kw))


def _ms(x):
    return "-" if x is None else f"{1e3 * x:.0f} ms"


def _mrad(v):
    return "-" if v is None else "(" + ", ".join(f"{1e3 * x:.2f}" for x in v) + ")"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", metavar="FILE")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    paper = load_scenario("paper-fault")
    faults = [("+5 % abrupt", 1.05, Profile.ABRUPT), ("+10 % abrupt (paper)", 1.10, Profile.ABRUPT),
              ("+25 % abrupt", 1.25, Profile.ABRUPT), ("+10 % incipient, tau 0.2 s", 1.10, Profile.INCIPIENT)]
    out = {"mass_faults": [], "supervisor": []}
    for label, scale, profile in faults:
        print(f"fault_table: {label}", file=sys.stderr)
        f = FaultSpec(FaultKind.LINK_MASS, time_s=4.0, scale=scale, link=3, profile=profile, tau_s=0.2)
        sc = dataclasses.replace(paper, faults=(f,))
        on, off = _run(cfg, sc), _run(cfg, sc, accommodation=False)
        out["mass_faults"].append({"fault": label, "with": on, "without": off})
    for name in ("paper-fault", "derating"):
        for pr in ("auto", "dynamics", "saturation"):
            print(f"fault_table: {name} --priority {pr}", file=sys.stderr)
            out["supervisor"].append({"scenario": name, "priority": pr, "report": _run(cfg, load_scenario(name),
                                                                                       priority=pr)})
    if args.json:
        slim = {"mass_faults": [{"fault": m["fault"], **{k: {f: m[k][f] for f in (
            "detected", "detection_delay_s", "false_alarms", "accommodation_delay_s", "error_by_phase_rad")}
            for k in ("with", "without")}} for m in out["mass_faults"]],
            "supervisor": [{"scenario": s["scenario"], "priority": s["priority"],
                            **{f: s["report"].get(f) for f in ("hypothesis_order", "remedies_applied",
                                                                "accommodation_delay_s", "error_by_phase_rad")}}
                           for s in out["supervisor"]]}
        print(jsonout.dumps(slim, indent=2))
        return 0
    print("| link-3 fault at t = 4 s | detected | detection delay | false alarms | accommodation delay "
          "| max abs e after the fault, with / without accommodation [mrad] |")
    print("|---|---|---|---|---|---|")
    for m in out["mass_faults"]:
        w, n = m["with"], m["without"]
        acc = w["accommodation_delay_s"]
        print(f"| {m['fault']} | {w['detected']} | {_ms(w['detection_delay_s'])} | {w['false_alarms']} | "
              f"{'never back' if acc is None else f'{acc:.3f} s'} | "
              f"{_mrad(w['error_by_phase_rad']['post_fault_peak'])} / "
              f"{_mrad(n['error_by_phase_rad']['post_fault_peak'])} |")
    print()
    print("| scenario | --priority | order tried | remedies (time) | accommodation delay |")
    print("|---|---|---|---|---|")
    for s in out["supervisor"]:
        r = s["report"]
        order = " then ".join(r.get("hypothesis_order") or ["-"])
        rem = ", ".join(f"{a['hypothesis']} ({a['t_s']:.3f} s)" for a in r.get("remedies_applied", []))
        acc = r["accommodation_delay_s"]
        print(f"| {s['scenario']} | {s['priority']} | {order} | {rem or '-'} | "
              f"{'never back' if acc is None else f'{acc:.3f} s'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
