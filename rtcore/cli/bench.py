"""``rtcore bench``: the full controller cycle on the wall clock, beside a baseline of the same run.

The benchmark runs the real loop (``rtcore.cli.wiring.run_sim`` wiring with a ``WallClock``, the
configured real-time set-up and a recorder) for a given duration and reports what the
executive measured: wake-up latency, response time (release -> end of the HAL write),
cycle compute, per-task time, deadline misses and skipped periods.

Beside it, in parallel and on another CPU when there is one, it measures a baseline:
rt-tests' ``cyclictest`` (a C thread sleeping to absolute deadlines) when installed,
else the same executive on the same WallClock running one task that does nothing. The
baseline sees the same machine noise, so the ratio of the two means something on a
shared machine when the absolute figures do not.

Also recorded: the machine (kernel, CPU, Python), the date, and how busy the machine was
during the run (from /proc/stat: all CPUs, this process, the baseline, everything else).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import gc
import json
import math
import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from rtcore import compiled
from rtcore.cli.bench_baseline import (
    Baseline,
    BaselineProcess,
    choose_baseline,
    count_over,
    cpu_reference_us,
    figures,
    machine_info,
    other_cpus,
    pool_histograms,
)
from rtcore.config import RtcoreConfig
from rtcore.records import BoundedTrace, TraceBuffer
from rtcore.runtime.clock import WallClock
from rtcore.runtime.executive import ExecutiveStats
from rtcore.runtime.realtime import RealtimeSession
from rtcore.runtime.timing import Histogram

# Budgets from a run: a task's p99.9 on this machine, with a margin for the slower hours of a
# shared host, rounded up. A budget below the p99 is overrun every hundredth cycle or more, and
# its overrun count and warnings then say nothing about an anomaly.
BUDGET_PERCENTILE = 99.9
BUDGET_MARGIN = 1.25
BUDGET_STEP_US = 10.0


def suggest_budgets(stats: ExecutiveStats, period_us: float, *, percentile: float = BUDGET_PERCENTILE,
                    margin: float = BUDGET_MARGIN, step_us: float = BUDGET_STEP_US) -> dict:
    """Per-task budgets measured in ``stats``: ceil(p<percentile> x margin / step) x step, us.

    Returns {rule, tasks: {name: {budget_us, measured_us, configured_us, overruns}}, sum_us,
    period_us, fits_period}; a task that never ran gets budget_us None (keep the configured
    one) and is left out of the sum. ``sum_us`` is a cycle in which every task runs at its
    budget: ``fits_period`` says whether that still ends inside the period.
    """
    if not (margin >= 1.0 and step_us > 0.0 and 0.0 < percentile < 100.0):
        raise ValueError(f"margin {margin} (>= 1), step {step_us} (> 0), percentile {percentile} (0..100)")
    tasks, total = {}, 0.0
    for name, ts in stats.tasks.items():
        budget = None
        p = ts.time_us.percentile(percentile) if ts.time_us.n else math.nan
        if not math.isnan(p):
            budget = math.ceil(p * margin / step_us - 1e-9) * step_us
            total += budget
        tasks[name] = {"budget_us": budget, "measured_us": p, "configured_us": ts.budget_us,
                       "overruns": ts.overruns}
    return {"rule": f"p{percentile:g} x {margin:g}, rounded up to {step_us:g} us", "tasks": tasks,
            "sum_us": total, "period_us": period_us, "fits_period": total <= period_us}


def budgets_yaml(suggested: dict, configured: dict) -> str:
    """The ``timing.tasks`` block of config/rtcore.yaml with the suggested budgets (``configured``:
    TimingConfig.tasks, whose ``every`` / ``optional`` are kept; a task without a suggestion keeps
    its budget)."""
    lines = ["  tasks:"]
    for name, tb in configured.items():
        got = suggested["tasks"].get(name, {}).get("budget_us")
        fields = [f"budget_us: {got if got is not None else tb.budget_us:g}"]
        if tb.every != 1:
            fields.append(f"every: {tb.every}")
        if tb.optional:
            fields.append("optional: true")
        lines.append(f"    {name + ':':<10} {{{', '.join(fields)}}}")
    return "\n".join(lines)




LOCKSTEP_REFERENCE_MAX_S = 60.0      # each of the two lockstep runs, before and after


def lockstep_run(cfg: RtcoreConfig, scenario, *, duration_s: float, cpus: tuple[int, ...] = (),
                 recording: bool = True, reference=(None, None, None)):
    """The cycle run back to back under the lockstep clock (no sleeping between cycles) on
    ``cpus``, the collector off when ``timing.realtime.gc_disable`` (as in the wall-clock
    loop): the executive's stats of the code's cost with warm caches. ``recording``: into
    the in-memory TraceBuffer (a lockstep run cannot use the MCAP recorder's lossy ring: it
    outruns the writer; ``duration_s`` is at most LOCKSTEP_REFERENCE_MAX_S, so its rows are
    at most 60 000), else none. ``reference``: (trajectory, kp, kv) as the wall-clock run's."""
    from rtcore.cli.wiring import run_sim

    traj, kp, kv = reference

    before = os.sched_getaffinity(0)
    gc_was_on = gc.isenabled()
    try:
        if cpus:
            with contextlib.suppress(OSError):   # as the session: a CPU not here is reported there
                os.sched_setaffinity(0, cpus)
        if cfg.timing.realtime.gc_disable:
            gc.collect()
            gc.disable()
        run = run_sim(cfg, scenario, trajectory=traj, kp=kp, kv=kv, duration_s=duration_s,
                      make_sink=TraceBuffer if recording else None)
    finally:
        if gc_was_on:
            gc.enable()
        os.sched_setaffinity(0, before)
    return run.loop.executive.stats


