"""The fixed-rate cyclic executive.

Cycle k is released at ``start + k * period`` (absolute: never "sleep(period)"), so
lateness never accumulates. Each release the executive runs its tasks in their fixed
order, times each one, and applies the overrun policy:

- a task over its budget is counted (per task, and in the cycle's overrun mask) and
  warned about, at most once per ``warn_interval_s`` (the rest are counted as
  suppressed, and not even formatted);
- an optional task is skipped when, at its turn, the time since the release (wake-up
  latency included) already exceeds ``cycle_budget_us``; it is counted per task and in
  the cycle's skipped mask (never under a lockstep clock, where the result must not depend
  on the machine's speed);
- a cycle that ends after its deadline (release + period) is a deadline miss; the
  next cycle then runs at once, late, unless its release too has passed by a whole
  period or more: such periods are skipped (counted in ``skipped_periods``, never run
  back to back), and the cycle run next is the latest whose release has passed;
- after ``max_consecutive_misses`` misses in a row the executive stops and calls the
  safe-stop hook (one on-time cycle ends a streak).

A task may ask for a safe stop (drive fault, NaN torque) through ``request_safe_stop``,
and anything may ask for a plain stop with ``request_stop``; both take effect after
the current cycle. A task that raises stops the executive (TASK_ERROR) and the
safe-stop hook runs. Outcomes are ``RunResult`` records, not exceptions.

Measured per cycle (constant memory: ``Histogram`` plus counters, nothing grows):
wake-up latency (wake - release), response time (release -> end of the
``response_task``, the HAL write), cycle compute (wake -> end of the last task; the
executive's bookkeeping between tasks counts in the task after it) and each task's time.
The cycle stores these raw in a preallocated ``SampleBatch``; they reach the histograms
in the slack after later cycles, one series a cycle with numpy (timed as
``accounting_us``; a step only where twice the last step's time, or half a period,
remains before the next release), and all of them when ``run`` returns: read the histograms after a
run, counters (cycles, misses, overruns) at any time. On a lockstep clock
release times are simulated, so only the compute times are measured.

``between_cycles`` (optional): work that belongs to the period rather than to the cycle,
run after a cycle's accounting and before sleeping to the next release, whenever the loop
goes on: a HAL that simulates its hardware in this thread lets the arm move there
(drivers/sim.py). Its time is measured apart (``between_cycles_us``), not in the cycle
compute; it delays the next wake-up if it runs past the release, and the wake-up latency
shows that. If it raises, the executive stops as for a task that raises.

``slack`` (optional): work that may wait for slack, e.g. folding a ``BoundedTrace``'s rows
into the run's figures (``fold_step``): called after the fold step, where its last call that
did work fits twice before the next release (or half a period remains; always under a
lockstep clock); it returns whether it did work, and only then is its time measured (in
``accounting_us``). If it raises, the executive stops as for a task that raises.

``watchdog`` (optional, a service manager's watchdog: rtcore run's sd_notify): called in
the slack after a completed cycle (after ``between_cycles``, before the fold) whenever the
loop goes on: after the first cycle, then after the first cycle that ends
``watchdog_interval_ns`` or more (task timer) after the end of the one that last fed it. It
is fed by completed cycles only: a task that hangs, or a hook that stalls between cycles,
stops it, and a cycle that raised is not followed by it. It must return at once (a
non-blocking send); if it raises, the executive stops as for a task that raises. Its cost
when set is a comparison a cycle, and the call when due; unset, a test of ``None``.
"""

from __future__ import annotations

import enum
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field

from rtcore.runtime.clock import Clock
from rtcore.runtime.timing import Histogram, SampleBatch


@dataclass(frozen=True)
class Task:
    name: str
    run: Callable[[int], None]          # called with the cycle index k
    budget_us: float
    every: int = 1                      # runs on cycles with k % every == 0
    optional: bool = False              # may be skipped in an overrunning cycle

    def __post_init__(self):
        if not self.budget_us > 0:
            raise ValueError(f"task {self.name}: budget_us must be > 0, got {self.budget_us}")
        if self.every < 1:
            raise ValueError(f"task {self.name}: every must be >= 1, got {self.every}")


@dataclass(frozen=True)
class OverrunPolicy:
    cycle_budget_us: float              # optional tasks are skipped past this (from the release)
    max_consecutive_misses: int = 10    # then: safe stop
    warn_interval_s: float = 1.0        # at most one warning per interval


