"""Scripted clocks for loop tests."""

from rtcore.runtime.clock import FakeClock


class ScriptedLateClock(FakeClock):
    """A FakeClock whose wake-up from the release k * period is ``late_ns(k)`` late."""

    def __init__(self, period_ns: int):
        super().__init__()
        self.period_ns = period_ns

    def late_ns(self, k: int) -> int:
        raise NotImplementedError

    def sleep_until(self, deadline_ns):
        late = self.late_ns(deadline_ns // self.period_ns)
        if late:
            self.delay_next_wake(late)
        return super().sleep_until(deadline_ns)


class LateWakeClock(ScriptedLateClock):
    """Wake-ups late by more than a period every ``every`` releases, alternately by 1.3
    periods (the cycle ends past its deadline) and by 2.6 (the next release is skipped too):
    a wall-clock run's missed deadlines, deterministic."""

    def __init__(self, period_ns: int, every: int):
        super().__init__(period_ns)
        self.every = every

    def late_ns(self, k: int) -> int:
        if k and k % self.every == 0:
            return (13 if (k // self.every) % 2 else 26) * self.period_ns // 10
        return 0


class StallClock(ScriptedLateClock):
    """Wake-ups ``late_periods`` periods late (a fraction allowed) at the given releases: the
    host stalls of a wall-clock run, one at a time, deterministic."""

    def __init__(self, period_ns: int, releases, late_periods: float):
        super().__init__(period_ns)
        self.releases, self.late = set(releases), round(late_periods * period_ns)

    def late_ns(self, k: int) -> int:
        return self.late if k in self.releases else 0
