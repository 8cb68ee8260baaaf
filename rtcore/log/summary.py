"""The figures of a run, folded row by row in constant memory: ``RunFigures`` (detection,
remedies, accommodation, the timing table) is the one definition that ``rtcore sim`` /
``demo`` (``rtcore.cli.report``), the log writer's ``RunSummary`` and ``rtlog info`` all use;
``RunSummary`` adds what only a log has (records, gaps, drops, transitions, events) and is
written at close as the ``rtcore.summary`` metadata record.

The timing table (``TaskTiming``) counts as the executive does (rtcore.runtime.executive):
a task's time over the cycles it ran (``every``: cycles with k % every == 0; not those its
bit in ``skipped_mask`` says were skipped), in the executive's histogram bins (the row's
microseconds are the executive's integer nanoseconds / 1000), and an overrun where its bit
in ``overrun_mask`` is set. ``record`` is the exception: the row is built inside the record
task, so its column holds the previous cycle's record time and its own overrun bit is never
in any row; its time is attributed to the cycle before, its overrun is that time over the
budget, and the last cycle's record time comes with the end of the run (``end_of_run``).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass

import numpy as np

from rtcore.analysis.fault_figures import FaultFigures
from rtcore.records import Mode
from rtcore.runtime.timing import Histogram

# Tasks whose ``<task>_us`` column holds their previous run (rtcore.control.loop: the record
# task builds the row before the executive has timed it).
LAGGED_TASKS = ("record",)


def _pct(h: Histogram) -> dict:
    if h.n == 0:
        return {"median": None, "p99": None, "max": None}
    return {"median": h.percentile(50), "p99": h.percentile(99), "max": h.hi}


def _none_if_nan(v):
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else v


# -- what the figures are computed against -----------------------------------------------------
@dataclass(frozen=True)
class TaskSpec:
    name: str
    budget_us: float | None = None     # None: no budget known (no overrun from the time alone)
    every: int = 1                     # runs on cycles with k % every == 0


@dataclass(frozen=True)
class SummarySpec:
    """What the figures of a run are computed against: the period, the tasks (budget and rate,
    in the executive's order: bit i of the masks is task i), the scenario's faults, the
    tracking tolerance, the work cycle (the accommodation's hold), whether time was lockstep.
    Built from the run by ``from_run`` (rtcore sim, and the recorder, which writes it into
    the log's ``rtcore.run`` record as ``summary_spec``), read back by ``from_metadata``."""

    period_s: float
    tasks: tuple[TaskSpec, ...] = ()
    faults: tuple[dict, ...] = ()              # {"kind", "time_s"} of each scenario fault
    tolerance_rad: tuple[float, ...] | None = None
    work_cycle_s: float = 0.0
    lockstep: bool = False
    lagged: tuple[str, ...] = LAGGED_TASKS

    @property
    def first_fault_s(self) -> float | None:
        return min((float(f["time_s"]) for f in self.faults), default=None)

    @classmethod
    def from_run(cls, cfg, scenario, loop) -> SummarySpec:
        """The spec of a ``ControlLoop``'s run (its executive made), its config and scenario."""
        from rtcore.schema import to_plain

        ex = loop.executive
        if ex is not None:
            tasks = tuple(TaskSpec(t.name, float(t.budget_us), int(t.every)) for t in ex.tasks)
        else:
            tt = cfg.timing.tasks
            tasks = tuple(TaskSpec(n, float(tt[n].budget_us), int(tt[n].every)) for n in loop.layout.task_names)
        faults = ()
        if scenario is not None:
            faults = tuple({"kind": f.get("kind"), "time_s": float(f["time_s"])}
                           for f in (to_plain(scenario).get("faults") or ()))
        traj = getattr(loop, "trajectory", None)
        return cls(period_s=1.0 / cfg.timing.rate_hz, tasks=tasks, faults=faults,
                   tolerance_rad=tuple(float(x) for x in cfg.control.tolerance_rad),
                   work_cycle_s=float(traj.cycle_s) if traj is not None else 0.0,
                   lockstep=bool(ex is not None and ex.clock.is_lockstep))

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SummarySpec:
        return cls(period_s=float(d["period_s"]),
                   tasks=tuple(TaskSpec(t["name"], t.get("budget_us"), int(t.get("every", 1)))
                               for t in d.get("tasks", ())),
                   faults=tuple(dict(f) for f in d.get("faults", ())),
                   tolerance_rad=tuple(d["tolerance_rad"]) if d.get("tolerance_rad") is not None else None,
                   work_cycle_s=float(d.get("work_cycle_s", 0.0)), lockstep=bool(d.get("lockstep", False)),
                   lagged=tuple(d.get("lagged", LAGGED_TASKS)))

    @classmethod
    def from_metadata(cls, metadata: dict, task_names, *, faults=None, period_s: float | None = None,
                      lockstep: bool | None = None) -> SummarySpec:
        """The spec a log's metadata records: ``rtcore.run``'s ``summary_spec`` where the
        recorder wrote one; else (an older log, a recorder used directly) what the config,
        scenario and run records say, task budgets and rates from the config."""
        import yaml

        from rtcore.log.schemas import META_CONFIG, META_RUN, META_SCENARIO

        run = metadata.get(META_RUN, {})
        if "summary_spec" in run:
            try:
                return cls.from_dict(json.loads(run["summary_spec"]))
            except (ValueError, KeyError, TypeError):
                pass
        rate = float(run.get("rate_hz", 1000.0))
        try:
            plain = yaml.safe_load(metadata.get(META_CONFIG, {}).get("yaml") or "") or {}
        except yaml.YAMLError:
            plain = {}
        budgets = (plain.get("timing") or {}).get("tasks") or {}
        tasks = tuple(TaskSpec(n, (budgets.get(n) or {}).get("budget_us"), int((budgets.get(n) or {}).get("every", 1)))
                      for n in task_names)
        if faults is None:
            try:
                sc = yaml.safe_load(metadata.get(META_SCENARIO, {}).get("yaml") or "") or {}
            except yaml.YAMLError:
                sc = {}
            faults = sc.get("faults") or []
        tol = (plain.get("control") or {}).get("tolerance_rad")
        work = 0.0
        try:
            tr = json.loads(run.get("trajectory", "null")) or {}
            if tr.get("samples"):
                work = (int(tr["samples"]) - 1 - int(tr.get("loop_start", 0))) / rate
        except (ValueError, TypeError):
            pass
        return cls(period_s=period_s if period_s is not None else 1.0 / rate, tasks=tasks,
                   faults=tuple({"kind": f.get("kind"), "time_s": float(f.get("time_s", 0.0))} for f in faults),
                   tolerance_rad=tuple(tol) if tol else None, work_cycle_s=work,
                   lockstep=(run.get("lossless") == "true") if lockstep is None else lockstep)


def end_of_run(loop, result=None) -> dict:
    """What the rows cannot say about a run, at its end: the last cycle's times of the lagged
    tasks (the record task's), the cycles run, the work cycle of the trajectory in use then.
    The recorder writes it into the ``run_end`` event; ``rtcore sim`` takes it from the loop."""
    out: dict = {}
    ex = getattr(loop, "executive", None)
    if ex is not None:
        out["last_task_us"] = {n: s.last_ns * 1e-3 for n, s in ex.stats.tasks.items() if n in LAGGED_TASKS}
        out["cycles"] = int(result.cycles) if result is not None else int(ex.stats.cycles)
    traj = getattr(loop, "trajectory", None)
    if traj is not None:
        out["work_cycle_s"] = float(traj.cycle_s)
    return out


def supervisor_event(ev: dict) -> dict:
    """One supervisor decision as ``rtcore sim --json`` lists it (``supervisor_events``), from
    the fields of the ``supervisor`` event the loop logs (or the same of a SupervisorEvent)."""
    out = {"t_s": ev.get("t_s"), "decision": str(ev.get("decision", "")).lower(),
           "hypothesis": ev.get("hypothesis"), "reason": ev.get("reason")}
    if ev.get("importance"):
        out["importance"] = ev["importance"]
        out["ranking"] = ev.get("ranking")
    return out


# -- the timing table ---------------------------------------------------------------------------
@dataclass
class Attribution:
    """Per row of a batch (axis 0) and task (axis 1, the executive's order): whether the time
    the row reports for the task is a run (``ran``), its integer ns, whether that run
    overran, whether the task was skipped; and per row whether the cycle before it (whose
    lagged times the row reports) overran in any task (``cycle_over``; False where that cycle
    has no row)."""

    ran: np.ndarray
    ns: np.ndarray
    over: np.ndarray
    skipped: np.ndarray
    cycle_over: np.ndarray

    @property
    def n(self) -> int:
        return len(self.cycle_over)

    @classmethod
    def empty(cls, tasks: int) -> Attribution:
        z = np.zeros((0, tasks), bool)
        return cls(z, np.zeros((0, tasks), np.int64), z, z, np.zeros(0, bool))


def _ints(a: np.ndarray, default: int = 0) -> np.ndarray:
    """A column of small integers (masks, seq) as int64, NaN as ``default``."""
    nan = np.isnan(a)
    if nan.any():
        a = np.where(nan, default, a)
    return a.astype(np.int64)


class TaskSchedule:
    """Which task ran and overran in each row, by the executive's rules (see the module
    docstring); carries the previous row across batches, so any split of the rows gives the
    same attribution."""

    def __init__(self, columns, tasks, period_s: float, lagged=LAGGED_TASKS):
        ix = {c: i for i, c in enumerate(columns)}
        self.tasks = tuple(tasks)
        self.period_s = float(period_s)
        self._i_seq, self._i_t = ix.get("seq"), ix.get("t_s")
        self._i_om, self._i_sm = ix.get("overrun_mask"), ix.get("skipped_mask")
        cols = [ix.get(f"{t.name}_us") for t in self.tasks]
        self._have = np.array([c is not None for c in cols], bool)
        self._cols = [c if c is not None else 0 for c in cols]
        self._lag = np.array([t.name in lagged for t in self.tasks], bool)
        self._lag_bits = int(sum(1 << b for b, lag in enumerate(self._lag) if lag))
        self._every = np.array([max(1, int(t.every)) for t in self.tasks], np.int64)
        self._bits = np.arange(len(self.tasks), dtype=np.int64)
        self._budget_ns = np.array([t.budget_us * 1000.0 if t.budget_us is not None else math.inf
                                    for t in self.tasks])
        self._prev = None          # (seq, k, overrun mask, skipped mask) of the last row
        self.finished = False

    def _mask_col(self, rows, i) -> np.ndarray:
        return _ints(rows[:, i]) if i is not None else np.zeros(len(rows), np.int64)

    def attribute(self, rows: np.ndarray) -> Attribution:
        n = len(rows)
        if n == 0 or not self.tasks:
            return Attribution.empty(len(self.tasks)) if n == 0 else Attribution(
                *(np.zeros((n, 0), d) for d in (bool, np.int64, bool, bool)), np.zeros(n, bool))
        seq = _ints(rows[:, self._i_seq], -1) if self._i_seq is not None else np.full(n, -1, np.int64)
        t = rows[:, self._i_t] if self._i_t is not None else np.zeros(n)
        k = np.rint(np.nan_to_num(t) / self.period_s).astype(np.int64)
        om, sm = self._mask_col(rows, self._i_om), self._mask_col(rows, self._i_sm)
        p_seq, p_k, p_om, p_sm = self._prev if self._prev is not None else (-1, -1, 0, 0)
        pseq = np.concatenate(([p_seq], seq[:-1]))
        consecutive = (seq - pseq == 1) & (pseq >= 0)
        # The cycle whose lagged times a row reports: the row before when it is that cycle, else
        # a cycle without a row (skipped releases or dropped rows: its k is a guess, k - 1).
        owner_k = np.where(consecutive, np.concatenate(([p_k], k[:-1])), k - 1)
        owner_sm = np.where(consecutive, np.concatenate(([p_sm], sm[:-1])), 0)
        owner_om = np.concatenate(([p_om], om[:-1]))
        lag = self._lag
        # (rows, tasks): the cycle each reported time belongs to, and its skipped bits.
        kk = np.where(lag, owner_k[:, None], k[:, None])
        skb = (np.where(lag, owner_sm[:, None], sm[:, None]) >> self._bits) & 1
        us = rows[:, self._cols]
        ran = (kk % self._every == 0) & (skb == 0) & ~np.isnan(us) & self._have
        ran[:, lag] &= (seq > 0)[:, None]      # the first cycle reports no record time before it
        ns = np.rint(np.where(ran, us, 0.0) * 1000.0).astype(np.int64)
        over = np.where(lag, ran & (ns > self._budget_ns), ((om[:, None] >> self._bits) & 1) != 0)
        skipped = ((sm[:, None] >> self._bits) & 1) != 0
        lag_bits = (over & lag).astype(np.int64) @ (1 << self._bits) if self._lag_bits else np.zeros(n, np.int64)
        # The row before counts as a cycle once its lagged times are known (from this row).
        cycle_over = (owner_om | np.where(consecutive, lag_bits, 0)) != 0
        cycle_over[0] &= self._prev is not None
        self._prev = (int(seq[-1]), int(k[-1]), int(om[-1]), int(sm[-1]))
        return Attribution(ran, ns, over, skipped, cycle_over)

    def finish(self, end: dict | None = None) -> Attribution:
        """The last row's lagged times (``end["last_task_us"]``, of the cycle the run ended
        with: ``end["cycles"]`` says whether that is the last row), and the last row as a cycle."""
        self.finished = True
        nt = len(self.tasks)
        if self._prev is None:
            return Attribution.empty(nt)
        seq, k, om, sm = self._prev
        end = end or {}
        last = end.get("last_task_us") or {}
        cycles = end.get("cycles")
        owned = cycles is None or int(cycles) == seq + 1
        ran, ns, over = np.zeros((1, nt), bool), np.zeros((1, nt), np.int64), np.zeros((1, nt), bool)
        lag_bits = 0
        for b, spec in enumerate(self.tasks):
            v = last.get(spec.name) if self._lag[b] else None
            if v is None or math.isnan(v) or (owned and (k % spec.every or (sm >> b) & 1)):
                continue
            ran[0, b], ns[0, b] = True, round(v * 1000.0)
            over[0, b] = ns[0, b] > self._budget_ns[b]
            lag_bits |= int(over[0, b]) << b
        return Attribution(ran, ns, over, np.zeros((1, nt), bool),
                           np.array([(om | (lag_bits if owned else 0)) != 0]))


def _add_ns(h: Histogram, ns: np.ndarray) -> None:
    """``Histogram.add_many_ns``, with the bin counts of a small batch added one by one (the
    writer drains ~10 rows a poll at 1 kHz; converting the whole bin list costs more)."""
    if ns.size == 0:
        return
    if ns.size > 64:
        h.add_many_ns(ns)
        return
    counts = h.counts
    for b in h._add_moments_many_ns(ns).tolist():
        counts[b] += 1


class TaskTiming:
    """The timing table: each task's histogram over the cycles it ran, its runs, overruns,
    skips, and the cycles with any overrun; folded from ``TaskSchedule`` attributions (a row
    range of one: the writer's per-second windows fold the same attribution)."""

    def __init__(self, tasks):
        self.tasks = tuple(tasks)
        self.hist = {t.name: Histogram() for t in self.tasks}
        self.runs = {t.name: 0 for t in self.tasks}
        self.overruns = {t.name: 0 for t in self.tasks}
        self.skipped = {t.name: 0 for t in self.tasks}
        self.overrun_cycles = 0

    def fold(self, att: Attribution, lo: int = 0, hi: int | None = None) -> None:
        hi = att.n if hi is None else hi
        if hi <= lo or not self.tasks:
            return
        ran, ns = att.ran[lo:hi], att.ns[lo:hi]
        runs = ran.sum(axis=0).tolist()
        overs = att.over[lo:hi].sum(axis=0).tolist()
        skips = att.skipped[lo:hi].sum(axis=0).tolist()
        for j, t in enumerate(self.tasks):
            name = t.name
            if runs[j]:
                _add_ns(self.hist[name], ns[:, j][ran[:, j]])
                self.runs[name] += runs[j]
            self.overruns[name] += overs[j]
            self.skipped[name] += skips[j]
        self.overrun_cycles += int(np.count_nonzero(att.cycle_over[lo:hi]))

    def table(self) -> dict:
        """{task: {median_us, p99_us, max_us, budget_us, overruns, runs, skipped}}, the names
        of ``rtcore sim --json``'s ``timing``; None for a task that never ran."""
        out = {}
        for t in self.tasks:
            h = self.hist[t.name]
            out[t.name] = {"median_us": h.percentile(50) if h.n else None,
                           "p99_us": h.percentile(99) if h.n else None,
                           "max_us": h.hi if h.n else None, "budget_us": t.budget_us,
                           "overruns": self.overruns[t.name], "runs": self.runs[t.name],
                           "skipped": self.skipped[t.name]}
        return out


# -- all of it -------------------------------------------------------------------------------------
class RunFigures:
    """Detection, remedies, accommodation and the timing table of one run, folded from its
    rows (``add_rows``, any split), the supervisor's decisions (``add_supervisor_event``) and
    the end of the run (``finish``): the figures ``rtcore sim --json`` reports, by the names
    it reports them under; the log writer folds the same rows through one of these."""

    def __init__(self, columns, spec: SummarySpec):
        self.columns = tuple(columns)
        self.spec = spec
        self.schedule = TaskSchedule(self.columns, spec.tasks, spec.period_s, spec.lagged)
        self.timing = TaskTiming(spec.tasks)
        tol, per = spec.tolerance_rad, spec.period_s
        self.per_fault = [FaultFigures(self.columns, float(f["time_s"]), tol, per) for f in spec.faults]
        first = spec.first_fault_s
        self.headline = next((f for f in self.per_fault if f.fault_s == first), None) \
            or FaultFigures(self.columns, None, tol, per)
        self.supervisor_events: list[dict] = []
        self.end: dict = {}
        self._finished = False

    def add_rows(self, rows: np.ndarray) -> Attribution:
        att = self.schedule.attribute(rows)
        self.timing.fold(att)
        if len(rows):
            for f in {id(f): f for f in (*self.per_fault, self.headline)}.values():
                f.add_rows(rows)
        return att

    def add_supervisor_event(self, ev: dict) -> None:
        if len(self.supervisor_events) < 1000:
            self.supervisor_events.append(supervisor_event(ev))

    def finish(self, end: dict | None = None) -> Attribution | None:
        """The end of the run (``end_of_run``'s fields); once, later calls do nothing."""
        if self._finished:
            return None
        self._finished = True
        self.end = dict(end or {})
        att = self.schedule.finish(self.end)
        self.timing.fold(att)
        return att

    @property
    def hold_s(self) -> float:
        return float(self.end.get("work_cycle_s", self.spec.work_cycle_s))

    def result(self) -> dict:
        self.finish(self.end)
        out = self.headline.result(self.hold_s)
        out["supervisor_events"] = list(self.supervisor_events)
        out["overrun_cycles"] = self.timing.overrun_cycles
        out["timing"] = self.timing.table()
        return out

    def fault_reports(self) -> list[dict]:
        """Each scenario fault's detection and first remedy (``rtlog info``'s fault lines)."""
        out = []
        for spec, f in zip(self.spec.faults, self.per_fault):
            r = f.result(self.hold_s)
            fr = r["first_remedy"]
            out.append({"kind": spec.get("kind"), "time_s": f.fault_s, "in_log": r["fault_in_run"],
                        "detected": r["detected"], "detected_t_s": r["detection_time_s"],
                        "detection_delay_s": r["detection_delay_s"], "false_alarms": r["false_alarms"],
                        "remedy_t_s": fr["t_s"] if fr else None, "remedy": fr["remedy"] if fr else None,
                        "remedy_mode": fr["mode"] if fr else None, "remedy_delay_s": r["remedy_delay_s"],
                        "accommodation_delay_s": r["accommodation_delay_s"]})
        return out


class RunSummary:
    """What a log's rows say about the run, accumulated batch by batch (writer, recover, info).

    Sequence gaps, alarm-mask, mode and decision transitions, wake-up latency, and a
    ``RunFigures`` fold (detection, remedies, accommodation, the timing table: the figures
    ``rtcore sim --json`` reports, by the same code). ``spec``: what those are computed
    against (``SummarySpec``); without one, a spec of the tasks without budgets, the
    ``scenario_faults`` and no tolerance."""

    def __init__(self, columns, task_names, scenario_faults=(), period_s: float = 1e-3, *,
                 lockstep: bool = False, spec: SummarySpec | None = None):
        self.columns = tuple(columns)
        self.ix = {c: i for i, c in enumerate(self.columns)}
        self.task_names = tuple(task_names)
        if spec is None:
            spec = SummarySpec(period_s=period_s, tasks=tuple(TaskSpec(t) for t in self.task_names),
                               faults=tuple({"kind": f.get("kind"), "time_s": float(f.get("time_s", 0.0))}
                                            for f in scenario_faults),
                               lockstep=lockstep)
        self.spec = spec
        self.period_s = spec.period_s
        self.lockstep = spec.lockstep     # wake-up latency means nothing under a lockstep clock
        self.figures = RunFigures(self.columns, spec)
        self.records = 0
        self.first_seq = self.last_seq = None
        self.gaps: list[list[int]] = []
        self.missing = 0
        self.first_t = self.last_t = None
        self.first_stamp = self.last_stamp = None
        self.wake = Histogram()
        self.clamped_cycles = 0
        self.alarms: list[dict] = []
        self.modes: list[dict] = []
        self.decisions: list[dict] = []
        self._prev = {"alarm_mask": 0, "mode": 0, "decision": 0}
        self.events: dict[str, int] = {}
        self.safe_stops: list[dict] = []
        self.stop: dict = {}

    def add_rows(self, rows: np.ndarray) -> Attribution:
        """Fold a batch of rows; returns the timing attribution of its rows."""
        att = self.figures.add_rows(rows)
        self.add_log_rows(rows)
        return att

    def add_log_rows(self, rows: np.ndarray) -> None:
        """What only a log has of a batch of rows (sequence, transitions, clamping, wake-up
        latency), without the figures: the writer folds those in larger chunks
        (``figures.add_rows``), as their numpy work costs per call, not per row."""
        if len(rows) == 0:
            return
        ix = self.ix
        seq = rows[:, ix["seq"]].astype(np.int64)
        prev = self.last_seq
        if prev is not None:
            seq_all = np.concatenate([[prev], seq])
        else:
            seq_all = seq
            self.first_seq = int(seq[0])
            self.first_t = float(rows[0, ix["t_s"]])
            self.first_stamp = int(rows[0, ix["stamp_ns"]])
        d = np.diff(seq_all)
        for i in np.flatnonzero(d != 1):
            if len(self.gaps) < 1000:
                self.gaps.append([int(seq_all[i]), int(d[i] - 1)])
            if d[i] > 1:
                self.missing += int(d[i] - 1)
        self.last_seq = int(seq[-1])
        self.last_t = float(rows[-1, ix["t_s"]])
        self.last_stamp = int(rows[-1, ix["stamp_ns"]])
        self.records += len(rows)
        t_s = rows[:, ix["t_s"]]
        stamps = rows[:, ix["stamp_ns"]]
        for name, key, out in (("alarm_mask", "mask", self.alarms), ("mode", "mode", self.modes),
                               ("decision", "decision", self.decisions)):
            if name not in ix:
                continue
            v = np.nan_to_num(rows[:, ix[name]]).astype(np.int64)
            v_all = np.concatenate([[self._prev[name]], v])
            for i in np.flatnonzero(np.diff(v_all) != 0):
                if len(out) < 1000:
                    out.append({"cycle": int(seq[i]), "t_s": float(t_s[i]),
                                "stamp_ns": int(stamps[i]) if stamps[i] == stamps[i] else 0,
                                "from": int(v_all[i]), key: int(v[i])})
            self._prev[name] = int(v[-1])
        if "clamp_mask" in ix:
            self.clamped_cycles += int(np.count_nonzero(np.nan_to_num(rows[:, ix["clamp_mask"]])))
        add_w = self.wake.add
        for v in ([] if self.lockstep else rows[:, ix["wake_latency_us"]].tolist()):
            if not math.isnan(v):
                add_w(v)

    def add_event(self, ev: dict) -> None:
        k = ev.get("kind", "")
        self.events[k] = self.events.get(k, 0) + 1
        stopped = k == "safe_stop" or (k == "run_end" and ev.get("reason") in (
            "safe_stop", "deadline_misses", "task_error"))
        if stopped and len(self.safe_stops) < 100:
            self.safe_stops.append({kk: ev.get(kk) for kk in ("cycle", "t_s", "reason", "detail") if kk in ev})
        if k == "supervisor":
            self.figures.add_supervisor_event(ev)
        if k == "run_end":
            self.stop = {kk: v for kk, v in ev.items() if kk not in ("kind",)}
            self.figures.end = dict(ev.get("end_of_run") or {})

    def finish(self) -> Attribution | None:
        """The end of the run (the ``run_end`` event's ``end_of_run``, if it came); returns the
        attribution of the last cycle's lagged times (None if already finished)."""
        return self.figures.finish(self.figures.end)

    def fault_report(self) -> list[dict]:
        return self.figures.fault_reports()

    def result(self, **extra) -> dict:
        self.finish()
        fig = self.figures.result()
        tm = self.figures.timing
        span = (self.last_t - self.first_t) if self.records else 0.0
        stamp_span = (self.last_stamp - self.first_stamp) if self.records else 0
        tasks = {}
        for t, row in fig.pop("timing").items():
            h = tm.hist[t]
            tasks[t] = {**{k: _none_if_nan(v) for k, v in h.summary().as_dict().items()}, **row,
                        "histogram": h.to_dict()}
        return {
            "records": self.records, "first_seq": self.first_seq, "last_seq": self.last_seq,
            "missing_records": self.missing, "seq_gaps": self.gaps,
            "first_t_s": self.first_t, "last_t_s": self.last_t,
            "duration_s": span + self.period_s if self.records else 0.0,
            "first_stamp_ns": self.first_stamp, "last_stamp_ns": self.last_stamp,
            "rate_hz": (self.records - 1) / (stamp_span * 1e-9) if self.records > 1 and stamp_span > 0 else None,
            "clamped_cycles": self.clamped_cycles, "overrun_cycles": fig.pop("overrun_cycles"),
            "alarms": self.alarms, "modes": self.modes, "decisions": self.decisions,
            "faults": self.fault_report(), "events": self.events, "safe_stops": self.safe_stops,
            "stop": self.stop,
            "figures": fig,
            "spec": self.spec.as_dict(),
            "timing": {
                "wake_latency_us": dict(self.wake.summary().as_dict(), histogram=self.wake.to_dict()),
                "tasks": tasks,
            },
            **extra,
        }


_MODE_NAMES = {m.value: m.name.lower() for m in Mode}




