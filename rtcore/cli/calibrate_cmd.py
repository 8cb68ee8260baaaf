"""``rtcore calibrate``: choose the detection threshold delta from healthy runs (Sec. IV).

The paper: "the threshold value can be determined on the basis of the example
simulation of the robotic system". The procedure, repeatable from the command:

1. take the scenario without its faults;
2. run it N times, each with another encoder-noise seed and another healthy model
   error drawn uniformly within +-``--model-error`` (link masses, viscous and Coulomb
   friction, per joint; relative to the scenario's own robot, which already differs from
   the model), from a seeded generator; each such robot is commissioned as
   the scenario says (a planned scenario: Cahill's Steps 1-4 on that robot);
3. record max |detection statistic_j| per joint once the estimator is armed (runs with a
   per-row baseline for threshold_rad_s, the others for plain_threshold_rad_s) and, with
   the momentum observer enabled, its max excess (plain and baselined);
4. delta_j = margin * max over the runs.

Several --scenario: each is run --runs times and the deltas cover them all. The result goes
to a YAML file that the controller config names in ``estimator.threshold_file``, with its
provenance (command, runs, maxima).
"""

from __future__ import annotations

import dataclasses
import datetime
import sys
from pathlib import Path

import numpy as np
import yaml

from rtcore import jsonout
from rtcore.cli.args import COUNT, SECONDS, number
from rtcore.config import load_config


