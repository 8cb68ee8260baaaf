"""Rigid-body dynamics of PUMA 560 joints 2 and 3 (Eq. 1 / Eq. 6 of the paper).

    tau = M(q) q'' + n(q, q')        n = Coriolis + centripetal + friction + gravity

Standard DH (Corke's ``Puma560``) with joint 1 held at zero. With alpha_2 = 0 the
axes of joints 2 and 3 are parallel (both along z_1), so the two links move in the
plane normal to that axis and the dynamics take the closed form of a planar
two-link arm whose centres of mass are offset inside each link:

    c2 = (a2 + r2x, r2y)                              link-2 COM, in the plane, link-2 frame
    c3 = (a3 + r3x, cos(a3) r3y - sin(a3) r3z)        link-3 COM, link-3 in-plane frame
    I_k = n_k^T I_k n_k,  n_k = the joint axis in link k's frame: [0, sin alpha_k, cos alpha_k]

    h(q3)   = a2 (c3x cos q3 - c3y sin q3)            (coupling, L . R(q3) c3)
    M11 = I2 + m2|c2|^2 + I3 + m3 (a2^2 + |c3|^2 + 2h) + Jm2 G2^2
    M12 = I3 + m3 (|c3|^2 + h)
    M22 = I3 + m3 |c3|^2 + Jm3 G3^2
    C   = (h' (2 q2' q3' + q3'^2), -h' q2'^2),  h' = dh/dq3
    g   = g0 (m2 [R(q2) c2]_x + m3 [R(q2) L + R(q2+q3) c3]_x,  m3 [R(q2+q3) c3]_x)
    f_i = B_i G_i^2 q_i' + |G_i| Tc_i(sign q_i')  (asymmetric Coulomb, none at q' = 0)

The hot path is the compiled kernels of ``rtcore.compiled.dynamics`` on the arm's folded
constants (``ArmConstants``; two joints: a 2x2 solve by hand). The test suite holds this
form against the Robotics Toolbox oracle and a recursive Newton-Euler written independently.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from rtcore.schema import CONFIG_DIR, ConfigError, load_yaml, parse, spec

DEFAULT_ROBOT_YAML = CONFIG_DIR / "puma560.yaml"


@dataclass(frozen=True)
class LinkParams:
    """One DH link with its inertial, drive and friction parameters (SI, motor side for Jm, B, Tc)."""

    name: str
    a_m: float
    d_m: float
    alpha_rad: float
    mass_kg: float = spec(min=0.0)
    com_m: tuple[float, float, float] = spec()
    inertia_kgm2: tuple[float, float, float, float, float, float] = spec()
    motor_inertia_kgm2: float = spec(min=0.0)
    gear_ratio: float = spec()
    viscous_nms_rad: float = spec(min=0.0)
    coulomb_nm: tuple[float, float] = spec()

    def _validate(self, file, key):
        if self.gear_ratio == 0.0:
            raise ConfigError(file, f"{key}.gear_ratio", "must not be zero")
        if self.coulomb_nm[0] < 0.0 or self.coulomb_nm[1] > 0.0:
            raise ConfigError(file, f"{key}.coulomb_nm", "expected [>= 0 for qd > 0, <= 0 for qd < 0]")
        ixx, iyy, izz = self.inertia_kgm2[:3]
        if min(ixx, iyy, izz) < 0.0:
            raise ConfigError(file, f"{key}.inertia_kgm2", "principal moments must be >= 0")


@dataclass(frozen=True)
class BaseLink:
    alpha_rad: float
    a_m: float = 0.0
    d_m: float = 0.0


@dataclass(frozen=True)
class Payload:
    mass_kg: float = spec(0.0, min=0.0)
    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class RobotParams:
    gravity_m_s2: float = spec(min=0.0)
    base_link: BaseLink = spec()
    links: tuple[LinkParams, LinkParams] = spec()
    payload: Payload = Payload()

    def _validate(self, file, key):
        if abs(math.sin(self.links[0].alpha_rad)) > 1e-12:
            raise ConfigError(
                file, f"{key}.links[0].alpha_rad",
                "joints 2 and 3 must have parallel axes (alpha of link 2 = 0) for this model",
            )

    def scaled(self, *, mass_scale=(1.0, 1.0), viscous_scale=(1.0, 1.0),
               coulomb_scale=(1.0, 1.0), payload_kg: float | None = None) -> RobotParams:
        """A perturbed copy: per-link mass scale (mass and inertia tensor together, as a
        density change), per-joint friction scales, and optionally another payload mass."""
        links = tuple(
            dataclasses.replace(
                lk,
                mass_kg=lk.mass_kg * ms,
                inertia_kgm2=tuple(v * ms for v in lk.inertia_kgm2),
                viscous_nms_rad=lk.viscous_nms_rad * vs,
                coulomb_nm=tuple(c * cs for c in lk.coulomb_nm),
            )
            for lk, ms, vs, cs in zip(self.links, mass_scale, viscous_scale, coulomb_scale)
        )
        payload = self.payload if payload_kg is None else dataclasses.replace(self.payload, mass_kg=payload_kg)
        return dataclasses.replace(self, links=links, payload=payload)


def _axis_inertia(inertia6, alpha: float) -> float:
    """n^T I n for the joint axis n = [0, sin alpha, cos alpha] in the link frame."""
    _ixx, iyy, izz, _ixy, iyz, _ixz = inertia6
    s, c = math.sin(alpha), math.cos(alpha)
    return iyy * s * s + izz * c * c + 2.0 * iyz * s * c


class ArmConstants(NamedTuple):
    """The parameters folded into the constants of Eq. 1's closed form (``hot_path``), SI.

    M and n are linear in these, and each is affine in every parameter a plant fault
    changes (a link's mass and inertia scaled together about a fixed COM, the payload
    mass through the composite link's first and second moments, the friction scales), so
    the arm with parameters p_h + sum_i w_i dp_i has the constants
    (1 - sum_i w_i) K_h + sum_i w_i K_i (``blend``), K_i those of p_h + dp_i.
    """

    k11: float      # M11 - 2 mh
    k12: float      # M12 - mh
    k22: float      # M22
    ax: float       # m3 a2 c3x
    ay: float       # m3 a2 c3y
    g2x: float      # g0 (m2 c2x + m3 a2)
    g2y: float      # g0 m2 c2y
    g3x: float      # g0 m3 c3x
    g3y: float      # g0 m3 c3y
    b2: float       # joint-side viscous B G^2
    b3: float
    cp2: float      # joint-side Coulomb |G| Tc for q' > 0
    cp3: float
    cn2: float      # ... for q' < 0
    cn3: float


# The base parameters pi of tau = Y(q, q', q'') pi (rtcore.control.identification.regressor):
# the constants, in their order.
BASE_PARAMETERS = ArmConstants._fields


def blend(base: ArmConstants, others, weights) -> ArmConstants:
    """(1 - sum w) ``base`` + sum_i w_i ``others[i]``: the constants of the arm whose parameters
    are the base's plus the weighted changes (see ``ArmConstants``). Weights 0 and 1 give
    the constants exactly (0 * x + y == y)."""
    w0 = 1.0 - sum(weights)
    pairs = tuple(zip(weights, others))
    return ArmConstants._make(w0 * b + sum(w * k[i] for w, k in pairs) for i, b in enumerate(base))


def hot_path(constants: ArmConstants):
    """``(dynamics_f, accel_f)``: Eq. 1's terms at these constants, the compiled kernels
    (``rtcore.compiled.dynamics``) bound to them.

    ``dynamics_f(q2, q3, qd2, qd3, vs2, vs3) -> (M11, M12, M22, n2, n3)``: M(q)
    (armature included) and n(q, q') in one evaluation; the Coulomb term takes its
    sign from (vs2, vs3) (pass q' for the physical friction, see ``bias_torque_f``).
    ``accel_f(q2, q3, qd2, qd3, tau2, tau3) -> (q2'', q3'')``: M^-1 (tau - n) with the
    physical friction, by the closed-form 2x2 inverse.
    With c the COM offsets in the links' planes, mh = m3 a2 (c3x cos q3 - c3y sin q3):
        M11 = k11 + 2 mh,  M12 = k12 + mh,  M22 = k22
        n2 = g2 + b2 q2' - hn q3' (2 q2' + q3') + coulomb,  n3 = hn q2'^2 + g3 + b3 q3' + coulomb
    with hn = m3 a2 (c3x sin q3 + c3y cos q3) and g2, g3 the gravity torques.
    """
    from rtcore.compiled import dynamics, entry

    k = constants_array(constants)
    return functools.partial(entry(dynamics.dynamics), k), functools.partial(entry(dynamics.accel), k)


def constants_array(constants: ArmConstants) -> np.ndarray:
    """The constants as the kernels take them: float64 (15,)."""
    return np.array(constants, dtype=float)


class PumaArm:
    """M(q), n(q, q') and forward / inverse dynamics of PUMA 560 joints 2-3.

    Angles in rad, velocities in rad/s, torques in N*m at the joint. Vectors are
    length-2 sequences (joint 2, joint 3); outputs are numpy arrays of shape (2,)
    or (2, 2). The ``*_f`` functions are the float-tuple hot path used by the loop;
    ``dynamics_f`` and ``accel_f`` are closures over the instance's ``constants`` (``hot_path``).
    """

    def __init__(self, params: RobotParams):
        self.params = params
        l2, l3 = params.links
        m2, m3 = l2.mass_kg, l3.mass_kg
        c2x, c2y = l2.a_m + l2.com_m[0], l2.com_m[1]
        sa3, ca3 = math.sin(l3.alpha_rad), math.cos(l3.alpha_rad)
        c3x = l3.a_m + l3.com_m[0]
        c3y = ca3 * l3.com_m[1] - sa3 * l3.com_m[2]
        i2 = _axis_inertia(l2.inertia_kgm2, l2.alpha_rad)
        i3 = _axis_inertia(l3.inertia_kgm2, l3.alpha_rad)
        pm = params.payload.mass_kg
        if pm > 0.0:
            px, py, pz = params.payload.position_m
            ppx, ppy = l3.a_m + px, ca3 * py - sa3 * pz
            # Composite link 3: a point mass adds m d^2 about the joint; fold it into the
            # COM and the axis inertia (parallel-axis theorem) so the formulas stay the same.
            mt = m3 + pm
            cx, cy = (m3 * c3x + pm * ppx) / mt, (m3 * c3y + pm * ppy) / mt
            i3 = (i3 + m3 * ((c3x - cx) ** 2 + (c3y - cy) ** 2)
                  + pm * ((ppx - cx) ** 2 + (ppy - cy) ** 2))
            m3, c3x, c3y = mt, cx, cy
        arm2 = l2.motor_inertia_kgm2 * l2.gear_ratio ** 2
        arm3 = l3.motor_inertia_kgm2 * l3.gear_ratio ** 2
        c3sq = c3x * c3x + c3y * c3y
        a2, g0 = l2.a_m, params.gravity_m_s2
        gr2, gr3 = abs(l2.gear_ratio), abs(l3.gear_ratio)
        self.constants = ArmConstants(
            k11=i2 + m2 * (c2x * c2x + c2y * c2y) + i3 + m3 * (a2 ** 2 + c3sq) + arm2,
            k12=i3 + m3 * c3sq,
            k22=i3 + m3 * c3sq + arm3,
            ax=m3 * a2 * c3x, ay=m3 * a2 * c3y,
            g2x=g0 * (m2 * c2x + m3 * a2), g2y=g0 * m2 * c2y,
            g3x=g0 * m3 * c3x, g3y=g0 * m3 * c3y,
            b2=l2.viscous_nms_rad * l2.gear_ratio ** 2, b3=l3.viscous_nms_rad * l3.gear_ratio ** 2,
            cp2=gr2 * l2.coulomb_nm[0], cp3=gr3 * l3.coulomb_nm[0],
            cn2=gr2 * l2.coulomb_nm[1], cn3=gr3 * l3.coulomb_nm[1])
        self.dynamics_f, self.accel_f = hot_path(self.constants)

    def __reduce__(self):
        # The hot-path closures do not pickle; the parameters rebuild them.
        if self._base_given:
            return (PumaArm.from_base_parameters, (self.params, tuple(self.constants)))
        return (PumaArm, (self.params,))

    _base_given = False

    @classmethod
    def from_base_parameters(cls, params: RobotParams, base) -> PumaArm:
        """The arm whose dynamics are the base parameters ``base`` (``BASE_PARAMETERS``' order,
        an identified model's), with ``params`` kept for what the dynamics do not hold (gear
        ratios: the encoders' resolution)."""
        base = tuple(float(v) for v in base)
        if len(base) != len(BASE_PARAMETERS):
            raise ValueError(f"{len(base)} base parameters, expected {len(BASE_PARAMETERS)}")
        arm = cls(params)
        arm.constants, arm._base_given = ArmConstants(*base), True
        arm.dynamics_f, arm.accel_f = hot_path(arm.constants)
        return arm

    def base_parameters(self) -> tuple[float, ...]:
        """The base parameters pi of tau = Y(q, q', q'') pi (``BASE_PARAMETERS``' order; the
        regressor is ``rtcore.control.identification.regressor``): the 15 combinations of
        masses, centres of mass, inertias, armatures and friction that the dynamics of
        joints 2-3 depend on."""
        return tuple(self.constants)

    @classmethod
    def from_yaml(cls, path: str | Path | None = None) -> PumaArm:
        """Load the parameters from YAML (None: the shipped ``config/puma560.yaml``)."""
        path = DEFAULT_ROBOT_YAML if path is None else Path(path)
        return cls(parse(RobotParams, load_yaml(path), file=path))

    # -- float hot path ---------------------------------------------------------------
    def mass_matrix_f(self, q2: float, q3: float) -> tuple[float, float, float]:
        """(M11, M12, M22) of the symmetric 2x2 mass matrix, armature included."""
        return self.dynamics_f(q2, q3, 0.0, 0.0, 0.0, 0.0)[:3]

    def bias_torque_f(self, q2: float, q3: float, qd2: float, qd3: float,
                      vs2: float | None = None, vs3: float | None = None) -> tuple[float, float]:
        """n(q, q') = Coriolis/centripetal + friction + gravity, per joint, N*m.

        ``vs2``, ``vs3``: the velocities whose signs select the Coulomb term (default:
        qd itself); a controller passes the reference velocity here (see controller.py).
        """
        return self.dynamics_f(q2, q3, qd2, qd3, qd2 if vs2 is None else vs2,
                               qd3 if vs3 is None else vs3)[3:]

    def forward_dynamics_f(self, q2, q3, qd2, qd3, tau2, tau3) -> tuple[float, float]:
        """q'' = M^-1 (tau - n), by the closed-form 2x2 inverse (Eq. 1 solved for q'')."""
        return self.accel_f(q2, q3, qd2, qd3, tau2, tau3)

    # -- array API ----------------------------------------------------------------------
    def mass_matrix(self, q) -> np.ndarray:
        """M(q), shape (2, 2), kg*m^2."""
        m11, m12, m22 = self.mass_matrix_f(float(q[0]), float(q[1]))
        return np.array([[m11, m12], [m12, m22]])

    def bias_torque(self, q, qd) -> np.ndarray:
        """n(q, q') of Eq. 1, shape (2,), N*m."""
        return np.array(self.bias_torque_f(float(q[0]), float(q[1]), float(qd[0]), float(qd[1])))

    def gravity_torque(self, q) -> np.ndarray:
        """Static gravity torque (n at q' = 0), shape (2,), N*m."""
        return self.bias_torque(q, (0.0, 0.0))

    def inverse_dynamics(self, q, qd, qdd) -> np.ndarray:
        """tau = M(q) q'' + n(q, q'), shape (2,), N*m."""
        v2, v3 = float(qd[0]), float(qd[1])
        m11, m12, m22, n2, n3 = self.dynamics_f(float(q[0]), float(q[1]), v2, v3, v2, v3)
        a2, a3 = float(qdd[0]), float(qdd[1])
        return np.array([m11 * a2 + m12 * a3 + n2, m12 * a2 + m22 * a3 + n3])

    def forward_dynamics(self, q, qd, tau) -> np.ndarray:
        """q'' = M^-1(q) (tau - n(q, q')), shape (2,), rad/s^2."""
        return np.array(self.forward_dynamics_f(float(q[0]), float(q[1]), float(qd[0]), float(qd[1]),
                                                float(tau[0]), float(tau[1])))

    def viscous_coefficients(self) -> tuple[float, float]:
        """Joint-side viscous friction B G^2 per joint, N*m*s/rad."""
        return self.constants.b2, self.constants.b3

    def coulomb_torques(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """Joint-side Coulomb friction |G| Tc: ((j2 for qd>0, j2 for qd<0), (j3 ...)), N*m."""
        c = self.constants
        return (c.cp2, c.cn2), (c.cp3, c.cn3)
