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

import functools
import math
from dataclasses import dataclass

import numpy as np
from rtcore.sim_plant.faults import FaultKind, FaultSpec, Profile
from rtcore.sim_plant.model import PumaArm, RobotParams, constants_array
from rtcore.sim_plant.sensors import Encoder, SensorSpec

from rtcore.compiled import dynamics as kernels
from rtcore.compiled import entry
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
        self._derating = [f for f in self.faults if not f.changes_dynamics]
        self._kernel_args = _kernel_arms(healthy, self._param_faults)
        self._period = functools.partial(entry(kernels.period), *self._kernel_args)
        rng = np.random.default_rng(seed)
        cpr = [counts_per_motor_rev * abs(lk.gear_ratio) for lk in nominal.links]
        self.encoders = tuple(Encoder(c, float(rng.uniform(-0.5, 0.5)), sensors.noise_counts_rms, rng)
                              for c in cpr)
        self._rng = rng
        self.t_s = 0.0
        self.q = [float(q0_rad[0]), float(q0_rad[1])]
        self.qd = [0.0, 0.0]
        self.torque_applied = (0.0, 0.0)
        self._x = np.zeros(5)          # (t, q2, q3, v2, v3): the period kernel's state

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

    def forward_dynamics_f(self, q2, q3, qd2, qd3, tau2, tau3, t_s) -> tuple[float, float]:
        """q'' of the real robot at time ``t_s``, every fault active then included, rad/s^2
        (what the RK4 integrates; the drive limits are ``step``'s)."""
        return entry(kernels.accel_at)(*self._kernel_args, t_s, q2, q3, qd2, qd3, tau2, tau3)

    def step(self, tau_cmd_nm) -> None:
        """Apply a drive torque command for one control period (saturated to the drive limits)."""
        lim2, lim3 = self.torque_limit_at(self.t_s)
        tau2 = min(max(float(tau_cmd_nm[0]), -lim2), lim2)
        tau3 = min(max(float(tau_cmd_nm[1]), -lim3), lim3)
        self.torque_applied = (tau2, tau3)
        x = self._x
        x[0], x[1], x[2], x[3], x[4] = self.t_s, self.q[0], self.q[1], self.qd[0], self.qd[1]
        if not self._period(x, tau2, tau3, self.period_s, self._steps, self.spec.switch_substeps):
            raise FloatingPointError(f"plant state diverged at t = {self.t_s + self.period_s:.4f} s")
        t, q2, q3, v2, v3 = x.tolist()
        self.q = [q2, q3]
        self.qd = [v2, v3]
        self.t_s = t

    # -- sensing --------------------------------------------------------------------------
    def rng_state(self) -> dict:
        """The sensor noise generator's state (``set_rng_state`` puts it back)."""
        return self._rng.bit_generator.state

    def set_rng_state(self, state: dict) -> None:
        self._rng.bit_generator.state = state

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


def _kernel_arms(healthy: RobotParams, param_faults) -> tuple:
    """The leading arguments of ``rtcore.compiled.dynamics.period`` for this arm and its
    parameter faults: the constants (1 + m, 15) of the healthy arm and of each fault's change
    alone, the faults' times and time constants (0: abrupt), the time of the first and the
    time from which every gamma is 1 (inf, inf without faults), and the work rows (2, 15), the
    second the all-faults arm's constants."""
    arms = np.array([constants_array(PumaArm(healthy).constants)]
                    + [constants_array(PumaArm(_apply_fault(healthy, f)).constants) for f in param_faults])
    times = np.array([f.time_s for f in param_faults], dtype=float)
    taus = np.array([f.tau_s if f.profile is Profile.INCIPIENT else 0.0 for f in param_faults], dtype=float)
    first_s = min((f.time_s for f in param_faults), default=math.inf)
    settled_s = max((f.settled_s for f in param_faults), default=math.inf)
    work = np.zeros((2, 15))
    kernels.blended(arms, times, taus, math.inf, work[1])
    return arms, times, taus, first_s, settled_s, work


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
