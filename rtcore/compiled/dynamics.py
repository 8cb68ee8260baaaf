"""Eq. 1 of joints 2-3 (M(q), n(q, q'), q'') and the plant's RK4 period, as kernels.

``k``: an arm's 15 constants in ``rtcore.sim_plant.model.ArmConstants``' order, float64 (15,)
(k11 k12 k22 ax ay g2x g2y g3x g3y b2 b3 cp2 cp3 cn2 cn3). With the COM offsets c in the
links' planes, mh = m3 a2 (c3x cos q3 - c3y sin q3), hn = m3 a2 (c3x sin q3 + c3y cos q3):

    M11 = k11 + 2 mh,  M12 = k12 + mh,  M22 = k22
    n2 = g2 + b2 q2' - hn q3' (2 q2' + q3') + coulomb2,  n3 = hn q2'^2 + g3 + b3 q3' + coulomb3

The plant's arm under faults (Eqs. 3-4 with beta at the current parameters): M and n are
linear in the constants, each affine in what a fault changes, so the arm at time t has the
constants (1 - sum_i gamma_i(t)) K_h + sum_i gamma_i(t) K_i (``blended``), K_i those of the
healthy arm with fault i's change alone.
"""

from __future__ import annotations

import math

from numba import float64 as f8
from numba import int64, types

from rtcore.compiled import inner, kernel

K = f8[::1]
KS = f8[:, ::1]


@kernel(types.UniTuple(f8, 5)(K, f8, f8, f8, f8, f8, f8))
def dynamics(k, q2, q3, qd2, qd3, vs2, vs3):
    """(M11, M12, M22, n2, n3) at (q, q'), the Coulomb terms' signs from (vs2, vs3)."""
    s3, k3 = math.sin(q3), math.cos(q3)
    mh = k[3] * k3 - k[4] * s3
    hn = k[3] * s3 + k[4] * k3
    q23 = q2 + q3
    g3 = k[7] * math.cos(q23) - k[8] * math.sin(q23)
    n2 = k[5] * math.cos(q2) - k[6] * math.sin(q2) + g3 + k[9] * qd2 - hn * qd3 * (qd2 + qd2 + qd3)
    n3 = hn * qd2 * qd2 + g3 + k[10] * qd3
    if vs2 > 0.0:
        n2 += k[11]
    elif vs2 < 0.0:
        n2 += k[13]
    if vs3 > 0.0:
        n3 += k[12]
    elif vs3 < 0.0:
        n3 += k[14]
    return k[0] + mh + mh, k[1] + mh, k[2], n2, n3


@inner
def solve2(m11, m12, m22, r2, r3):
    """M^-1 r for the symmetric 2x2 M = [[m11, m12], [m12, m22]], by the closed-form inverse."""
    det = m11 * m22 - m12 * m12
    return (m22 * r2 - m12 * r3) / det, (m11 * r3 - m12 * r2) / det


@kernel(types.UniTuple(f8, 2)(K, f8, f8, f8, f8, f8, f8))
def accel(k, q2, q3, qd2, qd3, tau2, tau3):
    """q'' = M^-1 (tau - n) with the physical friction (the Coulomb signs from q')."""
    m11, m12, m22, n2, n3 = dynamics(k, q2, q3, qd2, qd3, qd2, qd3)
    return solve2(m11, m12, m22, tau2 - n2, tau3 - n3)


@kernel(types.void(KS, f8[::1], f8[::1], f8, f8[::1]))
def blended(arms, fault_time_s, fault_tau_s, t_s, out):
    """The constants at ``t_s`` into ``out`` (15,): ``arms`` (1 + m, 15) the healthy arm's, then
    each fault's alone; gamma_i(t) = 0 before fault_time_s[i], then 1 (fault_tau_s[i] = 0,
    abrupt) or 1 - exp(-(t - T_i) / tau_i) (incipient, Eq. 4)."""
    m = fault_time_s.shape[0]
    total = 0.0
    for i in range(m):
        dt = t_s - fault_time_s[i]
        total += 0.0 if dt < 0.0 else (1.0 if fault_tau_s[i] == 0.0 else 1.0 - math.exp(-dt / fault_tau_s[i]))
    w0 = 1.0 - total
    for j in range(15):
        acc = 0.0
        for i in range(m):
            dt = t_s - fault_time_s[i]
            w = 0.0 if dt < 0.0 else (1.0 if fault_tau_s[i] == 0.0 else 1.0 - math.exp(-dt / fault_tau_s[i]))
            acc += w * arms[i + 1, j]
        out[j] = w0 * arms[0, j] + acc


