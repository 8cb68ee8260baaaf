"""The ``rtcore`` command: simulate, plan, calibrate, replay, run the daemon, benchmark.

Every sub-command validates its config once, at the start; a bad file or key
prints one line naming it and exits with status 2.
"""

from __future__ import annotations

import argparse
import sys

from rtcore import jsonout
from rtcore.config import ConfigError, load_config

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def _print_json(obj) -> None:
    print(jsonout.dumps(obj, indent=2))


def _fmt_pair(v, scale=1.0, fmt="{:.4g}") -> str:
    return "(" + ", ".join(fmt.format(x * scale) for x in v) + ")"


# -- rtcore sim ----------------------------------------------------------------------------
def _add_sim(sub) -> None:
    p = sub.add_parser(
        "sim", help="run a scenario in lockstep simulation",
        description="Run a scenario in lockstep (SimClock: no sleeping, as fast as the CPU allows) "
                    "with the controller on the in-process plant, and report tracking and timing.")
    p.add_argument("--config", metavar="FILE", help="controller config (default: config/rtcore.yaml)")
    p.add_argument("--scenario", metavar="NAME|FILE", default="nominal",
                   help="shipped scenario name (config/scenarios/NAME.yaml) or a YAML file (default: nominal)")
    p.add_argument("--duration", type=float, metavar="S", help="override the scenario's duration, s")
    p.add_argument("--trajectory", metavar="TRAJ",
                   help="run on a trajectory file written by `rtcore plan --out` (its gains too)")
    p.add_argument("--plot", metavar="PNG",
                   help="write desired vs actual angles, error and torque; for a scenario with a fault, "
                        "the paper's Figs. 4-6 (angles and NN outputs, with and without reconfiguration)")
    p.add_argument("--priority", choices=("auto", "dynamics", "saturation"),
                   help="which remedy the supervisor tries first: auto (the fuzzy fault tree, "
                        "the config's default), or a forced order")
    p.add_argument("--wall-clock", action="store_true",
                   help="pace the loop at its real rate (WallClock) instead of lockstep: replanning then "
                        "runs in a forked process and is swapped in when ready, as on the robot")
    p.add_argument("--no-accommodation", action="store_true",
                   help="detect faults but never reconfigure (to see what the fault does)")
    p.add_argument("--log", metavar="FILE.mcap",
                   help="record every cycle to this MCAP log (see `rtlog`, `rtcore replay`)")
    p.add_argument("--backend", choices=("sim", "can"), default="sim",
                   help="sim: the plant called in-process (default); can: the same plant behind "
                        "emulated CiA 402 drives on python-can's virtual bus, every SYNC, TPDO and "
                        "RPDO encoded (torque on the wire in 0.01 N m steps)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the summary")
    p.set_defaults(func=_cmd_sim)


def sim_report(run) -> dict:
    from rtcore import metrics

    cfg, rows, layout = run.cfg, run.rows, run.loop.layout
    out = {
        "scenario": run.scenario.name,
        "rate_hz": cfg.timing.rate_hz,
        "cycles": len(rows),
        "duration_s": len(rows) / cfg.timing.rate_hz,
        "stop_reason": run.result.reason.value,
        "stop_detail": run.result.detail,
        "tolerance_rad": list(cfg.control.tolerance_rad),
        "kp": list(run.loop.controller.kp),
        "kv": list(run.loop.controller.kv),
    }
    out.update(metrics.summary(rows, layout, cfg.control.tolerance_rad))
    stats = run.loop.executive.stats
    t_fault = run.scenario.first_fault_s
    if t_fault is not None:
        # Back inside for at least one work cycle before the run ends, or it does not count.
        out.update(metrics.fault_summary(rows, layout, cfg.control.tolerance_rad, t_fault,
                                         1.0 / cfg.timing.rate_hz, hold_s=run.loop.trajectory.cycle_s))
    else:
        # No fault in the scenario: any alarm is a false one.
        out["alarm_time_s"] = run.loop.alarm_time_s
        out["false_alarms"] = int(run.loop.alarm_time_s is not None)
    out["accommodation"] = run.loop.accommodation
    sup = run.loop.supervisor
    if run.loop.replanned_at_s is not None:
        # What the cycle that swapped the new trajectory in cost (the estimate task swaps it).
        k = round(run.loop.replanned_at_s * cfg.timing.rate_hz)
        if 0 <= k < len(rows):
            out["swap_cycle_task_us"] = {n: float(rows[k, layout.index[f"{n}_us"]])
                                         for n in run.loop.TASK_ORDER}
    if sup is not None:
        out["priority"] = sup.priority.value
        out["hypothesis_order"] = [h.value for h in sup.order] if sup.order else None
        out["remedies_applied"] = [{"hypothesis": h.value, "t_s": t} for t, h in sup.applied]
        out["supervisor_phase"] = sup.phase.value
        out["supervisor_events"] = [
            {"t_s": e.t_s, "decision": e.decision.name.lower(),
             "hypothesis": e.hypothesis.value if e.hypothesis else None, "reason": e.reason,
             **({"importance": e.importance, "ranking": e.ranking} if e.importance else {})}
            for e in sup.events]
    if run.loop.replanner is not None and run.loop.replanner.results:
        out["replanning"] = [{"planning_time_s": r.planning_time_s, "ok": r.trajectory is not None,
                              "error": r.error} for r in run.loop.replanner.results]
    out["replanned_at_s"] = run.loop.replanned_at_s
    out["timing"] = {
        n: {"median_us": s.time_us.percentile(50), "p99_us": s.time_us.percentile(99),
            "max_us": s.time_us.hi, "budget_us": s.budget_us, "overruns": s.overruns}
        for n, s in stats.tasks.items()
    }
    out["cycle_compute_us"] = stats.cycle_compute_us.summary().as_dict()
    out["between_cycles_us"] = stats.between_cycles_us.summary().as_dict()   # the sim backend's plant
    out["wall_time_s"] = run.wall_s
    out["realtime_factor"] = out["duration_s"] / run.wall_s if run.wall_s > 0 else None
    return out


