"""Clocks (SimClock, FakeClock, WallClock) and the real-time process set-up.

The WallClock tests check what must hold on any machine (never wake before the release,
count a sleep that overshot it); no test asserts how late a wake-up may be.
"""

import errno
import gc
import os
import time

import pytest

from rtcore.config import RealtimeConfig, load_config
from rtcore.runtime.clock import FakeClock, SimClock, WallClock
from rtcore.runtime.realtime import Grant, RealtimeSession


# -- lockstep and scripted clocks -------------------------------------------------------------
def test_simclock_jumps_to_the_release_and_never_back():
    c = SimClock(5)
    assert c.is_lockstep
    assert c.sleep_until(100) == 100 == c.now_ns()
    assert c.sleep_until(50) == 100
    c.advance(7)
    assert c.now_ns() == 107
    with pytest.raises(ValueError):
        c.advance(-1)
    assert c.task_timer is time.perf_counter_ns


def test_fakeclock_is_scripted_and_times_tasks_on_itself():
    c = FakeClock()
    assert not c.is_lockstep and c.task_timer() == 0
    c.advance(300)
    assert c.task_timer() == 300
    c.delay_next_wake(40)
    assert c.sleep_until(1000) == 1040           # late once ...
    assert c.sleep_until(2000) == 2000           # ... then on time again
    c.advance(2500)
    assert c.sleep_until(3000) == 4500           # already past: wakes at once
    assert c.sleeps == 3
    with pytest.raises(ValueError):
        c.delay_next_wake(-1)


# -- the wall clock ---------------------------------------------------------------------------
@pytest.mark.parametrize("spin_us", [0.0, 200.0])
def test_wallclock_never_wakes_before_the_release(spin_us):
    c = WallClock(spin_us)
    assert not c.is_lockstep and c.task_timer is time.monotonic_ns
    start = c.now_ns()
    for k in range(1, 21):
        release = start + k * 500_000
        wake = c.sleep_until(release)
        assert wake >= release
        assert time.monotonic_ns() >= release


def test_wallclock_counts_a_sleep_that_overshot_the_release():
    c = WallClock(spin_us=0.0)     # no spin margin: any kernel lateness is past the release
    start = c.now_ns()
    for k in range(1, 6):
        c.sleep_until(start + k * 200_000)
    # A sleep never returns before its target, so with no margin each one is "late" (a
    # release already passed when its turn comes, on a loaded machine, is not slept for).
    assert c.late_sleeps == c.sleep_overshoot_us.n >= 1


def test_wallclock_past_release_returns_at_once_without_sleeping():
    c = WallClock(150.0)
    past = c.now_ns() - 1_000_000
    assert c.sleep_until(past) >= past
    assert c.sleep_overshoot_us.n == 0 and c.late_sleeps == 0
    with pytest.raises(ValueError):
        WallClock(-1.0)


def test_wallclock_sleeps_in_slices_no_longer_than_asked():
    whole, sliced = WallClock(150.0), WallClock(150.0, sleep_slice_us=100.0)
    for c in (whole, sliced):
        release = c.now_ns() + 3_000_000
        assert c.sleep_until(release) >= release
    assert whole.sleeps == 1
    # 2.85 ms to sleep in pieces of at most 100 us: however late each wakes, more than one;
    # only the last one's lateness is the overshoot.
    assert sliced.sleeps >= 2 and sliced.sleep_overshoot_us.n == 1
    assert WallClock.from_timing(load_config().timing).slice_ns == round(
        1000 * load_config().timing.sleep_slice_us)
    with pytest.raises(ValueError):
        WallClock(150.0, sleep_slice_us=-1.0)


# -- real-time set-up -------------------------------------------------------------------------
NOTHING = RealtimeConfig(gc_freeze=False, gc_disable=False)


def test_nothing_requested_changes_nothing():
    affinity = os.sched_getaffinity(0)
    policy = os.sched_getscheduler(0)
    with RealtimeSession(NOTHING) as s:
        assert os.sched_getaffinity(0) == affinity and os.sched_getscheduler(0) == policy
        assert gc.isenabled()
    by_name = {i.name: i.grant for i in s.items}
    assert set(by_name) == {"affinity", "children", "mlockall", "timer_slack", "cpu_dma_latency",
                            "sched_fifo", "threads", "gc_freeze", "gc_disable"}
    assert all(g is Grant.NOT_REQUESTED for n, g in by_name.items() if n != "threads")


def test_gc_is_frozen_and_disabled_inside_and_restored_after_even_on_error():
    assert gc.isenabled()
    with pytest.raises(RuntimeError, match="in the loop"), RealtimeSession(RealtimeConfig()) as s:
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        assert s.granted("gc_freeze") and s.granted("gc_disable")
        raise RuntimeError("in the loop")
    assert gc.isenabled() and gc.get_freeze_count() == 0


