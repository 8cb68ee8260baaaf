"""The loop's joint state filter: its gain against the Riccati equation solved by scipy, its
float hot path against filterpy's matrix filter, and a late sample spanning several periods."""

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise
from scipy.linalg import solve_discrete_are

from rtcore.config import KalmanTuning
from rtcore.control.state_filter import JointStateFilter, kinematic_filter, steady_state_gain

DT = 1e-3
RAD_PER_COUNT = (2 * np.pi / 40000, 2 * np.pi / 30000)
TUNING = KalmanTuning(jerk_psd=50.0)


def _F(dt):
    return np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])


def _Q(dt):
    return Q_continuous_white_noise(dim=3, dt=dt, spectral_density=TUNING.jerk_psd)


_H = np.array([[1.0, 0.0, 0.0]])


def _riccati(r):
    """scipy's DARE solution of the filter's model: (steady gain K (3,), a-posteriori P (3, 3))."""
    R = np.array([[(TUNING.measurement_std_counts * r) ** 2]])
    P = solve_discrete_are(_F(DT).T, _H.T, _Q(DT), R)      # the a-priori covariance
    K = P @ _H.T / (_H @ P @ _H.T + R)
    return K[:, 0], P - K @ _H @ P


def test_steady_state_gain_solves_the_discrete_riccati_equation():
    """An independent oracle: scipy's DARE solution for the same model gives the same K."""
    r = RAD_PER_COUNT[0]
    np.testing.assert_allclose(steady_state_gain(DT, r, TUNING), _riccati(r)[0], rtol=1e-6)


