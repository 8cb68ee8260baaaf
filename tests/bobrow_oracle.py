"""An independent time-optimal path timing, for testing rtcore.planning (no toppra, no planner code).

Bobrow-style integration in the s-s' plane on a fine uniform grid, with x = s'^2:

* the torque along the path is taken from the model's inverse dynamics alone,
  tau(s, s', s'') = ID(f, f' s', f'' s'^2) + M(f) f' s''; ID at s' = 1, 2, 3 gives the
  exact split b s'^2 + v s' + K (v: viscous, K: gravity and Coulomb for s' > 0), so the
  admissible s'' at (s, s') treats viscous friction exactly (the sqrt(x) term);
* backward pass: from rest at s = 1, the largest x at each grid point from which the
  minimum-acceleration step still lands at or below the next point's bound (found by
  bisection on x, so every accepted state is admissible);
* forward pass: from rest at s = 0, the maximum-acceleration step, capped by the
  backward bound;
* duration: sum of 2 ds / (s'_i + s'_(i+1)) (constant s'' per step).

First order in the grid step: the duration converges from above (N = 10000 is within
about 0.05 % of the limit on the paper's path).
"""

from __future__ import annotations

import math

import numpy as np


def path_torque_terms(path, model, s):
    """(a, b, v, K) at path points s, each a list of (joint 2, joint 3) tuples."""
    f, fd, fdd = path.eval(s), path.d(s), path.dd(s)
    a, b, v, k = [], [], [], []
    for q, d, dd in zip(f, fd, fdd):
        a.append(tuple(model.mass_matrix(q) @ d))
        t1, t2, t3 = (np.asarray(model.inverse_dynamics(q, m * d, m * m * dd)) for m in (1.0, 2.0, 3.0))
        bb = (t3 - 2.0 * t2 + t1) / 2.0
        vv = t2 - t1 - 3.0 * bb
        b.append(tuple(bb))
        v.append(tuple(vv))
        k.append(tuple(t1 - bb - vv))
    return a, b, v, k


def bobrow_time(path, model, limit_nm, n: int = 10000, bisections: int = 45, x_cap: float = 1.0e4):
    """Time-optimal rest-to-rest duration of ``path`` under |tau_j| <= limit_nm[j], s; and s' (n+1,)."""
    lo = (-float(limit_nm[0]), -float(limit_nm[1]))
    hi = (float(limit_nm[0]), float(limit_nm[1]))
    s = np.linspace(0.0, 1.0, n + 1)
    ds = 1.0 / n
    A, B, V, K = path_torque_terms(path, model, s)

    def accel_range(i, x):
        r = math.sqrt(x)
        ulo, uhi = -math.inf, math.inf
        for j in (0, 1):
            h = B[i][j] * x + V[i][j] * r + K[i][j]
            aj = A[i][j]
            if abs(aj) < 1e-12:
                if h < lo[j] or h > hi[j]:
                    return math.inf, -math.inf
                continue
            u1, u2 = (lo[j] - h) / aj, (hi[j] - h) / aj
            if aj < 0.0:
                u1, u2 = u2, u1
            ulo, uhi = max(ulo, u1), min(uhi, u2)
        return ulo, uhi

    def admissible(i, x, x_next_max):
        ulo, uhi = accel_range(i, x)
        return max(ulo, -x / (2.0 * ds)) <= min(uhi, (x_next_max - x) / (2.0 * ds))

    xb = [0.0] * (n + 1)
    for i in range(n - 1, -1, -1):
        if not admissible(i, 0.0, xb[i + 1]):
            raise ValueError(f"oracle: not traversable at s = {s[i]:.5f}")
        if admissible(i, x_cap, xb[i + 1]):
            xb[i] = x_cap
            continue
        a, b = 0.0, x_cap
        for _ in range(bisections):
            m = 0.5 * (a + b)
            if admissible(i, m, xb[i + 1]):
                a = m
            else:
                b = m
        xb[i] = a
    xf = [0.0] * (n + 1)
    for i in range(n):
        _, uhi = accel_range(i, xf[i])
        xf[i + 1] = max(min(xf[i] + 2.0 * ds * uhi, xb[i + 1]), 0.0)
    sd = np.sqrt(np.asarray(xf))
    return float(np.sum(2.0 * ds / (sd[1:] + sd[:-1]))), sd


def uniform_scaling_time(path, model, limit_nm, n: int = 4000, iterations: int = 60) -> float:
    """The shortest T for which the uniform timing s = t / T keeps |tau| <= limit at n + 1
    path points (bisection on T; torque b / T^2 + v / T + K from the inverse dynamics)."""
    s = np.linspace(0.0, 1.0, n + 1)
    _, B, V, K = path_torque_terms(path, model, s)
    B, V, K = (np.asarray(x) for x in (B, V, K))
    lim = np.asarray(limit_nm, float)

    def ok(T):
        tau = B / T ** 2 + V / T + K
        return bool(np.all(np.abs(tau) <= lim))

    a, b = 1e-3, 1.0
    while not ok(b):
        b *= 2.0
        if b > 1e4:
            raise ValueError("oracle: no uniform scaling respects the limits")
    for _ in range(iterations):
        m = 0.5 * (a + b)
        if ok(m):
            b = m
        else:
            a = m
    return b
