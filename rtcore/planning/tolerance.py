"""Cahill's tolerance scheme (paper Sec. III, Steps 1-4, Eqs. 10-19): ``plan_tolerance_scheme``.

  1. identify q_d'' (Eq. 12) from a trial run, from encoder positions (finite differences)
     and the applied torques, low-passed by a Kalman filter (filterpy) and RTS-smoothed;
  2. k_p = max_t |q_d''| / e, k_v = 2 sqrt(k_p) (Eq. 18);
  3. tau_cm (Eq. 14) predicted by integrating Eq. 10 with these gains; its bounds
     tau_lcm <= 0 <= tau_hcm are constants per joint (the extremes over the trial);
  4. a new time-optimal timing with tau_l - tau_lcm <= tau <= tau_h - tau_hcm (Eq. 19),
     executed with the Step 2 gains.

This module is pure computation: the nominal model and the runs (trial, verification) are
injected by the wiring (``rtcore.cli.wiring``), so it imports neither the plant nor a backend.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from rtcore.config import DisturbanceFilterTuning, PlannerConfig
from rtcore.planning.disturbance_filter import finite_difference_accel_std, lowpass_disturbance
from rtcore.planning.topp import (
    PlanFailure,
    PlanningError,
    TimeOptimalSolution,
    TorqueLimits,
    _toppra,
    feedforward_torque,
    solve_time_optimal,
)
from rtcore.planning.trajectory import Trajectory
from rtcore.schema import to_plain

# -- Step 1: q_d'' from a trial (Eq. 12) ----------------------------------------------------------
TRUSTED_STD_FACTOR = 1.05     # samples whose smoothed std exceeds its median by 5 %: the record's ends

@dataclass
class DisturbanceIdentification:
    """q_d'' over a trial, shape (N, 2) each, at the trial's cycles ``t_s`` (interior rows)."""

    t_s: np.ndarray
    q_rad: np.ndarray          # encoder angles
    raw: np.ndarray            # Eq. 12 from finite differences of the encoder angles
    filtered: np.ndarray       # Kalman low-pass (RTS-smoothed unless configured otherwise)
    causal: np.ndarray         # the causal Kalman filter alone (for comparison)
    true: np.ndarray | None    # from the true state and the true plant (simulation only)
    measurement_std: tuple[float, float]
    trusted: np.ndarray        # (N,) bool: the smoother has settled (not at the record's ends)

    @property
    def max_abs(self) -> np.ndarray:
        """max_t |q_d''| over the trusted samples, per joint (Eq. 18's numerator)."""
        return np.abs(self.filtered[self.trusted]).max(axis=0)

    def error_figures(self) -> dict | None:
        """rms and max error of raw / causal / smoothed q_d'' against the truth, and the factors."""
        if self.true is None:
            return None

        def rms(x):
            return np.sqrt(np.mean((x - self.true) ** 2, axis=0))

        def peak(x):
            return np.abs(x - self.true).max(axis=0)

        raw, filt, caus = rms(self.raw), rms(self.filtered), rms(self.causal)
        return {
            "rms_error_raw_rad_s2": raw.tolist(), "rms_error_filtered_rad_s2": filt.tolist(),
            "rms_error_causal_rad_s2": caus.tolist(),
            "max_error_raw_rad_s2": peak(self.raw).tolist(),
            "max_error_filtered_rad_s2": peak(self.filtered).tolist(),
            "factor": (raw / filt).tolist(), "causal_factor": (raw / caus).tolist(),
            "true_max_abs_rad_s2": np.abs(self.true).max(axis=0).tolist(),
        }


def _centered_torque(rows, layout) -> np.ndarray:
    """The applied torque averaged over the two periods around each row.

    ``tau*_actual_nm`` at row k is what the drive applied over the period ending at row k
    (zero-order hold), so the central second difference at row k sees the mean of rows k
    and k + 1."""
    tau = layout.pair(rows, "tau", "actual_nm")
    return 0.5 * (tau[1:-1] + tau[2:])


