"""The paper's fault scenario end to end: plan, fault, detection, accommodation (issues 4, 5).

These run the shipped scenarios through the same wiring as `rtcore sim`; the planned
trajectory is memoised per process, so the module plans each robot once.
"""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from rtcore.sim_plant.faults import FaultKind, FaultSpec, Profile

from rtcore.cli.calibrate_cmd import healthy_variants
from rtcore.cli.report import sim_report
from rtcore.cli.wiring import load_scenario, planned_trajectory, run_sim
from rtcore.control.estimator import Detection
from tests.clocks import LateWakeClock, StallClock


@pytest.fixture(scope="module")
def paper():
    return load_scenario("paper-fault")


def _report(cfg, scenario, **kw):
    traj, kp, kv = planned_trajectory(cfg, scenario)
    return sim_report(run_sim(cfg, scenario, trajectory=traj, kp=kp, kv=kv, **kw))


def test_without_accommodation_the_fault_leaves_the_tolerance(cfg, paper):
    r = _report(cfg, paper, accommodation=False)
    tol = r["tolerance_rad"]
    assert r["error_by_phase_rad"]["pre_fault"][0] <= tol[0]
    assert any(e > t for e, t in zip(r["error_by_phase_rad"]["post_fault_peak"], tol))


def test_paper_fault_is_detected_and_accommodated(cfg, paper):
    r = _report(cfg, paper)
    assert r["detected"] and r["false_alarms"] == 0
    assert r["detection_delay_s"] < 0.050
    # Reconfigured within a supervisor period of the detection: the error has no time to grow
    # (without accommodation this fault takes the error out of the tolerance only ~0.5 s later,
    # so the accommodation delay alone could not tell a fast reaction from a slow one).
    assert r["reconfiguration_time_s"] - r["fault_time_s"] < r["detection_delay_s"] + 0.011
    assert r["accommodation_delay_s"] is not None and r["accommodation_delay_s"] < 0.34
    assert r["supervisor_phase"] == "accommodated"
    tol = r["tolerance_rad"]
    assert all(e <= t for e, t in zip(r["error_by_phase_rad"]["post_accommodation"], tol))
    assert r["hypothesis_order"][0] == "dynamics"


@pytest.mark.parametrize("scale,profile", [(1.05, Profile.ABRUPT), (1.25, Profile.ABRUPT),
                                           (1.10, Profile.INCIPIENT)])
def test_other_link3_mass_faults_are_detected(cfg, paper, scale, profile):
    fault = FaultSpec(FaultKind.LINK_MASS, time_s=4.0, scale=scale, link=3, profile=profile, tau_s=0.2)
    sc = dataclasses.replace(paper, faults=(fault,), name=f"mass-{scale}-{profile.value}")
    r = _report(cfg, sc)
    assert r["detected"] and r["false_alarms"] == 0, r
    assert r["detection_delay_s"] < 0.3, r["detection_delay_s"]


@pytest.mark.slow
def test_no_false_alarms_over_20_healthy_robots(cfg, paper):
    # Other seeds than `rtcore calibrate` used (it starts at 1000): these robots are new to it.
    for sc in healthy_variants(paper, 20, 0.05, seed=0):
        r = _report(cfg, sc)
        assert r["false_alarms"] == 0 and r.get("hypothesis_order") is None, (sc.name, r)


@pytest.mark.parametrize("scenario,right", [("paper-fault", "dynamics"), ("derating", "saturation")])
def test_fuzzy_order_is_the_faster_and_the_wrong_one_still_recovers(cfg, scenario, right):
    sc = load_scenario(scenario)
    wrong = "saturation" if right == "dynamics" else "dynamics"
    auto, forced_wrong = _report(cfg, sc, priority="auto"), _report(cfg, sc, priority=wrong)
    assert auto["hypothesis_order"][0] == right
    assert forced_wrong["hypothesis_order"][0] == wrong
    # Back inside the tolerance for at least a work cycle before the run ends (None otherwise).
    assert auto["accommodation_delay_s"] is not None and forced_wrong["accommodation_delay_s"] is not None
    assert auto["accommodation_delay_s"] < forced_wrong["accommodation_delay_s"]
    assert auto["supervisor_phase"] == forced_wrong["supervisor_phase"] == "accommodated"
    assert [a["hypothesis"] for a in forced_wrong["remedies_applied"]] == [wrong, right]
    for r in (auto, forced_wrong):
        assert all(p["ok"] for p in r.get("replanning", []))




