"""The NN fault estimator's cycle (rtcore.control.estimator, Sec. IV, Eqs. 20-25) as kernels.

Per joint, the estimation model as a stable filter (Eqs. 22-24), advanced exactly for the input
b held over the sample's span (a = exp(-p dt)):

    w_k = a^n w_{k-1} + (1 - a^n) / p (p q'_{k-1} + M^-1 (tau - n) + beta_hat_{k-1}),  E = q' - w

the network (Eq. 20) h = sigma(W1 [x; 1]), beta_hat = W2 [h; 1], the adaptive law (Eq. 25) with
the dead zone and the projection onto ||theta|| <= R, then the detection statistic (E less its
healthy mean at this row of the work cycle, low-passed) against delta with the debounce.

``params`` (PARAMS,), ``state`` (STATE,): the layouts below. ``theta``: W1 (H, n_in + 1) then W2
(2, H + 1), row-major; ``base_sum`` (2, rows) and ``base_n`` (rows,) the per-row baseline (any
size while ``state[BASE_ON]`` is 0); ``xs`` (n_in + 1,), ``hs`` (H + 1,), ``back`` (H,) work arrays
whose last elements of xs and hs are 1 (the biases).
"""

from __future__ import annotations

import math

from numba import float64 as f8
from numba import int64, types

from rtcore.compiled import inner, kernel
from rtcore.compiled.controller import model_accel

ROW = types.UniTuple(f8, 6)
OUT = types.UniTuple(f8, 9)

# params
N_IN, HIDDEN, OFF, INV, POLE, A, C, ARM_AFTER, BASE_FROM, DEBOUNCE = 0, 1, 2, 10, 18, 19, 20, 21, 22, 23
DELTA, DELTA_PLAIN, JUDGE_PLAIN, LP, GAIN, DEAD_ZONE, RADIUS, INPUTS, SIGN_WIDTH, DT, BAND = (
    24, 26, 28, 29, 30, 33, 34, 35, 36, 37, 38)
PARAMS = 39
# state
W, W_ON, QD_PREV, BETA, RESID, DET, ALARM_T, ARMED_T, UNJUDGED, STREAK, T, LPF = (
    0, 2, 3, 5, 7, 9, 10, 11, 12, 13, 14, 15)
BASE_ON, BASE_COVERED, BASE_FIRST, BASE_TRAVERSED, MASK = 17, 18, 19, 20, 21
STATE = 22
LEARNING, ARMED, ALARM = 0.0, 1.0, 2.0
INPUT_MODES = ("q_qd", "q_qd_tau", "q_qd_sign", "q_qd_sign_acc")
# Arming after one whole traversal with rows still lacking a healthy mean is allowed while they
# are at most this share of the work cycle (rtcore.control.estimator.UNJUDGED_ROWS_MAX_FRACTION).
UNJUDGED_ROWS_MAX_FRACTION = 0.01


@inner
def _inputs(params, xs, q2, q3, qd2, qd3, ref, tau2, tau3):
    """The network's raw inputs (``EstimatorConfig.inputs``) into ``xs[:n_in]``: q, q' of joints 2
    and 3, then the delivered torque (``_tau``), or tanh(q_r' / w) (``_sign``: the reference's
    direction of motion, which Coulomb friction follows; the reference's, as the controller's
    friction term, because a measured velocity near zero flips with noise) and the reference
    acceleration q_r'' (``_acc``: an inertia change scales with it, so the learned fault carries
    over to another timing of the path). ``ref``: the trajectory row (q2, q3, q2', q3', q2'', q3'')."""
    mode = int(params[INPUTS])
    xs[0], xs[1], xs[2], xs[3] = q2, q3, qd2, qd3
    if mode == 1:
        xs[4], xs[5] = tau2, tau3
    elif mode >= 2:
        w = params[SIGN_WIDTH]
        xs[4], xs[5] = math.tanh(ref[2] / w), math.tanh(ref[3] / w)
        if mode == 3:
            xs[6], xs[7] = ref[4], ref[5]


@inner
def _forward(params, theta, xs, hs):
    """beta_hat at the raw inputs in ``xs[:n_in]`` (normalised in place): Eq. 20."""
    n_in, H = int(params[N_IN]), int(params[HIDDEN])
    for i in range(n_in):
        xs[i] = (xs[i] - params[OFF + i]) * params[INV + i]
    n1 = n_in + 1
    for i in range(H):
        z = 0.0
        for j in range(n1):
            z += theta[i * n1 + j] * xs[j]
        hs[i] = 1.0 / (1.0 + math.exp(-z))
    o = H * n1
    y2 = 0.0
    y3 = 0.0
    for j in range(H + 1):
        y2 += theta[o + j] * hs[j]
        y3 += theta[o + H + 1 + j] * hs[j]
    return y2, y3


