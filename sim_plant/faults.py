"""Fault kinds and their time profiles gamma(t - T) (Eq. 1 / Eq. 3 of the paper).

A parameter fault blends the healthy and the faulted plant accelerations,

    q'' = (1 - gamma) M^-1 (tau - n) + gamma M_f^-1 (tau - n_f)
        = M^-1 (tau - n) + gamma beta,   beta = M_f^-1 (tau - n_f) - M^-1 (tau - n)   (Eqs. 3, 4)

so gamma = 0 is the healthy robot and gamma = 1 the changed one. A derating fault
lowers a drive's deliverable torque: limit = limit0 (1 - gamma (1 - factor)).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from rtcore.schema import ConfigError, spec


class FaultKind(enum.Enum):
    LINK_MASS = "link_mass"           # mass (and inertia tensor) of a link scaled by `scale`
    VISCOUS_FRICTION = "viscous_friction"
    COULOMB_FRICTION = "coulomb_friction"
    PAYLOAD = "payload"               # payload mass set to `scale` kg
    TORQUE_DERATING = "torque_derating"   # drive of `joint` delivers only `scale` of its limit


class Profile(enum.Enum):
    ABRUPT = "abrupt"          # gamma = step(t - T)
    INCIPIENT = "incipient"    # gamma = 1 - exp(-(t - T) / tau)


@dataclass(frozen=True)
class FaultSpec:
    kind: FaultKind
    time_s: float = spec(min=0.0, doc="fault occurrence T")
    scale: float = spec(min=0.0)
    link: int = spec(3, min=2, max=3, doc="link (2 or 3) for link faults")
    joint: int = spec(2, min=2, max=3, doc="joint (2 or 3) for friction and derating faults")
    profile: Profile = Profile.ABRUPT
    tau_s: float = spec(0.1, gt=0.0, doc="time constant of an incipient fault")

    def _validate(self, file, key):
        if self.kind is FaultKind.TORQUE_DERATING and not 0.0 < self.scale <= 1.0:
            raise ConfigError(file, f"{key}.scale", "derating factor must be in (0, 1]")

    def gamma(self, t_s: float) -> float:
        """Time profile gamma(t - T) in [0, 1]."""
        dt = t_s - self.time_s
        if dt < 0.0:
            return 0.0
        if self.profile is Profile.ABRUPT:
            return 1.0
        return 1.0 - math.exp(-dt / self.tau_s)

    @property
    def changes_dynamics(self) -> bool:
        return self.kind is not FaultKind.TORQUE_DERATING
