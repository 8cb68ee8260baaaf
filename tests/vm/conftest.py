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


# The compiled kernels' cache for the guest (rtcore.compiled): built on the host for numba's
# generic x86-64 target, so that code compiled here runs on the CPU qemu emulates, and shared
# writable (--rw) so that numba accepts it as a cache directory. Compiling under TCG instead
# would take minutes per process.
GENERIC_CACHE = REPO / "tools" / "vm" / "cache" / "numba-generic"
GENERIC_ENV = {"NUMBA_CPU_NAME": "generic", "NUMBA_CACHE_DIR": str(GENERIC_CACHE)}


def _generic_kernel_cache() -> list[str]:
    """Load (compile the first time) every kernel on the host into GENERIC_CACHE; the runner's
    arguments that hand it to the guest."""
    GENERIC_CACHE.mkdir(parents=True, exist_ok=True)
    out = subprocess.run([sys.executable, "-c", "from rtcore import compiled; print(compiled.load())"],
                         env=dict(os.environ, **GENERIC_ENV), capture_output=True, text=True, timeout=900,
                         check=False)
    assert out.returncode == 0, f"building the generic kernel cache failed:\n{out.stderr[-3000:]}"
    sys.stderr.write(f"vm: kernels for the guest in {GENERIC_CACHE}: {out.stdout.strip()}\n")
    return ["--rw", str(GENERIC_CACHE), *(a for k, v in GENERIC_ENV.items() for a in ("--env", f"{k}={v}"))]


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
    kernels = _generic_kernel_cache()

    def run(*command: str, timeout: float = 300, args: tuple[str, ...] = ()) -> VMResult:
        return _stream(
            [sys.executable, str(RUNNER), "--timeout", str(timeout), *kernels, *args, "--", *command],
            timeout=timeout + 60,
        )

    return run
