"""Cahill's Step 1: the Kalman low-pass of the encoder-derived acceleration disturbance
q_d'' (Eq. 12; Sec. VI), filterpy's batch filter and RTS smoother.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter

from rtcore.config import DisturbanceFilterTuning


def finite_difference_accel_std(rad_per_count: float, dt_s: float, std_counts: float) -> float:
    """Noise of the central second difference (q[k+1] - 2 q[k] + q[k-1]) / dt^2, rad/s^2:
    sqrt(1 + 4 + 1) * std of one encoder angle / dt^2 (the three samples taken as independent)."""
    return math.sqrt(6.0) * std_counts * rad_per_count / (dt_s * dt_s)


def disturbance_filter(dt_s: float, measurement_std: float, tuning: DisturbanceFilterTuning,
                       z0: float = 0.0) -> KalmanFilter:
    """A filterpy 2-state filter of one joint's q_d'': state (q_d'', d q_d''/dt), a
    constant-rate model driven by white noise of PSD ``tuning.process_psd``."""
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F = np.array([[1.0, dt_s], [0.0, 1.0]])
    kf.H = np.array([[1.0, 0.0]])
    kf.R = np.array([[measurement_std ** 2]])
    kf.Q = Q_continuous_white_noise(dim=2, dt=dt_s, spectral_density=tuning.process_psd)
    kf.x = np.array([[z0], [0.0]])
    kf.P = np.diag([measurement_std ** 2, 1.0e6])
    return kf


def lowpass_disturbance(z, dt_s: float, measurement_std: float, tuning: DisturbanceFilterTuning):
    """Kalman low-pass of one joint's raw q_d'' samples, shape (N,) -> (causal, smoothed,
    smoothed_std), each (N,).

    One pass of filterpy's batch filter gives the causal estimate (it lags); its RTS
    smoother gives the offline, zero-lag estimate (each sample uses the whole record) and
    its posterior standard deviation, which grows towards the record's ends where only one
    side of the data is there. ``tuning.smoother`` says which estimate the planner uses.
    """
    z = np.asarray(z, float)
    kf = disturbance_filter(dt_s, measurement_std, tuning, z0=float(z[0]))
    means, covs, _, _ = kf.batch_filter(z.reshape(-1, 1, 1))
    smoothed, scovs, _, _ = kf.rts_smoother(means, covs)
    return means[:, 0, 0].copy(), smoothed[:, 0, 0].copy(), np.sqrt(scovs[:, 0, 0])


