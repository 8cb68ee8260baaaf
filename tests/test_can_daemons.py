"""The drive emulation (sim_plant/drive.py) as scripted frame conversations, and the two
daemons (``sim-plant``, ``rtcore run``).

The DriveSet tests feed frames by hand with the receiver's time and check what comes back
(no bus, no clock). The daemon tests run ``rtcore run`` (its real ``main``, wall clock,
signals) against ``sim_plant.sim_plant_cmd.serve`` in a thread of the same process on python-can's
``virtual`` bus, at 100 Hz with wide margins; they assert outcomes, never timing. The daemons
as separate processes on real SocketCAN are tests/vm/test_can_daemons_vm.py.
"""

from __future__ import annotations

import dataclasses
import os
import random
import signal
import socket
import threading
import time
import uuid
from pathlib import Path

import can
import pytest
import yaml
from rtcore.drivers.can import cia402
from rtcore.drivers.can import protocol as p
from rtcore.drivers.can.cia402 import DriveState as S
from rtcore.drivers.can.protocol import Command as Cw
from rtcore.drivers.can.protocol import EmcyCode, MessageKind, NmtCommand, NmtState
from rtcore.drivers.can.sdo import eds_torque_scale
from rtcore.sim_plant.drive import COMMUNICATION_ABORTED, DriveSet, DriveSpec
from rtcore.sim_plant.faults import FaultKind, FaultSpec

from rtcore.cli import sim_plant_cmd
from rtcore.cli.main import main as rtcore_main
from rtcore.cli.wiring import build_plant, load_scenario, nominal_model
from rtcore.config import load_config
from tests import strict_json

REPO = Path(__file__).resolve().parents[1]
WIRE = eds_torque_scale()  # the simulated drives' per mille of 30 N*m


def _decode(frame):
    cob, data = frame
    c = p.classify(cob, len(data))
    dec = {MessageKind.TPDO1: p.decode_tpdo, MessageKind.EMCY: p.decode_emcy,
           MessageKind.HEARTBEAT: p.decode_heartbeat}[c.kind]
    return c.kind.name, c.node, dec(data)


class Drives:
    """A DriveSet fed by hand: frames in with the receiver's time, frames out into a list."""

    def __init__(self, scenario=None, spec=None, before_start=None):
        self.cfg = load_config()
        self.scenario = scenario or load_scenario("nominal")
        self.plant = build_plant(self.cfg, self.scenario, nominal_model(self.cfg))
        self.out: list = []
        self.ds = DriveSet(self.plant, (2, 3), spec or DriveSpec(), send=self.out.append)
        self.t = 0.0
        self.counter = 0
        if before_start:
            before_start(self.ds)
        self.ds.start(self.t)

    def feed(self, frame, dt: float = 0.0):
        self.t += dt
        self.ds.handle(frame[0], frame[1], self.t)

    def sync(self, dt: float = 1e-3, counter: int | None = None):
        self.counter = p.next_sync_counter(self.counter) if counter is None else counter
        self.feed(p.encode_sync(self.counter), dt)

    def bare_sync(self, dt: float = 1e-3):
        """A SYNC without counter (0 data bytes); the RPDOs then echo 0."""
        self.counter = 0
        self.feed(p.encode_sync(None), dt)

    def rpdo(self, node, cw, torque=0.0, echo=None):
        self.feed(p.encode_rpdo(node, cw, WIRE.to_permille(torque), self.counter if echo is None else echo))

    def take(self):
        out = [_decode(f) for f in self.out]
        self.out.clear()
        return out

    def states(self):
        return {n: cia402.state_from_statusword(rec.statusword)
                for k, n, rec in self.take() if k == "TPDO1"}

    def enable(self, confirm: bool = True):
        """The controller's enable sequence; ``confirm``: one more SYNC (the one on which the
        brakes release, no step) and check both drives report OPERATION_ENABLED."""
        for n in (2, 3):
            self.feed(p.encode_nmt(NmtCommand.START, n))
        for cw in (Cw.SHUTDOWN, Cw.SWITCH_ON, Cw.ENABLE_OPERATION):
            self.sync()
            for n in (2, 3):
                self.rpdo(n, cw)
        self.out.clear()
        if confirm:
            t = self.plant.t_s
            self.sync()
            assert self.states() == {2: S.OPERATION_ENABLED, 3: S.OPERATION_ENABLED}
            assert self.plant.t_s == t


