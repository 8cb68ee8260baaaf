"""The supervisor's judging window, its fallback (time scaling, then a controlled stop) and
the time scaling itself, on scripted evidence and on whole lockstep runs."""

import dataclasses

import numpy as np
import pytest

from rtcore.config import FallbackConfig, Hypothesis, SupervisorConfig
from rtcore.control.supervisor import Decision, Phase, RemedyKind, Supervisor, build_tree
from rtcore.planning.trajectory import BumpPath, Trajectory, time_scaled

DT = 1e-3
TREE = {
    "top": "X3 | (X1 & X2)",
    "events": {"X1": {"probability": [0.15, 0.20, 0.25, 0.30]},
               "X2": {"probability": [0.05, 0.06, 0.07, 0.10]},
               "X3": {"probability": [0.012, 0.014, 0.016, 0.018]}},
}


def _sup(**kw):
    return Supervisor(SupervisorConfig(**kw), build_tree(TREE), DT, (90.0, 90.0))


def _run(sup, t0, t1, track, *, resid=2.5, alarm=True, every=10):
    """Feed ``track(t)`` from t0 to t1; returns [(t, events, remedy)] of every decide."""
    out = []
    for k in range(round((t1 - t0) / DT)):
        t = t0 + k * DT
        sup.observe(t, track(t) if callable(track) else track, 0, resid, alarm, (40.0, 5.0))
        if k % every == 0:
            evs, rem = sup.decide(t)
            out.append((t, evs, rem))
    return out


def _decisions(out):
    return [(round(t, 3), e.decision) for t, evs, _ in out for e in evs]


def _remedies(out):
    return [r for _, _, r in out if r is not None]


def test_a_remedy_evidently_working_is_declared_before_the_window_ends():
    sup = _sup(window_s=0.9, settle_s=0.6, early_settle_s=0.25)
    out = _run(sup, 0.0, 1.0, 0.4)                      # inside all along, flat
    d = _decisions(out)
    assert d[0][1] is Decision.TRIGGER and d[1][1] is Decision.APPLY_RECONFIGURATION
    assert d[2][1] is Decision.ACCOMMODATED
    assert d[2][0] == pytest.approx(0.25, abs=0.011)     # not at window_s (0.9)


def test_a_rising_error_inside_the_tolerance_is_not_yet_a_success():
    sup = _sup(window_s=0.9, settle_s=0.6, early_settle_s=0.25, trend_s=0.1)
    out = _run(sup, 0.0, 0.6, lambda t: 0.1 + 0.8 * t / 0.6)   # inside, climbing towards it
    assert [x for x in _decisions(out) if x[1] is Decision.ACCOMMODATED] == []
    assert sup.phase is Phase.TRYING_FIRST


def test_a_remedy_evidently_failing_is_abandoned_before_the_window_ends():
    sup = _sup(window_s=0.9, settle_s=0.6, early_fail_s=0.15, trend_s=0.1)
    out = _run(sup, 0.0, 0.5, 1.6)                      # outside and flat: not falling
    d = _decisions(out)
    switch = [t for t, dec in d if dec is Decision.SWITCH]
    assert switch and switch[0] < 0.9
    # The trend needs two whole buckets of trend_s since the remedy: no verdict before 0.2 s.
    assert switch[0] >= 0.2 - 1e-9


def test_a_falling_error_outside_the_tolerance_is_given_its_window():
    sup = _sup(window_s=0.9, settle_s=0.6, early_fail_s=0.15, trend_s=0.1)
    out = _run(sup, 0.0, 0.8, lambda t: 3.0 - 2.0 * t)  # outside but falling steadily
    assert [x for x in _decisions(out) if x[1] is Decision.SWITCH] == []


def test_after_both_remedies_the_work_cycle_is_slowed_factor_by_factor_then_stopped():
    fb = FallbackConfig(slowdown_factors=(0.8, 0.5), ramp_s=0.05, stop_within_s=10.0)
    sup = _sup(window_s=0.3, settle_s=0.2, early_fail_s=0.1, trend_s=0.05, fallback=fb)
    out = _run(sup, 0.0, 3.0, 1.5)                      # nothing ever helps
    kinds = [r.kind for r in _remedies(out)]
    assert kinds == [RemedyKind.RECONFIGURE, RemedyKind.REPLAN, RemedyKind.SLOWDOWN,
                     RemedyKind.SLOWDOWN, RemedyKind.STOP]
    slow = [r.slowdown for r in _remedies(out) if r.kind is RemedyKind.SLOWDOWN]
    assert slow == pytest.approx([0.8, 0.5 / 0.8])      # each relative to the trajectory in force
    assert sup.phase is Phase.STOPPED and sup.slowdown == pytest.approx(0.5)
    assert _decisions(out)[-1][1] is Decision.STOP and "controlled stop" in sup.events[-1].reason
    assert sup.stop_reason


