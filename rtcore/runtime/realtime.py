"""Process set-up for a wall-clock control loop, as far as the kernel permits.

``RealtimeSession(cfg)`` is a context manager around the loop. On entry it applies
what ``cfg`` (a ``RealtimeConfig``) asks for, in this order, and records the outcome
of each as a ``SetupItem`` (granted / refused with the errno / not requested /
unavailable):

- ``cpus``:            os.sched_setaffinity of the calling thread;
- ``move_children``:   with ``cpus``, every thread of this process's child processes (the
                       MCAP writer, the replanner) onto the other CPUs, so that their work
                       does not run on the control CPU while the loop sleeps (it would evict
                       the loop's caches; measured, the cycle then costs 1.3-3x more);
- ``mlockall``:        libc mlockall(MCL_CURRENT | MCL_FUTURE): no page faults later;
- ``timer_slack_ns``:  prctl(PR_SET_TIMERSLACK) (the kernel ignores slack for RT threads,
                       so it matters when SCHED_FIFO is refused);
- ``cpu_dma_latency``: /dev/cpu_dma_latency opened and held at 0 while running (PM QoS:
                       no deep C-states, whose exit latency is tens of us);
- ``sched_fifo``:      os.sched_setscheduler(0, SCHED_FIFO, priority) for the calling thread
                       (a thread started later inherits it: start helpers before);
- ``gc_freeze``:       gc.collect() then gc.freeze(): the start-up heap moves to the
                       permanent generation, later collections do not walk it;
- ``gc_disable``:      gc.disable() while the loop runs (a full collection costs several ms);
                       the loop must then make no reference cycles.

It also checks that the caller is the only Python thread (``threads``): another busy
Python thread can hold the GIL for the whole switch interval (5 ms by default).

On exit everything is undone in reverse order (scheduler, affinity, slack, memory
locks, the latency request, the collector), whatever happened in the loop.

A helper thread started while a session is in force inherits SCHED_FIFO and the control
CPU: at the same FIFO priority the control thread cannot preempt it, and it holds the GIL
for up to the switch interval. Such a thread (the replanner) calls ``demote_thread()``
first: SCHED_OTHER, and the CPUs the process had before the session.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import enum
import errno
import gc
import os
import struct
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Self

from rtcore.config import RealtimeConfig

MCL_CURRENT, MCL_FUTURE = 1, 2
PR_SET_TIMERSLACK, PR_GET_TIMERSLACK = 29, 30
CPU_DMA_LATENCY = "/dev/cpu_dma_latency"


class Grant(enum.Enum):
    GRANTED = "granted"
    REFUSED = "refused"              # the kernel said no (errno in the detail)
    NOT_REQUESTED = "not requested"  # the config did not ask for it
    UNAVAILABLE = "unavailable"      # not on this platform / no such device


@dataclass(frozen=True)
class SetupItem:
    """Outcome of one set-up step; ``detail`` says what was set, or why not."""

    name: str
    grant: Grant
    detail: str = ""

    def as_dict(self) -> dict:
        return {"name": self.name, "grant": self.grant.value, "detail": self.detail}

    def __str__(self) -> str:
        return f"{self.name:<16}{self.grant.value:<14}{self.detail}"


def _errno_text(exc: OSError | int) -> str:
    code = exc if isinstance(exc, int) else (exc.errno or 0)
    name = errno.errorcode.get(code, f"errno {code}")
    return f"{name}: {os.strerror(code)}"


_libc = None


def _libc_handle():
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    return _libc


def _libc_call(name: str, *args) -> int:
    """Call libc ``name``; 0 on success, else the errno (raises AttributeError if absent)."""
    fn = getattr(_libc_handle(), name)
    ctypes.set_errno(0)
    rc = fn(*args)
    return ctypes.get_errno() if rc == -1 else 0


_CPUS_BEFORE: set[int] | None = None     # the process's CPUs before the session, for helpers


def demote_thread() -> None:
    """Make the calling (helper) thread an ordinary one: SCHED_OTHER, off the control CPU.

    Best effort and silent: a thread that cannot be demoted runs on as it is.
    """
    with contextlib.suppress(OSError, AttributeError):
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError, AttributeError):
        if _CPUS_BEFORE:
            os.sched_setaffinity(0, _CPUS_BEFORE)


def child_pids(parent: int | None = None) -> list[int]:
    """Processes whose parent is ``parent`` (this process by default), from /proc."""
    parent = os.getpid() if parent is None else parent
    out = []
    with contextlib.suppress(OSError):
        for entry in os.scandir("/proc"):
            if not entry.name.isdigit():
                continue
            try:
                stat = Path(entry.path, "stat").read_text()
            except OSError:
                continue
            fields = stat.rpartition(")")[2].split()
            if len(fields) > 1 and int(fields[1]) == parent:
                out.append(int(entry.name))
    return sorted(out)


def _threads_of(pid: int) -> list[int]:
    try:
        return sorted(int(t) for t in os.listdir(f"/proc/{pid}/task"))
    except OSError:
        return []


def _set_affinity_if_alive(tid: int, cpus) -> None:
    with contextlib.suppress(OSError):
        os.sched_setaffinity(tid, cpus)


class RealtimeSession:
    """Apply ``cfg`` on entry (see the module docstring), undo it on exit.

    ``items`` holds one ``SetupItem`` per step after entry, in the order applied.
    """

    def __init__(self, cfg: RealtimeConfig):
        self.cfg = cfg
        self.items: list[SetupItem] = []
        self._undo: list = []

    # -- the steps --------------------------------------------------------------------
    def _affinity(self) -> SetupItem:
        cpus = self.cfg.cpus
        if not cpus:
            return SetupItem("affinity", Grant.NOT_REQUESTED)
        if not hasattr(os, "sched_setaffinity"):
            return SetupItem("affinity", Grant.UNAVAILABLE, "no sched_setaffinity on this platform")
        global _CPUS_BEFORE
        before = os.sched_getaffinity(0)
        _CPUS_BEFORE = set(before)
        try:
            os.sched_setaffinity(0, cpus)
        except OSError as exc:
            return SetupItem("affinity", Grant.REFUSED,
                             f"CPUs {list(cpus)}: {_errno_text(exc)} (allowed: {sorted(before)})")
        self._undo.append(lambda: os.sched_setaffinity(0, before))
        return SetupItem("affinity", Grant.GRANTED, f"CPUs {sorted(os.sched_getaffinity(0))}")

    def _move_children(self) -> SetupItem:
        if not (self.cfg.move_children and self.cfg.cpus):
            return SetupItem("children", Grant.NOT_REQUESTED)
        if not hasattr(os, "sched_setaffinity") or not os.path.isdir("/proc"):
            return SetupItem("children", Grant.UNAVAILABLE, "needs /proc and sched_setaffinity")
        rest = sorted((_CPUS_BEFORE or os.sched_getaffinity(0)) - set(self.cfg.cpus))
        if not rest:
            return SetupItem("children", Grant.UNAVAILABLE, "no CPU besides the control CPUs")
        moved, refused = [], []
        for pid in child_pids():
            for tid in _threads_of(pid):
                try:
                    before = os.sched_getaffinity(tid)
                    os.sched_setaffinity(tid, rest)
                except OSError as exc:
                    if exc.errno != errno.ESRCH:        # a thread that ended meanwhile is fine
                        refused.append(f"{tid}: {_errno_text(exc)}")
                    continue
                self._undo.append(lambda t=tid, b=before: _set_affinity_if_alive(t, b))
            moved.append(pid)
        if refused:
            return SetupItem("children", Grant.REFUSED, "; ".join(refused))
        if not moved:
            return SetupItem("children", Grant.GRANTED, "no child processes")
        return SetupItem("children", Grant.GRANTED,
                         f"{len(moved)} child process(es) to CPUs {rest}: pids {moved}")

    def _mlockall(self) -> SetupItem:
        if not self.cfg.mlockall:
            return SetupItem("mlockall", Grant.NOT_REQUESTED)
        try:
            err = _libc_call("mlockall", MCL_CURRENT | MCL_FUTURE)
        except (OSError, AttributeError) as exc:
            return SetupItem("mlockall", Grant.UNAVAILABLE, f"no libc mlockall: {exc}")
        if err:
            return SetupItem("mlockall", Grant.REFUSED, _errno_text(err))
        self._undo.append(lambda: _libc_call("munlockall"))
        return SetupItem("mlockall", Grant.GRANTED, "MCL_CURRENT | MCL_FUTURE")

    def _timer_slack(self) -> SetupItem:
        slack = self.cfg.timer_slack_ns
        if not slack:
            return SetupItem("timer_slack", Grant.NOT_REQUESTED)
        if not sys.platform.startswith("linux"):
            return SetupItem("timer_slack", Grant.UNAVAILABLE, "prctl is Linux only")
        try:
            prctl = _libc_handle().prctl
        except (OSError, AttributeError) as exc:
            return SetupItem("timer_slack", Grant.UNAVAILABLE, f"no libc prctl: {exc}")
        prctl.restype = ctypes.c_int
        before = prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
        err = _libc_call("prctl", PR_SET_TIMERSLACK, ctypes.c_ulong(slack), 0, 0, 0)
        if err:
            return SetupItem("timer_slack", Grant.REFUSED, _errno_text(err))
        now = prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
        if before > 0:
            self._undo.append(lambda: _libc_call("prctl", PR_SET_TIMERSLACK, ctypes.c_ulong(before),
                                                 0, 0, 0))
        return SetupItem("timer_slack", Grant.GRANTED, f"{now} ns (was {before} ns)")

    def _dma_latency(self) -> SetupItem:
        if not self.cfg.cpu_dma_latency:
            return SetupItem("cpu_dma_latency", Grant.NOT_REQUESTED)
        try:
            fd = os.open(CPU_DMA_LATENCY, os.O_WRONLY)
        except FileNotFoundError:
            return SetupItem("cpu_dma_latency", Grant.UNAVAILABLE, f"no {CPU_DMA_LATENCY}")
        except OSError as exc:
            return SetupItem("cpu_dma_latency", Grant.REFUSED, f"{CPU_DMA_LATENCY}: {_errno_text(exc)}")
        try:
            os.write(fd, struct.pack("i", 0))
        except OSError as exc:
            os.close(fd)
            return SetupItem("cpu_dma_latency", Grant.REFUSED, f"write: {_errno_text(exc)}")
        # The request holds for as long as the file stays open.
        self._undo.append(lambda: os.close(fd))
        return SetupItem("cpu_dma_latency", Grant.GRANTED, "0 us, held open")

    def _sched_fifo(self) -> SetupItem:
        if not self.cfg.sched_fifo:
            return SetupItem("sched_fifo", Grant.NOT_REQUESTED)
        if not hasattr(os, "sched_setscheduler"):
            return SetupItem("sched_fifo", Grant.UNAVAILABLE, "no sched_setscheduler on this platform")
        prio = self.cfg.priority
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        except OSError as exc:
            return SetupItem("sched_fifo", Grant.REFUSED, f"priority {prio}: {_errno_text(exc)}")
        self._undo.append(lambda: os.sched_setscheduler(0, policy, param))
        return SetupItem("sched_fifo", Grant.GRANTED, f"priority {prio}")

    def _gc_freeze(self) -> SetupItem:
        if not self.cfg.gc_freeze:
            return SetupItem("gc_freeze", Grant.NOT_REQUESTED)
        gc.collect()
        gc.freeze()
        self._undo.append(gc.unfreeze)
        return SetupItem("gc_freeze", Grant.GRANTED, f"{gc.get_freeze_count()} objects frozen")

    def _gc_disable(self) -> SetupItem:
        if not self.cfg.gc_disable:
            return SetupItem("gc_disable", Grant.NOT_REQUESTED)
        was_enabled = gc.isenabled()
        gc.disable()
        if was_enabled:
            self._undo.append(gc.enable)
        return SetupItem("gc_disable", Grant.GRANTED, "collector off inside the loop")

    @staticmethod
    def _threads() -> SetupItem:
        others = [t.name for t in threading.enumerate() if t is not threading.current_thread()]
        if others:
            return SetupItem("threads", Grant.REFUSED,
                             f"{len(others)} other Python thread(s) share the GIL: {', '.join(others)}")
        return SetupItem("threads", Grant.GRANTED, "the only Python thread")

    # -- context manager --------------------------------------------------------------
    def __enter__(self) -> Self:
        self.items = []
        self._undo = []
        try:
            for step in (self._affinity, self._move_children, self._mlockall, self._timer_slack, self._dma_latency,
                         self._sched_fifo, self._threads, self._gc_freeze, self._gc_disable):
                self.items.append(step())
        except BaseException:
            self._restore()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self._restore()

    def _restore(self) -> None:
        while self._undo:
            undo = self._undo.pop()
            try:
                undo()
            except OSError:  # undoing is best effort: the process is leaving the loop anyway
                pass

    def granted(self, name: str) -> bool:
        return any(i.name == name and i.grant is Grant.GRANTED for i in self.items)

    def as_list(self) -> list[dict]:
        return [i.as_dict() for i in self.items]
