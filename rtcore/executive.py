"""The fixed-rate cyclic executive.

Cycle k is released at ``start + k * period`` (absolute: never "sleep(period)").
Each release the executive runs its tasks in their fixed order, times each one,
and applies the overrun policy:

- a task over its budget is counted (per task) and warned about, rate limited;
- an optional task is skipped when the cycle has already used ``cycle_budget_us``
  by the time its turn comes (or the cycle started late by more than that);
- a cycle that ends after its deadline (release + period) is a deadline miss;
  when the next release has already passed by more than one period, the lost
  periods are skipped (counted, not run back to back);
- after ``max_consecutive_misses`` misses in a row the executive stops and calls
  the safe-stop hook.

A task may also ask for a safe stop (drive fault, NaN torque) through
``request_safe_stop``. Outcomes are ``RunResult`` records, not exceptions.
"""

from __future__ import annotations

import enum
import time
import traceback
from dataclasses import dataclass, field
from typing import Callable

from rtcore.clock import Clock, FakeClock
from rtcore.timing import Histogram


@dataclass(frozen=True)
class Task:
    name: str
    run: Callable[[int], None]          # called with the cycle index k
    budget_us: float
    every: int = 1                      # runs on cycles with k % every == 0
    optional: bool = False              # may be skipped in an overrunning cycle


@dataclass(frozen=True)
class OverrunPolicy:
    cycle_budget_us: float              # optional tasks are skipped past this
    max_consecutive_misses: int = 10    # then: safe stop
    warn_interval_s: float = 1.0        # at most one warning per interval


class StopReason(enum.Enum):
    COMPLETED = "completed"              # ran the requested number of cycles
    REQUESTED = "requested"              # request_stop (SIGINT/SIGTERM, end of scenario)
    SAFE_STOP = "safe_stop"              # a task asked for it (drive fault, bad torque, ...)
    DEADLINE_MISSES = "deadline_misses"  # too many consecutive deadline misses
    TASK_ERROR = "task_error"            # a task raised: a bug, stopped safely


@dataclass
class TaskStats:
    name: str
    budget_us: float
    time_us: Histogram = field(default_factory=Histogram)
    overruns: int = 0
    skipped: int = 0
    last_ns: int = 0


@dataclass
class ExecutiveStats:
    tasks: dict[str, TaskStats]
    wake_latency_us: Histogram = field(default_factory=Histogram)
    response_time_us: Histogram = field(default_factory=Histogram)
    cycle_compute_us: Histogram = field(default_factory=Histogram)
    cycles: int = 0
    deadline_misses: int = 0
    skipped_periods: int = 0
    warnings: int = 0
    warnings_suppressed: int = 0

    def as_dict(self) -> dict:
        return {
            "cycles": self.cycles,
            "deadline_misses": self.deadline_misses,
            "skipped_periods": self.skipped_periods,
            "wake_latency_us": self.wake_latency_us.summary().as_dict(),
            "response_time_us": self.response_time_us.summary().as_dict(),
            "cycle_compute_us": self.cycle_compute_us.summary().as_dict(),
            "tasks": {
                n: dict(s.time_us.summary().as_dict(), budget_us=s.budget_us,
                        overruns=s.overruns, skipped=s.skipped)
                for n, s in self.tasks.items()
            },
        }


@dataclass(frozen=True)
class RunResult:
    reason: StopReason
    cycles: int                         # cycles run
    last_cycle: int                     # index k of the last cycle run
    detail: str = ""


