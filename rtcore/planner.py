"""Time-optimal path timing under torque limits, and Cahill's tolerance scheme (paper Sec. III).

**Time-optimal timing** (Eqs. 6-9). On a joint path q = f(s), s in [s0, 1], the dynamics
(Eq. 6) become, for a timing s(t) with s' > 0,

    tau(s, s', s'') = a(s) s'' + b(s) s'^2 + v(s) s' + c(s)                       (Eq. 8)
    a = M(f) f',  b = M(f) f'' + C(f, f'),  v = B f',  c = g(f) + Tc(sign f')

(B: joint-side viscous B G^2, Tc: joint-side Coulomb |G| Tc, asymmetric). The timing that
minimises t_f under tau_l <= tau <= tau_h (Eq. 9) is found with toppra (TOPP-RA). Its
constraints are linear in (u, x) = (s'', s'^2); the viscous term v s' = v sqrt(x) is not.
We handle it **exactly, by a Newton (fixed-point) iteration**: each toppra solve
linearises v sqrt(x) on the tangent at the previous solution's x_k(s),

    v sqrt(x) ~ v sqrt(x_k) / 2 + v x / (2 sqrt(x_k)),

and the iteration stops when the viscous torque that was planned with and the one of the
resulting timing differ by less than ``viscous_tolerance_nm`` at every grid point (4-5
solves; the first solve has no viscous term, i.e. toppra's own torque model). The
constraints then hold at the grid points with the exact friction model. Between grid
points toppra's timing (constant s'' per grid interval) may exceed a limit: the trajectory
sampled at the control rate is checked at every control cycle with the exact model
(``feedforward_torque``) and, where it exceeds a limit, that limit is tightened by the
excess and the timing solved again, until every cycle is inside (``DenseCheck``).

**Cahill's scheme** (Steps 1-4, Eqs. 10-19): ``plan_tolerance_scheme``.

  1. identify q_d'' (Eq. 12) from a trial run, from encoder positions (finite differences)
     and the applied torques, low-passed by a Kalman filter (filterpy) and RTS-smoothed;
  2. k_p = max_t |q_d''| / e, k_v = 2 sqrt(k_p) (Eq. 18);
  3. tau_cm (Eq. 14) predicted by integrating Eq. 10 with these gains; its bounds
     tau_lcm <= 0 <= tau_hcm are constants per joint (the extremes over the trial);
  4. a new time-optimal timing with tau_l - tau_lcm <= tau <= tau_h - tau_hcm (Eq. 19),
     executed with the Step 2 gains.

This module is pure computation: the nominal model and the runs (trial, verification) are
injected by the wiring (``rtcore.app``), so it imports neither the plant nor a backend.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from rtcore.filters import DisturbanceFilterTuning, finite_difference_accel_std, lowpass_disturbance
from rtcore.schema import spec, to_plain
from rtcore.trajectory import Path, Trajectory


# -- configuration -------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlannerConfig:
    """The ``planner:`` section of config/rtcore.yaml."""

    grid_intervals: int = spec(400, min=10, max=20000, doc="uniform s-grid intervals of a toppra solve")
    grid_refine_levels: int = spec(
        8, min=0, max=30, doc="extra grid points halving towards the path's ends and rest points")
    viscous_tolerance_nm: float = spec(1e-3, gt=0.0, doc="stop the viscous iteration below this, N m")
    max_viscous_iterations: int = spec(30, min=1, doc="toppra solves of the viscous iteration")
    max_dense_iterations: int = spec(8, min=1, doc="re-solves after a control-cycle limit check fails")
    trial_timing: Literal["optimal", "nominal"] = spec(
        "optimal", doc="Step 1 trial: time-optimal with no reserve, or the path's nominal period_s")
    trial_traversals: int = spec(3, min=1, doc="traversals of the path in the trial run")
    tolerance_fraction: float = spec(
        0.5, gt=0.0, max=1.0, doc="Eq. 18 uses this fraction of control.tolerance_rad (safety factor)")
    accommodation_reserve_nm: tuple[float, float] = spec(
        (0.0, 0.0), min=0.0, doc="torque held back beyond Eq. 19's margins, for fault accommodation (Eq. 27)")
    margin_rounds: int = spec(
        3, min=0, doc="runs of the Step 4 plan that may widen the margins to what was commanded")
    verify_duration_s: float | None = spec(
        None, gt=0.0, doc="Step 4 verification run length, s (None: the scenario's duration_s)")
    disturbance_filter: DisturbanceFilterTuning = spec(  # noqa: RUF009  (frozen: shared default is safe)
        DisturbanceFilterTuning(), doc="Kalman low-pass of the identified q_d'' (Step 1)")


# -- outcomes ------------------------------------------------------------------------------------
class PlanFailure(enum.Enum):
    """Why a request cannot be planned."""

    INVALID_LIMITS = "invalid limits"                 # lower >= upper (e.g. the reserve eats the range)
    STATIC_TORQUE = "static torque beyond a limit"    # gravity (+ friction) outside the limits
    START_VELOCITY = "start velocity not controllable"
    UNCONTROLLABLE = "path not traversable"           # toppra found no controllable set
    DENSE_CHECK = "control-cycle limit check failed"
    BAD_REQUEST = "bad request"


class PlanningError(Exception):
    """An infeasible or malformed planning request; ``str()`` says why, ``reason`` classifies it."""

    def __init__(self, reason: PlanFailure, message: str):
        self.reason = reason
        self.message = message
        super().__init__(f"{reason.value}: {message}")


@dataclass(frozen=True)
class TorqueLimits:
    """tau_l <= tau <= tau_h per joint (Eq. 7), N m; constant along the path."""

    lower_nm: tuple[float, float]
    upper_nm: tuple[float, float]

    @classmethod
    def symmetric(cls, limit_nm) -> TorqueLimits:
        return cls((-float(limit_nm[0]), -float(limit_nm[1])), (float(limit_nm[0]), float(limit_nm[1])))

    @classmethod
    def coerce(cls, limits) -> TorqueLimits:
        return limits if isinstance(limits, TorqueLimits) else cls.symmetric(limits)

    def reserve(self, tau_lcm_nm, tau_hcm_nm) -> TorqueLimits:
        """Eq. 19: tau_l - tau_lcm <= tau <= tau_h - tau_hcm (tau_lcm <= 0 <= tau_hcm)."""
        return TorqueLimits(tuple(float(a - b) for a, b in zip(self.lower_nm, tau_lcm_nm)),
                            tuple(float(a - b) for a, b in zip(self.upper_nm, tau_hcm_nm)))

    def tightened(self, lower_by_nm, upper_by_nm) -> TorqueLimits:
        return TorqueLimits(tuple(float(a + b) for a, b in zip(self.lower_nm, lower_by_nm)),
                            tuple(float(a - b) for a, b in zip(self.upper_nm, upper_by_nm)))


@dataclass(frozen=True)
class DenseCheck:
    """The feed-forward torque of a sampled trajectory against the limits, every control cycle."""

    max_torque_nm: tuple[float, float]           # max over cycles, per joint
    min_torque_nm: tuple[float, float]
    worst_excess_nm: float                       # > 0: some cycle is over a limit by this much
    cycles: int

    @property
    def passed(self) -> bool:
        return self.worst_excess_nm <= 0.0


@dataclass
class TimeOptimalSolution:
    """A time-optimal timing of ``path``: the grid solution and its samples at the control rate.

    ``grid_s``, ``grid_sd`` (shape (G,)): s and s' at toppra's grid points; ``s``, ``sd``,
    ``sdd`` (shape (N,)): the timing at each control cycle, N = duration * rate + 1.
    """

    path: Path
    limits: TorqueLimits                  # the limits asked for
    planned_limits: TorqueLimits          # after tightening by the control-cycle check
    rate_hz: float
    grid_s: np.ndarray
    grid_sd: np.ndarray
    s: np.ndarray
    sd: np.ndarray
    sdd: np.ndarray
    grid_duration_s: float                # toppra's t_f before rounding to whole control periods
    viscous_iterations: int
    dense_iterations: int
    check: DenseCheck
    solve_time_s: float

    @property
    def duration_s(self) -> float:
        """Duration of the sampled traversal: a whole number of control periods."""
        return (len(self.s) - 1) / self.rate_hz

    def trajectory(self, *, repeat: bool = False, dwell_s: float = 0.0, metadata: dict | None = None) -> Trajectory:
        """The reference rows at the control rate (``reference_rows``), as a Trajectory."""
        meta = {"planner": "toppra time-optimal, exact viscous friction", "duration_s": self.duration_s,
                "limits_lower_nm": list(self.planned_limits.lower_nm),
                "limits_upper_nm": list(self.planned_limits.upper_nm),
                "qdd": "mean over the control period that starts at the row"}
        meta.update(metadata or {})
        q, qd, qdd = reference_rows(self.path, self.s, self.sd, self.sdd, self.rate_hz,
                                    wrap=repeat and dwell_s == 0.0)
        return Trajectory(self.rate_hz, q, qd, qdd, repeat=repeat, dwell_s=dwell_s, metadata=meta, s=self.s)


def reference_rows(path: Path, s, sd, sdd, rate_hz: float, *, wrap: bool = False):
    """(q, q', q'') per control cycle, each (N, 2), from a sampled timing.

    q and q' are the timing's values at the cycle; q'' is the **mean acceleration over the
    period that starts there**, (q'[k+1] - q'[k]) * rate: the zero-order-hold torque must
    produce that mean, and it keeps the rows consistent where the optimal s' changes within
    a period (near points where the path almost stops, s'' is briefly very large; a sampled
    instantaneous q'' misses such a burst and leaves the reference velocity unexplained).
    The last row's q'' is the first row's when the trajectory ``wrap``s (repeats with its last
    row standing for its first) and it ends as it starts, else its instantaneous value.
    """
    s, sd, sdd = (np.asarray(x, float) for x in (s, sd, sdd))
    fd = path.d(s)
    q, qd = path.eval(s), fd * sd[:, None]
    qdd = np.empty_like(qd)
    qdd[:-1] = np.diff(qd, axis=0) * rate_hz
    qdd[-1] = path.dd(s[-1:])[0] * sd[-1] ** 2 + fd[-1] * sdd[-1]
    if wrap and np.allclose(q[-1], q[0], atol=1e-9) and np.allclose(qd[-1], qd[0], atol=1e-9):
        qdd[-1] = qdd[0]
    return q, qd, qdd


# -- path dynamics (Eq. 8) ------------------------------------------------------------------------
@dataclass(frozen=True)
class PathDynamics:
    """Coefficients of Eq. 8 at path points s (shape (G,)), each of shape (G, 2)."""

    s: np.ndarray
    a: np.ndarray
    b: np.ndarray
    v: np.ndarray
    c: np.ndarray
    gravity: np.ndarray

    def torque(self, sd, sdd) -> np.ndarray:
        """tau at the path points for s' = sd >= 0, s'' = sdd (shapes (G,)), shape (G, 2)."""
        sd = np.asarray(sd, float)[:, None]
        return self.a * np.asarray(sdd, float)[:, None] + self.b * sd ** 2 + self.v * sd + self.c


def path_dynamics(path: Path, model, s) -> PathDynamics:
    """Eq. 8 along ``path`` for the nominal ``model`` (PumaArm API), for s' > 0."""
    s = np.asarray(s, float)
    f, fd, fdd = path.eval(s), path.d(s), path.dd(s)
    visc = np.asarray(model.viscous_coefficients(), float)
    (cp2, cn2), (cp3, cn3) = model.coulomb_torques()
    coul_pos, coul_neg = np.array([cp2, cp3]), np.array([cn2, cn3])
    coulomb = np.where(fd > 0.0, coul_pos, np.where(fd < 0.0, coul_neg, 0.0))
    n = len(s)
    a, b, g = np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2))
    for i in range(n):
        q, d = f[i], fd[i]
        m = model.mass_matrix(q)
        g[i] = model.gravity_torque(q)
        # n(q, f') at unit s' less its gravity, viscous and Coulomb parts: C(f, f') f'.
        quadratic = model.bias_torque(q, d) - g[i] - visc * d - coulomb[i]
        a[i] = m @ d
        b[i] = m @ fdd[i] + quadratic
    return PathDynamics(s, a, b, visc * fd, g + coulomb, g)


