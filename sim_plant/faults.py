"""Fault kinds and their time profiles gamma(t - T) (Eq. 1 / Eq. 3 of the paper).

A parameter fault i changes the robot's parameters by dp_i (a link's mass and inertia
scaled, a joint's viscous or Coulomb friction scaled, the payload's mass set); at time t
the real robot is the one arm with the parameters

    p(t) = p_h + sum_i gamma_i(t) dp_i

of every active fault, each weighted by its own profile, and

    q'' = M(p(t))^-1 (tau - n(p(t)))
        = M_h^-1 (tau - n_h) + beta(t),   beta(t) = M(p(t))^-1 (tau - n(p(t))) - M_h^-1 (tau - n_h)

which is Eqs. 3-4 with beta evaluated at the current parameters: gamma = 0 is the healthy
robot, gamma = 1 the changed one, as in the paper. For one abrupt fault (gamma in {0, 1})
this is the paper's q'' = M^-1 (tau - n) + gamma beta exactly. For an incipient fault
between 0 and 1 it is a blend of parameters, not the paper's blend (1 - gamma) q''_h +
gamma q''_f of the two arms' accelerations (they agree at gamma 0 and 1): the robot that
is physically there while, say, a link gains mass is the one with the intermediate mass.
M and n are affine in every parameter a fault changes, so the plant computes this arm
exactly from the healthy and the single-fault arms (``model.ArmConstants``, ``blend``).

Changes of two faults on the same parameter add (link-3 mass x1.25 and x1.10 make x1.35;
a payload fault's change is from the healthy payload mass to ``scale`` kg). A derating
fault lowers a drive's deliverable torque: limit = limit0 prod_i (1 - gamma_i (1 - factor_i)),
so two deratings of one joint multiply.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from rtcore.schema import ConfigError, Keys, spec


class FaultKind(enum.Enum):
    LINK_MASS = "link_mass"           # mass (and inertia tensor) of `link` scaled by `scale`
    VISCOUS_FRICTION = "viscous_friction"     # viscous friction of `joint` scaled by `scale`
    COULOMB_FRICTION = "coulomb_friction"     # Coulomb friction of `joint` scaled by `scale`
    PAYLOAD = "payload"               # payload mass (at the robot's payload position) set to `scale` kg
    TORQUE_DERATING = "torque_derating"   # drive of `joint` delivers only `scale` of its limit

    @property
    def place_key(self) -> str | None:
        """The key that says where the fault is: ``link``, ``joint`` or none (the payload)."""
        if self is FaultKind.LINK_MASS:
            return "link"
        if self is FaultKind.PAYLOAD:
            return None
        return "joint"


class Profile(enum.Enum):
    ABRUPT = "abrupt"          # gamma = step(t - T)
    INCIPIENT = "incipient"    # gamma = 1 - exp(-(t - T) / tau)


@dataclass(frozen=True)
class FaultSpec:
    """One fault of a scenario. Every fault takes ``kind``, ``time_s``, ``scale`` and
    ``profile``; a ``link_mass`` fault takes ``link``, the friction and derating faults take
    ``joint``, a payload none of the two; ``tau_s`` only an incipient fault (``_keys``). A
    key a fault does not take is refused, not ignored: ``link`` on a derating would
    otherwise leave it on its default joint, and ``tau_s`` without ``profile: incipient``
    would leave it abrupt."""

    kind: FaultKind
    time_s: float = spec(min=0.0, doc="fault occurrence T")
    scale: float = spec(min=0.0, doc="link_mass, friction: factor (> 0 for a mass); payload: kg; "
                                      "torque_derating: factor in (0, 1]")
    link: int = spec(3, min=2, max=3, doc="link (2 or 3) of a link_mass fault")
    joint: int = spec(2, min=2, max=3, doc="joint (2 or 3) of a friction or torque_derating fault")
    profile: Profile = Profile.ABRUPT
    tau_s: float = spec(0.1, gt=0.0, doc="time constant of an incipient fault")

    @staticmethod
    def keys_of(kind: FaultKind, profile: Profile) -> frozenset[str]:
        """The keys a fault of this kind and profile takes."""
        names = {"kind", "time_s", "scale", "profile"}
        if kind.place_key is not None:
            names.add(kind.place_key)
        if profile is Profile.INCIPIENT:
            names.add("tau_s")
        return frozenset(names)

    def _keys(self) -> Keys:
        return Keys(self.keys_of(self.kind, self.profile), f"an {self.profile.value} {self.kind.value} fault")

    def _validate(self, file, key):
        if self.kind is FaultKind.TORQUE_DERATING and not 0.0 < self.scale <= 1.0:
            raise ConfigError(file, f"{key}.scale", "derating factor must be in (0, 1]")
        if self.kind is FaultKind.LINK_MASS and self.scale == 0.0:
            raise ConfigError(file, f"{key}.scale", "a link's mass scale must be > 0")

    def gamma(self, t_s: float) -> float:
        """Time profile gamma(t - T) in [0, 1]."""
        dt = t_s - self.time_s
        if dt < 0.0:
            return 0.0
        if self.profile is Profile.ABRUPT:
            return 1.0
        return 1.0 - math.exp(-dt / self.tau_s)

    @property
    def settled_s(self) -> float:
        """The time from which gamma is exactly 1: T for an abrupt fault, T + 40 tau for an
        incipient one (1 - e^-40 rounds to 1.0: e^-40 < 2^-54, half an ulp below 1)."""
        if self.profile is Profile.ABRUPT:
            return self.time_s
        return self.time_s + 40.0 * self.tau_s

    @property
    def changes_dynamics(self) -> bool:
        return self.kind is not FaultKind.TORQUE_DERATING