def identify_disturbance(rows, layout, model, rate_hz: float, rad_per_count,
                         tuning: DisturbanceFilterTuning, true_model=None) -> DisturbanceIdentification:
    """Eq. 12 on a trial's records: q_d'' = M^-1(q) (tau - M(q) q'' - n(q, q')).

    Uses only what a controller has: encoder angles ``q*_meas_rad`` (q', q'' by central
    differences), the drives' applied torques and the reference velocity (whose sign selects
    the Coulomb term of n, as the controller's model does, so that Eq. 10 holds for this
    q_d''). ``true_model`` (the plant's model, simulation only) gives the true q_d'' at the
    true state ``q*_true_rad``, ``qd*_true_rad_s``: the difference between the nominal model's
    and the plant's accelerations under the same torque.
    """
    dt = 1.0 / rate_hz
    q = layout.pair(rows, "q", "meas_rad")
    if len(q) < 5:
        raise PlanningError(PlanFailure.BAD_REQUEST, f"a trial of {len(q)} cycles is too short")
    qd = (q[2:] - q[:-2]) / (2.0 * dt)
    qdd = (q[2:] - 2.0 * q[1:-1] + q[:-2]) / (dt * dt)
    qc = q[1:-1]
    tau = _centered_torque(rows, layout)
    vref = layout.pair(rows, "qd", "ref_rad_s")[1:-1]
    raw = np.empty_like(qc)
    for k in range(len(qc)):
        raw[k] = _nominal_accel(model, qc[k], qd[k], vref[k], tau[k]) - qdd[k]
    std = tuple(finite_difference_accel_std(r, dt, tuning.measurement_std_counts) for r in rad_per_count)
    causal, smoothed, sm_std = (np.column_stack(x) for x in zip(*(
        lowpass_disturbance(raw[:, j], dt, std[j], tuning) for j in range(2))))
    filt = smoothed if tuning.smoother == "rts" else causal
    # Trust the estimate where the smoother's posterior std has settled (away from the ends).
    trusted = (sm_std <= TRUSTED_STD_FACTOR * np.median(sm_std, axis=0)).all(axis=1)
    true = None
    if true_model is not None:
        qt = layout.pair(rows, "q", "true_rad")[1:-1]
        vt = layout.pair(rows, "qd", "true_rad_s")[1:-1]
        if not np.isnan(qt).any():
            true = np.empty_like(qc)
            for k in range(len(qc)):
                plant = true_model.forward_dynamics_f(qt[k, 0], qt[k, 1], vt[k, 0], vt[k, 1],
                                                      tau[k, 0], tau[k, 1])
                true[k] = _nominal_accel(model, qt[k], vt[k], vref[k], tau[k]) - np.asarray(plant)
    t = layout.col(rows, "t_s")[1:-1]
    return DisturbanceIdentification(t, qc, raw, filt, causal, true, std, trusted)


def _nominal_accel(model, q, qd, vref, tau) -> np.ndarray:
    """M^-1(q) (tau - n(q, q')), the Coulomb sign from the reference velocity."""
    m11, m12, m22, n2, n3 = model.dynamics_f(q[0], q[1], qd[0], qd[1], vref[0], vref[1])
    r2, r3 = tau[0] - n2, tau[1] - n3
    det = m11 * m22 - m12 * m12
    return np.array([(m22 * r2 - m12 * r3) / det, (m11 * r3 - m12 * r2) / det])


# -- Step 2: gains (Eq. 18) ----------------------------------------------------------------------
def tolerance_gains(qdd_disturbance, tolerance_rad) -> tuple[tuple[float, float], tuple[float, float]]:
    """k_p = max_t |q_d''(t)| / e per joint, k_v = 2 sqrt(k_p) (Eq. 18, critical damping).

    With these gains the error system Eq. 10 has impulse response t exp(-sqrt(k_p) t) >= 0,
    whose integral is 1/k_p: |e(t)| <= max |q_d''| / k_p = e for any q_d'' bounded as in the
    trial (from rest, exact q_d'')."""
    peak = np.abs(np.asarray(qdd_disturbance, float)).max(axis=0)
    tol = np.asarray(tolerance_rad, float)
    kp = peak / tol
    if not np.all(kp > 0.0):
        raise PlanningError(PlanFailure.BAD_REQUEST, "the identified q_d'' is zero: no gain follows from Eq. 18")
    kv = 2.0 * np.sqrt(kp)
    return (float(kp[0]), float(kp[1])), (float(kv[0]), float(kv[1]))


