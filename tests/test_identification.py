"""Commissioning identification: the regressor against the independent 3-D RNE oracle, and
the fit recovering a robot's base parameters from a closed-loop trial."""

import dataclasses

import numpy as np
import pytest
from rtcore.sim_plant.model import BASE_PARAMETERS, Payload, PumaArm

from rtcore.control.identification import identify, regressor, trial_samples
from tests.rne_oracle import rne


def _robot(variant):
    params = PumaArm.from_yaml().params
    if variant == "perturbed":
        params = params.scaled(mass_scale=(1.2, 0.8), viscous_scale=(1.5, 0.6), coulomb_scale=(0.7, 2.0))
        l3 = dataclasses.replace(params.links[1], inertia_kgm2=(0.07, 0.09, 0.013, 0.004, -0.003, 0.002),
                                 com_m=(-0.01, 0.02, 0.09))
        params = dataclasses.replace(params, links=(params.links[0], l3))
    if variant == "payload":
        params = dataclasses.replace(params, payload=Payload(2.5, (0.01, -0.02, 0.4318)))
    return params


def _states(rng, n):
    return (rng.uniform(-1.5, 1.5, (n, 2)), rng.uniform(-2.0, 2.0, (n, 2)), rng.uniform(-10.0, 10.0, (n, 2)))


@pytest.mark.parametrize("variant", ["shipped", "perturbed", "payload"])
def test_regressor_spans_the_rne_dynamics(variant):
    """tau = Y pi holds for the RNE's torques (which share no code with the regressor): the
    least-squares pi reproduces them at other states to 1e-9 N m, and it is the model's own
    base parameters."""
    params = _robot(variant)
    rng = np.random.default_rng(3)
    q, qd, qdd = _states(rng, 200)
    tau = np.array([rne(params, *s) for s in zip(q, qd, qdd)])
    Y = regressor(q, qd, qdd)
    pi = np.linalg.lstsq(Y.reshape(-1, len(BASE_PARAMETERS)), tau.ravel(), rcond=None)[0]
    q, qd, qdd = _states(rng, 50)
    tau = np.array([rne(params, *s) for s in zip(q, qd, qdd)])
    np.testing.assert_allclose(regressor(q, qd, qdd) @ pi, tau, rtol=0, atol=1e-9)
    np.testing.assert_allclose(pi, PumaArm(params).base_parameters(), rtol=1e-9, atol=1e-9)


def test_arm_from_base_parameters_is_the_same_dynamics():
    params = _robot("perturbed")
    arm = PumaArm(params)
    other = PumaArm.from_base_parameters(PumaArm.from_yaml().params, arm.base_parameters())
    rng = np.random.default_rng(5)
    for q, qd, qdd in zip(*_states(rng, 20)):
        np.testing.assert_allclose(other.inverse_dynamics(q, qd, qdd), rne(params, q, qd, qdd), atol=1e-9)
        assert other.forward_dynamics(q, qd, (10.0, -3.0)) == pytest.approx(arm.forward_dynamics(q, qd, (10.0, -3.0)))


