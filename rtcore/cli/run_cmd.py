"""``rtcore run``: the controller as a daemon on a CAN bus.

The executive on the ``WallClock`` with the ``can`` HAL backend (drivers/can/backend.py),
talking CiA 402 cyclic synchronous torque to the joint drives (real ones, or ``sim-plant``
on the same bus). Like ``rtcore sim`` this is wiring (it may import ``drivers``); the
controller itself knows no bus.

Life of a run:

1. Start-up: open the bus (python-can's conventions; default socketcan on vcan0), wait for
   every drive's heartbeat, NMT START, the CiA 402 enable sequence (fault reset included),
   then check that the arm is at the path's start (within the tracking tolerance). Any
   failure: exit 3, the drives left disabled and pre-operational.
2. Running: one cycle per period, a status line every ``--status-interval`` seconds.
3. End:
   * SIGINT / SIGTERM (or ``--duration`` elapsed): a controlled stop (IEC 60204-1 stop
     category 1). At the next cycle boundary the reference becomes "hold the measured
     position, zero velocity" and the computed-torque law, gravity included, brings the arm to
     rest for ``bus.stop_hold_cycles`` cycles (``--hold-cycles``); then zero torque and
     DISABLE_OPERATION (the drives apply their brakes), SHUTDOWN, NMT pre-operational. A second
     signal cuts the hold short. Exit 0.
   * A fault (drive EMCY or FAULT statusword, TPDOs missing beyond ``bus.stale_tpdo_cycles``,
     lost heartbeat, malformed frame sequence, too many deadline misses, a task error): the
     executive's safe stop (stop category 0: zero torque and DISABLE_OPERATION in the same
     cycle, the arm held by the brakes), then SHUTDOWN, NMT pre-operational. Exit 1, the
     reason logged.

Exit status: 0 stopped on request, 1 safe stop after a fault, 2 usage or config error,
3 start-up failed (bus unavailable, drives silent or not enabled, arm not at the start).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import signal
import sys
import time

import numpy as np

from rtcore import jsonout
from rtcore.config import load_config

EXIT_OK, EXIT_SAFE_STOP, EXIT_USAGE, EXIT_STARTUP = 0, 1, 2, 3

_EPILOG = """\
what the operator sees (stderr):
  start-up lines (bus, drives' heartbeats, CiA 402 states, "drives enabled"), then a status
  line every --status-interval s (cycle, max |e| since the last line, deadline misses, bus
  counters), and one line saying how it ended, with the exit status.

exit status:
  0  stopped on SIGINT/SIGTERM or after --duration: hold, then drives disabled
  1  safe stop after a fault (the reason is logged): drives disabled
  2  usage or config error
  3  start-up failed: bus unavailable, no heartbeat, enable timeout, arm not at the path start
"""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "run", help="the controller daemon on a CAN bus (CiA 402 drives, e.g. sim-plant)",
        description="Run the controller on the wall clock against CiA 402 joint drives on a CAN "
                    "bus (python-can's conventions: --interface/--channel/--bitrate, else "
                    "CAN_INTERFACE/CAN_CHANNEL/CAN_BITRATE or can.conf, else socketcan on vcan0). "
                    "Start sim-plant on the same bus to drive the simulated arm.",
        epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", metavar="FILE", help="controller config (default: config/rtcore.yaml)")
    p.add_argument("--scenario", metavar="NAME|FILE", default="nominal",
                   help="the path to track (its reference: nominal or planned; default: nominal)")
    p.add_argument("--trajectory", metavar="TRAJ",
                   help="track a trajectory file written by `rtcore plan --out` (its gains too)")
    p.add_argument("--rate", type=float, metavar="HZ", help="control rate (default: timing.rate_hz)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="stop (as on SIGINT) after S seconds (default: run until a signal)")
    p.add_argument("--interface", help="python-can interface (default: bus.interface, python-can config)")
    p.add_argument("--channel", help="python-can channel (default: bus.channel, python-can config)")
    p.add_argument("--bitrate", type=int, help="bit/s (default: bus.bitrate, python-can config)")
    p.add_argument("--hold-cycles", type=int, metavar="N",
                   help="cycles of position hold before disabling on a stop (default: bus.stop_hold_cycles)")
    p.add_argument("--status-interval", type=float, default=1.0, metavar="S",
                   help="seconds between status lines (0: none; default 1)")
    p.add_argument("--log", metavar="FILE.mcap",
                   help="record every cycle and every CAN frame to this MCAP log (writer in its own process)")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout at the end")
    p.set_defaults(func=run)


class Log:
    """``rtcore run: [   1.234] text`` on stderr (seconds since start)."""

    def __init__(self, prefix: str = "rtcore run:"):
        self.prefix = prefix
        self.t0 = time.monotonic()

    def __call__(self, text: str) -> None:
        print(f"{self.prefix} [{time.monotonic() - self.t0:8.3f}] {text}", file=sys.stderr, flush=True)


class _Interrupted(Exception):
    pass


@dataclasses.dataclass
class StopControl:
    """What the signal handler asks for; acted on by ``RunMonitor`` at a cycle boundary."""

    signals: list = dataclasses.field(default_factory=list)
    in_startup: bool = True
    executive: object = None


class RunMonitor:
    """The loop's record sink for the daemon: status lines, the controlled stop, a trace.

    ``put(row)`` runs in the record task at the end of each cycle (a few comparisons; a
    formatted line every ``status_cycles``). A stop request turns the reference into a hold of
    the measured position from the next cycle on, and ends the run ``hold_cycles`` later.
    """

    def __init__(self, loop, hal, stop: StopControl, log, *, status_cycles: int, hold_cycles: int,
                 stop_after_cycles: int | None = None, trace=None):
        self.loop, self.hal, self.stop, self.log = loop, hal, stop, log
        idx = loop.layout.index
        self._i = (idx["q2_ref_rad"], idx["q3_ref_rad"], idx["q2_meas_rad"], idx["q3_meas_rad"])
        self.status_cycles = status_cycles
        self.hold_cycles = hold_cycles
        self.stop_after_cycles = stop_after_cycles
        self.trace = trace
        self.max_e = [0.0, 0.0]
        self.cycles = 0
        self.hold_from: int | None = None
        self.held = 0
        self.stop_cause = ""

    def put(self, row) -> None:
        i2, i3, m2, m3 = self._i
        self.max_e[0] = max(self.max_e[0], abs(row[i2] - row[m2]))  # during the hold: from
        self.max_e[1] = max(self.max_e[1], abs(row[i3] - row[m3]))  # the held position
        if self.hold_from is None and self.trace is not None:
            self.trace.put(row)
        self.cycles += 1
        if self.status_cycles and self.cycles % self.status_cycles == 0:
            self._status()
        if self.hold_from is None:
            if self.stop.signals:
                self.begin_hold(f"on {self.stop.signals[0]}")
            elif self.cycles == self.stop_after_cycles:
                self.begin_hold("after --duration")
        elif self.hold_from is not None:
            self.held += 1
            if self.held >= self.hold_cycles or len(self.stop.signals) > 1:
                self.loop.executive.request_stop(f"hold done {self.stop_cause}")

    def begin_hold(self, cause: str) -> None:
        """From the next cycle: reference = the measured position at rest (gravity held)."""
        from rtcore.planning.trajectory import Trajectory

        loop = self.loop
        q = np.array([loop.q, loop.q], float)
        loop.trajectory = Trajectory(loop.cfg.timing.rate_hz, q, np.zeros((2, 2)), np.zeros((2, 2)))
        loop.traj_k0 = loop.executive.cycle + 1
        loop.replan_pending = False  # a replan in flight would swap the hold away
        self.hold_from = loop.executive.cycle + 1
        self.stop_cause = cause
        self.log(f"stopping {cause}: holding ({loop.q[0]:.4f}, {loop.q[1]:.4f}) rad for "
                 f"{self.hold_cycles} cycles, then disabling the drives")
        if self.hold_cycles == 0:
            loop.executive.request_stop(f"stop {cause}")

    def _status(self) -> None:
        ex, c = self.loop.executive, self.hal.counters
        s = ex.stats
        over = sum(t.overruns for t in s.tasks.values())
        self.log(
            f"cycle {ex.cycle}: max |e| ({1e3 * self.max_e[0]:.3f}, {1e3 * self.max_e[1]:.3f}) mrad"
            f"{' (hold)' if self.hold_from is not None else ''}, deadline misses {s.deadline_misses}, "
            f"overruns {over}; bus rx {c['rx']} tx {c['tx']}, missed TPDO {c['missed_tpdo']}, late "
            f"{c['late_tpdo']}, unknown {c['unknown']}, bad length {c['bad_length']}, error frames "
            f"{c['bus_errors']}, send errors {c['tx_errors']}")
        self.max_e = [0.0, 0.0]


def _realtime_session(cfg, log):
    try:
        from rtcore.runtime.realtime import RealtimeSession
    except ImportError:
        log("real-time set-up unavailable (rtcore.runtime.realtime missing): plain scheduling")
        return contextlib.nullcontext(None)
    return RealtimeSession(cfg.timing.realtime)


def run(args) -> int:
    from rtcore.cli.wiring import load_scenario, nominal_model, planned_trajectory, rad_per_count
    from rtcore.control.loop import ControlLoop
    from rtcore.drivers.base import HalError, create_backend
    from rtcore.drivers.can.bus import BusUnavailableError
    from rtcore.planning.trajectory import Trajectory
    from rtcore.records import TraceBuffer
    from rtcore.runtime.clock import WallClock

    log = Log()
    cfg = load_config(args.config)
    if args.rate is not None:
        if not 1.0 <= args.rate <= 20000.0:
            print(f"rtcore run: --rate {args.rate:g} outside 1..20000 Hz", file=sys.stderr)
            return EXIT_USAGE
        cfg = dataclasses.replace(cfg, timing=dataclasses.replace(cfg.timing, rate_hz=args.rate))
    bus_over = {k: v for k, v in (("interface", args.interface), ("channel", args.channel),
                                  ("bitrate", args.bitrate), ("stop_hold_cycles", args.hold_cycles))
                if v is not None}
    if bus_over:
        cfg = dataclasses.replace(cfg, bus=dataclasses.replace(cfg.bus, **bus_over))
    if cfg.bus.stop_hold_cycles < 0 or (args.duration is not None and args.duration <= 0):
        print("rtcore run: --hold-cycles must be >= 0 and --duration > 0", file=sys.stderr)
        return EXIT_USAGE
    scenario = load_scenario(args.scenario)
    rate = cfg.timing.rate_hz
    kp = kv = None
    if args.trajectory:
        traj = Trajectory.load(args.trajectory)
        kp, kv = traj.metadata.get("kp"), traj.metadata.get("kv")
        if abs(traj.rate_hz - rate) > 1e-9:
            print(f"rtcore run: {args.trajectory} is sampled at {traj.rate_hz:g} Hz, the loop runs at "
                  f"{rate:g} Hz (use --rate {traj.rate_hz:g})", file=sys.stderr)
            return EXIT_USAGE
    else:
        traj, kp, kv = planned_trajectory(cfg, scenario)
    model = nominal_model(cfg)
    log(f"config {cfg.source}; path of scenario {scenario.name} ({scenario.reference}), {rate:g} Hz")
    try:
        hal = create_backend("can", cfg=cfg, rad_per_count=rad_per_count(cfg, model), log=log)
    except BusUnavailableError as exc:
        log(f"error: {exc}; exit {EXIT_STARTUP}")
        return EXIT_STARTUP
    log(f"bus {hal.description}; drive nodes {cfg.bus.node_ids[0]} (joint 2), "
        f"{cfg.bus.node_ids[1]} (joint 3)")

    # Everything slow is built before start-up: once the drives are enabled they expect
    # SYNC every period (their watchdog is tens of ms; building the loop takes longer).
    stop = StopControl()
    cycles = round(args.duration * rate) if args.duration else None
    loop = ControlLoop(cfg, model, hal, traj, rad_per_count(cfg, model), kp=kp, kv=kv)
    trace = TraceBuffer(loop.layout, cycles) if cycles else None
    status_cycles = max(round(args.status_interval * rate), 1) if args.status_interval > 0 else 0
    monitor = RunMonitor(loop, hal, stop, log, status_cycles=status_cycles,
                         hold_cycles=cfg.bus.stop_hold_cycles, stop_after_cycles=cycles, trace=trace)
    loop.sink = monitor
    executive = loop.make_executive(WallClock.from_timing(cfg.timing), on_warning=log)
    stop.executive = executive
    recorder = None
    if args.log:
        from rtcore.log.recorder import RecorderError, start_run_log

        try:
            recorder = start_run_log(args.log, cfg, scenario, loop, backend="can")
        except RecorderError as exc:
            log(f"error: {exc}; exit {EXIT_USAGE}")
            return EXIT_USAGE
        hal.frame_sink = recorder      # raw frames on /rtcore/can
        log(f"recording to {args.log}")

    def on_signal(signum, frame):
        name = signal.Signals(signum).name
        if stop.in_startup:
            raise _Interrupted(name)
        stop.signals.append(name)

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    session = _realtime_session(cfg, log)
    report: dict = {"scenario": scenario.name, "rate_hz": rate}
    try:
        with session:
            for item in getattr(session, "items", None) or ():
                log(f"real-time: {item.name} {item.grant.value}"
                    + (f" ({item.detail})" if item.detail else ""))
            try:
                hal.start()
            except HalError as exc:
                log(f"start-up failed: {exc}; drives left disabled; exit {EXIT_STARTUP}")
                return EXIT_STARTUP
            except _Interrupted as exc:
                log(f"interrupted by {exc} during start-up; drives left disabled; exit {EXIT_OK}")
                return EXIT_OK
            stop.in_startup = False  # from here a signal asks for the controlled stop
            q_start, q_ref, tol = hal.position_rad, traj.row(0)[:2], cfg.control.tolerance_rad
            if any(abs(a - b) > t for a, b, t in zip(q_start, q_ref, tol)):
                hal.stop()
                log(f"start-up failed: the arm is at ({q_start[0]:.4f}, {q_start[1]:.4f}) rad, the "
                    f"path starts at ({q_ref[0]:.4f}, {q_ref[1]:.4f}) rad (tolerance {tol[0]:g}, "
                    f"{tol[1]:g}); drives disabled; exit {EXIT_STARTUP}")
                return EXIT_STARTUP
            log(f"arm at the path start; running{f' for {args.duration:g} s' if cycles else ''}: "
                f"SIGINT/SIGTERM stops (hold {cfg.bus.stop_hold_cycles} cycles, then disable)")
            result = executive.run()
            code = _finish(cfg, hal, loop, monitor, result, log, report, trace)
            if recorder is not None:
                recorder.close_run(loop, result)
                recorder = None
                report["log"] = args.log
    finally:
        if recorder is not None:
            recorder.close_run(loop, None)
        for s, h in previous.items():
            signal.signal(s, h)
    if args.json:
        report["exit_status"] = code
        print(jsonout.dumps(report, indent=2))
    return code


def _finish(cfg, hal, loop, monitor, result, log, report, trace) -> int:
    from rtcore.analysis.metrics import summary
    from rtcore.runtime.executive import StopReason

    normal = result.reason in (StopReason.COMPLETED, StopReason.REQUESTED)
    if normal:
        loop.safe_stop("operator stop")  # zero torque, DISABLE_OPERATION: brakes on
    hal.stop()
    rate = cfg.timing.rate_hz
    stats = loop.executive.stats
    if normal:
        code = EXIT_OK
        how = f"stopped {monitor.stop_cause or 'on request'}"
    else:
        code = EXIT_SAFE_STOP
        how = f"SAFE STOP ({result.reason.value}) at cycle {result.last_cycle}: {result.detail}"
    log(f"{how}; {result.cycles} cycles ({result.cycles / rate:.3f} s), held {monitor.held} cycles; "
        f"drives disabled ({hal.describe_final_states()}); deadline misses {stats.deadline_misses}; "
        f"exit {code}")
    report.update({
        "stop_reason": result.reason.value, "stop_detail": result.detail, "cycles": result.cycles,
        "last_cycle": result.last_cycle, "hold_cycles": monitor.held,
        "startup_cycles": hal.startup_cycles, "bus": dict(hal.counters),
        "drives_final": {str(n): (s.name if s is not None else None) for n, s in hal.final_states.items()},
        "timing": stats.as_dict(),
    })
    if trace is not None and trace.count:
        report["metrics"] = summary(trace.view(), loop.layout, cfg.control.tolerance_rad)
    return code