# -- Step 3: compensation torque (Eqs. 10, 14) -----------------------------------------------------
def predict_tracking_error(qdd_disturbance, kp, kv, dt_s: float):
    """Integrate Eq. 10, e'' + k_v e' + k_p e = q_d''(t), from rest, q_d'' held over each sample
    (exact discretisation of the linear system). Returns (e, e'), each of shape (N, 2)."""
    from scipy.linalg import expm

    d = np.asarray(qdd_disturbance, float)
    e = np.zeros_like(d)
    ed = np.zeros_like(d)
    for j in range(2):
        A = np.array([[0.0, 1.0], [-kp[j], -kv[j]]])
        big = np.zeros((3, 3))
        big[:2, :2] = A * dt_s
        big[1, 2] = dt_s
        ex = expm(big)
        Ad, Bd = ex[:2, :2], ex[:2, 2]
        x = np.zeros(2)
        for k in range(len(d)):
            e[k, j], ed[k, j] = x
            x = Ad @ x + Bd * d[k, j]
    return e, ed


def compensation_torque(model, q_rad, e, ed, kp, kv) -> np.ndarray:
    """tau_cm = M(q) (k_v e' + k_p e) (Eq. 14), shape (N, 2)."""
    v = np.asarray(kv) * ed + np.asarray(kp) * e
    return np.array([model.mass_matrix(q) @ x for q, x in zip(np.asarray(q_rad), v)])


def compensation_margins(tau_cm) -> tuple[tuple[float, float], tuple[float, float]]:
    """(tau_lcm, tau_hcm): constant bounds per joint, min(tau_cm, 0) and max(tau_cm, 0)."""
    tau_cm = np.asarray(tau_cm, float)
    lo = np.minimum(tau_cm.min(axis=0), 0.0)
    hi = np.maximum(tau_cm.max(axis=0), 0.0)
    return (float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1]))


# -- Steps 1-4 ------------------------------------------------------------------------------------
RunTrial = Callable[..., object]   # (trajectory, kp, kv, duration_s) -> a run with .rows and .loop.layout


@dataclass
class PlanResult:
    """What Cahill's Steps 1-4 leave: the Step 4 trajectory and gains, and every figure."""

    scenario: str
    trajectory: Trajectory              # Step 4, repeating as the scenario's work cycle
    kp: tuple[float, float]
    kv: tuple[float, float]
    tolerance_rad: tuple[float, float]
    tolerance_fraction: float
    optimal: TimeOptimalSolution        # no reserve
    reserve: TimeOptimalSolution        # Step 4 (Eq. 19)
    trial_trajectory: Trajectory
    trial_kp: tuple[float, float]
    trial_kv: tuple[float, float]
    trial_summary: dict
    disturbance: DisturbanceIdentification
    tau_cm: np.ndarray
    predicted_error: np.ndarray
    tau_lcm_nm: tuple[float, float]
    tau_hcm_nm: tuple[float, float]
    planning_time_s: float
    trial_wall_s: float                 # wall time of the trial and margin-round runs
    predicted_margins: tuple = ((0.0, 0.0), (0.0, 0.0))     # Step 3 from Eq. 10 alone
    margin_rounds: list = dataclasses.field(default_factory=list)
    identification_time_s: float = 0.0
    verification: dict | None = None
    verification_rows: np.ndarray | None = None
    verification_layout: object = None
    verify_wall_s: float = 0.0

    def report(self) -> dict:
        """The figures of ``rtcore plan --json``."""
        out = {
            "scenario": self.scenario,
            "rate_hz": self.optimal.rate_hz,
            "trial_timing": self.trial_summary["timing"],
            "duration_nominal_s": self.trial_trajectory.duration_s,
            "duration_trial_s": self.trial_summary["duration_s"],
            "duration_optimal_s": self.optimal.duration_s,
            "duration_with_reserve_s": self.reserve.duration_s,
            "trial": self.trial_summary,
            "kp": list(self.kp), "kv": list(self.kv),
            "tolerance_rad": list(self.tolerance_rad),
            "tolerance_fraction": self.tolerance_fraction,
            "max_abs_qdd_disturbance_rad_s2": self.disturbance.max_abs.tolist(),
            "kalman": dict(self.disturbance.error_figures() or {},
                           measurement_std_rad_s2=list(self.disturbance.measurement_std)),
            "tau_cm_margin_nm": {"low": list(self.tau_lcm_nm), "high": list(self.tau_hcm_nm)},
            "tau_cm_margin_eq10_nm": {"low": list(self.predicted_margins[0]),
                                      "high": list(self.predicted_margins[1])},
            "margin_rounds": [to_plain(r) for r in self.margin_rounds],
            "limits_with_reserve_nm": {"lower": list(self.reserve.planned_limits.lower_nm),
                                       "upper": list(self.reserve.planned_limits.upper_nm)},
            "predicted_max_abs_error_rad": np.abs(self.predicted_error).max(axis=0).tolist(),
            "feedforward_torque_range_nm": {
                "optimal": {"min": list(self.optimal.check.min_torque_nm),
                            "max": list(self.optimal.check.max_torque_nm)},
                "with_reserve": {"min": list(self.reserve.check.min_torque_nm),
                                 "max": list(self.reserve.check.max_torque_nm)}},
            "toppra": {"grid_points": len(self.optimal.grid_s),
                       "viscous_iterations": [self.optimal.viscous_iterations, self.reserve.viscous_iterations],
                       "dense_check_solves": [self.optimal.dense_iterations, self.reserve.dense_iterations],
                       "grid_duration_optimal_s": self.optimal.grid_duration_s,
                       "grid_duration_with_reserve_s": self.reserve.grid_duration_s},
            "planning_time_s": self.planning_time_s,
            "identification_time_s": self.identification_time_s,
            "trial_wall_s": self.trial_wall_s,
        }
        if self.verification is not None:
            v = self.verification
            out.update({k: v[k] for k in ("max_abs_error_rad", "max_abs_torque_nm", "within_tolerance",
                                          "clamped_cycles", "cycles_outside_tolerance")})
            out["max_abs_torque_cmd_nm"] = v["max_abs_torque_cmd_nm"]
            out["torque_within_limits"] = v["torque_within_limits"]
            out["verify_duration_s"] = v["duration_s"]
            out["verify_wall_s"] = self.verify_wall_s
        return out