def lockstep_reference(before: ExecutiveStats, after: ExecutiveStats, wall: ExecutiveStats,
                       duration_s: float, cpus, recorder: str) -> dict:
    """The bench's ``lockstep_reference``: the same cycles back to back just before and just
    after the wall-clock run (each ``duration_s``), pooled; the wall-clock median compute over
    their median is what the idle time between cycles costs (docs/realtime.md). The
    medians before and after show how far the machine's speed drifted meanwhile, as
    ``cpu_reference_us`` does."""
    pooled = pool_histograms([before.cycle_compute_us, after.cycle_compute_us])
    tasks = {n: figures(pool_histograms([before.tasks[n].time_us, after.tasks[n].time_us])) for n in before.tasks}
    return {"duration_s": duration_s, "cycles": before.cycles + after.cycles, "cpus": list(cpus),
            "recorder": recorder,
            "median_before_us": before.cycle_compute_us.percentile(50),
            "median_after_us": after.cycle_compute_us.percentile(50),
            "cycle_compute_us": figures(pooled), "tasks": tasks,
            "wall_to_lockstep": wall.cycle_compute_us.percentile(50) / pooled.percentile(50)}


def _process_cpu_s(pid: int) -> float:
    """User + system CPU time of process ``pid`` (a zombie keeps its times until reaped)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return math.nan


@dataclass(frozen=True)
class CpuSnapshot:
    """Cumulative CPU time, s: the machine's (/proc/stat), this process's, the baseline's."""

    busy_s: float
    steal_s: float
    total_s: float
    own_s: float
    baseline_s: float

    @classmethod
    def take(cls, baseline_pid: int | None = None) -> CpuSnapshot:
        busy = steal = total = math.nan
        with contextlib.suppress(OSError, ValueError, IndexError):
            f = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
            hz = os.sysconf("SC_CLK_TCK")
            total = sum(f[:8]) / hz
            busy = total - (f[3] + f[4]) / hz         # minus idle and iowait
            steal = f[7] / hz
        t = os.times()
        base = _process_cpu_s(baseline_pid) if baseline_pid is not None else 0.0
        return cls(busy, steal, total, t.user + t.system, base)


