"""Runs INSIDE the VM (tools/vm/run_in_vm.py), started by test_can_daemons_vm.py.

``sim-plant`` and ``rtcore run`` as separate processes on socketcan/vcan0, python-can's
``can.logger`` capturing the traffic, one case at a time, each with a fresh arm:

nominal     the console scripts themselves (exec); error frames, unknown ids and wrong
            lengths sent meanwhile (to be counted and ignored); SIGINT ends the run.
paper_fault the paper's fault (+10 % link-3 mass at 4 s) with the NN estimator and the fuzzy
            supervisor on, at 25 Hz on the paper's path at a 2 s period, delta calibrated
            in the guest first (PAPER_FAULT_25HZ says how the path and config are scaled).
burst       10 000 seeded random frames sent as fast as vcan takes them, mid-run.
sync_loss   rtcore run stopped (SIGSTOP) for 1.5 s: the drives lose SYNC, then SIGCONT.
drive_loss  sim-plant killed (SIGKILL) mid-run, at 10 Hz with the shipped silent-drive rule
            (``bus.silent_tpdo_cycles`` = 2: the third cycle without a TPDO stops the run).
link_down   vcan0 set down mid-run for twice the stale-TPDO tolerance (every send fails),
            then up again.
canopen_sync  sim-plant alone, driven by canopen's own NMT master and SyncProducer (SYNC
            without counter, 0 data bytes, at 25 Hz); then one 2-byte SYNC, which must still
            be answered with EMCY 0x8240.
canopen_master  sim-plant alone, driven by tests/vm/guest_canopen_master.py in its own process
            (canopen only, a RemoteNode / BaseNode402 per drive with config/rtcore_drive.eds):
            SDO reads, 0x6060 = 10, OPERATION ENABLED, its own RPDO torques at 25 Hz.
canopen_run  then rtcore run on fresh drives: configured by SDO, the nominal path for 6 s.

Python under TCG imports numpy/scipy in about a minute, so only the ``nominal`` case pays
that for every process; the fault cases run the same ``main`` functions in processes forked
from this (already importing) one: separate processes, their own PIDs, sockets and signals.

Artefacts go to ``$RTCORE_VM_RESULTS/<case>/`` (capture.log, rtcore.json, rtcore.err,
plant.err, logger.err, injected.json, config.yaml); the last line printed is
``CAN-DAEMONS-RESULT <json>`` (exit codes, timings, errors). It never raises.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
import traceback
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
RESULTS = Path(os.environ.get("RTCORE_VM_RESULTS", "/tmp/rtcore-vm"))
CHANNEL = "vcan0"
# TCG runs Python 20-50x slower than the host (a SYNC -> TPDO round trip 5-20 ms, p99 over
# 100 ms on a busy host): 25 Hz, with gains a 25 Hz loop holds (kv * period < 0.6; the shipped
# ones are for 1 kHz), and without the fault estimator and supervisor (not under test here;
# ~4 ms a cycle under TCG). In-process, this config tracks the nominal path to 17 / 7 mrad.
RATE_HZ = 25
GAINS = {"kp": [20.0, 50.0], "kv": [8.9, 14.1]}
BURST_SEED = 20240601
# TCG on a loaded host answers SYNC late now and then: tolerate 15 stale cycles (0.6 s).
STALE_TPDO_CYCLES = 15
# ... and at 25 Hz the healthy sim-plant also goes silent for whole cycles: in the nominal
# capture of 2026-12-18 for 3 cycles (120 ms, then a TPDO answering the first of them), while
# it lagged up to 16 SYNCs behind. A 3-cycle silence rule cannot tell that from a killed
# plant, so the 25-Hz cases tolerate silence as long as lateness, and the drive-loss case
# runs at 10 Hz (a 120 ms stall is at most 2 cycles there) with the shipped rule.
SILENT_TPDO_CYCLES_25HZ = STALE_TPDO_CYCLES
# The cause of most of that lateness: sim-plant integrates in RK4 steps of at most 1 ms
# (plant.max_step_s), 40 per SYNC at 25 Hz and 8x that in a period where a velocity changes
# sign: about 0.25 ms a SYNC on the host, about a whole period under TCG. The VM's plant
# steps 10 ms (4 per SYNC at 25 Hz; 16 across a sign change), in process the same tracking
# within 3 mrad (nominal, 25 Hz: 16.7 / 5.3 mrad against 16.7 / 2.8). The controller does
# not see the plant's step.
VM_PLANT = {"max_step_s": 0.01, "switch_substeps": 4}
DRIVE_LOSS_RATE_HZ = 10
# Gains for 10 Hz (kv * period <= 0.6); in process, this tracks the nominal path to 41 / 8 mrad.
DRIVE_LOSS_GAINS = {"kp": [8.0, 20.0], "kv": [5.0, 6.0]}


def say(text: str) -> None:
    print(f"[guest] {time.monotonic():9.2f} {text}", flush=True)


def shipped_bus() -> dict:
    """The ``bus:`` section of the shipped config/rtcore.yaml."""
    import yaml

    return yaml.safe_load((REPO / "config" / "rtcore.yaml").read_text())["bus"]


def write_scenario(case_dir: Path, source: str = "nominal", **changes) -> Path:
    """A shipped scenario with the VM's plant integration (VM_PLANT) and ``changes`` (top-level
    keys; ``path`` is merged), for sim-plant and rtcore run."""
    import yaml

    data = yaml.safe_load((REPO / "config" / "scenarios" / f"{source}.yaml").read_text())
    data.setdefault("plant", {}).update(VM_PLANT)
    data.setdefault("path", {}).update(changes.pop("path", {}))
    data.update(changes)
    path = case_dir / "scenario.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def write_config(case_dir: Path, rate_hz: float = RATE_HZ, gains=None, detection=None, **bus) -> Path:
    """The case's config: the shipped one at ``rate_hz`` with ``gains``, TCG's tolerances and
    ``bus`` (keys of the ``bus:`` section) over them. ``detection`` (None: the estimator and
    the supervisor off): sections merged over the shipped ones with both on (PAPER_FAULT_25HZ)."""
    import yaml

    data = yaml.safe_load((REPO / "config" / "rtcore.yaml").read_text())
    data["control"]["robot"] = str(REPO / "config" / data["control"].get("robot", "puma560.yaml"))
    est = data.setdefault("estimator", {})
    if est.get("threshold_file"):
        est["threshold_file"] = str(REPO / "config" / est["threshold_file"])
    data["control"].update(gains or GAINS)
    est["enabled"] = False
    data.setdefault("supervisor", {})["enabled"] = False
    t = data["timing"]
    t["rate_hz"] = rate_hz
    # Under TCG on a busy host most 40 ms cycles can miss (a 2.5x slower host than usual made
    # 167 of 240 miss, 50 in a row in the hold): deadlines measure the emulator here, so the
    # deadline safe stop is left to the fake-clock tests and the benchmark.
    t["max_consecutive_misses"] = 1 << 30
    for section, values in (detection or {}).items():
        data.setdefault(section, {}).update(values)
    if detection:
        est["enabled"] = data["supervisor"]["enabled"] = True
        # 25 Hz: judged every cycle. TCG runs Python 20-50x slower, so a cycle is past the 1 kHz
        # cycle budget (0.6 ms) at once and the optional supervise task would be skipped in
        # every cycle: the budgets scaled to the period (x40), and supervise not optional.
        data["timing"]["cycle_budget_us"] = 40 * data["timing"]["cycle_budget_us"]
        for task in data["timing"]["tasks"].values():
            task["budget_us"] = 40 * task["budget_us"]
        data["timing"]["tasks"]["supervise"].update(every=1, optional=False)
    data["bus"] = dict(data.get("bus") or {}, stale_tpdo_cycles=STALE_TPDO_CYCLES,
                       silent_tpdo_cycles=SILENT_TPDO_CYCLES_25HZ, tpdo_wait_fraction=0.8,
                       drives=[dict(d, heartbeat_consumer_ms=2000) for d in data["bus"]["drives"]],
                       sdo_timeout_s=5.0, startup_timeout_s=400.0, enable_timeout_s=20.0,
                       disable_timeout_s=20.0, stop_hold_cycles=50)
    data["bus"].update(bus)
    path = case_dir / "config.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


class Proc:
    """A child process started by exec (argv) or by fork (a function returning the status)."""

    def __init__(self, name: str, out: Path, err: Path, argv=None, fn=None):
        self.name = name
        self.out, self.err = out, err
        if argv is not None:
            self.popen = subprocess.Popen(argv, stdout=out.open("w"), stderr=err.open("w"),
                                          cwd=REPO)
            self.pid = self.popen.pid
        else:
            self.popen = None
            sys.stdout.flush()
            sys.stderr.flush()
            pid = os.fork()
            if pid == 0:  # the child: its own stdio, default signals, the daemon's main
                code = 70
                try:
                    fo, fe = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC), \
                        os.open(err, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
                    os.dup2(fo, 1)
                    os.dup2(fe, 2)
                    for s in (signal.SIGINT, signal.SIGTERM):
                        signal.signal(s, signal.SIG_DFL)
                    signal.signal(signal.SIGINT, signal.default_int_handler)
                    code = fn()
                except BaseException:  # noqa: BLE001 - the child reports and exits, whatever it was
                    traceback.print_exc()
                finally:
                    sys.stdout.flush()
                    sys.stderr.flush()
                    os._exit(code if isinstance(code, int) else 70)
            self.pid = pid
        self.code: int | None = None

    def poll(self) -> int | None:
        if self.code is not None:
            return self.code
        if self.popen is not None:
            self.code = self.popen.poll()
        else:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.code = os.waitstatus_to_exitcode(status)
        return self.code

    def wait(self, timeout: float) -> int | None:
        deadline = time.monotonic() + timeout
        while self.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        return self.code

    def send_signal(self, sig) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)

    def stop(self, sig=signal.SIGTERM, timeout: float = 60.0) -> int | None:
        self.send_signal(sig)
        if self.wait(timeout) is None:
            self.send_signal(signal.SIGKILL)
            self.wait(10.0)
        return self.code


def wait_for(path: Path, text: str, timeout: float, proc: Proc | None = None) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return True
        if proc is not None and proc.poll() is not None:
            return False
        time.sleep(0.1)
    return False


def _logger_main(capture: Path) -> int:
    from can import logger

    sys.argv = ["can.logger", "-i", "socketcan", "-c", CHANNEL, "-f", str(capture)]
    logger.main()
    return 0


def start_case(name: str, fork: bool, rtcore_args=(), plant_args=(), config=None, controller=True,
               scenario: Path | None = None):
    """can.logger, sim-plant and (``controller``) rtcore run for case ``name``; ``config``: the
    keyword arguments of ``write_config``; ``scenario``: sim-plant's (default: nominal's)."""
    d = RESULTS / name
    d.mkdir(parents=True, exist_ok=True)
    cfg = write_config(d, **(config or {}))
    cap = d / "capture.log"
    if fork:
        logger = Proc("logger", d / "logger.out", d / "logger.err", fn=lambda: _logger_main(cap))
    else:
        logger = Proc("logger", d / "logger.out", d / "logger.err",
                      argv=[sys.executable, "-m", "can.logger", "-i", "socketcan", "-c", CHANNEL,
                            "-f", str(cap)])
    if not wait_for(d / "logger.out", "Connected to", 300, logger):
        raise RuntimeError(f"{name}: can.logger did not start: {(d / 'logger.err').read_text()}")
    plant_argv = ["--config", str(cfg), "--scenario", str(scenario or write_scenario(d)), "--sync-timeout", "0.5",
                  "--status-interval", "2", *plant_args]
    run_argv = ["run", "--config", str(cfg), "--json", "--status-interval", "1", *rtcore_args]
    if fork:
        from rtcore.cli.main import main as rtcore_main
        from rtcore.cli.sim_plant_cmd import main as plant_main

        plant = Proc("sim-plant", d / "plant.out", d / "plant.err", fn=lambda: plant_main(plant_argv))
        if not wait_for(d / "plant.err", "drive nodes", 300, plant):
            raise RuntimeError(f"{name}: sim-plant did not start")
        if not controller:
            return d, logger, plant, None
        ctrl = Proc("rtcore", d / "rtcore.json", d / "rtcore.err", fn=lambda: rtcore_main(run_argv))
    else:
        plant = Proc("sim-plant", d / "plant.out", d / "plant.err", argv=[str(BIN / "sim-plant"), *plant_argv])
        ctrl = Proc("rtcore", d / "rtcore.json", d / "rtcore.err", argv=[str(BIN / "rtcore"), *run_argv])
    t0 = time.monotonic()
    if not wait_for(d / "rtcore.err", "arm at the path start; running", 600, ctrl):
        raise RuntimeError(f"{name}: rtcore run did not start: {(d / 'rtcore.err').read_text()[-2000:]}")
    say(f"{name}: running after {time.monotonic() - t0:.1f} s")
    return d, logger, plant, ctrl


def finish_case(name, d, logger, plant, ctrl, result: dict, ctrl_timeout=120.0):
    result["rtcore_exit"] = ctrl.wait(ctrl_timeout)
    if result["rtcore_exit"] is None:
        result["rtcore_exit"] = ctrl.stop(signal.SIGKILL)
        result["rtcore_hung"] = True
    result["plant_exit"] = plant.stop(signal.SIGTERM)
    time.sleep(0.5)
    result["logger_exit"] = logger.stop(signal.SIGINT)
    say(f"{name}: rtcore exit {result['rtcore_exit']}, sim-plant exit {result['plant_exit']}")
    return result


def _bus():
    import can

    return can.Bus(interface="socketcan", channel=CHANNEL)


def _send_all(bus, msgs, record: list) -> None:
    import can

    for m in msgs:
        for _ in range(200):
            try:
                bus.send(m, timeout=0.05)
                record.append([m.arbitration_id, m.is_extended_id, m.is_remote_frame,
                               m.is_error_frame, bytes(m.data).hex()])
                break
            except can.CanError:  # ENOBUFS: the tx queue is full, let the receivers catch up
                time.sleep(0.002)


def case_nominal() -> dict:
    import can

    name = "nominal"
    d, logger, plant, ctrl = start_case(name, fork=False, rtcore_args=["--duration", "60"])
    result = {"case": name}
    time.sleep(1.0)
    sent: list = []
    rng = random.Random(7)
    msgs = []
    expect = {"unknown": 0, "bad_length": 0, "bus_errors": 0}
    for _ in range(100):
        msgs.append(can.Message(arbitration_id=rng.choice([0x123, 0x281, 0x385, 0x601, 0x7E5]),
                                data=bytes(rng.randrange(9)), is_extended_id=False))
        expect["unknown"] += 1
        cob = rng.choice([0x182, 0x183, 0x082, 0x083, 0x702, 0x703])
        good = 1 if cob >= 0x700 else 8
        msgs.append(can.Message(arbitration_id=cob, data=bytes(rng.choice(
            [n for n in range(9) if n != good])), is_extended_id=False))
        expect["bad_length"] += 1
        msgs.append(can.Message(is_error_frame=True, arbitration_id=0x20000004 | 0x00000040,
                                data=bytes([0, 0x10, 0, 0, 0, 0, 0, 0])))
        expect["bus_errors"] += 1
    with _bus() as bus:
        for m in msgs:
            _send_all(bus, [m], sent)
            time.sleep(0.01)
    result["injected_expect"] = expect
    (d / "injected.json").write_text(json.dumps(sent))
    time.sleep(2.0)
    err = (d / "rtcore.err").read_text(errors="replace")
    result["stopped_before_sigint"] = "SAFE STOP" in err or ctrl.poll() is not None
    if not result["stopped_before_sigint"]:  # a SIGINT in its teardown would kill it (-2)
        ctrl.send_signal(signal.SIGINT)
    return finish_case(name, d, logger, plant, ctrl, result)


def _random_frame(rng: random.Random):
    import can

    ours = [0x000, 0x080, 0x082, 0x083, 0x182, 0x183, 0x202, 0x203, 0x702, 0x703]
    x = rng.random()
    if x < 0.05:
        return can.Message(arbitration_id=rng.randrange(1 << 29), is_extended_id=True,
                           data=bytes(rng.randrange(256) for _ in range(rng.randrange(9))))
    if x < 0.07:
        return can.Message(arbitration_id=rng.choice(ours), is_remote_frame=True,
                           dlc=rng.randrange(9), is_extended_id=False)
    cob = rng.choice(ours) if x < 0.6 else rng.randrange(0x800)
    return can.Message(arbitration_id=cob, is_extended_id=False,
                       data=bytes(rng.randrange(256) for _ in range(rng.randrange(9))))


def case_burst() -> dict:
    name = "burst"
    d, logger, plant, ctrl = start_case(name, fork=True, rtcore_args=["--duration", "8"])
    result = {"case": name, "seed": BURST_SEED}
    time.sleep(1.5)
    rng = random.Random(BURST_SEED)
    msgs = [_random_frame(rng) for _ in range(10_000)]
    sent: list = []
    t = time.monotonic()
    with _bus() as bus:
        _send_all(bus, msgs, sent)
    result["burst_s"] = time.monotonic() - t
    result["burst_sent"] = len(sent)
    (d / "injected.json").write_text(json.dumps(sent))
    return finish_case(name, d, logger, plant, ctrl, result)


def fault_case(name: str, act, config=None) -> dict:
    """A fresh run; 1.5 s into it, ``act(plant, ctrl, result)``; then wait for the outcome."""
    d, logger, plant, ctrl = start_case(name, fork=True, rtcore_args=["--duration", "30"],
                                        config=config)
    result = {"case": name}
    time.sleep(1.5)
    act(plant, ctrl, result)
    return finish_case(name, d, logger, plant, ctrl, result)


def _stop_controller(plant, ctrl, result) -> None:
    ctrl.send_signal(signal.SIGSTOP)
    time.sleep(1.5)  # > the drives' 0.5 s SYNC timeout
    ctrl.send_signal(signal.SIGCONT)


def _kill_plant(plant, ctrl, result) -> None:
    result["kill_time"] = time.time()  # the capture's clock (socket timestamps, epoch)
    plant.send_signal(signal.SIGKILL)


def _link_down(plant, ctrl, result) -> None:
    ip = "/sbin/ip" if Path("/sbin/ip").exists() else "ip"
    down = subprocess.run([ip, "link", "set", CHANNEL, "down"], capture_output=True, text=True,
                          check=False)
    # Down for longer than the controller tolerates stale TPDOs, so that it is the failed
    # SYNCs that stop it and not the drives' own SYNC-timeout FAULT seen once the link is up.
    time.sleep(2 * STALE_TPDO_CYCLES / RATE_HZ)
    up = subprocess.run([ip, "link", "set", CHANNEL, "up"], capture_output=True, text=True,
                        check=False)
    result["ip"] = [down.returncode, up.returncode, down.stderr + up.stderr]


def case_canopen_sync() -> dict:
    """sim-plant alone under canopen's NMT master and SyncProducer (SYNC without counter)."""
    import can
    import canopen

    name = "canopen_sync"
    _, logger, plant, _ = start_case(name, fork=True, controller=False)
    result = {"case": name}
    network = canopen.Network()
    network.connect(interface="socketcan", channel=CHANNEL)
    try:
        network.nmt.send_command(0x01)  # start all nodes
        time.sleep(0.5)
        network.sync.start(1.0 / RATE_HZ)  # the kernel's cyclic task (BCM): 0-byte SYNCs
        time.sleep(4.0)
        # The positive control, among the producer's SYNCs: a SYNC of a length CiA 301 does
        # not define still gives EMCY 0x8240.
        network.send_message(0x080, b"\x01\x00")
        time.sleep(0.5)
        network.nmt.send_command(0x80)  # pre-operational, then no SYNC: no watchdog left armed
        time.sleep(0.2)
        network.sync.stop()
        time.sleep(1.0)
    finally:
        network.disconnect()
    result["canopen"] = canopen.__version__
    result["python_can"] = can.__version__
    result["rtcore_exit"] = None
    result["plant_exit"] = plant.stop(signal.SIGTERM)
    time.sleep(0.5)
    result["logger_exit"] = logger.stop(signal.SIGINT)
    say(f"{name}: sim-plant exit {result['plant_exit']}")
    return result


