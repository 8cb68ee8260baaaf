"""``sim-plant``: the simulated PUMA joints 2-3 as CiA 402 drive nodes on a CAN bus.

Runs ``rtcore.sim_plant.drive.DriveSet`` on a python-can bus for one scenario: the arm of the
scenario (its model error, sensors and faults) behind one drive node per joint. The physics
steps one control period per SYNC received, so the plant follows the controller's SYNCs
whatever this process's own timing; it must therefore run at the controller's rate
(``--rate`` or the same config), which it checks and warns about.

The bus is chosen by python-can's conventions (``--interface`` / ``--channel`` /
``--bitrate``, else ``CAN_INTERFACE`` / ``CAN_CHANNEL`` / ``CAN_BITRATE``, else can.conf),
default ``socketcan`` on ``vcan0``. Event lines (NMT and CiA 402 state changes, faults) and a
periodic status line go to stderr.

Exit status: 0 stopped by SIGINT or SIGTERM; 1 the plant failed (diverged); 2 bad arguments
or config; 3 the bus cannot be opened.

As a service (``config/systemd/sim-plant.service``, ``Type=notify``; docs/service.md), over
``$NOTIFY_SOCKET`` when set (``rtcore.runtime.notify``): ``READY=1`` once the bus is open and
the drives have powered on (boot-up sent), so that a controller ordered after it finds them;
``STATUS=`` at the status interval; ``WATCHDOG=1`` from the serve loop, at most every half
``$WATCHDOG_USEC``; ``STOPPING=1`` when a signal ends it. ``--log-format json``: one JSON
object a line on stderr (``rtcore.cli.eventlog``).
"""

from __future__ import annotations

import argparse
import dataclasses
import faulthandler
import gc
import signal
import sys
import time

import can

from rtcore.cli.args import CONTROL_RATE_HZ, OneLineParser, node_ids, number, parse
from rtcore.cli.eventlog import EventLog, add_log_format_argument
from rtcore.runtime.notify import Notifier

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_BUS = 0, 1, 2, 3


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog="sim-plant",
        description="Simulated PUMA 560 joints 2-3 as two CiA 402 cyclic-synchronous-torque drive "
                    "nodes on a CAN bus: at each SYNC the physics moves on by the control periods "
                    "since the last one (--step-on), the drives answer with TPDO1, heartbeat, fault "
                    "with EMCY, and SDO from the object dictionary config/rtcore_drive.eds (canopen's "
                    "LocalNode). Run `rtcore run` on "
                    "the same bus to control it. Exit status: 0 stopped by SIGINT/SIGTERM, "
                    "1 plant failure, 2 usage or config error, 3 bus unavailable.")
    p.add_argument("--config", metavar="FILE", help="rtcore config: rate, encoders, robot, bus node ids "
                   "(default: config/rtcore.yaml)")
    p.add_argument("--scenario", metavar="NAME|FILE", default="nominal",
                   help="the arm and its faults: a shipped scenario name or a YAML file (default: nominal)")
    p.add_argument("--rate", type=CONTROL_RATE_HZ, metavar="HZ",
                   help="control rate the controller sends SYNC at (default: the config's timing.rate_hz)")
    p.add_argument("--interface", help="python-can interface (default: python-can config, else socketcan)")
    p.add_argument("--channel", help="python-can channel (default: python-can config, else vcan0)")
    p.add_argument("--bitrate", type=number(int, min=1), help="bit/s (default: python-can config)")
    p.add_argument("--nodes", type=node_ids, metavar="N2,N3",
                   help="node ids of the joint 2 and joint 3 drives (default: the config's bus.node_ids)")
    p.add_argument("--heartbeat", type=number(float, gt=0.0), metavar="S", help="heartbeat period, s (default 0.1)")
    p.add_argument("--sync-timeout", type=number(float, gt=0.0), metavar="S",
                   help="fault (EMCY 0x8700) when no SYNC comes for this long, s (default 0.05)")
    p.add_argument("--max-missed-syncs", type=number(int, min=0), metavar="N",
                   help="fault when the SYNC counter skips more than N (default 2)")
    p.add_argument("--mode-at-power-on", type=number(int, min=0, max=10), choices=(0, 10), default=10,
                   metavar="{0,10}",
                   help="0x6060 at power-on: 10 cyclic synchronous torque (default), 0 no mode (a master "
                        "must set it over SDO)")
    p.add_argument("--pdo-at-power-on", choices=("rtcore", "cia402"), default="rtcore",
                   help="PDO mapping at power-on: rtcore's frames (default), or CiA 402's factory "
                        "default (TPDO1 statusword, RPDO1 controlword) that a master must remap")
    p.add_argument("--fault-at-power-on", type=number(int, min=1, max=127), action="append", default=[], metavar="NODE",
                   help="power NODE up in FAULT (as after an earlier error); repeatable")
    p.add_argument("--status-interval", type=number(float, min=0.0), default=5.0, metavar="S",
                   help="seconds between status lines on stderr (0: none; default 5)")
    p.add_argument("--step-on", choices=("elapsed", "sync"), default="elapsed",
                   help="elapsed (default): a SYNC moves the arm by the control periods since the last "
                        "one, by the frames' receive times, so the arm runs in real time even when the "
                        "controller misses releases; sync: one period per SYNC (the arm runs at the "
                        "SYNC rate, as in a lockstep simulation)")
    add_log_format_argument(p)
    return p