def load_report(a: CpuSnapshot, b: CpuSnapshot) -> dict:
    """How busy the machine was between two snapshots, in % of all CPUs' time."""
    span = b.total_s - a.total_s

    def pct(x):
        return 100.0 * x / span if span > 0 else math.nan

    busy, own, base = b.busy_s - a.busy_s, b.own_s - a.own_s, b.baseline_s - a.baseline_s
    return {"cpu_busy_pct": pct(busy), "cpu_steal_pct": pct(b.steal_s - a.steal_s),
            "own_cpu_pct": pct(own), "baseline_cpu_pct": pct(base),
            "other_cpu_pct": pct(busy - own - base), "loadavg": list(os.getloadavg())}


# -- the cycles in which the supervisor decided --------------------------------------------------
class DecisionCycles:
    """The cycles in which the supervisor decided, above all the alarm cycle (its TRIGGER):
    each task's time in that cycle and whether the cycle missed its deadline.

    Nothing is added to the other cycles. ``install(loop)`` (before the run) swaps the
    supervisor's ``events`` list for one whose ``append`` notes the cycle in progress; a
    decision then arms a one-shot stand-in for the loop's HAL whose next ``read`` (cycle k + 1)
    takes cycle k's task times (``TaskStats.last_ns``) and deadline (the executive counts a
    miss between the two cycles) and puts the HAL back. That capture is in cycle k + 1's read
    task time. ``finish()`` takes a decision of the run's last cycle. Under a lockstep clock
    no deadline is counted, so ``deadline_missed`` is then false.
    """

    def __init__(self):
        self.cycles: list[dict] = []
        self._loop = None
        self._pending: dict | None = None

    def install(self, loop) -> None:
        sup = loop.supervisor
        if sup is None:
            return
        self._loop = loop
        tap = _EventTap(sup.events, self._on_event)
        sup.events = tap

    def _on_event(self, ev) -> None:
        loop = self._loop
        ex = loop.executive
        if self._pending is not None and self._pending["cycle"] == ex.cycle:
            self._pending["decisions"].append(ev.decision.name.lower())
            return
        if self._pending is not None:          # a decision in the cycle after another
            self._capture()
        self._pending = {"cycle": ex.cycle, "t_s": ev.t_s, "decisions": [ev.decision.name.lower()],
                         "wake_latency_us": ex.wake_latency_ns / 1000.0,
                         "_misses": ex.stats.deadline_misses}
        loop.hal = _ReadOnce(loop.hal, self._read_after)

    def _read_after(self, hal) -> None:
        self._loop.hal = hal
        self._capture()

    def _capture(self) -> None:
        entry, self._pending = self._pending, None
        ex = self._loop.executive
        period_us = ex.period_ns / 1000.0
        tasks = {n: ts.last_ns / 1000.0 for n, ts in ex.stats.tasks.items()}
        compute = sum(tasks.values())
        entry.update(tasks_us=tasks, compute_us=compute,
                     end_after_release_us=entry["wake_latency_us"] + compute, period_us=period_us,
                     over_budget=[n for n, ts in ex.stats.tasks.items() if ts.last_ns > ts.budget_us * 1000.0],
                     deadline_missed=ex.stats.deadline_misses > entry.pop("_misses"))
        self.cycles.append(entry)

    def finish(self) -> None:
        """After the run: a decision of its last cycle, and the loop's HAL put back."""
        if self._pending is not None:
            hal = self._loop.hal
            if isinstance(hal, _ReadOnce):
                self._loop.hal = hal.hal
            self._capture()

    @property
    def alarm_cycle(self) -> dict | None:
        """The cycle in which the supervisor triggered (None: it never did)."""
        return next((c for c in self.cycles if "trigger" in c["decisions"]), None)


class _EventTap(list):
    """The supervisor's event list, calling ``on_event`` on each decision as it is appended."""

    def __init__(self, events, on_event):
        super().__init__(events)
        self._on_event = on_event

    def append(self, ev) -> None:
        super().append(ev)
        self._on_event(ev)


