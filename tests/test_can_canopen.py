"""CANopen's slow path: the drive's EDS, sim-plant's SDO server, the controller's start-up SDO.

Oracles: canopen itself (its EDS parser, its SdoClient, a RemoteNode / BaseNode402 master that
knows nothing of rtcore: tests/vm/guest_canopen_master.py), CiA 301's abort codes, and the
drive's own live state (a TPDO says what an SDO read of the same object must say). Lockstep
where the drives are pumped by hand; the master conversation runs sim-plant's serve loop in a
thread on python-can's virtual bus (outcomes only, never timing).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import uuid
import warnings

import can
import canopen
import pytest
from canopen.sdo import SdoAbortedError
from rtcore.drivers.can import cia402
from rtcore.drivers.can import protocol as p
from rtcore.drivers.can.cia402 import DriveState as S
from rtcore.drivers.can.protocol import Command as Cw
from rtcore.drivers.can.sdo import DRIVE_EDS, DriveConfigError, SdoTransport
from rtcore.sim_plant.drive import DriveSpec

from rtcore.cli.wiring import rad_per_count
from tests import test_can_backend
from tests.test_can_daemons import WIRE, Drives, PlantThread, _daemon_config, _run_daemon
from tests.vm.guest_canopen_master import TORQUE_PERMILLE, converse

# test_can_backend's lockstep rig: the shipped config without optional tasks, controller and
# in-process drives on one private virtual channel, and a sniffer.
Rig, lcfg, rig = test_can_backend.Rig, test_can_backend.lcfg, test_can_backend.rig

ABORT_READ_ONLY, ABORT_NO_OBJECT = 0x06010002, 0x06020000
ABORT_VALUE_RANGE, ABORT_DEVICE_STATE, ABORT_CANNOT_MAP = 0x06090030, 0x08000022, 0x06040041


# --------------------------------------------------------------------------------------------
# The EDS


def test_eds_loads_without_warnings(caplog):
    caplog.set_level(logging.DEBUG, logger="canopen")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        od = canopen.import_od(str(DRIVE_EDS), 2)
    assert [r for r in caplog.records if r.levelno >= logging.WARNING] == []
    for index in (0x1000, 0x1001, 0x1005, 0x1014, 0x1017, 0x1018, 0x1019, 0x1400, 0x1600, 0x1800,
                  0x1A00, 0x2001, 0x6040, 0x6041, 0x6060, 0x6061, 0x6064, 0x606C, 0x6071, 0x6072,
                  0x6076, 0x6077, 0x608F, 0x6091, 0x6502):
        assert index in od, hex(index)
    assert od[0x1014].default == 0x82 and od[0x1400][1].default == 0x202 and od[0x1800][1].default == 0x182
    assert od[0x1000].default & 0xFFFF == 402
    # the EDS's default mapping is the frame layout protocol.py encodes
    assert [od[0x1600][k].default for k in range(1, 4)] == list(p.RPDO1_MAPPING)
    assert [od[0x1A00][k].default for k in range(1, 4)] == list(p.TPDO1_MAPPING)


# --------------------------------------------------------------------------------------------
# sim-plant's SDO server, lockstep: canopen's SdoClient over SdoTransport, the drives fed by hand


def _client(d: Drives, node: int):
    def send(frame):
        d.feed(frame)
        return True

    def receive(timeout_s):
        while d.out:
            cob, data = d.out.pop(0)
            if cob == 0x580 + node:
                return can.Message(arbitration_id=cob, data=data, is_extended_id=False)
        return None

    return SdoTransport(send, receive, lambda msg: None, timeout_s=0.1, pump=lambda: None).client(node)


def _tpdo(d: Drives, node: int):
    return {n: rec for k, n, rec in d.take() if k == "TPDO1"}[node]


def test_sdo_reads_answer_from_the_live_state():
    d = Drives()
    d.enable()
    d.rpdo(2, Cw.ENABLE_OPERATION, 9.0)
    d.rpdo(3, Cw.ENABLE_OPERATION, -6.0)
    d.sync()
    d.sync()
    tpdo = _tpdo(d, 2)
    c = _client(d, 2)
    assert c[0x1000].raw == 0x00020192
    assert [c[0x1018][k].raw for k in (1, 2, 3, 4)] == [0, 0x52544344, 0x00010000, 2]  # serial = node
    assert c[0x6041].raw == tpdo.statusword == cia402.statusword_for(S.OPERATION_ENABLED, 0x1210)
    assert c[0x6064].raw == tpdo.position_counts
    assert c[0x6077].raw == tpdo.torque_permille == 300  # 9 N*m of 30
    assert c[0x6061].raw == c[0x6060].raw == 10
    assert c[0x6071].raw == 300 and c[0x6040].raw == Cw.ENABLE_OPERATION
    assert c[0x6076].raw == 30000 and c[0x6072].raw == 3000
    assert c[0x1017].raw == 100 and c[0x603F].raw == 0 and c[0x1001].raw == 0
    # encoder and gear: the plant's counts per joint revolution (1000 per motor rev x 107.815)
    counts = c[0x608F][1].raw / c[0x608F][2].raw * c[0x6091][1].raw / c[0x6091][2].raw
    assert counts == pytest.approx(2 * math.pi / d.plant.encoders[0].rad_per_count, rel=1e-12)
    assert (c[0x6091][1].raw, c[0x6091][2].raw) == (21563, 200)  # 107.815
    c3 = _client(d, 3)
    assert c3[0x6077].raw == -200 and c3[0x1018][4].raw == 3
    assert c3[0x606C].raw == round(d.plant.qd[1] / d.plant.encoders[1].rad_per_count)


@pytest.mark.parametrize("index,sub,value,code", [
    (0x6041, 0, 0, ABORT_READ_ONLY),        # statusword
    (0x1000, 0, 0, ABORT_READ_ONLY),        # device type
    (0x1018, 1, 5, ABORT_READ_ONLY),        # vendor id
    (0x6076, 0, 1, ABORT_READ_ONLY),        # rated torque
    (0x6060, 0, 8, ABORT_VALUE_RANGE),      # cyclic synchronous position: not supported
    (0x6072, 0, 3001, 0x06090031),          # beyond the plant's torque limit
    (0x1400, 1, 0x205, ABORT_VALUE_RANGE),  # another COB-ID
    (0x1800, 2, 255, ABORT_VALUE_RANGE),    # event-driven: only synchronous
    (0x1A00, 1, 0x60640020, ABORT_DEVICE_STATE),  # mapping a valid PDO: invalidate first
])
def test_sdo_writes_that_a_drive_refuses_get_the_cia301_abort_code(index, sub, value, code):
    d = Drives()
    c = _client(d, 2)
    var = c[index] if sub == 0 else c[index][sub]
    with pytest.raises(SdoAbortedError) as exc:
        var.raw = value
    assert exc.value.code == code


def test_sdo_to_an_object_the_drive_has_not():
    d = Drives()
    c = _client(d, 2)
    with pytest.raises(SdoAbortedError) as exc:
        c.upload(0x5000, 0)
    assert exc.value.code == ABORT_NO_OBJECT
    with pytest.raises(SdoAbortedError) as exc:
        c.upload(0x1018, 9)
    assert exc.value.code == 0x06090011  # no such sub-index


def test_no_sdo_while_stopped():
    d = Drives()
    d.feed(p.encode_nmt(p.NmtCommand.STOP, 2))
    d.out.clear()
    d.feed((0x602, bytes([0x40, 0x00, 0x10, 0, 0, 0, 0, 0])))
    assert d.out == [] and d.ds.counters["sdo"] == 0


def test_mode_of_operation_takes_effect():
    d = Drives(spec=DriveSpec(mode_at_power_on=0))
    c = _client(d, 2)
    assert c[0x6061].raw == 0
    d.enable(confirm=False)
    d.sync()
    assert d.states() == {2: S.SWITCHED_ON, 3: S.SWITCHED_ON}  # no mode: enable refused
    c[0x6060].raw = 10
    _client(d, 3)[0x6060].raw = 10
    assert c[0x6061].raw == 10
    for n in (2, 3):
        d.rpdo(n, Cw.ENABLE_OPERATION)
    d.sync()
    states = {n: rec for k, n, rec in d.take() if k == "TPDO1"}
    assert cia402.state_from_statusword(states[2].statusword) is S.OPERATION_ENABLED
    assert states[2].statusword & p.Statusword.DRIVE_FOLLOWS_COMMAND
    with pytest.raises(SdoAbortedError) as exc:
        c[0x6060].raw = 0  # not while enabled
    assert exc.value.code == ABORT_DEVICE_STATE


def test_pdo_remapping_takes_effect():
    """CiA 301's sequence by canopen's own PdoMap: TPDO1 = statusword + mode display, RPDO1 =
    controlword + target torque (no echo); the frames follow."""
    d = Drives()
    c = _client(d, 2)
    c[0x1800][1].raw = 0x182 | 0x80000000
    c[0x1A00][0].raw = 0
    with pytest.raises(SdoAbortedError) as exc:
        c[0x1A00][1].raw = 0x60760020  # rated torque: not mappable
    assert exc.value.code == ABORT_CANNOT_MAP
    c[0x1A00][1].raw = 0x60410010
    c[0x1A00][2].raw = 0x60610008
    c[0x1A00][0].raw = 2
    c[0x1800][1].raw = 0x182
    c[0x1400][1].raw = 0x202 | 0x80000000
    c[0x1600][0].raw = 0
    c[0x1600][3].raw = 0
    c[0x1600][0].raw = 2
    c[0x1400][1].raw = 0x202
    assert [c[0x1A00][k].raw for k in (0, 1, 2)] == [2, 0x60410010, 0x60610008]
    d.feed(p.encode_nmt(p.NmtCommand.START, 2))
    d.feed(p.encode_nmt(p.NmtCommand.START, 3))
    d.out.clear()
    d.sync()
    frames = dict(d.out)
    assert len(frames[0x182]) == 3 and frames[0x182][2] == 10 and len(frames[0x183]) == 8
    d.out.clear()
    d.feed(p.encode_rpdo(2, Cw.SHUTDOWN, 0, d.counter))  # rtcore's 5-byte RPDO: wrong length now
    assert [(cob, data[:2]) for cob, data in d.out] == [(0x082, b"\x10\x82")]  # EMCY 0x8210
    d.out.clear()
    d.feed(p.encode_rpdo(2, Cw.SHUTDOWN, 0, None))  # 4 bytes, as mapped
    assert d.out == [] and d.ds.nodes[0].state is S.READY_TO_SWITCH_ON
    # a reset of communication restores the power-on mapping
    d.feed(p.encode_nmt(p.NmtCommand.RESET_COMMUNICATION, 2))
    assert c[0x1A00][0].raw == 3 and c[0x1600][0].raw == 3


def test_heartbeat_producer_time_takes_effect():
    d = Drives()
    c = _client(d, 2)
    c[0x1017].raw = 250
    d.take()
    beats = []
    for k in range(1, 11):
        d.ds.tick(0.1 * k)
        beats += [(round(0.1 * k, 1), n) for kind, n, rec in d.take() if kind == "HEARTBEAT"]
    assert [t for t, n in beats if n == 2] == [0.3, 0.5, 0.8, 1.0]
    assert len([t for t, n in beats if n == 3]) == 10
    c[0x1017].raw = 0
    d.ds.tick(5.0)
    assert [n for kind, n, rec in d.take() if kind == "HEARTBEAT"] == [3]


# --------------------------------------------------------------------------------------------
# The controller's start-up configuration, in process (lockstep)


def _drives_cfg(lcfg, **changes):
    drives = tuple(dataclasses.replace(d, **changes) for d in lcfg.bus.drives)
    return dataclasses.replace(lcfg, bus=dataclasses.replace(lcfg.bus, drives=drives))


def test_startup_configures_the_drives_by_sdo_before_nmt_start(rig):
    r = rig(spec=DriveSpec(mode_at_power_on=0, pdo_at_power_on="cia402"))
    r.hal.start()
    sent = r.sent
    nmt = next(i for i, m in enumerate(sent) if m.arbitration_id == 0x000)
    sdo = [i for i, m in enumerate(sent) if m.arbitration_id in (0x602, 0x603)]
    assert sdo and max(sdo) < nmt  # every SDO request before NMT START
    for d in r.drive_set.nodes:
        assert d.mode == 10
        assert d.rpdo.entries[:d.rpdo.count] == list(p.RPDO1_MAPPING)
        assert d.tpdo.entries[:d.tpdo.count] == list(p.TPDO1_MAPPING)
        assert d.heartbeat_ms == 100
    assert [s.scale.rated_torque_nm for s in r.hal.setups] == [30.0, 30.0]
    assert any("node 3: vendor 0x0 product 0x52544344" in line and "(set)" in line for line in r.log)
    result = r.run(300)
    assert result.cycles == 300 and r.hal.counters["missed_tpdo"] == 0


def test_startup_refuses_a_drive_in_another_mode(lcfg, rig):
    r = rig(cfg=_drives_cfg(lcfg, mode_of_operation="check"), spec=DriveSpec(mode_at_power_on=0))
    with pytest.raises(DriveConfigError) as exc:
        r.hal.start()
    assert str(exc.value) == ("node 2: 0x6061 (Modes of operation display) is 0, expected 10 "
                              "(cyclic synchronous torque)")
    assert not any(m.arbitration_id == 0x000 and m.data[0] == 0x01 for m in r.sent)  # never started


def test_startup_refuses_a_drive_mapped_otherwise(lcfg, rig):
    r = rig(cfg=_drives_cfg(lcfg, pdo_mapping="check"), spec=DriveSpec(pdo_at_power_on="cia402"))
    with pytest.raises(DriveConfigError, match=r"^node 2: 0x1600:00 \(RPDO1 mapping parameter, number of mapped objects\) is 1, "
                                               r"expected 3 \(RPDO1: 3 objects\)$"):
        r.hal.start()


def test_startup_checks_and_accepts_a_drive_mapped_as_configured(lcfg, rig):
    r = rig(cfg=_drives_cfg(lcfg, pdo_mapping="check", mode_of_operation="check"))
    r.hal.start()
    assert all("(checked)" in s.summary for s in r.hal.setups)
    assert not any(m.arbitration_id in (0x602, 0x603) and m.data[0] & 0xE0 == 0x20
                   and m.data[1:3] != b"\x17\x10" for m in r.sent)  # no download but 0x1017


def test_a_drive_without_the_sync_echo_gets_4_byte_rpdos(lcfg, rig):
    r = rig(cfg=_drives_cfg(lcfg, sync_echo=False))
    result = r.run(200)
    assert result.cycles == 200
    rpdos = [m for m in r.sent if m.arbitration_id in (0x202, 0x203)]
    assert rpdos and all(len(m.data) == 4 for m in rpdos)
    pdo = r.drive_set.nodes[0].rpdo
    assert pdo.entries[:pdo.count] == list(p.RPDO1_MAPPING_NO_ECHO) and pdo.dlc == 4


@pytest.mark.parametrize("change,finer,message", [
    ({"vendor_id": 0x1234}, 1,
     "node 2: 0x1018:01 (Identity object, vendor-id) is 0x0, expected 0x1234 (bus.drives vendor_id)"),
    ({"rated_torque_mnm": 20000}, 1,
     "node 2: 0x6076 (Motor rated torque) is 30000, expected 20000 (bus.drives rated_torque_mnm)"),
    ({}, 2, ("node 2: 0x608F x 0x6091 (encoder increments 1000/1 motor rev, gear 21563:200) give 107815 "
             "counts per joint revolution, the controller expects 215630")),
])
def test_startup_refuses_what_the_controller_is_not_configured_for(lcfg, rig, change, finer, message):
    r = rig(cfg=_drives_cfg(lcfg, **change))
    r.hal.rad_per_count = (r.hal.rad_per_count[0] / finer, r.hal.rad_per_count[1])
    with pytest.raises(DriveConfigError) as exc:
        r.hal.start()
    assert str(exc.value).startswith(message)


def test_startup_refuses_a_drive_weaker_than_the_torque_limit(lcfg):
    cfg = dataclasses.replace(lcfg, control=dataclasses.replace(lcfg.control, torque_limit_nm=(100.0, 90.0)))
    r = Rig(cfg)
    try:
        with pytest.raises(DriveConfigError, match=r"^node 2: 0x6072 \(max torque\) is 3000 per mille = 90 N m "
                                                   r"of 0x6076 30000 mN m, below the controller's torque limit 100 N m"):
            r.hal.start()
    finally:
        r.close()


def test_startup_fails_when_a_drive_does_not_answer_sdo(rig):
    r = rig()
    r.drive_set.nodes[1].nmt = p.NmtState.STOPPED  # a stopped node answers no SDO
    with pytest.raises(DriveConfigError, match=r"^node 3: no SDO answer reading 0x1000 \(Device type\) "
                                               r"within 0.5 s$"):
        r.hal.start()


def test_startup_fails_with_one_line_when_the_sdo_request_cannot_be_sent(rig):
    r = rig()

    def refuse(msg, timeout=None):
        if msg.arbitration_id in (0x602, 0x603):
            raise can.CanError("tx queue full")
        return r.ctrl_bus.__class__.send(r.ctrl_bus, msg, timeout)

    r.ctrl_bus.send = refuse
    with pytest.raises(DriveConfigError, match=r"^node 2: SDO reading 0x1000 \(Device type\) failed: "
                                               r"SDO request 0x602 not sent$"):
        r.hal.start()
    assert r.hal.counters["tx_errors"] >= 1


def test_heartbeat_consumer_time_comes_from_the_config(lcfg, rig):
    r = rig(cfg=_drives_cfg(lcfg, heartbeat_producer_ms=40, heartbeat_consumer_ms=120))
    r.hal.start()
    assert [d.heartbeat_ms for d in r.drive_set.nodes] == [40, 40]
    assert r.hal._heartbeat_timeout_s == [0.12, 0.12]
    assert r.hal.position_rad == pytest.approx(tuple(r.traj.q[0]), abs=1e-3)
    assert rad_per_count(lcfg, r.model) == r.hal.rad_per_count


# --------------------------------------------------------------------------------------------
# rtcore run: exit 3 naming node, object and value (one process, virtual bus, wall clock)


@pytest.mark.parametrize("bus,spec,text", [
    ({"mode_of_operation": "check"}, {"mode_at_power_on": 0},
     "node 2: 0x6061 (Modes of operation display) is 0, expected 10 (cyclic synchronous torque)"),
    ({"pdo_mapping": "check"}, {"pdo_at_power_on": "cia402"},
     "node 2: 0x1600:00 (RPDO1 mapping parameter, number of mapped objects) is 1, expected 3 (RPDO1: 3 objects)"),
])
def test_rtcore_run_exits_3_on_a_drive_it_is_not_configured_for(tmp_path, capsys, bus, spec, text):
    channel = f"canopen-{uuid.uuid4().hex}"
    cfg = _daemon_config(tmp_path, drives=[{"heartbeat_consumer_ms": 2000, **bus}] * 2)
    plant = PlantThread(cfg, channel, spec=DriveSpec(sync_timeout_s=1.0, **spec))
    try:
        code = _run_daemon(cfg, channel)
    finally:
        plant.stop()
    err = capsys.readouterr().err
    assert code == 3, err
    assert f"start-up failed: {text}; drives left disabled; exit 3" in err


# --------------------------------------------------------------------------------------------
# A master that knows only canopen and the EDS, then rtcore run (virtual bus, one process)


def check_master_conversation(seen: dict) -> None:
    """What tests/vm/guest_canopen_master.py must have seen of sim-plant's drives 2 and 3 (here
    and in the VM suite)."""
    assert "error" not in seen, seen.get("error")
    for j, n in enumerate((2, 3)):
        r = seen["nodes"][str(n)]
        assert r["nmt"] == "PRE-OPERATIONAL"
        assert r["device_type"] == 0x00020192 and r["identity"] == [0, 0x52544344, 0x00010000, n]
        assert cia402.state_from_statusword(r["statusword"]) is S.SWITCH_ON_DISABLED
        assert r["mode_display"] == r["mode_display_after_write"] == 10
        assert r["read_only_abort"] == ABORT_READ_ONLY and r["rated_torque_mnm"] == 30000
        assert r["tpdo1"] == [0x6064, 0x6041, 0x6077] and r["rpdo1"] == [0x6040, 0x6071, 0x2001]
        assert r["op_mode"] == "CYCLIC SYNCHRONOUS TORQUE"
        assert r["state_after_start"] == "SWITCH ON DISABLED"
        assert r["state_enabled"] == "OPERATION ENABLED" and r["state_disabled"] == "SWITCHED ON"
        assert r["torque_sent"] == r["torque_actual"] == TORQUE_PERMILLE[j]  # applied as sent
        assert r["position_moving"] != r["position_enabled"]  # the arm moved under its torques
        assert r["position_sdo_braked"] == r["position_tpdo_braked"]  # braked: SDO = TPDO


def test_a_canopen_master_drives_sim_plant_then_rtcore_run_configures_it(tmp_path, capsys):
    channel = f"canopen-{uuid.uuid4().hex}"
    cfg = _daemon_config(tmp_path)
    plant = PlantThread(cfg, channel, spec=DriveSpec(sync_timeout_s=1.0, rpdo_timeout_syncs=50))
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    try:
        seen = converse(network, str(DRIVE_EDS), (2, 3), 0.01, slow=3.0)
    finally:
        network.disconnect()
        plant.stop()
    check_master_conversation(seen)
    c = plant.drives.counters
    assert plant.code == 0 and c["sdo"] > 40 and c["emcy_sent"] == 0 and c["stale_rpdo"] == 0
    assert all(d.state is S.READY_TO_SWITCH_ON for d in plant.drives.nodes)

    # then the controller, on fresh drives (the master moved the arm off the path's start)
    channel = f"canopen-{uuid.uuid4().hex}"
    plant = PlantThread(cfg, channel)
    try:
        code = _run_daemon(cfg, channel, "--duration", "1.0", "--hold-cycles", "10")
    finally:
        plant.stop()
    out = capsys.readouterr()
    assert code == 0, out.err
    assert "node 2: vendor 0x0 product 0x52544344" in out.err and "mode 10" in out.err
    report = __import__("json").loads(out.out)
    assert report["stop_reason"] == "requested" and report["bus"]["sdo"] > 0
    assert report["drives_final"] == {"2": "READY_TO_SWITCH_ON", "3": "READY_TO_SWITCH_ON"}


# --------------------------------------------------------------------------------------------
# Frames of a run against its record: cantools and the shipped DBC, independently of the codec


def test_frames_of_a_run_decode_to_the_records_torques_within_one_wire_step(rig):
    import cantools
    import numpy as np

    from tests.test_can_protocol import DBC_PATH

    db = cantools.database.load_file(DBC_PATH, strict=True)
    r = rig()
    cycles = 600
    result = r.run(cycles)
    assert result.cycles == cycles
    rows, layout = r.loop.sink.rows[:cycles], r.loop.layout
    frames = r.sniffed()
    step = WIRE.nm_per_bit
    for j, node in enumerate((2, 3)):
        sent = [db.decode_message(m.arbitration_id, bytes(m.data)) for m in frames
                if m.arbitration_id == 0x200 + node]
        # start-up's commands (zero torque), then one per cycle, then the stop's
        running = [s["torque_nm"] for s in sent if s["controlword"] == Cw.ENABLE_OPERATION][1:cycles + 1]
        tau = rows[:, layout.index[f"tau{node}_nm"]]
        assert len(running) == cycles
        assert np.max(np.abs(np.asarray(running) - tau)) <= step / 2 + 1e-12  # rounded to the step
        assert np.max(np.abs(tau)) > 5.0  # real torques, not zeros
        actual = [db.decode_message(m.arbitration_id, bytes(m.data))["torque_nm"] for m in frames
                  if m.arbitration_id == 0x180 + node]
        skip = r.hal.startup_cycles
        assert np.array_equal(np.asarray(actual[skip:skip + cycles]), rows[:, layout.index[f"tau{node}_actual_nm"]])
