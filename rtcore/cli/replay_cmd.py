"""``rtcore replay LOG``: feed a log's recorded measurements through the same loop and compare.

The loop is built as ``rtcore.cli.wiring.run_sim`` builds it, with the ``replay`` HAL backend
(drivers/mcap_replay.py) in place of the plant and the log's recorded reference
(q_r, q_r', q_r'') as the trajectory. With the recording's own config (the default: the
resolved config, robot model and gains stored in the log) the controller is a
deterministic function of these inputs, so the torques it computes equal the recorded
ones exactly. With ``--config FILE`` it shows how another controller would have acted on
the same measurements. Replay is open loop: the measurements do not respond to the new
commands, so a what-if answers "what would it have commanded", not "where would the arm
have gone".
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rtcore import jsonout
from rtcore.cli.args import number
from rtcore.runtime.clock import SimClock, WallClock

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
COMPARED_COLUMNS = ("qd2_est_rad_s", "qd3_est_rad_s", "tau2_cmd_nm", "tau3_cmd_nm", "tau2_cm_nm",
                    "tau3_cm_nm", "clamp_mask", "E2_rad_s", "E3_rad_s", "beta_hat2_rad_s2", "beta_hat3_rad_s2",
                    "alarm_mask", "mode", "decision")


def add_parser(sub) -> None:
    p = sub.add_parser(
        "replay", help="replay a log's measurements through the controller and compare commands",
        description="Feed the measurements recorded in an MCAP log (encoder counts and angles, actual "
                    "torque, stamps) and its recorded reference through the same executive and loop, "
                    "and compare the torques computed with the recorded ones. Without --config the "
                    "log's own config, robot model and gains are used: the result must be identical. "
                    "With --config it shows what another controller would have commanded (open loop).")
    p.add_argument("log", metavar="LOG", help="an MCAP log written by `rtcore sim --log` (or a daemon)")
    p.add_argument("--config", metavar="FILE", help="what-if: another controller config (default: the log's)")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=number(float, gt=0.0), metavar="X",
                      help="pace on the wall clock at X times the recorded rate (1 = real time)")
    pace.add_argument("--as-fast-as-possible", action="store_true",
                      help="lockstep SimClock, no sleeping (the default)")
    p.add_argument("--tolerance", type=number(float, min=0.0), default=0.0, metavar="NM",
                   help="torque difference counted as a divergence (default 0: exact)")
    p.add_argument("--log", dest="out_log", metavar="OUT.mcap", help="also record the replayed run")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def _recorded_config(data, tmp: Path):
    """The log's own config, robot model included, through the normal loader (validated)."""
    import yaml

    from rtcore.config import ConfigError, load_config
    from rtcore.log.schemas import META_CONFIG
    from rtcore.schema import parse_yaml

    meta = data.metadata.get(META_CONFIG)
    if not meta or not meta.get("yaml"):
        raise ConfigError(data.path, META_CONFIG, "the log holds no config: replay it with --config FILE")
    plain = parse_yaml(meta["yaml"])
    # The recorded config is the resolved one: the thresholds file was already read into it.
    if isinstance(plain.get("estimator"), dict) and "threshold_file" in plain["estimator"]:
        plain["estimator"]["threshold_file"] = ""
    if meta.get("robot_yaml"):
        (tmp / "robot.yaml").write_text(meta["robot_yaml"])
        plain.setdefault("control", {})["robot"] = str(tmp / "robot.yaml")
    elif meta.get("robot_file"):
        plain.setdefault("control", {})["robot"] = meta["robot_file"]
    path = tmp / "rtcore.yaml"
    path.write_text(yaml.safe_dump(plain, sort_keys=False))
    cfg = load_config(path)
    source = meta.get("source")
    # Any other file the config names is found where the recorded config was.
    return dataclasses.replace(cfg, source=source) if source and Path(source).exists() else cfg


