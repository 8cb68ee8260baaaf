"""Tabulate fault detection and accommodation over the fault kinds (docs/results.md).

    python -m rtcore.tools.fault_table [--config FILE] [--jobs N] [--duration S] [--quick] [--json]

Every case runs in lockstep simulation through the same wiring as ``rtcore sim``, on the
paper's scenario (``paper-fault``: its planned work cycle and its healthy robot, which already
differs from the model) with the case's faults in place of the paper's:

1. **each fault kind at 4.0 s** (mid-motion), abrupt: link-2 and link-3 mass +5/+10/+25/+50 %,
   wrist payloads of 1, 2 and 5 kg, viscous and Coulomb friction x1.5 and x2 on each joint,
   drives derated to 75/60/50 % on each joint; each with the supervisor's ``--priority auto``,
   ``dynamics``, ``saturation``, and without accommodation;
2. **profiles, times, pairs** (auto and without accommodation): incipient faults
   (tau 0.2 s), faults at 2.0 s (inside the estimator's learning window), faults at the start
   of a traversal of the work cycle, and two faults together.

For each: detected, detection delay, ``outcome`` (``rtcore sim --json``), slowdown, the
largest error per joint after the fault and over the run's last work cycle, and whether the
drives can absorb the fault at all: ``absorbable`` says whether the true faulted robot (the
plant, an oracle independent of the controller) can be held still at every point of the
path within the drives' (derated) limits, i.e. whether some speed exists at which it can
follow the path. Progress goes to stderr; ``--quick`` runs a few cases of each part.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time

import numpy as np
from rtcore.sim_plant.faults import FaultKind, FaultSpec, Profile

from rtcore import jsonout
from rtcore.cli.args import COUNT, SECONDS

MASS, PAYLOAD = FaultKind.LINK_MASS, FaultKind.PAYLOAD
VISC, COUL, DERATE = FaultKind.VISCOUS_FRICTION, FaultKind.COULOMB_FRICTION, FaultKind.TORQUE_DERATING
VARIANTS = (("auto", True), ("dynamics", True), ("saturation", True), ("auto", False))


def _fault(kind, scale, *, at=4.0, link=None, joint=None, profile=Profile.ABRUPT):
    kw = {"link": link} if link is not None else {}
    kw.update({"joint": joint} if joint is not None else {})
    if profile is Profile.INCIPIENT:
        kw["tau_s"] = 0.2
    return FaultSpec(kind, time_s=at, scale=scale, profile=profile, **kw)


def _label(f: FaultSpec) -> str:
    if f.kind is MASS:
        text = f"link-{f.link} mass {100 * (f.scale - 1):+.0f} %"
    elif f.kind is PAYLOAD:
        text = f"payload {f.scale:g} kg"
    elif f.kind is DERATE:
        text = f"joint-{f.joint} drive at {100 * f.scale:.0f} %"
    else:
        text = f"joint-{f.joint} {'viscous' if f.kind is VISC else 'Coulomb'} x{f.scale:g}"
    if f.profile is Profile.INCIPIENT:
        text += ", incipient"
    return text


def kinds() -> list[tuple[FaultSpec, ...]]:
    out = [(_fault(MASS, s, link=lk),) for lk in (2, 3) for s in (1.05, 1.10, 1.25, 1.50)]
    out += [(_fault(PAYLOAD, kg),) for kg in (1.0, 2.0, 5.0)]
    out += [(_fault(k, s, joint=j),) for k in (VISC, COUL) for j in (2, 3) for s in (1.5, 2.0)]
    out += [(_fault(DERATE, s, joint=j),) for j in (2, 3) for s in (0.75, 0.60, 0.50)]
    return out


def others(boundary_s: float) -> list[tuple[FaultSpec, ...]]:
    """Profiles, times and pairs; ``boundary_s``: a time at which a traversal begins."""
    subset = [dict(kind=MASS, scale=1.10, link=3), dict(kind=PAYLOAD, scale=2.0),
              dict(kind=COUL, scale=2.0, joint=2), dict(kind=DERATE, scale=0.6, joint=2)]
    out = []
    for f in subset:
        kind, scale = f.pop("kind"), f.pop("scale")
        out.append((_fault(kind, scale, profile=Profile.INCIPIENT, **f),))
        out.append((_fault(kind, scale, at=2.0, **f),))
        out.append((_fault(kind, scale, at=boundary_s, **f),))
    out.append((_fault(MASS, 1.25, link=3), _fault(COUL, 1.5, joint=2, at=4.5)))
    out.append((_fault(PAYLOAD, 2.0), _fault(DERATE, 0.75, joint=3, at=4.3)))
    out.append((_fault(VISC, 1.5, joint=2), _fault(COUL, 1.5, joint=2)))
    return out


def case_name(faults) -> str:
    parts = []
    for f in faults:
        parts.append(f"{_label(f)} at {f.time_s:g} s")
    return " + ".join(parts)


def absorbable(cfg, scenario, model) -> bool:
    """Whether the faulted robot can be held still everywhere on the path within the drives'
    (derated) limits: the static torque n(q, 0) plus the Coulomb friction of creeping the way
    the path goes, from the plant's own forward dynamics with every fault fully on."""
    from rtcore.cli.wiring import build_plant

    plant = build_plant(cfg, scenario, model)
    t_on = 1e6                                    # every fault's gamma is 1 by then
    lim = np.asarray(plant.torque_limit_at(t_on))
    path = scenario.path.build()
    s = np.linspace(0.0, 1.0, 801)
    q, fd = path.eval(s), path.d(s)
    for (q2, q3), (d2, d3) in zip(q, fd):
        v2, v3 = 1e-9 * np.sign(d2), 1e-9 * np.sign(d3)
        a0 = np.array(plant.forward_dynamics_f(q2, q3, v2, v3, 0.0, 0.0, t_on))
        a1 = np.array(plant.forward_dynamics_f(q2, q3, v2, v3, 1.0, 0.0, t_on)) - a0
        a2 = np.array(plant.forward_dynamics_f(q2, q3, v2, v3, 0.0, 1.0, t_on)) - a0
        minv = np.column_stack([a1, a2])                  # q'' = M^-1 (tau - n), linear in tau
        n = -np.linalg.solve(minv, a0)
        if np.any(np.abs(n) >= lim):
            return False
    return True