class SyncRateCheck:
    """Warns once when the SYNC interval disagrees with the plant's period (wrong --rate)."""

    WINDOW = 200

    def __init__(self, period_s: float, log):
        self.period_s = period_s
        self.log = log
        self.t_first: float | None = None
        self.count = 0
        self.warned = False

    def sync(self, now_s: float) -> None:
        if self.warned:
            return
        if self.t_first is None:
            self.t_first, self.count = now_s, 0
            return
        self.count += 1
        if self.count < self.WINDOW:
            return
        mean = (now_s - self.t_first) / self.count
        self.t_first = None
        if abs(mean / self.period_s - 1.0) > 0.25:
            self.warned = True
            self.log(f"warning: SYNC every {1e3 * mean:.2f} ms but the plant steps "
                     f"{1e3 * self.period_s:.2f} ms per SYNC: the simulated arm runs "
                     f"{self.period_s / mean:.2f}x real time (give sim-plant the controller's --rate)",
                     **({"event": "sync_rate", "level": "warning"} if isinstance(self.log, EventLog) else {}))


def main(argv: list[str] | None = None) -> int:
    args = parse(build_parser(), sys.argv[1:] if argv is None else argv)
    if isinstance(args, int):
        return args
    log = EventLog("sim-plant:", fmt=args.log_format)
    log.capture_python_logging()
    notifier = Notifier.from_environ(unset=True)
    try:
        return _main(args, log, notifier)
    finally:
        notifier.close()
        log.release_python_logging()


def _error(log, text: str, event: str) -> None:
    if log.fmt == "json":
        log(text, event=event, level="error")
    else:
        print(f"sim-plant: {text}", file=sys.stderr)


