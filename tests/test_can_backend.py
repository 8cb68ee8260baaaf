"""The controller's CAN backend against the in-process drive emulation on python-can's virtual bus.

Lockstep throughout (SimClock, drives pumped in the caller's thread): every conversation is
deterministic. Oracles: the in-process ``sim`` backend (bit-identical traces once it carries
the wire's torque resolution, per mille of the drives' 30 N*m), hand-written CiA 402 frame sequences, and frame counts
known from what the test itself sent.

One module because its tests share one set of scripted drives and fixtures (the lockstep
bus, the wire-resolution sim backend); split, each part would build them again.
"""

from __future__ import annotations

import dataclasses
import random
import uuid

import can
import numpy as np
import pytest
from rtcore.drivers import base
from rtcore.drivers.base import Command, DriveStatus, HalError
from rtcore.drivers.can import cia402
from rtcore.drivers.can import protocol as p
from rtcore.drivers.can.backend import CanJointIO, create_can_backend
from rtcore.drivers.can.cia402 import DriveState as S
from rtcore.drivers.can.protocol import Command as Cw
from rtcore.drivers.can.protocol import EmcyCode, MessageKind, NmtCommand
from rtcore.drivers.can.sdo import eds_torque_scale
from rtcore.drivers.sim import SimJointIO
from rtcore.sim_plant.drive import DriveSet, DriveSpec, InProcessDrives, in_process_can_backend
from rtcore.sim_plant.faults import FaultKind, FaultSpec

from rtcore.cli.main import main as rtcore_main
from rtcore.cli.report import sim_report
from rtcore.cli.wiring import (
    build_plant,
    load_scenario,
    nominal_model,
    nominal_trajectory,
    rad_per_count,
    run_sim,
)
from rtcore.control.loop import ControlLoop
from rtcore.records import TraceBuffer
from rtcore.runtime.clock import SimClock
from rtcore.runtime.executive import StopReason
from tests import strict_json

TIMING_COLUMNS_SUFFIX = "_us"
TIMING_COLUMNS = {"overrun_mask", "skipped_mask"}
METRIC_KEYS = ("max_abs_error_rad", "rms_error_rad", "within_tolerance", "cycles_outside_tolerance",
               "max_abs_torque_nm", "clamped_cycles", "clamped_cycles_per_joint", "cycles",
               "stop_reason", "stop_detail")


@pytest.fixture(scope="module")
def lcfg():
    """The shipped config with no optional task: in lockstep the executive skips optional
    tasks by CPU time, which would make two runs differ for reasons that are not the bus's."""
    from rtcore.config import load_config

    cfg = load_config()
    tasks = {n: dataclasses.replace(t, optional=False) for n, t in cfg.timing.tasks.items()}
    return dataclasses.replace(cfg, timing=dataclasses.replace(cfg.timing, tasks=tasks))


WIRE = eds_torque_scale()


def _wire(torque_nm: float, saturate: bool = False) -> float:
    return WIRE.to_nm(WIRE.to_permille(torque_nm, saturate=saturate))


class WireResolutionSim(SimJointIO):
    """The ``sim`` backend with torques rounded as the frames carry them (int16 per mille):
    the target torque as RPDO1 does, the torque actual value as TPDO1 does."""

    def __init__(self, plant, torque_limit_nm, cfg=None):
        super().__init__(plant, torque_limit_nm)

    def _read(self):
        m = super()._read()
        tau = tuple(_wire(x, saturate=True) for x in m.torque_actual_nm)
        return dataclasses.replace(m, torque_actual_nm=tau)

    def _write(self, command: Command) -> None:
        super()._write(Command(tuple(_wire(x) for x in command.torque_nm), enable=command.enable))


@pytest.fixture
def wire_sim(monkeypatch):
    monkeypatch.setitem(base.BACKENDS, "sim-wire", "tests.test_can_backend:WireResolutionSim")
    return "sim-wire"


def _scenarios():
    nominal = load_scenario("nominal")
    mass = dataclasses.replace(nominal, name="mass-fault", faults=(
        FaultSpec(FaultKind.LINK_MASS, time_s=1.0, scale=1.1, link=3),))
    derated = dataclasses.replace(nominal, name="derating", faults=(
        FaultSpec(FaultKind.TORQUE_DERATING, time_s=0.5, scale=0.3, joint=2),))
    noisy = dataclasses.replace(nominal, name="noisy", seed=7, sensors=dataclasses.replace(
        nominal.sensors, noise_counts_rms=0.3, torque_noise_nm_rms=0.2))
    return [nominal, mass, derated, noisy]


def _non_timing(layout):
    return [i for i, c in enumerate(layout.columns)
            if not c.endswith(TIMING_COLUMNS_SUFFIX) and c not in TIMING_COLUMNS]


@pytest.mark.parametrize("scenario", _scenarios(), ids=lambda s: s.name)
def test_can_backend_is_the_sim_backend_at_wire_resolution(lcfg, wire_sim, scenario):
    a = run_sim(lcfg, scenario, backend=wire_sim, duration_s=2.5)
    b = run_sim(lcfg, scenario, backend="can", duration_s=2.5)
    cols = _non_timing(a.loop.layout)
    ra, rb = a.rows[:, cols], b.rows[:, cols]
    # Both run the whole 2.5 s, or both end in the supervisor's controlled stop at the same cycle
    # (the drive derated to 30 % cannot hold the arm: no speed fits).
    assert ra.shape == rb.shape
    assert len(ra) == 2500 or (a.loop.supervisor_stop is not None and b.loop.supervisor_stop is not None)
    differ = [a.loop.layout.columns[c] for c, same in zip(cols, (
        np.array_equal(ra[:, j], rb[:, j], equal_nan=True) for j in range(len(cols)))) if not same]
    assert differ == []
    ja, jb = sim_report(a), sim_report(b)
    assert {k: ja[k] for k in METRIC_KEYS} == {k: jb[k] for k in METRIC_KEYS}
    assert b.loop.hal.counters["missed_tpdo"] == 0 and b.loop.hal.counters["unknown"] == 0