def _recorded_scenario(data):
    """The log's scenario (the supervisor's replanner is built from its path), or a stand-in."""

    from rtcore.cli.wiring import Scenario
    from rtcore.config import parse
    from rtcore.log.schemas import META_SCENARIO
    from rtcore.schema import parse_yaml

    text = data.metadata.get(META_SCENARIO, {}).get("yaml")
    plain = parse_yaml(text) if text else {"name": "replay", "duration_s": 1.0}
    _drop_keys_faults_do_not_take(plain.get("faults"))
    return parse(Scenario, plain, file=f"{data.path} ({META_SCENARIO})")


def _drop_keys_faults_do_not_take(faults) -> None:
    """Logs written before a fault's keys were checked against its kind record every key of
    every fault (``link`` on a derating, ``tau_s`` on an abrupt fault): the ones the fault
    does not take were ignored by that run, so they are dropped here, in place."""
    from rtcore.sim_plant.faults import FaultKind, FaultSpec, Profile

    kinds, profiles = {k.value: k for k in FaultKind}, {p.value: p for p in Profile}
    for f in faults if isinstance(faults, list) else ():
        if isinstance(f, dict) and f.get("kind") in kinds and f.get("profile", "abrupt") in profiles:
            taken = FaultSpec.keys_of(kinds[f["kind"]], profiles[f.get("profile", "abrupt")])
            for k in [k for k in f if k not in taken and k in FaultSpec.__dataclass_fields__]:
                del f[k]


def _recorded_reference(rows, ref_cols: list[int], rate_hz: float, shape: dict | None):
    """The recorded reference as the loop's trajectory: ``row(k)`` is recorded row k (of ``rows``,
    the replay backend's ``RecordedRows``: the loop looks up the row the backend has just
    served, or the one before); the work cycle's shape (samples, repeat, loop_start), which
    the estimator's per-row baseline indexes, is the recorded trajectory's."""
    from rtcore.planning.trajectory import Trajectory

    class RecordedReference(Trajectory):
        def __init__(self):
            # Not Trajectory's arrays: the rows are read from the log as the replay reaches them.
            self.rate_hz, self.repeat, self.loop_start, self.s = rate_hz, False, 0, None
            self.metadata = {"recorded_reference": True}
            self._n = len(rows)
            self._shape = None
            if shape and shape.get("samples", 0) >= 2:
                n = int(shape["samples"])
                z = np.zeros((n, 2))
                self._shape = Trajectory(rate_hz, z, z, z, repeat=bool(shape.get("repeat")),
                                         loop_start=int(shape.get("loop_start", 0)))
                self.repeat = self._shape.repeat
                self.loop_start = self._shape.loop_start

        @property
        def samples(self) -> int:
            return self._shape.samples if self._shape is not None else self._n

        def lookup(self, k: int):
            i = min(k, self._n - 1)
            return (self._shape.index(k) if self._shape is not None else i), tuple(rows.row(i)[ref_cols].tolist())

    return RecordedReference()