def test_a_slowdown_that_holds_is_degraded_and_a_relapse_falls_back_again():
    fb = FallbackConfig(slowdown_factors=(0.8, 0.5), ramp_s=0.05, stop_within_s=None)
    sup = _sup(window_s=0.3, settle_s=0.2, early_settle_s=0.1, early_fail_s=0.1, trend_s=0.05,
               relapse_s=0.02, fallback=fb)
    t = 0.0
    while sup.phase is not Phase.SLOWING:               # both remedies fail
        _run(sup, t, t + 0.01, 1.5)
        t += 0.01
        assert t < 1.0
    out = _run(sup, t, t + 0.5, 0.5)                    # the slowdown holds
    assert sup.phase is Phase.DEGRADED
    t += 0.5
    out = _run(sup, t, t + 0.05, 0.5) + _run(sup, t + 0.05, t + 0.08, 1.2)   # out again for > relapse_s
    assert [r.kind for r in _remedies(out)] == [RemedyKind.SLOWDOWN]
    assert sup.phase is Phase.SLOWING and sup.slowdown == pytest.approx(0.5)


def test_without_a_fallback_both_remedies_failing_is_failed():
    fb = FallbackConfig(slowdown_factors=(), stop_within_s=None)
    sup = _sup(window_s=0.1, settle_s=0.05, early_fail_s=0.05, trend_s=0.02, fallback=fb)
    _run(sup, 0.0, 0.6, 1.5)
    assert sup.phase is Phase.FAILED and sup.events[-1].decision is Decision.FAILED


def test_no_speed_fits_goes_straight_to_the_stop():
    sup = _sup()
    _run(sup, 0.0, 0.02, 1.4, resid=0.5, alarm=False)   # no trigger yet (X1 alone)
    sup.observe(0.02, 1.4, 0b01, 0.5, False, (45.0, 5.0))
    for k in range(30):
        sup.observe(0.02 + k * DT, 1.4, 0b01, 0.5, False, (45.0, 5.0))
    _, rem = sup.decide(0.05)
    assert rem.kind is RemedyKind.REPLAN and sup.order[0] is Hypothesis.SATURATION
    rem = sup.remedy_failed(0.06, "replanning failed: static torque beyond a limit", no_speed_fits=True)
    assert rem.kind is RemedyKind.RECONFIGURE              # the other hypothesis is still tried
    out = _run(sup, 0.07, 2.0, 1.5)
    assert [r.kind for r in _remedies(out)] == [RemedyKind.STOP]
    assert "no speed fits" in sup.stop_reason


def test_config_refuses_factors_that_do_not_slow_down():
    from rtcore.schema import ConfigError, parse

    with pytest.raises(ConfigError, match="slowdown_factors"):
        parse(FallbackConfig, {"slowdown_factors": [0.5, 0.8]}, file="x.yaml", key="supervisor.fallback")


# -- time scaling ----------------------------------------------------------------------------------
def test_the_slowed_work_cycle_is_the_path_at_the_longer_period():
    path = BumpPath([0.0, 0.1], [0.3, -0.2])
    fast = Trajectory.nominal(path, 1000.0, 1.0, repeat=True)
    slow = time_scaled(fast, 300, 0.5, 0.2)
    ref = Trajectory.nominal(path, 1000.0, 2.0, repeat=True)    # built independently
    cyc = slice(slow.loop_start, None)
    assert len(slow.q[cyc]) == len(ref.q)
    np.testing.assert_allclose(slow.q[cyc], ref.q, atol=1e-10)
    np.testing.assert_allclose(slow.qd[cyc], ref.qd, atol=1e-9)
    # q'' is the mean over the period (reference_rows' convention): within O(h) of the exact one.
    np.testing.assert_allclose(slow.qdd[cyc][:-1], ref.qdd[:-1], atol=5e-3)
    assert slow.metadata["slowdown"] == pytest.approx(0.5)


