"""Hardware-abstraction layer: one joint-IO contract, several backends.

As python-can's ``BusABC.recv`` / ``_recv_internal``: the base class keeps the
contract (state checks, validation of what goes to the drives, counters) and a
backend fills in ``_start`` / ``_read`` / ``_write`` / ``_stop``. Backends register
by name (``sim``, ``can``, ``replay``) and are created with ``create_backend``.

The contract of ``write``: a command is a pair of finite torques within the
limits the HAL was opened with. The base class enforces it, so no backend can
send NaN or an out-of-limit torque whatever the caller does.
"""

from __future__ import annotations

import abc
import importlib
import math
from collections.abc import Callable

from rtcore.records import Command, DriveStatus, Measurement  # noqa: F401  (the HAL's data types)


class HalError(RuntimeError):
    """Opening or starting a backend failed (bad interface, missing log, ...)."""


class JointIO(abc.ABC):
    """Read / write the two joint drives. Lifecycle: start() -> (read, write)* -> stop()."""

    name = "abstract"
    # What the hardware does between a cycle's write and the next read, for a backend that
    # simulates it in the controller's own thread: that backend defines the method
    # ``between_cycles()``, and the executive runs it in the slack after each cycle. None:
    # the hardware lives its period elsewhere (real drives, another process, a log).
    between_cycles: Callable[[], None] | None = None

    def __init__(self, torque_limit_nm: tuple[float, float]):
        self.torque_limit_nm = (float(torque_limit_nm[0]), float(torque_limit_nm[1]))
        self.started = False
        self.rejected_commands = 0

    def start(self) -> None:
        if not self.started:
            self._start()
            self.started = True

    def stop(self) -> None:
        if self.started:
            self.started = False
            self._stop()

    def read(self) -> Measurement:
        if not self.started:
            raise HalError(f"{self.name}: read() before start()")
        return self._read()

    def write(self, command: Command) -> None:
        if not self.started:
            raise HalError(f"{self.name}: write() before start()")
        t2, t3 = command.torque_nm
        l2, l3 = self.torque_limit_nm
        if not (math.isfinite(t2) and math.isfinite(t3) and abs(t2) <= l2 and abs(t3) <= l3):
            # Never forward it: the drives get zero torque, and the caller's counters show it.
            self.rejected_commands += 1
            command = Command((0.0, 0.0), enable=command.enable)
        self._write(command)

    def __enter__(self) -> JointIO:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    @abc.abstractmethod
    def _start(self) -> None: ...

    @abc.abstractmethod
    def _read(self) -> Measurement: ...

    @abc.abstractmethod
    def _write(self, command: Command) -> None: ...

    def _stop(self) -> None:
        pass


# Backend name -> "module:factory", imported when first asked for (as python-can's BACKENDS
# table): a backend whose module cannot be imported fails by name, and only when it is used.
BACKENDS: dict[str, str] = {
    "sim": "rtcore.drivers.sim:SimJointIO",
    "can": "rtcore.drivers.can.backend:create_can_backend",
    "replay": "rtcore.drivers.mcap_replay:ReplayJointIO",
}


def create_backend(name: str, **kwargs) -> JointIO:
    """The HAL backend ``name`` (a key of ``BACKENDS``) built with ``kwargs``."""
    try:
        module, _, factory = BACKENDS[name].partition(":")
    except KeyError:
        raise HalError(f"unknown HAL backend {name!r} (known: {', '.join(sorted(BACKENDS))})") from None
    try:
        make = getattr(importlib.import_module(module), factory)
    except ImportError as exc:
        raise HalError(f"HAL backend {name!r}: cannot import {module}: {exc}") from exc
    return make(**kwargs)
