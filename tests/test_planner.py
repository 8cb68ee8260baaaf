"""Time-optimal planning and Cahill's tolerance scheme (rtcore.planning, rtcore plan).

Oracles: tests/bobrow_oracle.py (an independent fine-grid Bobrow integration with exact
viscous friction, and a bisection on the uniform time-scaling), the closed-form step
response of the critically damped Eq. 10, the model's own inverse dynamics at every
control cycle, and the simulated plant's true state.
"""

import dataclasses
import math

import numpy as np
import pytest
from rtcore.sim_plant.model import PumaArm

from rtcore.analysis.metrics import tracking_error
from rtcore.cli.main import main
from rtcore.cli.wiring import load_scenario, nominal_model, plan_scenario
from rtcore.planning.tolerance import predict_tracking_error, tolerance_gains
from rtcore.planning.topp import (
    PlanFailure,
    PlanningError,
    TorqueLimits,
    dense_check,
    feedforward_torque,
    plan_time_optimal,
    solve_time_optimal,
)
from rtcore.planning.trajectory import BumpPath, Trajectory, WaypointPath
from tests import strict_json
from tests.bobrow_oracle import bobrow_time, uniform_scaling_time

PAPER_PATH = BumpPath(np.radians([0.0, 0.0]), np.radians([20.0, 20.0]))
OTHER_PATHS = {
    "bump elsewhere": BumpPath(np.radians([-30.0, 45.0]), np.radians([35.0, -25.0])),
    "waypoints": WaypointPath(np.radians([(0, 0), (15, -10), (30, 20), (10, 35)])),
}
RATE = 1000.0


@pytest.fixture(scope="module")
def arm():
    return PumaArm.from_yaml()


@pytest.fixture(scope="module")
def paper_solution(arm):
    return solve_time_optimal(PAPER_PATH, arm, (90.0, 90.0), RATE)


# -- time-optimal timing ----------------------------------------------------------------------
def test_paper_path_duration_matches_the_bobrow_oracle(arm, paper_solution):
    t_oracle, _ = bobrow_time(PAPER_PATH, arm, (90.0, 90.0), n=8000)
    assert paper_solution.grid_duration_s == pytest.approx(t_oracle, rel=0.01)
    # The sampled trajectory is a whole number of periods: at most one period longer.
    assert 0.0 <= paper_solution.duration_s - paper_solution.grid_duration_s <= 1.0 / RATE


def test_paper_path_is_faster_than_the_best_uniform_time_scaling(arm, paper_solution):
    t_uniform = uniform_scaling_time(PAPER_PATH, arm, (90.0, 90.0))
    assert paper_solution.duration_s < t_uniform
    assert paper_solution.duration_s < 0.9 * t_uniform      # measured: 0.564 s against 0.809 s


@pytest.mark.parametrize("name", sorted(OTHER_PATHS))
@pytest.mark.parametrize("limits", [(90.0, 90.0), (60.0, 40.0)])
def test_other_paths_and_limits_match_the_oracle(arm, name, limits):
    path = OTHER_PATHS[name]
    sol = solve_time_optimal(path, arm, limits, RATE)
    t_oracle, _ = bobrow_time(path, arm, limits, n=6000)
    assert sol.grid_duration_s == pytest.approx(t_oracle, rel=0.01)
    assert sol.duration_s < uniform_scaling_time(path, arm, limits)
    assert sol.check.passed


def test_every_control_cycle_is_inside_the_limits(arm, paper_solution):
    traj = paper_solution.trajectory()
    tau = np.array([arm.inverse_dynamics(q, qd, qdd) for q, qd, qdd in zip(traj.q, traj.qd, traj.qdd)])
    assert np.all(np.abs(tau) <= 90.0)
    # ... and the plan uses the range: time-optimal means some joint sits at a limit.
    assert np.abs(tau).max() > 89.0
    assert traj.samples == round(paper_solution.duration_s * RATE) + 1


