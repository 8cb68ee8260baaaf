"""``rtcore sim``: a scenario in lockstep simulation, with its report."""

from __future__ import annotations

import sys

from rtcore.cli.args import SECONDS, live_address, number
from rtcore.cli.main import EXIT_FAILED, EXIT_OK, EXIT_USAGE
from rtcore.cli.report import print_json, print_sim_summary, sim_report, trace_note
from rtcore.config import load_config


def add_parser(sub) -> None:
    p = sub.add_parser(
        "sim", help="run a scenario in lockstep simulation",
        description="Run a scenario in lockstep (SimClock: no sleeping, as fast as the CPU allows) "
                    "with the controller on the in-process plant, and report tracking and timing, "
                    "and how the run ended for the robot (outcome: healthy, accommodated, degraded, "
                    "stopped, not_accommodated; docs/supervisor.md).",
        epilog="Exit status: 0 the run completed; 1 it ended in a safe stop or in the supervisor's "
               "controlled stop (a fault nothing accommodated); 2 usage or config error.")
    p.add_argument("--config", metavar="FILE", help="controller config (default: config/rtcore.yaml)")
    p.add_argument("--scenario", metavar="NAME|FILE",
                   help="shipped scenario name (config/scenarios/NAME.yaml) or a YAML file (default: nominal)")
    p.add_argument("--campaign", metavar="FILE.yaml",
                   help="re-run one run of a campaign (`rtcore campaign`): its config, scenario, robot, "
                        "seed, fault and commissioning; with --run")
    p.add_argument("--run", type=number(int, min=0), metavar="ID", help="the campaign run's id (run.id of its table)")
    p.add_argument("--duration", type=SECONDS, metavar="S", help="override the scenario's duration, s")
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
    p.add_argument("--live", type=live_address, metavar="[HOST:]PORT",
                   help="with --wall-clock: serve the log's channels over the Foxglove WebSocket protocol "
                        "while it runs (loopback unless HOST is given; 0: any free port), from the "
                        "recorder's writer process (docs/logging.md)")
    p.add_argument("--backend", choices=("sim", "can"), default="sim",
                   help="sim: the plant called in-process (default); can: the same plant behind "
                        "emulated CiA 402 drives on python-can's virtual bus, configured by SDO, every "
                        "SYNC, TPDO and RPDO encoded (torque on the wire in per mille of the drives' "
                        "30 N m: 0.03 N m steps)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the summary")
    p.set_defaults(func=run)


def run(args) -> int:
    from rtcore.cli.wiring import load_scenario, planned_trajectory, run_end_s, run_sim
    from rtcore.planning.trajectory import Trajectory

    if (args.campaign is None) != (args.run is None):
        print("rtcore sim: error: --campaign and --run go together (see --help)", file=sys.stderr)
        return EXIT_USAGE
    accommodation, priority, duration = not args.no_accommodation, args.priority, args.duration
    if args.campaign is not None:
        clash = [o for o, v in (("--config", args.config), ("--scenario", args.scenario),
                                ("--trajectory", args.trajectory)) if v is not None]
        if clash:
            print(f"rtcore sim: error: --campaign names the run's own config and scenario; drop {clash[0]} "
                  f"(see --help)", file=sys.stderr)
            return EXIT_USAGE
        from rtcore.cli.campaign_runs import campaign_run, commission, materialize

        record = campaign_run(args.campaign, args.run)
        cfg, scenario = materialize(record)
        traj, kp, kv = commission(record)
        accommodation = accommodation and record["accommodation"]
        priority = priority or record["priority"]
        duration = duration if duration is not None else record["duration_s"]
    else:
        cfg = load_config(args.config)
        scenario = load_scenario(args.scenario)
        run_end_s(scenario, args.duration)
        if args.trajectory:
            traj = Trajectory.load(args.trajectory)
            kp, kv = traj.metadata.get("kp"), traj.metadata.get("kv")
        else:
            traj, kp, kv = planned_trajectory(cfg, scenario)
    clock = None
    if args.live is not None and not args.wall_clock:
        print("rtcore sim: --live needs --wall-clock (a lockstep run is over before a viewer connects)",
              file=sys.stderr)
        return EXIT_USAGE
    if args.wall_clock:
        from rtcore.runtime.clock import WallClock

        clock = WallClock.from_timing(cfg.timing)
    run = run_logged(run_sim, args.log, cfg, scenario, trajectory=traj, duration_s=duration, kp=kp,
                     kv=kv, accommodation=accommodation, priority=priority, backend=args.backend,
                     clock=clock, live=args.live, on_loop=announce_live)
    if run is None:
        return EXIT_USAGE
    report = sim_report(run)
    note = trace_note(run)
    if note:
        print(f"rtcore sim: {note}", file=sys.stderr)
    if args.log:
        report["log"] = args.log
    if args.plot:
        from rtcore.analysis.plots import fault_figure, tracking_figure

        if scenario.faults:
            # The paper's Figs. 4-6 need the run with and the run without reconfiguration.
            other = run_sim(cfg, scenario, trajectory=traj, duration_s=duration, kp=kp, kv=kv,
                            accommodation=not accommodation, priority=priority, backend=args.backend)
            with_acc, without = (run, other) if accommodation else (other, run)
            t_f = scenario.first_fault_s
            fault_figure(with_acc.rows, without.rows, run.loop.layout, cfg.control.tolerance_rad, t_f,
                         args.plot, title=_titled(f"rtcore sim --scenario {scenario.name} (cf. the paper's "
                                                  f"Figs. 4-6)", run),
                         window_s=(max(0.0, t_f - 1.0), report["duration_s"]))
        else:
            tracking_figure(run.rows, run.loop.layout, cfg.control.tolerance_rad, args.plot,
                            title=_titled(f"rtcore sim --scenario {scenario.name}", run),
                            torque_limit_nm=cfg.control.torque_limit_nm)
        report["plot"] = args.plot
    if args.json:
        print_json(report)
    else:
        print_sim_summary(report)
        if args.plot:
            print(f"  plot: {args.plot}")
        if args.log:
            print(f"  log:  {args.log}")
    # The supervisor's controlled stop ends the run "requested", but a fault was not held.
    ok = run.result.reason.value in ("completed", "requested") and run.loop.supervisor_stop is None
    return EXIT_OK if ok else EXIT_FAILED


def announce_live(loop) -> None:
    """One line on stderr with the live view's address, once the recorder serves it."""
    from rtcore.log.recorder import recorder_of

    rec = recorder_of(loop.sink)
    if rec is not None and rec.live is not None:
        print(f"rtcore: live view on ws://{rec.live[0]}:{rec.live_port} (Foxglove: Open connection, "
              "Foxglove WebSocket)", file=sys.stderr, flush=True)


def _titled(title: str, run) -> str:
    """A plot's title, saying which cycles it shows when the trace kept not all of them."""
    d = run.trace.describe()
    if d["complete"]:
        return title
    return f"{title}\nevery {d['every_nth_cycle']}th of {d['cycles']} cycles shown"


def run_logged(run_sim, log_path, *a, **kw):
    """run_sim(..., log_path=log_path); a log that cannot be written: one line, None."""
    from rtcore.log.recorder import RecorderError

    try:
        return run_sim(*a, log_path=log_path, **kw)
    except RecorderError as exc:
        print(f"rtcore: log error: {exc}", file=sys.stderr)
        return None


