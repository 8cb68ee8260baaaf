"""Joint encoders and drive torque sensing.

The PUMA's incremental encoders sit on the motor shaft, so a joint sees
counts_per_motor_rev * |G| counts per revolution (about 5.8e-5 rad per count on
joint 2 at 1000 counts per motor turn). Quantisation is the main measurement
noise; an optional Gaussian count noise and a random sub-count phase per seed
make runs with different seeds differ as real installations do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rtcore.schema import spec


@dataclass(frozen=True)
class SensorSpec:
    ideal: bool = spec(False, doc="report exact positions and velocities (no quantisation)")
    noise_counts_rms: float = spec(0.0, min=0.0, doc="Gaussian noise added before quantisation")
    torque_noise_nm_rms: float = spec(0.0, min=0.0, doc="noise on the drive's torque actual value")


class Encoder:
    """Quantising encoder of one joint: angle (rad) -> integer counts and back."""

    def __init__(self, counts_per_joint_rev: float, phase_counts: float, noise_counts_rms: float,
                 rng: np.random.Generator):
        self.rad_per_count = 2.0 * math.pi / counts_per_joint_rev
        self._phase = phase_counts
        self._noise = noise_counts_rms
        self._rng = rng

    def counts(self, q_rad: float) -> int:
        x = q_rad / self.rad_per_count + self._phase
        if self._noise > 0.0:
            x += self._noise * self._rng.standard_normal()
        return math.floor(x + 0.5)

    def angle(self, counts: int) -> float:
        """The controller-side conversion, counts -> rad (the phase is unknown to it)."""
        return counts * self.rad_per_count
