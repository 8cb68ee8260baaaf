"""Computed-torque control (Eqs. 5, 13, 14) and its reconfiguration (Eq. 27).

    e   = q_r - q                                     (Eq. 15)
    tau = M(q) (q_r'' + kv e' + kp e) + n(q, q')      (Eq. 5 = Eq. 13 with tau_cm of Eq. 14)
    tau_r = tau - M(q) eta(q, q'; theta)              (Eq. 27, once a fault is declared)

followed by a clamp to the drive limits (Eq. 7), counted per joint.

The Coulomb part of n takes its sign from the reference velocity q_r', not the
measured one: near zero speed the sign of a measured velocity flips with noise,
and compensating friction in the measured direction is positive feedback (the arm
is pushed on the way it happens to creep). Every other term of n uses q'.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from rtcore.compiled import controller as kernels
from rtcore.compiled import entry
from rtcore.control.dynamics import DynamicsModel


# Built every cycle: slotted, not frozen (a frozen dataclass costs ~2 us more to build,
# one object.__setattr__ per field). Never mutated after construction.
@dataclass(slots=True)
class TorqueCommand:
    """One cycle's control output. ``tau_cmd_nm`` before the clamp, ``tau_nm`` as sent."""

    tau_cmd_nm: tuple[float, float]
    tau_nm: tuple[float, float]
    tau_cm_nm: tuple[float, float]      # compensation torque, Eq. 14
    clamped: tuple[bool, bool]
    finite: bool


class ComputedTorqueController:
    """Eq. 5 on the nominal model, with the Eq. 27 correction term ``eta`` (rad/s^2): the
    kernel ``rtcore.compiled.controller.update`` on this object's arrays."""

    def __init__(self, model: DynamicsModel, kp, kv, torque_limit_nm):
        self.model = model
        self._k = np.array(model.constants, dtype=float)
        self._gains = np.zeros(6)
        self.set_gains(kp, kv)
        self.torque_limit_nm = (float(torque_limit_nm[0]), float(torque_limit_nm[1]))
        self._gains[4:] = self.torque_limit_nm
        self._clamps = np.zeros(2, dtype=np.int64)
        # M(q) and n(q, q') of the last update (M11, M12, M22, n2, n3): the fault estimator
        # reuses them (Eq. 24) rather than evaluating the model twice per cycle.
        self.model_out = np.array([1.0, 0.0, 1.0, 0.0, 0.0])
        self._update = functools.partial(entry(kernels.update), self._k, self._gains, self.model_out, self._clamps)
        self.model_accel = functools.partial(entry(kernels.model_accel), self.model_out)
        """``model_accel(tau2, tau3)``: M^-1(q)(tau - n(q, q')) at the state of the last update, rad/s^2."""

    @property
    def last_mass(self) -> tuple[float, float, float]:
        return tuple(self.model_out[:3].tolist())

    @property
    def last_bias(self) -> tuple[float, float]:
        return tuple(self.model_out[3:].tolist())

    @property
    def clamp_counts(self) -> list[int]:
        """Commands clamped so far, per joint."""
        return self._clamps.tolist()

    def set_gains(self, kp, kv) -> None:
        self.kp = (float(kp[0]), float(kp[1]))
        self.kv = (float(kv[0]), float(kv[1]))
        self._gains[:4] = (*self.kp, *self.kv)

    def update(self, q, qd, ref, eta=(0.0, 0.0)) -> TorqueCommand:
        """One control step, SI units. ``q``, ``qd``, ``eta``: (joint 2, joint 3); ``ref``: the
        trajectory's row at this sample, (q2_r, q3_r, qd2_r, qd3_r, qdd2_r, qdd3_r)
        (rtcore.planning.trajectory.Trajectory.row). A NaN never reaches a drive: a non-finite
        command sends zero torque with finite=False, and the loop goes to a safe stop."""
        c2, c3, t2, t3, m2, m3, mask, finite = self._update(q[0], q[1], qd[0], qd[1], ref, eta[0], eta[1])
        m = int(mask)
        return TorqueCommand((c2, c3), (t2, t3), (m2, m3), (bool(m & 1), bool(m & 2)), finite == 1.0)