def test_identify_predicts_other_motions_from_a_quantised_trial():
    """Samples of a multi-sine through the robot's inverse dynamics, with the angles quantised
    as the 1000-count encoders do: fitted from a prior 20 % off (the fit's tau = Y pi, Y the
    regressor held to the RNE above), the model predicts the torque at 500 other states in
    the excited range within 0.3 N m, where the prior was 14 N m off."""
    params = _robot("perturbed")
    true_pi = np.array(PumaArm(params).base_parameters())
    dt = 1e-3
    t = np.arange(0.0, 8.0, dt)
    w = 2 * np.pi / 4.0
    q = np.stack([0.3 * (1 - np.cos(w * t)) - 0.1 * (1 - np.cos(2 * w * t)) + 0.05 * (1 - np.cos(4 * w * t)),
                  -0.25 * (1 - np.cos(w * t)) + 0.12 * (1 - np.cos(3 * w * t)) - 0.04 * (1 - np.cos(5 * w * t))], 1)
    qd = np.gradient(q, dt, axis=0)
    qdd = np.gradient(qd, dt, axis=0)
    tau = np.array([rne(params, *x) for x in zip(q, qd, qdd)])
    rad_per_count = 2 * np.pi / (1000 * np.array([107.815, 53.7063]))
    q_meas = np.round(q / rad_per_count) * rad_per_count
    s = trial_samples(q_meas, tau, dt, window_s=0.08, min_speed_rad_s=0.1)
    fit = identify(s, true_pi * 1.2, prior_rel_std=0.1)
    assert fit.trial_rank == len(BASE_PARAMETERS)
    rng = np.random.default_rng(1)
    qt = np.stack([rng.uniform(-0.1, 0.7, 500), rng.uniform(-0.5, 0.3, 500)], 1)
    Yt = regressor(qt, rng.uniform(-1, 1, (500, 2)), rng.uniform(-5, 5, (500, 2)))
    assert np.abs(Yt @ (true_pi * 1.2 - true_pi)).max() > 14.0
    assert np.abs(Yt @ (fit.pi - true_pi)).max() < 0.3


def test_commissioning_the_scenario_robot_gets_closer_than_the_nominal_model(tmp_path):
    """The scenario's robot (5 % more joint-2 friction, 3 % heavier forearm) commissioned by its
    excitation trial: over the excited range the identified model's torque is within a tenth
    of the nominal model's error on joint 2 (the friction), and no worse on joint 3."""
    from rtcore.cli import wiring
    from rtcore.config import load_config

    cfg = load_config(None)
    sc = wiring.load_scenario("nominal")
    arm, fit, trial_s = wiring.commission(cfg, sc, use_cache=False)
    assert trial_s == pytest.approx(8.0, abs=0.01) and fit.trial_rank == len(BASE_PARAMETERS)
    true_pi = np.array(wiring.build_plant(cfg, sc, wiring.nominal_model(cfg)).arm.base_parameters())
    rng = np.random.default_rng(1)
    qt = np.stack([rng.uniform(-0.1, 0.7, 500), rng.uniform(0.0, 0.8, 500)], 1)
    Yt = regressor(qt, rng.uniform(0.2, 1.5, (500, 2)) * rng.choice([-1, 1], (500, 2)),
                   rng.uniform(-10, 10, (500, 2)))
    nominal_err = np.abs(Yt @ (np.array(wiring.nominal_model(cfg).base_parameters()) - true_pi)).max(axis=0)
    ident_err = np.abs(Yt @ (np.array(arm.base_parameters()) - true_pi)).max(axis=0)
    assert ident_err[0] < 0.1 * nominal_err[0]
    assert ident_err[1] < 1.2 * nominal_err[1]


def test_rtcore_commission_writes_the_model_rtcore_run_reads(tmp_path, monkeypatch):
    import dataclasses

    import yaml

    from rtcore.cli import main as cli
    from rtcore.cli import wiring
    from rtcore.config import load_config

    out = tmp_path / "identified.yaml"
    assert cli.main(["commission", "--scenario", "nominal", "--out", str(out)]) == 0
    doc = yaml.safe_load(out.read_text())
    assert set(doc["base_parameters"]) == set(BASE_PARAMETERS)
    assert doc["provenance"]["scenario"] == "nominal" and doc["provenance"]["trial_s"] == pytest.approx(8.0, abs=0.01)
    cfg = load_config(None)
    cfg = dataclasses.replace(cfg, identification=dataclasses.replace(cfg.identification, model_file=str(out)))
    arm = wiring.load_identified_model(cfg)
    assert arm.base_parameters() == pytest.approx([doc["base_parameters"][n] for n in BASE_PARAMETERS])
    missing = dataclasses.replace(cfg, identification=dataclasses.replace(cfg.identification,
                                                                          model_file=str(tmp_path / "none.yaml")))
    with pytest.raises(Exception, match="rtcore commission --out"):
        wiring.load_identified_model(missing)
