"""The compiled kernels (rtcore.compiled) against the interpreted implementation they replaced.

tests/data/cycle_golden.npz holds, call by call, what the state filter, the NN estimator, the
computed-torque controller and the plant were given and returned in lockstep paper-fault and
derating runs and in a two-fault incipient plant, recorded from the interpreted
implementation at 3e2e60a (``python -m rtcore.tools.cycle_golden``; its docstring gives the
columns). Each component is fed the recorded inputs in order and every output is held to
1e-12. The independent oracles (Robotics Toolbox, the RNE, filterpy, finite differences) are
in test_model.py, test_filters.py and test_estimator.py, which now run on the kernels too.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from rtcore.sim_plant.faults import FaultSpec
from rtcore.sim_plant.model import PumaArm
from rtcore.sim_plant.plant import Plant, PlantSpec
from rtcore.sim_plant.sensors import SensorSpec

from rtcore import compiled
from rtcore.cli.wiring import build_plant, load_scenario, nominal_model
from rtcore.config import load_config
from rtcore.schema import parse

GOLDEN = np.load(Path(__file__).parent / "data" / "cycle_golden.npz")
ATOL = 1e-12


def _replay_plant(plant: Plant, rows: np.ndarray) -> np.ndarray:
    """Each recorded period from its recorded start state: (q2, q3, v2, v3, tau2, tau3) after."""
    out = np.empty((len(rows), 6))
    for i, (t, q2, q3, v2, v3, c2, c3) in enumerate(rows[:, :7]):
        plant.t_s, plant.q, plant.qd = t, [q2, q3], [v2, v3]
        plant.step((c2, c3))
        out[i] = (*plant.q, *plant.qd, *plant.torque_applied)
    return out


@pytest.mark.parametrize("scenario", ["paper-fault", "derating"])
def test_plant_period_is_the_recorded_one(scenario):
    cfg = load_config()
    sc = load_scenario(scenario)
    rows = GOLDEN[f"{scenario.replace('-', '_')}_plant"]
    plant = build_plant(cfg, sc, nominal_model(cfg), q0=tuple(rows[0, 1:3]))
    got = _replay_plant(plant, rows)
    np.testing.assert_allclose(got, rows[:, 7:13], rtol=0.0, atol=ATOL)
    # The sign-change refinement ran on some of these periods.
    assert (np.sign(rows[:, 3]) != np.sign(rows[:, 9])).any()


def test_plant_with_an_incipient_and_an_abrupt_fault_is_the_recorded_one():
    cfg = load_config()
    faults = (parse(FaultSpec, {"kind": "link_mass", "link": 3, "time_s": 0.2, "scale": 1.4,
                                "profile": "incipient", "tau_s": 0.3}),
              parse(FaultSpec, {"kind": "viscous_friction", "joint": 2, "time_s": 0.5, "scale": 3.0}))
    plant = Plant(PumaArm.from_yaml().params, PlantSpec(mass_scale=(1.03, 0.97)), SensorSpec(), faults,
                  1.0 / cfg.timing.rate_hz, (-0.5, 1.2), counts_per_motor_rev=cfg.control.encoder_counts_per_motor_rev)
    rows = GOLDEN["incipient_plant"]
    got = _replay_plant(plant, rows)
    np.testing.assert_allclose(got, rows[:, 7:13], rtol=0.0, atol=ATOL)


def test_no_kernel_compiles_once_loaded():
    compiled.load()
    with compiled.compile_events() as seen:
        arm = PumaArm.from_yaml()
        arm.accel_f(0.1, 0.2, 0.3, 0.4, 5.0, 6.0)
        arm.accel_f(0, 1, 2, 3, 4, 5)              # ints: converted, not a new signature
    assert seen.count == 0
    for d in compiled.kernels():
        with pytest.raises(Exception):          # noqa: B017  numba's TypeError for an unknown signature
            d("no", "such", "types")
    assert math.isfinite(compiled.load().seconds)


@pytest.mark.parametrize("scenario", ["paper-fault", "derating"])
def test_controller_is_the_recorded_one(scenario):
    from rtcore.control.controller import ComputedTorqueController

    rows = GOLDEN[f"{scenario.replace('-', '_')}_controller"]
    cfg = load_config()
    # The gains the run planned (Cahill's scheme): what the recorded torques were computed with.
    from rtcore.cli.wiring import planned_trajectory

    _traj, kp, kv = planned_trajectory(cfg, load_scenario(scenario))
    ctl = ComputedTorqueController(nominal_model(cfg), kp, kv, cfg.control.torque_limit_nm)
    got = []
    for r in rows:
        cmd = ctl.update((r[0], r[1]), (r[2], r[3]), tuple(r[4:10]), (r[10], r[11]))
        got.append([*cmd.tau_cmd_nm, *cmd.tau_nm, *cmd.tau_cm_nm, *cmd.clamped, cmd.finite,
                    *ctl.last_mass, *ctl.last_bias])
    np.testing.assert_allclose(np.array(got, float), rows[:, 12:], rtol=0.0, atol=ATOL)
    if scenario == "derating":
        assert rows[:, 18:20].any(), "the derating run clamps"
        assert ctl.clamp_counts == rows[:, 18:20].sum(axis=0).astype(int).tolist()


def test_state_filter_is_the_recorded_one():
    from rtcore.cli.wiring import rad_per_count
    from rtcore.control.state_filter import JointStateFilter

    cfg = load_config()
    rows = GOLDEN["paper_fault_filter"]
    f = JointStateFilter(1.0 / cfg.timing.rate_hz, rad_per_count(cfg, nominal_model(cfg)), cfg.control.state_filter)
    got = []
    for r in rows:
        ref = None if math.isnan(r[2]) else tuple(r[2:8])
        then = None if math.isnan(r[9]) else tuple(r[9:15])
        q, qd, qdd = f.update(r[0], r[1], ref, int(r[8]), then)
        got.append([*q, *qd, *qdd])
    np.testing.assert_allclose(np.array(got), rows[:, 15:21], rtol=0.0, atol=ATOL)


def test_estimator_is_the_recorded_one():
    """Learning, arming, the alarm and Eq. 27's learning at fault_learning_rate, with the
    per-row baseline: every output of every step, and the weights' norm."""
    from rtcore.cli.wiring import planned_trajectory
    from rtcore.control.estimator import NNFaultEstimator

    cfg = load_config()
    rows = GOLDEN["paper_fault_estimator"]
    traj, _kp, _kv = planned_trajectory(cfg, load_scenario("paper-fault"))
    est = NNFaultEstimator(cfg.estimator, 1.0 / cfg.timing.rate_hz)
    est.set_work_cycle(traj.samples if traj.repeat else None, traj.loop_start + 1)
    n_in = cfg.estimator.n_inputs
    got = []
    for r in rows:
        out = est.step((r[0], r[1]), r[2:2 + n_in], (r[10], r[11]), r[12], int(r[13]), int(r[14]), bool(r[15]))
        got.append([*out.residual_rad_s, *out.beta_hat_rad_s2, out.over_threshold_mask, int(out.state),
                    math.nan if out.alarm_time_s is None else out.alarm_time_s, *est.residual_lp, est.theta_norm])
    got = np.array(got)
    assert {0, 1, 2} <= set(rows[:, 19].astype(int)), "the recording spans learning, armed and alarm"
    np.testing.assert_array_equal(got[:, 4:6], rows[:, 20:22])                 # mask, state: exactly
    np.testing.assert_allclose(got, rows[:, 16:26], rtol=0.0, atol=ATOL)


