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