def test_power_on_boot_up_and_heartbeats():
    d = Drives()
    assert d.take() == [("HEARTBEAT", 2, NmtState.BOOT_UP), ("HEARTBEAT", 3, NmtState.BOOT_UP)]
    d.ds.tick(0.099)
    assert d.take() == []
    for t in (0.1, 0.2):
        d.ds.tick(t)
        assert d.take() == [("HEARTBEAT", 2, NmtState.PRE_OPERATIONAL),
                            ("HEARTBEAT", 3, NmtState.PRE_OPERATIONAL)]
    assert d.ds.next_timer_s() == pytest.approx(0.3)


def test_no_pdos_before_nmt_start():
    d = Drives()
    d.take()
    d.sync()
    d.rpdo(2, Cw.SHUTDOWN)
    assert d.take() == []
    assert d.ds.counters["ignored_rpdo"] == 1
    assert d.ds.nodes[0].state is S.SWITCH_ON_DISABLED


def _torque_script(k: int) -> tuple[float, float]:
    return 30.0 + 20.0 * ((k * 7919) % 13) / 13.0, -5.0 + 0.37 * (k % 11)


def _run_script(d: Drives, cycles: int, jitter: random.Random | None):
    counts = []
    for k in range(cycles):
        dt = 1e-3 if jitter is None else jitter.uniform(0.0, 0.04)  # within the SYNC timeout
        d.sync(dt)
        counts.append(tuple(rec.position_counts for kind, n, rec in d.take() if kind == "TPDO1"))
        t2, t3 = _torque_script(k)
        d.rpdo(2, Cw.ENABLE_OPERATION, t2)
        d.rpdo(3, Cw.ENABLE_OPERATION, t3)
    return counts, (tuple(d.plant.q), tuple(d.plant.qd), d.plant.t_s)


def test_physics_steps_once_per_sync_with_the_last_torque_whatever_the_jitter():
    """Oracle: the same plant stepped directly with the wire-rounded torque of the cycle before."""
    d = Drives()
    d.enable(confirm=False)
    counts, state = _run_script(d, 300, None)
    ref = Drives().plant
    expect = []
    for k in range(300):
        if k > 0:
            ref.step(tuple(WIRE.to_nm(WIRE.to_permille(x)) for x in _torque_script(k - 1)))
        expect.append(ref.sample().counts)
    assert counts == expect
    assert state == (tuple(ref.q), tuple(ref.qd), ref.t_s)
    jittered = Drives()
    jittered.enable(confirm=False)
    assert _run_script(jittered, 300, random.Random(3)) == (counts, state)


def test_the_brakes_hold_a_disabled_arm():
    d = Drives()
    d.enable()
    _run_script(d, 50, None)
    for n in (2, 3):
        d.rpdo(n, Cw.DISABLE_OPERATION)
    d.sync()  # the period since the last SYNC was powered only until the disable
    frozen = (tuple(d.plant.q), d.plant.t_s)
    torques = [rec.torque_permille for kind, n, rec in d.take() if kind == "TPDO1"]
    for _ in range(20):
        d.sync()
    assert (tuple(d.plant.q), d.plant.t_s) == frozen
    assert torques == [0.0, 0.0]
    assert d.states() == {2: S.SWITCHED_ON, 3: S.SWITCHED_ON}


def test_target_beyond_the_max_torque_faults_with_emcy():
    d = Drives()
    d.enable()
    assert d.ds.nodes[0].max_permille == 3000  # 0x6072: 3000 per mille of 30 N*m
    d.rpdo(2, Cw.ENABLE_OPERATION, 90.0)  # exactly the limit: applied
    d.sync()
    d.take()
    d.rpdo(2, Cw.ENABLE_OPERATION, -90.0 - WIRE.nm_per_bit)  # one wire step beyond
    out = d.take()
    assert out == [("EMCY", 2, p.EmcyRecord(EmcyCode.EXCESS_TORQUE, 0x03, bytes(5)))]
    t = d.plant.t_s
    d.sync()
    assert d.states() == {2: S.FAULT, 3: S.OPERATION_ENABLED}
    assert d.plant.t_s == t  # one drive down: the shared brake chain holds the arm