@inner
def _adapt(params, state, theta, xs, hs, back, e2, e3, periods):
    """Eq. 25 integrated over the sample's span (E held), then the projection G."""
    dz = params[DEAD_ZONE]
    if abs(e2) < dz and abs(e3) < dz:
        return
    det = state[DET]
    if det == LEARNING and state[BASE_ON] != 0.0 and state[T] >= params[BASE_FROM]:
        det = ARMED     # the baseline is averaged with the network held still
    g = periods * params[DT] * params[GAIN + int(det)]
    if g == 0.0:
        return
    n_in, H = int(params[N_IN]), int(params[HIDDEN])
    n1, o = n_in + 1, H * (n_in + 1)
    ge2, ge3 = g * e2, g * e3
    # Hidden-layer term first: it uses W2 before this step's change (one gradient, Eq. 25).
    for i in range(H):
        back[i] = (ge2 * theta[o + i] + ge3 * theta[o + H + 1 + i]) * ((1.0 - hs[i]) * hs[i])
    for i in range(H):
        for j in range(n1):
            theta[i * n1 + j] += back[i] * xs[j]
    for j in range(H + 1):
        theta[o + j] += ge2 * hs[j]
        theta[o + H + 1 + j] += ge3 * hs[j]
    ss = 0.0
    for i in range(theta.shape[0]):
        ss += theta[i] * theta[i]
    norm = math.sqrt(ss)
    if norm > params[RADIUS]:
        scale = params[RADIUS] / norm
        for i in range(theta.shape[0]):
            theta[i] *= scale


@inner
def _baseline_complete(params, state, base_n):
    if state[BASE_ON] == 0.0:
        return True
    rows = base_n.shape[0]
    first = int(state[BASE_FIRST])
    missing = rows - first - int(state[BASE_COVERED])
    return missing == 0 or (state[T] >= state[BASE_TRAVERSED]
                            and missing <= UNJUDGED_ROWS_MAX_FRACTION * (rows - first))


@inner
def _step(params, state, theta, base_sum, base_n, xs, hs, back, qd2, qd3, am2, am3, t_s, row, periods, on_ref):
    state[T] = t_s
    if state[W_ON] == 0.0:
        state[W], state[W + 1], state[W_ON] = qd2, qd3, 1.0          # omega(0) = q'(0)
    else:
        # b of Eq. 24 at the previous sample, held over the span.
        p = params[POLE]
        a, c = params[A], params[C]
        if periods != 1:
            a = a ** float(periods)
            c = (1.0 - a) / p
        state[W] = a * state[W] + c * (p * state[QD_PREV] + am2 + state[BETA])
        state[W + 1] = a * state[W + 1] + c * (p * state[QD_PREV + 1] + am3 + state[BETA + 1])
    e2, e3 = qd2 - state[W], qd3 - state[W + 1]
    bh2, bh3 = _forward(params, theta, xs, hs)
    _adapt(params, state, theta, xs, hs, back, e2, e3, periods)
    state[BETA], state[BETA + 1] = bh2, bh3
    state[RESID], state[RESID + 1] = e2, e3
    state[QD_PREV], state[QD_PREV + 1] = qd2, qd3
    det = state[DET]
    if det == LEARNING and t_s >= params[ARM_AFTER] and _baseline_complete(params, state, base_n):
        det = state[DET] = ARMED
        state[ARMED_T] = t_s
        if state[BASE_ON] != 0.0:
            state[UNJUDGED] = base_n.shape[0] - state[BASE_FIRST] - state[BASE_COVERED]
        state[LPF], state[LPF + 1] = 0.0, 0.0   # the low-pass starts on the baselined statistic
    d2, d3 = e2, e3
    judged = True
    base_on = state[BASE_ON] != 0.0
    if base_on and 0 <= row < base_n.shape[0]:
        n = base_n[row]
        if det == LEARNING:
            if t_s >= params[BASE_FROM]:
                base_sum[0, row] += e2
                base_sum[1, row] += e3
                base_n[row] = n + 1
                if n == 0 and row >= state[BASE_FIRST]:
                    state[BASE_COVERED] += 1.0
        elif n > 0 and on_ref:
            d2 -= base_sum[0, row] / n
            d3 -= base_sum[1, row] / n
        else:
            judged = False              # no healthy mean here, or the arm is off the reference
    if not base_on and params[JUDGE_PLAIN] == 0.0:
        judged = False                  # no baseline here: the plain statistic is not judged
    f2, f3 = state[LPF], state[LPF + 1]
    if judged:
        lp = params[LP]                 # per sample, not per period
        f2, f3 = lp * f2 + (1.0 - lp) * d2, lp * f3 + (1.0 - lp) * d3
        state[LPF], state[LPF + 1] = f2, f3
    dl = DELTA if base_on else DELTA_PLAIN
    mask = (1 if abs(f2) >= params[dl] else 0) | (2 if abs(f3) >= params[dl + 1] else 0)
    if det == ARMED and judged:         # an unjudged sample moves neither statistic nor streak
        state[STREAK] = state[STREAK] + 1.0 if mask else 0.0
        if state[STREAK] >= params[DEBOUNCE]:
            det = state[DET] = ALARM
            state[ALARM_T] = t_s
    state[MASK] = mask
    return e2, e3, bh2, bh3, f2, f3, float(mask), det, state[ALARM_T]