def _run_summary(run, tolerance_rad, limits_nm, rate_hz: float, timing: str) -> dict:
    from rtcore.analysis import metrics

    rows, layout = run.rows, run.loop.layout
    s = metrics.summary(rows, layout, tolerance_rad)
    cmd = np.abs(layout.pair(rows, "tau", "cmd_nm")).max(axis=0)
    s["max_abs_torque_cmd_nm"] = cmd.tolist()
    s["torque_within_limits"] = bool(np.all(cmd <= np.asarray(limits_nm)) and s["clamped_cycles"] == 0)
    s["duration_s"] = len(rows) / rate_hz
    s["timing"] = timing
    return s


def commanded_compensation(rows, layout, model) -> np.ndarray:
    """tau_cmd - tau_ff(reference), shape (N, 2): all the controller added to the planned
    feed-forward torque in a run (Eq. 14's tau_cm with the estimated velocity, plus n(q, q')
    and M(q) taken at the measured rather than the reference state)."""
    ff = feedforward_torque(model, layout.pair(rows, "q", "ref_rad"), layout.pair(rows, "qd", "ref_rad_s"),
                            layout.pair(rows, "qdd", "ref_rad_s2"))
    return layout.pair(rows, "tau", "cmd_nm") - ff


@dataclass(frozen=True)
class MarginRound:
    """One round of Steps 3-4: the margins planned with, and what a run on that plan needed."""

    tau_lcm_nm: tuple[float, float]
    tau_hcm_nm: tuple[float, float]
    duration_s: float
    needed_low_nm: tuple[float, float]      # min of tau_cmd - tau_ff over the run
    needed_high_nm: tuple[float, float]
    clamped_cycles: int
    max_abs_error_rad: tuple[float, float]


