"""The cyclic executive on scripted time (FakeClock): deadline arithmetic, missed-period
skipping, every branch of the overrun policy, and the timing statistics.

Tasks consume time by ``clock.advance(ns)``; nothing here depends on the machine's speed.
Period 1 ms throughout (``P``).
"""

import tracemalloc

import numpy as np
import pytest

from rtcore.runtime.clock import FakeClock, SimClock
from rtcore.runtime.executive import Executive, OverrunPolicy, StopReason, Task

P = 1_000_000          # ns
US = 1_000             # ns


class Script:
    """Tasks whose cost per cycle is scripted, and a log of what ran when."""

    def __init__(self, clock):
        self.clock = clock
        self.ran: list[tuple[int, str, int]] = []     # (k, task, start time)
        self.ex: Executive | None = None

    def task(self, name, cost_ns=0, *, budget_us=1000.0, every=1, optional=False, action=None):
        cost = cost_ns if callable(cost_ns) else (lambda k, c=cost_ns: c)

        def run(k):
            self.ran.append((k, name, self.clock.now_ns()))
            if action is not None:
                action(k, self.ex)
            self.clock.advance(cost(k))

        return Task(name, run, budget_us, every, optional)

    def cycles_of(self, name):
        return [k for k, n, _ in self.ran if n == name]


def make(tasks_fn, *, cycle_budget_us=600.0, max_misses=10, warn_interval_s=1.0, clock=None,
         on_warning=None):
    clock = clock if clock is not None else FakeClock()
    s = Script(clock)
    stops = []
    ex = Executive(tasks_fn(s), P, clock, OverrunPolicy(cycle_budget_us, max_misses, warn_interval_s),
                   on_safe_stop=stops.append, on_warning=on_warning)
    s.ex = ex
    return ex, s, stops


def _at(cycles, value, default=0):
    return lambda k: value if k in cycles else default


# -- releases and deadlines -------------------------------------------------------------------
def test_releases_are_absolute_and_do_not_drift():
    # Each cycle costs 0.3 ms: with "sleep(period)" the releases would drift by 0.3 ms a cycle.
    ex, s, _ = make(lambda s: [s.task("read", 300 * US), s.task("write", 0)])
    res = ex.run(max_cycles=50)
    assert res.reason is StopReason.COMPLETED and res.cycles == 50 and res.last_cycle == 49
    starts = [t for _, n, t in s.ran if n == "read"]
    assert starts == [k * P for k in range(50)]
    st = ex.stats
    assert st.deadline_misses == 0 and st.skipped_periods == 0
    assert st.wake_latency_us.n == 50 and st.wake_latency_us.hi == 0.0


@pytest.mark.parametrize("cost_ns, missed", [(P, False), (P + 1, True)])
def test_a_cycle_ending_on_its_deadline_is_not_a_miss(cost_ns, missed):
    ex, s, _ = make(lambda s: [s.task("read", _at({2}, cost_ns))])
    ex.run(max_cycles=5)
    assert ex.stats.deadline_misses == int(missed)
    assert ex.stats.skipped_periods == 0
    assert s.cycles_of("read") == [0, 1, 2, 3, 4]