def _recorded_tail(data, ref_cols: list[int], rate_hz: float, latency_cycles: int):
    """A replanner's plan function that returns the recorded reference from the swap cycle on,
    read from the log as the loop reaches it (a trajectory of its own rows, from the log's
    batch that holds the swap cycle)."""
    from rtcore.drivers.mcap_replay import RecordedRows
    from rtcore.planning.trajectory import Trajectory

    n = data.cycles

    class RecordedTail(Trajectory):
        def __init__(self, k: int):
            self.rate_hz, self.repeat, self.loop_start, self.s = rate_hz, False, 0, None
            self.metadata = {"recorded_from_cycle": k}
            self._k, self._n = k, n - k
            self._log_rows = RecordedRows(data.batches(k), n)
            self._rest = None
            self._last = k

        def lookup(self, j: int):
            if j >= self._n:          # past the end: the last angles at rest (Trajectory's)
                if self._rest is None:
                    q = RecordedRows(data.batches(n - 1), n).row(n - 1)[ref_cols[:2]]
                    self._rest = (float(q[0]), float(q[1]), 0.0, 0.0, 0.0, 0.0)
                return self._n - 1, self._rest
            i = self._k + j
            row = tuple(self._log_rows.row(i)[ref_cols].tolist())
            # The loop looks up its cycle's row, and the previous cycle's at most.
            self._log_rows.forget_before(min(i, self._last))
            self._last = i
            return j, row

        def nearest_row(self, q_rad, qd_rad_s, rows: int | None = None, horizon_s: float = 0.02) -> int:
            m = min(rows or self._n, self._n)
            ref = self._log_rows.rows(self._k, self._k + m)[:, ref_cols]
            dq = ref[:, 0:2] - np.asarray(q_rad, float)
            dv = (ref[:, 2:4] - np.asarray(qd_rad_s, float)) * horizon_s
            return int(np.argmin((dq ** 2).sum(axis=1) + (dv ** 2).sum(axis=1)))

    def plan(req):
        return RecordedTail(min(req.cycle + latency_cycles, n - 2))

    return plan


def _first_diff(a: np.ndarray, b: np.ndarray, tol: float) -> int | None:
    """Index of the first row where a and b differ by more than tol (NaN equals NaN)."""
    both_nan = np.isnan(a) & np.isnan(b)
    bad = (np.abs(a - b) > tol) | (np.isnan(a) != np.isnan(b))
    bad &= ~both_nan
    idx = np.flatnonzero(bad.any(axis=1) if bad.ndim == 2 else bad)
    return int(idx[0]) if len(idx) else None


class _RunFigures:
    """What ``replay`` reports of each side's run (``recorded``, ``replayed``), folded from rows:
    the largest torques and the clamped cycles (``metrics.TrackingFigures``), the first alarm
    and the first mode change."""

    def __init__(self, layout, cfg):
        from rtcore.analysis.metrics import TrackingFigures

        self.tracking = TrackingFigures(layout.columns, cfg.control.tolerance_rad)
        self._i = (layout.index["alarm_mask"], layout.index["mode"], layout.index["t_s"])
        self.first_alarm_t_s = self.first_mode_change_t_s = None

    def add_rows(self, rows) -> _RunFigures:
        self.tracking.add_rows(rows)
        ia, im, it = self._i
        if self.first_alarm_t_s is None and len(i := np.flatnonzero(np.nan_to_num(rows[:, ia]) != 0)):
            self.first_alarm_t_s = float(rows[i[0], it])
        if self.first_mode_change_t_s is None and len(i := np.flatnonzero(np.nan_to_num(rows[:, im]) != 0)):
            self.first_mode_change_t_s = float(rows[i[0], it])
        return self

    def result(self) -> dict:
        m = self.tracking.result()
        return {"max_abs_torque_nm": m["max_abs_torque_nm"], "clamped_cycles": m["clamped_cycles"],
                "first_alarm_t_s": self.first_alarm_t_s, "first_mode_change_t_s": self.first_mode_change_t_s}


