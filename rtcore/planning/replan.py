"""Replanning off the control thread (Sec. V: a saturation fault is accommodated by
repeating the planning steps), swapped in between cycles.

``request`` hands a small ``ReplanRequest`` to a worker and returns at once; the loop
calls ``poll(k)`` each cycle and swaps the trajectory in the cycle it gets one.

Two workers, one contract:

- ``ThreadedReplanner`` (lockstep clocks): a thread. Nothing is real time and the
  result must not depend on how fast the machine is, so the swap happens exactly
  ``latency_cycles`` after the request (``poll`` waits for the worker then).
- ``ProcessReplanner`` (wall clock): a process forked before the loop starts, idle on a
  pipe. Planning is Python-heavy (toppra, the viscous iteration) and a busy thread
  would take the GIL from the control thread for up to the 5 ms switch interval; a
  process takes nothing from it. ``poll`` never waits: the swap happens in the first
  cycle after the plan has arrived (and not before ``latency_cycles``).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from rtcore.planning.topp import PlanFailure, PlanningError
from rtcore.planning.trajectory import Trajectory


@dataclass(frozen=True)
class ReplanRequest:
    """Everything a plan needs, small enough to cross a pipe."""

    cycle: int
    t_s: float
    q_rad: tuple[float, float]
    qd_rad_s: tuple[float, float]
    torque_limit_nm: tuple[float, float]      # what the drives can really deliver
    s_ref: float | None                       # path parameter of the reference at the request
    metadata: dict                            # the trajectory in force's (gains, margins)
    slowdown: float | None = None             # time scaling: the speed relative to the trajectory in force
    trajectory: Trajectory | None = None      # the trajectory in force ...
    row_k: int = 0                            # ... and the cycle on it of the request (k - traj_k0)
    learned_theta: object = None              # the fault estimator's weights once it has an alarm (ndarray)


def make_request(k: int, period_s: float, q, qd, torque_limit_nm, loop, slowdown=None) -> ReplanRequest:
    """A plan from the loop's state at cycle k: re-timed within ``torque_limit_nm`` with what
    the fault estimator has learned since its alarm, or with ``slowdown`` the trajectory in
    force time-scaled (``rtcore.planning.trajectory.time_scaled``). The request carries the
    trajectory in force and a copy of the weights (a one-off pickle of some 50 kB when it
    crosses to the planning process)."""
    traj = loop.trajectory
    row = traj.index(k - loop.traj_k0)
    s_ref = float(traj.s[row]) if traj.s is not None else None
    limit = None if torque_limit_nm is None else (float(torque_limit_nm[0]), float(torque_limit_nm[1]))
    est = getattr(loop, "fault_estimator", None)
    theta = est.theta.copy() if est is not None and getattr(loop, "alarm_time_s", None) is not None else None
    return ReplanRequest(k, k * period_s, (float(q[0]), float(q[1])), (float(qd[0]), float(qd[1])),
                         limit, s_ref, dict(traj.metadata), slowdown, traj, k - loop.traj_k0, theta)


@dataclass(frozen=True)
class ReplanResult:
    trajectory: Trajectory | None
    planning_time_s: float
    error: str = ""
    no_speed_fits: bool = False       # the torque left cannot hold the arm on the path even at rest


def _failed(exc: Exception, planning_time_s: float) -> ReplanResult:
    static = isinstance(exc, PlanningError) and exc.reason in (PlanFailure.STATIC_TORQUE,
                                                                 PlanFailure.INVALID_LIMITS)
    return ReplanResult(None, planning_time_s, f"{type(exc).__name__}: {exc}", static)


class ThreadedReplanner:
    def __init__(self, plan: Callable[[ReplanRequest], Trajectory], *, lockstep: bool,
                 latency_cycles: int, period_s: float):
        self.plan = plan
        self.lockstep = lockstep
        self.latency_cycles = latency_cycles
        self.period_s = period_s
        self._thread: threading.Thread | None = None
        self._result: ReplanResult | None = None
        self._request: ReplanRequest | None = None
        self.results: list[ReplanResult] = []

    def request(self, k: int, q, qd, torque_limit_nm, loop, slowdown=None) -> None:
        if self._thread is not None:
            return                                # one plan at a time; the first one stands
        req = make_request(k, self.period_s, q, qd, torque_limit_nm, loop, slowdown)
        self._request = req
        self._result = None
        self._thread = threading.Thread(target=self._work, args=(req,), name="rtcore-replan", daemon=True)
        self._thread.start()

    def _work(self, req: ReplanRequest) -> None:
        t0 = time.perf_counter()
        try:
            traj = self.plan(req)
            self._result = ReplanResult(traj, time.perf_counter() - t0)
        except Exception as exc:  # noqa: BLE001  reported through poll(); the loop keeps its trajectory
            self._result = _failed(exc, time.perf_counter() - t0)

    def start(self) -> ThreadedReplanner:
        return self

    def close(self) -> None:
        if self._thread is not None:
            self._thread.join()

    @property
    def requested_at(self) -> int:
        """Cycle of the last request."""
        return self._request.cycle if self._request is not None else 0

    def poll(self, k: int) -> ReplanResult | None:
        """The plan's result once it may be swapped in (``trajectory`` None: it failed)."""
        if self._thread is None or k < self._request.cycle + self.latency_cycles:
            return None
        if self.lockstep:
            self._thread.join()
        elif self._thread.is_alive():
            return None
        result = self._result
        self._thread = None
        self.results.append(result)
        return result


