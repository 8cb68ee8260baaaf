"""The two daemons as separate processes on real SocketCAN (vcan0), inside a qemu VM.

One VM boot runs tests/vm/guest_can_daemons.py (the cases are described there): sim-plant,
rtcore run and python-can's can.logger on socketcan/vcan0, then the fault cases. The tests
read what it left (exit codes, rtcore run's JSON summary and log, the captures) and decode
every capture with config/rtcore.dbc through cantools, independently of the struct codec.
Frames the guest injected itself are subtracted from a capture before it is judged as the
daemons' traffic.
"""

from __future__ import annotations

import itertools
import json
import math
import sys
from collections import Counter
from pathlib import Path

import can
import cantools
import pytest

pytestmark = [pytest.mark.vm, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[2]
GUEST = Path(__file__).with_name("guest_can_daemons.py")
DB = cantools.database.load_file(REPO / "config" / "rtcore.dbc", strict=True)
LIMIT_NM = 90.0
TORQUE_NM = {2: 300 * 0.03, 3: -200 * 0.03}  # guest_canopen_master.TORQUE_PERMILLE, 30 N m rated


@pytest.fixture(scope="module")
def vm(run_in_vm, tmp_path_factory):
    out = tmp_path_factory.mktemp("can_daemons_vm")
    # 2 GB: each daemon process maps numba's LLVM (rtcore.compiled) besides numpy and scipy,
    # and four of them (logger, sim-plant, rtcore run, the guest) run at once.
    res = run_in_vm(sys.executable, str(GUEST), timeout=1800,
                    args=("--cpus", "2", "--memory", "2048", "--results-dir", str(out)))
    assert res.returncode == 0, f"guest failed (exit {res.returncode}):\n{res.output[-5000:]}"
    lines = [ln for ln in res.output.splitlines() if ln.startswith("CAN-DAEMONS-RESULT ")]
    assert lines, f"no CAN-DAEMONS-RESULT line:\n{res.output[-5000:]}"
    report = json.loads(lines[-1].removeprefix("CAN-DAEMONS-RESULT "))
    assert report["in_vm"] == "1"
    return out, report


class Case:
    def __init__(self, vm, name):
        out, report = vm
        self.dir = out / name
        self.result = report["cases"][name]
        assert "error" not in self.result, self.result["error"]
        self.err = self._text("rtcore.err")  # no rtcore run in the canopen_sync case
        self.plant_err = self._text("plant.err")
        text = self._text("rtcore.json")
        self.summary = json.loads(text) if text.strip() else {}
        self.frames = self._capture()

    def _text(self, name: str) -> str:
        path = self.dir / name
        return path.read_text() if path.exists() else ""

    def _capture(self) -> list[can.Message]:
        self.dropped = 0
        msgs = [m for m in can.LogReader(str(self.dir / "capture.log"))]
        injected_file = self.dir / "injected.json"
        if not injected_file.exists():
            return msgs
        injected = Counter(tuple(x) for x in json.loads(injected_file.read_text()))
        own = []
        for m in msgs:
            key = (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_error_frame,
                   bytes(m.data).hex())
            if injected[key] > 0:
                injected[key] -= 1
            elif not m.is_error_frame:
                own.append(m)
        # Injected frames can.logger never wrote: it dropped frames (a flood under TCG), so
        # the daemons' frames of that moment may be missing too. (Error frames a process
        # sends are not looped back to raw sockets without an error mask: not counted.)
        self.dropped = sum(n for key, n in injected.items() if not key[3])
        return own

    def decoded(self):
        """[(message name, node, signals)] of the frames the DBC describes."""
        out = []
        for m in self.frames:
            if m.is_extended_id or m.is_remote_frame or m.is_error_frame:
                continue
            try:
                msg = DB.get_message_by_frame_id(m.arbitration_id)
            except KeyError:
                continue
            sig = msg.decode(bytes(m.data), decode_choices=False, scaling=True)
            node = m.arbitration_id & 0x7F if m.arbitration_id not in (0x000, 0x080) else 0
            out.append((msg.name, node, sig))
        return out


def _kind(name: str) -> str:
    """DBC message name -> protocol message: DRIVE2_TPDO1 -> TPDO1, SYNC -> SYNC."""
    return name.split("_", 1)[1] if name.startswith("DRIVE") else name


def _runs(seq):
    out = []
    for x in seq:
        if not out or out[-1] != x:
            out.append(x)
    return out


def _rpdos(frames):
    return [(n, s) for name, n, s in frames if _kind(name) == "RPDO1"]


def _check_torques(frames):
    rpdos = _rpdos(frames)
    assert rpdos, "no RPDO in the capture"
    for _, s in rpdos:
        assert math.isfinite(s["torque_nm"]) and abs(s["torque_nm"]) <= LIMIT_NM
    return rpdos


def test_dbc_names_the_protocol_frames():
    names = {_kind(m.name) for m in DB.messages}
    assert {"NMT", "SYNC", "TPDO1", "RPDO1", "EMCY", "HEARTBEAT"} <= names


def _missed_fraction(summary) -> float:
    t = summary["executive"]
    return (t["deadline_misses"] + t["skipped_periods"]) / max(1, t["cycles"] + t["skipped_periods"])


def test_nominal_run_and_operator_stop(vm):
    c = Case(vm, "nominal")
    r = c.result
    s = c.summary
    assert r["plant_exit"] == 0 and r["logger_exit"] == 0
    # What the guest injected was counted and ignored: exact counts (fewer if the run had
    # stopped before the last of them, see below).
    for key, n in r["injected_expect"].items():
        if r.get("stopped_before_sigint"):
            assert s["bus"][key] <= n, key
        else:
            assert s["bus"][key] == n, key
    assert s["bus"]["foreign"] == 0
    # The guest loaded every kernel from the host's generic-CPU cache (conftest): nothing
    # compiled under TCG.
    assert s["kernels"]["compiled"] == 0 and s["kernels"]["loaded_from_cache"] > 0, s["kernels"]
    print(f"nominal: kernels {s['kernels']}, start-up {s['startup_s']:.1f} s")
    print(f"nominal: longest silence of a drive {_longest_silence(c.frames)} cycles; "
          f"{s['bus']['late_tpdo']} late TPDOs, {s['bus']['missed_tpdo']} missed")
    missed = _missed_fraction(s)
    if missed > 0.25:
        # TCG on a host slower than usual (two CI runs on 2026-12-16: 204 of 279 and 130 of
        # 202 periods missed, TPDOs up to 15 cycles stale) is no 25-Hz loop: with the same
        # gains it tracked to 0.41 rad, or went unstable until a position jump stopped it
        # safely. What holds then: a clean exit or a safe stop with the drives disabled, and
        # every torque sent finite and within the limits (test_nominal_capture_...).
        # A stalled sim-plant can also lose SYNC frames (its socket queue overflows during
        # the injected burst): the drives then fault, EMCY 0x8700, as CiA 301 asks.
        assert r["rtcore_exit"] in (0, 1), c.err[-3000:]
        assert set(s["drives_final"].values()) <= {"READY_TO_SWITCH_ON", "FAULT"}
        if r["rtcore_exit"] == 1:
            assert s["stop_reason"] == "safe_stop" and "exit 1" in c.err
        if "FAULT" in s["drives_final"].values():
            assert "EMCY 0x8700" in s["stop_detail"]
        pytest.skip(f"TCG kept under the loop rate ({missed:.0%} of the periods missed): "
                    f"the operator stop and the tracking bound are not judged")
    assert r["rtcore_exit"] == 0, c.err[-3000:]
    assert s["drives_final"] == {"2": "READY_TO_SWITCH_ON", "3": "READY_TO_SWITCH_ON"}
    assert s["bus"]["malformed"] == 0
    # Never at the torque limit (not the paper's tolerance: the gains are for 25 Hz, and TCG
    # makes TPDOs late and cycles miss their deadlines).
    assert s["clamped_cycles"] == 0
    assert s["stop_detail"] == "hold done (on SIGINT)" and s["hold_cycles"] == s["stop_cycles"] + 50
    assert max(s["max_abs_error_rad"]) < 0.1, f"{missed:.0%} of the periods missed"
    for line in ("waiting for the drives' heartbeats", "drives enabled after", "arm at the path start",
                 "max |e|", "stopping on SIGINT", "stopped on SIGINT", "exit 0"):
        assert line in c.err, line
    assert "stopped on SIGTERM" in c.plant_err and "exit 0" in c.plant_err


def test_nominal_capture_is_the_cia402_conversation(vm):
    frames = Case(vm, "nominal").decoded()
    kinds = [_kind(name) for name, _, _ in frames]
    assert kinds[0] == "HEARTBEAT" and frames[0][2]["nmt_state"] == 0  # boot-up
    nmt = [(s["command"], s["node"]) for name, n, s in frames if _kind(name) == "NMT"]
    assert nmt == [(1, 2), (1, 3), (0x80, 2), (0x80, 3)]  # start; enter pre-operational at the end
    syncs = [s["counter"] for name, n, s in frames if _kind(name) == "SYNC"]
    assert syncs[0] == 1 and all(b == a % 240 + 1 for a, b in itertools.pairwise(syncs))
    rpdos = _check_torques(frames)
    for node in (2, 3):
        words = _runs([s["controlword"] for n, s in rpdos if n == node])
        # shutdown, switch on, enable operation ... disable operation (safe stop), shutdown
        assert words == [0x06, 0x07, 0x0F, 0x07, 0x06], (node, words)
        states = _runs([s["statusword"] & 0x6F for name, n, s in frames
                        if _kind(name) == "TPDO1" and n == node])
        assert states[:4] == [0x40, 0x21, 0x23, 0x27], (node, [hex(x) for x in states])
    # Every RPDO answers a SYNC: its echo is a counter that was sent.
    assert {s["sync_counter"] for n, s in rpdos} - {0} <= set(syncs)
    emcy = [s["error_code"] for name, n, s in frames if _kind(name) == "EMCY"]
    if _missed_fraction(Case(vm, "nominal").summary) > 0.25:
        assert set(emcy) <= {0x8700}   # SYNC lost by a stalled sim-plant (see above)
    else:
        assert not emcy


def test_burst_of_random_frames(vm):
    c = Case(vm, "burst")
    r = c.result
    assert r["burst_sent"] == 10_000
    assert r["rtcore_exit"] in (0, 1), c.err[-3000:]
    assert r["plant_exit"] == 0  # the drives took the burst too
    rpdos = _check_torques(c.decoded())
    if r["rtcore_exit"] == 1:
        assert c.summary["stop_reason"] == "safe_stop" and c.summary["stop_detail"]
        assert "SAFE STOP" in c.err
        if c.dropped:
            # can.logger fell behind the flood (2026-12-18: it wrote 7249 frames, 10 000 were
            # sent): the capture may lack the last RPDOs; the controller's account stands.
            assert "drives disabled" in c.err, c.err[-2000:]
        else:
            for node in (2, 3):
                words = [(s["controlword"], s["torque_nm"]) for n, s in rpdos if n == node]
                assert words[-2:] == [(0x07, 0.0), (0x06, 0.0)]  # safe stop, then shutdown
    assert c.summary["bus"]["rx"] > 0
    assert "Traceback" not in c.err and "Traceback" not in c.plant_err


def test_sync_loss_faults_the_drives_and_stops_the_controller(vm):
    c = Case(vm, "sync_loss")
    assert c.result["rtcore_exit"] == 1, c.err[-3000:]
    assert "EMCY 0x8700" in c.summary["stop_detail"]
    emcy = {(n, s["error_code"]) for name, n, s in c.decoded() if _kind(name) == "EMCY"}
    assert {(2, 0x8700), (3, 0x8700)} <= emcy
    assert "no SYNC for" in c.plant_err
    _check_torques(c.decoded())


def _longest_silence(frames: list[can.Message]) -> int:
    """The most SYNC intervals in a row in which a drive sent no TPDO1 (the capture's view
    of the controller's silent-drive count), over both drives, to the last TPDO."""
    longest = 0
    for n in (2, 3):
        run = 0
        for m in frames:
            if m.arbitration_id == 0x080:
                run += 1
            elif m.arbitration_id == 0x180 + n:
                longest, run = max(longest, run - 1), 0
    return longest


def cycles_to_safe_stop(frames: list[can.Message]) -> tuple[int, can.Message, can.Message, int]:
    """(cycles, first SYNC without TPDO, disable command, SYNCs never answered).

    cycles: the SYNCs from the first one after which no drive sent a TPDO1 any more (the
    cycle of the first missing TPDO, as the controller sees it: a TPDO carries no counter)
    up to the zero-torque DISABLE_OPERATION, which follows the RPDOs of the last of them.
    SYNCs never answered: each drive answers every SYNC after NMT START with one TPDO1, so
    this is how many the drives had not answered when they went: cycles plus the SYNCs a
    lagging plant still had queued."""
    last_tpdo = max(i for i, m in enumerate(frames) if m.arbitration_id in (0x182, 0x183))
    after = frames[last_tpdo + 1:]
    first = next(m for m in after if m.arbitration_id == 0x080)
    disable = next(m for m in after if m.arbitration_id in (0x202, 0x203)
                   and DB.decode_message(m.arbitration_id, bytes(m.data))["controlword"] == 0x07)
    cycles = sum(1 for m in after[:after.index(disable)] if m.arbitration_id == 0x080)
    syncs = sum(1 for m in frames[:frames.index(disable)] if m.arbitration_id == 0x080)
    answered = min(sum(1 for m in frames if m.arbitration_id == 0x180 + n) for n in (2, 3))
    return cycles, first, disable, syncs - answered


def test_paper_fault_detected_and_the_supervisor_decides_over_the_bus(vm):
    """The paper's fault in sim-plant's arm (another process, real vcan0), the whole controller
    in rtcore run: the estimator detects it and the supervisor chooses and applies a remedy,
    reported in rtcore run --json (the fields of rtcore sim --json) and on its stderr."""
    c = Case(vm, "paper_fault")
    assert c.result["calibrate_exit"] == 0
    assert c.result["rtcore_exit"] == 0, c.err[-3000:]
    s = c.summary
    print(f"paper fault over vcan0 at {vm[1]['rate_hz']} Hz: detected {s['detected']} "
          f"{s['detection_delay_s']} s after the fault, first remedy {s['first_remedy']}, "
          f"decisions {[(e['t_s'], e['decision'], e['hypothesis']) for e in s['supervisor_events']]}, "
          f"error by phase {s['error_by_phase_rad']}, deadline misses {s['executive']['deadline_misses']} "
          f"in {s['cycles']} cycles")
    assert s["detected"] is True and s["false_alarms"] == 0
    assert 0.0 <= s["detection_delay_s"] < 1.0
    decisions = [e["decision"] for e in s["supervisor_events"]]
    assert decisions[0] == "trigger" and decisions[1].startswith("apply_")
    assert s["first_remedy"] is not None and s["first_remedy"]["t_s"] >= s["detection_time_s"]
    assert "FAULT DETECTED" in c.err and "supervisor at" in c.err
    assert s["drives_final"] == {"2": "READY_TO_SWITCH_ON", "3": "READY_TO_SWITCH_ON"}


def test_drive_loss_stops_the_controller_within_3_cycles(vm):
    """sim-plant killed: both nodes silent. The shipped silent-drive rule (the third cycle
    without any TPDO) at 10 Hz, while the TCG tolerance of late TPDOs stays 15 cycles."""
    c = Case(vm, "drive_loss")
    assert c.result["rtcore_exit"] == 1, c.err[-3000:]
    assert c.result["plant_exit"] == -9
    silent = vm[1]["drive_loss_silent_tpdo_cycles"]
    assert silent + 1 <= 3
    # The log names the nodes and the count.
    detail = c.summary["stop_detail"]
    assert detail == ("drive status lost: " + "; ".join(
        f"node {n}: no TPDO for {silent + 1} cycles" for n in (2, 3))), detail
    assert f"SAFE STOP (safe_stop) at cycle {c.summary['cycles'] - 1}: {detail}" in c.err
    # The capture: from the first SYNC left unanswered to the safe stop's disable command.
    cycles, first, disable, unanswered = cycles_to_safe_stop(c.frames)
    kill = c.result["kill_time"]
    print(f"drive loss: {cycles} cycles from the first missing TPDO to the safe stop "
          f"(kill -> disable {disable.timestamp - kill:.3f} s at {vm[1]['drive_loss_rate_hz']} Hz; "
          f"{unanswered} SYNCs never answered; longest silence before: "
          f"{_longest_silence([m for m in c.frames if m.timestamp < kill])} cycles)")
    assert cycles <= silent + 1 <= 3
    # Not a stop before the kill (a stalled but living plant): the kill came first, and no
    # SYNC sent after it was answered.
    assert first.timestamp > kill - 0.01 and disable.timestamp > kill
    _check_torques(c.decoded())


def test_interface_down_stops_the_controller(vm):
    c = Case(vm, "link_down")
    assert c.result["ip"][:2] == [0, 0]
    assert c.result["rtcore_exit"] == 1, c.err[-3000:]
    assert "SYNC not sent: bus error" in c.summary["stop_detail"]
    assert c.summary["bus"]["tx_errors"] > 0 and "send failed" in c.err
    assert "Traceback" not in c.err


def test_canopen_sync_without_counter_raises_no_emcy(vm):
    """canopen's SyncProducer (0-byte SYNC, CiA 301 with 0x1019 = 0) on vcan0: sim-plant
    answers every SYNC with both TPDOs and no EMCY; the 2-byte SYNC after it still gets EMCY
    0x8240 from each node (so the capture would have shown one)."""
    c = Case(vm, "canopen_sync")
    r = c.result
    assert r["plant_exit"] == 0 and r["logger_exit"] == 0, c.plant_err[-3000:]
    frames = c.frames
    nmt = [(i, bytes(m.data)) for i, m in enumerate(frames) if m.arbitration_id == 0x000]
    assert [data for i, data in nmt] == [b"\x01\x00", b"\x80\x00"]  # start, pre-operational (all)
    started, stopped = nmt[0][0], nmt[1][0]
    syncs = [(i, bytes(m.data)) for i, m in enumerate(frames) if m.arbitration_id == 0x080]
    assert {data for i, data in syncs} == {b"", b"\x01\x00"}
    bad = next(i for i, data in syncs if data == b"\x01\x00")
    answered = [i for i, data in syncs if data == b"" and started < i < stopped]
    assert len(answered) >= 20  # 4 s at 25 Hz, whatever TCG made of it
    emcy = [(i, m.arbitration_id - 0x080,
             DB.decode_message(m.arbitration_id, bytes(m.data), decode_choices=False)["error_code"])
            for i, m in enumerate(frames) if m.arbitration_id in (0x082, 0x083)]
    assert [e for e in emcy if e[0] < bad] == []  # not one for the SYNCs without counter
    assert sorted((n, code) for i, n, code in emcy) == [(2, 0x8240), (3, 0x8240)]  # the 2-byte one
    # Every SYNC without counter in OPERATIONAL answered by both drives.
    tpdos = {n: sum(1 for m in frames if m.arbitration_id == 0x180 + n) for n in (2, 3)}
    assert tpdos == {2: len(answered), 3: len(answered)}, (tpdos, len(answered))
    bare = sum(1 for i, data in syncs if data == b"")
    assert f"{bare} SYNC ({bare} without counter)" in c.plant_err
    assert "2 EMCY sent" in c.plant_err and "Traceback" not in c.plant_err


def test_a_canopen_only_master_drives_sim_plant(vm):
    """tests/vm/guest_canopen_master.py, its own process on vcan0: what a CiA 402 tool sees of
    sim-plant's drives (the same checks as the default suite's run on the virtual bus)."""
    from tests.test_can_canopen import check_master_conversation

    c = Case(vm, "canopen_master")
    r = c.result
    assert r["master_exit"] == 0, (r["master"], c._text("master.err")[-3000:])
    assert r["plant_exit"] == 0 and r["logger_exit"] == 0, c.plant_err[-3000:]
    check_master_conversation(r["master"])
    frames = c.frames
    ids = [m.arbitration_id for m in frames]
    assert 0x602 in ids and 0x582 in ids and 0x603 in ids and 0x583 in ids  # SDO both ways
    # its RPDOs decode with the DBC to the per mille it sent, in N m (one wire step: 0.03); its
    # SYNCs have no counter (0 bytes), which the DBC's 1-byte SYNC does not describe
    sent = {m.arbitration_id - 0x200 for m in frames if m.arbitration_id in (0x202, 0x203)
            and abs(DB.decode_message(m.arbitration_id, bytes(m.data))["torque_nm"]
                    - TORQUE_NM[m.arbitration_id - 0x200]) < 0.015}
    assert sent == {2, 3}


def test_rtcore_run_configures_the_drives_by_sdo_then_runs(vm):
    c = Case(vm, "canopen_run")
    r, s = c.result, c.summary
    assert r["rtcore_exit"] in (0, 1), c.err[-3000:]
    for node in (2, 3):
        assert f"node {node}: vendor 0x0 product 0x52544344" in c.err
    frames = c.frames
    start = next(i for i, m in enumerate(frames) if m.arbitration_id == 0x000)
    sdo = [i for i, m in enumerate(frames) if m.arbitration_id in (0x602, 0x603, 0x582, 0x583)]
    assert sdo and max(sdo) < start  # configured before NMT START
    _check_torques(c.decoded())
    if _missed_fraction(s) > 0.25:
        pytest.skip("TCG kept under the loop rate: the run's end is not judged")
    assert r["rtcore_exit"] == 0 and s["stop_reason"] == "requested", c.err[-3000:]
    assert s["drives_final"] == {"2": "READY_TO_SWITCH_ON", "3": "READY_TO_SWITCH_ON"}
