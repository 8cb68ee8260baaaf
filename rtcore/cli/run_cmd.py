"""``rtcore run``: the controller as a daemon on a CAN bus.

The whole controller (``rtcore.cli.wiring.build_controller``: the loop, the NN estimator,
the fuzzy supervisor and its replanning in a forked worker) on the ``WallClock`` with the
``can`` HAL backend (drivers/can/backend.py), talking CiA 402 cyclic synchronous torque to
the joint drives: real ones, ``sim-plant`` on the same bus, or (``--sim-plant``) the
scenario's simulated drives in this process on a python-can ``virtual`` channel, pumped by
the controller after each SYNC. Like ``rtcore sim`` this is wiring; the controller itself
knows no bus. One module because the daemon's life below is one sequence: its phases share
the run's state, its log and its exit codes, and read best in order.

Life of a run:

1. Start-up: open the bus (python-can's conventions; default socketcan on vcan0), wait for
   every drive's heartbeat, configure each by SDO (``bus.drives``, drivers/can/sdo.py), NMT
   START, the CiA 402 enable sequence (fault reset included), then check that the arm is at
   the path's start (within the tracking tolerance). Any failure: exit 3 naming it (a drive
   not as configured: node, object, value), the drives left disabled and pre-operational.
2. Running: one cycle per period, a status line every ``--status-interval`` seconds.
3. End:
   * SIGINT / SIGTERM (or ``--duration`` elapsed): a controlled stop (IEC 60204-1 stop
     category 1), a mode of the loop (``ControlLoop.request_hold``): from the next cycle the
     reference brings the arm from its estimated state to rest (``control.stop_decel_rad_s2``)
     and the computed-torque law, gravity included, holds it there for
     ``bus.stop_hold_cycles`` cycles (``--hold-cycles``); then zero torque and
     DISABLE_OPERATION (the drives apply their brakes), SHUTDOWN, NMT pre-operational. A second
     signal cuts the hold short. Exit 0.
   * A fault (drive EMCY or FAULT statusword, TPDOs missing beyond ``bus.stale_tpdo_cycles``,
     lost heartbeat, malformed frame sequence, too many deadline misses, a task error): the
     executive's safe stop (stop category 0: zero torque and DISABLE_OPERATION in the same
     cycle, the arm held by the brakes), then SHUTDOWN, NMT pre-operational. Exit 1, the
     reason logged.

   * A fault the supervisor could not accommodate (docs/supervisor.md, the fallback): the same
     controlled stop, asked for by the supervisor, with its reason. Exit 1.

Exit status: 0 stopped on request, 1 safe stop after a fault or the supervisor's controlled
stop, 2 usage or config error, 3 start-up failed (bus unavailable, drives silent, not as
configured or not enabled, arm away).

As a service (``config/systemd/rtcore.service``, ``Type=notify``; docs/service.md) it speaks
sd_notify over ``$NOTIFY_SOCKET`` (``rtcore.runtime.notify``; nothing when unset): ``STATUS=``
through start-up, ``READY=1`` in the slack after the first cycle (the drives are enabled by
then), ``STATUS=`` a one-line summary every ``--status-interval``, ``WATCHDOG=1`` from the
executive's watchdog hook (in the slack after a completed cycle, at most every half
``$WATCHDOG_USEC``: a hung loop stops feeding it), ``STOPPING=1`` when the controlled stop
begins (or, after a fault, when the executive's safe stop has run). ``faulthandler`` is on, so
the watchdog's SIGABRT leaves every thread's Python stack in the journal.

Test hook, for the tests only: ``RTCORE_TEST_STALL_AT_CYCLE=N`` in the environment, honoured
with ``--sim-plant`` alone (never against real drives), hangs the loop in the record task of
the N-th cycle (a sleep that signals do not end), as a stuck controller would; the daemon says
so in a warning at start.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import faulthandler
import os
import signal
import sys
import time

from rtcore import jsonout
from rtcore.cli.args import CONTROL_RATE_HZ, SECONDS, live_address, number
from rtcore.cli.eventlog import EventLog, add_log_format_argument
from rtcore.config import ConfigError, load_config
from rtcore.runtime.notify import Notifier

EXIT_OK, EXIT_SAFE_STOP, EXIT_USAGE, EXIT_STARTUP = 0, 1, 2, 3
TEST_STALL_ENV = "RTCORE_TEST_STALL_AT_CYCLE"

_EPILOG = """\
what the operator sees (stderr):
  start-up lines (bus, drives' heartbeats, CiA 402 states, "drives enabled"), then a status
  line every --status-interval s (cycle, max |e| since the last line, deadline misses, bus
  counters), and one line saying how it ended, with the exit status.

exit status:
  0  stopped on SIGINT/SIGTERM or after --duration: hold, then drives disabled
  1  safe stop after a fault (the reason is logged): drives disabled
  2  usage or config error
  3  start-up failed: bus unavailable, no heartbeat, a drive not as bus.drives configures it
     (node, object, value named), enable timeout, arm not at the path start

as a systemd service (config/systemd/rtcore.service, docs/service.md): with $NOTIFY_SOCKET set
it sends READY=1 after the first cycle, STATUS= every --status-interval, WATCHDOG=1 while
cycles complete (at most every half $WATCHDOG_USEC) and STOPPING=1 when it begins to stop.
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
    p.add_argument("--rate", type=CONTROL_RATE_HZ, metavar="HZ", help="control rate (default: timing.rate_hz)")
    p.add_argument("--duration", type=SECONDS, metavar="S",
                   help="stop (as on SIGINT) after S seconds (default: run until a signal)")
    p.add_argument("--interface", help="python-can interface (default: bus.interface, python-can config)")
    p.add_argument("--channel", help="python-can channel (default: bus.channel, python-can config)")
    p.add_argument("--bitrate", type=number(int, min=1), help="bit/s (default: bus.bitrate, python-can config)")
    p.add_argument("--hold-cycles", type=number(int, min=0), metavar="N",
                   help="cycles of position hold before disabling on a stop (default: bus.stop_hold_cycles)")
    p.add_argument("--status-interval", type=number(float, min=0.0), default=1.0, metavar="S",
                   help="seconds between status lines (0: none; default 1)")
    p.add_argument("--log", metavar="FILE.mcap",
                   help="record every cycle and every CAN frame to this MCAP log (writer in its own process)")
    p.add_argument("--live", type=live_address, metavar="[HOST:]PORT", help="serve the log's channels to the "
                   "Foxglove app (Foxglove WebSocket; loopback unless HOST; 0: a free port; docs/logging.md)")
    p.add_argument("--sim-plant", action="store_true",
                   help="run the scenario's simulated drives (its faults included) in this process on a "
                        "private python-can virtual channel, pumped after each SYNC: the daemon without "
                        "SocketCAN (python-can's virtual interface joins buses within one process only, "
                        "so a sim-plant in another process cannot be reached that way)")
    p.add_argument("--json", action="store_true",
                   help="print a JSON summary on stdout at the end: with --duration, the fields of "
                        "`rtcore sim --json` (detection, supervisor, errors by phase, timing) and the bus's")
    add_log_format_argument(p)
    p.set_defaults(func=run)


Log = EventLog      # ``rtcore run: [   1.234] text`` on stderr, or JSON lines (rtcore.cli.eventlog)


class _Interrupted(Exception):
    pass


@dataclasses.dataclass
class StopControl:
    """What the signal handler asks for; acted on by ``RunMonitor`` at a cycle boundary."""

    signals: list = dataclasses.field(default_factory=list)
    in_startup: bool = True
    executive: object = None


class RunMonitor:
    """The daemon's record sink: status lines, the stop requests, the trace.

    ``put(row)`` runs in the record task at the end of each cycle (a few comparisons; a
    formatted line every ``status_cycles``). A signal or the end of ``--duration`` asks the
    loop for its controlled stop (``ControlLoop.request_hold``), which the loop enters at the
    next cycle; a second signal cuts the hold short. ``loop`` is set once it is built.
    """

    def __init__(self, layout, hal, stop: StopControl, log, *, status_cycles: int, hold_cycles: int,
                 stop_after_cycles: int | None = None, trace=None, service: Service | None = None):
        self.loop = None
        self.hal, self.stop, self.log = hal, stop, log
        self.service = service if service is not None else Service(Notifier(None), log)
        idx = layout.index
        self._i = (idx["q2_ref_rad"], idx["q3_ref_rad"], idx["q2_meas_rad"], idx["q3_meas_rad"])
        self.status_cycles = status_cycles
        self.hold_cycles = hold_cycles
        self.stop_after_cycles = stop_after_cycles
        self.trace = trace
        self.max_e = [0.0, 0.0]
        self.cycles = 0
        self.stop_cause = ""

    @property
    def held(self) -> int:
        """Cycles of the controlled stop so far (deceleration and hold)."""
        loop = self.loop
        return 0 if loop is None or loop.hold_from_k is None else loop.executive.cycle - loop.hold_from_k + 1

    def put(self, row) -> None:
        i2, i3, m2, m3 = self._i
        self.max_e[0] = max(self.max_e[0], abs(row[i2] - row[m2]))  # during the stop: from
        self.max_e[1] = max(self.max_e[1], abs(row[i3] - row[m3]))  # the stop's reference
        loop = self.loop
        if not loop.holding and self.trace is not None:
            self.trace.put(row)
        self.cycles += 1
        if self.status_cycles and self.cycles % self.status_cycles == 0:
            self._status()
        if not self.stop_cause:
            if self.stop.signals:
                self.begin_hold(f"on {self.stop.signals[0]}")
            elif self.cycles == self.stop_after_cycles:
                self.begin_hold("after --duration")
        elif len(self.stop.signals) > 1:
            loop.executive.request_stop(f"stop cut short on {self.stop.signals[1]} ({self.stop_cause})")

    def event(self, kind: str, **f) -> None:
        """What the loop tells the operator between status lines: the alarm, the supervisor."""
        if kind == "alarm":
            self.log(f"FAULT DETECTED at {f['t_s']:.3f} s: the detection statistic "
                     f"({', '.join(f'{1e3 * x:.2f}' for x in f['residual_rad_s'])}) mrad/s crossed delta "
                     f"({', '.join(f'{1e3 * x:.2f}' for x in f['threshold_rad_s'])}) mrad/s")
        elif kind == "supervisor":
            hyp = f" ({f['hypothesis']})" if f.get("hypothesis") else ""
            self.log(f"supervisor at {f['t_s']:.3f} s: {f['decision'].lower()}{hyp}: {f['reason']}")

    def begin_hold(self, cause: str) -> None:
        loop = self.loop
        self.stop_cause = cause
        loop.request_hold(cause, self.hold_cycles)
        self.service.stopping(f"stopping {cause}: to rest, hold {self.hold_cycles} cycles, then "
                              f"disabling the drives (cycle {loop.executive.cycle})")
        self.log(f"stopping {cause}: to rest from ({loop.q[0]:.4f}, {loop.q[1]:.4f}) rad, hold "
                 f"{self.hold_cycles} cycles, then disabling the drives", event="stopping", level="notice",
                 cause=cause, cycle=loop.executive.cycle, from_rad=list(loop.q), hold_cycles=self.hold_cycles)

    def _status(self) -> None:
        loop = self.loop
        ex, c = loop.executive, self.hal.counters
        s = ex.stats
        over = sum(t.overruns for t in s.tasks.values())
        det, mode = loop.detection.name.lower(), loop.mode.name.lower()
        e2, e3 = 1e3 * self.max_e[0], 1e3 * self.max_e[1]
        stopping = " (stopping)" if loop.holding else ""
        if self.service.enabled:
            self.service.status(f"cycle {ex.cycle}{stopping}: max |e| ({e2:.3f}, {e3:.3f}) mrad, deadline "
                                f"misses {s.deadline_misses}, estimator {det}, mode {mode}")
        self.log(
            f"cycle {ex.cycle}: max |e| ({e2:.3f}, {e3:.3f}) mrad{stopping}, estimator {det}, mode {mode}, "
            f"deadline misses {s.deadline_misses}, overruns {over}; bus rx {c['rx']} tx {c['tx']}, "
            f"missed TPDO {c['missed_tpdo']}, late {c['late_tpdo']}, unknown {c['unknown']}, bad length "
            f"{c['bad_length']}, error frames {c['bus_errors']}, send errors {c['tx_errors']}",
            event="status", cycle=ex.cycle, max_error_mrad=[e2, e3], stopping=loop.holding, detection=det,
            mode=mode, deadline_misses=s.deadline_misses, overruns=over, bus=dict(c))
        self.max_e = [0.0, 0.0]


class Service:
    """What the daemon tells a service manager (sd_notify, ``rtcore.runtime.notify``).

    ``alive`` is the executive's watchdog hook: the executive calls it in the slack after the
    first completed cycle (READY=1: the drives were enabled before it, and the loop has run a
    cycle) and then at most every ``watchdog_interval_ns`` after a completed cycle (WATCHDOG=1).
    A loop that hangs, or stalls between cycles, calls it no more. With no manager (the
    notifier disabled) every method returns at once."""

    def __init__(self, notifier: Notifier, log):
        self.notifier, self.log = notifier, log
        self.ready_sent = False
        self.stopping_sent = False

    @property
    def enabled(self) -> bool:
        return self.notifier.enabled

    def status(self, text: str) -> None:
        self.notifier.status(text)

    def alive(self) -> None:
        n = self.notifier
        if self.ready_sent:
            n.watchdog()
            return
        self.ready_sent = True
        n.ready("running: first cycle done, drives enabled")
        self.log("ready: READY=1 sent after the first cycle", event="ready")

    def stopping(self, text: str) -> None:
        if self.stopping_sent:
            self.notifier.status(text)
        else:
            self.stopping_sent = True
            self.notifier.stopping(text)

    def install(self, executive) -> None:
        """Feed the manager from ``executive``'s watchdog hook (nothing without a manager)."""
        if not self.enabled:
            return
        executive.watchdog = self.alive
        # Without a watchdog only READY=1 is sent (on the first call): the next is never due.
        executive.watchdog_interval_ns = self.notifier.watchdog_interval_ns or 1 << 62


class _StallingMonitor(RunMonitor):
    """Test hook (``RTCORE_TEST_STALL_AT_CYCLE``, ``--sim-plant`` only): the loop hangs in the
    record task of the ``stall_at``-th cycle run, in a sleep that signals do not end, as a
    stuck controller's would. It says so first, on stderr and as ``X_RTCORE_TEST_STALL=1`` on
    the notify socket (a variable of its own, which systemd ignores)."""

    stall_at = 0

    def put(self, row) -> None:
        super().put(row)
        if self.cycles == self.stall_at:
            self.service.notifier.notify(f"X_RTCORE_TEST_STALL={self.cycles}")
            self.log(f"test hook {TEST_STALL_ENV}: the loop hangs now, in cycle {self.loop.executive.cycle}",
                     event="test_stall", level="warning", cycle=self.loop.executive.cycle)
            while True:
                time.sleep(3600)


class TimedDrives:
    """In-process drives (``--sim-plant``) with the time their ``pump()`` takes in each period
    recorded: the simulated drives run on the control thread, and this is their share."""

    def __init__(self, drives):
        from rtcore.runtime.timing import Histogram

        self._drives = drives
        self.pump_us = Histogram()

    def pump(self, periods: int = 1) -> None:
        t0 = time.perf_counter_ns()
        self._drives.pump(periods)
        self.pump_us.add((time.perf_counter_ns() - t0) / 1000.0)

    def __getattr__(self, name):
        return getattr(self._drives, name)


def _realtime_session(cfg, log):
    try:
        from rtcore.runtime.realtime import RealtimeSession
    except ImportError:
        log("real-time set-up unavailable (rtcore.runtime.realtime missing): plain scheduling",
            event="realtime", level="warning")
        return contextlib.nullcontext(None)
    return RealtimeSession(cfg.timing.realtime)


def process_age_s() -> float | None:
    """Seconds since this process started (Linux: /proc/self/stat's start time against
    CLOCK_BOOTTIME, to the kernel's clock tick), None where that cannot be read: the start-up
    time ``rtcore run`` reports when its first cycle is released, interpreter and imports included."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = int(f.read().rsplit(")", 1)[1].split()[19])
        return time.clock_gettime(time.CLOCK_BOOTTIME) - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def run(args) -> int:
    log = Log(fmt=getattr(args, "log_format", "text"))
    log.capture_python_logging()
    notifier = Notifier.from_environ(unset=True)
    try:
        return _run(args, log, Service(notifier, log))
    except ConfigError as exc:
        if log.fmt != "json":
            raise                   # rtcore's main prints it: one line naming file and key, exit 2
        log(f"config error: {exc}", event="usage_error", level="error")
        return EXIT_USAGE
    finally:
        notifier.close()
        log.release_python_logging()


def _usage(log, service, text: str) -> int:
    service.status(f"usage error: {text}")
    if log.fmt == "json":
        log(text, event="usage_error", level="error")
    else:
        print(f"rtcore run: {text}", file=sys.stderr)
    return EXIT_USAGE


def _run(args, log, service: Service) -> int:
    from rtcore.cli.report import sim_report, trace_note, watch_run
    from rtcore.cli.wiring import (
        SimRun,
        build_controller,
        build_plant,
        load_scenario,
        nominal_model,
        planned_trajectory,
        rad_per_count,
        run_end_s,
    )
    from rtcore.control.loop import ControlLoop
    from rtcore.drivers.base import HalError, create_backend
    from rtcore.drivers.can.bus import BusUnavailableError
    from rtcore.planning.trajectory import Trajectory
    from rtcore.records import BoundedTrace, RecordLayout
    from rtcore.runtime.clock import WallClock

    if not faulthandler.is_enabled():
        # A hang ended by the service manager's watchdog (SIGABRT) leaves every thread's stack.
        faulthandler.enable()
    notifier = service.notifier
    if notifier.enabled or notifier.problem:
        log(f"service manager: {notifier.describe()}", event="notify",
            level="warning" if notifier.problem else "info", enabled=notifier.enabled,
            watchdog_usec=notifier.watchdog_usec, problem=notifier.problem)
    service.status("start-up: loading the config and the path")
    cfg = load_config(args.config)
    if args.rate is not None:
        if not 1.0 <= args.rate <= 20000.0:
            return _usage(log, service, f"--rate {args.rate:g} outside 1..20000 Hz")
        cfg = dataclasses.replace(cfg, timing=dataclasses.replace(cfg.timing, rate_hz=args.rate))
    bus_over = {k: v for k, v in (("interface", args.interface), ("channel", args.channel),
                                  ("bitrate", args.bitrate), ("stop_hold_cycles", args.hold_cycles))
                if v is not None}
    if bus_over:
        cfg = dataclasses.replace(cfg, bus=dataclasses.replace(cfg.bus, **bus_over))
    if args.sim_plant and (args.interface or args.channel or args.bitrate):
        return _usage(log, service, "--sim-plant runs its drives on a private virtual channel; it takes no "
                                    "--interface, --channel or --bitrate")
    stall_at = _test_stall_cycle(args, log)
    if stall_at is None:
        return _usage(log, service, f"{TEST_STALL_ENV} must be a cycle count >= 1")
    scenario = load_scenario(args.scenario)
    if args.sim_plant and args.duration:
        run_end_s(scenario, args.duration)      # without --duration the run ends on a signal
    rate = cfg.timing.rate_hz
    kp = kv = None
    if args.trajectory:
        traj = Trajectory.load(args.trajectory)
        kp, kv = traj.metadata.get("kp"), traj.metadata.get("kv")
        if abs(traj.rate_hz - rate) > 1e-9:
            return _usage(log, service, f"{args.trajectory} is sampled at {traj.rate_hz:g} Hz, the loop runs at "
                                        f"{rate:g} Hz (use --rate {traj.rate_hz:g})")
    else:
        traj, kp, kv = planned_trajectory(cfg, scenario)
    model = nominal_model(cfg)
    log(f"config {cfg.source}; path of scenario {scenario.name} ({scenario.reference}), {rate:g} Hz",
        event="config", config=str(cfg.source), scenario=scenario.name, reference=scenario.reference,
        rate_hz=rate)
    clock = WallClock.from_timing(cfg.timing)
    drives = None
    bus_log = log.bind("can")
    try:
        if args.sim_plant:
            from rtcore.sim_plant.drive import in_process_can_backend

            plant = build_plant(cfg, scenario, model, q0=(traj.q[0, 0], traj.q[0, 1]))
            hal = in_process_can_backend(cfg=cfg, plant=plant, rad_per_count=rad_per_count(cfg, model), log=bus_log,
                                         clock=clock)
            hal.drives = drives = TimedDrives(hal.drives)
            faults = ", ".join(f"{f.kind.value} at {f.time_s:g} s" for f in scenario.faults) or "none"
            log(f"simulated drives of scenario {scenario.name} in this process (faults: {faults}); "
                f"python-can's virtual interface joins buses within one process only", event="sim_plant",
                scenario=scenario.name, faults=faults)
        else:
            hal = create_backend("can", cfg=cfg, rad_per_count=rad_per_count(cfg, model), log=bus_log, clock=clock)
    except BusUnavailableError as exc:
        service.status(f"start-up failed: {exc}")
        log(f"error: {exc}; exit {EXIT_STARTUP}", event="startup_failed", level="error", exit_status=EXIT_STARTUP)
        return EXIT_STARTUP
    log(f"bus {hal.description}; drive nodes {cfg.bus.node_ids[0]} (joint 2), "
        f"{cfg.bus.node_ids[1]} (joint 3)", event="bus", bus=hal.description, nodes=list(cfg.bus.node_ids))

    # Everything slow is built before start-up: once the drives are enabled they expect
    # SYNC every period (their watchdog is tens of ms; building the loop takes longer).
    stop = StopControl()
    cycles = round(args.duration * rate) if args.duration else None
    layout = RecordLayout(ControlLoop.TASK_ORDER)
    trace = BoundedTrace(layout, cycles) if cycles else None     # constant memory for any --duration
    status_cycles = max(round(args.status_interval * rate), 1) if args.status_interval > 0 else 0
    monitor_cls = RunMonitor
    if stall_at:
        monitor_cls = type("StallingMonitor", (_StallingMonitor,), {"stall_at": stall_at})
    monitor = monitor_cls(layout, hal, stop, log, status_cycles=status_cycles, hold_cycles=cfg.bus.stop_hold_cycles,
                          stop_after_cycles=cycles, trace=trace, service=service)
    from rtcore.log.recorder import RecorderError

    try:
        ctl = build_controller(cfg, scenario, hal, clock, trajectory=traj,
                               model=model, kp=kp, kv=kv, sink=monitor, log_path=args.log, backend="can",
                               on_warning=log.bind("overrun", "warning"), live=args.live, trace=trace)
    except RecorderError as exc:
        service.status(f"start-up failed: {exc}")
        log(f"error: {exc}; exit {EXIT_USAGE}", event="startup_failed", level="error", exit_status=EXIT_USAGE)
        return EXIT_USAGE
    loop, executive = ctl.loop, ctl.executive
    kernels = ctl.kernels
    log(f"kernels: {kernels.loaded_from_cache} loaded from numba's cache, {kernels.compiled} compiled "
        f"({kernels.as_dict()['cache']} cache), {kernels.seconds:.2f} s", event="kernels", **kernels.as_dict())
    if args.live is not None:
        log(f"live view on ws://{args.live[0]}:{ctl.recorder.live_port}", event="live", port=ctl.recorder.live_port)
    monitor.loop = loop
    watch_run(trace, cfg, scenario, loop)
    stop.executive = executive
    service.install(executive)
    if service.enabled:
        def safe_stop_then_tell(detail: str, _safe_stop=executive.on_safe_stop) -> None:
            _safe_stop(detail)                # zero torque, drives disabled: first
            service.stopping(f"SAFE STOP: {detail}")
        executive.on_safe_stop = safe_stop_then_tell
    sup = loop.supervisor
    log(f"controller: estimator {'on' if loop.fault_estimator else 'off'}, supervisor "
        f"{f'on (priority {sup.priority.value})' if sup else 'off'}, replanning "
        f"{type(ctl.replanner).__name__ if ctl.replanner else 'off'}"
        + (f"; recording to {args.log}" if args.log else ""), event="controller",
        estimator=loop.fault_estimator is not None, supervisor=sup.priority.value if sup else None,
        replanning=type(ctl.replanner).__name__ if ctl.replanner else None, log=args.log)

    def on_signal(signum, frame):
        name = signal.Signals(signum).name
        if stop.in_startup:
            raise _Interrupted(name)
        stop.signals.append(name)

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    ctl.start()       # the replanner's worker, forked before the real-time set-up (Controller.start)
    session = _realtime_session(cfg, log)
    report: dict = {"scenario": scenario.name, "rate_hz": rate}
    result = None
    t_run = time.perf_counter()
    try:
        with session:
            for item in getattr(session, "items", None) or ():
                log(f"real-time: {item.name} {item.grant.value}" + (f" ({item.detail})" if item.detail else ""),
                    event="realtime", level="info" if item.grant.value != "refused" else "warning",
                    **item.as_dict())
            service.status(f"start-up: enabling the drives on {hal.description}")
            try:
                hal.start()
            except HalError as exc:
                service.status(f"start-up failed: {exc}")
                log(f"start-up failed: {exc}; drives left disabled; exit {EXIT_STARTUP}", event="startup_failed",
                    level="error", exit_status=EXIT_STARTUP)
                return EXIT_STARTUP
            except _Interrupted as exc:
                service.stopping(f"interrupted by {exc} during start-up")
                log(f"interrupted by {exc} during start-up; drives left disabled; exit {EXIT_OK}",
                    event="startup_interrupted", level="notice", signal=str(exc), exit_status=EXIT_OK)
                return EXIT_OK
            stop.in_startup = False  # from here a signal asks for the controlled stop
            q_start, q_ref, tol = hal.position_rad, traj.row(0)[:2], cfg.control.tolerance_rad
            if any(abs(a - b) > t for a, b, t in zip(q_start, q_ref, tol)):
                hal.stop()
                text = (f"the arm is at ({q_start[0]:.4f}, {q_start[1]:.4f}) rad, the path starts at "
                        f"({q_ref[0]:.4f}, {q_ref[1]:.4f}) rad (tolerance {tol[0]:g}, {tol[1]:g})")
                service.status(f"start-up failed: {text}")
                log(f"start-up failed: {text}; drives disabled; exit {EXIT_STARTUP}", event="startup_failed",
                    level="error", exit_status=EXIT_STARTUP, arm_rad=list(q_start), path_start_rad=list(q_ref))
                return EXIT_STARTUP
            if stall_at:
                log(f"test hook {TEST_STALL_ENV}={stall_at}: the loop will hang in cycle {stall_at} run "
                    f"(tests only)", event="test_stall", level="warning", stall_at=stall_at)
            service.status("start-up: drives enabled, arm at the path start; first cycle")
            log(f"arm at the path start; running{f' for {args.duration:g} s' if cycles else ''}: "
                f"SIGINT/SIGTERM stops (to rest, hold {cfg.bus.stop_hold_cycles} cycles, then disable)",
                event="running", duration_s=args.duration, hold_cycles=cfg.bus.stop_hold_cycles)
            t_run = time.perf_counter()
            report["startup_s"] = process_age_s()
            report["kernels"] = kernels.as_dict()
            result = ctl.run(start_hal=False)
            code = _finish(cfg, hal, loop, monitor, result, log, report, trace)
    finally:
        if result is None:
            ctl.close()          # it never ran: the worker and the log still need closing
        for s, h in previous.items():
            signal.signal(s, h)
    if args.log:
        report["log"] = args.log
    if trace is not None and trace.count:
        sim_run = SimRun(cfg, scenario, loop, trace, result, time.perf_counter() - t_run)
        sim = sim_report(sim_run)
        report = {**sim, **report}
        if note := trace_note(sim_run):
            log(note, event="trace", **trace.describe())
    if drives is not None:
        h = drives.pump_us
        period_us = 1e6 / rate
        report["sim_plant_us"] = {"median": h.percentile(50), "p99": h.percentile(99), "max": h.hi,
                                  "share_of_period_median": h.percentile(50) / period_us}
    if service.enabled:
        report["notify"] = {"sent": service.notifier.sent, "dropped": service.notifier.dropped,
                            "watchdog_usec": service.notifier.watchdog_usec}
    if args.json:
        report["exit_status"] = code
        print(jsonout.dumps(report, indent=2))
    return code


def _test_stall_cycle(args, log) -> int | None:
    """The test hook's cycle (0: none; None: a bad value). Without --sim-plant it is ignored."""
    text = os.environ.get(TEST_STALL_ENV, "")
    if not text:
        return 0
    if not args.sim_plant:
        log(f"{TEST_STALL_ENV} ignored: the test hook works with --sim-plant only", event="test_stall",
            level="warning")
        return 0
    try:
        n = int(text)
    except ValueError:
        return None
    return n if n >= 1 else None


def _finish(cfg, hal, loop, monitor, result, log, report, trace) -> int:
    from rtcore.runtime.executive import StopReason

    normal = result.reason in (StopReason.COMPLETED, StopReason.REQUESTED)
    service = monitor.service
    if normal:
        loop.safe_stop("operator stop")  # zero torque, DISABLE_OPERATION: brakes on
    service.stopping(f"disabling the drives after {result.reason.value}")
    hal.stop()
    rate = cfg.timing.rate_hz
    stats = loop.executive.stats
    if normal and loop.supervisor_stop is not None:
        # The supervisor's last resort: a fault nothing accommodated, the arm brought to rest.
        code = EXIT_SAFE_STOP
        how = f"stopped by the supervisor: {loop.supervisor_stop}"
        event, level = "supervisor_stop", "error"
    elif normal:
        code = EXIT_OK
        how = f"stopped {monitor.stop_cause or 'on request'}"
        event, level = "stopped", "info"
    else:
        code = EXIT_SAFE_STOP
        how = f"SAFE STOP ({result.reason.value}) at cycle {result.last_cycle}: {result.detail}"
        event, level = "safe_stop", "error"
    service.status(f"{how}; drives disabled; exit {code}")
    log(f"{how}; {result.cycles} cycles ({result.cycles / rate:.3f} s), held {monitor.held} cycles; "
        f"drives disabled ({hal.describe_final_states()}); deadline misses {stats.deadline_misses}; "
        f"exit {code}", event=event, level=level, stop_reason=result.reason.value, detail=result.detail,
        cycles=result.cycles, last_cycle=result.last_cycle, hold_cycles=monitor.held,
        deadline_misses=stats.deadline_misses, exit_status=code)
    report.update({
        "stop_reason": result.reason.value, "stop_detail": result.detail, "cycles": result.cycles,
        "last_cycle": result.last_cycle, "hold_cycles": monitor.held,
        # Of those, the cycles that brought the arm to rest (ControlLoop.request_hold).
        "stop_cycles": loop.trajectory.samples - 1 if loop.holding else 0,
        "startup_cycles": hal.startup_cycles, "bus": dict(hal.counters),
        "drives_final": {str(n): (s.name if s is not None else None) for n, s in hal.final_states.items()},
        "executive": stats.as_dict(),
    })
    return code
