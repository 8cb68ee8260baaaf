"""Clocks for the cyclic executive: one interface, three implementations.

``SimClock``  lockstep: time advances exactly to each deadline, never sleeps
              (batch simulation, replay, tests).
``WallClock`` absolute deadlines on CLOCK_MONOTONIC: sleep to ``spin_us`` before the
              deadline (since 3.11, time.sleep uses clock_nanosleep), then spin.
``FakeClock`` (tests) a SimClock whose tasks can consume time, to exercise overruns.
"""

from __future__ import annotations

import time


class Clock:
    """now_ns() and sleep_until(deadline_ns) -> wake time in ns."""

    def now_ns(self) -> int:
        raise NotImplementedError

    def sleep_until(self, deadline_ns: int) -> int:
        raise NotImplementedError

    @property
    def is_lockstep(self) -> bool:
        return False


class SimClock(Clock):
    """Lockstep time: ``sleep_until`` jumps to the deadline (never backwards)."""

    def __init__(self, start_ns: int = 0):
        self._now = start_ns

    def now_ns(self) -> int:
        return self._now

    def sleep_until(self, deadline_ns: int) -> int:
        if deadline_ns > self._now:
            self._now = deadline_ns
        return self._now

    def advance(self, dt_ns: int) -> None:
        """Let time pass as if work took ``dt_ns`` (FakeClock behaviour for tests)."""
        self._now += dt_ns

    @property
    def is_lockstep(self) -> bool:
        return True


class FakeClock(SimClock):
    """A SimClock that is not lockstep for the executive: deadlines can be missed."""

    @property
    def is_lockstep(self) -> bool:
        return False


class WallClock(Clock):
    """Sleep-then-spin to absolute deadlines on the monotonic clock."""

    def __init__(self, spin_us: float = 150.0):
        self.spin_ns = int(spin_us * 1000)

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until(self, deadline_ns: int) -> int:
        now = time.monotonic_ns()
        remaining = deadline_ns - now - self.spin_ns
        if remaining > 0:
            time.sleep(remaining * 1e-9)
        now = time.monotonic_ns()
        while now < deadline_ns:
            now = time.monotonic_ns()
        return now
