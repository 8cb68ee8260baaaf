"""Replanning off the control thread (Sec. V: a saturation fault is accommodated by
repeating the planning steps), swapped in between cycles.

``ThreadedReplanner.request`` hands a ``ReplanRequest`` to a worker thread and returns
at once; the loop calls ``poll(k)`` each cycle and swaps the trajectory in the cycle
it gets one. The planner is numpy / toppra work that releases the GIL for most of its
time; it runs at most once per fault, never in the loop.

Under a lockstep clock nothing is real time and the result must not depend on how
fast the machine is, so the swap happens exactly ``latency_cycles`` after the request
(``poll`` waits for the worker then). Under a wall clock the swap happens in the first
cycle after the plan is ready, but not before ``latency_cycles``.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable

from rtcore.trajectory import Trajectory


@dataclass(frozen=True)
class ReplanRequest:
    cycle: int
    t_s: float
    q_rad: tuple[float, float]
    qd_rad_s: tuple[float, float]
    torque_limit_nm: tuple[float, float]      # what the drives can really deliver
    trajectory: Trajectory                    # the one in force
    cycle_in_trajectory: int                  # its row at the request


@dataclass(frozen=True)
class ReplanResult:
    trajectory: Trajectory | None
    planning_time_s: float
    error: str = ""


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

    def request(self, k: int, q, qd, torque_limit_nm, loop) -> None:
        if self._thread is not None:
            return                                # one plan at a time; the first one stands
        req = ReplanRequest(k, k * self.period_s, tuple(q), tuple(qd), tuple(torque_limit_nm),
                            loop.trajectory, k - loop.traj_k0)
        self._request = req
        self._result = None
        self._thread = threading.Thread(target=self._work, args=(req,), name="rtcore-replan", daemon=True)
        self._thread.start()

    def _work(self, req: ReplanRequest) -> None:
        t0 = time.perf_counter()
        try:
            traj = self.plan(req)
            self._result = ReplanResult(traj, time.perf_counter() - t0)
        except Exception as exc:  # reported through poll(); the loop keeps its trajectory
            self._result = ReplanResult(None, time.perf_counter() - t0, f"{type(exc).__name__}: {exc}")

    @property
    def requested_at(self) -> int:
        """Cycle of the last request."""
        return self._request.cycle if self._request is not None else 0

    def poll(self, k: int) -> Trajectory | None:
        if self._thread is None or k < self._request.cycle + self.latency_cycles:
            return None
        if self.lockstep:
            self._thread.join()
        elif self._thread.is_alive():
            return None
        result = self._result
        self._thread = None
        self.results.append(result)
        return result.trajectory

    @property
    def failed(self) -> bool:
        return bool(self.results) and self.results[-1].trajectory is None