def test_a_late_cycle_runs_at_once_when_its_release_passed_by_less_than_a_period():
    # Cycle 3 ends 1.5 periods after its release: cycle 4 (released 0.5 P ago) runs at once.
    ex, s, _ = make(lambda s: [s.task("read", _at({3}, 3 * P // 2, 10 * US)),
                               s.task("write", 0)])
    ex.run(max_cycles=8)
    assert s.cycles_of("read") == list(range(8))
    st = ex.stats
    assert st.deadline_misses == 1 and st.skipped_periods == 0
    start4 = next(t for k, n, t in s.ran if n == "read" and k == 4)
    assert start4 == 3 * P + 3 * P // 2
    assert st.wake_latency_us.hi == pytest.approx(500.0)    # cycle 4 woke 0.5 P late
    assert st.longest_miss_streak == 1


@pytest.mark.parametrize("cost_ns, skipped, next_k, late_ns", [
    (5 * P // 2, 1, 5, P // 2),     # ends at r3 + 2.5 P: period 4 lost, cycle 5 runs 0.5 P late
    (2 * P, 1, 5, 0),               # ends exactly at r5: r4 passed by a whole period
    (7 * P // 2 + 1, 2, 6, P // 2 + 1),  # r6 passed by 0.5 P + 1 ns: it runs, 4 and 5 lost
])
def test_missed_periods_are_skipped_and_counted(cost_ns, skipped, next_k, late_ns):
    ex, s, _ = make(lambda s: [s.task("read", _at({3}, cost_ns))])
    res = ex.run(max_cycles=10)
    ran = s.cycles_of("read")
    assert ran == [0, 1, 2, 3] + list(range(next_k, 10))
    st = ex.stats
    assert st.skipped_periods == skipped == 10 - len(ran)
    assert st.deadline_misses == 1
    assert res.cycles == len(ran) == st.cycles and res.last_cycle == 9
    start_next = next(t for k, n, t in s.ran if k == next_k)
    assert start_next == next_k * P + late_ns


def test_a_late_wake_up_skips_the_periods_it_slept_through():
    clock = FakeClock()
    ex, s, _ = make(lambda s: [s.task("read", 10 * US,
                                      action=lambda k, ex: k == 2 and clock.delay_next_wake(3 * P + P // 5))],
                    clock=clock)
    ex.run(max_cycles=10)
    # Cycle 3 wakes 3.2 P late and misses its deadline; periods 4 and 5 are lost, 6 runs 0.2 P late.
    assert s.cycles_of("read") == [0, 1, 2, 3, 6, 7, 8, 9]
    assert ex.stats.skipped_periods == 2 and ex.stats.deadline_misses == 1
    assert ex.stats.wake_latency_us.hi == pytest.approx(3200.0)


def test_skipping_past_the_end_completes():
    ex, s, _ = make(lambda s: [s.task("read", _at({8}, 5 * P))])
    res = ex.run(max_cycles=10)
    assert res.reason is StopReason.COMPLETED
    # Cycle 8 ends at r13: period 9 is lost; 10 .. 12 lie past the run's end.
    assert s.cycles_of("read") == list(range(9)) and ex.stats.skipped_periods == 1
    assert res.cycles + ex.stats.skipped_periods == 10


# -- overrun policy ---------------------------------------------------------------------------
def test_task_over_budget_is_counted_and_masked():
    masks = {}
    ex, _s, _ = make(lambda s: [
        s.task("read", _at({2, 5}, 150 * US, 100 * US), budget_us=100.0),   # 100 us: on budget
        s.task("record", 0, action=lambda k, ex: masks.__setitem__(k, ex.cycle_overrun_mask))])
    ex.run(max_cycles=8)
    assert ex.stats.tasks["read"].overruns == 2 and ex.stats.overruns == 2
    assert ex.stats.tasks["record"].overruns == 0
    assert {k for k, m in masks.items() if m} == {2, 5}
    assert masks[2] == 0b01


@pytest.mark.parametrize("interval_s, cycles, expect_warned", [
    (0.01, 35, [0, 10, 20, 30]),       # 10 ms at 1 kHz: one warning per 10 cycles
    (0.0, 5, [0, 1, 2, 3, 4]),         # no limit
])
def test_warnings_are_rate_limited_and_suppressed_ones_counted(interval_s, cycles, expect_warned):
    texts = []
    ex, _s, _ = make(lambda s: [s.task("detect", 90 * US, budget_us=80.0)],
                    warn_interval_s=interval_s, on_warning=texts.append)
    ex.run(max_cycles=cycles)
    assert len(texts) == ex.stats.warnings == len(expect_warned)
    assert ex.stats.warnings_suppressed == cycles - len(expect_warned)
    assert [int(t.split()[1].rstrip(":")) for t in texts] == expect_warned
    assert "detect" in texts[0] and "90.0 us" in texts[0] and "budget 80" in texts[0]


def test_warnings_are_counted_without_a_hook():
    ex, _s, _ = make(lambda s: [s.task("read", 200 * US, budget_us=100.0)], warn_interval_s=0.005)
    ex.run(max_cycles=20)
    assert ex.stats.warnings == 4 and ex.stats.warnings_suppressed == 16


def test_optional_task_is_skipped_only_in_an_overrunning_cycle():
    masks = {}
    ex, s, _ = make(lambda s: [
        s.task("read", _at({1}, 601 * US, 100 * US)),
        s.task("supervise", 50 * US, optional=True),
        s.task("record", 0, action=lambda k, ex: masks.__setitem__(k, ex.cycle_skipped_mask))],
        cycle_budget_us=600.0)
    ex.run(max_cycles=5)
    assert s.cycles_of("supervise") == [0, 2, 3, 4]
    assert s.cycles_of("record") == [0, 1, 2, 3, 4]          # not optional: runs anyway
    st = ex.stats.tasks["supervise"]
    assert st.skipped == 1 and st.time_us.n == 4
    assert masks == {0: 0, 1: 0b010, 2: 0, 3: 0, 4: 0}


def test_optional_task_runs_when_the_cycle_is_exactly_on_its_budget():
    ex, s, _ = make(lambda s: [s.task("read", 600 * US), s.task("supervise", 0, optional=True)],
                    cycle_budget_us=600.0)
    ex.run(max_cycles=3)
    assert s.cycles_of("supervise") == [0, 1, 2]


def test_a_late_wake_up_counts_towards_the_cycle_budget():
    clock = FakeClock()
    ex, s, _ = make(lambda s: [
        s.task("read", 10 * US, action=lambda k, ex: k == 1 and clock.delay_next_wake(0)),
        s.task("supervise", 10 * US, optional=True),
        s.task("write", 0, action=lambda k, ex: k == 2 and clock.delay_next_wake(595 * US))],
        cycle_budget_us=600.0, clock=clock)
    ex.run(max_cycles=5)
    # Cycle 3 woke 595 us late; 10 us of read later it is past 600 us: supervise skipped.
    assert s.cycles_of("supervise") == [0, 1, 2, 4]
    assert ex.stats.tasks["supervise"].skipped == 1


def test_every_divider_runs_a_task_on_every_nth_cycle_without_counting_skips():
    ex, s, _ = make(lambda s: [s.task("read", 0), s.task("plan", 0, every=3, optional=True)])
    ex.run(max_cycles=10)
    assert s.cycles_of("plan") == [0, 3, 6, 9]
    assert ex.stats.tasks["plan"].skipped == 0 and ex.stats.tasks["plan"].time_us.n == 4


@pytest.mark.parametrize("n", [1, 3, 5])
def test_n_consecutive_deadline_misses_stop_safely_once(n):
    ex, _s, stops = make(lambda s: [s.task("read", 5 * P // 2)], max_misses=n)
    res = ex.run(max_cycles=100)
    assert res.reason is StopReason.DEADLINE_MISSES
    assert ex.stats.deadline_misses == n == res.cycles
    assert len(stops) == 1 and f"{n} consecutive deadline misses" in stops[0]
    assert stops[0] == res.detail


def test_an_on_time_cycle_breaks_a_miss_streak():
    # Misses on cycles 0-3 and 5-8 (cost 1.2 P, then a cheap cycle 4 that finishes in time).
    slow = {0, 1, 2, 3, 5, 6, 7, 8}

    def cost(k):
        return 6 * P // 5 if k in slow else 0

    ex, _s, stops = make(lambda s: [s.task("read", cost)], max_misses=5)
    res = ex.run(max_cycles=30)
    assert res.reason is StopReason.COMPLETED and stops == []
    assert ex.stats.longest_miss_streak == 4
    assert ex.stats.deadline_misses == ex.stats.longest_miss_streak * 2
    assert ex.consecutive_misses == 0


def test_safe_stop_requested_by_a_task_finishes_the_cycle_then_stops():
    ex, s, stops = make(lambda s: [
        s.task("read", 0, action=lambda k, ex: k == 7 and ex.request_safe_stop("drive fault")),
        s.task("write", 0)])
    res = ex.run(max_cycles=100)
    assert res.reason is StopReason.SAFE_STOP and res.detail == "drive fault"
    assert res.cycles == 8 and res.last_cycle == 7
    assert s.cycles_of("write")[-1] == 7
    assert stops == ["drive fault"]


def test_a_task_exception_stops_safely_and_names_the_task():
    def boom(k, ex):
        if k == 4:
            raise ValueError("bad input")

    ex, s, stops = make(lambda s: [s.task("read", 0), s.task("control", 0, action=boom),
                                   s.task("write", 0)])
    res = ex.run(max_cycles=100)
    assert res.reason is StopReason.TASK_ERROR
    assert "task control" in res.detail and "ValueError: bad input" in res.detail
    assert res.cycles == 5 and res.last_cycle == 4
    assert s.cycles_of("write") == [0, 1, 2, 3]              # the rest of cycle 4 did not run
    assert stops == [res.detail]


def test_requested_stop_does_not_call_the_safe_stop_hook():
    ex, _s, stops = make(lambda s: [s.task("read", 0, action=lambda k, ex: k == 3 and ex.request_stop("end"))])
    res = ex.run(max_cycles=100)
    assert res.reason is StopReason.REQUESTED and res.detail == "end" and res.cycles == 4
    assert stops == []


def test_a_safe_stop_overrides_a_plain_stop_and_not_the_reverse():
    ex, _, stops = make(lambda s: [])
    ex.request_stop("end of scenario")
    ex.request_safe_stop("drive fault")
    ex.request_stop("again")
    res = ex.run(max_cycles=10)
    assert res.reason is StopReason.SAFE_STOP and res.detail == "drive fault" and res.cycles == 0
    assert stops == ["drive fault"]


# -- what is measured ------------------------------------------------------------------------
def test_response_time_and_cycle_compute():
    clock = FakeClock()
    ex, _s, _ = make(lambda s: [
        s.task("read", 100 * US, action=lambda k, ex: k == 3 and clock.delay_next_wake(30 * US)),
        s.task("write", 50 * US),
        s.task("record", 200 * US)], clock=clock)
    ex.run(max_cycles=10)
    st = ex.stats
    # release -> end of write: 150 us, 180 us on the cycle that woke 30 us late.
    assert st.response_time_us.n == 10
    assert (st.response_time_us.lo, st.response_time_us.hi) == (150.0, 180.0)
    assert st.response_time_us.total == pytest.approx(9 * 150.0 + 180.0)
    # wake -> end of the last task: always 350 us.
    assert (st.cycle_compute_us.lo, st.cycle_compute_us.hi) == (350.0, 350.0)
    assert st.wake_latency_us.total == pytest.approx(30.0)
    assert ex.task_time_ns("record") == 200 * US


def test_task_time_statistics_match_numpy():
    rng = np.random.default_rng(7)
    n = 4000
    cost_ns = np.round(rng.lognormal(np.log(40e3), 0.6, n)).astype(int)   # ~40 us, long tail
    ex, _s, _ = make(lambda s: [s.task("detect", lambda k: int(cost_ns[k]), budget_us=900.0)])
    ex.run(max_cycles=n)
    h = ex.stats.tasks["detect"].time_us
    us = cost_ns / 1000.0
    assert h.n == n
    assert h.lo == us.min() and h.hi == us.max()
    assert h.total / h.n == pytest.approx(us.mean(), rel=1e-12)
    bin_width = 10 ** (1 / 40) - 1                # 40 log bins per decade: 5.9 %
    for p in (50, 90, 99, 99.9):
        # The histogram finds the bin of the sample of rank ceil(p n / 100) (numpy's
        # inverted-CDF percentile) and interpolates inside it: it is within a bin of it.
        exact = np.percentile(us, p, method="inverted_cdf")
        assert h.percentile(p) == pytest.approx(exact, rel=bin_width), p
    assert ex.stats.tasks["detect"].overruns == int((cost_ns > 900_000).sum())


def test_lockstep_clock_measures_compute_only():
    clock = SimClock()
    ex, _s, _ = make(lambda s: [s.task("read", 3 * P), s.task("write", 0)], clock=clock)
    res = ex.run(max_cycles=20)
    st = ex.stats
    assert res.reason is StopReason.COMPLETED and st.cycles == 20
    assert st.deadline_misses == 0 and st.skipped_periods == 0
    assert st.wake_latency_us.n == 0 and st.response_time_us.n == 0
    assert st.cycle_compute_us.n == 20 and st.tasks["read"].time_us.n == 20


def test_statistics_take_constant_memory():
    ex, _s, _ = make(lambda s: [Task("a", lambda k: None, 100.0), Task("b", lambda k: None, 100.0)])
    ex.run(max_cycles=100)                          # first use: every cached object is made
    ex2, _, _ = make(lambda s: [Task("a", lambda k: None, 100.0), Task("b", lambda k: None, 100.0)])
    tracemalloc.start()
    try:
        before = tracemalloc.take_snapshot()
        ex2.run(max_cycles=30_000)
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    grown = sum(d.size_diff for d in after.compare_to(before, "filename"))
    assert ex2.stats.cycles == 30_000
    assert grown < 20_000, grown                    # a per-cycle record would take > 1 MB


def test_bad_tasks_and_policies_are_rejected():
    with pytest.raises(ValueError, match="budget_us"):
        Task("x", lambda k: None, 0.0)
    with pytest.raises(ValueError, match="every"):
        Task("x", lambda k: None, 10.0, every=0)
    t = Task("x", lambda k: None, 10.0)
    with pytest.raises(ValueError, match="unique"):
        Executive([t, t], P, FakeClock(), OverrunPolicy(600.0))
    with pytest.raises(ValueError, match="period"):
        Executive([t], 0, FakeClock(), OverrunPolicy(600.0))


def test_lockstep_never_skips_optional_tasks_on_cpu_time():
    # A cycle budget below any real CPU time: on a wall clock this would skip every time, but
    # under a lockstep clock the run must not depend on the machine's speed.
    ex, s, _ = make(lambda s: [s.task("read", 0), s.task("supervise", 0, optional=True)],
                    cycle_budget_us=0.001, clock=SimClock())
    ex.run(max_cycles=20)
    assert s.cycles_of("supervise") == list(range(20))
    assert ex.stats.tasks["supervise"].skipped == 0


def test_a_task_that_did_not_run_shows_zero_time_in_that_cycle():
    seen = {}
    ex, _s, _ = make(lambda s: [
        s.task("plan", 40 * US, every=2),
        s.task("record", 0, action=lambda k, ex: seen.__setitem__(k, ex.task_time_ns("plan")))])
    ex.run(max_cycles=4)
    assert seen == {0: 40 * US, 1: 0, 2: 40 * US, 3: 0}


# -- work between cycles ----------------------------------------------------------------------
def test_between_cycles_runs_after_each_cycle_the_loop_goes_on_from_and_is_timed_apart():
    clock = FakeClock()
    calls = []
    stops = []

    def between():
        calls.append(clock.now_ns())
        clock.advance(400 * US)

    s = Script(clock)
    ex = Executive([s.task("read", 100 * US), s.task("write", 50 * US)], P, clock,
                   OverrunPolicy(600.0, 10, 1.0), on_safe_stop=stops.append, between_cycles=between)
    s.ex = ex
    res = ex.run(max_cycles=6)
    assert res.reason is StopReason.COMPLETED and res.cycles == 6
    # After cycles 0..4 (not after the last one), right where each cycle's accounting ended.
    assert calls == [k * P + 150 * US for k in range(5)]
    st = ex.stats
    assert st.between_cycles_us.n == 5 and (st.between_cycles_us.lo, st.between_cycles_us.hi) == (400.0, 400.0)
    assert (st.cycle_compute_us.lo, st.cycle_compute_us.hi) == (150.0, 150.0)
    assert st.deadline_misses == 0 and st.wake_latency_us.hi == 0.0 and not stops


def test_between_cycles_running_past_the_release_shows_as_a_late_wake_up():
    clock = FakeClock()
    s = Script(clock)
    ex = Executive([s.task("read", 100 * US)], P, clock, OverrunPolicy(600.0, 10, 1.0),
                   between_cycles=lambda: clock.advance(_at({1}, P + 200 * US - 100 * US)(len(s.ran))))
    s.ex = ex
    ex.run(max_cycles=4)
    # The work after cycle 0 (len(ran) == 1) ends 200 us past release 1: cycle 1 wakes late.
    assert [t for _, _, t in s.ran] == [0, P + 200 * US, 2 * P, 3 * P]
    assert ex.stats.wake_latency_us.hi == 200.0 and ex.stats.deadline_misses == 0


def test_between_cycles_raising_stops_safely_and_says_where():
    clock = FakeClock()
    stops = []
    s = Script(clock)

    def between():
        if len(s.ran) == 3:
            raise FloatingPointError("plant state diverged")

    ex = Executive([s.task("read", 10 * US)], P, clock, OverrunPolicy(600.0, 10, 1.0),
                   on_safe_stop=stops.append, between_cycles=between)
    s.ex = ex
    res = ex.run(max_cycles=10)
    assert res.reason is StopReason.TASK_ERROR and res.cycles == 3 and res.last_cycle == 2
    assert "after cycle 2: between_cycles raised FloatingPointError: plant state diverged" in res.detail
    assert stops == [res.detail]


def test_statistics_are_complete_when_a_run_ends_mid_batch_by_error_or_interrupt():
    # 700 cycles: one batch (512 rows) folded in the slack, the rest flushed at the end.
    ex, _s, _ = make(lambda s: [s.task("read", 20 * US, action=lambda k, ex: k == 700 and 1 / 0)])
    res = ex.run(max_cycles=2000)
    st = ex.stats
    assert res.reason is StopReason.TASK_ERROR and res.cycles == 701
    # The cycle that raised is not measured; the 700 before it all are, in the bins too.
    assert st.tasks["read"].time_us.n == st.cycle_compute_us.n == st.wake_latency_us.n == 700
    for h in (st.tasks["read"].time_us, st.cycle_compute_us, st.wake_latency_us, st.response_time_us):
        assert sum(h.counts) == h.n
    assert st.accounting_us.n == 4          # the first batch's four series, one per slack

    stop_at = {"k": 600}

    class Interrupting(FakeClock):
        def sleep_until(self, deadline_ns):
            if deadline_ns >= stop_at["k"] * P:
                raise KeyboardInterrupt
            return super().sleep_until(deadline_ns)

    clock = Interrupting()
    ex2, _s2, _ = make(lambda s: [s.task("read", 20 * US)], clock=clock)
    with pytest.raises(KeyboardInterrupt):
        ex2.run(max_cycles=2000)
    assert ex2.stats.tasks["read"].time_us.n == ex2.stats.cycle_compute_us.n == 600
    assert sum(ex2.stats.tasks["read"].time_us.counts) == 600


def test_a_fold_step_runs_only_where_twice_its_last_time_remains_before_the_release(monkeypatch):
    from rtcore.runtime import timing

    clock = FakeClock()
    steps = []
    fold_step = timing.SampleBatch.fold_step

    def costly_step(self):                       # each step takes 300 us of scripted time
        if self.pending:
            steps.append(clock.now_ns())
            clock.advance(300 * US)
        fold_step(self)

    monkeypatch.setattr(timing.SampleBatch, "fold_step", costly_step)
    long_cycles = set(range(512, 531))           # 999 us: 1 us left before the next release
    ex, _s, _ = make(lambda s: [s.task("read", _at(long_cycles, 999 * US, 10 * US))], clock=clock)
    ex.run(max_cycles=540)
    st = ex.stats
    # The first batch (cycles 0..511) is full after cycle 511: its first step runs then (no
    # step timed yet), the other three (4 series: wake-up, response, compute, read) wait out
    # the long cycles, which leave 1 us < 2 x 300 us, and run after cycles 531, 532, 533.
    assert steps[:4] == [511 * P + 10 * US, 531 * P + 10 * US, 532 * P + 10 * US, 533 * P + 10 * US]
    assert st.accounting_us.n == 4 and st.accounting_us.hi == 300.0
    assert st.deadline_misses == 0
    # Nothing lost: the partial second batch is folded when the run ends.
    assert st.tasks["read"].time_us.n == st.cycle_compute_us.n == st.wake_latency_us.n == 540
    assert st.tasks["read"].time_us.hi == 999.0
    assert sum(st.tasks["read"].time_us.counts) == 540
    assert st.tasks["read"].time_us.counts == _histogram_of([999.0 if k in long_cycles else 10.0
                                                             for k in range(540)]).counts


def _histogram_of(us_values):
    from rtcore.runtime.timing import Histogram

    h = Histogram()
    for v in us_values:
        h.add_ns(round(v * 1000))
    return h


def test_a_batch_the_slack_never_reached_is_folded_when_the_next_fills_and_timed(monkeypatch):
    from rtcore.runtime import timing

    clock = FakeClock()
    fold_step = timing.SampleBatch.fold_step

    def costly_step(self):
        if self.pending:
            clock.advance(300 * US)
        fold_step(self)

    monkeypatch.setattr(timing.SampleBatch, "fold_step", costly_step)
    # 999-us cycles from just after the first batch's end to past the second's: after the
    # first step (300 us, after short cycle 511) no slack holds twice that.
    ex, _s, _ = make(lambda s: [s.task("read", _at(set(range(512, 1030)), 999 * US, 10 * US))],
                     clock=clock, max_misses=10**6)
    ex.run(max_cycles=1040)
    st = ex.stats
    # The second batch filled after cycle 1023 with three of the first one's 4 series unfolded:
    # folded there at once (3 x 300 us), timed as one accounting sample, and that cycle (999 us
    # of task, on time until then) missed its deadline.
    assert st.accounting_us.lo == 300.0 and st.accounting_us.hi == 900.0
    assert st.deadline_misses >= 1 and st.cycles == 1040
    assert st.tasks["read"].time_us.n == sum(st.tasks["read"].time_us.counts) == st.cycles


def test_slack_work_runs_where_it_fits_twice_and_is_timed_when_it_worked():
    clock = FakeClock()
    worked = []

    def slack():
        # Work (450 us) after even cycles' ends only; an idle call costs nothing and says so.
        if s.ran and s.ran[-1][0] % 2 == 0:
            worked.append(s.ran[-1][0])
            clock.advance(450 * US)
            return True
        return False

    s = Script(clock)
    # Cycle k's task takes 100 us, or 600 us when k % 4 == 2: then 400 us remain, less than
    # min(2 x 450, P / 2) = 500 us, and the slack work waits.
    ex = Executive([s.task("read", lambda k: 600 * US if k % 4 == 2 else 100 * US)], P, clock,
                   OverrunPolicy(900.0, 10, 1.0), slack=slack)
    s.ex = ex
    res = ex.run(max_cycles=9)
    assert res.reason is StopReason.COMPLETED
    assert worked == [0, 4]
    assert ex.stats.accounting_us.hi == 450.0 and ex.stats.deadline_misses == 0


def test_slack_work_raising_stops_safely_and_says_where():
    clock = FakeClock()
    s = Script(clock)

    def slack():
        if len(s.ran) == 2:
            raise ValueError("fold failed")
        return False

    ex = Executive([s.task("read", 10 * US)], P, clock, OverrunPolicy(600.0, 10, 1.0), slack=slack)
    s.ex = ex
    res = ex.run(max_cycles=10)
    assert res.reason is StopReason.TASK_ERROR and res.last_cycle == 1
    assert "after cycle 1: slack raised ValueError: fold failed" in res.detail


@pytest.mark.parametrize("cycles", [3, 700])          # within the first batch of 512, and past it
def test_the_first_cycles_compute_is_kept_apart(cycles):
    """cycle 0's compute is reported on its own (the compiled kernels' promise: the first cycle
    is no slower than the rest), whether or not its batch was folded before the run ended."""
    ex, _s, _ = make(lambda s: [s.task("read", _at({0}, 400 * US, 100 * US)), s.task("write", 50 * US)])
    ex.run(max_cycles=cycles)
    st = ex.stats
    assert st.first_cycle_compute_us == 450.0
    assert st.cycle_compute_us.hi == 450.0 and st.cycle_compute_us.lo == 150.0
    assert st.as_dict()["first_cycle_compute_us"] == 450.0