def feedforward_torque(model, q, qd, qdd) -> np.ndarray:
    """tau = M(q) q'' + n(q, q') at each row (shapes (N, 2) -> (N, 2)): what the computed-torque
    controller commands on the reference at zero tracking error (Coulomb sign from q_r')."""
    q, qd, qdd = (np.asarray(x, float) for x in (q, qd, qdd))
    return np.array([model.inverse_dynamics(a, b, c) for a, b, c in zip(q, qd, qdd)])


def dense_check(model, trajectory_or_arrays, limits: TorqueLimits) -> DenseCheck:
    """Check the feed-forward torque of every control cycle against ``limits``."""
    t = trajectory_or_arrays
    q, qd, qdd = (t.q, t.qd, t.qdd) if isinstance(t, Trajectory) else t
    tau = feedforward_torque(model, q, qd, qdd)
    lo, hi = np.asarray(limits.lower_nm), np.asarray(limits.upper_nm)
    excess = max(float((tau - hi).max()), float((lo - tau).max()))
    return DenseCheck(tuple(map(float, tau.max(axis=0))), tuple(map(float, tau.min(axis=0))),
                      excess, len(tau))


# -- toppra ---------------------------------------------------------------------------------------
def _toppra():
    import logging

    import toppra

    # toppra logs expected numerical retries as warnings; outcomes reach the caller as errors.
    logging.getLogger("toppra").setLevel(logging.ERROR)
    return toppra


