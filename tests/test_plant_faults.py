"""Faults compose in the plant: the real robot is one arm, p(t) = p_h + sum_i gamma_i(t) dp_i.

The oracle of every test is an arm built directly from the parameters the faults should
give (``RobotParams.scaled`` with all of them), never the plant's own blending.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from rtcore.sim_plant.faults import FaultKind, FaultSpec, Profile
from rtcore.sim_plant.model import PumaArm
from rtcore.sim_plant.plant import Plant, PlantSpec
from rtcore.sim_plant.sensors import SensorSpec

# The healthy robot already differs from the nominal model, as in the shipped scenarios.
HEALTHY = PlantSpec(mass_scale=(1.0, 1.03), viscous_scale=(1.05, 1.0), coulomb_scale=(1.05, 1.0))
TOL = 1e-12


@pytest.fixture(scope="module")
def nominal():
    return PumaArm.from_yaml().params


def _plant(nominal, faults, spec=HEALTHY):
    return Plant(nominal, spec, SensorSpec(ideal=True), tuple(faults), 1e-3, (0.0, 0.0),
                 counts_per_motor_rev=1000)


def _healthy_params(nominal, spec=HEALTHY):
    return nominal.scaled(mass_scale=spec.mass_scale, viscous_scale=spec.viscous_scale,
                          coulomb_scale=spec.coulomb_scale, payload_kg=spec.payload_kg)


def _states(n=200, seed=11):
    """Random (q2, q3, qd2, qd3, tau2, tau3), every fourth with a joint at rest (no Coulomb)."""
    rng = np.random.default_rng(seed)
    for i in range(n):
        q = rng.uniform(-math.pi, math.pi, 2)
        qd = rng.uniform(-3.0, 3.0, 2)
        if i % 4 == 0:
            qd[i % 8 // 4] = 0.0
        tau = rng.uniform(-90.0, 90.0, 2)
        yield (*q, *qd, *tau)


def _assert_same_accel(plant, oracle: PumaArm, t_s):
    for x in _states():
        got = plant.forward_dynamics_f(*x, t_s)
        want = oracle.accel_f(*x)
        np.testing.assert_allclose(got, want, rtol=TOL, atol=TOL, err_msg=f"state {x} at t = {t_s} s")


TWO_FAULTS = {
    "joint-2 viscous and Coulomb x1.5": (
        (FaultSpec(FaultKind.VISCOUS_FRICTION, time_s=0.5, scale=1.5, joint=2),
         FaultSpec(FaultKind.COULOMB_FRICTION, time_s=0.7, scale=1.5, joint=2)),
        dict(viscous_scale=(1.5, 1.0), coulomb_scale=(1.5, 1.0))),
    "link-3 mass x1.25 and a 2 kg payload": (
        (FaultSpec(FaultKind.LINK_MASS, time_s=0.5, scale=1.25, link=3),
         FaultSpec(FaultKind.PAYLOAD, time_s=0.6, scale=2.0)),
        dict(mass_scale=(1.0, 1.25), payload_kg=2.0)),
    "link-2 mass x1.2 and joint-3 Coulomb x2": (
        (FaultSpec(FaultKind.LINK_MASS, time_s=0.5, scale=1.2, link=2),
         FaultSpec(FaultKind.COULOMB_FRICTION, time_s=0.5, scale=2.0, joint=3)),
        dict(mass_scale=(1.2, 1.0), coulomb_scale=(1.0, 2.0))),
    "link-3 mass x1.25 and x1.10 on the same link (changes add: x1.35)": (
        (FaultSpec(FaultKind.LINK_MASS, time_s=0.5, scale=1.25, link=3),
         FaultSpec(FaultKind.LINK_MASS, time_s=0.8, scale=1.10, link=3)),
        dict(mass_scale=(1.0, 1.35))),
}


@pytest.mark.parametrize("case", list(TWO_FAULTS))
def test_two_faults_fully_on_are_the_arm_with_both_changes(nominal, case):
    """On main before this test (7fa3a7d) the plant blended each faulted arm against the
    healthy one in turn, so with both on the result was the last fault alone: every case
    here failed there (joint-2 viscous and Coulomb x1.5 gave exactly Coulomb alone)."""
    faults, changes = TWO_FAULTS[case]
    plant = _plant(nominal, faults)
    _assert_same_accel(plant, PumaArm(_healthy_params(nominal).scaled(**changes)), 2.0)


def test_before_any_fault_the_plant_is_the_healthy_arm(nominal):
    faults, _ = TWO_FAULTS["link-3 mass x1.25 and a 2 kg payload"]
    plant = _plant(nominal, faults)
    _assert_same_accel(plant, PumaArm(_healthy_params(nominal)), 0.499)


def test_one_abrupt_fault_is_the_faulted_arm_bit_for_bit(nominal):
    # What keeps the lockstep digests of paper-fault: weights (1,) give K_1 exactly.
    f = FaultSpec(FaultKind.LINK_MASS, time_s=0.5, scale=1.1, link=3)
    plant = _plant(nominal, [f])
    faulted = PumaArm(_healthy_params(nominal).scaled(mass_scale=(1.0, 1.1)))
    for x in _states(50):
        assert plant.forward_dynamics_f(*x, 0.5) == faulted.accel_f(*x)
        assert plant.forward_dynamics_f(*x, 0.4999) == plant.arm.accel_f(*x)


def _incipient_time(f: FaultSpec, gamma: float) -> float:
    """t with 1 - exp(-(t - T) / tau) = gamma."""
    return f.time_s - f.tau_s * math.log(1.0 - gamma)


@pytest.mark.parametrize("fault, changes", [
    (FaultSpec(FaultKind.LINK_MASS, time_s=0.2, scale=1.5, link=3, profile=Profile.INCIPIENT, tau_s=0.1),
     lambda g: dict(mass_scale=(1.0, 1.0 + 0.5 * g))),
    (FaultSpec(FaultKind.LINK_MASS, time_s=0.2, scale=0.8, link=2, profile=Profile.INCIPIENT, tau_s=0.4),
     lambda g: dict(mass_scale=(1.0 - 0.2 * g, 1.0))),
    (FaultSpec(FaultKind.PAYLOAD, time_s=0.2, scale=2.0, profile=Profile.INCIPIENT, tau_s=0.1),
     lambda g: dict(payload_kg=2.0 * g)),
    (FaultSpec(FaultKind.VISCOUS_FRICTION, time_s=0.2, scale=2.0, joint=3, profile=Profile.INCIPIENT, tau_s=0.1),
     lambda g: dict(viscous_scale=(1.0, 1.0 + g))),
    (FaultSpec(FaultKind.COULOMB_FRICTION, time_s=0.2, scale=1.5, joint=2, profile=Profile.INCIPIENT, tau_s=0.1),
     lambda g: dict(coulomb_scale=(1.0 + 0.5 * g, 1.0))),
], ids=lambda v: v.kind.value if isinstance(v, FaultSpec) else "")
def test_an_incipient_fault_at_gamma_0_3_is_the_arm_at_the_blended_parameters(nominal, fault, changes):
    plant = _plant(nominal, [fault])
    t = _incipient_time(fault, 0.3)
    assert fault.gamma(t) == pytest.approx(0.3, abs=1e-15)
    g = fault.gamma(t)
    _assert_same_accel(plant, PumaArm(_healthy_params(nominal).scaled(**changes(g))), t)


def test_a_payload_fault_changes_the_healthy_payload_to_its_mass(nominal):
    # The healthy robot carries 1 kg; the fault makes it 3 kg: at gamma 0.3, 1.6 kg.
    spec = PlantSpec(mass_scale=(1.0, 1.03), payload_kg=1.0)
    f = FaultSpec(FaultKind.PAYLOAD, time_s=0.1, scale=3.0, profile=Profile.INCIPIENT, tau_s=0.2)
    plant = _plant(nominal, [f], spec)
    t = _incipient_time(f, 0.3)
    oracle = PumaArm(_healthy_params(nominal, spec).scaled(payload_kg=1.0 + 2.0 * f.gamma(t)))
    _assert_same_accel(plant, oracle, t)


THREE = (
    FaultSpec(FaultKind.LINK_MASS, time_s=0.10, scale=1.25, link=3),
    FaultSpec(FaultKind.VISCOUS_FRICTION, time_s=0.20, scale=1.5, joint=2, profile=Profile.INCIPIENT, tau_s=0.1),
    FaultSpec(FaultKind.PAYLOAD, time_s=0.15, scale=2.0, profile=Profile.INCIPIENT, tau_s=0.3),
)


def _gamma(f: FaultSpec, t: float) -> float:
    """Eq. 3's profiles, written again for the oracle."""
    if t < f.time_s:
        return 0.0
    return 1.0 if f.profile is Profile.ABRUPT else 1.0 - math.exp(-(t - f.time_s) / f.tau_s)


