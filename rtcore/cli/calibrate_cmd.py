"""``rtcore calibrate``: choose the detection threshold delta from healthy runs (Sec. IV).

The paper: "the threshold value can be determined on the basis of the example
simulation of the robotic system". The procedure, repeatable from the command:

1. take the scenario without its faults;
2. run it N times, each with another encoder-noise seed and another healthy model
   error drawn uniformly within +-``--model-error`` (link masses, viscous and Coulomb
   friction, per joint; relative to the scenario's own robot, which already differs from
   the model), from a seeded generator; each such robot is commissioned as
   the scenario says (a planned scenario: Cahill's Steps 1-4 on that robot). The runs are
   the healthy robots of a campaign (``rtcore campaign``), Dask tasks on a local cluster
   (--workers, default the core count) or an existing one (--scheduler);
3. record max |detection statistic_j| per joint once the estimator is armed (each run's
   ``peak_detection_statistic_rad_s``; runs with a per-row baseline for threshold_rad_s,
   the others for plain_threshold_rad_s) and, with the momentum observer enabled, its max
   excess (plain and baselined);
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
from rtcore.cli.main import EXIT_FAILED, EXIT_USAGE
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
    p.add_argument("--workers", type=COUNT, metavar="N",
                   help="worker processes of the local Dask cluster (default: the core count)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run on an existing Dask cluster, tcp://HOST:8786")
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


# A calibration run has no wall-clock limit (a campaign's timeout_s): a long --duration is asked for.
NO_TIME_LIMIT_S = 1e9


def quiet_config(cfg):
    """``cfg`` with thresholds so large that nothing trips: every run sees the healthy
    residuals only (an alarm would make the supervisor act, and the run another one)."""
    return dataclasses.replace(
        cfg, estimator=dataclasses.replace(cfg.estimator, threshold_rad_s=(1e9, 1e9), plain_threshold_rad_s=(1e9, 1e9)),
        momentum_observer=dataclasses.replace(cfg.momentum_observer, threshold_nm=(1e9, 1e9),
                                              baseline_threshold_nm=(1e9, 1e9)))


def _changed(plain: dict, base: dict) -> dict:
    """The keys of ``plain`` (a config as ``to_plain`` gives it) whose values differ from
    ``base``'s, nested as a campaign's ``factors.config`` override."""
    out = {}
    for k, v in plain.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            sub = _changed(v, base[k])
            if sub:
                out[k] = sub
        elif k not in base or base[k] != v:
            out[k] = v
    return out


def _shipped_or_path(source: str, folder: Path) -> str:
    """A file as a run record names it: a shipped one by name (each worker's own install
    has it), another by its absolute path."""
    p = Path(source).resolve()
    return p.stem if p.parent == folder.resolve() else str(p)


def calibration_records(cfg, scenarios, *, runs: int, model_error: float, seed: int,
                        duration_s: float | None) -> list[dict]:
    """The calibration as campaign runs: for each scenario (loaded from its file), the
    healthy robots 0..runs-1 of a campaign with ``seed`` and ``model_error`` (as
    ``healthy_variants``), under ``quiet_config(cfg)``: ``cfg``'s file with what differs from
    it as the runs' config override. Run ids follow the scenarios, then the robots.
    A config or scenario that its file and the override do not give back: ``ValueError``."""
    from rtcore.campaign.spec import from_mapping
    from rtcore.cli import campaign_runs
    from rtcore.cli.wiring import SCENARIO_DIR, load_scenario
    from rtcore.config import DEFAULT_CONFIG, to_plain

    quiet = quiet_config(cfg)
    config = "" if not cfg.source or Path(cfg.source).resolve() == DEFAULT_CONFIG.resolve() else str(
        Path(cfg.source).resolve())
    base = load_config(config or None, require_thresholds=False)
    over = _changed(to_plain(quiet), to_plain(base))
    over.pop("source", None)
    records = []
    for sc in scenarios:
        name = _shipped_or_path(sc.source, SCENARIO_DIR)
        if dataclasses.replace(load_scenario(name), source=sc.source) != sc:
            raise ValueError(f"scenario {sc.name} differs from its file {sc.source}: calibrate a scenario file")
        campaign = from_mapping({"name": "calibrate", "scenario": name, "config": config, "seed": seed,
                                 "duration_s": duration_s, "healthy_robots": runs, "timeout_s": NO_TIME_LIMIT_S,
                                 "factors": {"model_error": [model_error], "config": [over]}})
        for r in campaign.runs():
            records.append(dict(r, run_id=len(records)))
    if records and campaign_runs.run_config(records[0]) != quiet:
        raise ValueError(f"the controller config differs from its file {cfg.source} in a way a "
                         f"config override does not carry")
    return records


class RunFailed(Exception):
    """A calibration run failed (raised, or lost its worker) twice."""


def _pair(row: dict, name: str) -> list[float]:
    """A per-joint figure of a run's row (``rtcore.campaign.table.flatten``: ``name.0``, ``name.1``)."""
    return [row[f"{name}.0"], row[f"{name}.1"]]