def _toppra_path(path: Path, s0: float):
    toppra = _toppra()

    class _Adapter(toppra.interpolator.AbstractGeometricPath):
        """Our Path f(s) seen by toppra on [s0, 1]."""

        def __call__(self, ss, order=0):
            scalar = np.isscalar(ss)
            out = (path.eval, path.d, path.dd)[order](np.atleast_1d(ss))
            return out[0] if scalar else out

        @property
        def dof(self):
            return 2

        @property
        def path_interval(self):
            return np.array([s0, 1.0])

    return _Adapter()


def _torque_constraint(dyn: PathDynamics, limits: TorqueLimits, sd_lin: np.ndarray):
    """toppra LinearConstraint a u + b' x + c' in [tau_l, tau_h], viscous term on its tangent at sd_lin."""
    toppra = _toppra()
    from toppra.constraint import DiscretizationType, LinearConstraint
    from toppra.constraint.linear_constraint import canlinear_colloc_to_interpolate

    lin = sd_lin > 1e-9
    safe = np.where(lin, sd_lin, 1.0)[:, None]
    b = dyn.b + np.where(lin[:, None], dyn.v / (2.0 * safe), 0.0)
    c = dyn.c + np.where(lin[:, None], 0.5 * dyn.v * safe, 0.0)
    F = np.vstack([np.eye(2), -np.eye(2)])
    g = np.r_[np.asarray(limits.upper_nm), -np.asarray(limits.lower_nm)]

    class _Torque(LinearConstraint):
        def __init__(self):
            super().__init__()
            self.identical = True
            self.set_discretization_type(DiscretizationType.Interpolation)

        def get_dof(self):
            return 2

        def compute_constraint_params(self, path, gridpoints):
            if len(gridpoints) != len(dyn.s) or not np.allclose(gridpoints, dyn.s):
                raise ValueError("grid mismatch")
            return canlinear_colloc_to_interpolate(dyn.a, b, c, F, g, None, None, gridpoints, identical=True)

    del toppra
    return _Torque()