def test_reference_rows_are_consistent(paper_solution):
    """Velocity rows integrate the acceleration rows (mean over each period)."""
    traj = paper_solution.trajectory(repeat=True)
    dv = np.diff(traj.qd, axis=0) * RATE
    assert np.allclose(dv, traj.qdd[:-1], atol=1e-9)
    assert np.allclose(traj.q[0], traj.q[-1]) and np.allclose(traj.qdd[-1], traj.qdd[0])


def test_ignoring_viscous_friction_breaks_the_limits(arm, paper_solution):
    """toppra's own torque model (no viscous term) plans too fast for the real friction."""
    no_visc = PumaArm(arm.params.scaled(viscous_scale=(0.0, 0.0)))
    fast = solve_time_optimal(PAPER_PATH, no_visc, (90.0, 90.0), RATE)
    assert fast.duration_s < paper_solution.duration_s
    assert dense_check(arm, fast.trajectory(), TorqueLimits.symmetric((90.0, 90.0))).worst_excess_nm > 1.0


def test_replanning_from_mid_path_under_derated_limits(arm, paper_solution):
    k = len(paper_solution.s) // 3
    s0, sd0 = float(paper_solution.s[k]), float(paper_solution.sd[k])
    derated = TorqueLimits.symmetric((80.0, 90.0))
    traj = plan_time_optimal(PAPER_PATH, arm, derated, RATE, s_start=s0, sd_start=sd0)
    assert np.allclose(traj.q[0], PAPER_PATH.eval(s0)[0])
    assert np.allclose(traj.qd[0], PAPER_PATH.d(s0)[0] * sd0)
    assert np.allclose(traj.q[-1], PAPER_PATH.eval(1.0)[0]) and np.allclose(traj.qd[-1], 0.0)
    assert dense_check(arm, traj, derated).passed


def test_start_velocity_beyond_what_the_limits_can_stop_is_refused(arm):
    with pytest.raises(PlanningError) as exc:
        plan_time_optimal(PAPER_PATH, arm, (45.0, 90.0), RATE, s_start=0.3, sd_start=5.0)
    assert exc.value.reason is PlanFailure.START_VELOCITY
    assert "cannot be brought to the end" in str(exc.value)


def test_limit_below_static_gravity_is_refused_with_the_reason(arm):
    g2 = float(arm.gravity_torque((0.0, 0.0))[0])           # 31.9 N m at the path's start
    with pytest.raises(PlanningError) as exc:
        solve_time_optimal(PAPER_PATH, arm, (0.8 * g2, 90.0), RATE)
    assert exc.value.reason is PlanFailure.STATIC_TORQUE
    assert "joint 2" in str(exc.value) and "gravity" in str(exc.value)


def test_a_reserve_that_eats_the_range_is_refused(arm):
    limits = TorqueLimits.symmetric((90.0, 90.0)).reserve((-100.0, 0.0), (95.0, 0.0))
    with pytest.raises(PlanningError) as exc:
        solve_time_optimal(PAPER_PATH, arm, limits, RATE)
    assert exc.value.reason is PlanFailure.INVALID_LIMITS


def _config_copy(tmp_path, old: str, new: str):
    """The shipped config folder copied, with one line of rtcore.yaml changed."""
    import shutil

    from rtcore.config import CONFIG_DIR

    shutil.copytree(CONFIG_DIR, tmp_path / "config")
    path = tmp_path / "config" / "rtcore.yaml"
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new))
    return path