def test_derating_scenario_saturates_on_the_bus(lcfg):
    # The derated drive delivers 30 % of 90 N*m from t = 0.5 s: the TPDO's torque actual says so.
    run = run_sim(lcfg, _scenarios()[2], backend="can", duration_s=2.0)
    tau_act = run.loop.layout.pair(run.rows, "tau", "actual_nm")
    assert np.abs(tau_act[600:, 0]).max() == pytest.approx(27.0, abs=0.005)


def test_can_differs_from_plain_sim_only_at_torque_resolution_level(lcfg):
    """Without the wire resolution in the sim backend, the runs part by encoder-count flips:
    the error figures agree to a small fraction of the tolerance, not bit for bit."""
    sc = load_scenario("nominal")
    a, b = (sim_report(run_sim(lcfg, sc, backend=be, duration_s=3.0)) for be in ("sim", "can"))
    tol = np.asarray(lcfg.control.tolerance_rad)
    for key in ("max_abs_error_rad", "rms_error_rad"):
        assert np.all(np.abs(np.subtract(a[key], b[key])) < 0.02 * tol), key
    assert a["within_tolerance"] == b["within_tolerance"]


def test_ideal_sensors_do_not_cross_the_bus(lcfg):
    """TPDO1 carries encoder counts only: the ideal scenario's exact angle and velocity stay
    in the plant, so on the bus the controller sees a quantised encoder (stated difference)."""
    sc = load_scenario("ideal")
    run = run_sim(lcfg, sc, backend="can", duration_s=0.5)
    m = run.loop.meas
    assert m.velocity_rad_s is None
    r = rad_per_count(lcfg, nominal_model(lcfg))
    assert m.position_rad == (m.counts[0] * r[0], m.counts[1] * r[1])


def test_rtcore_sim_backend_flag(capsys):
    outs = {}
    for backend in ("sim", "can"):
        assert rtcore_main(["sim", "--backend", backend, "--duration", "0.5", "--json"]) == 0
        outs[backend] = strict_json.loads(capsys.readouterr().out)
    assert set(outs["sim"]) == set(outs["can"])
    assert outs["can"]["cycles"] == outs["sim"]["cycles"] == 500
    assert outs["can"]["stop_reason"] == "completed"


# --------------------------------------------------------------------------------------------
# Scripted conversations


class Rig:
    """Controller + emulated drives + a sniffer on one private virtual channel."""

    def __init__(self, cfg, *, spec=None, before_start=None, bus_cfg=None, drive_nodes=None):
        self.cfg = cfg
        channel = f"test-{uuid.uuid4().hex}"
        self.channel = channel
        self.sniffer = can.Bus(interface="virtual", channel=channel)
        scenario = load_scenario("nominal")
        self.model = nominal_model(cfg)
        self.traj = nominal_trajectory(cfg, scenario)
        self.plant = build_plant(cfg, scenario, self.model, q0=self.traj.q[0])
        self.ctrl_bus = can.Bus(interface="virtual", channel=channel)
        self.drive_set = DriveSet(self.plant, drive_nodes or cfg.bus.node_ids, spec or DriveSpec(),
                                  send=lambda f: None)
        self.pumped = InProcessDrives(self.drive_set, can.Bus(interface="virtual", channel=channel),
                                      1.0 / cfg.timing.rate_hz)
        if before_start is not None:
            before_start(self.drive_set)
        self.pumped.start()
        self.log: list[str] = []
        self.sent: list[can.Message] = []
        send = self.ctrl_bus.send

        def spy(msg, timeout=None):
            self.sent.append(msg)
            return send(msg, timeout)

        self.ctrl_bus.send = spy
        self.hal = CanJointIO(self.ctrl_bus, bus_cfg or cfg.bus, rate_hz=cfg.timing.rate_hz,
                              torque_limit_nm=cfg.control.torque_limit_nm,
                              rad_per_count=rad_per_count(cfg, self.model), drives=self.pumped,
                              log=self.log.append)
        self.attacker = can.Bus(interface="virtual", channel=channel)

    def sniffed(self) -> list[can.Message]:
        out = []
        while (m := self.sniffer.recv(0)) is not None:
            out.append(m)
        return out

    def run(self, cycles: int):
        self.loop = ControlLoop(self.cfg, self.model, self.hal, self.traj,
                                rad_per_count(self.cfg, self.model))
        self.loop.sink = TraceBuffer(self.loop.layout, cycles)
        ex = self.loop.make_executive(SimClock())
        with self.hal:
            return ex.run(max_cycles=cycles)

    def close(self):
        for b in (self.sniffer, self.attacker):
            b.shutdown()


@pytest.fixture
def rig(lcfg):
    made = []

    def make(**kw):
        r = Rig(kw.pop("cfg", lcfg), **kw)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()
        if r.hal.started:
            r.hal.stop()