@pytest.mark.parametrize("t_s", [0.05, 0.1, 0.12, 0.17, 0.2, 0.25, 0.6, 3.0, 20.0])
def test_three_faults_with_their_own_times_and_profiles(nominal, t_s):
    plant = _plant(nominal, THREE)
    g_mass, g_visc, g_pay = (_gamma(f, t_s) for f in THREE)
    oracle = PumaArm(_healthy_params(nominal).scaled(
        mass_scale=(1.0, 1.0 + 0.25 * g_mass), viscous_scale=(1.0 + 0.5 * g_visc, 1.0),
        payload_kg=2.0 * g_pay))
    _assert_same_accel(plant, oracle, t_s)


@pytest.mark.parametrize("tau_s", [1e-3, 0.1, 0.37, 5.0])
def test_an_incipient_gamma_is_exactly_one_from_its_settled_time(tau_s):
    f = FaultSpec(FaultKind.LINK_MASS, time_s=4.0, scale=1.1, profile=Profile.INCIPIENT, tau_s=tau_s)
    for t in (f.settled_s, f.settled_s + 1e-9, f.settled_s + tau_s, 1e4):
        assert f.gamma(t) == 1.0
    assert f.gamma(f.time_s + 30.0 * tau_s) < 1.0
    assert FaultSpec(FaultKind.LINK_MASS, time_s=4.0, scale=1.1).settled_s == 4.0


