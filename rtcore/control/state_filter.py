"""The loop's Kalman filter on encoder data (filterpy).

``JointStateFilter``: the loop's estimate of (q, q', q'') per joint from quantised
encoder positions: a constant-acceleration (white-jerk) Kalman filter whose
steady-state gain is computed once with filterpy at start-up, so each cycle costs
a few float operations (``rtcore.compiled.state_filter``); after a sample spanning several periods (a missed deadline)
it carries its covariance for the few dozen samples until the gain is steady again.
Measurement variance: quantisation, (rad per count)^2 / 12.
"""

from __future__ import annotations

import functools

import numpy as np
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter

from rtcore.compiled import entry
from rtcore.compiled import state_filter as kernels
from rtcore.config import KalmanTuning

_ZERO6 = (0.0,) * 6


def measurement_variance(rad_per_count: float, tuning: KalmanTuning) -> float:
    """R of one joint's encoder angle, rad^2."""
    return (tuning.measurement_std_counts * rad_per_count) ** 2


def kinematic_filter(dt_s: float, rad_per_count: float, tuning: KalmanTuning) -> KalmanFilter:
    """A filterpy 3-state (q, q', q'') constant-acceleration filter for one joint."""
    kf = KalmanFilter(dim_x=3, dim_z=1)
    kf.F = np.array([[1.0, dt_s, 0.5 * dt_s * dt_s], [0.0, 1.0, dt_s], [0.0, 0.0, 1.0]])
    kf.H = np.array([[1.0, 0.0, 0.0]])
    kf.R = np.array([[measurement_variance(rad_per_count, tuning)]])
    kf.Q = Q_continuous_white_noise(dim=3, dt=dt_s, spectral_density=tuning.jerk_psd)
    kf.P = np.diag([rad_per_count ** 2, 1.0, 100.0])
    return kf


def steady_state(dt_s: float, rad_per_count: float, tuning: KalmanTuning,
                 iterations: int = 20000) -> tuple[tuple[float, float, float], np.ndarray]:
    """The converged Kalman gain K (3,) of ``kinematic_filter`` and its a-posteriori
    covariance P (3, 3), by iterating its Riccati recursion."""
    kf = kinematic_filter(dt_s, rad_per_count, tuning)
    last = None
    for i in range(iterations):
        kf.predict()
        kf.update(np.zeros(1))
        k = kf.K[:, 0].copy()
        if last is not None and np.allclose(k, last, rtol=1e-12, atol=0.0):
            break
        last = k
    else:
        # Unconverged gains would also keep JointStateFilter's transient from ever settling.
        raise ValueError(f"the Kalman gain did not converge in {iterations} iterations "
                         f"(dt {dt_s} s, jerk_psd {tuning.jerk_psd})")
    return (float(k[0]), float(k[1]), float(k[2])), kf.P.copy()


def steady_state_gain(dt_s: float, rad_per_count: float, tuning: KalmanTuning,
                      iterations: int = 20000) -> tuple[float, float, float]:
    """The converged Kalman gain K (3,) of ``kinematic_filter``."""
    return steady_state(dt_s, rad_per_count, tuning, iterations)[0]


# After a sample spanning several periods the filter tracks its covariance until its gain is
# back within this (relative, per element) of the steady-state one.
GAIN_SETTLED_RTOL = 1e-6


