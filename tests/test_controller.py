"""ComputedTorqueController against Eq. 5 and Eq. 27 evaluated on the Robotics Toolbox's M and n."""

import numpy as np
from rtcore.sim_plant.model import PumaArm

from rtcore.control.controller import ComputedTorqueController

KP, KV = (150.0, 700.0), (25.0, 55.0)


def test_eq5_and_eq27_on_the_toolbox_model(rtb_oracle):
    ctl = ComputedTorqueController(PumaArm.from_yaml(), KP, KV, (1e6, 1e6))
    kp, kv = np.array(KP), np.array(KV)
    for i, row in enumerate(rtb_oracle["rows"]):
        q, qd, qdd = (np.array(row[k]) for k in ("q_rad", "qd_rad_s", "qdd_rad_s2"))
        e = np.array([2e-3, -1e-3]) * (1 + i % 3)
        ed = 0.05 * qd                       # q_r' keeps the sign of q': n's Coulomb term is the oracle's
        eta = np.array([0.4, -0.25]) * (i % 2)
        ref = (*(q + e), *(qd + ed), *qdd)   # the trajectory row (q2, q3, qd2, qd3, qdd2, qdd3)
        cmd = ctl.update(tuple(q), tuple(qd), ref, tuple(eta))
        M, n = np.array(row["mass_matrix"]), np.array(row["bias_torque_nm"])
        v = kv * ed + kp * e
        np.testing.assert_allclose(cmd.tau_cmd_nm, M @ (qdd + v - eta) + n, rtol=0, atol=1e-9)
        np.testing.assert_allclose(cmd.tau_cm_nm, M @ v, rtol=0, atol=1e-9)         # Eq. 14
        np.testing.assert_allclose(ctl.model_accel(*cmd.tau_cmd_nm), qdd + v - eta, rtol=0, atol=1e-9)
        assert cmd.tau_nm == cmd.tau_cmd_nm and cmd.clamped == (False, False) and cmd.finite


def test_the_clamp_and_a_non_finite_torque():
    ctl = ComputedTorqueController(PumaArm.from_yaml(), KP, KV, (90.0, 40.0))
    far = (1.0, -1.0, 0.0, 0.0, 0.0, 0.0)
    cmd = ctl.update((0.0, 0.0), (0.0, 0.0), far, (0.0, 0.0))
    assert cmd.clamped == (True, True) and cmd.tau_nm == (90.0, -40.0) and ctl.clamp_counts == [1, 1]
    cmd = ctl.update((0.0, 0.0), (0.0, 0.0), (float("nan"), 0.0, 0.0, 0.0, 0.0, 0.0), (0.0, 0.0))
    assert not cmd.finite and cmd.tau_nm == (0.0, 0.0)
