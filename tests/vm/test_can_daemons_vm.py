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


@pytest.fixture(scope="module")
def vm(run_in_vm, tmp_path_factory):
    out = tmp_path_factory.mktemp("can_daemons_vm")
    res = run_in_vm(sys.executable, str(GUEST), timeout=1800,
                    args=("--cpus", "2", "--results-dir", str(out)))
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
        self.err = (self.dir / "rtcore.err").read_text()
        self.plant_err = (self.dir / "plant.err").read_text()
        text = (self.dir / "rtcore.json").read_text()
        self.summary = json.loads(text) if text.strip() else {}
        self.frames = self._capture()

    def _capture(self) -> list[can.Message]:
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
    # What the guest injected was counted and ignored: exact counts.
    for key, n in r["injected_expect"].items():
        assert s["bus"][key] == n, key
    assert s["bus"]["foreign"] == 0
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


def test_drive_loss_stops_the_controller(vm):
    c = Case(vm, "drive_loss")
    assert c.result["rtcore_exit"] == 1, c.err[-3000:]
    assert c.result["plant_exit"] == -9
    stale = vm[1]["stale_tpdo_cycles"]
    assert f"no TPDO for {stale + 1} cycles" in c.summary["stop_detail"]
    frames = c.decoded()
    last_tpdo = max(i for i, (name, n, s) in enumerate(frames) if _kind(name) == "TPDO1")
    after = frames[last_tpdo + 1:]
    disable = next(i for i, (name, n, s) in enumerate(after)
                   if _kind(name) == "RPDO1" and s["controlword"] == 0x07)
    syncs = sum(1 for name, n, s in after[:disable] if _kind(name) == "SYNC")
    assert syncs <= stale + 1  # the safe stop follows the last tolerated cycle
    _check_torques(frames)


def test_interface_down_stops_the_controller(vm):
    c = Case(vm, "link_down")
    assert c.result["ip"][:2] == [0, 0]
    assert c.result["rtcore_exit"] == 1, c.err[-3000:]
    assert "SYNC not sent: bus error" in c.summary["stop_detail"]
    assert c.summary["bus"]["tx_errors"] > 0 and "send failed" in c.err
    assert "Traceback" not in c.err
