"""The NN fault estimator against its equations (Eqs. 20-25)."""

import dataclasses
import math

import numpy as np
import pytest

from rtcore.config import EstimatorConfig
from rtcore.control.estimator import Detection, NNFaultEstimator

DT = 1e-3


def _cfg(**kw):
    base = dict(arm_after_s=0.0, threshold_rad_s=(1e9, 1e9), filter_pole=5.0, learning_rate=10.0)
    base.update(kw)
    return dataclasses.replace(EstimatorConfig(), **base)


def _drive(est, beta, steps, accel_model=(0.3, -0.2), x=(0.1, 0.2, 0.5, -0.4)):
    """Feed the estimator a robot whose true acceleration is the model's plus beta (Eq. 3)."""
    qd = np.array([0.5, -0.4])
    outs = []
    for k in range(steps):
        outs.append(est.step(tuple(qd), x, accel_model, k * DT))
        qd = qd + DT * (np.asarray(accel_model) + np.asarray(beta))
    return outs


def test_network_starts_at_zero_output():
    est = NNFaultEstimator(_cfg(), DT)
    assert est.output_at((0.3, -0.1, 1.0, 2.0)) == (0.0, 0.0)       # Eq. 21
    assert est.theta_norm <= est.cfg.projection_radius


def test_frozen_network_residual_follows_the_filter():
    # A dead zone larger than any residual freezes theta: beta_hat stays 0, and Eq. 22-24
    # predict E_k for a constant beta in closed form (the discrete filter, exact ZOH).
    p = 4.0
    est = NNFaultEstimator(_cfg(filter_pole=p, dead_zone_rad_s=1e6), DT)
    beta = np.array([1.5, -0.7])
    outs = _drive(est, beta, 2000)
    E = np.array([o.residual_rad_s for o in outs])
    a = math.exp(-p * DT)
    c = (1 - a) / p
    # E_k = q'_k - w_k with q'_k - q'_{k-1} = dt (am + beta), w_k = a w_{k-1} + c (p q'_{k-1} + am)
    # gives E_k = a E_{k-1} + (dt - c) am + dt beta + (1 - a - c p) q'_{k-1}, and 1 - a - c p = 0.
    am = np.array([0.3, -0.2])
    pred = np.zeros(2)
    for k in range(1, 2000):
        pred = a * pred + (DT - c) * am + DT * beta
        np.testing.assert_allclose(E[k], pred, rtol=1e-9, atol=1e-12)
    # ... and converges to beta / p (the filter's DC gain) up to the O(dt) hold term.
    np.testing.assert_allclose(E[-1], beta / p, rtol=2e-3, atol=1e-3)
    assert est.beta_hat == (0.0, 0.0)


def test_adaptation_learns_a_constant_fault():
    est = NNFaultEstimator(_cfg(filter_pole=20.0, learning_rate=50.0), DT)
    beta = (0.8, -0.5)
    outs = _drive(est, beta, 6000)
    np.testing.assert_allclose(outs[-1].beta_hat_rad_s2, beta, atol=0.02)
    assert max(abs(e) for e in outs[-1].residual_rad_s) < 2e-3


def test_gradient_matches_finite_differences():
    est = NNFaultEstimator(_cfg(), DT)
    rng = np.random.default_rng(1)
    est.theta[:] = rng.normal(0, 0.3, est.theta.size)
    x = (0.2, 0.1, -0.5, 1.2)
    Z = est.gradient(x)
    h = 1e-6
    for i in rng.choice(est.theta.size, 60, replace=False):
        old = est.theta[i]
        est.theta[i] = old + h
        up = np.array(est.output_at(x))
        est.theta[i] = old - h
        dn = np.array(est.output_at(x))
        est.theta[i] = old
        np.testing.assert_allclose(Z[:, i], (up - dn) / (2 * h), rtol=1e-5, atol=1e-8)


@pytest.mark.parametrize("periods", [1, 4])
def test_adaptation_step_is_gamma_z_transpose_e(periods):
    """Eq. 25, theta += Gamma dt Z^T E; over a sample spanning n periods (E held) n dt."""
    est = NNFaultEstimator(_cfg(learning_rate=3.0), DT)
    rng = np.random.default_rng(2)
    est.theta[:] = rng.normal(0, 0.1, est.theta.size)
    x = (0.1, -0.3, 0.7, 0.2)
    Z = est.gradient(x)
    before = est.theta.copy()
    est._forward(np.asarray(x))
    est._adapt(0.02, -0.01, periods)
    np.testing.assert_allclose(est.theta - before, periods * DT * 3.0 * Z.T @ np.array([0.02, -0.01]),
                               rtol=1e-9)