def _decode(msgs, nodes=(2, 3)):
    """[(kind name, node, record)] of the protocol frames in ``msgs``."""
    out = []
    for m in msgs:
        c = p.classify_message(m, nodes)
        d = bytes(m.data)
        rec = {MessageKind.NMT: p.decode_nmt, MessageKind.SYNC: p.decode_sync,
               MessageKind.TPDO1: p.decode_tpdo, MessageKind.RPDO1: p.decode_rpdo,
               MessageKind.EMCY: p.decode_emcy, MessageKind.HEARTBEAT: p.decode_heartbeat,
               MessageKind.SDO_REQUEST: bytes, MessageKind.SDO_RESPONSE: bytes}[c.kind](d)
        out.append((c.kind.name, c.node, rec))
    return out


def test_startup_conversation_enables_a_drive_that_powers_up_in_fault(rig):
    r = rig(before_start=lambda ds: ds.inject_fault(3, EmcyCode.GENERIC))
    r.hal.start()
    frames = _decode(r.sniffed())
    ctrl = [(k, n, rec) for k, n, rec in frames if k in ("NMT", "SYNC", "RPDO1")]
    start = [(NmtCommand.START, 2), (NmtCommand.START, 3)]
    assert [tuple(rec) for k, n, rec in ctrl if k == "NMT"] == start
    # CiA 402: node 2 shutdown -> switch on -> (hold) -> enable; node 3 fault reset first.
    sync_then_words = []
    for k, n, rec in ctrl:
        if k == "SYNC":
            sync_then_words.append([rec])
        elif k == "RPDO1":
            sync_then_words[-1].append((n, rec.controlword, rec.torque_permille, rec.sync_counter))
    assert sync_then_words == [
        [1, (2, Cw.SHUTDOWN, 0.0, 1), (3, Cw.FAULT_RESET, 0.0, 1)],
        [2, (2, Cw.SWITCH_ON, 0.0, 2), (3, Cw.SHUTDOWN, 0.0, 2)],
        [3, (2, Cw.SWITCH_ON, 0.0, 3), (3, Cw.SWITCH_ON, 0.0, 3)],
        [4, (2, Cw.ENABLE_OPERATION, 0.0, 4), (3, Cw.ENABLE_OPERATION, 0.0, 4)],
    ]
    states = {2: [], 3: []}
    for k, n, rec in frames:
        if k == "TPDO1":
            states[n].append(cia402.state_from_statusword(rec.statusword))
    assert states == {2: [S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.SWITCHED_ON],
                      3: [S.FAULT, S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON]}
    emcy = [(n, rec.error_code) for k, n, rec in frames if k == "EMCY"]
    assert emcy == [(3, EmcyCode.GENERIC), (3, EmcyCode.NO_ERROR)]
    assert frames[0][:2] == ("HEARTBEAT", 2) and frames[1][:2] == ("HEARTBEAT", 3)  # boot-up
    assert r.hal.startup_cycles == 4
    m = r.hal.read()
    assert m.status is DriveStatus.ENABLED, m.detail
    assert r.plant.t_s == 0.0  # brakes released only now: the arm has not moved yet
    assert any("EMCY 0x1000" in line for line in r.log)


def test_startup_fails_on_a_fault_that_stays(lcfg, rig):
    cfg = dataclasses.replace(lcfg, bus=dataclasses.replace(lcfg.bus, enable_timeout_s=0.05))
    r = rig(cfg=cfg, before_start=lambda ds: ds.inject_fault(3, EmcyCode.GENERIC, persistent=True))
    with pytest.raises(HalError, match=r"node 3 FAULT \(last EMCY 0x1000 generic\)"):
        r.hal.start()
    assert not r.hal.started
    left = _decode(r.sniffed())
    assert ("NMT", 0, p.NmtRecord(NmtCommand.ENTER_PRE_OPERATIONAL, 3)) in left
    assert r.drive_set.nodes[0].state is S.READY_TO_SWITCH_ON  # shut down, not left switched on


def test_startup_fails_when_a_drive_is_silent(lcfg, rig):
    cfg = dataclasses.replace(lcfg, bus=dataclasses.replace(lcfg.bus, startup_timeout_s=0.2))
    r = rig(cfg=cfg, drive_nodes=(2, 4))
    with pytest.raises(HalError, match="no heartbeat from drive node 3 within 0.2 s"):
        r.hal.start()


def _first_rpdo_disable_after(sent, index):
    for m in sent[index:]:
        c = p.classify_message(m)
        if c.kind is MessageKind.RPDO1 and p.decode_rpdo(bytes(m.data)).controlword == Cw.DISABLE_OPERATION:
            return m
    return None


def _disable_follows_cycle(r, cycle):
    """The frames the controller sent after the SYNC of loop cycle ``cycle``: that cycle's
    RPDOs, then the safe stop's zero-torque DISABLE_OPERATION, before any further SYNC."""
    syncs = [i for i, m in enumerate(r.sent) if m.arbitration_id == p.SYNC_ID]
    last_loop_sync = syncs[r.hal.startup_cycles + cycle]
    after = r.sent[last_loop_sync + 1:]
    kinds = [(m.arbitration_id, p.decode_rpdo(bytes(m.data)).controlword if m.arbitration_id in
              (0x202, 0x203) else None) for m in after[:4]]
    assert kinds == [(0x202, Cw.ENABLE_OPERATION), (0x203, Cw.ENABLE_OPERATION),
                     (0x202, Cw.DISABLE_OPERATION), (0x203, Cw.DISABLE_OPERATION)]
    assert all(p.decode_rpdo(bytes(m.data)).torque_permille == 0 for m in after[2:4])


