"""SYNC without counter (CiA 301 with 0x1019 = 0: no data byte), as canopen's SyncProducer
sends it, against the drive emulation: scripted conversations with the receiver's time (the
``Drives`` helper of test_can_daemons.py), golden bytes, and canopen's own SyncProducer and
NMT master on python-can's ``virtual`` bus, pumped by hand and then as its periodic task
against sim-plant's serve loop. The VM suite sends the same on vcan0 (canopen_sync).
"""

from __future__ import annotations

import time
import uuid

import can
import pytest
from rtcore.drivers.can import cia402
from rtcore.drivers.can import protocol as p
from rtcore.drivers.can.cia402 import DriveState as S
from rtcore.drivers.can.protocol import Command as Cw
from rtcore.drivers.can.protocol import EmcyCode, NmtCommand
from rtcore.sim_plant.drive import DriveSpec

from tests.test_can_daemons import (
    WIRE,
    Drives,
    PlantThread,
    _daemon_config,
    _run_script,
    _torque_script,
)


@pytest.fixture
def channel():
    return f"sync-{uuid.uuid4().hex}"


def _bare_script(d: Drives, cycles: int):
    """_run_script with SYNCs without counter and RPDOs echoing 0, every frame kept."""
    counts, frames = [], []
    for k in range(cycles):
        d.bare_sync()
        out = d.take()
        frames += out
        counts.append(tuple(rec.position_counts for kind, n, rec in out if kind == "TPDO1"))
        t2, t3 = _torque_script(k)
        d.rpdo(2, Cw.ENABLE_OPERATION, t2)
        d.rpdo(3, Cw.ENABLE_OPERATION, t3)
        frames += d.take()
    return counts, (tuple(d.plant.q), tuple(d.plant.qd), d.plant.t_s), frames


def test_sync_without_counter_is_a_sync():
    """canopen's SyncProducer sends SYNC with 0 data bytes (CiA 301, 0x1019 = 0). Oracle: the
    same script with counted SYNCs: the same TPDOs, the same plant, and no EMCY."""
    counted = Drives()
    counted.enable(confirm=False)
    counts, state = _run_script(counted, 200, None)
    bare = Drives()
    for n in (2, 3):
        bare.feed(p.encode_nmt(NmtCommand.START, n))
    for cw in (Cw.SHUTDOWN, Cw.SWITCH_ON, Cw.ENABLE_OPERATION):  # the enable sequence, bare
        bare.bare_sync()
        for n in (2, 3):
            bare.rpdo(n, cw)
    assert all(k != "EMCY" for k, n, rec in bare.take())
    bare_counts, bare_state, frames = _bare_script(bare, 200)
    assert (bare_counts, bare_state) == (counts, state)
    assert [k for k, n, rec in frames if k != "TPDO1"] == []  # no EMCY, nothing else
    c = bare.ds.counters
    assert c["sync"] == c["sync_no_counter"] == 203 and c["bad_length"] == 0
    assert c["stale_rpdo"] == 0 and c["missed_syncs"] == 0


def test_sync_without_counter_golden_conversation():
    """Bytes on the wire: 080# (no data) answered by both TPDO1s, as 080#01 is."""
    d = Drives()
    d.enable()
    d.out.clear()
    d.feed((0x080, b""))
    wire = [f"{cob:03X}#{data.hex().upper()}" for cob, data in d.out]
    assert [w[:4] for w in wire] == ["182#", "183#"] and all(len(w) == 4 + 16 for w in wire)
    assert [p.decode_tpdo(data).statusword for cob, data in d.out] == [0x1237, 0x1237]
    d.out.clear()
    d.feed((0x080, bytes([7])))  # the counted form right after: no gap is judged across forms
    assert [cob for cob, data in d.out] == [0x182, 0x183]


@pytest.mark.parametrize("length", range(2, 9))
def test_sync_of_another_length_is_still_an_error(length):
    d = Drives()
    d.enable()
    d.feed((p.SYNC_ID, bytes(length)))
    assert [(k, n, rec.error_code) for k, n, rec in d.take()] == [
        ("EMCY", 2, EmcyCode.SYNC_LENGTH), ("EMCY", 3, EmcyCode.SYNC_LENGTH)]
    assert d.ds.counters["bad_length"] == 1 and d.ds.counters["sync_no_counter"] == 0


def test_counter_checks_and_rpdo_echo_around_a_sync_without_counter():
    d = Drives()
    d.enable()
    d.sync(counter=5)
    d.bare_sync()
    d.rpdo(2, Cw.ENABLE_OPERATION, 1.0, echo=5)  # echoes a counter, the last SYNC had none
    assert d.ds.counters["stale_rpdo"] == 1
    d.rpdo(2, Cw.ENABLE_OPERATION, 1.0)  # echo 0: fresh
    assert d.ds.nodes[0].target_torque_nm == WIRE.to_nm(WIRE.to_permille(1.0))
    d.rpdo(3, Cw.ENABLE_OPERATION, 0.0)
    d.sync(counter=9)  # 5 -> (none) -> 9: no gap judged across the change of form
    d.rpdo(2, Cw.ENABLE_OPERATION, 1.0)
    d.rpdo(3, Cw.ENABLE_OPERATION, 0.0)
    d.sync(counter=10)
    assert [k for k, n, rec in d.take() if k == "EMCY"] == []
    d.sync(counter=14)  # 10 -> 14: three lost between two counted SYNCs: the fault is back
    assert [(k, n, rec.error_code) for k, n, rec in d.take() if k == "EMCY"] == [
        ("EMCY", 2, EmcyCode.SYNC_CONTROLLER), ("EMCY", 3, EmcyCode.SYNC_CONTROLLER)]