def plan_tolerance_scheme(cfg, scenario, model, run_trial: RunTrial, *, rad_per_count,
                          true_model=None, verify: bool = True, progress=None) -> PlanResult:
    """Cahill's Steps 1-4 for ``scenario``'s path (module docstring), executed and verified.

    ``cfg``: RtcoreConfig; ``scenario``: its ``path`` (PathSpec), ``name`` and ``duration_s``
    are used. ``model``: the nominal model (PumaArm API). ``run_trial(trajectory, kp, kv,
    duration_s)`` runs the robot (the healthy one: the plan must not know the scenario's
    faults) and returns a run with ``.rows`` and ``.loop.layout``. ``rad_per_count``: encoder
    resolution per joint. ``true_model``: the plant's model, to measure the Kalman low-pass
    against the true q_d'' (simulation only). ``verify``: run Step 4 and report its errors.

    After the paper's Steps 3-4 (margins from Eq. 10 / Eq. 14), up to
    ``planner.margin_rounds`` rounds run the Step 4 trajectory with the Step 2 gains for
    ``trial_traversals`` traversals and, if any cycle clamped, widen the margins to what the
    controller commanded beyond the feed-forward in that run (``commanded_compensation``)
    and plan Step 4 again: Eq. 10 knows nothing of the velocity estimator's lag.
    """
    say = progress or (lambda msg: None)
    pc: PlannerConfig = cfg.planner
    rate = cfg.timing.rate_hz
    dt = 1.0 / rate
    limits = TorqueLimits.symmetric(cfg.control.torque_limit_nm)
    tol = tuple(float(x) for x in cfg.control.tolerance_rad)
    path = scenario.path.build()
    repeat, dwell = scenario.path.repeat, scenario.path.dwell_s
    closed = bool(np.abs(path.eval(1.0) - path.eval(0.0)).max() < 1e-9)
    if repeat and not closed:
        raise PlanningError(PlanFailure.BAD_REQUEST,
                            "the path does not end where it starts, so it cannot repeat as a work cycle "
                            "(set path.repeat: false or close the path)")
    plan_s = 0.0            # time in the toppra planner
    other_s = 0.0           # identification, gains, Eq. 10

    _toppra()               # imported before the clock starts: planning_time_s is the solves alone
    t0 = time.perf_counter()
    optimal = solve_time_optimal(path, model, limits, rate, cfg=pc)
    plan_s += time.perf_counter() - t0
    # The trial repeats the path when it is closed; an open path is run once, then held.
    if pc.trial_timing == "optimal":
        trial_traj = optimal.trajectory(repeat=closed, dwell_s=dwell, metadata={"role": "Step 1 trial"})
    else:
        trial_traj = Trajectory.nominal(path, rate, scenario.path.period_s, repeat=closed, dwell_s=dwell)
    say(f"time-optimal timing {optimal.duration_s:.4f} s; Step 1 trial ({pc.trial_traversals} traversals)")

    trial_kp, trial_kv = tuple(cfg.control.kp), tuple(cfg.control.kv)
    traversal_s = trial_traj.duration_s
    w0 = time.perf_counter()
    trial = run_trial(trial_traj, trial_kp, trial_kv, traversal_s * pc.trial_traversals)
    runs_s = time.perf_counter() - w0
    rows, layout = trial.rows, trial.loop.layout
    trial_summary = _run_summary(trial, tol, cfg.control.torque_limit_nm, rate, pc.trial_timing)
    trial_summary.update(kp=list(trial_kp), kv=list(trial_kv), traversals=pc.trial_traversals)

    t0 = time.perf_counter()
    ident = identify_disturbance(rows, layout, model, rate, rad_per_count, pc.disturbance_filter,
                                 true_model=true_model)
    e_design = tuple(pc.tolerance_fraction * x for x in tol)
    kp, kv = tolerance_gains(ident.filtered[ident.trusted], e_design)
    e_pred, ed_pred = predict_tracking_error(ident.filtered, kp, kv, dt)
    tau_cm = compensation_torque(model, ident.q_rad, e_pred, ed_pred, kp, kv)
    tau_lcm, tau_hcm = compensation_margins(tau_cm)
    other_s += time.perf_counter() - t0
    predicted_margins = (tau_lcm, tau_hcm)

    rounds: list[MarginRound] = []
    while True:
        # Eq. 19, and what Eq. 27 will need once a fault changes the dynamics: at the torque
        # limit reconfiguration has nothing left to cancel the fault with.
        acc = pc.accommodation_reserve_nm
        reserved = limits.reserve(tau_lcm, tau_hcm).tightened(acc, acc)
        say(f"Step 4 with kp = ({kp[0]:.1f}, {kp[1]:.1f}), limits [{reserved.lower_nm[0]:.1f}, "
            f"{reserved.upper_nm[0]:.1f}] / [{reserved.lower_nm[1]:.1f}, {reserved.upper_nm[1]:.1f}] N m")
        t0 = time.perf_counter()
        step4 = solve_time_optimal(path, model, reserved, rate, cfg=pc)
        plan_s += time.perf_counter() - t0
        meta = {"role": "Cahill Step 4", "scenario": scenario.name, "kp": list(kp), "kv": list(kv),
                "tolerance_rad": list(tol), "tolerance_fraction": pc.tolerance_fraction,
                "tau_cm_margin_nm": {"low": list(tau_lcm), "high": list(tau_hcm)},
                "duration_optimal_s": optimal.duration_s}
        traj = step4.trajectory(repeat=repeat, dwell_s=dwell, metadata=meta)
        if len(rounds) >= pc.margin_rounds:
            break
        w0 = time.perf_counter()
        check = run_trial(traj, kp, kv, step4.duration_s * pc.trial_traversals)
        runs_s += time.perf_counter() - w0
        need = commanded_compensation(check.rows, check.loop.layout, model)
        summary = _run_summary(check, tol, cfg.control.torque_limit_nm, rate, "step4")
        lo, hi = need.min(axis=0), need.max(axis=0)
        rounds.append(MarginRound(tau_lcm, tau_hcm, step4.duration_s, tuple(map(float, lo)),
                                  tuple(map(float, hi)), summary["clamped_cycles"],
                                  tuple(summary["max_abs_error_rad"])))
        if summary["clamped_cycles"] == 0:
            break
        tau_lcm = tuple(float(min(a, b, 0.0)) for a, b in zip(tau_lcm, lo))
        tau_hcm = tuple(float(max(a, b, 0.0)) for a, b in zip(tau_hcm, hi))

    result = PlanResult(scenario.name, traj, kp, kv, tol, pc.tolerance_fraction, optimal, step4,
                        trial_traj, trial_kp, trial_kv, trial_summary, ident, tau_cm, e_pred,
                        tau_lcm, tau_hcm, plan_s, runs_s, predicted_margins=predicted_margins,
                        margin_rounds=rounds, identification_time_s=other_s)
    if verify:
        duration = pc.verify_duration_s or scenario.duration_s
        say(f"Step 4 trajectory {step4.duration_s:.4f} s; verification run ({duration:g} s)")
        w0 = time.perf_counter()
        run = run_trial(traj, kp, kv, duration)
        result.verify_wall_s = time.perf_counter() - w0
        result.verification = _run_summary(run, tol, cfg.control.torque_limit_nm, rate, "step4")
        result.verification_rows = run.rows
        result.verification_layout = run.loop.layout
    return result


