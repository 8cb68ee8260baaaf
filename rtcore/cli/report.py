"""What a run of the controller reports: the summary of ``rtcore sim`` / ``demo`` (``--json``) and
its one-screen text form."""

from __future__ import annotations

from rtcore import jsonout


def print_json(obj) -> None:
    print(jsonout.dumps(obj, indent=2))


def fmt_pair(v, scale=1.0, fmt="{:.4g}") -> str:
    return "(" + ", ".join(fmt.format(x * scale) for x in v) + ")"


class RunFolds:
    """The figures of a run, folded from its rows as it goes (a ``BoundedTrace``'s fold, or one
    batch of a whole trace): the tracking and torque figures (``rtcore.analysis.metrics.
    TrackingFigures``, with the |e| of the last work cycle's rows) and detection,
    remedies, accommodation and the timing table (``rtcore.log.summary.RunFigures``: the fold
    the log writer's summary, and so ``rtlog info``, makes of the same rows against the same
    ``SummarySpec``)."""

    def __init__(self, cfg, scenario, loop):
        from rtcore.analysis.detection_stats import DetectionStatistics
        from rtcore.analysis.metrics import TrackingFigures
        from rtcore.log.summary import RunFigures, SummarySpec
        from rtcore.records import TRACE_KEEP_ROWS

        self.loop = loop
        self.rate_hz = cfg.timing.rate_hz
        # The last 65536 rows' |e| at least (2 MB): a run that ends soon after a longer work
        # cycle was swapped in still has the rows of the one before.
        self.tracking = TrackingFigures(loop.layout.columns, cfg.control.tolerance_rad, 1.0 / self.rate_hz,
                                        tail_rows=max(self.work_cycle_rows, TRACE_KEEP_ROWS))
        self.figures = RunFigures(loop.layout.columns, SummarySpec.from_run(cfg, scenario, loop))
        est = loop.fault_estimator
        # What another threshold would have done, judged without re-running (rtcore campaign).
        self.detection = None if est is None else DetectionStatistics(
            loop.layout, lambda: est.delta_now, scenario.first_fault_s,
            lambda: est.armed_at_s, lambda: est.alarm_time_s)
        self._result = None

    @property
    def work_cycle_rows(self) -> int:
        """Rows in one work cycle of the trajectory in force (1 without one)."""
        traj = getattr(self.loop, "trajectory", None)
        return max(1, round(traj.cycle_s * self.rate_hz)) if traj is not None else 1

    def add_rows(self, rows) -> RunFolds:
        self.tracking.keep_tail(self.work_cycle_rows)      # a swap may have brought a longer one
        self.tracking.add_rows(rows)
        self.figures.add_rows(rows)
        if self.detection is not None:
            self.detection.add_rows(rows)
        return self

    def last_cycle_max_rad(self) -> list[float] | None:
        """max |e| per joint over the run's last work cycle: its last ``cycle_s`` of the
        trajectory in force at the end (the whole run if shorter)."""
        return self.tracking.last_rows_max_rad(self.work_cycle_rows)

    def run_figures(self, loop, result=None) -> dict:
        """Detection, remedies, accommodation, the supervisor's decisions and the timing table,
        once the run has ended (its supervisor events and end added once)."""
        from rtcore.log.summary import end_of_run

        if self._result is None:
            sup = getattr(loop, "supervisor", None)
            for e in (sup.events if sup is not None else ()):
                self.figures.add_supervisor_event({
                    "t_s": e.t_s, "decision": e.decision.name,
                    "hypothesis": e.hypothesis.value if e.hypothesis else None, "reason": e.reason,
                    "importance": e.importance, "ranking": e.ranking})
            self.figures.finish(end_of_run(loop, result))
            self._result = self.figures.result()
        return self._result


def watch_run(trace, cfg, scenario, loop) -> RunFolds | None:
    """Fold ``trace``'s rows (a ``BoundedTrace``) into a run's figures as the run goes."""
    if trace is None or not hasattr(trace, "folds"):
        return None
    folds = RunFolds(cfg, scenario, loop)
    trace.folds.append(folds)
    return folds


def run_folds(run) -> RunFolds:
    """The folded figures of ``run`` (a ``SimRun``): its trace's, or its whole trace folded now."""
    for fold in getattr(run.trace, "folds", ()):
        if isinstance(fold, RunFolds):
            run.trace.flush()
            return fold
    return RunFolds(run.cfg, run.scenario, run.loop).add_rows(run.trace.view())