class Executive:
    """Runs ``tasks`` every ``period_ns`` on ``clock``; see the module docstring."""

    def __init__(self, tasks: list[Task], period_ns: int, clock: Clock, policy: OverrunPolicy,
                 *, response_task: str = "write",
                 on_safe_stop: Callable[[str], None] | None = None,
                 on_warning: Callable[[str], None] | None = None):
        names = [t.name for t in tasks]
        if len(set(names)) != len(names):
            raise ValueError(f"task names must be unique: {names}")
        self.tasks = list(tasks)
        self.period_ns = int(period_ns)
        self.clock = clock
        self.policy = policy
        self.response_task = response_task
        self.on_safe_stop = on_safe_stop
        self.on_warning = on_warning
        self.stats = ExecutiveStats({t.name: TaskStats(t.name, t.budget_us) for t in tasks})
        self._task_stats = [self.stats.tasks[t.name] for t in tasks]
        # Lockstep clocks do not advance while tasks run: time the tasks on the CPU.
        # A FakeClock is the test's scripted time, so tasks are timed on it.
        self._timer = clock.now_ns if isinstance(clock, FakeClock) else time.perf_counter_ns
        self._stop: tuple[StopReason, str] | None = None
        self._last_warn_ns = None
        self.start_ns = 0
        self.cycle = 0
        self.release_ns = 0
        self.wake_latency_ns = 0
        self.consecutive_misses = 0
        self.cycle_skipped_mask = 0      # bit i: task i skipped this cycle (for the record)
        self.cycle_overrun_mask = 0      # bit i: task i over budget this cycle

    # -- control ------------------------------------------------------------------------
    def request_stop(self, detail: str = "") -> None:
        if self._stop is None:
            self._stop = (StopReason.REQUESTED, detail)

    def request_safe_stop(self, detail: str) -> None:
        if self._stop is None or self._stop[0] is StopReason.REQUESTED:
            self._stop = (StopReason.SAFE_STOP, detail)

    def task_time_ns(self, name: str) -> int:
        """Duration of ``name`` in the current cycle (the previous one, for later tasks)."""
        return self.stats.tasks[name].last_ns

    def _warn(self, text: str) -> None:
        now = self.clock.now_ns()
        interval = int(self.policy.warn_interval_s * 1e9)
        if self._last_warn_ns is not None and now - self._last_warn_ns < interval:
            self.stats.warnings_suppressed += 1
            return
        self._last_warn_ns = now
        self.stats.warnings += 1
        if self.on_warning is not None:
            self.on_warning(text)

    # -- the loop -----------------------------------------------------------------------
    def run(self, max_cycles: int | None = None) -> RunResult:
        clock, period = self.clock, self.period_ns
        lockstep = clock.is_lockstep
        timer = self._timer
        stats = self.stats
        cycle_budget_ns = int(self.policy.cycle_budget_us * 1000)
        self.start_ns = start = clock.now_ns()
        k = 0
        ran = 0
        last_k = -1
        while True:
            if self._stop is not None:
                break
            if max_cycles is not None and k >= max_cycles:
                self._stop = (StopReason.COMPLETED, "")
                break
            release = start + k * period
            wake = clock.sleep_until(release)
            latency = wake - release
            self.cycle, self.release_ns, self.wake_latency_ns = k, release, latency
            if not lockstep:
                stats.wake_latency_us.add(latency / 1000.0)
            skipped_mask = overrun_mask = 0
            compute = 0
            cycle_t0 = timer()
            try:
                for i, task in enumerate(self.tasks):
                    ts = self._task_stats[i]
                    if k % task.every:
                        continue
                    if task.optional and latency + (timer() - cycle_t0) > cycle_budget_ns:
                        ts.skipped += 1
                        skipped_mask |= 1 << i
                        continue
                    t0 = timer()
                    task.run(k)
                    dt = timer() - t0
                    ts.last_ns = dt
                    compute += dt
                    ts.time_us.add(dt / 1000.0)
                    if dt > ts.budget_us * 1000.0:
                        ts.overruns += 1
                        overrun_mask |= 1 << i
                        self._warn(f"cycle {k}: task {task.name} took {dt / 1000:.1f} us "
                                   f"(budget {ts.budget_us:g} us)")
                    if task.name == self.response_task and not lockstep:
                        stats.response_time_us.add((clock.now_ns() - release) / 1000.0)
                    self.cycle_skipped_mask, self.cycle_overrun_mask = skipped_mask, overrun_mask
            except Exception as exc:  # a bug in a task: stop safely, report it, do not hide it
                self._stop = (StopReason.TASK_ERROR,
                              f"cycle {k}: task {task.name} raised "
                              f"{''.join(traceback.format_exception_only(exc)).strip()}")
                ran += 1
                last_k = k
                break
            stats.cycle_compute_us.add(compute / 1000.0)
            ran += 1
            last_k = k
            stats.cycles = ran
            k += 1
            if lockstep:
                continue
            end = clock.now_ns()
            if end > release + period:
                stats.deadline_misses += 1
                self.consecutive_misses += 1
                if self.consecutive_misses >= self.policy.max_consecutive_misses:
                    self._stop = (StopReason.DEADLINE_MISSES,
                                  f"{self.consecutive_misses} consecutive deadline misses at cycle {k - 1}")
                    break
                # Skip every period whose release has passed by more than a whole period.
                behind = (end - start) // period
                if behind > k:
                    stats.skipped_periods += behind - k
                    k = behind
            else:
                self.consecutive_misses = 0
        stats.cycles = ran
        reason, detail = self._stop
        if reason in (StopReason.SAFE_STOP, StopReason.DEADLINE_MISSES, StopReason.TASK_ERROR):
            if self.on_safe_stop is not None:
                self.on_safe_stop(detail)
        return RunResult(reason, ran, last_k, detail)