def test_cli_infeasible_request_exits_2_with_one_line(tmp_path, capsys):
    conf = _config_copy(tmp_path, "torque_limit_nm: [90.0, 90.0]", "torque_limit_nm: [20.0, 90.0]")
    rc = main(["plan", "--config", str(conf), "--no-verify"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert err[-1].startswith("rtcore plan: cannot plan") and "gravity" in err[-1]
    assert not any("Traceback" in line for line in err)


# -- Eqs. 10 and 18 ----------------------------------------------------------------------------
def test_gains_follow_eq_18_exactly():
    rng = np.random.default_rng(3)
    qdd = rng.normal(size=(500, 2)) * (0.7, 2.0)
    kp, kv = tolerance_gains(qdd, (0.005, 0.0025))
    assert kp[0] == np.abs(qdd[:, 0]).max() / 0.005 and kp[1] == np.abs(qdd[:, 1]).max() / 0.0025
    assert kv == (2.0 * math.sqrt(kp[0]), 2.0 * math.sqrt(kp[1]))


def test_eq_10_prediction_matches_the_critically_damped_step_response():
    kp = (100.0, 400.0)
    kv = tuple(2.0 * math.sqrt(k) for k in kp)
    d = np.tile([[0.5, -1.2]], (2000, 1))
    e, _ = predict_tracking_error(d, kp, kv, 1e-3)
    t = np.arange(2000) * 1e-3
    for j in range(2):
        w = math.sqrt(kp[j])
        exact = d[0, j] / kp[j] * (1.0 - (1.0 + w * t) * np.exp(-w * t))
        assert np.allclose(e[:, j], exact, atol=1e-12)
        # The tolerance bound behind Eq. 18: |e| <= max |q_d''| / kp, approached, never crossed.
        assert np.abs(e[:, j]).max() <= abs(d[0, j]) / kp[j]


# -- Cahill's Steps 1-4 on the paper's scenario -----------------------------------------------
@pytest.fixture(scope="module")
def paper_plan(cfg):
    return plan_scenario(cfg, load_scenario("nominal"), verify=True, use_cache=False)


def test_step4_run_keeps_tolerance_and_limits_every_cycle(cfg, paper_plan):
    rows, layout = paper_plan.verification_rows, paper_plan.verification_layout
    assert len(rows) == round(load_scenario("nominal").duration_s * cfg.timing.rate_hz)
    e = np.abs(tracking_error(rows, layout))
    assert np.all(e <= np.asarray(cfg.control.tolerance_rad))
    tau_cmd = np.abs(layout.pair(rows, "tau", "cmd_nm"))
    assert np.all(tau_cmd <= np.asarray(cfg.control.torque_limit_nm))
    assert int((layout.col(rows, "clamp_mask") != 0).sum()) == 0
    r = paper_plan.report()
    assert r["within_tolerance"] and r["torque_within_limits"] and r["clamped_cycles"] == 0


def test_step2_gains_are_eq_18_of_the_identified_disturbance(cfg, paper_plan):
    d = paper_plan.disturbance
    e = np.asarray(cfg.control.tolerance_rad) * cfg.planner.tolerance_fraction
    assert paper_plan.kp == tuple(np.abs(d.filtered[d.trusted]).max(axis=0) / e)
    assert paper_plan.kv == tuple(2.0 * math.sqrt(k) for k in paper_plan.kp)
    assert paper_plan.trajectory.metadata["kp"] == list(paper_plan.kp)


def test_kalman_low_pass_reduces_the_disturbance_error(paper_plan):
    fig = paper_plan.disturbance.error_figures()
    # Measured against the plant's true q_d'': about 140x (joint 2) and 170x (joint 3).
    assert min(fig["factor"]) > 20.0
    assert all(s > c for s, c in zip(fig["factor"], fig["causal_factor"]))   # smoothing beats lag


def test_reserve_costs_time_but_stays_near_optimal(paper_plan):
    opt, res = paper_plan.optimal.duration_s, paper_plan.reserve.duration_s
    assert opt <= res < 1.3 * opt
    lo, hi = paper_plan.tau_lcm_nm, paper_plan.tau_hcm_nm
    assert all(x <= 0.0 for x in lo) and all(x >= 0.0 for x in hi) and max(hi) > 0.0


def test_plan_for_another_path_keeps_its_tolerance(cfg):
    plan = plan_scenario(cfg, load_scenario("waypoints"), verify=True, use_cache=False)
    r = plan.report()
    assert r["within_tolerance"] and r["torque_within_limits"], r


def test_plan_cli_json_out_and_sim_round_trip(cfg, tmp_path, capsys):
    out = tmp_path / "step4.csv"
    rc = main(["plan", "--scenario", "nominal", "--out", str(out), "--json"])
    report = strict_json.loads(capsys.readouterr().out)
    assert rc == 0
    for key in ("kp", "kv", "duration_nominal_s", "duration_optimal_s", "duration_with_reserve_s",
                "tau_cm_margin_nm", "max_abs_error_rad", "max_abs_torque_nm", "within_tolerance",
                "planning_time_s", "kalman"):
        assert key in report
    assert report["within_tolerance"] is True
    traj = Trajectory.load(out)
    assert traj.repeat and traj.metadata["kp"] == report["kp"] and traj.metadata["kv"] == report["kv"]
    assert traj.metadata["tolerance_rad"] == list(cfg.control.tolerance_rad)
    assert traj.duration_s == pytest.approx(report["duration_with_reserve_s"])
    rc = main(["sim", "--scenario", "nominal", "--trajectory", str(out), "--duration", "2", "--json"])
    sim = strict_json.loads(capsys.readouterr().out)
    assert rc == 0 and sim["kp"] == report["kp"] and sim["within_tolerance"] and sim["clamped_cycles"] == 0


def test_feedforward_of_the_planned_reference_matches_its_limits(cfg, paper_plan):
    arm = nominal_model(cfg)
    traj = paper_plan.trajectory
    tau = feedforward_torque(arm, traj.q, traj.qd, traj.qdd)
    lim = paper_plan.reserve.limits
    assert np.all(tau <= np.asarray(lim.upper_nm) + 1e-9) and np.all(tau >= np.asarray(lim.lower_nm) - 1e-9)


def test_plan_is_memoised_per_process(cfg):
    sc = load_scenario("nominal")
    faulty = dataclasses.replace(sc, name="other name", faults=())
    a = plan_scenario(cfg, sc)
    b = plan_scenario(cfg, faulty)
    assert a is b


@pytest.mark.parametrize("repeat", [True, False])
def test_rows_are_the_table_whatever_the_order_they_are_asked_in_and_after_a_pickle(paper_solution, repeat):
    import pickle

    traj = paper_solution.trajectory(repeat=repeat)
    n, ls = traj.samples, traj.loop_start
    table = np.hstack([traj.q, traj.qd, traj.qdd])

    def expected(k):
        if k < n:
            return table[k]
        if not repeat:
            return np.r_[traj.q[-1], 0.0, 0.0, 0.0, 0.0]
        return table[ls + 1 + (k - n) % (n - 1 - ls)]

    ks = [0, 5, n - 1, n, n + 3, 3 * n + 7, 5, 0, n + 3]          # cached and fresh, wrapped
    size_fresh = len(pickle.dumps(traj))
    for k in range(3 * n):
        traj.row(k)
    assert len(pickle.dumps(traj)) == size_fresh                   # the row cache stays home
    wire = pickle.loads(pickle.dumps(traj))                        # the replanner's way
    for t in (traj, wire):
        for k in ks:
            r = t.row(k)
            assert isinstance(r, tuple) and len(r) == 6
            assert np.array_equal(r, expected(k)), k
            i, r2 = t.lookup(k)
            assert r2 is r and t.index(k) == i
            assert np.array_equal(table[i], expected(k)) or not repeat and k >= n, k
            if k < n:
                assert i == k
            elif repeat:                              # inside the work cycle, past its first row
                assert ls < i < n, k
            else:                                      # past a single traversal: the last
                assert i == n - 1, k


def test_lookup_wraps_a_work_cycle_that_starts_after_a_prefix():
    """A prefix of 4 rows, then a work cycle of rows 3..9 repeated (row 9 is row 3's twin)."""
    from rtcore.planning.trajectory import Trajectory

    q = np.column_stack([np.arange(10.0), -np.arange(10.0)])
    q[9] = q[3]
    z = np.zeros((10, 2))
    traj = Trajectory(1000.0, q, z, z, repeat=True, loop_start=3)
    seen = [traj.lookup(k)[0] for k in range(30)]
    # 0..9 once, then 4..9 over and over (6 rows a traversal of the work cycle).
    assert seen == list(range(10)) + [4, 5, 6, 7, 8, 9] * 3 + [4, 5]
    assert all(traj.lookup(k)[1][:2] == tuple(q[i]) for k, i in enumerate(seen))