def trace_note(run) -> str:
    """One line on what a run's trace kept ('' when it kept every cycle)."""
    d = getattr(run.trace, "describe", None)
    if d is None or run.trace.complete:
        return ""
    d = d()
    return (f"the run's {d['cycles']} cycles are more than the {d['keep_rows']} a trace keeps: its plot "
            f"shows every {d['every_nth_cycle']}th cycle ({d['kept_cycles']} kept); every figure "
            f"is of all the cycles")


def run_outcome(cfg, loop, folds: RunFolds, result) -> dict:
    """How the run ended for the robot (``rtcore sim --json``'s ``outcome``), judged on its
    last whole work cycle (the last ``cycle_s`` of the trajectory in force, or the run if
    shorter): ``max_abs_error_last_cycle_rad`` per joint (``RunFolds.last_cycle_max_rad``,
    folded as the run went), and

    - ``stopped``: the supervisor's controlled stop (``outcome_reason`` says why), or a run
      that ended in a safe stop, a task error or deadline misses;
    - ``not_accommodated``: outside the tolerance over the last work cycle;
    - ``degraded``: inside it on a work cycle the supervisor slowed (``slowdown``: the speed
      relative to the plan);
    - ``accommodated``: inside it with a remedy in force (Eq. 27, a replanned trajectory);
    - ``healthy``: inside it with no remedy applied.
    """
    import numpy as np

    rate = cfg.timing.rate_hz
    n = max(1, min(folds.tracking.cycles, folds.work_cycle_rows))
    last = np.asarray(folds.last_cycle_max_rad() or (np.nan, np.nan), float)
    sup = loop.supervisor
    slowdown = sup.slowdown if sup is not None else 1.0
    inside = bool(np.all(last < np.asarray(cfg.control.tolerance_rad)))
    reason = ""
    if loop.supervisor_stop is not None:
        outcome, reason = "stopped", loop.supervisor_stop
    elif result is not None and result.reason.value not in ("completed", "requested"):
        outcome, reason = "stopped", f"{result.reason.value}: {result.detail}".rstrip(": ")
    elif not inside:
        outcome = "not_accommodated"
    elif slowdown < 1.0:
        outcome = "degraded"
    elif loop.reconfigured or loop.replanned:
        outcome = "accommodated"
    else:
        outcome = "healthy"
    return {"outcome": outcome, "outcome_reason": reason, "slowdown": slowdown,
            "max_abs_error_last_cycle_rad": last.tolist(), "last_cycle_s": n / rate}


def sim_report(run) -> dict:
    cfg, layout = run.cfg, run.loop.layout
    folds = run_folds(run)
    cycles = folds.tracking.cycles
    out = {
        "scenario": run.scenario.name,
        "rate_hz": cfg.timing.rate_hz,
        "cycles": cycles,
        "duration_s": cycles / cfg.timing.rate_hz,
        "stop_reason": run.result.reason.value,
        "stop_detail": run.result.detail,
        "tolerance_rad": list(cfg.control.tolerance_rad),
        "kp": list(run.loop.controller.kp),
        "kv": list(run.loop.controller.kv),
    }
    out.update(folds.tracking.result())
    stats = run.loop.executive.stats
    # Detection (the alarm bit's first onset at or after the fault; before it, a false alarm;
    # without a fault every alarm is a false one), the remedies (mode bits), the accommodation
    # delay (back inside the tolerance for at least one work cycle before the run ends), the
    # supervisor's decisions and each task's time over the cycles it ran and its overruns.
    out.update(folds.run_figures(run.loop, run.result))
    out.update(run_outcome(cfg, run.loop, folds, run.result))
    out["accommodation"] = run.loop.accommodation
    out["residuals"] = residual_crossings(run.loop, run.scenario.first_fault_s)
    if folds.detection is not None:
        out.update(folds.detection.result())
    sup = run.loop.supervisor
    if run.loop.replanned_at_s is not None:
        # What the cycle that swapped the new trajectory in cost (the estimate task swaps it),
        # if the trace kept that cycle.
        k = round(run.loop.replanned_at_s * cfg.timing.rate_hz)
        row = run.trace.row_at(k) if hasattr(run.trace, "row_at") else (
            run.rows[k] if 0 <= k < len(run.rows) else None)
        if row is not None:
            out["swap_cycle_task_us"] = {n: float(row[layout.index[f"{n}_us"]]) for n in run.loop.TASK_ORDER}
    if sup is not None:
        out["priority"] = sup.priority.value
        out["hypothesis_order"] = [h.value for h in sup.order] if sup.order else None
        out["remedies_applied"] = [{"hypothesis": h.value, "t_s": t} for t, h in sup.applied]
        out["supervisor_phase"] = sup.phase.value
    if run.loop.replanner is not None and run.loop.replanner.results:
        out["replanning"] = [{"planning_time_s": r.planning_time_s, "ok": r.trajectory is not None,
                              "error": r.error} for r in run.loop.replanner.results]
    out["replanned_at_s"] = run.loop.replanned_at_s
    out["cycle_compute_us"] = stats.cycle_compute_us.summary().as_dict()
    out["between_cycles_us"] = stats.between_cycles_us.summary().as_dict()   # the sim backend's plant
    out["wall_time_s"] = run.wall_s
    out["realtime_factor"] = out["duration_s"] / run.wall_s if run.wall_s > 0 else None
    if hasattr(run.trace, "describe"):
        out["trace"] = run.trace.describe()
    return out