class StopReason(enum.Enum):
    COMPLETED = "completed"              # ran up to the requested cycle index
    REQUESTED = "requested"              # request_stop (SIGINT/SIGTERM, end of scenario)
    SAFE_STOP = "safe_stop"              # a task asked for it (drive fault, bad torque, ...)
    DEADLINE_MISSES = "deadline_misses"  # too many consecutive deadline misses
    TASK_ERROR = "task_error"            # a task raised: a bug, stopped safely


SAFE_STOP_REASONS = frozenset({StopReason.SAFE_STOP, StopReason.DEADLINE_MISSES,
                               StopReason.TASK_ERROR})


@dataclass
class TaskStats:
    name: str
    budget_us: float
    time_us: Histogram = field(default_factory=Histogram)
    overruns: int = 0
    skipped: int = 0                    # optional task skipped in an overrunning cycle
    last_ns: int = 0                    # duration of its latest run


def _hook_failed(hook, name: str, last_k: int):
    """Run a between-cycles hook; None, or the stop a hook that raises causes (as a task's)."""
    try:
        hook()
    except Exception as exc:  # noqa: BLE001  as a task that raises
        return _hook_raised(exc, name, last_k)
    return None


def _hook_raised(exc: Exception, name: str, last_k: int) -> tuple:
    why = "".join(traceback.format_exception_only(exc)).strip()
    return (StopReason.TASK_ERROR, f"after cycle {last_k}: {name} raised {why}")