def test_time_scaling_starts_from_the_row_in_force_and_keeps_the_velocity_continuous():
    path = BumpPath([0.0, 0.0], [0.35, 0.35])
    fast = Trajectory.nominal(path, 1000.0, 0.8, repeat=True)
    k = 1000 + 250                                       # in the second traversal: the wrapped row
    i0 = fast.index(k)
    slow = time_scaled(fast, k, 0.6, 0.2)
    np.testing.assert_allclose(slow.q[0], fast.q[i0], atol=1e-12)
    np.testing.assert_allclose(slow.qd[0], fast.qd[i0], atol=1e-12)
    # Rows consistent: the velocity changes by the recorded mean acceleration every period.
    np.testing.assert_allclose(np.diff(slow.qd, axis=0), slow.qdd[:-1] / 1000.0, atol=1e-12)
    steps = np.abs(np.diff(slow.qd[: slow.loop_start + 1], axis=0)).max()
    assert steps < 0.02                                  # no jump: at most ~q''/rate a period
    # The geometry is unchanged: every slowed angle lies on the path.
    s = np.linspace(0, 1, 20001)
    on_path = path.eval(s)
    d = np.min(np.linalg.norm(slow.q[:, None, :] - on_path[None, ::10, :], axis=2), axis=1)
    assert d.max() < 1e-3


def test_a_single_traversal_is_slowed_to_its_end_and_holds_there():
    path = BumpPath([0.0, 0.0], [0.2, 0.1])
    once = Trajectory.nominal(path, 1000.0, 1.0, repeat=False)
    slow = time_scaled(once, 400, 0.5, 0.1)
    assert not slow.repeat
    np.testing.assert_allclose(slow.q[-1], once.q[-1], atol=1e-12)
    # The ramp (0.1 s, mean speed 0.75 under the smoothstep) covers 0.075 s of the old timing.
    assert slow.duration_s == pytest.approx(0.1 + (0.6 - 0.1 * 0.75) / 0.5, abs=0.002)
    assert slow.row(10 ** 6)[2:4] == (0.0, 0.0)


# -- whole runs ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def paper_plan():
    from rtcore.cli.wiring import load_scenario, planned_trajectory
    from rtcore.config import load_config

    cfg = load_config(None)
    sc = load_scenario("paper-fault")
    return cfg, sc, planned_trajectory(cfg, sc)


def _sim(paper_plan, faults, duration_s=9.0, **kw):
    from rtcore.cli.report import sim_report
    from rtcore.cli.wiring import run_sim

    cfg, sc, (traj, kp, kv) = paper_plan
    sc = dataclasses.replace(sc, faults=tuple(faults), duration_s=duration_s)
    return sim_report(run_sim(cfg, sc, trajectory=traj, kp=kp, kv=kv, **kw))


def test_a_drive_too_weak_to_hold_the_arm_ends_in_a_controlled_stop(paper_plan):
    from rtcore.sim_plant.faults import FaultKind, FaultSpec

    # Joint 2 needs 45.5 N m to hold the arm at the path's start; derated to 45 N m no speed fits.
    r = _sim(paper_plan, [FaultSpec(FaultKind.TORQUE_DERATING, time_s=4.0, scale=0.5, joint=2)])
    assert r["outcome"] == "stopped" and "no speed fits" in r["outcome_reason"]
    events = r["supervisor_events"]
    stop = next(e for e in events if e["decision"] == "stop")
    failed = [e for e in events if e["decision"] in ("switch", "slowdown")][-1]
    assert stop["t_s"] - failed["t_s"] <= 1.0
    assert r["stop_reason"] != "completed"


def test_a_fault_the_drives_absorb_ends_inside_the_tolerance(paper_plan):
    from rtcore.sim_plant.faults import FaultKind, FaultSpec

    r = _sim(paper_plan, [FaultSpec(FaultKind.LINK_MASS, time_s=4.0, scale=1.5, link=3)], duration_s=10.0)
    assert r["outcome"] in ("accommodated", "degraded")
    assert all(e < t for e, t in zip(r["max_abs_error_last_cycle_rad"], r["tolerance_rad"]))
    assert (r["outcome"] == "degraded") == (r["slowdown"] < 1.0)
    off = _sim(paper_plan, [FaultSpec(FaultKind.LINK_MASS, time_s=4.0, scale=1.5, link=3)], duration_s=10.0,
               accommodation=False)
    assert off["outcome"] == "not_accommodated"
    assert any(e >= t for e, t in zip(off["max_abs_error_last_cycle_rad"], off["tolerance_rad"]))


def test_the_wrong_hypothesis_first_is_accommodated_within_half_a_second(paper_plan):
    from rtcore.sim_plant.faults import FaultKind, FaultSpec

    r = _sim(paper_plan, [FaultSpec(FaultKind.LINK_MASS, time_s=4.0, scale=1.1, link=3)], duration_s=6.0,
             priority="saturation")
    acc = [e for e in r["supervisor_events"] if e["decision"] == "accommodated"]
    assert acc and acc[0]["t_s"] - 4.0 <= 0.5
