"""Fixtures for the VM suite: boot tools/vm/run_in_vm.py or skip, loudly, when it can't be.

Set RTCORE_VM_REQUIRED=1 (CI) to turn "VM unavailable" into a failure instead of a skip.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
RUNNER = REPO / "tools" / "vm" / "run_in_vm.py"
EXIT_UNAVAILABLE = 121  # run_in_vm.py: prerequisites (qemu, kernel, packages) unavailable


@dataclass
class VMResult:
    returncode: int
    output: str


def _stream(cmd: list[str], timeout: float) -> VMResult:
    """Run cmd, echoing its output live (visible with pytest -s) and collecting it."""
    proc = subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1
    )
    lines = []
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            sys.stdout.write(line)
            sys.stdout.flush()
            lines.append(line)
        proc.wait(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return VMResult(proc.returncode, "".join(lines))


def _unavailable(reason: str):
    msg = f"VM SUITE NOT RUN: {reason}"
    sys.stderr.write(f"\n*** {msg} ***\n")
    if os.environ.get("RTCORE_VM_REQUIRED") == "1":
        pytest.fail(msg + " (RTCORE_VM_REQUIRED=1)", pytrace=False)
    pytest.skip(msg)


@pytest.fixture(scope="session")
def run_in_vm():
    """A function run_in_vm(*command, timeout=..., args=[...]) -> VMResult.

    The first use installs what is missing and builds the initramfs (run_in_vm.py
    --prepare); if that is impossible here, every VM test is skipped with the reason.
    Already inside the VM (RTCORE_IN_VM=1, e.g. `run_in_vm.py -- pytest -m vm tests/vm`),
    the command runs directly instead: no VM in the VM.
    """
    if os.environ.get("RTCORE_IN_VM") == "1":

        def run_here(*command: str, timeout: float = 300, args: tuple[str, ...] = ()):
            return _stream(list(command), timeout=timeout)

        return run_here

    if not sys.platform.startswith("linux"):
        _unavailable(f"needs Linux (this is {sys.platform})")
    prep = _stream([sys.executable, str(RUNNER), "--prepare"], timeout=1800)
    if prep.returncode == EXIT_UNAVAILABLE:
        last = [ln for ln in prep.output.splitlines() if "run_in_vm:" in ln]
        _unavailable(last[-1] if last else prep.output.strip()[-500:])
    assert prep.returncode == 0, f"run_in_vm.py --prepare failed:\n{prep.output}"

    def run(*command: str, timeout: float = 300, args: tuple[str, ...] = ()) -> VMResult:
        return _stream(
            [sys.executable, str(RUNNER), "--timeout", str(timeout), *args, "--", *command],
            timeout=timeout + 60,
        )

    return run