def test_sync_counter_gaps():
    d = Drives()
    d.enable()
    d.sync(counter=d.counter + 3)  # two SYNCs lost: tolerated (max_missed_syncs = 2)
    assert [k for k, n, rec in d.take()] == ["TPDO1", "TPDO1"]
    assert d.ds.counters["missed_syncs"] == 2 * 2  # per node
    d.sync(counter=d.counter + 4)  # three lost: SYNC fault on both
    out = d.take()
    assert [(k, n, rec.error_code) for k, n, rec in out if k == "EMCY"] == [
        ("EMCY", 2, EmcyCode.SYNC_CONTROLLER), ("EMCY", 3, EmcyCode.SYNC_CONTROLLER)]
    assert all(cia402.state_from_statusword(rec.statusword) is S.FAULT
               for k, n, rec in out if k == "TPDO1")


def test_sync_timeout_faults_once():
    d = Drives(spec=DriveSpec(sync_timeout_s=0.05, heartbeat_period_s=10.0))
    d.enable()
    d.take()
    d.ds.tick(d.t + 0.049)
    assert d.take() == []
    d.ds.tick(d.t + 0.051)
    assert [(k, n, rec.error_code) for k, n, rec in d.take()] == [
        ("EMCY", 2, EmcyCode.SYNC_CONTROLLER), ("EMCY", 3, EmcyCode.SYNC_CONTROLLER)]
    d.ds.tick(d.t + 0.2)
    assert d.take() == []


def test_rpdo_timeout_and_stale_echo():
    d = Drives()
    d.enable()
    d.rpdo(2, Cw.ENABLE_OPERATION, 5.0, echo=p.next_sync_counter(d.counter + 5))  # not this SYNC's
    assert d.ds.counters["stale_rpdo"] == 1 and d.ds.nodes[0].target_torque_nm == 0.0
    d.take()
    emcy = []
    for k in range(4):  # node 2's last RPDO was the enable command, 1 SYNC before these
        d.sync()
        d.rpdo(3, Cw.ENABLE_OPERATION, 1.0)
        emcy += [(k, n, rec.error_code) for kind, n, rec in d.take() if kind == "EMCY"]
    assert emcy == [(2, 2, EmcyCode.RPDO_TIMEOUT)]  # at the 4th SYNC without one


@pytest.mark.parametrize("persistent", [False, True])
def test_fault_reset(persistent):
    d = Drives(before_start=lambda ds: ds.inject_fault(3, 0x5530, persistent=persistent))
    assert [(k, n) for k, n, rec in d.take()][-1] == ("EMCY", 3)
    d.feed(p.encode_nmt(NmtCommand.START, 0))
    d.sync()
    assert d.states()[3] is S.FAULT
    d.rpdo(3, Cw.FAULT_RESET)
    emcy = [(n, rec.error_code) for k, n, rec in d.take() if k == "EMCY"]
    d.sync()
    if persistent:
        assert emcy == [(3, 0x5530)] and d.states()[3] is S.FAULT
    else:
        assert emcy == [(3, EmcyCode.NO_ERROR)] and d.states()[3] is S.SWITCH_ON_DISABLED


def test_nmt_stop_while_enabled_faults_and_silences_the_node():
    d = Drives(spec=DriveSpec(sync_timeout_s=1.0))
    d.enable()
    d.feed(p.encode_nmt(NmtCommand.STOP, 2))
    assert [(k, n, rec.error_code) for k, n, rec in d.take()] == [("EMCY", 2, COMMUNICATION_ABORTED)]
    d.sync()
    assert [n for k, n, rec in d.take() if k == "TPDO1"] == [3]
    d.ds.tick(d.t + 0.2)
    assert ("HEARTBEAT", 2, NmtState.STOPPED) in d.take()
    d.feed(p.encode_nmt(NmtCommand.START, 2))
    d.sync()
    assert d.states() == {2: S.FAULT, 3: S.OPERATION_ENABLED}


def test_reset_node_boots_again():
    d = Drives()
    d.enable()
    d.feed(p.encode_nmt(NmtCommand.RESET_NODE, 3))
    out = d.take()
    assert ("EMCY", 3, p.EmcyRecord(COMMUNICATION_ABORTED, 0x11, bytes(5))) in out
    assert out[-1] == ("HEARTBEAT", 3, NmtState.BOOT_UP)
    assert d.ds.nodes[1].state is S.SWITCH_ON_DISABLED and d.ds.nodes[1].nmt is NmtState.PRE_OPERATIONAL