class _Comparison:
    """The replayed rows against the recorded ones, folded as the replay goes (a
    ``BoundedTrace``'s fold): row i of the replay ran at cycle k = t_s * rate and is compared
    with recorded row k (replayed rows past the recording are not). ``rec_rows``: a
    ``RecordedRows`` reader of its own, forgotten as compared."""

    def __init__(self, layout, rec_rows, rec_layout, rate_hz: float, tolerance_nm: float, cfg):
        self.lay, self.rec_rows, self.rec_layout = layout, rec_rows, rec_layout
        self.rate_hz, self.tolerance_nm = rate_hz, tolerance_nm
        self.cycles = 0
        self.max_diff = np.full(2, np.nan)
        self.sum_sq = np.zeros(2)
        self.n_sq = np.zeros(2, np.int64)
        self.first = None                      # (recorded seq, recorded t_s) of the first divergence
        self.differing: dict[str, int] = {}
        self.columns = [c for c in COMPARED_COLUMNS if c in layout.index and c in rec_layout.index]
        self.replayed = _RunFigures(layout, cfg)

    def add_rows(self, rows) -> _Comparison:
        lay, rec_layout = self.lay, self.rec_layout
        at = np.rint(lay.col(rows, "t_s") * self.rate_hz).astype(np.int64)
        keep = at < len(self.rec_rows)
        rows, at = rows[keep], at[keep]
        if len(rows) == 0:
            return self
        self.cycles += len(rows)
        self.replayed.add_rows(rows)
        rec = self.rec_rows.take(at)
        self.rec_rows.forget_before(int(at[-1]))
        tau_new, tau_old = lay.pair(rows, "tau", "nm"), rec_layout.pair(rec, "tau", "nm")
        diff = np.abs(tau_new - tau_old)
        self.max_diff = np.fmax(self.max_diff, np.fmax.reduce(diff, axis=0))
        ok = ~np.isnan(diff)
        self.sum_sq += (np.where(ok, diff, 0.0) ** 2).sum(axis=0)
        self.n_sq += ok.sum(axis=0)
        seq = rec_layout.col(rec, "seq")
        if self.first is None and (i := _first_diff(tau_new, tau_old, self.tolerance_nm)) is not None:
            self.first = (int(seq[i]), float(rec_layout.col(rec, "t_s")[i]))
        for c in self.columns:
            if c not in self.differing and (i := _first_diff(lay.col(rows, c), rec_layout.col(rec, c), 0.0)) is not None:
                self.differing[c] = int(seq[i])
        return self

    def result(self) -> dict:
        m = self.cycles
        with np.errstate(invalid="ignore", divide="ignore"):
            rms = np.sqrt(self.sum_sq / self.n_sq)
        first_seq, first_t = self.first if self.first is not None else (None, None)
        return {
            "cycles": m,
            "max_abs_torque_diff_nm": float(np.fmax.reduce(self.max_diff)) if m else 0.0,
            "max_abs_torque_diff_per_joint_nm": self.max_diff.tolist() if m else [0.0, 0.0],
            "rms_torque_diff_nm": rms.tolist() if m else [0.0, 0.0],
            "tolerance_nm": self.tolerance_nm,
            "first_divergence_cycle": first_seq,
            "first_divergence_t_s": first_t,
            "identical": self.first is None and not self.differing,
            "first_difference_by_column": {c: self.differing[c] for c in self.columns if c in self.differing},
        }


def replay(log_path, *, config=None, speed: float | None = None, tolerance_nm: float = 0.0, out_log=None,
           progress=None) -> dict:
    """Replay ``log_path`` and return the comparison report (see ``rtcore replay --help``).
    The log is read as the replay goes (``rtcore.log.reader.open_log``), in constant memory for
    any length: once for its metadata and size, once to check and sum up the recorded rows
    (before the run: a damaged message is refused before any is replayed), then for the replay."""
    from rtcore.cli import wiring
    from rtcore.config import load_config
    from rtcore.log.reader import open_log
    from rtcore.log.schemas import META_RUN

    data = open_log(log_path, progress=progress)
    with contextlib.ExitStack() as stack:
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="rtcore-replay-")))
        if config is None:
            cfg = _recorded_config(data, tmp)
            kp, kv = data.meta_json(META_RUN, "kp"), data.meta_json(META_RUN, "kv")
        else:
            cfg = load_config(config)
            kp = kv = None
        model = wiring.nominal_model(cfg)
        base = data.meta_json(META_RUN, "controller_model_base_parameters")
        if base is not None:      # the run's own model (a commissioned robot's)
            model = type(model).from_base_parameters(model.params, base)
        return _replay(data, cfg, model, kp, kv, log_path=log_path, config=config, speed=speed,
                       tolerance_nm=tolerance_nm, out_log=out_log)