def planning_grid(path: Path, s0: float, intervals: int, refine_levels: int) -> np.ndarray:
    """Uniform grid on [s0, 1] plus points halving towards the ends and towards interior
    points where the path is at rest (f' = 0 for every joint), where the optimal s' changes
    fastest and a uniform grid's first-order error concentrates."""
    base = np.linspace(s0, 1.0, intervals + 1)
    h = (1.0 - s0) / intervals
    fine = np.linspace(s0, 1.0, 20 * intervals + 1)
    speed = np.linalg.norm(path.d(fine), axis=1)
    tiny = 1e-9 * max(float(speed.max()), 1e-300)
    rest = [float(fine[i]) for i in range(1, len(fine) - 1)
            if speed[i] <= tiny or (speed[i] <= speed[i - 1] and speed[i] < speed[i + 1]
                                    and speed[i] < 1e-3 * speed.max())]
    extra = []
    for p in [s0, 1.0] + rest:
        for k in range(1, refine_levels + 1):
            extra += [p - h * 2.0 ** -k, p + h * 2.0 ** -k]
    grid = np.unique(np.r_[base, [x for x in extra if s0 < x < 1.0]])
    return grid[np.r_[True, np.diff(grid) > 1e-12]]


def _static_check(dyn: PathDynamics, limits: TorqueLimits, path: Path) -> None:
    lo, hi = np.asarray(limits.lower_nm), np.asarray(limits.upper_nm)
    for j in range(2):
        if not lo[j] < hi[j]:
            raise PlanningError(PlanFailure.INVALID_LIMITS,
                                f"joint {j + 2}: lower limit {lo[j]:.2f} N m is not below the upper "
                                f"limit {hi[j]:.2f} N m")
    bad = (dyn.c >= hi) | (dyn.c <= lo)
    if bad.any():
        i, j = (int(x) for x in np.argwhere(bad)[0])
        q = np.degrees(path.eval(dyn.s[i])[0])
        side, lim = ("upper", hi[j]) if dyn.c[i, j] >= hi[j] else ("lower", lo[j])
        raise PlanningError(
            PlanFailure.STATIC_TORQUE,
            f"joint {j + 2} needs {dyn.c[i, j]:.2f} N m to creep along the path at s = {dyn.s[i]:.4f} "
            f"(q = ({q[0]:.2f}, {q[1]:.2f}) deg: gravity {dyn.gravity[i, j]:.2f} N m, Coulomb friction "
            f"{dyn.c[i, j] - dyn.gravity[i, j]:.2f} N m), beyond its {side} limit {lim:.2f} N m")