# -- for the rest of the system: the Step 4 plan of a scenario, computed once per process -------
_CACHE: dict[str, PlanResult] = {}


def plan_cache_key(cfg, scenario) -> str:
    """What the plan depends on: the controller config (less its source path), the robot file's
    content, the scenario's path, plant, sensors and seed (not its faults or its name)."""
    c = to_plain(cfg)
    c.pop("source", None)
    try:
        robot = cfg.resolve(cfg.control.robot).read_text()
    except OSError:
        robot = cfg.control.robot
    sc = {k: to_plain(getattr(scenario, k)) for k in ("path", "plant", "sensors", "seed", "duration_s")}
    return json.dumps([c, robot, sc], sort_keys=True, default=str)


def plan_for_scenario(cfg, scenario, *, model, run_trial: RunTrial, rad_per_count, true_model=None,
                      verify: bool = False, use_cache: bool = True, progress=None) -> PlanResult:
    """``plan_tolerance_scheme`` memoised per process on ``plan_cache_key`` (the wiring,
    ``rtcore.cli.wiring.plan_scenario``, supplies model and runs). A cached plan without a
    verification is re-run when one is asked for."""
    key = plan_cache_key(cfg, scenario)
    hit = _CACHE.get(key) if use_cache else None
    if hit is not None and (hit.verification is not None or not verify):
        return hit
    result = plan_tolerance_scheme(cfg, scenario, model, run_trial, rad_per_count=rad_per_count,
                                   true_model=true_model, verify=verify, progress=progress)
    if use_cache:
        _CACHE[key] = result
    return result
