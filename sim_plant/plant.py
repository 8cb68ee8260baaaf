"""The simulated PUMA joints 2-3: true state, drive limits, faults and encoders.

Integration: classical 4th-order Runge-Kutta with the drive torque held constant
over each control period (zero-order hold, as a drive applies a target torque
until the next one), ``substeps`` RK4 steps per period (default 1: h = 1 ms at
1 kHz; the closed loop's fastest mode is ~30 rad/s, so h * omega = 0.03 and the
global error over 0.5 s of smooth motion is below 1e-10 rad, tested against 256
substeps). The Coulomb term switches sign with the velocity: a period in which a
joint velocity changes sign is integrated again in ``switch_substeps`` (8) steps, so
the switch is resolved to 1/8 of a period; RK4 is first order across the switch
itself, which is the honest cost of a discontinuous friction model (a test shows
it still converges with the step).

Faults: at time t the plant integrates one arm, the healthy parameters plus every active
fault's change weighted by its own gamma_i(t) (``faults``' docstring: Eqs. 3-4 with beta
evaluated at the current parameters); the drive limits are derated by every derating fault
of the joint in turn.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from rtcore.sim_plant.faults import FaultKind, FaultSpec
from rtcore.sim_plant.model import PumaArm, RobotParams, blend, hot_path
from rtcore.sim_plant.sensors import Encoder, SensorSpec

from rtcore.schema import spec


@dataclass(frozen=True)
class PlantSpec:
    """How the real robot differs from the controller's nominal model, and its drives."""

    mass_scale: tuple[float, float] = spec((1.0, 1.0), min=0.0, doc="links 2, 3")
    viscous_scale: tuple[float, float] = spec((1.0, 1.0), min=0.0, doc="joints 2, 3")
    coulomb_scale: tuple[float, float] = spec((1.0, 1.0), min=0.0, doc="joints 2, 3")
    payload_kg: float | None = spec(None, min=0.0)
    torque_limit_nm: tuple[float, float] = spec((90.0, 90.0), gt=0.0, doc="drive limits, Eq. 7")
    substeps: int = spec(1, min=1, max=1000, doc="RK4 steps per control period")
    switch_substeps: int = spec(8, min=1, max=1000, doc="RK4 steps for a period in which a velocity changes sign")
    max_step_s: float = spec(1e-3, min=1e-6, doc="largest RK4 step, whatever the control rate (a 25 Hz loop: 40 steps)")


# Built every cycle: slotted, not frozen (a frozen dataclass costs ~2 us more to build,
# one object.__setattr__ per field). Never mutated after construction.
@dataclass(slots=True)
class PlantSample:
    """What the drives observe at one sampling instant."""

    t_s: float
    counts: tuple[int, int]
    q_rad: tuple[float, float]          # true joint angles
    qd_rad_s: tuple[float, float]       # true joint velocities
    q_meas_rad: tuple[float, float]     # encoder angles (counts * rad_per_count)
    torque_actual_nm: tuple[float, float]
    torque_limit_nm: tuple[float, float]


