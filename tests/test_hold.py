"""The controlled stop as a mode of the loop: decelerate from the measured state, hold, stop."""

from __future__ import annotations

import numpy as np
import pytest

from rtcore.cli.wiring import load_scenario, planned_trajectory, run_sim
from rtcore.planning.trajectory import stop_trajectory


def test_the_stop_trajectory_decelerates_both_joints_together_within_their_limits():
    rate = 1000.0
    traj = stop_trajectory((0.1, -0.2), (2.0, -0.5), (10.0, 10.0), rate)
    assert traj.samples == 201                     # 2 rad/s at 10 rad/s^2: 0.2 s
    assert np.allclose(traj.qd[-1], 0.0) and np.allclose(traj.qdd[-1], 0.0)
    assert np.all(np.abs(traj.qdd) <= 10.0 + 1e-12)
    # Uniform deceleration: the rest point is half the distance at the initial speed.
    assert np.allclose(traj.q[-1], (0.1 + 2.0 * 0.2 / 2, -0.2 - 0.5 * 0.2 / 2))
    # Kinematically consistent: q' is the derivative of q, q'' of q'.
    assert np.allclose(np.diff(traj.q, axis=0) * rate, (traj.qd[1:] + traj.qd[:-1]) / 2, atol=1e-9)
    # Past its end the reference holds the rest point.
    assert traj.row(10_000) == (*traj.q[-1], 0.0, 0.0, 0.0, 0.0)
    # At rest already: a two-row table at the same point.
    still = stop_trajectory((0.3, 0.4), (0.0, 0.0), (10.0, 10.0), rate)
    assert still.samples == 2 and np.allclose(still.q, [[0.3, 0.4], [0.3, 0.4]])


@pytest.mark.parametrize("scenario_name", ["nominal", "paper-fault"])
def test_a_stop_at_full_speed_holds_the_arm_within_1_mrad_after_0_2_s_without_an_alarm(cfg, scenario_name):
    # Lockstep, the arm at its fastest point of the path once the estimator is armed; the stop
    # is asked for between cycles, as the daemon asks for it on SIGINT.
    scenario = load_scenario(scenario_name)
    traj, kp, kv = planned_trajectory(cfg, scenario)
    rate = cfg.timing.rate_hz
    start = round(3.5 * rate)            # armed by then (arm_after_s 3), before paper-fault's fault
    speed = np.abs(traj.qd).max(axis=1)
    cycle = int(traj.samples - 1 - traj.loop_start)
    k_fast = start + int(np.argmax([speed[traj.index(start + i)] for i in range(cycle)]))
    hold_cycles = 300
    asked = {}

    def on_loop(loop):
        put = loop.sink.put

        def put_and_stop(row):
            put(row)
            if loop.executive.cycle == k_fast and not asked:
                asked["qd"] = loop.qd
                loop.request_hold("test", hold_cycles)

        loop.sink.put = put_and_stop

    run = run_sim(cfg, scenario, trajectory=traj, kp=kp, kv=kv, duration_s=k_fast / rate + 2.0, on_loop=on_loop)
    loop, rows, lay = run.loop, run.rows, run.loop.layout
    assert max(abs(v) for v in asked["qd"]) > 0.9 * speed.max()     # it was at full speed
    assert loop.holding and loop.hold_from_k == k_fast + 1
    assert run.result.reason.value == "requested" and "hold done" in run.result.detail
    at_rest = loop.trajectory.q[-1]
    t = lay.col(rows, "t_s")
    true_q = lay.pair(rows, "q", "true_rad")
    after = t >= (k_fast + 1) / rate + 0.2
    assert after.any()
    assert np.abs(true_q[after] - at_rest).max() < 1e-3
    # No alarm: the stop is not judged; the run ends once at rest plus the hold.
    assert loop.alarm_time_s is None
    assert len(rows) == loop._hold_until + 1
