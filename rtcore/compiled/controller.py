"""The computed-torque law (Eqs. 5, 13, 14), its reconfiguration (Eq. 27) and the clamp (Eq. 7).

    e   = q_r - q                                     (Eq. 15)
    tau = M(q) (q_r'' + kv e' + kp e - eta) + n(q, q')
    tau_cm = M(q) (kv e' + kp e)                      (Eq. 14)

n's Coulomb terms take their signs from the reference velocity (rtcore.control.controller).
"""

from __future__ import annotations

import math

from numba import float64 as f8
from numba import int64, types

from rtcore.compiled import kernel
from rtcore.compiled.dynamics import dynamics, solve2

ROW = types.UniTuple(f8, 6)


@kernel(types.UniTuple(f8, 8)(f8[::1], f8[::1], f8[::1], int64[::1], f8, f8, f8, f8, ROW, f8, f8))
def update(k, gains, model_out, clamp_counts, q2, q3, w2, w3, ref, eta2, eta3):
    """One control step. ``k`` the nominal model's constants (15,); ``gains`` (kp2, kp3, kv2, kv3,
    limit2, limit3); ``ref`` the trajectory row (q2, q3, q2', q3', q2'', q3''). Writes M(q) and n
    (M11, M12, M22, n2, n3) into ``model_out`` (5,) for the estimator's Eq. 24 and counts the
    clamps per joint. Returns (tau_cmd2, tau_cmd3, tau2, tau3, tau_cm2, tau_cm3, clamp_mask,
    finite): a non-finite command sends zero torque and finite 0."""
    r2, r3, rv2, rv3, ra2, ra3 = ref
    m11, m12, m22, n2, n3 = dynamics(k, q2, q3, w2, w3, rv2, rv3)
    model_out[0], model_out[1], model_out[2], model_out[3], model_out[4] = m11, m12, m22, n2, n3
    v2 = gains[2] * (rv2 - w2) + gains[0] * (r2 - q2)
    v3 = gains[3] * (rv3 - w3) + gains[1] * (r3 - q3)
    a2 = ra2 + v2 - eta2
    a3 = ra3 + v3 - eta3
    tau2 = m11 * a2 + m12 * a3 + n2
    tau3 = m12 * a2 + m22 * a3 + n3
    cm2, cm3 = m11 * v2 + m12 * v3, m12 * v2 + m22 * v3
    if not (math.isfinite(tau2) and math.isfinite(tau3)):
        return tau2, tau3, 0.0, 0.0, cm2, cm3, 0.0, 0.0
    lim2, lim3 = gains[4], gains[5]
    out2 = min(max(tau2, -lim2), lim2)
    out3 = min(max(tau3, -lim3), lim3)
    mask = 0
    if out2 != tau2:
        clamp_counts[0] += 1
        mask |= 1
    if out3 != tau3:
        clamp_counts[1] += 1
        mask |= 2
    return tau2, tau3, out2, out3, cm2, cm3, float(mask), 1.0


@kernel(types.UniTuple(f8, 2)(f8[::1], f8, f8))
def model_accel(model_out, tau2, tau3):
    """M^-1 (tau - n) at the state of the last ``update`` (its ``model_out``), rad/s^2."""
    return solve2(model_out[0], model_out[1], model_out[2], tau2 - model_out[3], tau3 - model_out[4])
