"""Record the per-cycle maths' inputs and outputs of a lockstep run: golden data for the kernels.

    .venv/bin/python -m rtcore.tools.cycle_golden [--out tests/data/cycle_golden.npz]

Runs paper-fault (learning, armed, the alarm and Eq. 27's learning at fault_learning_rate) and
derating (saturated drives) in lockstep and records, call by call, what the state filter, the
NN estimator, the computed-torque controller and the plant were given and what they returned;
then a plant with an incipient link-mass and an abrupt friction fault on a seeded torque
sequence (gamma strictly between 0 and 1, two faults blended). ``tests/test_kernels.py`` feeds
the recorded inputs to the implementation of today and holds every output to 1e-12: the
file shipped in tests/data was recorded from the interpreted implementation at commit 3e2e60a
(before the compiled kernels), so it is an oracle independent of them.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _row6(r):
    return [math.nan] * 6 if r is None else [float(v) for v in r]


def record_run(scenario_name: str, duration_s: float, components) -> dict[str, np.ndarray]:
    from rtcore.sim_plant.plant import Plant

    from rtcore.cli.wiring import load_scenario, planned_trajectory, run_sim
    from rtcore.config import load_config
    from rtcore.control.controller import ComputedTorqueController
    from rtcore.control.estimator import NNFaultEstimator
    from rtcore.control.state_filter import JointStateFilter

    calls = {}      # (component, id of the instance) -> rows: planning's simulations use others

    def log(name, obj, row):
        calls.setdefault((name, id(obj)), []).append(row)
    originals = (JointStateFilter.update, NNFaultEstimator.step, ComputedTorqueController.update, Plant.step)

    def f_update(self, z2, z3, ref=None, periods=1, ref_then=None):
        out = originals[0](self, z2, z3, ref, periods, ref_then)
        log("filter", self, [z2, z3, *_row6(ref), periods, *_row6(ref_then), *out[0], *out[1], *out[2]])
        return out

    def e_step(self, qd, raw, accel, t_s, row=-1, periods=1, on_reference=True):
        raw8 = list(raw) + [math.nan] * (8 - len(raw))
        out = originals[1](self, qd, raw, accel, t_s, row, periods, on_reference)
        log("estimator", self, [*qd, *raw8, *accel, t_s, row, periods, float(on_reference),
                    *out.residual_rad_s, *out.beta_hat_rad_s2, out.over_threshold_mask, int(out.state),
                    math.nan if out.alarm_time_s is None else out.alarm_time_s,
                    *self.residual_lp, self.theta_norm])
        return out

    def c_update(self, q, qd, ref, eta=(0.0, 0.0)):
        out = originals[2](self, q, qd, ref, eta)
        log("controller", self, [*q, *qd, *ref, *eta, *out.tau_cmd_nm, *out.tau_nm, *out.tau_cm_nm,
                    float(out.clamped[0]), float(out.clamped[1]), float(out.finite),
                    *self.last_mass, *self.last_bias])
        return out

    def p_step(self, tau):
        before = [self.t_s, *self.q, *self.qd, float(tau[0]), float(tau[1])]
        originals[3](self, tau)
        log("plant", self, [*before, *self.q, *self.qd, *self.torque_applied])

    JointStateFilter.update, NNFaultEstimator.step = f_update, e_step
    ComputedTorqueController.update, Plant.step = c_update, p_step
    try:
        cfg = load_config()
        scenario = load_scenario(scenario_name)
        traj, kp, kv = planned_trajectory(cfg, scenario)
        run_sim(cfg, scenario, trajectory=traj, kp=kp, kv=kv, duration_s=duration_s)
    finally:
        JointStateFilter.update, NNFaultEstimator.step, ComputedTorqueController.update, Plant.step = originals
    key = scenario_name.replace("-", "_")
    out = {}
    for name in components:
        # The loop's instance: the one that ran every cycle of the run.
        rows = max((r for (n, _), r in calls.items() if n == name), key=len)
        out[f"{key}_{name}"] = np.array(rows)
    return out


def incipient_plant_case() -> dict[str, np.ndarray]:
    """A plant with an incipient link-3 mass fault (tau 0.3 s) and an abrupt joint-2 viscous
    fault, stepped 1500 periods on seeded torques (sign changes included)."""
    from rtcore.sim_plant.faults import FaultSpec
    from rtcore.sim_plant.model import PumaArm
    from rtcore.sim_plant.plant import Plant, PlantSpec
    from rtcore.sim_plant.sensors import SensorSpec

    from rtcore.config import load_config
    from rtcore.schema import parse

    cfg = load_config()
    nominal = PumaArm.from_yaml().params
    faults = (parse(FaultSpec, {"kind": "link_mass", "link": 3, "time_s": 0.2, "scale": 1.4,
                                "profile": "incipient", "tau_s": 0.3}),
              parse(FaultSpec, {"kind": "viscous_friction", "joint": 2, "time_s": 0.5, "scale": 3.0}))
    plant = Plant(nominal, PlantSpec(mass_scale=(1.03, 0.97)), SensorSpec(), faults, 1.0 / cfg.timing.rate_hz,
                  (-0.5, 1.2), counts_per_motor_rev=cfg.control.encoder_counts_per_motor_rev)
    rng = np.random.default_rng(7)
    tau = np.cumsum(rng.normal(0.0, 4.0, (1500, 2)), axis=0) * 0.2 + np.array([30.0, 5.0])
    rows = []
    for k in range(len(tau)):
        before = [plant.t_s, *plant.q, *plant.qd, *tau[k]]
        plant.step(tau[k])
        rows.append([*before, *plant.q, *plant.qd, *plant.torque_applied])
    return {"incipient_plant": np.array(rows)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(REPO / "tests" / "data" / "cycle_golden.npz"))
    ap.add_argument("--duration", type=float, default=4.6, help="seconds of each run (default 4.6: past both faults' alarms)")
    args = ap.parse_args(argv)
    data = {}
    data.update(record_run("paper-fault", args.duration, ("filter", "estimator", "controller", "plant")))
    data.update(record_run("derating", args.duration, ("controller", "plant")))
    data.update(incipient_plant_case())
    np.savez_compressed(args.out, **data)
    for k, v in data.items():
        print(f"{k}: {v.shape}")
    print(f"wrote {args.out} ({Path(args.out).stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
