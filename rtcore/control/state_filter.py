"""The loop's Kalman filter on encoder data (filterpy).

``JointStateFilter``: the loop's estimate of (q, q', q'') per joint from quantised
encoder positions: a constant-acceleration (white-jerk) Kalman filter whose
steady-state gain is computed once with filterpy at start-up, so each cycle costs
a few float operations; after a sample spanning several periods (a missed deadline)
it carries its covariance for the few dozen samples until the gain is steady again.
Measurement variance: quantisation, (rad per count)^2 / 12.
"""

from __future__ import annotations

import numpy as np
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter

from rtcore.config import KalmanTuning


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


def _covariance_step(P, t: float, jerk_psd: float, noise_var: float):
    """One Kalman step of the covariance of the (q, q', q'') white-jerk model over a span t:
    predict (F(t) P F(t)^T + Q(t), Q as filterpy's ``Q_continuous_white_noise``) and update with
    H = [1 0 0] and variance ``noise_var``. P as its six upper-triangle elements
    (p00, p01, p02, p11, p12, p22); returns (gain (3,), P after the update)."""
    a, b, c, d, e, f = P
    h = 0.5 * t * t
    q1, q2, q3 = jerk_psd * t, jerk_psd * t * t, jerk_psd * t * t * t
    r00, r01, r02 = a + t * b + h * c, b + t * d + h * e, c + t * e + h * f
    r11, r12 = d + t * e, e + t * f
    A = r00 + t * r01 + h * r02 + q3 * t * t / 20.0
    B = r01 + t * r02 + q3 * t / 8.0
    C = r02 + q3 / 6.0
    D = r11 + t * r12 + q3 / 3.0
    E = r12 + q2 / 2.0
    F = f + q1
    s = A + noise_var
    k0, k1, k2 = A / s, B / s, C / s
    return (k0, k1, k2), (A - k0 * A, B - k0 * B, C - k0 * C, D - k1 * B, E - k1 * C, F - k2 * C)


class JointStateFilter:
    """Kalman estimate of (q, q', q'') for joints 2 and 3 at its steady-state gain (and a
    late sample's own gain until it settles, ``update``), float hot path.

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
        self._p_steady = tuple(tuple(float(P[i, j]) for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)))
                               for _, P in steady)
        self._noise_var = tuple(measurement_variance(r, tuning) for r in rad_per_count)
        self._gains_flat = (*self.gains[0], *self.gains[1])
        self._settled_tol = tuple(GAIN_SETTLED_RTOL * abs(k) for k in self._gains_flat)
        self._jerk_psd = tuning.jerk_psd
        self.x = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
        self.initialised = False
        self._ref_prev = None
        self.covariance = None        # per joint P (6 elements, _covariance_step) while not steady

    def reset(self, q_rad, qd_rad_s=(0.0, 0.0)) -> None:
        self.x = [[float(q_rad[0]), float(qd_rad_s[0]), 0.0], [float(q_rad[1]), float(qd_rad_s[1]), 0.0]]
        self.initialised = True
        self._ref_prev = None
        self.covariance = None

    def _transient_gains(self, t: float):
        """The gains of a sample spanning t: the covariance is propagated from the steady state
        (or from where the last span left it) until the gain is the steady one again."""
        P2, P3 = self.covariance or self._p_steady
        psd, (r2, r3) = self._jerk_psd, self._noise_var
        g2, P2 = _covariance_step(P2, t, psd, r2)
        g3, P3 = _covariance_step(P3, t, psd, r3)
        settled = True
        for k, ks, tol in zip((*g2, *g3), self._gains_flat, self._settled_tol):
            if abs(k - ks) > tol:
                settled = False
                break
        self.covariance = None if settled else (P2, P3)
        return g2, g3

    def forget_reference(self) -> None:
        """The reference was swapped: do not read its jump as the robot's motion."""
        self._ref_prev = None

    def update(self, z2: float, z3: float, ref=None, periods: int = 1, ref_then=None):
        """One predict + update; ``ref`` = (q2, q3, qd2, qd3, qdd2, qdd3) of the reference at
        this sample (or None); returns ((q2, q3), (qd2, qd3), (qdd2, qdd3)).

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
        if not self.initialised:
            self.reset((z2, z3))
        dt = periods * self.dt
        half = 0.5 * dt * dt
        x2, x3 = self.x
        p2 = x2[0] + dt * x2[1] + half * x2[2]
        v2 = x2[1] + dt * x2[2]
        a2 = x2[2]
        p3 = x3[0] + dt * x3[1] + half * x3[2]
        v3 = x3[1] + dt * x3[2]
        a3 = x3[2]
        rp = self._ref_prev
        if ref_then is not None and rp is not None:     # (no reference input after a swap)
            rp = ref_then
        if ref is not None and rp is not None:
            # x_pred += r_k - F r_{k-1}, per joint (columns: q2 q3 qd2 qd3 qdd2 qdd3).
            p2 += ref[0] - (rp[0] + dt * rp[2] + half * rp[4])
            v2 += ref[2] - (rp[2] + dt * rp[4])
            a2 += ref[4] - rp[4]
            p3 += ref[1] - (rp[1] + dt * rp[3] + half * rp[5])
            v3 += ref[3] - (rp[3] + dt * rp[5])
            a3 += ref[5] - rp[5]
        self._ref_prev = ref
        if periods == 1 and self.covariance is None:
            (k0, k1, k2), (l0, l1, l2) = self.gains
        else:
            (k0, k1, k2), (l0, l1, l2) = self._transient_gains(dt)
        y2, y3 = z2 - p2, z3 - p3
        q2, w2, b2 = p2 + k0 * y2, v2 + k1 * y2, a2 + k2 * y2
        q3, w3, b3 = p3 + l0 * y3, v3 + l1 * y3, a3 + l2 * y3
        x2[0], x2[1], x2[2] = q2, w2, b2
        x3[0], x3[1], x3[2] = q3, w3, b3
        return (q2, q3), (w2, w3), (b2, b3)