def _print_sim_summary(r: dict) -> None:
    tol = r["tolerance_rad"]
    print(f"scenario {r['scenario']}: {r['cycles']} cycles at {r['rate_hz']:g} Hz "
          f"({r['duration_s']:.3f} s simulated in {r['wall_time_s']:.2f} s, "
          f"{r['realtime_factor']:.1f}x real time), stop: {r['stop_reason']}")
    print(f"  max |e|  {_fmt_pair(r['max_abs_error_rad'], 1e3)} mrad   tolerance {_fmt_pair(tol, 1e3)} mrad"
          f"   -> {'inside' if r['within_tolerance'] else 'OUTSIDE'}")
    print(f"  rms e    {_fmt_pair(r['rms_error_rad'], 1e3)} mrad")
    print(f"  max |tau| {_fmt_pair(r['max_abs_torque_nm'])} N m, clamped cycles {r['clamped_cycles']}")
    if "fault_time_s" in r:
        det = (f"detected at {r['detection_time_s']:.3f} s (delay {1e3 * r['detection_delay_s']:.1f} ms)"
               if r["detected"] else "NOT detected")
        acc = r["accommodation_delay_s"]
        acc_s = "never back inside" if acc is None else f"{acc:.3f} s"
        phases = r["error_by_phase_rad"]
        print(f"  fault at {r['fault_time_s']:.3f} s: {det}, false alarms {r['false_alarms']}, "
              f"accommodation {'on' if r['accommodation'] else 'off'}, accommodation delay {acc_s}")
        for name, v in phases.items():
            if v is not None:
                print(f"    max |e| {name:<19}{_fmt_pair(v, 1e3)} mrad")
    for e in r.get("supervisor_events", []):
        print(f"  supervisor {e['t_s']:8.3f} s  {e['decision']:<22} {e['reason']}")
    print("  task      median    p99     max  budget  overruns  [us]")
    for n, s in r["timing"].items():
        print(f"  {n:<9}{s['median_us']:7.1f}{s['p99_us']:7.1f}{s['max_us']:8.1f}{s['budget_us']:8.0f}"
              f"{s['overruns']:10d}")


def _cmd_sim(args) -> int:
    from rtcore.app import load_scenario, planned_trajectory, run_sim
    from rtcore.trajectory import Trajectory

    cfg = load_config(args.config)
    scenario = load_scenario(args.scenario)
    if args.trajectory:
        traj = Trajectory.load(args.trajectory)
        kp, kv = traj.metadata.get("kp"), traj.metadata.get("kv")
    else:
        traj, kp, kv = planned_trajectory(cfg, scenario)
    clock = None
    if args.wall_clock:
        from rtcore.clock import WallClock

        clock = WallClock.from_timing(cfg.timing)
    run = _run_logged(run_sim, args.log, cfg, scenario, trajectory=traj, duration_s=args.duration, kp=kp,
                      kv=kv, accommodation=not args.no_accommodation, priority=args.priority,
                      backend=args.backend, clock=clock)
    if run is None:
        return EXIT_USAGE
    report = sim_report(run)
    if args.log:
        report["log"] = args.log
    if args.plot:
        from rtcore.plots import fault_figure, tracking_figure

        if scenario.faults:
            # The paper's Figs. 4-6 need the run with and the run without reconfiguration.
            other = run_sim(cfg, scenario, trajectory=traj, duration_s=args.duration, kp=kp, kv=kv,
                            accommodation=args.no_accommodation, priority=args.priority,
                            backend=args.backend)
            with_acc, without = (other, run) if args.no_accommodation else (run, other)
            t_f = scenario.first_fault_s
            fault_figure(with_acc.rows, without.rows, run.loop.layout, cfg.control.tolerance_rad, t_f,
                         args.plot, title=f"rtcore sim --scenario {scenario.name} (cf. the paper's Figs. 4-6)",
                         window_s=(max(0.0, t_f - 1.0), len(run.rows) / cfg.timing.rate_hz))
        else:
            tracking_figure(run.rows, run.loop.layout, cfg.control.tolerance_rad, args.plot,
                            title=f"rtcore sim --scenario {scenario.name}",
                            torque_limit_nm=cfg.control.torque_limit_nm)
        report["plot"] = args.plot
    if args.json:
        _print_json(report)
    else:
        _print_sim_summary(report)
        if args.plot:
            print(f"  plot: {args.plot}")
        if args.log:
            print(f"  log:  {args.log}")
    return EXIT_OK if run.result.reason.value in ("completed", "requested") else EXIT_FAILED


