"""Replanning off the control thread: the lockstep swap is deterministic, the wall-clock
swap never waits for the planner."""

import time
from types import SimpleNamespace

from rtcore.planning.replan import ProcessReplanner, ThreadedReplanner
from rtcore.planning.trajectory import BumpPath, Trajectory

PATH = BumpPath((0.0, 0.0), (0.3, 0.3))


def _slow_plan(req):
    time.sleep(0.3)
    return Trajectory.nominal(PATH, 1000.0, 0.5 + 0.001 * req.cycle, repeat=True,
                              metadata={"from_cycle": req.cycle, "limit": req.torque_limit_nm})


def _loop():
    return SimpleNamespace(trajectory=Trajectory.nominal(PATH, 1000.0, 0.5, repeat=True), traj_k0=0)


def test_lockstep_swap_happens_exactly_after_the_latency():
    rp = ThreadedReplanner(_slow_plan, lockstep=True, latency_cycles=50, period_s=1e-3).start()
    rp.request(100, (0.1, 0.1), (0.5, 0.5), (60.0, 90.0), _loop())
    assert all(rp.poll(k) is None for k in range(100, 150))
    t0 = time.perf_counter()
    traj = rp.poll(150).trajectory            # waits for the worker: the plan lands here, always
    assert time.perf_counter() - t0 > 0.1
    assert traj.metadata["from_cycle"] == 100 and traj.metadata["limit"] == (60.0, 90.0)
    assert rp.results[0].planning_time_s >= 0.3
    rp.close()


def test_wall_clock_poll_never_waits_and_the_plan_arrives_from_another_process():
    rp = ProcessReplanner(_slow_plan, latency_cycles=5, period_s=1e-3).start()
    try:
        loop = _loop()
        rp.request(7, (0.1, 0.1), (0.5, 0.5), (60.0, 90.0), loop)
        rp.request(8, (0.1, 0.1), (0.5, 0.5), (50.0, 90.0), loop)     # one plan at a time
        waits, k, traj = [], 7, None
        deadline = time.monotonic() + 20
        while traj is None and time.monotonic() < deadline:
            t0 = time.perf_counter()
            res = rp.poll(k)
            traj = res.trajectory if res is not None else None
            waits.append(time.perf_counter() - t0)
            k += 1
            time.sleep(0.001)
        assert traj is not None and traj.metadata["from_cycle"] == 7
        # A poll that waited for the planner would have returned the plan on its first call.
        assert len(waits) > 50
        assert rp.results[0].trajectory is traj
    finally:
        rp.close()


def test_a_failed_plan_is_reported_not_lost():
    def failing(req):
        raise RuntimeError("no trajectory within the limits")
    rp = ThreadedReplanner(failing, lockstep=True, latency_cycles=3, period_s=1e-3).start()
    rp.request(10, (0.1, 0.1), (0.5, 0.5), (60.0, 90.0), _loop())
    res = rp.poll(13)
    assert res.trajectory is None and "no trajectory within the limits" in res.error
    assert rp.poll(14) is None