def test_affinity_is_set_and_restored():
    before = os.sched_getaffinity(0)
    cpu = min(before)
    with RealtimeSession(RealtimeConfig(cpus=(cpu,), gc_freeze=False, gc_disable=False)) as s:
        assert os.sched_getaffinity(0) == {cpu}
        assert s.items[0].grant is Grant.GRANTED and f"[{cpu}]" in s.items[0].detail
    assert os.sched_getaffinity(0) == before


def test_a_cpu_that_does_not_exist_is_refused_with_the_errno():
    with RealtimeSession(RealtimeConfig(cpus=(4095,), gc_freeze=False, gc_disable=False)) as s:
        item = s.items[0]
    assert item.name == "affinity" and item.grant is Grant.REFUSED
    assert "EINVAL" in item.detail and "4095" in item.detail


def test_sched_fifo_refusal_is_reported_with_the_errno(monkeypatch):
    def refuse(*a):
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with RealtimeSession(RealtimeConfig(sched_fifo=True, priority=42, gc_freeze=False,
                                        gc_disable=False)) as s:
        pass
    item = next(i for i in s.items if i.name == "sched_fifo")
    assert item.grant is Grant.REFUSED
    assert item.detail == "priority 42: EPERM: Operation not permitted"
    assert item.as_dict() == {"name": "sched_fifo", "grant": "refused", "detail": item.detail}


def test_each_requested_step_is_granted_or_says_why_not_and_is_undone():
    """On any machine: every asked-for step ends granted, refused or unavailable with a reason,
    and the process is back as it was afterwards."""
    cpu = min(os.sched_getaffinity(0))
    cfg = RealtimeConfig(sched_fifo=True, priority=10, cpus=(cpu,), mlockall=True, timer_slack_ns=1,
                         cpu_dma_latency=True)
    policy, affinity = os.sched_getscheduler(0), os.sched_getaffinity(0)
    with RealtimeSession(cfg) as s:
        if s.granted("sched_fifo"):
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
            assert os.sched_getparam(0).sched_priority == 10
    for item in s.items:
        if item.name == "threads":
            continue
        assert item.grant is not Grant.NOT_REQUESTED, item
        if item.grant is not Grant.GRANTED:
            assert item.detail, item
    assert os.sched_getscheduler(0) == policy and os.sched_getaffinity(0) == affinity
    assert gc.isenabled()


def test_another_python_thread_is_reported():
    import threading

    stop = threading.Event()
    t = threading.Thread(target=stop.wait, name="busy-helper")
    t.start()
    try:
        with RealtimeSession(NOTHING) as s:
            pass
    finally:
        stop.set()
        t.join()
    item = next(i for i in s.items if i.name == "threads")
    assert item.grant is Grant.REFUSED and "busy-helper" in item.detail


def test_a_helper_thread_demotes_itself_off_the_control_cpu_and_fifo():
    import threading

    from rtcore.runtime.realtime import demote_thread

    allowed = os.sched_getaffinity(0)
    seen = {}

    def helper():
        seen["before"] = (os.sched_getscheduler(0), os.sched_getaffinity(0))
        demote_thread()
        seen["after"] = (os.sched_getscheduler(0), os.sched_getaffinity(0))

    cfg = RealtimeConfig(sched_fifo=True, priority=5, cpus=(min(allowed),), gc_freeze=False,
                         gc_disable=False)
    with RealtimeSession(cfg) as s:
        t = threading.Thread(target=helper)
        t.start()
        t.join()
    if not s.granted("sched_fifo"):
        pytest.skip("SCHED_FIFO not permitted here")
    assert seen["before"] == (os.SCHED_FIFO, {min(allowed)})      # inherited from the loop
    assert seen["after"] == (os.SCHED_OTHER, allowed)


def test_child_processes_are_moved_off_the_control_cpu_and_back():
    import subprocess
    import sys

    allowed = os.sched_getaffinity(0)
    cpu = min(allowed)
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        cfg = RealtimeConfig(cpus=(cpu,), gc_freeze=False, gc_disable=False)
        with RealtimeSession(cfg) as s:
            inside = os.sched_getaffinity(child.pid)
        item = next(i for i in s.items if i.name == "children")
        after = os.sched_getaffinity(child.pid)
    finally:
        child.kill()
        child.wait()
    if len(allowed) == 1:
        assert item.grant is Grant.UNAVAILABLE
        return
    assert item.grant is Grant.GRANTED and str(child.pid) in item.detail
    assert inside == allowed - {cpu}
    assert after == allowed
