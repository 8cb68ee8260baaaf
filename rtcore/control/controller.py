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

import math
from dataclasses import dataclass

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
    """Eq. 5 on the nominal model, with the Eq. 27 correction term ``eta`` (rad/s^2)."""

    def __init__(self, model: DynamicsModel, kp, kv, torque_limit_nm):
        self.model = model
        self.set_gains(kp, kv)
        self.torque_limit_nm = (float(torque_limit_nm[0]), float(torque_limit_nm[1]))
        self.clamp_counts = [0, 0]
        # M(q) and n(q, q') of the last update: the fault estimator reuses them (Eq. 24)
        # rather than evaluating the model twice per cycle.
        self.last_mass = (1.0, 0.0, 1.0)
        self.last_bias = (0.0, 0.0)

    def model_accel(self, tau2: float, tau3: float) -> tuple[float, float]:
        """M^-1(q)(tau - n(q, q')) at the state of the last update, rad/s^2."""
        m11, m12, m22 = self.last_mass
        r2, r3 = tau2 - self.last_bias[0], tau3 - self.last_bias[1]
        det = m11 * m22 - m12 * m12
        return (m22 * r2 - m12 * r3) / det, (m11 * r3 - m12 * r2) / det

    def set_gains(self, kp, kv) -> None:
        self.kp = (float(kp[0]), float(kp[1]))
        self.kv = (float(kv[0]), float(kv[1]))

    def update(self, q, qd, ref, eta=(0.0, 0.0)) -> TorqueCommand:
        """One control step, SI units. ``q``, ``qd``, ``eta``: (joint 2, joint 3); ``ref``: the
        trajectory's row at this sample, (q2_r, q3_r, qd2_r, qd3_r, qdd2_r, qdd3_r)
        (rtcore.planning.trajectory.Trajectory.row), taken whole: one unpacking, no pair tuples."""
        q2, q3 = q
        w2, w3 = qd
        r2, r3, rv2, rv3, ra2, ra3 = ref
        m11, m12, m22, n2, n3 = self.model.dynamics_f(q2, q3, w2, w3, rv2, rv3)
        self.last_mass = (m11, m12, m22)
        self.last_bias = (n2, n3)
        (kp2, kp3), (kv2, kv3) = self.kp, self.kv
        v2 = kv2 * (rv2 - w2) + kp2 * (r2 - q2)
        v3 = kv3 * (rv3 - w3) + kp3 * (r3 - q3)
        e2, e3 = eta
        a2 = ra2 + v2 - e2
        a3 = ra3 + v3 - e3
        tau2 = m11 * a2 + m12 * a3 + n2
        tau3 = m12 * a2 + m22 * a3 + n3
        tau_cm = (m11 * v2 + m12 * v3, m12 * v2 + m22 * v3)
        finite = math.isfinite(tau2) and math.isfinite(tau3)
        if not finite:
            # A NaN never reaches a drive: the loop sees finite=False and goes to a safe stop.
            return TorqueCommand((tau2, tau3), (0.0, 0.0), tau_cm, (False, False), False)
        lim2, lim3 = self.torque_limit_nm
        out2 = min(max(tau2, -lim2), lim2)
        out3 = min(max(tau3, -lim3), lim3)
        c2, c3 = out2 != tau2, out3 != tau3
        if c2:
            self.clamp_counts[0] += 1
        if c3:
            self.clamp_counts[1] += 1
        return TorqueCommand((tau2, tau3), (out2, out3), tau_cm, (c2, c3), True)