def test_the_float_hot_path_is_filterpys_filter_at_steady_state():
    """Without a reference, update() is filterpy's predict + update with the converged gain."""
    f = JointStateFilter(DT, RAD_PER_COUNT, TUNING)
    kfs = [kinematic_filter(DT, r, TUNING) for r in RAD_PER_COUNT]
    rng = np.random.default_rng(3)
    z = np.cumsum(rng.normal(0, 1e-4, (200, 2)), axis=0)
    f.reset(z[0])
    for j, kf in enumerate(kfs):
        kf.x = np.array([[z[0, j]], [0.0], [0.0]])
    for zk in z[1:]:
        got = f.update(zk[0], zk[1])
        for j, kf in enumerate(kfs):
            kf.predict()
            x = kf.x + np.array(f.gains[j])[:, None] * (zk[j] - kf.x[0, 0])   # the fixed gain
            kf.x = x
            assert (got[0][j], got[1][j], got[2][j]) == pytest.approx(tuple(x[:, 0]), rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("periods", [2, 3, 5])
def test_a_late_sample_is_predicted_over_every_period_since_the_last(periods):
    """After missed periods the prediction is F(dt)^n x + r_k - F(dt)^n r_(k-n) (numpy's matrix
    power as the oracle), then the Kalman gain of that span from the steady state: P = F(n dt)
    P_ss F(n dt)^T + Q(n dt) with P_ss scipy's DARE solution."""
    f = JointStateFilter(DT, RAD_PER_COUNT, TUNING)
    f.reset((0.1, -0.2), (0.5, -0.3))
    ref0 = (0.1, -0.2, 0.5, -0.3, 2.0, -1.0)
    f.update(0.1, -0.2, ref0)
    x_before = [list(f.x[0]), list(f.x[1])]
    ref1 = (0.1012, -0.2008, 0.51, -0.31, 1.5, -0.5)
    z = (0.1015, -0.2011)
    got = f.update(z[0], z[1], ref1, periods)
    Fn = np.linalg.matrix_power(_F(DT), periods)
    for j in range(2):
        r_prev = np.array(ref0[j::2])               # (q, q', q'') of joint j
        r_now = np.array(ref1[j::2])
        pred = Fn @ np.array(x_before[j]) + r_now - Fn @ r_prev
        P = Fn @ _riccati(RAD_PER_COUNT[j])[1] @ Fn.T + _Q(periods * DT)
        gain = P[:, 0] / (P[0, 0] + (TUNING.measurement_std_counts * RAD_PER_COUNT[j]) ** 2)
        want = pred + gain * (z[j] - pred[0])
        np.testing.assert_allclose([got[0][j], got[1][j], got[2][j]], want, rtol=1e-8, atol=1e-14)
    assert f.covariance is not None                  # the gain has not settled yet


@pytest.mark.parametrize("gap", [2, 7, 40])
def test_through_a_long_span_the_filter_is_filterpys_time_varying_kalman_filter(gap):
    """The oracle: filterpy's KalmanFilter carrying its covariance, started at scipy's steady
    state, predicting over each sample's span with F(n dt), Q(n dt) and the reference input
    r_k - F(n dt) r_(k-n) (as its control input, B = I), on quantised samples of a moving joint.
    The float filter follows it through the gap, and its gain settles back on the steady one."""
    f = JointStateFilter(DT, RAD_PER_COUNT, TUNING)
    spans = [1] * 30 + [gap] + [1] * 120
    t = np.cumsum([0] + spans) * DT
    q = np.stack([0.3 * np.sin(2.0 * t), -0.2 + 0.4 * np.cos(1.5 * t)], axis=1)
    qd = np.stack([0.6 * np.cos(2.0 * t), -0.6 * np.sin(1.5 * t)], axis=1)
    qdd = np.stack([-1.2 * np.sin(2.0 * t), -0.9 * np.cos(1.5 * t)], axis=1)
    ref = [tuple(np.ravel(np.stack([q[i], qd[i], qdd[i]]))) for i in range(len(t))]
    rng = np.random.default_rng(7)
    counts = np.round((q + rng.normal(0, 3e-4, q.shape)) / RAD_PER_COUNT)     # off the reference
    z = counts * RAD_PER_COUNT
    kfs = []
    for j, r in enumerate(RAD_PER_COUNT):
        kf = kinematic_filter(DT, r, TUNING)
        kf.x, kf.P = np.array([[z[0, j]], [qd[0, j]], [0.0]]), _riccati(r)[1]
        kfs.append(kf)
    f.reset(z[0], qd[0])
    settled_after = None
    for i, n in enumerate(spans, start=1):
        got = f.update(z[i, 0], z[i, 1], ref[i], n)
        Fn = _F(n * DT)
        for j, kf in enumerate(kfs):
            kf.F, kf.Q = Fn, _Q(n * DT)
            # No reference input at the first update (the filter has no previous row yet).
            u = np.array(ref[i][j::2]) - Fn @ np.array(ref[i - 1][j::2]) if i > 1 else np.zeros(3)
            kf.predict(u=u[:, None], B=np.eye(3))
            kf.update(z[i, j])
            # rtol: after the gain settles (GAIN_SETTLED_RTOL) it is the steady one, not filterpy's
            np.testing.assert_allclose([got[0][j], got[1][j], got[2][j]], kf.x[:, 0], rtol=1e-5, atol=1e-6)
        if i > 31 and settled_after is None and f.covariance is None:
            settled_after = i - 31
        if i == 31:
            assert f.covariance is not None
    assert settled_after is not None and settled_after < 100


def test_the_reference_then_replaces_the_last_updates_when_given():
    """Drives that step one period per SYNC: the sample spans 1 period while the reference moved
    on 2 rows; the reference input is then r_k - F(dt) r_(k-1), not r_k - F(dt) r_(k-2)."""
    f = JointStateFilter(DT, RAD_PER_COUNT, TUNING)
    f.reset((0.1, -0.2), (0.5, -0.3))
    r0 = (0.1, -0.2, 0.5, -0.3, 2.0, -1.0)
    f.update(0.1, -0.2, r0)
    x_before = [list(f.x[0]), list(f.x[1])]
    r1 = (0.1005, -0.2003, 0.502, -0.301, 1.9, -0.9)    # the row skipped
    r2 = (0.1010, -0.2006, 0.504, -0.302, 1.8, -0.8)
    z = (0.1006, -0.2004)
    got = f.update(z[0], z[1], r2, 1, r1)
    F = _F(DT)
    for j in range(2):
        pred = F @ np.array(x_before[j]) + np.array(r2[j::2]) - F @ np.array(r1[j::2])
        want = pred + np.array(f.gains[j]) * (z[j] - pred[0])
        np.testing.assert_allclose([got[0][j], got[1][j], got[2][j]], want, rtol=1e-11, atol=1e-14)
    f.forget_reference()                             # after a swap: no reference input at all
    x_before = [list(f.x[0]), list(f.x[1])]
    got = f.update(z[0], z[1], r2, 1, r1)
    for j in range(2):
        pred = F @ np.array(x_before[j])
        want = pred + np.array(f.gains[j]) * (z[j] - pred[0])
        np.testing.assert_allclose([got[0][j], got[1][j], got[2][j]], want, rtol=1e-11, atol=1e-14)