def case_canopen_master() -> dict:
    """sim-plant alone under a master that knows only canopen and the EDS (a separate process)."""
    name = "canopen_master"
    d, logger, plant, _ = start_case(name, fork=True, controller=False)
    result = {"case": name}
    master = Proc("master", d / "master.out", d / "master.err",
                  argv=[sys.executable, str(Path(__file__).with_name("guest_canopen_master.py")),
                        "--interface", "socketcan", "--channel", CHANNEL,
                        "--eds", str(REPO / "config" / "rtcore_drive.eds"),
                        "--period", str(1.0 / RATE_HZ), "--slow", "10"])
    result["master_exit"] = master.wait(900)
    if result["master_exit"] is None:
        result["master_exit"] = master.stop(signal.SIGKILL)
    lines = [ln for ln in (d / "master.out").read_text(errors="replace").splitlines()
             if ln.startswith("CANOPEN-MASTER-RESULT ")]
    result["master"] = json.loads(lines[-1].removeprefix("CANOPEN-MASTER-RESULT ")) if lines else None
    result["rtcore_exit"] = None
    result["plant_exit"] = plant.stop(signal.SIGTERM)
    time.sleep(0.5)
    result["logger_exit"] = logger.stop(signal.SIGINT)
    say(f"{name}: master exit {result['master_exit']}, sim-plant exit {result['plant_exit']}")
    return result