@pytest.mark.parametrize("stale,silent", [(0, 2), (2, 2), (5, 2), (5, 4), (15, 0), (15, 2)])
def test_missing_tpdos_stop_safely_after_the_configured_cycles(lcfg, rig, stale, silent):
    cfg = dataclasses.replace(lcfg, bus=dataclasses.replace(
        lcfg.bus, stale_tpdo_cycles=stale, silent_tpdo_cycles=silent))
    r = rig(cfg=cfg)
    k_lost = 300
    send = r.drive_set.send

    def lossy(frame):  # node 3 stops transmitting its TPDO from the SYNC of cycle k_lost on
        if frame[0] == p.tpdo1_id(3) and r.drive_set.sync_index > k_lost + r.hal.startup_cycles:
            return
        send(frame)

    r.drive_set.send = lossy
    result = r.run(1000)
    tolerated = min(stale, silent)  # not even a late TPDO: both limits apply
    assert result.reason is StopReason.SAFE_STOP
    assert result.detail == f"drive status lost: node 3: no TPDO for {tolerated + 1} cycles"
    # Cycles k_lost .. k_lost + tolerated are tolerated (last values held); the next one stops.
    assert result.last_cycle == k_lost + tolerated
    _disable_follows_cycle(r, result.last_cycle)
    rows = r.loop.sink.view()
    assert rows.shape[0] == k_lost + tolerated + 1


def _silence(r, nodes, k):
    """From the SYNC of loop cycle ``k`` on, ``nodes`` send nothing at all (process killed,
    node gone): no TPDO, no heartbeat, no EMCY."""
    ids = {f(n) for n in nodes for f in (p.tpdo1_id, p.heartbeat_id, p.emcy_id)}
    send = r.drive_set.send

    def gone(frame):
        if frame[0] in ids and r.hal.running and r.drive_set.sync_index > k + r.hal.startup_cycles:
            return
        send(frame)

    r.drive_set.send = gone


@pytest.mark.parametrize("stale", [2, 15])  # the shipped tolerance of late TPDOs, the VM suite's
@pytest.mark.parametrize("nodes", [(3,), (2,), (2, 3)], ids=["node3", "node2", "both"])
@pytest.mark.parametrize("k", [0, 137, 400])
def test_a_silent_drive_stops_the_run_within_3_cycles_naming_it(lcfg, rig, stale, nodes, k):
    """Shipped silent_tpdo_cycles (2): the cycle of the first missing TPDO and the next are
    held; the third without a word is the lost drive, and its safe stop is that cycle's."""
    cfg = dataclasses.replace(lcfg, bus=dataclasses.replace(lcfg.bus, stale_tpdo_cycles=stale))
    r = rig(cfg=cfg)
    _silence(r, nodes, k)
    result = r.run(1000)
    assert result.reason is StopReason.SAFE_STOP
    assert result.last_cycle == k + 2 <= k + 3
    assert result.detail == "drive status lost: " + "; ".join(
        f"node {n}: no TPDO for 3 cycles" for n in nodes)
    _disable_follows_cycle(r, result.last_cycle)
    # Measured on the wire: SYNCs from the first one unanswered to the disable command.
    syncs = [i for i, m in enumerate(r.sent) if m.arbitration_id == p.SYNC_ID]
    first_unanswered = syncs[r.hal.startup_cycles + k]
    disable = next(i for i, m in enumerate(r.sent) if i > first_unanswered and m.arbitration_id in
                   (0x202, 0x203) and p.decode_rpdo(bytes(m.data)).controlword == Cw.DISABLE_OPERATION)
    assert sum(1 for i in syncs if first_unanswered <= i < disable) == 3
    assert r.hal.counters["missed_tpdo"] == 3 * len(nodes)


def test_emcy_stops_safely_in_the_same_cycle(rig):
    r = rig()
    k_fault = 200
    pump = r.pumped.pump

    def pump_with_fault(periods=1):
        pump(periods)
        if r.drive_set.sync_index == k_fault + 1 + r.hal.startup_cycles:
            r.drive_set.inject_fault(2, 0x4210, why="over-temperature")  # CiA 301: temperature

    r.pumped.pump = pump_with_fault
    result = r.run(1000)
    assert result.reason is StopReason.SAFE_STOP
    assert result.last_cycle == k_fault
    assert "node 2 EMCY 0x4210, error register 0x81" in result.detail
    assert r.drive_set.nodes[0].state is S.FAULT
    assert r.drive_set.nodes[1].fault_code == 0  # node 3 was disabled, then shut down: no fault
    assert r.drive_set.nodes[1].state is S.READY_TO_SWITCH_ON


def _inject_in_window(r, frames_at: dict[int, list]):
    """Send frames from the attacker right after the drives answered SYNC of loop cycle k."""
    pump = r.pumped.pump

    def pump_and_inject(periods=1):
        pump(periods)
        if not r.hal.running:
            return
        k = r.drive_set.sync_index - r.hal.startup_cycles - 1
        for f in frames_at.get(k, []):
            r.attacker.send(f)

    r.pumped.pump = pump_and_inject