def _recorded_figures(data, cfg) -> tuple[dict, int]:
    """The recorded run's figures (``_RunFigures``) and its sequence gaps, from every row of the
    log, batch by batch; every row's span checked (HalError) and every message decoded (LogError)."""
    from rtcore.drivers.mcap_replay import check_spans

    lay = data.layout
    figures, gaps, last_seq = _RunFigures(lay, cfg), 0, None
    for first, rows in data.batches():
        check_spans(rows, lay.columns, first)
        figures.add_rows(rows)
        seq = lay.col(rows, "seq")
        gaps += int(np.count_nonzero(np.diff(seq if last_seq is None else np.r_[last_seq, seq]) != 1))
        last_seq = seq[-1] if len(seq) else last_seq
    return figures.result(), gaps


def _replay(data, cfg, model, kp, kv, *, log_path, config, speed, tolerance_nm, out_log) -> dict:
    from rtcore.cli import wiring
    from rtcore.control.loop import ControlLoop
    from rtcore.drivers.base import create_backend
    from rtcore.drivers.mcap_replay import RecordedRows, check_columns, reference_columns
    from rtcore.log.schemas import META_RUN
    from rtcore.records import BoundedTrace, RecordLayout

    rec_layout = data.layout
    n = data.cycles
    run_meta = data.metadata.get(META_RUN, {})
    accommodation = data.meta_json(META_RUN, "accommodation", True)
    velocity_sensor = bool(data.meta_json(META_RUN, "velocity_sensor", False))
    rate = float(run_meta.get("rate_hz", cfg.timing.rate_hz))
    if abs(rate - cfg.timing.rate_hz) > 1e-9:
        raise ValueError(f"the log was recorded at {rate:g} Hz, the config runs at {cfg.timing.rate_hz:g} Hz")
    if n < 2:
        raise ValueError(f"{log_path}: the log has {n} cycle(s); replay needs at least 2")
    ref_cols = reference_columns(rec_layout.columns)
    check_columns(rec_layout.columns)
    recorded, gaps = _recorded_figures(data, cfg)
    rows = RecordedRows(data.batches(), n)
    traj = _recorded_reference(rows, ref_cols, rate, data.meta_json(META_RUN, "trajectory"))
    comparison_rows = rows.reader()
    hal = create_backend("replay", rows=rows, columns=rec_layout.columns,
                         torque_limit_nm=cfg.control.torque_limit_nm, velocity_sensor=velocity_sensor)
    clock = WallClock.from_timing(cfg.timing) if speed else SimClock()
    layout = RecordLayout(ControlLoop.TASK_ORDER)
    comparison = _Comparison(layout, comparison_rows, rec_layout, rate, tolerance_nm, cfg)
    # The replayed rows are folded into the comparison as the replay goes; none is kept (no figure).
    trace = BoundedTrace(layout, n + 1, keep_rows=2, folds=[comparison])
    ctl = wiring.build_controller(
        cfg, _recorded_scenario(data), hal, clock, trajectory=traj, model=model, kp=kp, kv=kv,
        accommodation=accommodation, priority=data.meta_json(META_RUN, "supervisor_priority"), sink=trace,
        log_path=out_log, backend="replay",
        log_extra={"replay_of": str(log_path), "velocity_sensor": velocity_sensor} if out_log else None)
    loop, executive = ctl.loop, ctl.executive
    # The log is read in the slack too, ahead of the rows the loop needs (on the wall clock,
    # the read task then rarely decodes a batch itself).
    executive.slack = lambda: trace.fold_step() or hal.read_ahead()
    if ctl.replanner is not None:
        # The reference is an input: a replan swaps in the recorded reference from the swap on.
        ctl.replanner.plan = _recorded_tail(data, ref_cols, rate, ctl.replanner.latency_cycles)
    if speed:
        # Paced: releases every period / speed of wall time; the loop's own time stays k * period.
        executive.period_ns = max(1, round(cfg.timing.period_ns / speed))
        hal.cycle_of = lambda: executive.cycle
    t0 = time.perf_counter()
    result = ctl.run()
    wall = time.perf_counter() - t0
    trace.flush()
    compared = comparison.result()
    m = compared["cycles"]
    stats = executive.stats
    report = {
        "log": str(log_path),
        "config": str(config) if config else "recorded",
        "what_if": config is not None,
        "cycles": m,
        "recorded_cycles": n,
        **{k: v for k, v in compared.items() if k != "cycles"},
        "recorded": recorded,
        "replayed": comparison.replayed.result(),
        "sequence_gaps": gaps,
        "stop_reason": result.reason.value,
        "stop_detail": result.detail,
        "gains": {"kp": list(loop.controller.kp), "kv": list(loop.controller.kv)},
        "timing": {
            "clock": f"wall x{speed:g}" if speed else "sim (as fast as possible)",
            "wall_s": wall, "realtime_factor": (m / rate) / wall if wall > 0 else None,
            "deadline_misses": stats.deadline_misses, "skipped_periods": stats.skipped_periods,
            "tasks": {k: {"median_us": s.time_us.percentile(50), "p99_us": s.time_us.percentile(99),
                          "max_us": s.time_us.hi, "overruns": s.overruns} for k, s in stats.tasks.items()},
        },
    }
    if out_log:
        report["out_log"] = str(out_log)
    return report