_PLANS: dict = {}


def _plan(cfg, sc):
    from rtcore.cli.wiring import planned_trajectory

    if sc.name not in _PLANS:
        _PLANS[sc.name] = planned_trajectory(cfg, sc)
    return _PLANS[sc.name]


def run_case(args) -> dict:
    """One case in all its variants (runs in a worker process)."""
    config, faults, variants, duration_s = args
    from rtcore.cli.report import sim_report
    from rtcore.cli.wiring import load_scenario, nominal_model, run_sim
    from rtcore.config import load_config

    cfg = load_config(config)
    paper = load_scenario("paper-fault")
    traj, kp, kv = _plan(cfg, paper)
    sc = dataclasses.replace(paper, faults=tuple(faults), duration_s=duration_s)
    row = {"case": case_name(faults), "absorbable": absorbable(cfg, sc, nominal_model(cfg)), "runs": []}
    t_fault = min(f.time_s for f in faults)
    for priority, acc in variants:
        r = sim_report(run_sim(cfg, sc, trajectory=traj, kp=kp, kv=kv, accommodation=acc, priority=priority))
        row["runs"].append({
            "priority": priority, "accommodation": acc, "detected": r["detected"],
            "detection_delay_s": r["detection_delay_s"], "false_alarms": r["false_alarms"],
            "outcome": r["outcome"], "outcome_reason": r["outcome_reason"], "slowdown": r["slowdown"],
            "peak_error_after_fault_rad": r["error_by_phase_rad"]["post_fault_peak"],
            "max_abs_error_last_cycle_rad": r["max_abs_error_last_cycle_rad"],
            "inside_at_end": all(e < t for e, t in zip(r["max_abs_error_last_cycle_rad"], r["tolerance_rad"])),
            "stop_reason": r["stop_reason"], "fault_time_s": t_fault,
            "last_decision_s": max((e["t_s"] for e in r.get("supervisor_events") or []), default=None),
            "accommodated_at_s": next((e["t_s"] for e in r.get("supervisor_events") or []
                                       if e["decision"] == "accommodated"), None),
        })
    return row


def _mrad(v) -> str:
    return "-" if v is None else "/".join(f"{1e3 * x:.1f}" for x in v)


def _variant(run) -> str:
    return run["priority"] if run["accommodation"] else "none"