@pytest.mark.parametrize("scenario,every", [("paper-fault", 250), ("nominal", 173)])
def test_missed_deadlines_neither_raise_a_false_alarm_nor_hide_the_fault(cfg, scenario, every):
    """The drives sample at each release and hold the torque over a skipped one; the state
    filter and Eq. 24 span the periods between two samples. Then a late controller sees its
    late samples for what they are: the healthy robot raises no alarm, the paper's fault is
    found as fast as in lockstep."""
    sc = load_scenario(scenario)
    traj, kp, kv = planned_trajectory(cfg, sc)
    late = run_sim(cfg, sc, trajectory=traj, kp=kp, kv=kv, duration_s=10.0,
                   clock=LateWakeClock(cfg.timing.period_ns, every))
    stats = late.loop.executive.stats
    releases = round(10.0 * cfg.timing.rate_hz)
    assert stats.deadline_misses >= releases // every - 1 and stats.skipped_periods >= stats.deadline_misses // 3
    lay, rows = late.loop.layout, late.rows
    t_s, stamp_ns = rows[:, lay.index["t_s"]], rows[:, lay.index["stamp_ns"]]
    steps = np.diff(t_s) * cfg.timing.rate_hz
    assert (steps > 1.5).any()                            # skipped releases
    assert (stamp_ns == (t_s * 1e9).round()).all()        # each sample at its release
    spans = rows[1:, lay.index["sample_periods"]]
    assert np.array_equal(spans, steps.round()) and spans.max() == 2
    if not sc.faults:
        assert late.loop.alarm_time_s is None
    else:
        lockstep = run_sim(cfg, sc, trajectory=traj, kp=kp, kv=kv, duration_s=10.0)
        assert sc.faults[0].time_s <= late.loop.alarm_time_s <= lockstep.loop.alarm_time_s + 0.01


@pytest.mark.parametrize("late_periods", [7.4, 10.3])
def test_long_stalls_raise_no_false_alarm_on_the_nominal_path(cfg, late_periods):
    """Host stalls of 7-10 ms once the estimator is armed (11.5 s on nominal's 10-s work
    cycle; a 60-s bench on 12-16 whose longest stall was 7.4 ms raised a false alarm). The state
    filter's gain over the span is that span's Kalman gain (the one-period gain kicked the
    velocity estimate by ~0.04 rad/s), and the detection low-pass weighs the late sample as one
    sample."""
    sc = load_scenario("nominal")
    late = run_sim(cfg, sc, duration_s=19.0,
                   clock=StallClock(cfg.timing.period_ns, range(12_000, 19_000, 737), late_periods))
    assert late.loop.layout.col(late.rows, "sample_periods").max() >= int(late_periods)
    est = late.loop.fault_estimator
    assert est.state is Detection.ARMED and est.armed_at_s < 12.0     # before the first stall
    assert late.loop.alarm_time_s is None


@pytest.mark.parametrize("late_fraction", [0.005, 0.01])
def test_rows_skipped_while_learning_do_not_delay_arming_by_a_traversal(cfg, late_fraction):
    """Late wake-ups on 0.5 or 1 % of the releases skip rows of nominal's 10-s work cycle while
    the baseline is learned (about 0.6 and 1.2 % of its rows). The estimator arms when the
    traversal ends (a period after 11.5 s), or, with more than 1 % of the rows missing, as soon
    as the next traversal has brought them under 1 %; not a traversal later. The rows still
    missing are not judged, and there is no alarm."""
    import random

    from rtcore.control.estimator import UNJUDGED_ROWS_MAX_FRACTION

    rng = random.Random(1)
    late_releases = [k for k in range(1, 14_000) if rng.random() < late_fraction]
    late = run_sim(cfg, load_scenario("nominal"), duration_s=14.0,
                   clock=StallClock(cfg.timing.period_ns, late_releases, 2.6))
    est = late.loop.fault_estimator
    assert late.loop.executive.stats.skipped_periods > 50
    assert 0 < est.rows_without_baseline <= UNJUDGED_ROWS_MAX_FRACTION * 10_000
    if late_fraction < 0.01:
        assert est.armed_at_s == pytest.approx(11.501)
    else:
        assert 11.501 < est.armed_at_s < 13.0
    assert late.loop.alarm_time_s is None