def test_wrong_length_rpdo_and_sync_give_emcy_but_no_fault():
    d = Drives()
    d.enable()
    d.feed((p.rpdo1_id(2), bytes(4)))
    d.feed((p.SYNC_ID, bytes(2)))
    assert [(n, rec.error_code) for k, n, rec in d.take()] == [
        (2, EmcyCode.PDO_LENGTH), (2, EmcyCode.SYNC_LENGTH), (3, EmcyCode.SYNC_LENGTH)]
    d.sync()
    assert d.states() == {2: S.OPERATION_ENABLED, 3: S.OPERATION_ENABLED}


def test_a_derated_drive_saturates_and_says_so():
    sc = load_scenario("nominal")
    sc = dataclasses.replace(sc, faults=(FaultSpec(FaultKind.TORQUE_DERATING, time_s=0.0, scale=0.5,
                                                   joint=3),))
    d = Drives(scenario=sc)
    d.enable()
    for n, t in ((2, 10.0), (3, 60.0)):
        d.rpdo(n, Cw.ENABLE_OPERATION, t)
    d.sync()
    tpdo = {n: rec for k, n, rec in d.take() if k == "TPDO1"}
    assert WIRE.to_nm(tpdo[3].torque_permille) == pytest.approx(45.0, abs=WIRE.nm_per_bit / 2)
    assert WIRE.to_nm(tpdo[2].torque_permille) == pytest.approx(10.0, abs=WIRE.nm_per_bit / 2)
    assert tpdo[3].statusword & p.Statusword.INTERNAL_LIMIT_ACTIVE
    assert not tpdo[2].statusword & p.Statusword.INTERNAL_LIMIT_ACTIVE


def test_random_frames_never_crash_the_drives():
    rng = random.Random(11)
    d = Drives()
    d.enable()
    rx0 = d.ds.counters["rx"]
    ids = [0x000, 0x080, 0x082, 0x083, 0x182, 0x202, 0x203, 0x702, 0x703]
    for i in range(10_000):
        cob = rng.choice(ids) if rng.random() < 0.7 else rng.randrange(0x800)
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
        d.ds.handle(cob, data, d.t + i * 1e-4, is_extended_id=rng.random() < 0.05,
                    is_remote_frame=rng.random() < 0.02, is_error_frame=rng.random() < 0.02)
        if i % 50 == 0:
            d.ds.tick(d.t + i * 1e-4)
    for cob, data in d.out:  # everything the drives said is a valid frame of the protocol
        kind, _node, rec = _decode((cob, data))
        if kind == "TPDO1":
            assert cia402.state_from_statusword(rec.statusword) is not None
    assert d.ds.counters["rx"] - rx0 == 10_000


# --------------------------------------------------------------------------------------------
# The daemons' command lines