@pytest.mark.parametrize("what,frame,detail", [
    ("statusword", can.Message(arbitration_id=0x183, data=p.encode_tpdo(3, 0, 0x0001, 0)[1],
                               is_extended_id=False),
     "malformed frame sequence: node 3 statusword 0x0001 is no CiA 402 state"),
    ("position jump", can.Message(arbitration_id=0x183, data=p.encode_tpdo(3, 10**6, 0x1237, 0)[1],
                                  is_extended_id=False),
     "malformed frame sequence: node 3 position jumped"),
    ("foreign SYNC", can.Message(arbitration_id=0x080, data=b"\x07", is_extended_id=False),
     "malformed frame sequence: SYNC frame 0x080 not sent by this controller"),
    ("foreign RPDO", can.Message(arbitration_id=0x202, data=p.encode_rpdo(2, 0x0F, 33, 0)[1],
                                 is_extended_id=False),
     "malformed frame sequence: RPDO1 frame 0x202 not sent by this controller"),
    ("heartbeat state", can.Message(arbitration_id=0x702, data=b"\x33", is_extended_id=False),
     "malformed frame sequence: node 2 heartbeat: undefined NMT state 0x33"),
])
def test_malformed_frame_sequences_stop_safely(rig, what, frame, detail):
    r = rig()
    _inject_in_window(r, {150: [frame]})
    result = r.run(400)
    assert result.reason is StopReason.SAFE_STOP
    assert result.last_cycle - 150 <= 2  # within 3 cycles (here: the very cycle)
    assert detail in result.detail


def test_unknown_ids_wrong_lengths_and_error_frames_are_counted_and_ignored(lcfg, rig):
    clean = rig()
    clean_result = clean.run(600)
    r = rig()
    rng = random.Random(6)
    ours = {p.tpdo1_id(n) for n in (2, 3)} | {p.emcy_id(n) for n in (2, 3)} \
        | {p.heartbeat_id(n) for n in (2, 3)}
    expect = {"unknown": 0, "bad_length": 0, "bus_errors": 0}
    plan: dict[int, list] = {}
    for k in range(10, 590, 3):
        frames = []
        for _ in range(3):
            x = rng.random()
            if x < 0.35:  # an id of nobody we know (11-bit, extended, or a remote frame)
                cob = rng.choice([0x123, 0x181, 0x204, 0x384, 0x701, 0x7FF])
                frames.append(can.Message(arbitration_id=cob, data=bytes(rng.randrange(9)),
                                          is_extended_id=False))
                frames.append(can.Message(arbitration_id=0x1ABCDE, data=b"\x01", is_extended_id=True))
                frames.append(can.Message(arbitration_id=0x183, is_remote_frame=True, dlc=8,
                                          is_extended_id=False))
                expect["unknown"] += 3
            elif x < 0.8:  # one of our drive-side ids with a length the protocol does not define
                cob = rng.choice(sorted(ours))
                good = 1 if cob >= 0x700 else 8
                n = rng.choice([d for d in range(9) if d != good])
                frames.append(can.Message(arbitration_id=cob, data=bytes(n), is_extended_id=False))
                expect["bad_length"] += 1
            else:
                frames.append(can.Message(is_error_frame=True, arbitration_id=0x20000004,
                                          data=bytes(8)))
                expect["bus_errors"] += 1
        plan[k] = frames
    _inject_in_window(r, plan)
    result = r.run(600)
    assert result.reason is StopReason.COMPLETED
    got = {k: r.hal.counters[k] for k in expect}
    assert got == expect
    cols = _non_timing(r.loop.layout)
    assert np.array_equal(r.loop.sink.view()[:, cols], clean.loop.sink.view()[:, cols], equal_nan=True)
    assert clean_result.reason is StopReason.COMPLETED
    assert r.hal.counters["missed_tpdo"] == 0


def _random_frame(rng: random.Random) -> can.Message:
    ours = [0x000, 0x080, 0x082, 0x083, 0x182, 0x183, 0x202, 0x203, 0x702, 0x703]
    x = rng.random()
    if x < 0.03:
        return can.Message(is_error_frame=True, arbitration_id=rng.randrange(1 << 29),
                           data=bytes(rng.randrange(256) for _ in range(8)))
    if x < 0.08:
        return can.Message(arbitration_id=rng.randrange(1 << 29), is_extended_id=True,
                           data=bytes(rng.randrange(256) for _ in range(rng.randrange(9))))
    if x < 0.1:
        return can.Message(arbitration_id=rng.choice(ours), is_remote_frame=True,
                           dlc=rng.randrange(9), is_extended_id=False)
    cob = rng.choice(ours) if x < 0.6 else rng.randrange(0x800)
    n = rng.randrange(9)
    return can.Message(arbitration_id=cob, is_extended_id=False,
                       data=bytes(rng.randrange(256) for _ in range(n)))