@kernel(OUT(f8[::1], f8[::1], f8[::1], f8[:, ::1], int64[::1], f8[::1], f8[::1], f8[::1],
            f8, f8, f8, f8, f8, int64, int64, types.boolean))
def step(params, state, theta, base_sum, base_n, xs, hs, back, qd2, qd3, am2, am3, t_s, row, periods, on_ref):
    """One sample from the raw network inputs in ``xs[:n_in]`` and the nominal model's
    acceleration (am2, am3) at the last sample under the torque applied since. Returns
    (E2, E3, beta_hat2, beta_hat3, Edet2, Edet3, over-threshold mask, detection state, alarm
    time or nan)."""
    return _step(params, state, theta, base_sum, base_n, xs, hs, back, qd2, qd3, am2, am3, t_s, row, periods, on_ref)


@kernel(OUT(f8[::1], f8[::1], f8[::1], f8[:, ::1], int64[::1], f8[::1], f8[::1], f8[::1], f8[::1],
            f8, f8, f8, f8, ROW, f8, f8, f8, int64, int64))
def cycle(params, state, theta, base_sum, base_n, xs, hs, back, model_out,
          q2, q3, qd2, qd3, ref, tau2, tau3, t_s, row, periods):
    """The loop's detect step: the network's inputs from (q, q', the reference row, the delivered
    torque), Eq. 24's model acceleration from the controller's M and n of the last cycle
    (``model_out``, rtcore.compiled.controller.update), the velocity band, then ``step``."""
    _inputs(params, xs, q2, q3, qd2, qd3, ref, tau2, tau3)
    am2, am3 = model_accel(model_out, tau2, tau3)
    band = params[BAND]
    on_ref = math.isnan(band) or (abs(qd2 - ref[2]) <= band and abs(qd3 - ref[3]) <= band)   # nan: no band
    return _step(params, state, theta, base_sum, base_n, xs, hs, back, qd2, qd3, am2, am3, t_s, row, periods, on_ref)


@kernel(types.UniTuple(f8, 2)(f8[::1], f8[::1], f8[::1], f8[::1], f8, f8, f8, f8, ROW, f8, f8))
def output_at_state(params, theta, xs, hs, q2, q3, qd2, qd3, ref, tau2, tau3):
    """beta_hat at a state, the inputs formed as in ``cycle``; no adaptation."""
    _inputs(params, xs, q2, q3, qd2, qd3, ref, tau2, tau3)
    return _forward(params, theta, xs, hs)


@kernel(types.UniTuple(f8, 2)(f8[::1], f8[::1], f8[::1], f8[::1]))
def forward(params, theta, xs, hs):
    """beta_hat at the raw inputs in ``xs[:n_in]`` (eta(q, q'; theta) of Eq. 26), no adaptation."""
    return _forward(params, theta, xs, hs)


@kernel(types.void(f8[::1], f8[::1], f8[::1], f8[::1], f8[::1], f8[::1], f8, f8, int64))
def adapt(params, state, theta, xs, hs, back, e2, e3, periods):
    """Eq. 25 alone, at the inputs and hidden layer of the last forward pass."""
    _adapt(params, state, theta, xs, hs, back, e2, e3, periods)
