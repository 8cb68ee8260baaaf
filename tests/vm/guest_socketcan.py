"""Runs INSIDE the VM (tools/vm/run_in_vm.py), started by test_socketcan_smoke.py.

Checks that the kernel's SocketCAN works (a raw AF_CAN socket binds to vcan0) and that
python-can's ``socketcan`` interface carries frames between two buses on vcan0. Prints one
line ``SMOKE-RESULT <json>`` that the host-side test asserts on; it never raises, so that
the host sees every check's outcome.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import traceback

CHANNEL = os.environ.get("RTCORE_VM_CHANNEL", "vcan0")
FRAMES = [
    # (arbitration id, extended id?, data)
    (0x181, False, bytes([0x37, 0x06, 0x10, 0x27, 0x00, 0x00, 0xF4, 0x01])),
    (0x1ABCDE0, True, b"\x01\x02\x03"),
    (0x080, False, b""),  # SYNC: zero-length
]


def check_af_can() -> dict:
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind((CHANNEL,))
        return {"ok": True}
    except OSError as e:
        return {"ok": False, "errno": e.errno, "error": str(e)}


def check_python_can() -> dict:
    try:
        import can

        received = []
        with (
            can.Bus(interface="socketcan", channel=CHANNEL) as tx,
            can.Bus(interface="socketcan", channel=CHANNEL) as rx,
        ):
            for arb_id, ext, data in FRAMES:
                tx.send(can.Message(arbitration_id=arb_id, is_extended_id=ext, data=data))
                msg = rx.recv(timeout=5.0)
                received.append(
                    None
                    if msg is None
                    else [msg.arbitration_id, msg.is_extended_id, bytes(msg.data).hex()]
                )
            own = tx.recv(timeout=0.2)  # receive_own_messages defaults to False
        return {
            "ok": True,
            "python_can": can.__version__,
            "received": received,
            "own_echo": own is not None,
        }
    except Exception:  # noqa: BLE001 - reported to the host test
        return {"ok": False, "error": traceback.format_exc()}


def main() -> int:
    result = {
        "python": sys.executable,
        "kernel": os.uname().release,
        "in_vm": os.environ.get("RTCORE_IN_VM"),
        "af_can": check_af_can(),
        "python_can": check_python_can(),
    }
    print("SMOKE-RESULT " + json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
