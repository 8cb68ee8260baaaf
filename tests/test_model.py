"""PumaArm against two independent formulations: the Robotics Toolbox values and a 3-D RNE."""

import dataclasses

import numpy as np
import pytest
from rtcore.sim_plant.model import Payload, PumaArm

from tests.rne_oracle import rne

TOL_NM = 1e-9


@pytest.fixture(scope="module")
def arm():
    return PumaArm.from_yaml()


def test_matches_robotics_toolbox(arm, rtb_oracle):
    for row in rtb_oracle["rows"]:
        q, qd, qdd = row["q_rad"], row["qd_rad_s"], row["qdd_rad_s2"]
        np.testing.assert_allclose(arm.mass_matrix(q), row["mass_matrix"], rtol=0, atol=TOL_NM)
        np.testing.assert_allclose(arm.bias_torque(q, qd), row["bias_torque_nm"], rtol=0, atol=TOL_NM)
        np.testing.assert_allclose(arm.gravity_torque(q), row["gravity_nm"], rtol=0, atol=TOL_NM)
        np.testing.assert_allclose(arm.inverse_dynamics(q, qd, qdd), row["inverse_dynamics_nm"],
                                   rtol=0, atol=TOL_NM)


@pytest.mark.parametrize("variant", ["shipped", "perturbed", "payload"])
def test_matches_3d_rne_over_random_states(arm, variant):
    params = arm.params
    if variant == "perturbed":
        params = params.scaled(mass_scale=(1.3, 0.7), viscous_scale=(2.0, 0.5), coulomb_scale=(0.5, 3.0))
        l3 = dataclasses.replace(params.links[1], inertia_kgm2=(0.07, 0.09, 0.013, 0.004, -0.003, 0.002),
                                 com_m=(-0.01, 0.02, 0.09))
        params = dataclasses.replace(params, links=(params.links[0], l3))
    if variant == "payload":
        params = dataclasses.replace(params, payload=Payload(2.5, (0.01, -0.02, 0.4318)))
    model = PumaArm(params)
    rng = np.random.default_rng(7)
    for _ in range(300):
        q = rng.uniform(-np.pi, np.pi, 2)
        qd = rng.uniform(-3, 3, 2)
        qdd = rng.uniform(-20, 20, 2)
        np.testing.assert_allclose(model.inverse_dynamics(q, qd, qdd), rne(params, q, qd, qdd),
                                   rtol=0, atol=TOL_NM)
        # M column j is the torque of a unit acceleration of joint j with no velocity or gravity.
        for j in range(2):
            e = np.eye(2)[j]
            col = rne(params, q, np.zeros(2), e, gravity=False)
            np.testing.assert_allclose(model.mass_matrix(q)[:, j], col, rtol=0, atol=TOL_NM)


@pytest.mark.parametrize("payload_kg", [None, 3.0])
def test_forward_inverts_inverse(arm, payload_kg):
    # forward_dynamics solves M q'' = tau - n (the accel kernel), inverse_dynamics forms
    # M q'' + n: each undoes the other, at rest (no Coulomb term) too.
    model = PumaArm(arm.params.scaled(mass_scale=(1.1, 0.9), coulomb_scale=(1.0, 2.0),
                                      payload_kg=payload_kg))
    rng = np.random.default_rng(3)
    for i in range(200):
        q, qd, tau = rng.uniform(-3, 3, 2), rng.uniform(-2, 2, 2), rng.uniform(-90, 90, 2)
        qd[rng.integers(0, 2)] *= i % 3 != 0        # every third state has a joint at rest
        qdd = model.forward_dynamics(q, qd, tau)
        np.testing.assert_allclose(model.inverse_dynamics(q, qd, qdd), tau, atol=1e-9)


def test_mass_matrix_symmetric_positive_definite(arm):
    for q3 in np.linspace(-np.pi, np.pi, 37):
        m = arm.mass_matrix((0.3, q3))
        assert m[0, 1] == m[1, 0]
        assert np.all(np.linalg.eigvalsh(m) > 0)


def test_coulomb_sign_override(arm):
    # The Coulomb term follows vs when given; everything else follows qd.
    q, qd = (0.2, -0.4), (0.5, -0.5)
    a = np.array(arm.bias_torque_f(*q, *qd))
    b = np.array(arm.bias_torque_f(*q, *qd, -1.0, 1.0))
    (p2, n2), (p3, n3) = arm.coulomb_torques()
    np.testing.assert_allclose(b - a, [n2 - p2, p3 - n3], atol=1e-12)


def test_arm_pickles_and_its_copy_computes_the_same(arm):
    import pickle

    copy = pickle.loads(pickle.dumps(arm))
    assert copy.params == arm.params
    assert copy.accel_f(0.3, -0.2, 0.5, -0.4, 10.0, 3.0) == arm.accel_f(0.3, -0.2, 0.5, -0.4, 10.0, 3.0)
    assert copy.dynamics_f(0.3, -0.2, 0.5, 0.0, 0.5, 0.0) == arm.dynamics_f(0.3, -0.2, 0.5, 0.0, 0.5, 0.0)