def _sample_timing(grid: np.ndarray, sd: np.ndarray, rate_hz: float, *, stretch: bool):
    """Constant s'' per grid interval, sampled at whole control periods.

    ``stretch``: the traversal is stretched uniformly in time (by less than one period) to
    end exactly on a period, which keeps every row consistent and a start from rest at
    rest. Without it (a start in motion, whose velocity must be kept), the exact timing is
    sampled and the last row, at most one period after the last sample, is the end state.
    """
    ds = np.diff(grid)
    u = (sd[1:] ** 2 - sd[:-1] ** 2) / (2.0 * ds)
    dt = 2.0 * ds / (sd[1:] + sd[:-1])
    t_grid = np.r_[0.0, np.cumsum(dt)]
    tf = float(t_grid[-1])
    n = max(1, math.ceil(tf * rate_hz - 1e-9))
    lam = n / (tf * rate_hz) if stretch else 1.0
    t = np.minimum(np.arange(n + 1) / rate_hz / lam, tf)      # sample times on the solved timing
    idx = np.clip(np.searchsorted(t_grid, t, side="right") - 1, 0, len(u) - 1)
    tau = t - t_grid[idx]
    s = np.clip(grid[idx] + sd[idx] * tau + 0.5 * u[idx] * tau ** 2, grid[0], grid[-1])
    v = np.maximum(sd[idx] + u[idx] * tau, 0.0)
    a = u[idx].copy()
    s[-1], v[-1], a[-1] = grid[-1], sd[-1], u[-1]
    return s, v / lam, a / lam ** 2, tf


def solve_time_optimal(path: Path, model, limits_nm, rate_hz: float, *, s_start: float = 0.0,
                       sd_start: float = 0.0, sd_end: float = 0.0, cfg: PlannerConfig = PlannerConfig()
                       ) -> TimeOptimalSolution:
    """The fastest timing of ``path`` from ``s_start`` (at path velocity ``sd_start``) to s = 1
    (at ``sd_end``) under ``limits_nm`` (a TorqueLimits, or a pair for symmetric limits),
    sampled at ``rate_hz`` and checked at every control cycle. Raises ``PlanningError``.

    For replanning from the current path state (e.g. after a saturation fault, with derated
    limits): pass the current s and s' and the reduced limits; the returned timing starts
    there. Pure computation, no shared state: call it off the control thread.
    """
    t0 = time.perf_counter()
    limits = TorqueLimits.coerce(limits_nm)
    if not 0.0 <= s_start < 1.0:
        raise PlanningError(PlanFailure.BAD_REQUEST, f"s_start = {s_start} must lie in [0, 1)")
    if sd_start < 0.0 or sd_end < 0.0 or not (math.isfinite(sd_start) and math.isfinite(sd_end)):
        raise PlanningError(PlanFailure.BAD_REQUEST, f"path velocities must be finite and >= 0 "
                                                     f"(sd_start = {sd_start}, sd_end = {sd_end})")
    grid = planning_grid(path, s_start, cfg.grid_intervals, cfg.grid_refine_levels)
    dyn = path_dynamics(path, model, grid)
    _static_check(dyn, limits, path)
    planned = limits
    dense_iterations = 0
    total_visc = 0
    while True:
        sd, iters = _solve_with_viscous(path, dyn, planned, s_start, sd_start, sd_end, cfg)
        total_visc += iters
        s, v, a, tf = _sample_timing(grid, sd, rate_hz, stretch=sd_start == 0.0)
        arrays = reference_rows(path, s, v, a, rate_hz)
        check = dense_check(model, arrays, limits)
        dense_iterations += 1
        if check.passed:
            break
        if dense_iterations >= cfg.max_dense_iterations:
            raise PlanningError(PlanFailure.DENSE_CHECK,
                                f"after {dense_iterations} solves a control cycle still exceeds a "
                                f"limit by {check.worst_excess_nm:.3g} N m (raise planner.grid_intervals)")
        tau = feedforward_torque(model, *arrays)
        over_hi = np.maximum(tau.max(axis=0) - np.asarray(limits.upper_nm), 0.0)
        over_lo = np.maximum(np.asarray(limits.lower_nm) - tau.min(axis=0), 0.0)
        # Tighten only what was exceeded, by a little more than the excess.
        planned = planned.tightened(np.where(over_lo > 0, 1.2 * over_lo + 1e-3, 0.0),
                                    np.where(over_hi > 0, 1.2 * over_hi + 1e-3, 0.0))
        _static_check(dyn, planned, path)
    return TimeOptimalSolution(path, limits, planned, float(rate_hz), grid, sd, s, v, a, tf,
                               total_visc, dense_iterations, check, time.perf_counter() - t0)


