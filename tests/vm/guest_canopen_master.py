"""A CANopen master that knows only the ``canopen`` library and the drive's EDS, against sim-plant.

What a new user with a CiA 402 tool would do to rtcore's simulated drives (no rtcore import):
``RemoteNode``s (``BaseNode402``) with ``config/rtcore_drive.eds``; SDO reads of the device
type 0x1000, the identity 0x1018, statusword 0x6041, mode display 0x6061 and position 0x6064;
a write of 0x6060 = 10 and one to a read-only object (its abort code); the PDO mapping read
back by SDO; ``BaseNode402.op_mode`` set and read; NMT start, canopen's ``SyncProducer``, its own RPDO1 sent periodically; the
CiA 402 state machine walked to OPERATION ENABLED through ``BaseNode402.state``; target
torques by its RPDO, the torque actual value and the position read back (TPDO and SDO);
disable, stop, pre-operational.

``converse(network, eds, nodes, period_s, slow)`` does it on a connected ``canopen.Network``
and returns what it saw (``tests/test_can_canopen.py`` runs it on python-can's virtual bus in
one process). Run as a script (the VM suite: its own process on socketcan/vcan0) it prints
``CANOPEN-MASTER-RESULT <json>`` and exits 0, or 1 with the error in the JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import traceback

import canopen
from canopen.sdo import SdoAbortedError

TORQUE_PERMILLE = {0: 300, 1: -200}  # joint 2, joint 3: 9 N*m, -6 N*m of the 30 N*m rating


def _wait_tpdo(node, periods: int, period_s: float, slow: float) -> None:
    for _ in range(periods):
        if node.tpdo[1].wait_for_reception(timeout=10 * period_s * slow) is None:
            raise RuntimeError(f"node {node.id}: no TPDO1 within {10 * period_s * slow:g} s")


def converse(network: canopen.Network, eds: str, nodes: tuple[int, ...], period_s: float,
             slow: float = 1.0) -> dict:
    """The conversation (module doc); ``slow`` multiplies canopen's time-outs (a TCG guest)."""
    drives = []
    for n in nodes:
        node = canopen.BaseNode402(n, eds)
        network.add_node(node)
        node.sdo.RESPONSE_TIMEOUT *= slow
        for name in ("TIMEOUT_SWITCH_STATE_FINAL", "TIMEOUT_SWITCH_STATE_SINGLE", "TIMEOUT_CHECK_TPDO",
                     "TIMEOUT_SWITCH_OP_MODE"):
            setattr(node, name, getattr(node, name) * slow)
        drives.append(node)
    seen: dict = {"nodes": {}}
    for node in drives:
        node.nmt.wait_for_heartbeat(timeout=2.0 * slow)
        r = seen["nodes"][str(node.id)] = {"nmt": node.nmt.state}
        r["device_type"] = node.sdo[0x1000].raw
        r["identity"] = [node.sdo[0x1018][k].raw for k in (1, 2, 3, 4)]
        r["statusword"] = node.sdo[0x6041].raw
        r["mode_display"] = node.sdo[0x6061].raw
        r["position_sdo"] = node.sdo[0x6064].raw
        r["rated_torque_mnm"] = node.sdo[0x6076].raw
        node.sdo[0x6060].raw = 10
        r["mode_display_after_write"] = node.sdo[0x6061].raw
        try:
            node.sdo[0x6064].raw = 0
            r["read_only_abort"] = None
        except SdoAbortedError as exc:
            r["read_only_abort"] = exc.code
        node.setup_402_state_machine()  # reads every PDO's parameters by SDO
        node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"  # checks 0x6502, writes 0x6060, reads 0x6061
        r["op_mode"] = node.op_mode
        r["tpdo1"] = [v.index for v in node.tpdo[1]]
        r["rpdo1"] = [v.index for v in node.rpdo[1]]
    network.nmt.send_command(0x01)  # NMT start, every node
    for node in drives:
        node.rpdo[1]["Target torque"].raw = 0
        node.rpdo[1].start(period_s)  # the RPDO goes every period; BaseNode402 edits it
    network.sync.start(period_s)
    try:
        for node in drives:
            _wait_tpdo(node, 2, period_s, slow)
            seen["nodes"][str(node.id)]["state_after_start"] = node.state
        for node in drives:
            node.state = "OPERATION ENABLED"
        for node in drives:
            seen["nodes"][str(node.id)]["state_enabled"] = node.state
        for j, node in enumerate(drives):
            seen["nodes"][str(node.id)]["position_enabled"] = node.tpdo[1]["Position actual value"].raw
            node.rpdo[1]["Target torque"].raw = TORQUE_PERMILLE[j]
        for node in drives:
            _wait_tpdo(node, 10, period_s, slow)
        for node in drives:
            r = seen["nodes"][str(node.id)]
            r["torque_actual"] = node.tpdo[1]["Torque actual value"].raw
            r["torque_sent"] = node.rpdo[1]["Target torque"].raw
            r["position_moving"] = node.tpdo[1]["Position actual value"].raw
        for node in drives:
            node.rpdo[1]["Target torque"].raw = 0
            node.state = "SWITCHED ON"  # disable operation: the brakes hold the arm
        for node in drives:
            _wait_tpdo(node, 3, period_s, slow)
        for node in drives:
            r = seen["nodes"][str(node.id)]
            r["state_disabled"] = node.state
            r["position_tpdo_braked"] = node.tpdo[1]["Position actual value"].raw
            r["position_sdo_braked"] = node.sdo[0x6064].raw
            node.state = "READY TO SWITCH ON"
    finally:
        network.sync.stop()
        for node in drives:
            node.rpdo[1].stop()
        network.nmt.send_command(0x80)  # pre-operational: no SYNC watchdog left armed
    time.sleep(3 * period_s * slow)
    return seen


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--interface", default="socketcan")
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument("--eds", required=True)
    ap.add_argument("--nodes", default="2,3")
    ap.add_argument("--period", type=float, default=0.04, help="SYNC and RPDO period, s")
    ap.add_argument("--slow", type=float, default=1.0, help="canopen's time-outs times this")
    args = ap.parse_args(argv)
    network = canopen.Network()
    network.connect(interface=args.interface, channel=args.channel)
    try:
        seen = converse(network, args.eds, tuple(int(n) for n in args.nodes.split(",")),
                        args.period, args.slow)
        code = 0
    except Exception:  # noqa: BLE001 - reported to the host test
        seen, code = {"error": traceback.format_exc()}, 1
    finally:
        network.disconnect()
    seen["canopen"] = canopen.__version__
    print("CANOPEN-MASTER-RESULT " + json.dumps(seen), flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