def _main(args, log: EventLog, notifier: Notifier) -> int:
    if not faulthandler.is_enabled():
        faulthandler.enable()   # the watchdog's SIGABRT leaves the Python stack in the journal
    if notifier.enabled or notifier.problem:
        log(f"service manager: {notifier.describe()}", event="notify",
            level="warning" if notifier.problem else "info", enabled=notifier.enabled,
            watchdog_usec=notifier.watchdog_usec, problem=notifier.problem)

    from rtcore.cli.wiring import build_plant, load_scenario, nominal_model
    from rtcore.config import ConfigError, load_config
    from rtcore.drivers.can.bus import BusUnavailableError, open_bus, resolve_bus_config
    from rtcore.sim_plant.drive import DriveSet, DriveSpec

    try:
        cfg = load_config(args.config)
        if args.rate is not None:
            cfg = dataclasses.replace(cfg, timing=dataclasses.replace(cfg.timing, rate_hz=args.rate))
        scenario = load_scenario(args.scenario)
        nodes = args.nodes or cfg.bus.node_ids
        overrides = {k: v for k, v in (("heartbeat_period_s", args.heartbeat),
                                       ("sync_timeout_s", args.sync_timeout),
                                       ("max_missed_syncs", args.max_missed_syncs)) if v is not None}
        spec = dataclasses.replace(DriveSpec(), step_on=args.step_on, mode_at_power_on=args.mode_at_power_on,
                                   pdo_at_power_on=args.pdo_at_power_on, **overrides)
        for n in args.fault_at_power_on:
            if n not in nodes:
                raise ConfigError(None, "--fault-at-power-on", f"node {n} is not one of {nodes}")
        plant = build_plant(cfg, scenario, nominal_model(cfg))
    except ConfigError as exc:
        notifier.status(f"config error: {exc}")
        _error(log, f"config error: {exc}", "usage_error")
        return EXIT_USAGE
    except ValueError as exc:
        notifier.status(f"error: {exc}")
        _error(log, f"error: {exc}", "usage_error")
        return EXIT_USAGE

    b = cfg.bus
    interface = args.interface or b.interface
    channel = args.channel or b.channel
    bitrate = args.bitrate or b.bitrate
    try:
        resolved = resolve_bus_config(interface, channel, bitrate)
        bus = open_bus(interface, channel, bitrate)
    except BusUnavailableError as exc:
        notifier.status(f"bus unavailable: {exc}")
        _error(log, f"error: {exc}", "bus_unavailable")
        return EXIT_BUS

    def send(frame):
        arbitration_id, data = frame
        bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))

    drives = DriveSet(plant, nodes, spec, send=send, log=log.bind("drive"),
                      counts_per_motor_rev=cfg.control.encoder_counts_per_motor_rev)
    for n in args.fault_at_power_on:
        drives.inject_fault(n, why="at power-on")
    period = 1.0 / cfg.timing.rate_hz
    stop: list[str] = []

    def on_signal(signum, frame):
        stop.append(signal.Signals(signum).name)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    log(f"scenario {scenario.name}: arm at ({plant.q[0]:.4f}, {plant.q[1]:.4f}) rad, "
        f"{cfg.timing.rate_hz:g} Hz ({1e3 * period:g} ms per SYNC), {len(scenario.faults)} plant fault(s)",
        event="plant", scenario=scenario.name, arm_rad=list(plant.q), rate_hz=cfg.timing.rate_hz,
        faults=len(scenario.faults))
    log(f"bus {resolved.get('interface')} channel {resolved.get('channel')!r}; drive nodes "
        f"{nodes[0]} (joint 2), {nodes[1]} (joint 3); heartbeat {spec.heartbeat_period_s:g} s, "
        f"SYNC timeout {spec.sync_timeout_s:g} s", event="bus", interface=resolved.get("interface"),
        channel=resolved.get("channel"), nodes=list(nodes))

    code = serve(bus, drives, plant, stop, log, period_s=period, status_every_s=args.status_interval,
                 notifier=notifier)
    how = f"on {stop[0]}" if stop else "after a plant failure"
    c = drives.counters
    notifier.status(f"stopped {how}: plant t {plant.t_s:.3f} s, {c['sync']} SYNC; exit {code}")
    log(f"stopped {how}: plant t {plant.t_s:.3f} s, {c['sync']} SYNC ({c['sync_no_counter']} "
        f"without counter), {drives.steps} steps, {c['emcy_sent']} EMCY sent; {drives.describe()}; "
        f"exit {code}",
        event="stopped" if code == EXIT_OK else "plant_failed", level="info" if code == EXIT_OK else "error",
        plant_t_s=plant.t_s, syncs=c["sync"], syncs_without_counter=c["sync_no_counter"], steps=drives.steps,
        emcy_sent=c["emcy_sent"], exit_status=code)
    return code


