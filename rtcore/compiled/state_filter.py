"""The loop's encoder Kalman filter step (rtcore.control.state_filter): constant acceleration
(white jerk) per joint, the reference as known input, the steady-state gain, and a late
sample's own gain (its covariance propagated) until the gain is steady again.

``params`` (28,): gains (k0 k1 k2 of joint 2, of joint 3), the steady-state covariances (6 upper
elements p00 p01 p02 p11 p12 p22 per joint), the measurement variances (2), the jerk PSD, the
settled tolerances (6, per gain), the period dt.
``state`` (28,): x (q q' q'' of joint 2, of joint 3), the covariances while not steady (12),
covariance-in-use flag, the last reference row (6), last-reference flag, initialised flag.
"""

from __future__ import annotations

from numba import float64 as f8
from numba import int64, types

from rtcore.compiled import inner, kernel

ROW = types.UniTuple(f8, 6)
GAINS, P_STEADY, NOISE, PSD, TOL, DT = 0, 6, 18, 20, 21, 27
X, COV, COV_ON, REF, REF_ON, INIT = 0, 6, 18, 19, 25, 26
PARAMS, STATE = 28, 28


@inner
def _covariance_step(P, i0, t, jerk_psd, noise_var, gains, g0):
    """One Kalman step of the covariance ``P[i0:i0+6]`` (p00 p01 p02 p11 p12 p22) of the
    white-jerk model over a span t: predict (F(t) P F(t)^T + Q(t), Q as filterpy's
    ``Q_continuous_white_noise``) and update with H = [1 0 0], variance ``noise_var``; the gain
    into ``gains[g0:g0+3]``, P updated in place."""
    a, b, c, d, e, f = P[i0], P[i0 + 1], P[i0 + 2], P[i0 + 3], P[i0 + 4], P[i0 + 5]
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
    gains[g0], gains[g0 + 1], gains[g0 + 2] = k0, k1, k2
    P[i0], P[i0 + 1], P[i0 + 2] = A - k0 * A, B - k0 * B, C - k0 * C
    P[i0 + 3], P[i0 + 4], P[i0 + 5] = D - k1 * B, E - k1 * C, F - k2 * C


@kernel(types.UniTuple(f8, 6)(f8[::1], f8[::1], f8[::1], f8, f8, ROW, types.boolean, int64, ROW, types.boolean))
def update(params, state, gains, z2, z3, ref, have_ref, periods, ref_then, have_then):
    """One predict + update from the encoder angles (z2, z3); returns (q2, q3, q2', q3', q2'', q3'').
    ``ref``: the reference row at this sample (``have_ref`` False: none); ``periods``: sampling
    periods since the last update; ``ref_then``: the reference ``periods`` before this sample
    when it is not the last update's (``have_then``). ``gains`` (6,): scratch for a late sample's gains."""
    if state[INIT] == 0.0:
        state[X], state[X + 1], state[X + 2] = z2, 0.0, 0.0
        state[X + 3], state[X + 4], state[X + 5] = z3, 0.0, 0.0
        state[INIT], state[REF_ON], state[COV_ON] = 1.0, 0.0, 0.0
    dt = periods * params[DT]
    half = 0.5 * dt * dt
    p2 = state[0] + dt * state[1] + half * state[2]
    v2 = state[1] + dt * state[2]
    a2 = state[2]
    p3 = state[3] + dt * state[4] + half * state[5]
    v3 = state[4] + dt * state[5]
    a3 = state[5]
    have_prev = state[REF_ON] != 0.0
    if have_prev:
        if have_then:       # (no reference input after a swap: have_prev is False then)
            rp0, rp1, rp2, rp3, rp4, rp5 = ref_then
        else:
            rp0, rp1, rp2, rp3, rp4, rp5 = (state[REF], state[REF + 1], state[REF + 2],
                                            state[REF + 3], state[REF + 4], state[REF + 5])
        if have_ref:
            # x_pred += r_k - F r_{k-1}, per joint (columns: q2 q3 qd2 qd3 qdd2 qdd3).
            p2 += ref[0] - (rp0 + dt * rp2 + half * rp4)
            v2 += ref[2] - (rp2 + dt * rp4)
            a2 += ref[4] - rp4
            p3 += ref[1] - (rp1 + dt * rp3 + half * rp5)
            v3 += ref[3] - (rp3 + dt * rp5)
            a3 += ref[5] - rp5
    if have_ref:
        for i in range(6):
            state[REF + i] = ref[i]
        state[REF_ON] = 1.0
    else:
        state[REF_ON] = 0.0
    if periods == 1 and state[COV_ON] == 0.0:
        k0, k1, k2, l0, l1, l2 = (params[0], params[1], params[2], params[3], params[4], params[5])
    else:
        # A late sample's gains: the covariance from the steady state (or where the last span
        # left it), until the gains are back within the tolerance of the steady ones.
        if state[COV_ON] == 0.0:
            for i in range(12):
                state[COV + i] = params[P_STEADY + i]
        _covariance_step(state, COV, dt, params[PSD], params[NOISE], gains, 0)
        _covariance_step(state, COV + 6, dt, params[PSD], params[NOISE + 1], gains, 3)
        settled = True
        for i in range(6):
            if abs(gains[i] - params[GAINS + i]) > params[TOL + i]:
                settled = False
                break
        state[COV_ON] = 0.0 if settled else 1.0
        k0, k1, k2, l0, l1, l2 = gains[0], gains[1], gains[2], gains[3], gains[4], gains[5]
    y2, y3 = z2 - p2, z3 - p3
    q2, w2, b2 = p2 + k0 * y2, v2 + k1 * y2, a2 + k2 * y2
    q3, w3, b3 = p3 + l0 * y3, v3 + l1 * y3, a3 + l2 * y3
    state[0], state[1], state[2], state[3], state[4], state[5] = q2, w2, b2, q3, w3, b3
    return q2, q3, w2, w3, b2, b3