class _ReadOnce:
    """The loop's HAL for one cycle: its first ``read`` calls ``before(hal)`` first."""

    def __init__(self, hal, before):
        self.hal = hal
        self.write = hal.write
        self._before = before

    def read(self):
        self._before(self.hal)
        return self.hal.read()

    def __getattr__(self, name):
        return getattr(self.hal, name)


# -- the benchmark ----------------------------------------------------------------------------
@dataclass
class BenchResult:
    report: dict
    stats: ExecutiveStats
    clock: WallClock
    baseline: Baseline | None


def _progress_process(duration_s: float) -> subprocess.Popen | None:
    """Elapsed time on stderr, from another process: the control process stays single-threaded."""
    step = max(1.0, min(10.0, duration_s / 6))
    code = ("import sys, time\n"
            f"d, s = {duration_s!r}, {step!r}\n"
            "t = s\n"
            "while t < d:\n"
            "    time.sleep(s)\n"
            "    print(f'rtcore bench: {t:.0f} / {d:.0f} s', file=sys.stderr, flush=True)\n"
            "    t += s\n")
    try:
        return subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.DEVNULL)
    except OSError:
        return None


def run_bench(cfg: RtcoreConfig, scenario, *, duration_s: float, backend: str = "sim",
              recording: str | None = "trace", log_path=None, baseline: str | None = "auto",
              on_setup: Callable[[RealtimeSession], None] | None = None,
              progress: bool = True, on_loop=None, lockstep: bool = True,
              live: tuple[str, int] | None = None, live_client: bool = False) -> BenchResult:
    """Run the controller on the WallClock for ``duration_s`` and measure a baseline beside it.

    ``recording``: "mcap" (the MCAP recorder writing ``log_path`` from its writer process,
    rows dropped rather than waited for), "trace" (in memory: a ``BoundedTrace``, constant
    memory for any duration, as ``rtcore run`` without a log) or None (off).
    ``on_setup`` is called with the real-time session once it is in force, just before
    the first cycle (to print its items); ``on_loop`` is ``run_sim``'s. ``lockstep``: run
    the same cycles back to back before and after (``lockstep_reference``; sim backend only).
    The reference is the scenario's, as ``rtcore sim`` runs it (the planned trajectory of a
    ``reference: planned`` scenario, with its gains). ``live``: serve the run on the Foxglove
    WebSocket protocol (with "mcap" recording); ``live_client``: and connect a client to it
    for the whole run, subscribed to every channel, in a process of its own
    (``python -m rtcore.log.live``): what a connected viewer costs the loop.
    """
    from rtcore.cli.wiring import planned_trajectory, run_sim
    from rtcore.log.recorder import recorder_of

    reference = planned_trajectory(cfg, scenario)
    traj, kp, kv = reference

    t = cfg.timing
    rt = t.realtime
    clock = WallClock.from_timing(t)
    session = RealtimeSession(rt)
    kind = choose_baseline(baseline) if baseline is not None else None
    base_proc = (BaselineProcess(kind, duration_s, t.period_ns, t.spin_us, rt, other_cpus(rt.cpus))
                 if kind is not None else None)
    snaps: list[CpuSnapshot] = []
    started = _dt.datetime.now(_dt.UTC)
    lockstep = lockstep and backend == "sim"
    lockstep_s = min(duration_s, LOCKSTEP_REFERENCE_MAX_S)

    def back_to_back_run():
        return lockstep_run(cfg, scenario, duration_s=lockstep_s, cpus=rt.cpus, recording=recording is not None,
                            reference=reference)

    lockstep_before = back_to_back_run() if lockstep else None
    reference_before = cpu_reference_us()        # right around the wall-clock run

    @contextlib.contextmanager
    def around_run():
        # Helpers start before the session so that they do not inherit SCHED_FIFO or the mask.
        if base_proc is not None:
            base_proc.start()
        prog = _progress_process(duration_s) if progress else None
        try:
            with session:
                if on_setup is not None:
                    on_setup(session)
                snaps.append(CpuSnapshot.take(base_proc.pid if base_proc is not None else None))
                yield
                snaps.append(CpuSnapshot.take(base_proc.pid if base_proc is not None else None))
        finally:
            if prog is not None and prog.poll() is None:
                prog.terminate()
                prog.wait()

    decisions = DecisionCycles()
    client: list[subprocess.Popen] = []

    def install(loop):
        decisions.install(loop)
        if on_loop is not None:
            on_loop(loop)
        rec = recorder_of(loop.sink)
        if live_client and rec is not None and rec.live is not None:
            # Started before the real-time set-up, so that it inherits neither SCHED_FIFO nor the CPU.
            client.append(subprocess.Popen(
                [sys.executable, "-m", "rtcore.log.live", f"{rec.live[0]}:{rec.live_port}", str(duration_s + 5.0)],
                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True))

    try:
        run = run_sim(cfg, scenario, trajectory=traj, kp=kp, kv=kv, duration_s=duration_s, backend=backend, clock=clock,
                      make_sink=BoundedTrace if recording == "trace" else None,
                      log_path=log_path if recording == "mcap" else None, around_run=around_run,
                      on_loop=install, live=live if recording == "mcap" else None)
        decisions.finish()
        base = base_proc.finish(timeout_s=duration_s + 30.0) if base_proc is not None else None
    finally:
        if base_proc is not None:
            base_proc.kill()
        client_got = None
        for proc in client:
            proc.terminate()
            out, _ = proc.communicate(timeout=10.0)
            client_got = json.loads(out.strip().splitlines()[-1]) if out.strip() else {"error": "no output"}
    reference_after = cpu_reference_us()
    stats = run.loop.executive.stats
    alarm_s, t_fault = run.loop.alarm_time_s, scenario.first_fault_s
    back_to_back = (lockstep_reference(lockstep_before, back_to_back_run(), stats, lockstep_s, rt.cpus,
                                       "TraceBuffer (in memory)" if recording is not None else "off")
                    if lockstep else None)
    sink = run.loop.sink
    sink_recorder = recorder_of(sink)
    if recording == "mcap":
        rec = {"recorder": f"McapRecorder (writer process) -> {log_path}",
               "dropped": int(sink.dropped_rows), "log_bytes": Path(log_path).stat().st_size}
    elif recording == "trace":
        rec = {"recorder": "BoundedTrace (in memory)", "dropped": sink.dropped, "trace": sink.describe()}
    else:
        rec = {"recorder": "off", "dropped": 0}
    rec.update(on=recording is not None, rows=stats.cycles - rec["dropped"] if recording else 0)
    if recording == "mcap" and live is not None:
        rec["live"] = {**(sink_recorder.live_stats() or {}), "client": client_got}
    report = {
        "date": started.isoformat(timespec="seconds"),
        "machine": machine_info(),
        "scenario": scenario.name,
        "backend": backend,
        "duration_s": duration_s,
        "rate_hz": t.rate_hz,
        "spin_us": t.spin_us,
        "sleep_slice_us": t.sleep_slice_us,
        "sleeps": clock.sleeps,
        "stop_reason": run.result.reason.value,
        "stop_detail": run.result.detail,
        "recording": rec,
        "cycles": stats.cycles,
        "deadline_misses": stats.deadline_misses,
        "deadline_miss_pct": 100.0 * stats.deadline_misses / stats.cycles if stats.cycles else math.nan,
        "skipped_periods": stats.skipped_periods,
        "longest_miss_streak": stats.longest_miss_streak,
        "overruns": stats.overruns,
        "wake_latency_us": figures(stats.wake_latency_us),
        "wake_later_than_period": count_over(stats.wake_latency_us, t.period_ns / 1000.0),
        "response_time_us": figures(stats.response_time_us),
        "cycle_compute_us": figures(stats.cycle_compute_us),
        # The first cycle against the run's p99: no kernel compiles in it (rtcore.compiled).
        "first_cycle_compute_us": stats.first_cycle_compute_us,
        # What loading the compiled kernels cost this process at start-up (a cold cache compiles).
        "kernels": compiled.load().as_dict(),
        # The HAL's simulated hardware, run after each cycle (the sim backend's physics).
        "between_cycles_us": figures(stats.between_cycles_us),
        # The executive folding a batch of raw times into the histograms (a series a slack).
        "accounting_us": figures(stats.accounting_us),
        # The CPU's speed before and after, and the compute median in units of it.
        "cpu_reference_us": {"before": reference_before, "after": reference_after},
        "cycle_compute_per_reference": (stats.cycle_compute_us.percentile(50)
                                        / (0.5 * (reference_before + reference_after))),
        "tasks": {n: dict(figures(s.time_us), budget_us=s.budget_us, overruns=s.overruns,
                          skipped=s.skipped) for n, s in stats.tasks.items()},
        "suggested_budgets": suggest_budgets(stats, t.period_ns / 1000.0),
        # The cycle's work depends on the estimator's state (an alarm reconfigures the
        # controller and the network learns at its fault rate): a run is compared only with
        # runs in which the same happened.
        "detection": {"armed_at_s": getattr(run.loop.fault_estimator, "armed_at_s", None),
                      "rows_without_baseline": getattr(run.loop.fault_estimator, "rows_without_baseline", 0),
                      "alarm_time_s": alarm_s, "reconfigured_at_s": run.loop.reconfigured_at_s,
                      "scenario_faults": len(scenario.faults),
                      "false_alarm": alarm_s is not None and (t_fault is None or alarm_s < t_fault)},
        # The supervisor's trigger (the alarm cycle) and its other decisions: each task's time
        # in that cycle, whether it missed its deadline (DecisionCycles).
        "alarm_cycle": decisions.alarm_cycle,
        "supervisor_cycles": decisions.cycles,
        "lockstep_reference": back_to_back,
        "compute_wall_to_lockstep": back_to_back["wall_to_lockstep"] if back_to_back else None,
        "sleep_overshoot_us": figures(clock.sleep_overshoot_us),
        "late_sleeps": clock.late_sleeps,
        "realtime": session.as_list(),
        "baseline": base.as_dict(t.period_ns / 1000.0) if base is not None else None,
        "load": load_report(snaps[0], snaps[1]) if len(snaps) >= 2 else None,
    }
    if base is not None and base.wake_latency_us.n:
        ours, theirs = report["wake_latency_us"]["p99"], base.wake_latency_us.percentile(99)
        report["wake_p99_ratio"] = ours / theirs if theirs > 0 else math.nan
    return BenchResult(report, stats, clock, base)



