"""Smoke test of the real SocketCAN path, inside a qemu VM (tools/vm/run_in_vm.py).

One VM boot runs tests/vm/guest_socketcan.py with this test process's own python (so the
project's virtualenv, wherever this checkout lives); the tests assert on its report.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.vm, pytest.mark.slow]

GUEST_SCRIPT = Path(__file__).with_name("guest_socketcan.py")
EXPECTED = [
    [0x181, False, "370610270000f401"],
    [0x1ABCDE0, True, "010203"],
    [0x080, False, ""],
]


@pytest.fixture(scope="module")
def guest_report(run_in_vm):
    res = run_in_vm(sys.executable, str(GUEST_SCRIPT), timeout=240)
    assert res.returncode == 0, f"guest script failed (exit {res.returncode}):\n{res.output}"
    lines = [ln for ln in res.output.splitlines() if ln.startswith("SMOKE-RESULT ")]
    assert lines, f"no SMOKE-RESULT line in the VM output:\n{res.output}"
    return json.loads(lines[-1].removeprefix("SMOKE-RESULT "))


def test_guest_is_the_vm(guest_report):
    assert guest_report["in_vm"] == "1"
    assert guest_report["python"] == sys.executable


def test_af_can_works_in_guest(guest_report):
    assert guest_report["af_can"] == {"ok": True}


def test_python_can_socketcan_roundtrip(guest_report):
    pc = guest_report["python_can"]
    assert pc["ok"], pc.get("error")
    assert pc["received"] == EXPECTED
    assert pc["own_echo"] is False