class Plant:
    """True dynamics of the arm, stepped one control period at a time."""

    def __init__(self, nominal: RobotParams, plant: PlantSpec, sensors: SensorSpec,
                 faults: tuple[FaultSpec, ...], period_s: float, q0_rad, *,
                 counts_per_motor_rev: int, seed: int = 0):
        self.spec = plant
        self.sensors = sensors
        self.period_s = period_s
        self._steps = max(plant.substeps, math.ceil(period_s / plant.max_step_s - 1e-9))
        healthy = nominal.scaled(mass_scale=plant.mass_scale, viscous_scale=plant.viscous_scale,
                                 coulomb_scale=plant.coulomb_scale, payload_kg=plant.payload_kg)
        self._arm = PumaArm(healthy)
        self.faults = tuple(faults)
        self._param_faults = tuple(f for f in self.faults if f.changes_dynamics)
        self._fault_constants = tuple(PumaArm(_apply_fault(healthy, f)).constants for f in self._param_faults)
        self._fault_arms = tuple(hot_path(k)[0] for k in self._fault_constants)
        self._derating = [f for f in self.faults if not f.changes_dynamics]
        self._accel = self._make_accel()
        rng = np.random.default_rng(seed)
        cpr = [counts_per_motor_rev * abs(lk.gear_ratio) for lk in nominal.links]
        self.encoders = tuple(Encoder(c, float(rng.uniform(-0.5, 0.5)), sensors.noise_counts_rms, rng)
                              for c in cpr)
        self._rng = rng
        self.t_s = 0.0
        self.q = [float(q0_rad[0]), float(q0_rad[1])]
        self.qd = [0.0, 0.0]
        self.torque_applied = (0.0, 0.0)

    @property
    def arm(self) -> PumaArm:
        """The healthy robot's dynamics. Read-only: the RK4 binds its forward dynamics at
        construction (build another Plant for other parameters)."""
        return self._arm

    # -- dynamics -------------------------------------------------------------------------
    def torque_limit_at(self, t_s: float) -> tuple[float, float]:
        if not self._derating:
            return self.spec.torque_limit_nm
        lim = list(self.spec.torque_limit_nm)
        for f in self._derating:
            j = f.joint - 2
            lim[j] *= 1.0 - f.gamma(t_s) * (1.0 - f.scale)
        return lim[0], lim[1]

    def _make_accel(self):
        """q'' of the real robot at (q, q', tau, t): the healthy arm's closure itself when no
        fault changes the dynamics, else that of the one arm whose parameters are the healthy
        ones plus every active fault's change weighted by its gamma_i(t) (Eqs. 3-4, see
        ``faults``). While the gammas sit at 0 or 1 (abrupt faults, and incipient ones before
        and long after their time) that arm's closure is built once per weight vector and
        kept; while an incipient fault's gamma is strictly between 0 and 1, M and n of the
        blended arm are formed at each stage from those of the healthy and the single-fault
        arms (both linear in the constants, ``model.ArmConstants``) and solved."""
        healthy = self._arm.accel_f
        if not self._param_faults:
            return healthy
        gammas = tuple(f.gamma for f in self._param_faults)
        arms = (self._arm.dynamics_f,) + self._fault_arms
        closures = {}

        def one_arm(w):
            f = closures[w] = hot_path(blend(self._arm.constants, self._fault_constants, w))[1]
            return f

        # Before the first fault the healthy arm, once every gamma is 1 the arm with all the
        # changes: two comparisons instead of the gammas on most stages of a run.
        first_s = min(f.time_s for f in self._param_faults)
        settled_s = max(f.settled_s for f in self._param_faults)
        settled = one_arm((1.0,) * len(gammas))

        def accel(q2, q3, qd2, qd3, tau2, tau3, t):
            if t < first_s:
                return healthy(q2, q3, qd2, qd3, tau2, tau3)
            if t >= settled_s:
                return settled(q2, q3, qd2, qd3, tau2, tau3)
            w = tuple([gamma(t) for gamma in gammas])
            f = closures.get(w)
            if f is None:
                if w.count(0.0) + w.count(1.0) < len(w):
                    return _blended_accel(arms, (1.0 - sum(w),) + w, q2, q3, qd2, qd3, tau2, tau3)
                f = one_arm(w)
            return f(q2, q3, qd2, qd3, tau2, tau3)

        return accel

    def forward_dynamics_f(self, q2, q3, qd2, qd3, tau2, tau3, t_s) -> tuple[float, float]:
        """q'' of the real robot at time ``t_s``, every fault active then included, rad/s^2
        (the function the RK4 integrates; the drive limits are ``step``'s)."""
        return self._accel(q2, q3, qd2, qd3, tau2, tau3, t_s)

    def step(self, tau_cmd_nm) -> None:
        """Apply a drive torque command for one control period (saturated to the drive limits)."""
        lim2, lim3 = self.torque_limit_at(self.t_s)
        tau2 = min(max(float(tau_cmd_nm[0]), -lim2), lim2)
        tau3 = min(max(float(tau_cmd_nm[1]), -lim3), lim3)
        self.torque_applied = (tau2, tau3)
        q2, q3 = self.q
        v2, v3 = self.qd
        t = self.t_s
        n = self._steps
        x = self._rk4(t, q2, q3, v2, v3, tau2, tau3, self.period_s / n, n)
        # A velocity that changes sign inside the period switches the Coulomb term there:
        # redo the period in finer steps so the switch is resolved (RK4 is first order across it).
        if (x[2] > 0.0) != (v2 > 0.0) or (x[3] > 0.0) != (v3 > 0.0):
            m = self._steps * self.spec.switch_substeps
            x = self._rk4(t, q2, q3, v2, v3, tau2, tau3, self.period_s / m, m)
        q2, q3, v2, v3 = x
        t += self.period_s
        if not (math.isfinite(q2) and math.isfinite(q3) and math.isfinite(v2) and math.isfinite(v3)):
            raise FloatingPointError(f"plant state diverged at t = {t:.4f} s")
        self.q = [q2, q3]
        self.qd = [v2, v3]
        self.t_s = t

    # -- sensing --------------------------------------------------------------------------
    def rng_state(self) -> dict:
        """The sensor noise generator's state (``set_rng_state`` puts it back)."""
        return self._rng.bit_generator.state

    def set_rng_state(self, state: dict) -> None:
        self._rng.bit_generator.state = state

    def _rk4(self, t, q2, q3, v2, v3, tau2, tau3, h, n):
        """n classical RK4 steps of size h under constant torque; returns (q2, q3, v2, v3)."""
        acc = self._accel
        hh = 0.5 * h
        h6 = h / 6.0
        for _ in range(n):
            th = t + hh
            k12, k13 = acc(q2, q3, v2, v3, tau2, tau3, t)
            p2, p3 = v2 + hh * k12, v3 + hh * k13
            k22, k23 = acc(q2 + hh * v2, q3 + hh * v3, p2, p3, tau2, tau3, th)
            w2, w3 = v2 + hh * k22, v3 + hh * k23
            k32, k33 = acc(q2 + hh * p2, q3 + hh * p3, w2, w3, tau2, tau3, th)
            u2, u3 = v2 + h * k32, v3 + h * k33
            t += h
            k42, k43 = acc(q2 + h * w2, q3 + h * w3, u2, u3, tau2, tau3, t)
            q2 += h6 * (v2 + 2.0 * p2 + 2.0 * w2 + u2)
            q3 += h6 * (v3 + 2.0 * p3 + 2.0 * w3 + u3)
            v2 += h6 * (k12 + 2.0 * k22 + 2.0 * k32 + k42)
            v3 += h6 * (k13 + 2.0 * k23 + 2.0 * k33 + k43)
        return q2, q3, v2, v3

    def sample(self) -> PlantSample:
        e2, e3 = self.encoders
        c2, c3 = e2.counts(self.q[0]), e3.counts(self.q[1])
        tau = self.torque_applied
        if self.sensors.torque_noise_nm_rms > 0.0:
            n = self.sensors.torque_noise_nm_rms * self._rng.standard_normal(2)
            tau = (tau[0] + float(n[0]), tau[1] + float(n[1]))
        if self.sensors.ideal:
            q_meas = (self.q[0], self.q[1])
        else:
            q_meas = (e2.angle(c2), e3.angle(c3))
        return PlantSample(self.t_s, (c2, c3), (self.q[0], self.q[1]), (self.qd[0], self.qd[1]),
                           q_meas, tau, self.torque_limit_at(self.t_s))