# -- the figure -------------------------------------------------------------------------------
def bench_figure(result: BenchResult, out_png, *, title: str = "") -> None:
    """Histograms (fraction of cycles per log-spaced bin): wake-up latency beside the
    baseline's, response time, cycle compute, per-task time."""
    from rtcore.analysis.plots import _pyplot

    plt = _pyplot()
    stats = result.stats
    fig, axes = plt.subplots(2, 2, figsize=(12, 8))

    def step(ax, h: Histogram, label: str):
        edges, counts = h.bins()
        if counts:
            ax.step(edges, [c / h.n for c in counts], where="pre", label=label)

    ax = axes[0, 0]
    step(ax, stats.wake_latency_us, "rtcore (WallClock)")
    if result.baseline is not None:
        step(ax, result.baseline.wake_latency_us, f"baseline: {result.baseline.name}")
    step(ax, result.clock.sleep_overshoot_us, "sleep overshoot (before spin)")
    ax.set_title("wake-up latency")
    for ax, h, name in ((axes[0, 1], stats.response_time_us, "response time (release -> write)"),
                        (axes[1, 0], stats.cycle_compute_us, "cycle compute")):
        step(ax, h, name)
        ax.set_title(name)
    ax = axes[1, 1]
    for n, s in stats.tasks.items():
        step(ax, s.time_us, n)
    ax.set_title("per-task time")
    for ax in axes.flat:
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("us")
        ax.set_ylabel("fraction of cycles")
        ax.grid(True, which="both", alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)



