"""The loop's joint state filter: its gain against the Riccati equation solved by scipy, its
float hot path against filterpy's matrix filter, and a late sample spanning several periods."""

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise
from scipy.linalg import solve_discrete_are

from rtcore.filters import JointStateFilter, KalmanTuning, kinematic_filter, steady_state_gain

DT = 1e-3
RAD_PER_COUNT = (2 * np.pi / 40000, 2 * np.pi / 30000)
TUNING = KalmanTuning(jerk_psd=50.0)


def _F(dt):
    return np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])


def test_steady_state_gain_solves_the_discrete_riccati_equation():
    """An independent oracle: scipy's DARE solution for the same model gives the same K."""
    r = RAD_PER_COUNT[0]
    F, H = _F(DT), np.array([[1.0, 0.0, 0.0]])
    Q = Q_continuous_white_noise(dim=3, dt=DT, spectral_density=TUNING.jerk_psd)
    R = np.array([[(TUNING.measurement_std_counts * r) ** 2]])
    P = solve_discrete_are(F.T, H.T, Q, R)            # the a-priori covariance of the filter
    K = P @ H.T / (H @ P @ H.T + R)
    np.testing.assert_allclose(steady_state_gain(DT, r, TUNING), K[:, 0], rtol=1e-6)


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
    power as the oracle), then the one-period steady-state gain."""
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
        want = pred + np.array(f.gains[j]) * (z[j] - pred[0])
        np.testing.assert_allclose([got[0][j], got[1][j], got[2][j]], want, rtol=1e-11, atol=1e-14)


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
