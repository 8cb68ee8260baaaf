"""Kalman filters on encoder data (filterpy).

``JointStateFilter``: the loop's estimate of (q, q', q'') per joint from quantised
encoder positions: a constant-acceleration (white-jerk) Kalman filter whose
steady-state gain is computed once with filterpy at start-up, so each cycle costs
a few float operations. Measurement variance: quantisation, (rad per count)^2 / 12.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter

from rtcore.schema import spec


@dataclass(frozen=True)
class KalmanTuning:
    jerk_psd: float = spec(gt=0.0, doc="white-jerk power spectral density, (rad/s^3)^2 / Hz")
    measurement_std_counts: float = spec(0.2887, gt=0.0, doc="1/sqrt(12): quantisation")


def kinematic_filter(dt_s: float, rad_per_count: float, tuning: KalmanTuning) -> KalmanFilter:
    """A filterpy 3-state (q, q', q'') constant-acceleration filter for one joint."""
    kf = KalmanFilter(dim_x=3, dim_z=1)
    kf.F = np.array([[1.0, dt_s, 0.5 * dt_s * dt_s], [0.0, 1.0, dt_s], [0.0, 0.0, 1.0]])
    kf.H = np.array([[1.0, 0.0, 0.0]])
    kf.R = np.array([[(tuning.measurement_std_counts * rad_per_count) ** 2]])
    kf.Q = Q_continuous_white_noise(dim=3, dt=dt_s, spectral_density=tuning.jerk_psd)
    kf.P = np.diag([rad_per_count ** 2, 1.0, 100.0])
    return kf


def steady_state_gain(dt_s: float, rad_per_count: float, tuning: KalmanTuning,
                      iterations: int = 20000) -> tuple[float, float, float]:
    """The converged Kalman gain K (3,) of ``kinematic_filter``, by iterating its Riccati recursion."""
    kf = kinematic_filter(dt_s, rad_per_count, tuning)
    last = None
    for i in range(iterations):
        kf.predict()
        kf.update(np.zeros(1))
        k = kf.K[:, 0].copy()
        if last is not None and np.allclose(k, last, rtol=1e-12, atol=0.0):
            break
        last = k
    return float(k[0]), float(k[1]), float(k[2])


class JointStateFilter:
    """Steady-state Kalman estimate of (q, q', q'') for joints 2 and 3, float hot path."""

    def __init__(self, dt_s: float, rad_per_count, tuning: KalmanTuning):
        self.dt = dt_s
        self.gains = tuple(steady_state_gain(dt_s, r, tuning) for r in rad_per_count)
        self.x = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
        self.initialised = False

    def reset(self, q_rad, qd_rad_s=(0.0, 0.0)) -> None:
        self.x = [[float(q_rad[0]), float(qd_rad_s[0]), 0.0], [float(q_rad[1]), float(qd_rad_s[1]), 0.0]]
        self.initialised = True

    def update(self, z2: float, z3: float):
        """One predict + update; returns ((q2, q3), (qd2, qd3), (qdd2, qdd3))."""
        if not self.initialised:
            self.reset((z2, z3))
        dt = self.dt
        out = []
        for x, z, (k0, k1, k2) in zip(self.x, (z2, z3), self.gains):
            p = x[0] + dt * x[1] + 0.5 * dt * dt * x[2]
            v = x[1] + dt * x[2]
            a = x[2]
            y = z - p
            x[0], x[1], x[2] = p + k0 * y, v + k1 * y, a + k2 * y
            out.append(x)
        (a0, a1, a2), (b0, b1, b2) = out
        return (a0, b0), (a1, b1), (a2, b2)