def case_canopen_run() -> dict:
    """rtcore run after the canopen master, on fresh drives: start-up by SDO, then nominal."""
    name = "canopen_run"
    d, logger, plant, ctrl = start_case(name, fork=True, rtcore_args=["--duration", "6"])
    return finish_case(name, d, logger, plant, ctrl, {"case": name}, ctrl_timeout=300.0)


# The paper's fault at the rate the VM sustains (25 Hz): the paper's path (each joint a 20 deg
# bump) at a 2 s period, 50 samples a traversal (its time-optimal 0.6 s would be 15), +10 %
# link-3 mass at 4 s; the tolerance widened to what a 25 Hz loop holds on it (pre-fault
# 17 / 11 mrad in process), the fault's learning rate lowered (Gamma * period small), delta
# calibrated in the guest at this rate and on this path (rtcore calibrate, 10 healthy
# robots). In process (rtcore run --sim-plant, host): detected 80 ms after the fault,
# reconfigured at the first supervise, the error inside the widened tolerance.
# The supervisor's fallback (slowdown, then a controlled stop: issue 17) is off: under TCG
# most periods miss, the arm cannot track at any speed, and what this case holds is the
# detection and the first remedy over the bus (tests/test_fallback.py holds the fallback).
PAPER_FAULT_25HZ = {"control": {"tolerance_rad": [0.03, 0.02]},
                    "estimator": {"fault_learning_rate": 5.0},
                    "supervisor": {"fallback": {"slowdown_factors": [], "stop_within_s": None}}}