def test_projection_keeps_theta_in_the_ball():
    est = NNFaultEstimator(_cfg(learning_rate=1e4, projection_radius=3.0), DT)
    for o in _drive(est, (500.0, -300.0), 500):
        assert est.theta_norm <= 3.0 + 1e-9


def test_dead_zone_stops_drift_on_noise():
    est = NNFaultEstimator(_cfg(dead_zone_rad_s=0.05), DT)
    theta0 = est.theta.copy()
    rng = np.random.default_rng(3)
    for k in range(2000):
        qd = tuple(0.004 * rng.standard_normal(2))
        est.step(qd, (0.0, 0.0, *qd), (0.0, 0.0), k * DT)
    assert np.array_equal(est.theta, theta0)


def test_detection_arms_debounces_and_latches():
    est = NNFaultEstimator(_cfg(arm_after_s=0.1, threshold_rad_s=(0.01, 0.01), debounce_cycles=3,
                                dead_zone_rad_s=1e6), DT)
    outs = _drive(est, (5.0, 0.0), 300)
    states = [o.state for o in outs]
    assert states[0] is Detection.LEARNING
    first_over = next(k for k, o in enumerate(outs) if o.over_threshold_mask)
    armed_at = next(k for k, s in enumerate(states) if s is not Detection.LEARNING)
    alarm_at = next(k for k, s in enumerate(states) if s is Detection.ALARM)
    assert first_over < armed_at                       # over threshold while learning: no alarm
    assert alarm_at == armed_at + 2                    # three cycles in a row once armed
    assert outs[alarm_at].alarm_time_s == pytest.approx(alarm_at * DT)
    assert all(s is Detection.ALARM for s in states[alarm_at:])


def test_config_checks_input_lengths():
    from rtcore.config import ConfigError, parse

    with pytest.raises(ConfigError, match="input_scale: needs 6 values"):
        parse(EstimatorConfig, {"inputs": "q_qd_tau", "input_offset": [0] * 6, "input_scale": [1] * 4},
              file="x.yaml", key="estimator")


@pytest.mark.parametrize("periods", [2, 3, 7])
def test_a_step_over_several_periods_is_that_many_steps_with_b_held(periods):
    """After a missed deadline the drives held the torque: Eq. 24's filter over n periods with
    b held is w <- a^n w + (1 - a^n) / p b, the one-period recurrence applied n times; the
    detection low-pass takes the late sample as one sample."""
    p = 6.0
    est = NNFaultEstimator(_cfg(filter_pole=p, dead_zone_rad_s=1e6, detection_filter_s=0.01), DT)
    est.step((0.2, -0.1), (0.1, 0.2, 0.2, -0.1), (0.0, 0.0), 0.0)
    # Non-zero where a zero would hide a wrong term: the low-pass's state and beta_hat in b.
    est.residual_lp, est.beta_hat = (0.004, -0.003), (0.7, -0.4)
    w0, lp0, bp = list(est.w), est.residual_lp, est.beta_hat
    qd_prev, am = (0.2, -0.1), (0.4, -0.3)
    qd_now = (0.25, -0.12)
    out = est.step(qd_now, (0.1, 0.2, 0.25, -0.12), am, periods * DT, periods=periods)
    a, c = math.exp(-p * DT), (1 - math.exp(-p * DT)) / p
    want = list(w0)
    for _ in range(periods):                 # the one-period recurrence, b held
        want = [a * want[j] + c * (p * qd_prev[j] + am[j] + bp[j]) for j in range(2)]
    np.testing.assert_allclose(est.w, want, rtol=1e-12)
    e = [qd_now[j] - want[j] for j in range(2)]
    np.testing.assert_allclose(out.residual_rad_s, e, rtol=1e-12)
    lp = math.exp(-DT / 0.01)                # the detection low-pass: one sample's weight
    np.testing.assert_allclose(est.residual_lp, [lp * lp0[j] + (1 - lp) * e[j] for j in range(2)],
                               rtol=1e-12)


