"""An independent formulation for the tests: recursive Newton-Euler on the full 3-D
standard-DH chain (Corke's rne_dh), joint 1 as a fixed, massless link. It shares no
code with rtcore.sim_plant.model's planar closed form."""

import numpy as np


def _dh(theta, d, a, alpha):
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    R = np.array([[ct, -st * ca, st * sa], [st, ct * ca, -ct * sa], [0, sa, ca]])
    pstar = np.array([a, d * sa, d * ca])
    return R, pstar


def _inertia(i6):
    ixx, iyy, izz, ixy, iyz, ixz = i6
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


def rne(params, q, qd, qdd, gravity=True, payload=True):
    """tau for joints 2, 3 (N*m) from a RobotParams, by RNE in 3-D."""
    z0 = np.array([0.0, 0.0, 1.0])
    b = params.base_link
    links = [dict(theta=0.0, qd=0.0, qdd=0.0, d=b.d_m, a=b.a_m, alpha=b.alpha_rad, m=0.0,
                  r=np.zeros(3), I=np.zeros((3, 3)))]
    for lk, qi, qdi, qddi in zip(params.links, q, qd, qdd):
        links.append(dict(theta=qi, qd=qdi, qdd=qddi, d=lk.d_m, a=lk.a_m, alpha=lk.alpha_rad,
                          m=lk.mass_kg, r=np.array(lk.com_m, float), I=_inertia(lk.inertia_kgm2)))
    if payload and params.payload.mass_kg > 0:
        # The point mass rides on link 3: composite COM and inertia (3-D parallel axis).
        L = links[-1]
        mp, rp = params.payload.mass_kg, np.array(params.payload.position_m, float)
        m = L["m"] + mp
        c = (L["m"] * L["r"] + mp * rp) / m
        def shift(mass, r):
            d = r - c
            return mass * (d @ d * np.eye(3) - np.outer(d, d))
        L["I"] = L["I"] + shift(L["m"], L["r"]) + shift(mp, rp)
        L["m"], L["r"] = m, c
    w = np.zeros(3); wd = np.zeros(3)
    vd = np.array([0.0, 0.0, params.gravity_m_s2 if gravity else 0.0])
    Rs, ps, F, N = [], [], [], []
    for L in links:
        R, pstar = _dh(L["theta"], L["d"], L["a"], L["alpha"])
        Rt = R.T
        wd_new = Rt @ (wd + z0 * L["qdd"] + np.cross(w, z0 * L["qd"]))
        w_new = Rt @ (w + z0 * L["qd"])
        vd = np.cross(wd_new, pstar) + np.cross(w_new, np.cross(w_new, pstar)) + Rt @ vd
        w, wd = w_new, wd_new
        vc = np.cross(wd, L["r"]) + np.cross(w, np.cross(w, L["r"])) + vd
        F.append(L["m"] * vc)
        N.append(L["I"] @ wd + np.cross(w, L["I"] @ w))
        Rs.append(R); ps.append(pstar)
    f = np.zeros(3); n = np.zeros(3)
    tau = []
    for i in reversed(range(len(links))):
        if i + 1 < len(links):
            R1 = Rs[i + 1]
            n = R1 @ (n + np.cross(R1.T @ ps[i], f))
            f = R1 @ f
        else:
            n = n.copy()
        n = n + np.cross(ps[i] + links[i]["r"], F[i]) + N[i]
        f = f + F[i]
        tau.append(n @ (Rs[i].T @ z0))
    tau = list(reversed(tau))[1:]
    out = []
    for lk, t, qdi, qddi in zip(params.links, tau, qd, qdd):
        G = lk.gear_ratio
        t += lk.motor_inertia_kgm2 * G * G * qddi + lk.viscous_nms_rad * G * G * qdi
        if qdi > 0:
            t += abs(G) * lk.coulomb_nm[0]
        elif qdi < 0:
            t += abs(G) * lk.coulomb_nm[1]
        out.append(t)
    return np.array(out)