def case_paper_fault() -> dict:
    name = "paper_fault"
    d = RESULTS / name
    d.mkdir(parents=True, exist_ok=True)
    scenario = write_scenario(d, "paper-fault", reference="nominal", path={"period_s": 2.0})
    thresholds = d / "thresholds.yaml"
    detection = {**PAPER_FAULT_25HZ, "estimator": {**PAPER_FAULT_25HZ["estimator"],
                                                   "threshold_file": str(thresholds)}}
    cfg = write_config(d, detection=detection)
    from rtcore.cli.main import main as rtcore_main

    t = time.monotonic()
    code = rtcore_main(["calibrate", "--config", str(cfg), "--scenario", str(scenario), "--runs", "10",
                        "--out", str(thresholds)])
    result = {"case": name, "calibrate_exit": code, "calibrate_s": time.monotonic() - t}
    say(f"{name}: delta calibrated in {result['calibrate_s']:.1f} s (exit {code})")
    d2, logger, plant, ctrl = start_case(name, fork=True, config={"detection": detection},
                                         rtcore_args=["--scenario", str(scenario), "--duration", "7"],
                                         plant_args=[], scenario=scenario)
    return finish_case(name, d2, logger, plant, ctrl, result, ctrl_timeout=300.0)


CASES = {"nominal": case_nominal, "paper_fault": case_paper_fault, "burst": case_burst,
         "sync_loss": lambda: fault_case("sync_loss", _stop_controller),
         "drive_loss": lambda: fault_case(
             "drive_loss", _kill_plant, config={"rate_hz": DRIVE_LOSS_RATE_HZ,
                                                "gains": DRIVE_LOSS_GAINS,
                                                "silent_tpdo_cycles": shipped_bus()["silent_tpdo_cycles"]}),
         "link_down": lambda: fault_case("link_down", _link_down),
         "canopen_sync": case_canopen_sync, "canopen_master": case_canopen_master,
         "canopen_run": case_canopen_run}