def test_a_lockstep_run_compiles_nothing():
    """Every kernel is compiled (or loaded) before the loop: a run, its first cycle included,
    starts no compilation, and no kernel gains a signature."""
    from rtcore.cli.wiring import planned_trajectory, run_sim

    compiled.load()
    cfg, sc = load_config(), load_scenario("paper-fault")
    traj, kp, kv = planned_trajectory(cfg, sc)
    before = {d: len(d.signatures) for d in compiled.kernels()}
    with compiled.compile_events() as seen:
        run = run_sim(cfg, sc, trajectory=traj, kp=kp, kv=kv, duration_s=4.2)
    assert run.loop.alarm_time_s is not None            # the alarm's path ran too
    assert seen.count == 0
    assert {d: len(d.signatures) for d in compiled.kernels()} == before


_COLD_START = """
import json, sys
from rtcore import compiled
from rtcore.cli.wiring import load_scenario, run_sim
from rtcore.config import load_config
with compiled.compile_events() as seen:
    at_loop = []
    run_sim(load_config(), load_scenario("nominal"), duration_s=0.2, on_loop=lambda loop: at_loop.append(seen.count))
print(json.dumps({"report": compiled.load().as_dict(), "at_loop": at_loop[0], "after": seen.count}))
"""


def test_a_cold_cache_compiles_at_start_up_and_never_in_the_loop(tmp_path):
    import json
    import os
    import subprocess
    import sys

    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    runs = []
    for _ in range(2):                      # cold, then warm from the same cache
        out = subprocess.run([sys.executable, "-c", _COLD_START], env=env, capture_output=True, text=True,
                             timeout=600, check=True)
        runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    cold, warm = runs
    n = sum(len(sigs) for _, sigs in compiled._KERNELS)
    assert cold["report"]["compiled"] == n and cold["report"]["cache"] == "cold"
    assert warm["report"]["loaded_from_cache"] == n and warm["report"]["compiled"] == 0
    for r in runs:
        assert r["at_loop"] == r["after"]               # nothing compiled once the loop was built
    assert any((tmp_path / "cache").rglob("*.nbi"))


def test_a_read_only_install_caches_in_the_users_directory():
    """A user who cannot write beside the sources (an install owned by root): numba keeps the
    cache in the user's cache directory, and the kernels load."""
    import os
    import shutil
    import subprocess
    import sys

    if os.geteuid() != 0 or shutil.which("setpriv") is None:
        pytest.skip("needs root and setpriv to run as an unprivileged user")
    import tempfile

    top = Path(tempfile.mkdtemp(prefix="rtcore-ro-"))        # pytest's tmp_path is root's alone (0700)
    os.chmod(top, 0o755)
    home = top / "home"
    home.mkdir()
    shutil.chown(home, "nobody")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("NUMBA_", "XDG_"))}
    env["HOME"] = str(home)
    as_nobody = ["setpriv", "--reuid=nobody", "--regid=nogroup", "--clear-groups", sys.executable, "-c"]
    probe = subprocess.run([*as_nobody, "import rtcore.compiled"], env=env, capture_output=True, text=True,
                           timeout=300, cwd=home, check=False)
    if probe.returncode != 0:
        shutil.rmtree(top, ignore_errors=True)
        pytest.skip(f"the checkout or its interpreter is not readable by nobody: {probe.stderr.strip()[-200:]}")
    out = subprocess.run([*as_nobody, "from rtcore import compiled; r = compiled.load(); print(r.compiled + r.loaded_from_cache)"],
                         env=env, capture_output=True, text=True, timeout=600, cwd=home, check=False)
    try:
        assert out.returncode == 0, out.stderr
        assert int(out.stdout.split()[-1]) == sum(len(s) for _, s in compiled._KERNELS)
        assert any((home / ".cache" / "numba").rglob("*.nbi")), "the cache went to the user's directory"
    finally:
        shutil.rmtree(top, ignore_errors=True)