def _baseline_run(skipped_rows, *, rows=400, first=1, traversals=3, **cfg):
    """An estimator on a work cycle of ``rows`` rows (``first`` .. rows - 1 repeating), fed one
    sample per period along it; the rows in ``skipped_rows`` are skipped in the first traversal,
    as a missed deadline skips them. Returns the estimator and the (k, row) it was fed."""
    kw = dict(arm_after_s=0.005, baseline_from_s=0.002, detection_filter_s=0.01,
              dead_zone_rad_s=1e6, threshold_rad_s=(1e9, 1e9))
    kw.update(cfg)
    est = NNFaultEstimator(_cfg(**kw), DT)
    est.set_work_cycle(rows, first)
    fed = []
    k = 0
    while k < first + traversals * (rows - first):
        row = k if k < first else first + (k - first) % (rows - first)
        if not (k < rows and row in skipped_rows):
            est.step((0.1, 0.2), (0.1, 0.2, 0.1, 0.2), (0.0, 0.0), k * DT, row,
                     periods=k - fed[-1][0] if fed else 1)
            fed.append((k, row))
        k += 1
    return est, fed


def test_arming_waits_for_every_row_or_one_whole_traversal():
    """Every row seen: armed then, as always. A few rows (at most 1 %) skipped in the first
    traversal: armed at the end of the first whole traversal since the baseline began (not a
    traversal later, when the next missed deadlines would have skipped other rows), the
    skipped rows counted. More skipped: it waits until no more than 1 % are missing."""
    est, _ = _baseline_run(set())
    # The baseline starts at 2 ms (row 2); row 1 comes round again at k = 400: armed the sample after.
    assert est.armed_at_s == pytest.approx(0.401) and est.rows_without_baseline == 0
    est, _ = _baseline_run({12, 13, 30})
    # One whole traversal of rows 1 .. 399 from 2 ms, and a period: 2 + 399 + 1 ms.
    assert est.armed_at_s == pytest.approx(0.402) and est.rows_without_baseline == 3
    assert est._base_n[12] == est._base_n[13] == est._base_n[30] == 0
    est, _ = _baseline_run(set(range(100, 110)))          # 10 of 399 rows: over 1 %
    # Rows 100 .. 106 come round at k = 499 .. 505; then 3 are missing (<= 3.99): armed at k = 506.
    assert est.armed_at_s == pytest.approx(0.506) and est.rows_without_baseline == 3


def test_a_row_without_a_healthy_mean_is_not_judged():
    """Armed with rows 12 and 30 unbaselined: a sample on them leaves the detection statistic
    and the debounce streak where they were; a sample on a baselined row moves them."""
    est, fed = _baseline_run({12, 30}, traversals=2, threshold_rad_s=(0.001, 0.001), debounce_cycles=5)
    assert est.state is Detection.ARMED
    est.residual_lp, est._streak = (0.003, -0.002), 1     # over the threshold, one in a row
    k = fed[-1][0] + 1
    for row, moves in ((12, False), (13, True), (30, False)):
        before, streak = est.residual_lp, est._streak
        est.w = [0.05, 0.3]                       # a residual E far from the row's mean
        est.step((0.1, 0.2), (0.1, 0.2, 0.1, 0.2), (0.0, 0.0), k * DT, row)
        assert (est.residual_lp != before) is moves, row
        assert est._streak == (streak + 1 if moves else streak), row
        k += 1
    assert est.state is Detection.ARMED


def test_an_estimator_armed_from_the_start_keeps_no_baseline():
    """arm_after_s 0 (armed at once) with a work cycle: no baseline to learn before judging, so
    none is kept, and every sample is judged on E."""
    est = NNFaultEstimator(_cfg(arm_after_s=0.0, detection_filter_s=0.01), DT)
    est.set_work_cycle(400, 1)
    assert est._base_n is None
    est.step((0.1, 0.2), (0.1, 0.2, 0.1, 0.2), (0.0, 0.0), 0.0, 5)
    est.w = [0.05, 0.3]
    est.step((0.1, 0.2), (0.1, 0.2, 0.1, 0.2), (0.0, 0.0), DT, 6)
    assert est.residual_lp != (0.0, 0.0)
