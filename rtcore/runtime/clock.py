"""Clocks for the cyclic executive: one interface, three implementations.

``SimClock``  lockstep: time jumps to each release, never sleeps (batch simulation,
              replay); tasks are timed on the CPU (perf_counter_ns).
``WallClock`` absolute releases on CLOCK_MONOTONIC: sleep until ``spin_us`` before the
              release (since 3.11, time.sleep is an absolute clock_nanosleep on the
              monotonic clock), then spin. It keeps a histogram of how late each sleep
              itself woke (the "sleep overshoot"), which says whether ``spin_us`` covers
              the kernel's wake-up latency on this machine.
``FakeClock`` (tests) scripted time: tasks consume time with ``advance(ns)``, a test can
              make the next wake-up late with ``delay_next_wake(ns)``; deadlines can be
              missed and tasks are timed on it, so every timing branch is deterministic.

All times are integer nanoseconds. ``task_timer`` is the clock the executive times tasks
with; for the non-lockstep clocks it shares the time base of ``now_ns`` so that
release, wake, task and deadline times can be subtracted from one another.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from rtcore.runtime.timing import Histogram


class Clock:
    """now_ns() and sleep_until(release_ns) -> wake time in ns.

    ``release_ns``: the release the last ``sleep_until`` slept to (the cycle in progress,
    late or not; None before the first): the instant a bus master's SYNC timer would have
    sampled the drives, which the simulated drives sample at (drivers/sim.py).
    """

    release_ns: int | None = None

    def now_ns(self) -> int:
        raise NotImplementedError

    def sleep_until(self, deadline_ns: int) -> int:
        raise NotImplementedError

    @property
    def is_lockstep(self) -> bool:
        """True when time does not pass while tasks run (no deadlines can be missed)."""
        return False

    @property
    def task_timer(self) -> Callable[[], int]:
        return self.now_ns


class SimClock(Clock):
    """Lockstep time: ``sleep_until`` jumps to the release (never backwards)."""

    def __init__(self, start_ns: int = 0):
        self._now = int(start_ns)

    def now_ns(self) -> int:
        return self._now

    def sleep_until(self, deadline_ns: int) -> int:
        self.release_ns = deadline_ns
        self._now = max(self._now, deadline_ns)
        return self._now

    def advance(self, dt_ns: int) -> None:
        """Let ``dt_ns`` of time pass, as if work took that long."""
        if dt_ns < 0:
            raise ValueError(f"time cannot go back ({dt_ns} ns)")
        self._now += int(dt_ns)

    @property
    def is_lockstep(self) -> bool:
        return True

    @property
    def task_timer(self) -> Callable[[], int]:
        # Simulated time stands still while a task runs: its cost is CPU time.
        return time.perf_counter_ns


class FakeClock(SimClock):
    """Scripted time for tests: not lockstep, tasks timed on it, late wake-ups on request."""

    def __init__(self, start_ns: int = 0):
        super().__init__(start_ns)
        self._late_ns = 0
        self.sleeps = 0

    def delay_next_wake(self, late_ns: int) -> None:
        """The next ``sleep_until`` wakes ``late_ns`` after its release (a preempted thread)."""
        if late_ns < 0:
            raise ValueError(f"a wake-up cannot be early ({late_ns} ns)")
        self._late_ns = int(late_ns)

    def sleep_until(self, deadline_ns: int) -> int:
        self.sleeps += 1
        super().sleep_until(deadline_ns)
        self._now += self._late_ns
        self._late_ns = 0
        return self._now

    @property
    def is_lockstep(self) -> bool:
        return False

    @property
    def task_timer(self) -> Callable[[], int]:
        return self.now_ns


class WallClock(Clock):
    """Sleep-then-spin to absolute releases on the monotonic clock.

    ``spin_us`` = 0 is plain sleeping (the wake-up is then as late as the kernel makes it).
    ``sleep_slice_us`` > 0 sleeps in pieces no longer than that (0: one sleep).
    ``sleep_overshoot_us``: per sleep, how far past its target (release - spin) the sleep
    returned; ``late_sleeps`` counts sleeps that returned after the release itself.
    """

    def __init__(self, spin_us: float = 150.0, sleep_slice_us: float = 0.0):
        if spin_us < 0:
            raise ValueError(f"spin_us must be >= 0, got {spin_us}")
        if sleep_slice_us < 0:
            raise ValueError(f"sleep_slice_us must be >= 0, got {sleep_slice_us}")
        self.spin_ns = round(spin_us * 1000)
        self.slice_ns = round(sleep_slice_us * 1000)
        self.sleep_overshoot_us = Histogram()
        self.late_sleeps = 0
        self.sleeps = 0           # time.sleep calls (more than one a period when sliced)

    @classmethod
    def from_timing(cls, timing) -> WallClock:
        """The clock ``timing`` (rtcore.config.TimingConfig) asks for."""
        return cls(timing.spin_us, timing.sleep_slice_us)

    def now_ns(self) -> int:
        return time.monotonic_ns()

    @property
    def task_timer(self) -> Callable[[], int]:
        return time.monotonic_ns

    def sleep_until(self, deadline_ns: int) -> int:
        self.release_ns = deadline_ns
        mono = time.monotonic_ns
        target = deadline_ns - self.spin_ns
        now = mono()
        if target > now:
            # Sliced: a virtual CPU idle for longer than the host's halt polling (KVM: 200 us)
            # is descheduled and comes back with cold caches (docs/realtime.md).
            if self.slice_ns:
                while target - now > self.slice_ns:
                    time.sleep(self.slice_ns * 1e-9)
                    self.sleeps += 1
                    now = mono()
            if target > now:
                time.sleep((target - now) * 1e-9)
                self.sleeps += 1
                now = mono()
            self.sleep_overshoot_us.add_ns(now - target)
            if now >= deadline_ns:
                self.late_sleeps += 1
                return now
        while now < deadline_ns:
            now = mono()
        return now