def test_a_run_with_two_faults_is_a_run_of_the_robot_with_both_changes(nominal):
    """Integrated, not only the accelerations: two faults on from t = 0 against a plant whose
    healthy robot has both changes. On main before this test (7fa3a7d) the first run was
    the Coulomb fault's alone and the states differed by far more than the tolerance."""
    faults = (FaultSpec(FaultKind.VISCOUS_FRICTION, time_s=0.0, scale=1.5, joint=2),
              FaultSpec(FaultKind.COULOMB_FRICTION, time_s=0.0, scale=1.5, joint=2))
    both = PlantSpec(mass_scale=(1.0, 1.03), viscous_scale=(1.05 * 1.5, 1.0), coulomb_scale=(1.05 * 1.5, 1.0))
    a, b = _plant(nominal, faults), _plant(nominal, (), both)
    rng = np.random.default_rng(5)
    for k in range(1500):
        # Gravity-holding torque plus a swing that reverses both velocities (Coulomb switches).
        tau = 40.0 * math.sin(2 * math.pi * k / 500) + rng.normal(0, 2.0, 2) + np.array([30.0, 10.0])
        a.step(tau)
        b.step(tau)
    np.testing.assert_allclose(a.q + a.qd, b.q + b.qd, rtol=0, atol=1e-9)
    assert max(abs(v) for v in a.qd) > 0.1        # it moved


def test_two_deratings_of_one_joint_multiply(nominal):
    faults = (FaultSpec(FaultKind.TORQUE_DERATING, time_s=0.1, scale=0.8, joint=2),
              FaultSpec(FaultKind.TORQUE_DERATING, time_s=0.2, scale=0.5, joint=2,
                        profile=Profile.INCIPIENT, tau_s=0.1))
    plant = _plant(nominal, faults)
    assert plant.torque_limit_at(0.05) == (90.0, 90.0)
    assert plant.torque_limit_at(0.15) == pytest.approx((72.0, 90.0), abs=1e-12)
    g = 1.0 - math.exp(-1.0)
    assert plant.torque_limit_at(0.3) == pytest.approx((90.0 * 0.8 * (1.0 - 0.5 * g), 90.0), abs=1e-12)
    assert plant.torque_limit_at(50.0) == pytest.approx((36.0, 90.0), abs=1e-12)
    at_once = _plant(nominal, [FaultSpec(FaultKind.TORQUE_DERATING, time_s=0.0, scale=s, joint=2) for s in (0.8, 0.5)])
    at_once.step((500.0, -500.0))
    assert at_once.torque_applied == pytest.approx((36.0, -90.0), abs=1e-12)