@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="known limit (docs/realtime.md, stalls): on the time-optimal path a 7-ms stall at 3.5 s "
                          "displaces the arm from the rows its per-row residual baseline was "
                          "learned on, and |Edet_2| reaches delta 22 ms later")
def test_a_long_stall_on_the_time_optimal_path_raises_no_false_alarm(cfg):
    sc = load_scenario("paper-fault")
    traj, kp, kv = planned_trajectory(cfg, sc)
    late = run_sim(cfg, sc, trajectory=traj, kp=kp, kv=kv, duration_s=3.9,
                   clock=StallClock(cfg.timing.period_ns, [3500], 7.4))
    assert late.loop.alarm_time_s is None


@pytest.mark.parametrize("scenario", ["paper-fault", "nominal"])
def test_missed_deadlines_on_the_bus_move_the_arm_by_the_periods_that_passed(cfg, scenario):
    """On the CAN emulation under a clock that misses releases, a SYNC after skipped ones
    moves the arm by the periods that passed and the sample spans them (as on the sim
    backend): no false alarm, and the fault is found within 0.1 s of it. (When the drives
    stepped one period per SYNC, the arm lagged its reference by every skipped period.)"""
    sc = load_scenario(scenario)
    traj, kp, kv = planned_trajectory(cfg, sc)
    late = run_sim(cfg, sc, trajectory=traj, kp=kp, kv=kv, duration_s=6.0, backend="can",
                   clock=LateWakeClock(cfg.timing.period_ns, 250))
    stats = late.loop.executive.stats
    assert stats.skipped_periods >= 10
    spans = late.loop.layout.col(late.rows, "sample_periods")
    assert spans.max() >= 2 and spans.sum() == len(late.rows) + stats.skipped_periods
    if not sc.faults:
        assert late.loop.alarm_time_s is None
    else:
        assert sc.faults[0].time_s <= late.loop.alarm_time_s <= sc.faults[0].time_s + 0.1

SCENARIOS = Path(__file__).parent / "data" / "scenarios"


@pytest.fixture(scope="module")
def anypath():
    """config/anypath.yaml: the commissioned model and the momentum observer on (issue 25)."""
    from rtcore.config import CONFIG_DIR, load_config

    return load_config(CONFIG_DIR / "anypath.yaml")


@pytest.mark.parametrize("name,within_s", [("nominal-once", 0.04), ("waypoints-once", 0.25),
                                           (str(SCENARIOS / "other-waypoints-once.yaml"), 0.04)])
def test_a_path_run_once_raises_no_false_alarm_and_the_observer_finds_the_fault(anypath, name, within_s):
    """No per-row baseline on a path that does not repeat: the commissioned model and the
    momentum observer hold detection there (issue 25; docs/estimator.md, any path). The
    bounds are the 50-robot campaign's worst cases rounded up (docs/results.md)."""
    sc = load_scenario(name)
    healthy = _report(anypath, sc)
    assert healthy["false_alarms"] == 0 and healthy["residuals"]["momentum_observer"]["first_crossing_s"] is None
    fault = FaultSpec(FaultKind.LINK_MASS, time_s=4.0, scale=1.10, link=3)
    r = _report(anypath, dataclasses.replace(sc, faults=(fault,)), duration_s=5.0, accommodation=False)
    assert r["detected"] and r["false_alarms"] == 0
    assert r["residuals"]["momentum_observer"]["delay_s"] < within_s, r["residuals"]


def test_after_a_replan_a_second_fault_is_detected(anypath):
    """derating (replanned) then +10 % link-3 mass at 6 s: the replan dropped the per-row
    baselines, the observer's plain statistic finds the second fault."""
    r = _report(anypath, load_scenario(str(SCENARIOS / "derating-then-mass.yaml")))
    assert r["replanned_at_s"] is not None and r["replanned_at_s"] < 6.0
    mo = r["residuals"]["momentum_observer"]["first_crossing_s"]
    assert mo is not None and 6.0 < mo < 6.1
