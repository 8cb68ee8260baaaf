"""sd_notify without libsystemd (rtcore.runtime.notify) and the executive's watchdog hook."""

from __future__ import annotations

import itertools
import socket
import uuid

import pytest

from rtcore.runtime.clock import FakeClock
from rtcore.runtime.executive import Executive, OverrunPolicy, StopReason, Task
from rtcore.runtime.notify import Notifier, socket_address


def _receiver(address: str) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(address)
    sock.settimeout(2.0)
    return sock


def test_disabled_without_notify_socket():
    n = Notifier.from_environ({})
    assert not n.enabled and n.watchdog_interval_ns == 0
    assert n.ready("x") is False and n.watchdog() is False and n.stopping() is False
    assert n.sent == 0 and n.dropped == 0
    assert n.describe() == "no service manager"


def test_messages_to_a_path_socket(tmp_path):
    path = str(tmp_path / "notify")
    rx = _receiver(path)
    n = Notifier.from_environ({"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.ready("running\nsecond line")
    assert n.status("cycle 1")
    assert n.watchdog()
    assert n.stopping("stopping on SIGINT")
    got = [rx.recv(4096) for _ in range(4)]
    assert got == [b"READY=1\nSTATUS=running second line", b"STATUS=cycle 1", b"WATCHDOG=1",
                   b"STOPPING=1\nSTATUS=stopping on SIGINT"]
    assert n.sent == 4 and n.dropped == 0
    n.close()
    assert not n.enabled and n.watchdog() is False


def test_abstract_namespace_socket():
    name = f"rtcore-test-{uuid.uuid4().hex}"
    assert socket_address("@" + name) == "\0" + name
    rx = _receiver("\0" + name)
    n = Notifier.from_environ({"NOTIFY_SOCKET": "@" + name})
    assert n.ready()
    assert rx.recv(64) == b"READY=1"
    assert f"@{name}" in n.describe()


def test_unsupported_address_is_a_problem_not_an_error():
    n = Notifier.from_environ({"NOTIFY_SOCKET": "vsock:2:1234"})
    assert not n.enabled and "vsock" in n.problem
    assert n.ready() is False


def test_watchdog_interval_is_half_the_timeout_and_only_for_this_pid(tmp_path):
    path = str(tmp_path / "n")
    _receiver(path)
    env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"}
    assert Notifier.from_environ(env).watchdog_interval_ns == 100_000_000
    import os

    assert Notifier.from_environ({**env, "WATCHDOG_PID": str(os.getpid())}).watchdog_usec == 200000
    assert Notifier.from_environ({**env, "WATCHDOG_PID": "1"}).watchdog_usec == 0
    bad = Notifier.from_environ({**env, "WATCHDOG_USEC": "soon"})
    assert bad.enabled and bad.watchdog_usec == 0 and "WATCHDOG_USEC" in bad.problem


def test_unset_removes_the_variables(tmp_path):
    env = {"NOTIFY_SOCKET": str(tmp_path / "n"), "WATCHDOG_USEC": "1000", "WATCHDOG_PID": "1", "HOME": "/"}
    Notifier.from_environ(env, unset=True)
    assert env == {"HOME": "/"}


def test_a_full_queue_drops_and_never_blocks(tmp_path):
    path = str(tmp_path / "n")
    rx = _receiver(path)            # never read: the queue fills (net.unix.max_dgram_qlen)
    n = Notifier.from_environ({"NOTIFY_SOCKET": path})
    results = [n.status(f"message {i}") for i in range(5000)]
    assert results[0] is True and results[-1] is False
    assert n.sent + n.dropped == 5000 and n.dropped > 0
    assert n.last_error.startswith(("BlockingIOError", "OSError"))
    rx.close()


def test_nobody_listening_is_dropped_not_raised(tmp_path):
    path = str(tmp_path / "n")
    _receiver(path).close()          # the file stays, nobody reads it
    n = Notifier.from_environ({"NOTIFY_SOCKET": path})
    assert n.watchdog() is False and n.dropped == 1 and "ConnectionRefused" in n.last_error
    gone = Notifier.from_environ({"NOTIFY_SOCKET": str(tmp_path / "absent")})
    assert gone.ready() is False and gone.dropped == 1


# --------------------------------------------------------------------------------------------
# The executive's watchdog hook, on a scripted clock


PERIOD = 1_000_000      # 1 ms
TASK_NS = 100_000       # each cycle's work


def _executive(clock, *, fail_at=None, stall_at=None, interval_ns=5_000_000, watchdog=None):
    fed: list[tuple[int, int, int]] = []
    ex = None

    def work(k):
        clock.advance(TASK_NS)
        if k == stall_at:
            clock.advance(23 * PERIOD)          # one long cycle: the loop stood still 23 ms
        if k == fail_at:
            raise RuntimeError("a bug")

    def feed():
        fed.append((ex.cycle, ex.stats.cycles, clock.now_ns()))

    ex = Executive([Task("work", work, 500.0)], PERIOD, clock, OverrunPolicy(600.0),
                   watchdog=watchdog or feed, watchdog_interval_ns=interval_ns)
    return ex, fed


def test_watchdog_is_fed_after_completed_cycles_at_most_once_per_interval():
    clock = FakeClock()
    ex, fed = _executive(clock)
    result = ex.run(max_cycles=50)
    assert result.reason is StopReason.COMPLETED
    # First after cycle 0, then after the first cycle ending 5 ms or more after that one;
    # never after the last cycle (the run is over).
    assert [c for c, _, _ in fed] == [0, 5, 10, 15, 20, 25, 30, 35, 40, 45]
    assert all(done == c + 1 for c, done, _ in fed)        # the cycle it follows completed
    times = [t for _, _, t in fed]
    assert all(b - a >= 5_000_000 for a, b in itertools.pairwise(times))


def test_watchdog_stops_with_the_cycles():
    clock = FakeClock()
    ex, fed = _executive(clock, fail_at=12)
    result = ex.run(max_cycles=50)
    assert result.reason is StopReason.TASK_ERROR
    assert [c for c, _, _ in fed] == [0, 5, 10]            # nothing after the cycle that raised


def test_a_late_cycle_feeds_once_not_for_each_interval_missed():
    clock = FakeClock()
    ex, fed = _executive(clock, stall_at=7)
    ex.run(max_cycles=60)
    # Cycle 7 ends 23 ms late: one feed after it, then the periods it covered are skipped
    # (cycle 30 runs next) and the next feed is 5 ms after cycle 7's end.
    assert [c for c, _, _ in fed] == [0, 5, 7, 35, 40, 45, 50, 55]
    times = [t for _, _, t in fed]
    assert all(b - a >= 5_000_000 for a, b in itertools.pairwise(times))


def test_a_watchdog_that_raises_stops_the_run_as_a_task_error():
    clock = FakeClock()

    def broken():
        raise OSError("gone")

    ex, _ = _executive(clock, watchdog=broken)
    result = ex.run(max_cycles=10)
    assert result.reason is StopReason.TASK_ERROR and "watchdog raised OSError: gone" in result.detail
    assert result.cycles == 1


@pytest.mark.parametrize("interval_ns", [0, 1])
def test_a_zero_interval_feeds_after_every_cycle(interval_ns):
    clock = FakeClock()
    ex, fed = _executive(clock, interval_ns=interval_ns)
    ex.run(max_cycles=5)
    assert [c for c, _, _ in fed] == [0, 1, 2, 3]