def markdown(rows) -> str:
    header = ("| fault | absorbable | remedies | detected (delay) | outcome | slowdown "
              "| peak after fault [mrad, j2/j3] | last work cycle [mrad] |")
    lines = [header, "|---|---|---|---|---|---|---|---|"]
    for row in rows:
        for i, run in enumerate(row["runs"]):
            det = f"yes ({1e3 * run['detection_delay_s']:.0f} ms)" if run["detected"] else "no"
            if run["false_alarms"]:
                det += f", {run['false_alarms']} false"
            out = run["outcome"] + ("" if run["inside_at_end"] or run["outcome"] == "stopped" else " (outside)")
            lines.append(f"| {row['case'] if i == 0 else ''} | {('yes' if row['absorbable'] else 'no') if i == 0 else ''} "
                         f"| {_variant(run)} | {det} | {out} | {run['slowdown']:.2g} "
                         f"| {_mrad(run['peak_error_after_fault_rad'])} | {_mrad(run['max_abs_error_last_cycle_rad'])} |")
    return "\n".join(lines)


def verdict(rows) -> dict:
    """The issue's acceptance over the table: absorbable faults end accommodated or degraded
    inside the tolerance; the others stop; nothing ends outside the tolerance unstopped."""
    ok, bad = 0, []
    for row in rows:
        for run in row["runs"]:
            if not run["accommodation"]:
                continue
            good = (run["outcome"] in ("accommodated", "degraded", "healthy") and run["inside_at_end"]) \
                if row["absorbable"] else run["outcome"] == "stopped"
            if good:
                ok += 1
            else:
                bad.append(f"{row['case']} [{_variant(run)}]: {run['outcome']}")
    return {"as_required": ok, "not": bad}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rtcore.tools.fault_table", description=__doc__.split("\n\n")[0],
                                 epilog=__doc__.split("\n\n", 2)[2], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", metavar="FILE", help="controller config (default: config/rtcore.yaml)")
    ap.add_argument("--jobs", type=COUNT, default=2, help="worker processes (default: 2)")
    ap.add_argument("--duration", type=SECONDS, default=10.0, metavar="S", help="run length (default: 10 s)")
    ap.add_argument("--quick", action="store_true", help="a few cases of each part")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--render", metavar="FILE.json", help="print the tables of a saved --json result, running nothing")
    args = ap.parse_args(argv)
    if args.render:
        import json

        print(render(json.loads(open(args.render).read())))
        return 0

    from rtcore.cli.wiring import load_scenario
    from rtcore.config import load_config

    cfg = load_config(args.config)
    traj, _, _ = _plan(cfg, load_scenario("paper-fault"))
    # The first start of a traversal after 4 s: the cycle's rows repeat after loop_start.
    first, cycle = (traj.loop_start + 1) / cfg.timing.rate_hz, traj.cycle_s
    boundary_s = round(first + math.ceil((4.0 - first) / cycle) * cycle, 3)
    part1, part2 = kinds(), others(boundary_s)
    if args.quick:
        part1, part2 = part1[3::8], part2[::5]
    jobs = [(args.config, f, VARIANTS, args.duration) for f in part1]
    jobs += [(args.config, f, VARIANTS[::3], args.duration) for f in part2]
    t0 = time.perf_counter()
    rows = []
    import multiprocessing as mp

    with mp.get_context("fork").Pool(args.jobs) as pool:
        for i, row in enumerate(pool.imap(run_case, jobs), 1):
            rows.append(row)
            left = (time.perf_counter() - t0) / i * (len(jobs) - i)
            print(f"fault_table: {i}/{len(jobs)} {row['case']} ({left:.0f} s left)", file=sys.stderr, flush=True)
    split = len(part1)
    result = {"boundary_s": boundary_s, "duration_s": args.duration, "kinds": rows[:split], "others": rows[split:],
              "verdict": verdict(rows), "wall_s": time.perf_counter() - t0}
    if args.json:
        print(jsonout.dumps(result, indent=2))
        return 0
    print(render(result))
    return 0


def render(result: dict) -> str:
    """The markdown tables of a result (``main``'s, or its ``--json`` read back)."""
    v = result["verdict"]
    lines = [f"Each fault kind at 4.0 s (mid-motion), abrupt; runs of {result['duration_s']:g} s", "",
             markdown(result["kinds"]), "",
             (f"Profiles (incipient: tau 0.2 s), times (2.0 s: learning window; {result['boundary_s']:g} s: "
              f"a traversal begins) and pairs"), "", markdown(result["others"]), "",
             f"{v['as_required']} runs with accommodation as required; not: {len(v['not'])}"]
    lines += [f"- {line}" for line in v["not"]]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