def healthy_figures(row: dict, record: dict) -> tuple[list[float], bool, list[float] | None]:
    """What the calibration takes of a healthy run's row: max |Edet_j| per joint over its
    armed part (``peak_detection_statistic_rad_s``: without a fault or an alarm, every armed
    row), whether that statistic was baselined, and the momentum observer's max excess,
    plain then baselined, (4,) N m (None: no observer)."""
    if row["run.status"] != "ok":
        raise RunFailed(f"healthy run {row['run.id']} (robot {record['robot']}, seed {record['seed']}) "
                        f"failed: {row['run.error']}")
    if row.get("peak_detection_statistic_rad_s.0") is None:
        raise ValueError(f"the fault estimator never armed in the {row['duration_s']:g}-s run (it arms after "
                         f"estimator.arm_after_s, once its per-row baseline covers the work cycle): give a "
                         f"longer --duration")
    momentum = None
    if "residuals.momentum_observer.max_excess_nm.0" in row:
        momentum = (_pair(row, "residuals.momentum_observer.max_excess_nm")
                    + _pair(row, "residuals.momentum_observer.max_baselined_excess_nm"))
    return _pair(row, "peak_detection_statistic_rad_s"), row["residuals.nn_estimator.baselined"], momentum


def calibrate(cfg, scenario, *, runs=20, model_error=0.05, margin=1.5, seed=1000, duration_s=None,
              progress=None, workers=None, scheduler=None, say=None) -> dict:
    """``scenario``: one Scenario or a list of them (each run ``runs`` times, seeds from
    ``seed`` on for each). The runs are a campaign's (``calibration_records``), on a local
    cluster of ``workers`` processes (default: the core count) or the Dask cluster at
    ``scheduler``; ``progress(done, total)`` after each. With the momentum observer enabled
    its delta is calibrated from the same runs (max excess over its own arming time).
    A run that failed twice: ``RunFailed``; one in which the estimator never armed: ``ValueError``."""
    from rtcore.campaign.engine import Cluster, execute
    from rtcore.campaign.table import MemoryTable
    from rtcore.cli import campaign_runs

    scenarios = list(scenario) if isinstance(scenario, (list, tuple)) else [scenario]
    records = calibration_records(cfg, scenarios, runs=runs, model_error=model_error, seed=seed,
                                  duration_s=duration_s)
    table = MemoryTable()
    cluster = Cluster.connect(scheduler, workers)
    try:
        if say is not None:
            say(f"{len(records)} healthy runs on {cluster.threads} worker threads, scheduler "
                f"{cluster.scheduler_address}, dashboard {cluster.dashboard}")
        execute(records, cluster=cluster, table=table, run_fn=campaign_runs.run_record,
                plan_fn=campaign_runs.commission_on_worker, plan_key=campaign_runs.plan_key,
                row_of=lambda r: {"run.id": r["run_id"]},
                progress=None if progress is None else lambda state: progress(state.finished, state.total))
    finally:
        cluster.close()
    maxima, momentum, baselined = [], [], []
    for r in records:
        peak, judged, excess = healthy_figures(table.by_id[r["run_id"]], r)
        maxima.append(peak)
        baselined.append(judged)
        if excess is not None:
            momentum.append(excess)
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

    def say(line):
        print(f"rtcore calibrate: {line}", file=sys.stderr, flush=True)

    try:
        result = calibrate(cfg, scenario, runs=args.runs, model_error=args.model_error, margin=args.margin,
                           seed=args.seed, duration_s=args.duration, progress=progress, workers=args.workers,
                           scheduler=args.scheduler, say=say)
    except (ValueError, RunFailed) as exc:
        print(f"rtcore calibrate: {', '.join(s.name for s in scenario)}: {exc}", file=sys.stderr)
        return EXIT_USAGE if isinstance(exc, ValueError) else EXIT_FAILED
    except OSError as exc:
        print(f"rtcore calibrate: cannot reach the scheduler {args.scheduler}: {exc}", file=sys.stderr)
        return EXIT_USAGE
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