def _check_wire_torques(r, limits, result):
    """Every RPDO the controller sent: finite, within the limits; a safe stop ends with zeros."""
    rpdos = [(m.arbitration_id, p.decode_rpdo(bytes(m.data))) for m in r.sent
             if m.arbitration_id in (p.rpdo1_id(2), p.rpdo1_id(3))]
    assert len(rpdos) >= 2 * (result.cycles + 1)
    for cob, rec in rpdos:
        limit = limits[0] if cob == p.rpdo1_id(2) else limits[1]
        assert abs(rec.torque_permille) <= WIRE.to_permille(limit)
    if result.reason is StopReason.SAFE_STOP:
        tail = [rec for cob, rec in rpdos if rec.controlword != Cw.SHUTDOWN][-2:]
        assert [(t.controlword, t.torque_permille) for t in tail] == [(Cw.DISABLE_OPERATION, 0)] * 2


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_burst_of_10000_random_frames_never_crashes_nor_sends_a_bad_torque(rig, lcfg, seed):
    rng = random.Random(seed)
    r = rig()
    burst = [_random_frame(rng) for _ in range(10_000)]
    _inject_in_window(r, {100: burst})  # all at once, inside the TPDO window of cycle 100
    result = r.run(400)
    assert result.reason in (StopReason.COMPLETED, StopReason.SAFE_STOP), result.detail
    assert result.last_cycle >= 100
    if result.reason is StopReason.SAFE_STOP:
        assert result.detail and result.last_cycle <= 102
    _check_wire_torques(r, lcfg.control.torque_limit_nm, result)
    # Both sides took in the whole burst (and counted what they ignored).
    assert r.drive_set.counters["rx"] >= 10_000 and r.hal.counters["rx"] >= 10_000
    c = r.hal.counters
    assert c["unknown"] + c["bad_length"] + c["bus_errors"] > 5_000


@pytest.mark.parametrize("seed", [4, 5])
def test_random_frames_spread_over_cycles(rig, lcfg, seed):
    rng = random.Random(seed)
    r = rig()
    frames = [_random_frame(rng) for _ in range(10_000)]
    # 20 frames per cycle, half queued before the cycle's SYNC, half inside its TPDO window;
    # a safe stop ends the loop early (the drives fault on the first random RPDO or SYNC).
    _inject_in_window(r, {k: frames[20 * k + 10: 20 * k + 20] for k in range(500)})
    read = r.hal._read
    cycle = [0]

    def read_after_burst():
        k = cycle[0]
        cycle[0] += 1
        for f in frames[20 * k: 20 * k + 10]:
            r.attacker.send(f)
        return read()

    r.hal._read = read_after_burst
    result = r.run(500)
    assert result.reason in (StopReason.COMPLETED, StopReason.SAFE_STOP), result.detail
    _check_wire_torques(r, lcfg.control.torque_limit_nm, result)


def test_lost_heartbeat_is_a_lost_drive(lcfg, rig):
    drives = tuple(dataclasses.replace(d, heartbeat_consumer_ms=250) for d in lcfg.bus.drives)
    cfg = dataclasses.replace(lcfg, bus=dataclasses.replace(lcfg.bus, drives=drives))
    r = rig(cfg=cfg)
    send = r.drive_set.send
    last_heard = [None]

    def no_heartbeats_after_cycle_150(frame):
        if frame[0] == p.heartbeat_id(2):
            if r.drive_set.sync_index > 150:
                return
            last_heard[0] = r.pumped.now_s
        send(frame)

    r.drive_set.send = no_heartbeats_after_cycle_150
    read = r.hal._read
    times = []
    r.hal._read = lambda: (times.append(r.pumped.now_s), read())[1]
    result = r.run(2000)
    assert result.reason is StopReason.SAFE_STOP
    assert "node 2: no heartbeat for" in result.detail
    # Bus time at the stopping read (times[-1] is just before its SYNC): past the timeout by
    # at most one period.
    silent = times[-1] + 1e-3 - last_heard[0]
    assert 0.25 < silent <= 0.25 + 1e-3 + 1e-9


def test_a_drive_leaving_operational_is_seen(rig):
    r = rig()
    _inject_in_window(r, {100: [can.Message(arbitration_id=0, data=bytes(
        p.encode_nmt(NmtCommand.ENTER_PRE_OPERATIONAL, 3)[1]), is_extended_id=False)]})
    result = r.run(400)
    assert result.reason is StopReason.SAFE_STOP
    assert result.last_cycle <= 102
    assert "NMT frame 0x000 not sent by this controller" in result.detail


class FailingSendBus(can.BusABC):
    """A bus whose transmit path fails after ``good`` frames (bus-off, interface down)."""

    def __init__(self, inner: can.BusABC, good: int):
        self.inner, self.good = inner, good
        self.channel_info = "failing"
        super().__init__(channel=None)

    def send(self, msg, timeout=None):
        if self.good <= 0:
            raise can.CanOperationError("Transmit buffer full [Error Code 105]")
        self.good -= 1
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout):
        return self.inner._recv_internal(timeout)

    def shutdown(self):
        self.inner.shutdown()
        super().shutdown()


def test_send_errors_are_counted_and_end_in_a_lost_drive(lcfg, rig):
    r = rig()
    r.hal.bus = FailingSendBus(r.ctrl_bus, good=2 + 3 * 5 + 3 * 100)
    result = r.run(400)
    assert result.reason is StopReason.SAFE_STOP
    assert "no TPDO for 3 cycles (SYNC not sent: bus error)" in result.detail
    assert r.hal.counters["tx_errors"] > 0
    assert any("send failed" in line for line in r.log)


def test_stop_shuts_the_drives_down_and_ends_their_pdos(rig):
    r = rig()
    r.hal.start()
    r.hal.read()
    r.hal.write(Command((1.0, -1.0)))
    r.sniffed()
    r.hal.stop()
    frames = _decode(r.sniffed())
    ctrl = [(k, n, rec) for k, n, rec in frames if k in ("NMT", "SYNC", "RPDO1")]
    assert [(k, getattr(rec, "controlword", None)) for k, n, rec in ctrl] == [
        ("RPDO1", Cw.SHUTDOWN), ("RPDO1", Cw.SHUTDOWN), ("SYNC", None), ("NMT", None), ("NMT", None)]
    assert r.hal.final_states == {2: S.READY_TO_SWITCH_ON, 3: S.READY_TO_SWITCH_ON}
    assert all(d.nmt is p.NmtState.PRE_OPERATIONAL for d in r.drive_set.nodes)