@inner
def _arm_at(arms, fault_time_s, fault_tau_s, first_s, settled_s, t_s, work):
    """The constants the plant integrates at ``t_s``: the healthy arm's before the first fault,
    the all-faults arm's (``work[1]``) once every gamma is 1, else ``blended`` into ``work[0]``."""
    if t_s < first_s:
        return arms[0]
    if t_s >= settled_s:
        return work[1]
    blended(arms, fault_time_s, fault_tau_s, t_s, work[0])
    return work[0]


@kernel(types.UniTuple(f8, 2)(KS, f8[::1], f8[::1], f8, f8, f8[:, ::1], f8, f8, f8, f8, f8, f8, f8))
def accel_at(arms, fault_time_s, fault_tau_s, first_s, settled_s, work, t_s, q2, q3, qd2, qd3, tau2, tau3):
    """q'' of the plant's arm at ``t_s`` (``_arm_at``: every fault active then), the arguments as ``rk4``'s."""
    return accel(_arm_at(arms, fault_time_s, fault_tau_s, first_s, settled_s, t_s, work), q2, q3, qd2, qd3, tau2, tau3)


@kernel(types.UniTuple(f8, 4)(KS, f8[::1], f8[::1], f8, f8, f8[:, ::1], f8, f8, f8, f8, f8, f8, f8, f8, int64))
def rk4(arms, fault_time_s, fault_tau_s, first_s, settled_s, work, t, q2, q3, v2, v3, tau2, tau3, h, n):
    """n classical RK4 steps of size h from time t under constant torque; (q2, q3, v2, v3)
    after them. ``work`` (2, 15): row 0 scratch, row 1 the all-faults arm's constants
    (``blended`` at gamma = 1); without faults ``first_s`` is inf."""
    hh = 0.5 * h
    h6 = h / 6.0
    for _ in range(n):
        th = t + hh
        k = _arm_at(arms, fault_time_s, fault_tau_s, first_s, settled_s, t, work)
        k12, k13 = accel(k, q2, q3, v2, v3, tau2, tau3)
        p2, p3 = v2 + hh * k12, v3 + hh * k13
        k = _arm_at(arms, fault_time_s, fault_tau_s, first_s, settled_s, th, work)
        k22, k23 = accel(k, q2 + hh * v2, q3 + hh * v3, p2, p3, tau2, tau3)
        w2, w3 = v2 + hh * k22, v3 + hh * k23
        k32, k33 = accel(k, q2 + hh * p2, q3 + hh * p3, w2, w3, tau2, tau3)
        u2, u3 = v2 + h * k32, v3 + h * k33
        t += h
        k = _arm_at(arms, fault_time_s, fault_tau_s, first_s, settled_s, t, work)
        k42, k43 = accel(k, q2 + h * w2, q3 + h * w3, u2, u3, tau2, tau3)
        q2 += h6 * (v2 + 2.0 * p2 + 2.0 * w2 + u2)
        q3 += h6 * (v3 + 2.0 * p3 + 2.0 * w3 + u3)
        v2 += h6 * (k12 + 2.0 * k22 + 2.0 * k32 + k42)
        v3 += h6 * (k13 + 2.0 * k23 + 2.0 * k33 + k43)
    return q2, q3, v2, v3


@kernel(types.boolean(KS, f8[::1], f8[::1], f8, f8, f8[:, ::1], f8[::1], f8, f8, f8, int64, int64))
def period(arms, fault_time_s, fault_tau_s, first_s, settled_s, work, x, tau2, tau3, period_s, steps, switch_substeps):
    """One control period of the plant: ``x`` = (t, q2, q3, v2, v3) advanced in place by
    ``steps`` RK4 steps, the period redone in ``steps * switch_substeps`` when a velocity
    changes sign inside it (the Coulomb switch, where RK4 is first order). False when the
    state is no longer finite (then ``x`` is left as it was)."""
    t, q2, q3, v2, v3 = x[0], x[1], x[2], x[3], x[4]
    y2, y3, u2, u3 = rk4(arms, fault_time_s, fault_tau_s, first_s, settled_s, work,
                         t, q2, q3, v2, v3, tau2, tau3, period_s / steps, steps)
    if (u2 > 0.0) != (v2 > 0.0) or (u3 > 0.0) != (v3 > 0.0):
        m = steps * switch_substeps
        y2, y3, u2, u3 = rk4(arms, fault_time_s, fault_tau_s, first_s, settled_s, work,
                             t, q2, q3, v2, v3, tau2, tau3, period_s / m, m)
    if not (math.isfinite(y2) and math.isfinite(y3) and math.isfinite(u2) and math.isfinite(u3)):
        return False
    x[0], x[1], x[2], x[3], x[4] = t + period_s, y2, y3, u2, u3
    return True