def serve(bus: can.BusABC, drives, plant, stop: list, log, *, period_s: float,
          status_every_s: float = 5.0, notifier: Notifier | None = None) -> int:
    """Power the drives on and serve the bus until ``stop`` is non-empty; closes the bus.

    ``notifier`` (sd_notify): READY=1 once the drives have powered on, STATUS= with each
    status line, WATCHDOG=1 from the loop at most every ``notifier.watchdog_interval_ns``,
    STOPPING=1 when ``stop`` ends it. Returns EXIT_OK, or EXIT_FAILED if the plant diverged.
    """
    from rtcore.drivers.can.protocol import SYNC_ID

    notifier = notifier if notifier is not None else Notifier(None)
    watchdog_s = notifier.watchdog_interval_ns / 1e9 if notifier.watchdog_usec else float("inf")
    # Only when the arm moves one period per SYNC does a SYNC rate unlike the plant's period
    # make it run faster or slower than real time.
    rate_check = SyncRateCheck(period_s, log) if drives.spec.step_on == "sync" else None
    gc.collect()
    gc.freeze()  # the start-up heap: later collections do not walk it (shorter pauses per SYNC)
    now = time.monotonic()
    drives.start(now)
    notifier.ready(f"serving: drives powered on, plant t {plant.t_s:.3f} s")
    next_status = now + status_every_s if status_every_s > 0 else float("inf")
    next_watchdog = now + watchdog_s
    rx_error_logged = 0.0
    code = EXIT_OK
    try:
        while not stop:
            now = time.monotonic()
            if now >= next_watchdog:
                next_watchdog = now + watchdog_s
                notifier.watchdog()
            timeout = min(drives.next_timer_s(), next_status, next_watchdog) - now
            try:
                msg = bus.recv(min(max(timeout, 0.0), 0.2))
            except can.CanError as exc:
                drives.counters["rx_errors"] = drives.counters.get("rx_errors", 0) + 1
                if now - rx_error_logged > 1.0:
                    rx_error_logged = now
                    log(f"receive failed: {exc}")
                time.sleep(0.01)
                msg = None
            now = time.monotonic()
            if msg is not None:
                if rate_check is not None and msg.arbitration_id == SYNC_ID and not msg.is_extended_id:
                    rate_check.sync(now)
                drives.handle_message(msg, now)
            drives.tick(now)
            if now >= next_status:
                next_status += status_every_s
                c = drives.counters
                notifier.status(f"plant t {plant.t_s:.3f} s, {c['sync']} SYNC; {drives.describe()}")
                text = (f"plant t {plant.t_s:.3f} s, {c['sync']} SYNC ({c['sync_no_counter']} without "
                        f"counter), {drives.steps} steps; "
                        f"{drives.describe()}; rx {c['rx']} (unknown {c['unknown']}, bad length "
                        f"{c['bad_length']}, malformed {c['malformed']}, error frames {c['bus_errors']}), "
                        f"tx {c['tx']} (errors {c['tx_errors']})")
                if isinstance(log, EventLog):
                    log(text, event="status", plant_t_s=plant.t_s, steps=drives.steps, drives=drives.describe(),
                        counters=dict(c))
                else:
                    log(text)
    except FloatingPointError as exc:
        notifier.stopping(f"plant failed: {exc}")
        log(f"plant failed: {exc}", **({"event": "plant_failed", "level": "error"} if isinstance(log, EventLog)
                                        else {}))
        code = EXIT_FAILED
    finally:
        if stop:
            notifier.stopping(f"stopping on {stop[0]}")
        bus.shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