def test_stop_reads_back_until_the_disable_timeout_when_a_drive_stays_enabled(lcfg, rig):
    timeout_s = 0.6
    r = rig(bus_cfg=dataclasses.replace(lcfg.bus, disable_timeout_s=timeout_s),
            spec=DriveSpec(rpdo_timeout_syncs=10_000))  # no RPDO watchdog fault meanwhile
    r.hal.start()
    r.hal.read()
    stuck = r.drive_set.nodes[1]
    real_on_rpdo = r.drive_set._on_rpdo

    def ignore_disabling(d, data):  # node 3 takes every command as "enable operation"
        if d is stuck:
            rec = p.decode_rpdo(data)
            data = p.encode_rpdo(d.node, Cw.ENABLE_OPERATION, 0, rec.sync_counter)[1]
        real_on_rpdo(d, data)

    r.drive_set._on_rpdo = ignore_disabling
    t0_s = r.pumped.now_s
    r.sniffed()
    r.hal.stop()
    took_s = r.pumped.now_s - t0_s    # in-process drives: the bus's virtual time
    syncs = [m for m in r.sniffed() if m.arbitration_id == 0x080]
    # SYNC after SYNC until the timeout has passed: not one, not forever.
    assert len(syncs) - round(timeout_s * lcfg.timing.rate_hz) in (0, 1)
    assert timeout_s <= took_s <= timeout_s + 2 / lcfg.timing.rate_hz
    assert r.hal.final_states == {2: S.READY_TO_SWITCH_ON, 3: S.OPERATION_ENABLED}
    assert "node 3 OPERATION_ENABLED" in r.hal.describe_final_states()


def test_factory_in_process_and_on_a_given_bus(lcfg):
    model = nominal_model(lcfg)
    plant = build_plant(lcfg, load_scenario("nominal"), model)
    hal = in_process_can_backend(cfg=lcfg, plant=plant, rad_per_count=rad_per_count(lcfg, model))
    with hal:
        m = hal.read()
        assert m.status is DriveStatus.ENABLED and m.true_position_rad == tuple(plant.q)
    channel = f"test-{uuid.uuid4().hex}"
    bus = can.Bus(interface="virtual", channel=channel)
    given = create_can_backend(cfg=lcfg, bus=bus, rad_per_count=rad_per_count(lcfg, model))
    assert given.drives is None and given.owns_bus is False
    bus.shutdown()


def _delay_tpdos(r, cycles):
    """TPDOs of the loop cycles in ``cycles`` arrive after their window, before the next SYNC."""
    held = []
    send = r.drive_set.send

    def hold(frame):
        k = r.drive_set.sync_index - r.hal.startup_cycles - 1
        if r.hal.running and frame[0] in (p.tpdo1_id(2), p.tpdo1_id(3)) and k in cycles:
            held.append(frame)
        else:
            send(frame)

    r.drive_set.send = hold
    write = r.hal._write

    def write_then_release(command):
        write(command)
        while held:
            send(held.pop(0))

    r.hal._write = write_then_release


@pytest.mark.parametrize("late", [1, 2, 3])
def test_late_tpdos_are_used_but_count_as_stale(rig, late):
    r = rig()  # stale_tpdo_cycles = 2
    k = 600  # the arm moves a count or more per cycle here: held and late values differ
    sent_counts = {}
    send = r.drive_set.send

    def spy(frame):
        if frame[0] == p.tpdo1_id(2) and r.hal.running:
            sent_counts[r.drive_set.sync_index - r.hal.startup_cycles - 1] = \
                p.decode_tpdo(frame[1]).position_counts
        send(frame)

    r.drive_set.send = spy
    _delay_tpdos(r, range(k, k + late))
    result = r.run(800)
    counts2 = r.loop.layout.col(r.loop.sink.view(), "counts2")
    # Cycle k has no TPDO in its window (the last values stand in); cycle k+1 uses the
    # late answer to cycle k's SYNC, not the older values.
    assert sent_counts[k] != sent_counts[k - 1]
    assert counts2[k] == sent_counts[k - 1] and counts2[k + 1] == sent_counts[k]
    if late <= 2:
        assert result.reason is StopReason.COMPLETED
        assert r.hal.counters["late_tpdo"] == 2 * late
        assert counts2[k + 2 + late] == sent_counts[k + 2 + late]  # fresh again
    else:
        # Cycles k, k+1, k+2 without a fresh TPDO: the third is one too many. Not a silent
        # drive (k+1 and k+2 brought late ones): the stale rule, which says so.
        assert result.reason is StopReason.SAFE_STOP and result.last_cycle == k + 2
        assert result.detail == ("drive status lost: node 2: no TPDO in time for 3 cycles (late or "
                                 "missing); node 3: no TPDO in time for 3 cycles (late or missing)")


@pytest.mark.parametrize("stale,late,stops", [(15, 1, False), (15, 12, False), (15, 16, True),
                                              (2, 1, False)])