def _progress(done: int, total: int, _last=[0.0]) -> None:  # noqa: B006  (a rate limiter's state)
    now = time.monotonic()
    if total and now - _last[0] > 0.5:
        _last[0] = now
        print(f"\rreading log: {100.0 * done / total:5.1f} %", end="", file=sys.stderr, flush=True)


def run(args) -> int:
    from rtcore.drivers.base import HalError
    from rtcore.log.reader import LogError
    from rtcore.log.recorder import RecorderError

    if args.speed is not None and not args.speed > 0:
        print("rtcore replay: --speed must be > 0", file=sys.stderr)
        return EXIT_USAGE
    try:
        report = replay(args.log, config=args.config, speed=args.speed, tolerance_nm=args.tolerance,
                        out_log=args.out_log, progress=_progress if sys.stderr.isatty() else None)
    except (LogError, HalError, RecorderError, ValueError) as exc:
        print(f"rtcore replay: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if sys.stderr.isatty():
        print("\r" + " " * 30 + "\r", end="", file=sys.stderr)
    if args.json:
        print(jsonout.dumps(report, indent=2))
    else:
        r = report
        kind = f"what-if config {r['config']}" if r["what_if"] else "the recording's own config"
        print(f"replay of {r['log']} with {kind}: {r['cycles']} of {r['recorded_cycles']} cycles, "
              f"stop: {r['stop_reason']}, {r['timing']['wall_s']:.2f} s ({r['timing']['clock']})")
        print(f"  max |dtau| {r['max_abs_torque_diff_nm']:.6g} N m (per joint "
              f"{', '.join(f'{x:.4g}' for x in r['max_abs_torque_diff_per_joint_nm'])})")
        if r["first_divergence_cycle"] is None:
            print("  commands identical to the recorded ones" if not r["first_difference_by_column"]
                  else "  torques identical; other columns differ")
        else:
            print(f"  first divergence at cycle {r['first_divergence_cycle']} (t = {r['first_divergence_t_s']:.3f} s)")
        for c, k in r["first_difference_by_column"].items():
            print(f"    {c:<14} first differs at cycle {k}")
        for side in ("recorded", "replayed"):
            f = r[side]
            print(f"  {side:<9} max |tau| {', '.join(f'{x:.4g}' for x in f['max_abs_torque_nm'])} N m, "
                  f"clamped {f['clamped_cycles']}, first alarm {f['first_alarm_t_s']}, "
                  f"first mode change {f['first_mode_change_t_s']}")
    if not report["what_if"] and not report["identical"]:
        return EXIT_FAILED
    return EXIT_OK