def _solve_with_viscous(path, dyn: PathDynamics, limits: TorqueLimits, s_start, sd_start, sd_end,
                        cfg: PlannerConfig):
    """The Newton iteration on the viscous term (module docstring); returns (s' at the grid, solves)."""
    toppra = _toppra()
    tpath = _toppra_path(path, s_start)
    sd_lin = np.zeros(len(dyn.s))
    for k in range(1, cfg.max_viscous_iterations + 1):
        algo = toppra.algorithm.TOPPRA([_torque_constraint(dyn, limits, sd_lin)], tpath,
                                       gridpoints=dyn.s, solver_wrapper="seidel")
        _, sd, _, K = algo.compute_parameterization(sd_start, sd_end, return_data=True)
        if sd is None or np.isnan(sd).any():
            _explain_failure(dyn, K, sd_start, path)
        change_nm = float((np.abs(dyn.v) * np.abs(sd - sd_lin)[:, None]).max())
        sd_lin = np.asarray(sd, float)
        if change_nm <= cfg.viscous_tolerance_nm and k > 1:
            return sd_lin, k
    raise PlanningError(PlanFailure.UNCONTROLLABLE,
                        f"the viscous-friction iteration did not settle in {cfg.max_viscous_iterations} "
                        f"toppra solves (last change {change_nm:.3g} N m)")


def _explain_failure(dyn: PathDynamics, K, sd_start, path: Path):
    K = np.asarray(K, float)
    if np.isnan(K).any():
        i = int(np.nonzero(np.isnan(K).any(axis=1))[0].max())
        q = np.degrees(path.eval(dyn.s[i])[0])
        raise PlanningError(PlanFailure.UNCONTROLLABLE,
                            f"no path velocity at s = {dyn.s[i]:.4f} (q = ({q[0]:.2f}, {q[1]:.2f}) deg) "
                            f"lets the arm reach the end of the path within the limits")
    lo, hi = math.sqrt(max(K[0, 0], 0.0)), math.sqrt(max(K[0, 1], 0.0))
    raise PlanningError(PlanFailure.START_VELOCITY,
                        f"path velocity {sd_start:.4g} 1/s at s = {dyn.s[0]:.4f} cannot be brought to the end "
                        f"within the limits (controllable: {lo:.4g} .. {hi:.4g} 1/s)")


def plan_time_optimal(path: Path, model, limits_nm, rate_hz: float, *, s_start: float = 0.0,
                      sd_start: float = 0.0, sd_end: float = 0.0, repeat: bool = False,
                      dwell_s: float = 0.0, cfg: PlannerConfig = PlannerConfig(),
                      metadata: dict | None = None) -> Trajectory:
    """``solve_time_optimal`` as a Trajectory sampled at ``rate_hz`` (see there)."""
    sol = solve_time_optimal(path, model, limits_nm, rate_hz, s_start=s_start, sd_start=sd_start,
                             sd_end=sd_end, cfg=cfg)
    return sol.trajectory(repeat=repeat, dwell_s=dwell_s, metadata=metadata)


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
    from rtcore import metrics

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
    ``rtcore.app.plan_scenario``, supplies model and runs). A cached plan without a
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


__all__ = [
    "DenseCheck", "DisturbanceIdentification", "PathDynamics", "PlanFailure",
    "PlanResult", "PlannerConfig", "PlanningError", "TimeOptimalSolution", "TorqueLimits",
    "compensation_margins", "compensation_torque", "dense_check", "feedforward_torque",
    "identify_disturbance", "path_dynamics", "plan_for_scenario", "plan_time_optimal",
    "plan_tolerance_scheme", "planning_grid", "predict_tracking_error", "solve_time_optimal",
    "tolerance_gains",
]
