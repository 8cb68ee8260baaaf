"""The generalized momentum observer against an arm integrated here, with a known external
torque: its residual follows K/(s+K) (first order) or K^2/(s+K)^2 (second order) of it."""

import math

import numpy as np
import pytest
from rtcore.sim_plant.model import PumaArm

from rtcore.config import MomentumObserverConfig
from rtcore.control.momentum_observer import MomentumObserver

DT = 1e-3
K = 30.0


def _drive(obs, arm, tau_ext, n, *, qd0=(0.5, 0.4), tau=(0.0, 0.0), t_ext=0.2, vs_of=None, row_of=None):
    """Integrate the arm (RK4 at 100 kHz) under gravity-compensating torque plus ``tau`` and,
    from ``t_ext``, the external ``tau_ext``; step the observer every DT with the exact state
    and the torque the drives applied (without the external one). Returns (t, r, excess)."""
    q = np.array([0.1, 0.2])
    qd = np.array(qd0, float)
    out_t, out_r, out_e = [], [], []
    applied = (0.0, 0.0)                 # nothing applied before the first sample
    for k in range(n):
        t = k * DT
        vs = vs_of(t, qd) if vs_of else qd
        obs.step(tuple(q), tuple(qd), applied, t, 1, tuple(vs), row_of(k) if row_of else -1)
        out_t.append(t)
        out_r.append(obs.residual_nm)
        out_e.append(obs.excess_nm)
        applied = tuple(arm.gravity_torque(q) + np.asarray(tau))   # held over the next period
        ext = np.asarray(tau_ext) if t >= t_ext else np.zeros(2)
        h = DT / 100
        for _ in range(100):
            def f(x):  # called within this iteration only: the loop's applied and ext are the ones meant
                qq, vv = x[:2], x[2:]
                return np.concatenate([vv, arm.forward_dynamics(qq, vv, np.asarray(applied) + ext)])  # noqa: B023
            x = np.concatenate([q, qd])
            k1 = f(x); k2 = f(x + h / 2 * k1); k3 = f(x + h / 2 * k2); k4 = f(x + h * k3)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            q, qd = x[:2], x[2:]
    return np.array(out_t), np.array(out_r), np.array(out_e)


@pytest.fixture(scope="module")
def arm():
    return PumaArm.from_yaml()


@pytest.mark.parametrize("order", [1, 2])
def test_residual_is_the_filtered_external_torque(arm, order):
    cfg = MomentumObserverConfig(enabled=True, order=order, gain_1_s=K, arm_after_s=0.0, phase_baseline=False)
    obs = MomentumObserver(cfg, DT, arm)
    ext = (3.0, -1.5)
    # Accelerating one way from (0.5, 0.4) rad/s: no Coulomb reversal. The first sample's
    # Coulomb sign is unknown (from rest, as far as the observer knows): its transient has
    # decayed by 0.25 s.
    t, r, _ = _drive(obs, arm, ext, 500, tau=(25.0, 12.0), t_ext=0.3)
    before = t < 0.3
    assert np.abs(r[(t >= 0.25) & before]).max() < 0.02
    s = t[~before] - 0.3
    ideal = 1.0 - np.exp(-K * s) if order == 1 else 1.0 - np.exp(-K * s) * (1.0 + K * s)
    # One sample's delay (the observer sees the torque a period after it acts).
    ideal_late = np.interp(s - DT, s, ideal, left=0.0)
    for j in range(2):
        assert np.abs(r[~before, j] - ext[j] * ideal_late).max() < 0.03 * abs(ext[j]) + 0.02


def test_the_bound_covers_a_coulomb_reversal_the_reference_announces(arm):
    """Joint velocities pass through zero under the arm's real (sign-switching) friction; the
    reference velocity handed to the observer reverses a sample earlier (as the controller's
    friction compensation makes the real arm follow it). Without the bound's share the
    residual would show the friction jump; with it the excess stays at the noise-free floor."""
    cfg = MomentumObserverConfig(enabled=True, order=2, gain_1_s=K, arm_after_s=0.0, phase_baseline=False,
                                 ambiguous_samples=2, ambiguous_speed_rad_s=0.0)
    obs = MomentumObserver(cfg, DT, arm)
    # Decelerating from +0.05 rad/s: a constant torque below gravity compensation.
    _t, r, e = _drive(obs, arm, (0.0, 0.0), 300, qd0=(0.05, 0.05), tau=(-20.0, -10.0), t_ext=9.0,
                     vs_of=lambda t, qd: qd - 0.02 * np.sign(qd))
    assert np.abs(r).max() > 0.3            # the friction jump shows in r ...
    assert e.max() < 0.02                   # ... and the bound holds it


def test_per_row_baseline_removes_a_repeating_disturbance_and_keeps_a_new_one(arm):
    """A disturbance that repeats with the work cycle (rows of 100 samples) is learned and
    removed; a step external torque after arming still crosses."""
    cfg = MomentumObserverConfig(enabled=True, order=2, gain_1_s=K, arm_after_s=0.05, phase_baseline=True,
                                 baseline_s=0.3, threshold_nm=(9.0, 9.0), baseline_threshold_nm=(0.3, 0.3))
    obs = MomentumObserver(cfg, DT, arm)
    obs.set_work_cycle(100, 0)
    periodic = lambda k: 1.0 * math.sin(2 * math.pi * (k % 100) / 100)    # noqa: E731
    q, qd = (0.1, 0.2), (0.3, 0.3)
    alarm = None
    healthy = 0.0
    for k in range(900):
        t = k * DT
        # A kinematically frozen arm (q, qd constant) whose momentum balance misses
        # periodic(k) N m, then 1 N m more from 0.7 s: feed p' = 0 with tau = n - ext.
        _m11, _m12, _m22, n2, n3 = arm.dynamics_f(*q, *qd, *qd)
        ext = periodic(k) + (1.0 if t >= 0.7 else 0.0)
        mask = obs.step(q, qd, (n2 - ext, n3 - ext), t, 1, qd, k % 100)
        if mask and alarm is None:
            alarm = t
        if obs.baselined and t < 0.7:
            healthy = max(healthy, *obs.excess_nm)
    assert obs.baselined_at_s == pytest.approx(0.35, abs=0.002)
    assert obs.max_excess_nm[0] > 0.5          # the plain statistic carries the disturbance ...
    assert healthy < 0.1                       # ... the baselined one does not
    # The second-order step response reaches 0.3 of the 1 N m step at K t = 1.097: 36.6 ms.
    assert alarm == pytest.approx(0.7 + 1.097 / K, abs=0.003)