def _serve(plan, conn, parent_end) -> None:
    """The replanning process: one request in, one result out, until the pipe closes."""
    # The fork inherited the parent's end too: close it, or the parent closing its own
    # copy would never reach this process as end-of-file.
    parent_end.close()
    while True:
        try:
            req = conn.recv()
        except (EOFError, OSError):
            return
        t0 = time.perf_counter()
        try:
            result = ReplanResult(plan(req), time.perf_counter() - t0)
        except Exception as exc:  # noqa: BLE001  travels back; the loop keeps its trajectory
            result = _failed(exc, time.perf_counter() - t0)
        conn.send(result)


class ProcessReplanner:
    """See the module docstring. ``start()`` before the loop (it forks), ``close()`` after."""

    def __init__(self, plan: Callable[[ReplanRequest], Trajectory], *, latency_cycles: int, period_s: float):
        self.plan = plan
        self.latency_cycles = latency_cycles
        self.period_s = period_s
        self.results: list[ReplanResult] = []
        self._request: ReplanRequest | None = None
        self._busy = False
        self._proc = self._conn = None

    def start(self) -> ProcessReplanner:
        import multiprocessing as mp

        ctx = mp.get_context("fork")      # the child inherits the plan closure, no pickling of it
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(self.plan, child, self._conn), name="rtcore-replan",
                                 daemon=True)
        self._proc.start()
        child.close()
        return self

    def close(self) -> None:
        if self._proc is not None:
            self._conn.close()
            self._proc.join(timeout=5)
            if self._proc.is_alive():
                self._proc.kill()
            self._proc = None

    @property
    def requested_at(self) -> int:
        return self._request.cycle if self._request is not None else 0

    def request(self, k: int, q, qd, torque_limit_nm, loop, slowdown=None) -> None:
        if self._busy or self._proc is None:
            return
        self._request = make_request(k, self.period_s, q, qd, torque_limit_nm, loop, slowdown)
        self._conn.send(self._request)
        self._busy = True

    def poll(self, k: int) -> ReplanResult | None:
        """The plan's result once it has arrived (``trajectory`` None: it failed); never waits."""
        if not self._busy or k < self._request.cycle + self.latency_cycles or not self._conn.poll():
            return None
        result = self._conn.recv()
        self._busy = False
        self.results.append(result)
        return result
