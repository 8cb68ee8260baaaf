"""Scripted clocks for loop tests."""

from rtcore.clock import FakeClock


class LateWakeClock(FakeClock):
    """Wake-ups late by more than a period every ``every`` releases, alternately by 1.3
    periods (the cycle ends past its deadline) and by 2.6 (the next release is skipped too):
    a wall-clock run's missed deadlines, deterministic."""

    def __init__(self, period_ns: int, every: int):
        super().__init__()
        self.period_ns, self.every = period_ns, every

    def sleep_until(self, deadline_ns):
        k = deadline_ns // self.period_ns
        if k and k % self.every == 0:
            self.delay_next_wake((13 if (k // self.every) % 2 else 26) * self.period_ns // 10)
        return super().sleep_until(deadline_ns)


class StallClock(FakeClock):
    """Wake-ups ``late_periods`` periods late (a fraction allowed) at the given releases: the
    host stalls of a wall-clock run, one at a time, deterministic."""

    def __init__(self, period_ns: int, releases, late_periods: float):
        super().__init__()
        self.period_ns, self.releases, self.late_ns = period_ns, set(releases), round(late_periods * period_ns)

    def sleep_until(self, deadline_ns):
        if deadline_ns // self.period_ns in self.releases:
            self.delay_next_wake(self.late_ns)
        return super().sleep_until(deadline_ns)