def main() -> int:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # no BLAS threads in a process that forks
    RESULTS.mkdir(parents=True, exist_ok=True)
    wanted = sys.argv[1:] or list(CASES)
    report = {"in_vm": os.environ.get("RTCORE_IN_VM"), "rate_hz": RATE_HZ,
              "stale_tpdo_cycles": STALE_TPDO_CYCLES, "drive_loss_rate_hz": DRIVE_LOSS_RATE_HZ,
              "drive_loss_silent_tpdo_cycles": shipped_bus()["silent_tpdo_cycles"], "cases": {}}
    t = time.monotonic()
    import rtcore.sim_plant.drive  # noqa: F401  (canopen, the EDS)

    import rtcore.cli.main  # noqa: F401  (once here: the forked cases start without re-importing)
    import rtcore.cli.sim_plant_cmd  # noqa: F401
    import rtcore.cli.wiring  # noqa: F401  (sim-plant's plant, imported in its main: ~50 s under TCG)

    report["import_s"] = time.monotonic() - t
    say(f"imports took {report['import_s']:.1f} s")
    for name in wanted:
        t = time.monotonic()
        try:
            res = CASES[name]()
        except Exception:  # noqa: BLE001 - reported to the host test
            res = {"case": name, "error": traceback.format_exc()}
            say(f"{name}: ERROR\n{res['error']}")
        res["wall_s"] = time.monotonic() - t
        report["cases"][name] = res
    print("CAN-DAEMONS-RESULT " + json.dumps(report), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
