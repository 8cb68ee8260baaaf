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

Pure computation: the model is passed in, so it imports neither the plant nor a backend.
"""

from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass

import numpy as np

from rtcore.config import PlannerConfig
from rtcore.planning.trajectory import Path, Trajectory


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
    extra: np.ndarray | None = None       # the torque beyond the model in c (path_dynamics's extra_torque)

    def torque(self, sd, sdd) -> np.ndarray:
        """tau at the path points for s' = sd >= 0, s'' = sdd (shapes (G,)), shape (G, 2)."""
        sd = np.asarray(sd, float)[:, None]
        return self.a * np.asarray(sdd, float)[:, None] + self.b * sd ** 2 + self.v * sd + self.c


def path_dynamics(path: Path, model, s, extra_torque=None) -> PathDynamics:
    """Eq. 8 along ``path`` for the nominal ``model`` (PumaArm API), for s' > 0.

    ``extra_torque(s) -> (G, 2)``: a torque the robot needs beyond the model at path point s,
    whatever the timing (what the fault estimator has learned; ``solve_time_optimal``): it
    joins c, as gravity does."""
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
    if extra_torque is None:
        return PathDynamics(s, a, b, visc * fd, g + coulomb, g)
    extra = np.asarray(extra_torque(s), float)
    return PathDynamics(s, a, b, visc * fd, g + coulomb + extra, g, extra)


def feedforward_torque(model, q, qd, qdd) -> np.ndarray:
    """tau = M(q) q'' + n(q, q') at each row (shapes (N, 2) -> (N, 2)): what the computed-torque
    controller commands on the reference at zero tracking error (Coulomb sign from q_r')."""
    q, qd, qdd = (np.asarray(x, float) for x in (q, qd, qdd))
    return np.array([model.inverse_dynamics(a, b, c) for a, b, c in zip(q, qd, qdd)])


def dense_check(model, trajectory_or_arrays, limits: TorqueLimits, extra_nm=None) -> DenseCheck:
    """Check the feed-forward torque of every control cycle against ``limits`` (``extra_nm``,
    shape (N, 2): a torque needed beyond the model at each cycle, ``path_dynamics``)."""
    t = trajectory_or_arrays
    q, qd, qdd = (t.q, t.qd, t.qdd) if isinstance(t, Trajectory) else t
    tau = feedforward_torque(model, q, qd, qdd)
    if extra_nm is not None:
        tau = tau + extra_nm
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
        extra = 0.0 if dyn.extra is None else float(dyn.extra[i, j])
        learned = "" if dyn.extra is None else f", beyond the model {extra:.2f} N m"
        raise PlanningError(
            PlanFailure.STATIC_TORQUE,
            f"joint {j + 2} needs {dyn.c[i, j]:.2f} N m to creep along the path at s = {dyn.s[i]:.4f} "
            f"(q = ({q[0]:.2f}, {q[1]:.2f}) deg: gravity {dyn.gravity[i, j]:.2f} N m, Coulomb friction "
            f"{dyn.c[i, j] - dyn.gravity[i, j] - extra:.2f} N m{learned}), beyond its {side} limit {lim:.2f} N m")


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
                       sd_start: float = 0.0, sd_end: float = 0.0, cfg: PlannerConfig = PlannerConfig(),
                       extra_torque=None) -> TimeOptimalSolution:
    """The fastest timing of ``path`` from ``s_start`` (at path velocity ``sd_start``) to s = 1
    (at ``sd_end``) under ``limits_nm`` (a TorqueLimits, or a pair for symmetric limits),
    sampled at ``rate_hz`` and checked at every control cycle. Raises ``PlanningError``.

    For replanning from the current path state (e.g. after a saturation fault, with derated
    limits): pass the current s and s' and the reduced limits; the returned timing starts
    there. ``extra_torque(s) -> (G, 2)``: torque needed beyond the model along the path
    (``path_dynamics``), planned for like gravity. Pure computation, no shared state: call it
    off the control thread.
    """
    t0 = time.perf_counter()
    limits = TorqueLimits.coerce(limits_nm)
    if not 0.0 <= s_start < 1.0:
        raise PlanningError(PlanFailure.BAD_REQUEST, f"s_start = {s_start} must lie in [0, 1)")
    if sd_start < 0.0 or sd_end < 0.0 or not (math.isfinite(sd_start) and math.isfinite(sd_end)):
        raise PlanningError(PlanFailure.BAD_REQUEST, f"path velocities must be finite and >= 0 "
                                                     f"(sd_start = {sd_start}, sd_end = {sd_end})")
    grid = planning_grid(path, s_start, cfg.grid_intervals, cfg.grid_refine_levels)
    dyn = path_dynamics(path, model, grid, extra_torque)
    _static_check(dyn, limits, path)
    planned = limits
    dense_iterations = 0
    total_visc = 0
    while True:
        sd, iters = _solve_with_viscous(path, dyn, planned, s_start, sd_start, sd_end, cfg)
        total_visc += iters
        s, v, a, tf = _sample_timing(grid, sd, rate_hz, stretch=sd_start == 0.0)
        arrays = reference_rows(path, s, v, a, rate_hz)
        extra = None if extra_torque is None else np.asarray(extra_torque(s), float)
        check = dense_check(model, arrays, limits, extra)
        dense_iterations += 1
        if check.passed:
            break
        if dense_iterations >= cfg.max_dense_iterations:
            raise PlanningError(PlanFailure.DENSE_CHECK,
                                f"after {dense_iterations} solves a control cycle still exceeds a "
                                f"limit by {check.worst_excess_nm:.3g} N m (raise planner.grid_intervals)")
        tau = feedforward_torque(model, *arrays) + (0.0 if extra is None else extra)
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
                      metadata: dict | None = None, extra_torque=None) -> Trajectory:
    """``solve_time_optimal`` as a Trajectory sampled at ``rate_hz`` (see there)."""
    sol = solve_time_optimal(path, model, limits_nm, rate_hz, s_start=s_start, sd_start=sd_start,
                             sd_end=sd_end, cfg=cfg, extra_torque=extra_torque)
    return sol.trajectory(repeat=repeat, dwell_s=dwell_s, metadata=metadata)