def test_sync_timeout_watches_syncs_without_counter_too():
    d = Drives(spec=DriveSpec(sync_timeout_s=0.05, heartbeat_period_s=10.0))
    for n in (2, 3):
        d.feed(p.encode_nmt(NmtCommand.START, n))
    d.bare_sync()
    d.take()
    d.ds.tick(d.t + 0.049)
    assert d.take() == []
    d.ds.tick(d.t + 0.051)
    assert [(k, n, rec.error_code) for k, n, rec in d.take()] == [
        ("EMCY", 2, EmcyCode.SYNC_CONTROLLER), ("EMCY", 3, EmcyCode.SYNC_CONTROLLER)]


def test_canopen_sync_producer_drives_the_simulated_drives():
    """canopen's own SyncProducer and NMT master (not our codec) against the drive emulation,
    on python-can's virtual bus, pumped by hand: deterministic."""
    canopen = pytest.importorskip("canopen")
    from rtcore.sim_plant.drive import InProcessDrives

    channel = f"canopen-{uuid.uuid4().hex}"
    drives = Drives()
    pumped = InProcessDrives(drives.ds, can.Bus(interface="virtual", channel=channel), 1e-3)
    sniffer = can.Bus(interface="virtual", channel=channel)
    network = canopen.Network()
    network.bus = can.Bus(interface="virtual", channel=channel)  # no notifier thread: lockstep

    def step():
        pumped.pump()
        out = []
        while (m := sniffer.recv(0)) is not None:
            out.append(m)
        return out

    def tpdos(frames):
        return {m.arbitration_id - 0x180: p.decode_tpdo(bytes(m.data)) for m in frames
                if 0x181 <= m.arbitration_id <= 0x1FF}

    try:
        network.nmt.send_command(0x01)  # NMT start, all nodes
        step()
        for cw in (Cw.SHUTDOWN, Cw.SWITCH_ON, Cw.ENABLE_OPERATION, Cw.ENABLE_OPERATION):
            network.sync.transmit()  # SyncProducer: no counter given, no data byte
            frames = step()
            assert [bytes(m.data) for m in frames if m.arbitration_id == 0x080] == [b""]
            assert set(tpdos(frames)) == {2, 3}
            for n in (2, 3):
                network.send_message(0x200 + n, p.encode_rpdo(n, cw, 0, 0)[1])
            step()
        t0 = drives.plant.t_s
        for k in range(20):
            network.sync.transmit()
            frames = step()
            states = {n: cia402.state_from_statusword(rec.statusword) for n, rec in tpdos(frames).items()}
            assert states == {2: S.OPERATION_ENABLED, 3: S.OPERATION_ENABLED}
            for n in (2, 3):
                network.send_message(0x200 + n, p.encode_rpdo(n, Cw.ENABLE_OPERATION, 0, 0)[1])
            assert [m for m in frames if 0x081 <= m.arbitration_id <= 0x0FF] == []  # no EMCY
        assert drives.plant.t_s == pytest.approx(t0 + 20e-3)  # the arm stepped once per SYNC
        network.sync.transmit(7)  # with a counter: the one-byte form, accepted alike
        frames = step()
        assert [bytes(m.data) for m in frames if m.arbitration_id == 0x080] == [b"\x07"]
        assert set(tpdos(frames)) == {2, 3}
        c = drives.ds.counters
        assert c["sync"] == 25 and c["sync_no_counter"] == 24 and c["emcy_sent"] == 0
    finally:
        for b in (network.bus, sniffer, pumped.bus):
            b.shutdown()


def test_canopen_periodic_sync_producer_against_sim_plant_serve(tmp_path, channel):
    """canopen's SyncProducer.start (its periodic task, a thread of python-can's) against
    sim-plant's serve loop in a thread: every SYNC answered by both drives, no EMCY. Outcomes
    only, never timing."""
    canopen = pytest.importorskip("canopen")
    cfg = _daemon_config(tmp_path)
    plant = PlantThread(cfg, channel)
    network = canopen.Network()
    got: dict[int, int] = {}

    def count(can_id, data, timestamp):
        got[can_id] = got.get(can_id, 0) + 1

    for cob in (0x182, 0x183, 0x082, 0x083):
        network.subscribe(cob, count)
    network.connect(interface="virtual", channel=channel)
    try:
        network.nmt.send_command(0x01)
        time.sleep(0.1)
        network.sync.start(0.01)
        time.sleep(0.5)
        network.nmt.send_command(0x80)  # pre-operational first: no SYNC watchdog left armed
        network.sync.stop()
        time.sleep(0.2)
    finally:
        network.disconnect()
        plant.stop()
    c = plant.drives.counters
    assert c["sync"] >= 10 and c["sync_no_counter"] == c["sync"]
    assert got.get(0x182) == got.get(0x183) >= 10
    assert got.get(0x182) <= c["sync"]  # each SYNC in OPERATIONAL answered, nothing more
    assert 0x082 not in got and 0x083 not in got and c["emcy_sent"] == 0
    assert c["bad_length"] == 0 and plant.code == 0