def add_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate", help="choose the fault-detection threshold from healthy runs",
        description=__doc__.split("\n\n", 1)[1], formatter_class=__import__("argparse").RawDescriptionHelpFormatter)
    p.add_argument("--config", metavar="FILE", help="controller config (default: config/rtcore.yaml)")
    p.add_argument("--scenario", action="append", metavar="NAME|FILE",
                   help="scenario whose healthy version is run (default: paper-fault); given more than "
                        "once, each runs --runs times and delta covers them all")
    p.add_argument("--runs", type=COUNT, default=20, help="healthy runs (default: 20)")
    p.add_argument("--model-error", type=number(float, min=0.0, max=0.5), default=0.05, metavar="FRAC",
                   help="healthy model error drawn within +-FRAC (default: 0.05)")
    p.add_argument("--margin", type=number(float, gt=0.0), default=1.5, help="delta = margin * max |E| (default: 1.5)")
    p.add_argument("--seed", type=number(int, min=0), default=1000, help="first seed of the runs (default: 1000)")
    p.add_argument("--duration", type=SECONDS, metavar="S", help="run length (default: the scenario's)")
    p.add_argument("--out", metavar="FILE", help="write the thresholds YAML here (default: print only)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def healthy_variants(scenario, runs: int, model_error: float, seed: int):
    """The scenario without faults, ``runs`` times with seeded noise and model error: the
    healthy robots 0..runs-1 of a campaign (``rtcore.campaign.spec``: robot i's masses and
    frictions scaled by the i-th row of uniform(-model_error, model_error) draws from
    ``seed``, noise seed ``seed + i``)."""
    from rtcore.campaign.spec import from_mapping
    from rtcore.cli.campaign_runs import robot_scenario

    campaign = from_mapping({"name": "calibrate", "seed": seed, "healthy_robots": runs,
                             "factors": {"model_error": [model_error]}})
    for record in campaign.runs():
        yield robot_scenario(dataclasses.replace(scenario, faults=()), record)


class ArmedResidualMax:
    """max |detection statistic_j| (the Edet columns: what is compared with delta) over the
    armed part of a run, shape (2,), folded as the run goes (a ``BoundedTrace``'s fold): the
    rows from the sample the estimator armed at on (arm_after_s, or later when the baseline
    had rows to cover). A row is folded after it was put, so the estimator has armed by then
    if it armed at or before that row."""

    def __init__(self, loop):
        self.loop = loop
        self._t = loop.layout.index["t_s"]
        self._e = [loop.layout.index["Edet2_rad_s"], loop.layout.index["Edet3_rad_s"]]
        self.max_abs = None
        self.last_t_s = 0.0

    def add_rows(self, rows) -> None:
        self.last_t_s = float(rows[-1, self._t])
        est = self.loop.fault_estimator
        armed_at = est.armed_at_s if est is not None else None
        if armed_at is None:
            return
        armed = rows[:, self._t] >= armed_at
        if armed.any():
            m = np.abs(rows[armed][:, self._e]).max(axis=0)
            self.max_abs = m if self.max_abs is None else np.maximum(self.max_abs, m)

    def result(self) -> np.ndarray:
        if self.max_abs is None:
            raise ValueError(f"the fault estimator never armed in the {self.last_t_s:.3f}-s "
                             f"run (it arms after estimator.arm_after_s, once its per-row baseline covers "
                             f"the work cycle): give a longer --duration")
        return self.max_abs


def max_residual(run) -> np.ndarray:
    """``ArmedResidualMax`` of a run (its trace's fold, or its rows folded now)."""
    for fold in getattr(run.trace, "folds", ()):
        if isinstance(fold, ArmedResidualMax):
            run.trace.flush()
            return fold.result()
    fold = ArmedResidualMax(run.loop)
    fold.add_rows(run.rows)
    return fold.result()


def calibrate(cfg, scenario, *, runs=20, model_error=0.05, margin=1.5, seed=1000, duration_s=None,
              progress=None) -> dict:
    """``scenario``: one Scenario or a list of them (each run ``runs`` times, seeds from
    ``seed`` on for each). With the momentum observer enabled its delta is calibrated from the
    same runs (max excess over its own arming time)."""
    from rtcore.cli.wiring import planned_trajectory, run_sim

    scenarios = list(scenario) if isinstance(scenario, (list, tuple)) else [scenario]
    maxima, momentum, baselined = [], [], []
    # Thresholds this large never trip, so every run sees the healthy residuals only.
    quiet = dataclasses.replace(cfg, estimator=dataclasses.replace(cfg.estimator, threshold_rad_s=(1e9, 1e9),
                                                                                plain_threshold_rad_s=(1e9, 1e9)),
                                momentum_observer=dataclasses.replace(cfg.momentum_observer, threshold_nm=(1e9, 1e9),
                                                                      baseline_threshold_nm=(1e9, 1e9)))
    total = runs * len(scenarios)
    for base in scenarios:
        for sc in healthy_variants(base, runs, model_error, seed):
            trajectory, kp, kv = planned_trajectory(quiet, sc)
            run = run_sim(quiet, sc, trajectory=trajectory, kp=kp, kv=kv,
                          duration_s=duration_s if duration_s is not None else sc.duration_s,
                          on_loop=lambda loop: loop.sink.folds.append(ArmedResidualMax(loop)))
            maxima.append(max_residual(run).tolist())
            baselined.append(run.loop.fault_estimator._base_n is not None)
            obs = run.loop.momentum_observer
            if obs is not None:
                momentum.append(list(obs.max_excess_nm) + list(obs.max_baselined_excess_nm))
            if progress:
                progress(len(maxima), total)
    # The NN statistic where a per-row baseline was judged (a repeating path) and where none
    # was (the plain statistic: threshold_rad_s too when no run had a baseline).
    per_run = np.array(maxima)
    kept = np.array(baselined)
    worst = per_run[kept].max(axis=0) if kept.any() else per_run.max(axis=0)
    out = {
        "threshold_rad_s": (margin * worst).tolist(),
        "max_abs_residual_rad_s": worst.tolist(),
        "per_run_max_abs_residual_rad_s": maxima,
        "per_run_baselined": baselined,
        "runs": runs, "model_error": model_error, "margin": margin, "seed": seed,
        "duration_s": duration_s if duration_s is not None or len(scenarios) > 1 else scenarios[0].duration_s,
        "scenario": ", ".join(s.name for s in scenarios),
        "identified_model": cfg.identification.enabled,
    }
    if (~kept).any() and per_run[~kept].min() > 0.0:    # 0: the plain statistic is not judged
        plain = per_run[~kept].max(axis=0)
        out["plain_threshold_rad_s"] = (margin * plain).tolist()
        out["max_abs_plain_residual_rad_s"] = plain.tolist()
    if momentum:
        # The plain statistic over every run; the baselined one over the runs that judged it
        # (a path that does not repeat has none: its delta is then the plain one's).
        m = np.array(momentum)
        plain = m[:, :2].max(axis=0)
        base = m[:, 2:].max(axis=0)
        out["momentum_threshold_nm"] = (margin * plain).tolist()
        out["momentum_baseline_threshold_nm"] = (margin * np.where(base > 0.0, base, plain)).tolist()
        out["momentum_max_excess_nm"] = plain.tolist()
        out["momentum_max_baselined_excess_nm"] = base.tolist()
        out["per_run_momentum_max_excess_nm"] = m[:, :2].tolist()
    return out


def with_thresholds(cfg, result: dict):
    """``cfg`` with the thresholds of a ``calibrate`` result in force (as load_config puts a
    written threshold file's)."""
    plain = result.get("plain_threshold_rad_s")
    cfg = dataclasses.replace(cfg, estimator=dataclasses.replace(
        cfg.estimator, threshold_rad_s=tuple(result["threshold_rad_s"]),
        plain_threshold_rad_s=tuple(plain) if plain is not None else cfg.estimator.plain_threshold_rad_s))
    if "momentum_threshold_nm" in result:
        cfg = dataclasses.replace(cfg, momentum_observer=dataclasses.replace(
            cfg.momentum_observer, threshold_nm=tuple(result["momentum_threshold_nm"]),
            baseline_threshold_nm=tuple(result["momentum_baseline_threshold_nm"])))
    return cfg


def run(args) -> int:
    from rtcore.cli.wiring import load_scenario

    cfg = load_config(args.config, require_thresholds=False)
    scenario = [load_scenario(s) for s in (args.scenario or ["paper-fault"])]

    def progress(i, n):
        print(f"\rcalibrate: healthy run {i}/{n}", end="" if i < n else "\n", file=sys.stderr, flush=True)

    try:
        result = calibrate(cfg, scenario, runs=args.runs, model_error=args.model_error, margin=args.margin,
                           seed=args.seed, duration_s=args.duration, progress=progress)
    except ValueError as exc:
        print(f"rtcore calibrate: {', '.join(s.name for s in scenario)}: {exc}", file=sys.stderr)
        return 2
    result["command"] = "rtcore " + " ".join(sys.argv[1:]) if sys.argv[0].endswith("rtcore") else "rtcore calibrate"
    result["date"] = datetime.date.today().isoformat()
    if args.out:
        tops = ("threshold_rad_s", "plain_threshold_rad_s", "momentum_threshold_nm", "momentum_baseline_threshold_nm")
        doc = {k: result[k] for k in tops if k in result}
        doc["provenance"] = {k: v for k, v in result.items() if k not in tops}
        Path(args.out).write_text("# Written by `rtcore calibrate`; do not edit by hand.\n"
                                  + yaml.safe_dump(doc, sort_keys=False))
        result["out"] = args.out
    if args.json:
        print(jsonout.dumps(result, indent=2))
    else:
        d, m = result["threshold_rad_s"], result["max_abs_residual_rad_s"]
        print(f"healthy max |E| over {args.runs} runs: ({m[0]:.4g}, {m[1]:.4g}) rad/s")
        print(f"threshold delta = {args.margin:g} x max = ({d[0]:.4g}, {d[1]:.4g}) rad/s"
              + (f"  -> {args.out}" if args.out else ""))
        if "momentum_threshold_nm" in result:
            d = result["momentum_threshold_nm"]
            print(f"momentum observer delta = ({d[0]:.4g}, {d[1]:.4g}) N m")
    return 0