def _blended_accel(arms, weights, q2, q3, qd2, qd3, tau2, tau3):
    """M^-1 (tau - n) with M = sum_i w_i M_i and n = sum_i w_i n_i over the arms'
    ``dynamics_f`` (Coulomb signs from q'): the arm at the weighted constants, since M and n
    are linear in them."""
    m11 = m12 = m22 = n2 = n3 = 0.0
    for w, dyn in zip(weights, arms):
        a11, a12, a22, b2, b3 = dyn(q2, q3, qd2, qd3, qd2, qd3)
        m11 += w * a11
        m12 += w * a12
        m22 += w * a22
        n2 += w * b2
        n3 += w * b3
    r2, r3 = tau2 - n2, tau3 - n3
    det = m11 * m22 - m12 * m12
    return (m22 * r2 - m12 * r3) / det, (m11 * r3 - m12 * r2) / det


def _apply_fault(params: RobotParams, f: FaultSpec) -> RobotParams:
    one = [1.0, 1.0]
    if f.kind is FaultKind.LINK_MASS:
        ms = list(one)
        ms[f.link - 2] = f.scale
        return params.scaled(mass_scale=tuple(ms))
    if f.kind is FaultKind.VISCOUS_FRICTION:
        vs = list(one)
        vs[f.joint - 2] = f.scale
        return params.scaled(viscous_scale=tuple(vs))
    if f.kind is FaultKind.COULOMB_FRICTION:
        cs = list(one)
        cs[f.joint - 2] = f.scale
        return params.scaled(coulomb_scale=tuple(cs))
    if f.kind is FaultKind.PAYLOAD:
        return params.scaled(payload_kg=f.scale)
    raise ValueError(f"{f.kind} is not a parameter fault")