def test_sim_plant_usage_errors(capsys):
    assert sim_plant_cmd.main(["--nodes", "2"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "sim-plant: error: argument --nodes: expected two node ids (joints 2 and 3), got '2' (see --help)"]
    for bad in ("2,2", "0,3", "2,128", "2,x"):
        assert sim_plant_cmd.main(["--nodes", bad]) == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert sim_plant_cmd.main(["--scenario", "no-such-scenario"]) == sim_plant_cmd.EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("sim-plant: config error:") and "no scenario named" in err[-1]
    assert sim_plant_cmd.main(["--fault-at-power-on", "5"]) == sim_plant_cmd.EXIT_USAGE


def test_rtcore_run_usage_errors(capsys):
    from rtcore.cli import run_cmd

    assert rtcore_main(["run", "--rate", "0"]) == run_cmd.EXIT_USAGE
    assert rtcore_main(["run", "--duration", "-1"]) == run_cmd.EXIT_USAGE
    assert rtcore_main(["run", "--scenario", "nope"]) == run_cmd.EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and "Traceback" not in "".join(err)


def _af_can_available() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (AttributeError, OSError):
        return False
    return True


@pytest.mark.skipif(_af_can_available(), reason="this kernel has SocketCAN")
def test_daemons_say_when_there_is_no_socketcan(capsys, monkeypatch):
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", "/nonexistent")
    assert sim_plant_cmd.main([]) == sim_plant_cmd.EXIT_BUS
    assert rtcore_main(["run"]) == 3
    err = capsys.readouterr().err
    assert err.count("this kernel has no SocketCAN") == 2 and "Traceback" not in err


# --------------------------------------------------------------------------------------------
# rtcore run against sim-plant's serve loop, one process, virtual bus, wall clock


def _daemon_config(tmp_path, **bus) -> Path:
    data = yaml.safe_load((REPO / "config" / "rtcore.yaml").read_text())
    data["control"]["robot"] = str(REPO / "config" / data["control"].get("robot", "puma560.yaml"))
    if data.get("estimator", {}).get("threshold_file"):
        data["estimator"]["threshold_file"] = str(REPO / "config" / data["estimator"]["threshold_file"])
    data["timing"]["rate_hz"] = 100
    rt = data["timing"]["realtime"]
    # Two Python threads share the GIL here: no SCHED_FIFO spinning over the plant's thread.
    rt.update(sched_fifo=False, mlockall=False, cpu_dma_latency=False, cpus=[])
    # Two threads of one process share the GIL: the plant's may wait its turn for cycles.
    data["bus"] = {"stale_tpdo_cycles": 10, "silent_tpdo_cycles": 10, "tpdo_wait_fraction": 0.8,
                   "drives": [{"heartbeat_consumer_ms": 2000}] * 2, "startup_timeout_s": 5.0, **bus}
    path = tmp_path / "rtcore.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


class PlantThread:
    """sim-plant's serve loop on a virtual channel, in a thread (stop with ``stop()``)."""

    def __init__(self, cfg_path: Path, channel: str, q0=None, spec: DriveSpec | None = None):
        cfg = load_config(cfg_path)
        self.plant = build_plant(cfg, load_scenario("nominal"), nominal_model(cfg), q0=q0)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.lines: list[str] = []

        def send(frame):
            self.bus.send(can.Message(arbitration_id=frame[0], data=frame[1], is_extended_id=False))

        self.drives = DriveSet(self.plant, cfg.bus.node_ids, spec or DriveSpec(sync_timeout_s=1.0),
                               send=send, log=self.lines.append)
        self.flag: list[str] = []
        self.code = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        self.code = sim_plant_cmd.serve(self.bus, self.drives, self.plant, self.flag, self.lines.append,
                                 period_s=0.01, status_every_s=0.0)

    def stop(self):
        self.flag.append("test")
        self.thread.join(5.0)


@pytest.fixture
def channel():
    return f"daemon-{uuid.uuid4().hex}"


def _run_daemon(cfg_path, channel, *extra):
    return rtcore_main(["run", "--config", str(cfg_path), "--interface", "virtual", "--channel",
                        channel, "--json", "--status-interval", "0.5", *extra])


def test_rtcore_run_tracks_then_holds_and_disables(tmp_path, channel, capsys):
    cfg = _daemon_config(tmp_path)
    plant = PlantThread(cfg, channel)
    try:
        code = _run_daemon(cfg, channel, "--duration", "1.5", "--hold-cycles", "30")
        deadline = time.monotonic() + 5.0  # let the plant's thread take in the last frames
        while time.monotonic() < deadline and any(
                d.nmt is not NmtState.PRE_OPERATIONAL for d in plant.drives.nodes):
            time.sleep(0.01)
    finally:
        plant.stop()
    out = capsys.readouterr()
    report = strict_json.loads(out.out)
    assert code == 0 and report["exit_status"] == 0, out.err
    # The controlled stop: to rest (at this slow point of the path, a few cycles), then 30 held.
    assert report["stop_reason"] == "requested" and 1 <= report["stop_cycles"] <= 20
    assert report["hold_cycles"] == report["stop_cycles"] + 30
    assert report["cycles"] == 150 + report["hold_cycles"]
    assert report["drives_final"] == {"2": "READY_TO_SWITCH_ON", "3": "READY_TO_SWITCH_ON"}
    assert report["cycles_outside_tolerance"] >= 0 and "supervisor_events" in report  # rtcore sim's summary
    assert plant.code == 0
    assert all(d.nmt is NmtState.PRE_OPERATIONAL for d in plant.drives.nodes)
    err = out.err
    for line in ("waiting for the drives' heartbeats", "drives enabled after", "stopping after --duration",
                 "stopped after --duration", "exit 0"):
        assert line in err
    assert "max |e|" in err  # periodic status


def _run_against_plant(tmp_path, channel, capsys, event, *extra, **bus):
    """rtcore run against a plant thread; ``event(plant)`` happens 1 s into the run."""
    cfg = _daemon_config(tmp_path, **bus)
    plant = PlantThread(cfg, channel)
    timer = threading.Timer(1.0, event, (plant,))
    timer.start()
    try:
        code = _run_daemon(cfg, channel, *extra)
    finally:
        timer.cancel()
        plant.stop()
    out = capsys.readouterr()
    return code, strict_json.loads(out.out), out.err


def test_rtcore_run_stops_on_sigterm(tmp_path, channel, capsys):
    code, report, err = _run_against_plant(tmp_path, channel, capsys,
                                           lambda plant: os.kill(os.getpid(), signal.SIGTERM),
                                           "--hold-cycles", "10")
    assert code == 0, err
    assert report["stop_detail"] == "hold done (on SIGTERM)"
    assert report["hold_cycles"] == report["stop_cycles"] + 10
    assert "stopping on SIGTERM" in err


def test_rtcore_run_safe_stops_when_the_drives_go(tmp_path, channel, capsys):
    code, report, err = _run_against_plant(tmp_path, channel, capsys, PlantThread.stop,
                                           stale_tpdo_cycles=3)
    assert code == 1, err
    assert report["stop_reason"] == "safe_stop"
    assert "no TPDO for 4 cycles" in report["stop_detail"]
    assert "SAFE STOP" in err and "exit 1" in err


def test_rtcore_run_start_up_fails_without_drives(tmp_path, channel, capsys):
    cfg = _daemon_config(tmp_path, startup_timeout_s=0.3)
    keep = can.Bus(interface="virtual", channel=channel)  # a bus with nobody else on it
    try:
        code = _run_daemon(cfg, channel)
    finally:
        keep.shutdown()
    err = capsys.readouterr().err
    assert code == 3
    assert "no heartbeat from drive node 2, 3 within 0.3 s" in err


def test_sim_plant_warns_about_a_wrong_rate():
    lines = []
    check = sim_plant_cmd.SyncRateCheck(1e-3, lines.append)
    for k in range(sim_plant_cmd.SyncRateCheck.WINDOW + 1):
        check.sync(k * 4e-3)
    assert len(lines) == 1 and "SYNC every 4.00 ms" in lines[0]
    good = sim_plant_cmd.SyncRateCheck(1e-3, lines.append)
    t = time.monotonic()
    for k in range(3 * sim_plant_cmd.SyncRateCheck.WINDOW):
        good.sync(t + k * 1.05e-3)
    assert len(lines) == 1


def test_rtcore_run_refuses_an_arm_away_from_the_path_start(tmp_path, channel, capsys):
    cfg = _daemon_config(tmp_path)
    plant = PlantThread(cfg, channel, q0=(0.05, 0.0))  # 50 mrad off on joint 2
    try:
        code = _run_daemon(cfg, channel)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and any(
                d.nmt is not NmtState.PRE_OPERATIONAL for d in plant.drives.nodes):
            time.sleep(0.01)
    finally:
        plant.stop()
    err = capsys.readouterr().err
    assert code == 3
    assert "start-up failed: the arm is at (0.0500, 0.0000) rad, the path starts at (0.0000, 0.0000)" in err
    assert [d.state for d in plant.drives.nodes] == [S.READY_TO_SWITCH_ON] * 2
    assert plant.plant.t_s == 0.0  # never released from the brakes


def test_rtcore_run_log_records_every_cycle_and_the_bus(tmp_path, channel, capsys):
    from mcap.reader import make_reader

    cfg = _daemon_config(tmp_path)
    log_path = tmp_path / "run.mcap"
    plant = PlantThread(cfg, channel)
    before_ns = time.time_ns()
    try:
        code = _run_daemon(cfg, channel, "--duration", "0.5", "--hold-cycles", "10", "--log", str(log_path))
    finally:
        plant.stop()
    after_ns = time.time_ns()
    out = capsys.readouterr()
    report = strict_json.loads(out.out)
    assert code == 0 and report["log"] == str(log_path), out.err
    counts = {}
    times = []
    with open(log_path, "rb") as fh:
        for _, channel_, message in make_reader(fh).iter_messages():
            counts[channel_.topic] = counts.get(channel_.topic, 0) + 1
            times.append(message.log_time)
    # Log times are Unix time: the run's start on the wall clock plus loop time, inside the run.
    assert before_ns <= min(times) <= max(times) <= after_ns
    assert counts["/rtcore/cycle"] == report["cycles"] == 50 + report["hold_cycles"]
    # Every cycle: SYNC and two RPDOs out, two TPDOs in, at the least.
    assert counts["/rtcore/can"] >= 5 * report["cycles"]
