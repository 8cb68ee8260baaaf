"""Commissioning identification: the healthy robot's own dynamics from a trial run.

Rigid-body dynamics and friction of joints 2-3 are linear in 15 base parameters pi
(rtcore.sim_plant.model.BASE_PARAMETERS; the same combinations the controller's model
folds its constants into):

    tau = Y(q, q', q'') pi                      Y: shape (2, 15), ``regressor``

    tau2 = k11 q2'' + k12 q3'' + ax (c3 (2 q2'' + q3'') - s3 q3' (2 q2' + q3'))
           + ay (-s3 (2 q2'' + q3'') - c3 q3' (2 q2' + q3'))
           + g2x cos q2 - g2y sin q2 + g3x cos q23 - g3y sin q23 + b2 q2' + Coulomb2(sign q2')
    tau3 = k12 q2'' + k22 q3'' + ax (c3 q2'' + s3 q2'^2) + ay (-s3 q2'' + c3 q2'^2)
           + g3x cos q23 - g3y sin q23 + b3 q3' + Coulomb3(sign q3')

(c3, s3 = cos q3, sin q3; q23 = q2 + q3.) ``identify`` fits pi to a commissioning trial's
samples by weighted least squares with the nominal model as a Gaussian prior (Bayesian
ridge): a direction the trial does not excite stays at the nominal value instead of taking
the noise. Samples are prepared offline (``trial_samples``): the encoder angles and the
applied torques pass through the same zero-phase Savitzky-Golay filter (parallel
filtering: the filter's lag and smoothing act alike on both sides of the equation), which
also gives q' and q''; samples slower than ``min_speed_rad_s`` on a joint are left out of
that joint's equation (Coulomb friction switches there and the smoothing mixes both signs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

N_BASE = 15


def regressor(q, qd, qdd, vs=None) -> np.ndarray:
    """Y(q, q', q''), shape (N, 2, 15) for inputs of shape (N, 2) (or (2,): (1, 2, 15)).
    ``vs``: the velocities whose signs select the Coulomb columns (default q')."""
    q, qd, qdd = (np.atleast_2d(np.asarray(a, float)) for a in (q, qd, qdd))
    vs = qd if vs is None else np.atleast_2d(np.asarray(vs, float))
    q2, q3 = q[:, 0], q[:, 1]
    v2, v3 = qd[:, 0], qd[:, 1]
    a2, a3 = qdd[:, 0], qdd[:, 1]
    c3, s3 = np.cos(q3), np.sin(q3)
    c23, s23 = np.cos(q2 + q3), np.sin(q2 + q3)
    Y = np.zeros((len(q), 2, N_BASE))
    cor = v3 * (2.0 * v2 + v3)
    Y[:, 0, 0] = a2
    Y[:, 0, 1] = a3
    Y[:, 1, 1] = a2
    Y[:, 1, 2] = a3
    Y[:, 0, 3] = c3 * (2.0 * a2 + a3) - s3 * cor
    Y[:, 1, 3] = c3 * a2 + s3 * v2 * v2
    Y[:, 0, 4] = -s3 * (2.0 * a2 + a3) - c3 * cor
    Y[:, 1, 4] = -s3 * a2 + c3 * v2 * v2
    Y[:, 0, 5] = np.cos(q2)
    Y[:, 0, 6] = -np.sin(q2)
    Y[:, :, 7] = c23[:, None]
    Y[:, :, 8] = -s23[:, None]
    Y[:, 0, 9] = v2
    Y[:, 1, 10] = v3
    Y[:, 0, 11] = vs[:, 0] > 0.0
    Y[:, 1, 12] = vs[:, 1] > 0.0
    Y[:, 0, 13] = vs[:, 0] < 0.0
    Y[:, 1, 14] = vs[:, 1] < 0.0
    return Y


@dataclass(frozen=True)
class TrialSamples:
    """A trial's samples ready for the fit: arrays of shape (N, 2); ``use`` marks, per joint,
    the samples that enter that joint's equation."""

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    tau: np.ndarray
    use: np.ndarray


def trial_samples(q_meas_rad, tau_nm, period_s: float, *, window_s: float, min_speed_rad_s: float,
                  skip_s: float = 0.0) -> TrialSamples:
    """Smooth a trial's encoder angles and applied torques (arrays (N, 2)) with one zero-phase
    Savitzky-Golay filter (cubic, ``window_s`` wide), differentiate the angles twice, and drop
    the first ``skip_s`` and the filter's half window at both ends."""
    from scipy.signal import savgol_filter

    q_meas_rad = np.asarray(q_meas_rad, float)
    tau_nm = np.asarray(tau_nm, float)
    w = max(5, round(window_s / period_s) | 1)
    if len(q_meas_rad) < 3 * w:
        raise ValueError(f"a trial of {len(q_meas_rad)} samples is too short for a {w}-sample filter")
    kw = dict(window_length=w, polyorder=3, axis=0, mode="interp")
    q = savgol_filter(q_meas_rad, deriv=0, **kw)
    qd = savgol_filter(q_meas_rad, deriv=1, delta=period_s, **kw)
    qdd = savgol_filter(q_meas_rad, deriv=2, delta=period_s, **kw)
    tau = savgol_filter(tau_nm, deriv=0, **kw)
    keep = slice(max(w, round(skip_s / period_s)), len(q) - w)
    q, qd, qdd, tau = q[keep], qd[keep], qdd[keep], tau[keep]
    return TrialSamples(q, qd, qdd, tau, np.abs(qd) >= min_speed_rad_s)


@dataclass(frozen=True)
class Identification:
    """The fit: pi, its prior, the per-joint torque residual of the fit (rms, N m), the
    samples used per joint, and the rank the trial alone gave the regressor."""

    pi: np.ndarray
    prior: np.ndarray
    residual_rms_nm: tuple[float, float]
    samples: tuple[int, int]
    trial_rank: int

    def as_dict(self, names) -> dict:
        return {"base_parameters": dict(zip(names, self.pi.tolist())),
                "nominal": dict(zip(names, self.prior.tolist())),
                "residual_rms_nm": list(self.residual_rms_nm), "samples": list(self.samples),
                "trial_rank": self.trial_rank}


def identify(samples: TrialSamples, prior, *, prior_rel_std: float, prior_abs_std=1e-3) -> Identification:
    """Weighted least squares for pi with the Gaussian prior N(prior, diag(sigma^2)),
    sigma_i = prior_rel_std |prior_i| + prior_abs_std. Each joint's equation is weighted by
    the inverse variance of its own residual (two passes: unweighted, then weighted)."""
    prior = np.asarray(prior, float)
    Y = regressor(samples.q, samples.qd, samples.qdd)
    rows, taus = [], []
    for j in range(2):
        m = samples.use[:, j]
        rows.append(Y[m, j, :])
        taus.append(samples.tau[m, j])
    sigma = prior_rel_std * np.abs(prior) + prior_abs_std
    weights = (1.0, 1.0)
    pi = prior
    for _ in range(2):
        A = np.vstack([r / w for r, w in zip(rows, weights)] + [np.diag(1.0 / sigma)])
        b = np.concatenate([t / w for t, w in zip(taus, weights)] + [prior / sigma])
        pi = np.linalg.lstsq(A, b, rcond=None)[0]
        weights = tuple(max(float(np.sqrt(np.mean((t - r @ pi) ** 2))), 1e-9) for r, t in zip(rows, taus))
    rank = int(np.linalg.matrix_rank(np.vstack(rows)))
    return Identification(pi, prior, weights, (len(taus[0]), len(taus[1])), rank)


def excitation_trajectory(start_rad, rate_hz: float, period_s: float, periods: int, amplitude_rad):
    """The commissioning trial's reference: from rest at ``start_rad``, per joint
    q_j = start_j + sum_l A_jl (1 - cos(l w t)), w = 2 pi / period_s, harmonics l = (1, 2, 4)
    on joint 2 and (1, 3, 5) on joint 3 (distinct, so the joints' columns decorrelate); it
    ends at rest where it began. ``amplitude_rad``: ((A_21, A_22, A_24), (A_31, A_33, A_35))."""
    from rtcore.planning.trajectory import Trajectory

    t = np.arange(round(periods * period_s * rate_hz) + 1) / rate_hz
    w = 2.0 * np.pi / period_s
    q, qd, qdd = (np.zeros((len(t), 2)) for _ in range(3))
    for j, harmonics in enumerate(((1, 2, 4), (1, 3, 5))):
        q[:, j] = start_rad[j]
        for a, h in zip(amplitude_rad[j], harmonics):
            q[:, j] += a * (1.0 - np.cos(h * w * t))
            qd[:, j] += a * h * w * np.sin(h * w * t)
            qdd[:, j] += a * (h * w) ** 2 * np.cos(h * w * t)
    return Trajectory(rate_hz, q, qd, qdd, metadata={"kind": "excitation", "period_s": period_s,
                                                     "periods": periods})