def _run_logged(run_sim, log_path, *a, **kw):
    """run_sim(..., log_path=log_path); a log that cannot be written: one line, None."""
    from drivers.mcap_log import RecorderError

    try:
        return run_sim(*a, log_path=log_path, **kw)
    except RecorderError as exc:
        print(f"rtcore: log error: {exc}", file=sys.stderr)
        return None


# -- rtcore demo ---------------------------------------------------------------------------
def _add_demo(sub) -> None:
    p = sub.add_parser(
        "demo", help="the main job on its embedded default (what `make demo` runs)",
        description="Run the embedded default end to end in simulation and leave its summary "
                    "(summary.json) and figures (*.png) in --out.")
    p.add_argument("--out", default="out", metavar="DIR", help="output folder (default: out)")
    p.add_argument("--config", metavar="FILE", help="controller config (default: config/rtcore.yaml)")
    p.add_argument("--log", metavar="FILE.mcap", help="MCAP log of every cycle (default: OUT/run.mcap)")
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args) -> int:
    from pathlib import Path

    from rtcore.app import load_scenario, plan_scenario, run_sim
    from rtcore.plots import fault_figure, tracking_figure

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = load_config(args.config)
    scenario = load_scenario("paper-fault")
    print(f"rtcore demo: scenario {scenario.name}: Cahill's Steps 1-4 (toppra), then the fault run",
          file=sys.stderr)
    plan = plan_scenario(cfg, scenario)
    traj, kp, kv = plan.trajectory, plan.kp, plan.kv
    log_path = args.log or str(out / "run.mcap")
    run = _run_logged(run_sim, log_path, cfg, scenario, trajectory=traj, kp=kp, kv=kv)
    if run is None:
        return EXIT_USAGE
    bare = run_sim(cfg, scenario, trajectory=traj, kp=kp, kv=kv, accommodation=False)
    report = sim_report(run)
    report["plan"] = plan.report()
    report["without_accommodation"] = {k: v for k, v in sim_report(bare).items()
                                       if k not in ("timing", "cycle_compute_us", "between_cycles_us")}
    report["log"] = log_path
    png = out / "tracking.png"
    tracking_figure(run.rows, run.loop.layout, cfg.control.tolerance_rad, png,
                    title=f"rtcore demo: scenario {scenario.name} (with accommodation)",
                    torque_limit_nm=cfg.control.torque_limit_nm,
                    fault_time_s=report.get("fault_time_s"))
    fig = out / "paper_figs_4_6.png"
    fault_figure(run.rows, bare.rows, run.loop.layout, cfg.control.tolerance_rad, report["fault_time_s"], fig,
                 title="paper-fault: +10 % link-3 mass at t = 4 s (cf. the paper's Figs. 4-6)",
                 window_s=(report["fault_time_s"] - 1.0, scenario.duration_s))
    report["plots"] = [str(png), str(fig)]
    (out / "summary.json").write_text(jsonout.dumps(report, indent=2))
    _print_sim_summary(report)
    b = report["without_accommodation"]
    print(f"  without accommodation: max |e| after the fault "
          f"{_fmt_pair(b['error_by_phase_rad']['post_fault_peak'], 1e3)} mrad "
          f"(tolerance {_fmt_pair(cfg.control.tolerance_rad, 1e3)} mrad)")
    print(f"  plan: kp {_fmt_pair(plan.kp)}, kv {_fmt_pair(plan.kv)}, traversal "
          f"{plan.reserve.duration_s:.3f} s (time-optimal without reserve {plan.optimal.duration_s:.3f} s)")
    print(f"  summary: {out / 'summary.json'}\n  figures: {png}, {fig}\n  log:     {log_path}")
    return EXIT_OK if run.result.reason.value == "completed" else EXIT_FAILED


# -- entry point ---------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rtcore",
        description="Real-time fault-tolerant computed-torque controller for PUMA 560 joints 2-3 "
                    "(time-optimal path tracking, NN fault estimation, fuzzy supervisor).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    _add_sim(sub)
    _add_demo(sub)
    # Sub-commands that live in their own modules: each exposes add_parser(sub) and run(args).
    for mod in ("rtcore.fault_tree_cmd", "rtcore.calibrate_cmd", "rtcore.bench_cmd", "rtcore.replay_cmd",
                "rtcore.run_cmd", "rtcore.plan_cmd",):
        try:
            module = __import__(mod, fromlist=["add_parser"])
        except ImportError:
            continue
        module.add_parser(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"rtcore: config error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("rtcore: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