class JointStateFilter:
    """Kalman estimate of (q, q', q'') for joints 2 and 3 at its steady-state gain (and a
    late sample's own gain until it settles, ``update``): the compiled kernel on this
    object's parameter and state arrays.

    The reference trajectory is a known input: the filter's acceleration state follows
    the reference's own change each period (x_pred = F x + r_k - F r_{k-1}), so the white
    jerk of its model only has to explain the deviation from the reference, which is
    slow (the tracking-error dynamics), not the path's bang-bang jerks. That lets a low
    jerk PSD (little noise) go with little lag where a time-optimal path switches its
    acceleration. It is kinematics only: the position measurement still decides, so a
    fault shows in the estimate as it happens. Without a reference (None) it is the
    plain constant-acceleration filter.
    """

    def __init__(self, dt_s: float, rad_per_count, tuning: KalmanTuning):
        self.dt = dt_s
        steady = [steady_state(dt_s, r, tuning) for r in rad_per_count]
        self.gains = tuple(k for k, _ in steady)
        gains_flat = (*self.gains[0], *self.gains[1])
        p = self._params = np.zeros(kernels.PARAMS)
        p[kernels.GAINS:kernels.GAINS + 6] = gains_flat
        p[kernels.P_STEADY:kernels.P_STEADY + 12] = [float(P[i, j]) for _, P in steady
                                                    for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))]
        p[kernels.NOISE:kernels.NOISE + 2] = [measurement_variance(r, tuning) for r in rad_per_count]
        p[kernels.PSD] = tuning.jerk_psd
        p[kernels.TOL:kernels.TOL + 6] = [GAIN_SETTLED_RTOL * abs(k) for k in gains_flat]
        p[kernels.DT] = dt_s
        self._state = np.zeros(kernels.STATE)
        self._step = functools.partial(entry(kernels.update), p, self._state, np.zeros(6))

    @property
    def x(self) -> list[list[float]]:
        """(q, q', q'') of joint 2 and of joint 3."""
        s = self._state
        return [s[0:3].tolist(), s[3:6].tolist()]

    @property
    def initialised(self) -> bool:
        return self._state[kernels.INIT] != 0.0

    @property
    def covariance(self):
        """Per joint P (6 upper elements) while a late sample's gain has not settled, else None."""
        s = self._state
        if s[kernels.COV_ON] == 0.0:
            return None
        return tuple(s[kernels.COV:kernels.COV + 6].tolist()), tuple(s[kernels.COV + 6:kernels.COV + 12].tolist())

    def reset(self, q_rad, qd_rad_s=(0.0, 0.0)) -> None:
        s = self._state
        s[0:6] = (float(q_rad[0]), float(qd_rad_s[0]), 0.0, float(q_rad[1]), float(qd_rad_s[1]), 0.0)
        s[kernels.INIT], s[kernels.REF_ON], s[kernels.COV_ON] = 1.0, 0.0, 0.0

    def forget_reference(self) -> None:
        """The reference was swapped: do not read its jump as the robot's motion."""
        self._state[kernels.REF_ON] = 0.0

    def update(self, z2: float, z3: float, ref=None, periods: int = 1, ref_then=None):
        """One predict + update (the kernel ``rtcore.compiled.state_filter.update``); ``ref`` =
        (q2, q3, qd2, qd3, qdd2, qdd3) of the reference at this sample (or None); returns
        ((q2, q3), (qd2, qd3), (qdd2, qdd3)).

        ``periods``: sampling periods since the last update (more than 1 after a missed
        deadline): the prediction spans them (F(n dt) = F(dt)^n of the constant-acceleration
        model, Q(n dt) of its white jerk), and the gain is that span's Kalman gain, its
        covariance propagated from the steady state and on through the following samples until
        the gain is the one-period steady-state gain again (``GAIN_SETTLED_RTOL``: 36-50
        samples after a span of 2-40 periods at the shipped tuning). The steady-state gain
        applied to a span's larger innovation would read n periods' drift as one period's and
        kick the acceleration and velocity estimates by several times too much. ``ref_then``:
        the reference ``periods`` before this sample, when it is not the last update's (the
        reference moved on by more rows than the sample spans); None: the last update's."""
        q2, q3, w2, w3, b2, b3 = self._step(z2, z3, _ZERO6 if ref is None else ref, ref is not None, periods,
                                            _ZERO6 if ref_then is None else ref_then, ref_then is not None)
        return (q2, q3), (w2, w3), (b2, b3)