def test_late_tpdos_are_not_a_silent_drive(lcfg, rig, stale, late, stops):
    """A drive that answers, if late, is there: only the stale limit applies to it, however
    small silent_tpdo_cycles (2). The VM suite tolerates 15 late cycles this way."""
    cfg = dataclasses.replace(lcfg, bus=dataclasses.replace(lcfg.bus, stale_tpdo_cycles=stale))
    r = rig(cfg=cfg)
    _delay_tpdos(r, range(100, 100 + late))
    result = r.run(300)
    if stops:
        assert result.reason is StopReason.SAFE_STOP and result.last_cycle == 100 + stale
        assert "node 2: no TPDO in time for 16 cycles (late or missing)" in result.detail
    else:
        assert result.reason is StopReason.COMPLETED, result.detail
        assert r.hal.counters["late_tpdo"] == 2 * late
        assert r.hal.counters["missed_tpdo"] == 2 * late


@pytest.mark.parametrize("cycle,stops", [(0, False), (50, True)])
def test_switched_on_right_after_start_up_is_stale_not_disabled(rig, cycle, stops):
    r = rig()
    counts = {}
    send = r.drive_set.send

    def spy(frame):
        if frame[0] in (p.tpdo1_id(2), p.tpdo1_id(3)):
            counts[frame[0]] = p.decode_tpdo(frame[1]).position_counts
        send(frame)

    r.drive_set.send = spy
    sw = cia402.statusword_for(S.SWITCHED_ON, p.Statusword.REMOTE | p.Statusword.VOLTAGE_ENABLED)

    class Late(dict):  # frames built when due, from the positions the drives just sent
        def get(self, k, default=None):
            if k != cycle:
                return default
            return [can.Message(arbitration_id=cob, is_extended_id=False,
                                data=p.encode_tpdo(cob - 0x180, counts[cob], sw, 0)[1])
                    for cob in (p.tpdo1_id(2), p.tpdo1_id(3))]

    _inject_in_window(r, Late())
    result = r.run(200)
    if stops:
        assert result.reason is StopReason.SAFE_STOP and result.last_cycle == cycle
        assert "node 2 SWITCHED_ON" in result.detail
    else:
        assert result.reason is StopReason.COMPLETED
        assert r.hal.counters["missed_tpdo"] == 2


def test_frame_sink_sees_every_frame_sent_and_received(rig):
    class Sink:
        def __init__(self):
            self.frames = []

        def put_frame(self, stamp_ns, can_id, data, *, rx, extended=False, error=False, remote=False):
            self.frames.append((rx, can_id, bytes(data)))

    r = rig()
    sink = Sink()
    r.hal.frame_sink = sink
    result = r.run(50)
    assert result.reason is StopReason.COMPLETED
    tx = [(cob, data) for rx, cob, data in sink.frames if not rx]
    assert tx == [(m.arbitration_id, bytes(m.data)) for m in r.sent]
    rx = [cob for is_rx, cob, _ in sink.frames if is_rx]
    assert rx.count(p.tpdo1_id(2)) == rx.count(p.tpdo1_id(3)) == 50 + r.hal.startup_cycles + 1


def test_skipped_releases_move_the_in_process_drives_as_many_periods(lcfg):
    # A wall-clock run that misses releases (a scripted clock skips some) on the in-process
    # CAN drives: each SYNC after missed ones moves the arm by the periods that passed, and
    # the sample says how many it spans, as the in-process sim backend does under the same
    # clock. Before, the drives stepped one period per SYNC: the reference ran ahead of the
    # arm by every skipped period (7 mrad and more on paper-fault after 37 misses).
    from tests.clocks import LateWakeClock

    sc = load_scenario("nominal")
    period = lcfg.timing.period_ns
    runs = {be: run_sim(lcfg, sc, backend=be, duration_s=2.0, clock=LateWakeClock(period, 97)) for be in ("sim", "can")}
    lay = runs["can"].loop.layout
    spans = {be: lay.col(r.rows, "sample_periods") for be, r in runs.items()}
    assert spans["can"].max() >= 2 and (spans["can"] == spans["sim"]).all()
    # The plant's time at each sample is the release's, on both: as many periods as releases.
    t_s = {be: lay.col(r.rows, "t_s") for be, r in runs.items()}
    stamps = {be: lay.col(r.rows, "stamp_ns") / 1e9 for be, r in runs.items()}
    for be in runs:
        assert np.allclose(stamps[be] - stamps[be][0], t_s[be] - t_s[be][0], atol=1e-9), be
    a, b = (sim_report(r) for r in runs.values())
    tol = np.asarray(lcfg.control.tolerance_rad)
    assert np.all(np.abs(np.subtract(a["max_abs_error_rad"], b["max_abs_error_rad"])) < 0.05 * tol)


def test_a_long_stall_on_the_bus_is_no_implausible_position_jump(lcfg):
    # After a 12-period stall at the time-optimal path's speed the arm moved ~30 mrad in one
    # SYNC: plausible for 12 periods, not for one (the check spans the periods the SYNC did).
    from rtcore.cli.wiring import planned_trajectory
    from tests.clocks import StallClock

    sc = load_scenario("paper-fault")
    traj, kp, kv = planned_trajectory(lcfg, sc)
    speed = np.abs(traj.qd).max(axis=1)
    k_fast = 3000 + int(np.argmax([speed[traj.index(3000 + i)] for i in range(700)]))
    run = run_sim(lcfg, sc, trajectory=traj, kp=kp, kv=kv, duration_s=k_fast / 1000 + 0.5, backend="can",
                  clock=StallClock(lcfg.timing.period_ns, [k_fast], 12.3))
    assert run.loop.executive.stats.skipped_periods >= 11
    assert run.result.reason.value == "completed", run.result.detail
