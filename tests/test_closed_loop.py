"""The closed loop in lockstep: controller + in-process plant."""

import dataclasses

import numpy as np
import pytest
from rtcore.sim_plant.faults import FaultKind, FaultSpec, Profile
from rtcore.sim_plant.model import PumaArm
from rtcore.sim_plant.plant import Plant, PlantSpec
from rtcore.sim_plant.sensors import SensorSpec

from rtcore.analysis.metrics import tracking_error
from rtcore.cli import wiring
from rtcore.cli.report import sim_report
from rtcore.cli.wiring import load_scenario, run_sim
from rtcore.control.loop import ControlLoop


@pytest.fixture(scope="module")
def cfg(cfg):
    """The controller on the nominal model (identification off): these hold Eq. 5 against a
    plant that is the model (``ideal``) or differs from it as the scenario says."""
    return dataclasses.replace(cfg, identification=dataclasses.replace(cfg.identification, enabled=False))


SIM_FIELDS = {"scenario", "rate_hz", "cycles", "duration_s", "tolerance_rad", "max_abs_error_rad",
              "rms_error_rad", "max_abs_torque_nm", "clamped_cycles", "timing"}


def test_ideal_plant_tracks_at_discretisation_level(cfg):
    run = run_sim(cfg, load_scenario("ideal"))
    e = np.abs(tracking_error(run.rows, run.loop.layout)).max(axis=0)
    # Exact model, exact sensors: only the zero-order hold and the Coulomb sign switch at the
    # path's reversal remain (measured 2.3e-5 / 3.8e-5 rad, 1 % of the tolerance).
    assert np.all(e < 0.02 * np.asarray(cfg.control.tolerance_rad))


def test_without_coulomb_the_error_is_the_zoh_alone(cfg, monkeypatch):
    orig = wiring.nominal_model
    monkeypatch.setattr(wiring, "nominal_model", lambda c: PumaArm(orig(c).params.scaled(coulomb_scale=(0, 0))))
    run = run_sim(cfg, load_scenario("ideal"), duration_s=6.0)
    e = np.abs(tracking_error(run.rows, run.loop.layout)).max(axis=0)
    assert np.all(e < 5e-6), e


def test_model_error_is_bounded_and_reported(cfg):
    run = run_sim(cfg, load_scenario("nominal"))
    r = sim_report(run)
    assert SIM_FIELDS <= set(r)
    assert r["cycles"] == 10000 and r["duration_s"] == pytest.approx(10.0)
    assert set(r["timing"]) == set(ControlLoop.TASK_ORDER)
    for t in r["timing"].values():
        assert {"median_us", "p99_us", "max_us", "overruns"} <= set(t)
    ideal = run_sim(cfg, load_scenario("ideal"))
    e_ideal = np.abs(tracking_error(ideal.rows, ideal.loop.layout)).max()
    # Model error and quantised encoders make the error clearly larger than the ideal run's,
    # yet bounded (the PD part of Eq. 5 holds it).
    assert max(r["max_abs_error_rad"]) > 5 * e_ideal
    assert max(r["max_abs_error_rad"]) < 0.02
    assert r["clamped_cycles"] == 0


def test_clamping_is_counted(cfg):
    c = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, torque_limit_nm=(30.0, 90.0)))
    run = run_sim(c, load_scenario("nominal"), duration_s=3.0)
    r = sim_report(run)
    assert r["clamped_cycles"] > 0
    assert r["max_abs_torque_nm"][0] <= 30.0
    assert run.loop.controller.clamp_counts[0] == r["clamped_cycles_per_joint"][0] > 0


IDEAL_SENSORS = SensorSpec(ideal=True)


def _plant(substeps, faults=(), sensors=IDEAL_SENSORS, coulomb=True):
    arm = PumaArm.from_yaml()
    params = arm.params if coulomb else arm.params.scaled(coulomb_scale=(0, 0))
    return Plant(params, PlantSpec(substeps=substeps), sensors, faults, 1e-3, (0.1, -0.2),
                 counts_per_motor_rev=1000)


def _final_state(substeps, coulomb=True):
    p = _plant(substeps, coulomb=coulomb)
    for k in range(500):
        p.step((30.0 * np.sin(k * 0.01), 5.0 * np.cos(k * 0.013)))
    return np.array(p.q + p.qd)


def test_rk4_is_fourth_order_on_smooth_dynamics():
    ref = _final_state(256, coulomb=False)
    e1, e2 = (np.abs(_final_state(s, coulomb=False) - ref).max() for s in (1, 2))
    assert e1 < 1e-10
    assert 10 < e1 / e2 < 22          # 2^4 = 16 for a fourth-order method


def test_rk4_converges_through_coulomb_switching():
    # Open loop the forearm creeps near zero speed, where sign friction switches inside a
    # step: the method drops to first order there, but still converges with the step.
    ref = _final_state(256)
    errs = [np.abs(_final_state(s) - ref).max() for s in (1, 4, 16)]
    assert errs[0] > errs[1] > errs[2]


def test_drive_limit_and_encoder_quantisation():
    p = _plant(2, sensors=SensorSpec(ideal=False))
    p.step((500.0, -500.0))
    assert p.torque_applied == (90.0, -90.0)
    s = p.sample()
    r = p.encoders[0].rad_per_count
    assert r == pytest.approx(2 * np.pi / (1000 * 107.815))
    assert abs(s.q_meas_rad[0] - s.q_rad[0]) <= r           # within one count (phase offset < 0.5)
    assert s.q_meas_rad[0] == s.counts[0] * r


def test_fault_profiles_blend_the_dynamics():
    f = FaultSpec(FaultKind.LINK_MASS, time_s=0.05, scale=1.1, link=3)
    fi = dataclasses.replace(f, profile=Profile.INCIPIENT, tau_s=0.02)
    assert f.gamma(0.049) == 0.0 and f.gamma(0.05) == 1.0
    assert fi.gamma(0.07) == pytest.approx(1 - np.exp(-1))
    healthy, faulty = _plant(2), _plant(2, faults=(f,))
    for _ in range(40):
        healthy.step((20.0, 3.0))
        faulty.step((20.0, 3.0))
    assert healthy.q == faulty.q            # before T the fault does nothing
    for _ in range(40):
        healthy.step((20.0, 3.0))
        faulty.step((20.0, 3.0))
    assert healthy.q != faulty.q


def test_derating_limits_the_drive():
    f = FaultSpec(FaultKind.TORQUE_DERATING, time_s=0.0, scale=0.5, joint=2)
    p = _plant(2, faults=(f,))
    p.step((80.0, 80.0))
    assert p.torque_applied == (45.0, 80.0)


def test_the_plants_arm_cannot_be_swapped_under_its_integrator():
    p = _plant(1)
    with pytest.raises(AttributeError):
        p.arm = PumaArm(p.arm.params.scaled(coulomb_scale=(0, 0)))