@dataclass
class ExecutiveStats:
    tasks: dict[str, TaskStats]
    wake_latency_us: Histogram = field(default_factory=Histogram)
    response_time_us: Histogram = field(default_factory=Histogram)
    cycle_compute_us: Histogram = field(default_factory=Histogram)
    between_cycles_us: Histogram = field(default_factory=Histogram)
    accounting_us: Histogram = field(default_factory=Histogram)   # folding the raw times, in the slack
    cycles: int = 0                     # cycles run (skipped periods are not cycles)
    deadline_misses: int = 0
    skipped_periods: int = 0
    longest_miss_streak: int = 0
    overruns: int = 0                   # task runs over budget, all tasks
    warnings: int = 0
    warnings_suppressed: int = 0
    first_cycle_compute_us: float | None = None     # cycle 0's compute (None: no cycle ran)

    def as_dict(self) -> dict:
        return {
            "cycles": self.cycles,
            "first_cycle_compute_us": self.first_cycle_compute_us,
            "deadline_misses": self.deadline_misses,
            "skipped_periods": self.skipped_periods,
            "longest_miss_streak": self.longest_miss_streak,
            "overruns": self.overruns,
            "warnings": self.warnings,
            "warnings_suppressed": self.warnings_suppressed,
            "wake_latency_us": self.wake_latency_us.summary().as_dict(),
            "response_time_us": self.response_time_us.summary().as_dict(),
            "cycle_compute_us": self.cycle_compute_us.summary().as_dict(),
            "between_cycles_us": self.between_cycles_us.summary().as_dict(),
            "accounting_us": self.accounting_us.summary().as_dict(),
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
    last_cycle: int                     # index k of the last cycle run (-1: none)
    detail: str = ""


class Executive:
    """Runs ``tasks`` every ``period_ns`` on ``clock``; see the module docstring."""

    def __init__(self, tasks: list[Task], period_ns: int, clock: Clock, policy: OverrunPolicy,
                 *, response_task: str = "write",
                 on_safe_stop: Callable[[str], None] | None = None,
                 on_warning: Callable[[str], None] | None = None,
                 between_cycles: Callable[[], None] | None = None,
                 slack: Callable[[], bool] | None = None,
                 watchdog: Callable[[], None] | None = None, watchdog_interval_ns: int = 0):
        names = [t.name for t in tasks]
        if len(set(names)) != len(names):
            raise ValueError(f"task names must be unique: {names}")
        if period_ns <= 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        if policy.max_consecutive_misses < 1:
            raise ValueError("max_consecutive_misses must be >= 1")
        self.tasks = list(tasks)
        self.period_ns = int(period_ns)
        self.clock = clock
        self.policy = policy
        self.response_task = response_task
        self.on_safe_stop = on_safe_stop
        self.on_warning = on_warning
        self.between_cycles = between_cycles
        self.slack = slack
        self.watchdog = watchdog                    # read when run() starts
        self.watchdog_interval_ns = int(watchdog_interval_ns)
        self.stats = ExecutiveStats({t.name: TaskStats(t.name, t.budget_us) for t in tasks})
        self._stop: tuple[StopReason, str] | None = None
        self._last_warn_ns: int | None = None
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

    def _warn_allowed(self) -> bool:
        now = self.clock.now_ns()
        if self._last_warn_ns is not None and \
                now - self._last_warn_ns < self.policy.warn_interval_s * 1e9:
            self.stats.warnings_suppressed += 1
            return False
        self._last_warn_ns = now
        self.stats.warnings += 1
        return True

    # -- the loop -----------------------------------------------------------------------
    def run(self, max_cycles: int | None = None) -> RunResult:
        """Run until a stop, or up to (not including) cycle index ``max_cycles``.

        ``max_cycles`` bounds the cycle index, i.e. the run's duration: skipped periods
        count towards it, so a run with skips runs fewer cycles than ``max_cycles``.
        """
        clock, period = self.clock, self.period_ns
        lockstep = clock.is_lockstep
        timer = clock.task_timer
        stats = self.stats
        between, between_add = self.between_cycles, stats.between_cycles_us.add_ns
        watchdog, watchdog_ns = self.watchdog, self.watchdog_interval_ns
        slack, slack_ns = self.slack, 0
        watchdog_due = -(1 << 62)     # the first completed cycle feeds it
        accounting_add = stats.accounting_us.add_ns
        cycle_budget_ns = self.policy.cycle_budget_us * 1000.0
        max_misses = self.policy.max_consecutive_misses
        # The cycle stores its times raw (series: wake-up, response, compute, then the tasks);
        # the histograms are filled from them in the slack after later cycles.
        batch = SampleBatch((stats.wake_latency_us, stats.response_time_us, stats.cycle_compute_us,
                             *(stats.tasks[t.name].time_us for t in self.tasks)))
        buf, stride = batch.rows, batch.stride
        fold_slack_ns = 0
        end_of_buf = batch.capacity * stride
        wake_bit, response_bit, compute_bit, first_task_bit = 1, 2, 4, 3
        # The series every cycle samples: the compute, and the wake-up unless time is simulated.
        row_mask = compute_bit | (0 if lockstep else wake_bit)
        # Everything a cycle needs per task, resolved once: the loop itself allocates nothing
        # but the ints and floats of its arithmetic.
        plan = tuple(
            (1 << i, 4 + i, t, t.run, t.every, t.optional, stats.tasks[t.name], t.budget_us * 1000.0,
             t.name == self.response_task and not lockstep)
            for i, t in enumerate(self.tasks))
        limit = max_cycles if max_cycles is not None else -1
        self.start_ns = start = clock.now_ns()
        k = 0
        ran = 0
        last_k = -1
        b = 0
        end = 0                      # the end of the last completed cycle (task timer)
        task = None
        try:
            while self._stop is None:
                if 0 <= limit <= k:
                    self._stop = (StopReason.COMPLETED, "")
                    break
                if ran:
                    if between is not None:
                        b0 = timer()
                        if (failed := _hook_failed(between, "between_cycles", last_k)) is not None:
                            self._stop = failed
                            break
                        between_add(timer() - b0)
                    # The watchdog: fed by completed cycles only, at most once per interval.
                    if watchdog is not None and end >= watchdog_due:
                        watchdog_due = end + watchdog_ns
                        if (failed := _hook_failed(watchdog, "watchdog", last_k)) is not None:
                            self._stop = failed
                            break
                    # A fold step only where it fits twice before the next release, or half a
                    # period remains (else a later cycle's slack: a batch has 512 cycles for
                    # its ~10 steps; one that the next batch finds unfinished is finished then).
                    if batch.pending and (lockstep or start + k * period - clock.now_ns() >= fold_slack_ns):
                        a0 = timer()
                        batch.fold_step()
                        fold_ns = timer() - a0
                        accounting_add(fold_ns)
                        fold_slack_ns = min(2 * fold_ns, period // 2)
                    if slack is not None and (lockstep or start + k * period - clock.now_ns() >= slack_ns):
                        a0 = timer()
                        try:
                            worked = slack()
                        except Exception as exc:  # noqa: BLE001  as a task that raises
                            self._stop = _hook_raised(exc, "slack", last_k)
                            break
                        if worked:
                            slack_used = timer() - a0
                            accounting_add(slack_used)
                            slack_ns = min(2 * slack_used, period // 2)
                release = start + k * period
                wake = clock.sleep_until(release)
                latency = wake - release
                self.cycle, self.release_ns, self.wake_latency_ns = k, release, latency
                self.cycle_skipped_mask = self.cycle_overrun_mask = 0
                ran_mask = 0
                response_ns = -1
                cycle_t0 = t0 = timer()
                # Time since the release, on the task timer: latency + (t - cycle_t0).
                since_release0 = latency - cycle_t0
                try:
                    # One timer read per task: a task's time runs from the end of the one before,
                    # so the executive's bookkeeping between them (well under 1 us) counts in it.
                    for bit, slot, task, run, every, optional, ts, budget_ns, is_response in plan:
                        if every != 1 and k % every:
                            ts.last_ns = 0          # the record shows it did not run this cycle
                            continue
                        # Under a lockstep clock nothing is late, and skipping on the CPU's
                        # time would make the run depend on the machine: never skip there.
                        if optional and not lockstep and since_release0 + t0 > cycle_budget_ns:
                            ts.skipped += 1
                            ts.last_ns = 0
                            self.cycle_skipped_mask |= bit
                            continue
                        run(k)
                        t1 = timer()
                        dt = t1 - t0
                        ts.last_ns = buf[b + slot] = dt
                        ran_mask |= bit
                        if dt > budget_ns:
                            ts.overruns += 1
                            stats.overruns += 1
                            self.cycle_overrun_mask |= bit
                            if self._warn_allowed() and self.on_warning is not None:
                                self.on_warning(f"cycle {k}: task {task.name} took {dt / 1000:.1f} us "
                                                f"(budget {ts.budget_us:g} us)")
                        if is_response:
                            response_ns = t1 - release
                        t0 = t1
                except Exception as exc:  # noqa: BLE001  a bug in a task: stop safely, report it
                    self._stop = (StopReason.TASK_ERROR,
                                  (f"cycle {k}: task {task.name} raised "
                                   f"{''.join(traceback.format_exception_only(exc)).strip()}"))
                    ran += 1
                    last_k = k
                    break
                end = timer()
                buf[b + 3] = end - cycle_t0
                buf[b + 2] = response_ns
                buf[b + 1] = latency
                buf[b] = (ran_mask << first_task_bit) | row_mask | (response_bit if response_ns >= 0 else 0)
                b += stride
                if b == end_of_buf:
                    # One statement: no signal can fall between the swap and the reset (the
                    # finally's flush(b) would take the fresh array for a full one).
                    forced, f0 = batch.pending, timer()
                    buf, b = batch.full(), 0
                    if forced:      # the slack never reached some series: they were folded now
                        end = timer()
                        accounting_add(end - f0)
                ran += 1
                last_k = k
                stats.cycles = ran
                k += 1
                if lockstep:
                    continue
                if end > release + period:
                    stats.deadline_misses += 1
                    self.consecutive_misses += 1
                    stats.longest_miss_streak = max(stats.longest_miss_streak, self.consecutive_misses)
                    if self.consecutive_misses >= max_misses:
                        if self._stop is None or self._stop[0] is StopReason.REQUESTED:
                            self._stop = (StopReason.DEADLINE_MISSES,
                                          (f"{self.consecutive_misses} consecutive deadline misses "
                                           f"at cycle {k - 1}"))
                        break
                    # The latest release that has passed: every period before it is lost (within
                    # the run: periods past its end are not skipped ones).
                    latest = (end - start) // period
                    if 0 <= limit < latest:
                        latest = limit
                    if latest > k:
                        stats.skipped_periods += latest - k
                        k = latest
                else:
                    self.consecutive_misses = 0
        finally:
            batch.flush(b)
        if batch.first_row is not None:
            stats.first_cycle_compute_us = batch.first_row[1 + 2] / 1000.0     # series 2: the compute
        stats.cycles = ran
        reason, detail = self._stop
        if reason in SAFE_STOP_REASONS and self.on_safe_stop is not None:
            self.on_safe_stop(detail)
        return RunResult(reason, ran, last_k, detail)