def residual_crossings(loop, fault_s: float | None) -> dict:
    """Each residual's first crossing of its threshold, side by side: the NN estimator's
    statistic (once armed) and the momentum observer's excess (once armed), with the delay
    after the first fault (negative: before it, a false alarm), and what ``rtcore calibrate``
    takes of a healthy run besides ``peak_detection_statistic_rad_s``: whether the NN
    statistic was baselined, and the observer's largest plain and baselined excess, N m."""
    def entry(t_s):
        return {"first_crossing_s": t_s,
                "delay_s": None if t_s is None or fault_s is None else t_s - fault_s}

    out = {}
    est = loop.fault_estimator
    if est is not None:
        # baselined: the statistic was E less its per-row healthy mean (held against
        # threshold_rad_s), else the plain one (plain_threshold_rad_s): which delta rtcore
        # calibrate sets from this run.
        out["nn_estimator"] = dict(entry(loop.nn_crossing_s), baselined=est._base_n is not None)
    obs = loop.momentum_observer
    if obs is not None:
        out["momentum_observer"] = dict(entry(obs.alarm_time_s), order=obs.cfg.order,
                                        threshold_nm=list(obs.threshold_nm),
                                        max_excess_nm=list(obs.max_excess_nm),
                                        max_baselined_excess_nm=list(obs.max_baselined_excess_nm))
    return out


def print_sim_summary(r: dict) -> None:
    tol = r["tolerance_rad"]
    print(f"scenario {r['scenario']}: {r['cycles']} cycles at {r['rate_hz']:g} Hz "
          f"({r['duration_s']:.3f} s simulated in {r['wall_time_s']:.2f} s, "
          f"{r['realtime_factor']:.1f}x real time), stop: {r['stop_reason']}")
    print(f"  max |e|  {fmt_pair(r['max_abs_error_rad'], 1e3)} mrad   tolerance {fmt_pair(tol, 1e3)} mrad"
          f"   -> {'inside' if r['within_tolerance'] else 'OUTSIDE'}")
    print(f"  rms e    {fmt_pair(r['rms_error_rad'], 1e3)} mrad")
    print(f"  max |tau| {fmt_pair(r['max_abs_torque_nm'])} N m, clamped cycles {r['clamped_cycles']}")
    if "fault_time_s" in r:
        det = (f"detected at {r['detection_time_s']:.3f} s (delay {1e3 * r['detection_delay_s']:.1f} ms)"
               if r["detected"] else "NOT detected")
        acc = r["accommodation_delay_s"]
        acc_s = "never back inside" if acc is None else f"{acc:.3f} s"
        phases = r["error_by_phase_rad"]
        print(f"  fault at {r['fault_time_s']:.3f} s: {det}, false alarms {r['false_alarms']}, "
              f"accommodation {'on' if r['accommodation'] else 'off'}, accommodation delay {acc_s}")
        for name, v in phases.items():
            if v is not None:
                print(f"    max |e| {name:<19}{fmt_pair(v, 1e3)} mrad")
    for e in r.get("supervisor_events", []):
        print(f"  supervisor {e['t_s']:8.3f} s  {e['decision']:<22} {e['reason']}")
    if "outcome" in r:
        slow = f" at {r['slowdown']:.3g} of the planned speed" if r["slowdown"] < 1.0 else ""
        why = f": {r['outcome_reason']}" if r["outcome_reason"] else ""
        print(f"  outcome  {r['outcome']}{slow}{why}; max |e| over the last work cycle "
              f"({r['last_cycle_s']:.3f} s) {fmt_pair(r['max_abs_error_last_cycle_rad'], 1e3)} mrad")
    print("  task      median    p99     max  budget  overruns  [us]")
    for n, s in r["timing"].items():
        print(f"  {n:<9}{_num(s['median_us'], 7, '.1f')}{_num(s['p99_us'], 7, '.1f')}"
              f"{_num(s['max_us'], 8, '.1f')}{_num(s['budget_us'], 8, '.0f')}{s['overruns']:10d}")


def _num(v, width: int, fmt: str) -> str:
    return f"{'-':>{width}}" if v is None else f"{v:{width}{fmt}}"


