"""``rtcore bench``: the full controller cycle on the wall clock, beside a baseline of the same run.

The benchmark runs the real loop (``rtcore.app.run_sim`` wiring with a ``WallClock``, the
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
import platform
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

from rtcore.clock import WallClock
from rtcore.config import RealtimeConfig, RtcoreConfig
from rtcore.executive import Executive, ExecutiveStats, OverrunPolicy, Task
from rtcore.realtime import RealtimeSession
from rtcore.records import TraceBuffer
from rtcore.timing import Histogram

CYCLICTEST_HIST_MAX_US = 100_000      # histogram range of cyclictest -h; beyond: overflows
FIGURE_KEYS = ("min", "median", "p99", "p999", "max")


def figures(h: Histogram) -> dict:
    """{count, min, median, p99, p999, max, mean} in us (NaN when empty: null in the JSON output)."""
    return h.summary().as_dict()


def count_over(h: Histogram, threshold_us: float) -> int:
    """Samples in the bins that lie wholly above ``threshold_us`` (exact when the threshold
    is a bin edge, as 1000 us is; else the bin holding the threshold is not counted)."""
    edges, counts = h.bins()
    if not counts:
        return 0
    ratio = edges[1] / edges[0] if len(edges) > 1 else 10 ** (1 / 40)
    return sum(c for e, c in zip(edges, counts) if e / ratio >= threshold_us * (1 - 1e-9))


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


# -- baselines --------------------------------------------------------------------------------
@dataclass
class Baseline:
    """Wake-up latency of a workload-free loop measured beside the benchmark."""

    name: str                           # "cyclictest" or "python"
    command: list[str]
    cpus: tuple[int, ...]
    wake_latency_us: Histogram = field(default_factory=Histogram)
    detail: str = ""
    error: str = ""
    realtime: list[dict] = field(default_factory=list)   # the python baseline's own set-up

    def as_dict(self, period_us: float | None = None) -> dict:
        out = {"name": self.name, "command": " ".join(self.command), "cpus": list(self.cpus),
               "wake_latency_us": figures(self.wake_latency_us), "detail": self.detail}
        if period_us is not None:
            out["wake_later_than_period"] = count_over(self.wake_latency_us, period_us)
        if self.error:
            out["error"] = self.error
        if self.realtime:
            out["realtime"] = self.realtime
        return out


def parse_cyclictest(text: str, hist_max_us: int = CYCLICTEST_HIST_MAX_US) -> tuple[Histogram, str]:
    """The latency histogram of ``cyclictest -q -h N`` output, and a note on overflows.

    Data rows are ``<latency us> <count per thread>...``; cyclictest truncates each latency
    to whole us, so a sample in row v lies in [v, v + 1) and is entered at v + 0.5.
    Overflows (latency > N us) are entered at N, a lower bound; the reported maximum is
    kept as the histogram's maximum.
    """
    h = Histogram()
    overflows = 0
    max_us = None
    rows = 0
    for line in text.splitlines():
        line = line.strip()
        if not line:
            continue
        if line.startswith("#"):
            head, _, value = line[1:].partition(":")
            head = head.strip()
            nums = [int(v) for v in value.split() if v.isdigit()]
            if head == "Histogram Overflows" and nums:
                overflows = sum(nums)
            elif head == "Max Latencies" and nums:
                max_us = max(nums)
            continue
        parts = line.split()
        if not all(p.isdigit() for p in parts) or len(parts) < 2:
            continue
        rows += 1
        v = int(parts[0])
        for _ in range(sum(int(c) for c in parts[1:])):
            h.add(v + 0.5)
    if rows == 0:
        raise ValueError("no histogram rows in the cyclictest output")
    for _ in range(overflows):
        h.add(float(hist_max_us))
    if max_us is not None and h.n and max_us > h.hi:
        h.hi = float(max_us)
    note = f"{overflows} samples over {hist_max_us} us (entered at {hist_max_us} us)" if overflows else ""
    return h, note


def idle_loop_stats(duration_s: float, period_ns: int, spin_us: float) -> tuple[ExecutiveStats, WallClock]:
    """The executive on a WallClock running one task that does nothing: the Python baseline."""
    clock = WallClock(spin_us)
    ex = Executive([Task("idle", lambda k: None, budget_us=period_ns / 1000.0)], period_ns, clock,
                   OverrunPolicy(cycle_budget_us=period_ns / 1000.0, max_consecutive_misses=1 << 30),
                   response_task="")
    ex.run(max_cycles=round(duration_s * 1e9 / period_ns))
    return ex.stats, clock


def _python_baseline_main() -> None:
    """Entry of the baseline subprocess: argv[1] is a JSON object of its arguments."""
    args = json.loads(sys.argv[1])
    rt = RealtimeConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in args["realtime"].items()})
    with RealtimeSession(rt) as session:
        stats, clock = idle_loop_stats(args["duration_s"], args["period_ns"], args["spin_us"])
    json.dump({"wake_latency_us": stats.wake_latency_us.to_dict(),
               "deadline_misses": stats.deadline_misses, "late_sleeps": clock.late_sleeps,
               "realtime": session.as_list()}, sys.stdout)


def other_cpus(cpus: tuple[int, ...]) -> tuple[int, ...]:
    """The allowed CPUs not in ``cpus`` (where a parallel baseline does not disturb the loop)."""
    allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    rest = tuple(c for c in allowed if c not in cpus)
    return rest if cpus and rest else tuple(cpus)


class BaselineProcess:
    """A baseline run in a subprocess for ``duration_s``, started just before the loop."""

    def __init__(self, kind: str, duration_s: float, period_ns: int, spin_us: float,
                 rt: RealtimeConfig, cpus: tuple[int, ...]):
        self.kind = kind
        self.cpus = cpus
        if kind == "cyclictest":
            exe = shutil.which("cyclictest")
            if exe is None:
                raise FileNotFoundError("cyclictest is not installed (Debian package rt-tests)")
            cmd = [exe, "-q", "-i", str(period_ns // 1000), "-D", str(max(1, math.ceil(duration_s))),
                   "-h", str(CYCLICTEST_HIST_MAX_US)]
            if rt.mlockall:
                cmd.append("-m")
            if rt.sched_fifo:
                cmd += ["-p", str(rt.priority)]
            if cpus:
                cmd += ["-a", ",".join(str(c) for c in cpus)]
        elif kind == "python":
            child_rt = replace(rt, cpus=cpus)
            arg = json.dumps({"duration_s": duration_s, "period_ns": period_ns, "spin_us": spin_us,
                              "realtime": {k: list(v) if isinstance(v, tuple) else v
                                           for k, v in vars(child_rt).items()}})
            cmd = [sys.executable, "-c", "from rtcore.bench import _python_baseline_main as m; m()", arg]
        else:
            raise ValueError(f"unknown baseline {kind!r}")
        self.command = cmd
        self._proc: subprocess.Popen | None = None

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def start(self) -> None:
        self._proc = subprocess.Popen(self.command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True, stdin=subprocess.DEVNULL)

    def finish(self, timeout_s: float = 60.0) -> Baseline:
        shown = self.command if self.kind == "cyclictest" else [Path(sys.executable).name, "-c", "<idle loop>"]
        base = Baseline(self.kind, shown, self.cpus)
        try:
            out, err = self._proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            out, err = self._proc.communicate()
            base.error = f"did not finish within {timeout_s:.0f} s of the benchmark"
            return base
        if self._proc.returncode != 0:
            last = (err.strip().splitlines() or [f"exit status {self._proc.returncode}"])[-1]
            base.error = f"exit status {self._proc.returncode}: {last}"
            return base
        try:
            if self.kind == "cyclictest":
                base.wake_latency_us, base.detail = parse_cyclictest(out)
            else:
                d = json.loads(out)
                base.wake_latency_us = Histogram.from_dict(d["wake_latency_us"])
                base.realtime = d["realtime"]
                base.detail = f"{d['deadline_misses']} deadline misses, {d['late_sleeps']} late sleeps"
        except (ValueError, KeyError) as exc:
            base.error = f"unreadable output: {exc}"
        return base

    def kill(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait()


def choose_baseline(requested: str) -> str | None:
    """``auto``: cyclictest when installed, else the Python idle loop; ``none``: no baseline."""
    if requested == "none":
        return None
    if requested == "auto":
        return "cyclictest" if shutil.which("cyclictest") else "python"
    return requested


# -- the machine ------------------------------------------------------------------------------
def machine_info() -> dict:
    u = platform.uname()
    model = ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.partition(":")[2].strip()
                break
    return {"node": u.node, "system": u.system, "kernel": u.release, "kernel_version": u.version,
            "preempt_rt": Path("/sys/kernel/realtime").exists(), "arch": u.machine,
            "cpu_model": model, "cpus": os.cpu_count(),
            "python": f"{platform.python_implementation()} {platform.python_version()}"}


def _reference_workload() -> float:
    """A fixed piece of pure-Python float work (1000 multiply-adds and sines), independent
    of rtcore's code: its time measures how fast this CPU runs CPython right now."""
    x = 0.0
    for i in range(1000):
        x += math.sin(i * 1e-3) * 1.0001
    return x


def cpu_reference_us(repeats: int = 200) -> float:
    """Median time of ``_reference_workload``, us. On a shared virtual machine the same
    code runs up to twice as slow from one hour to the next; a cycle-compute figure is
    comparable across runs only beside this one (README, "Real time")."""
    import time

    times = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        _reference_workload()
        times.append(time.perf_counter_ns() - t0)
    times.sort()
    return times[len(times) // 2] / 1000.0


LOCKSTEP_REFERENCE_MAX_S = 60.0      # each of the two lockstep runs, before and after


def lockstep_run(cfg: RtcoreConfig, scenario, *, duration_s: float, cpus: tuple[int, ...] = (),
                 recording: bool = True):
    """The cycle run back to back under the lockstep clock (no sleeping between cycles) on
    ``cpus``, the collector off when ``timing.realtime.gc_disable`` (as in the wall-clock
    loop): the executive's stats of the code's cost with warm caches. ``recording``: into
    the in-memory TraceBuffer (a lockstep run cannot use the MCAP recorder's lossy ring: it
    outruns the writer), else none."""
    from rtcore.app import run_sim

    before = os.sched_getaffinity(0)
    gc_was_on = gc.isenabled()
    try:
        if cpus:
            with contextlib.suppress(OSError):   # as the session: a CPU not here is reported there
                os.sched_setaffinity(0, cpus)
        if cfg.timing.realtime.gc_disable:
            gc.collect()
            gc.disable()
        run = run_sim(cfg, scenario, duration_s=duration_s, make_sink=TraceBuffer if recording else None)
    finally:
        if gc_was_on:
            gc.enable()
        os.sched_setaffinity(0, before)
    return run.loop.executive.stats


def lockstep_reference(before: ExecutiveStats, after: ExecutiveStats, wall: ExecutiveStats,
                       duration_s: float, cpus, recorder: str) -> dict:
    """The bench's ``lockstep_reference``: the same cycles back to back just before and just
    after the wall-clock run (each ``duration_s``), pooled; the wall-clock median compute over
    their median is what the idle time between cycles costs (README, "Real time"). The
    medians before and after show how far the machine's speed drifted meanwhile, as
    ``cpu_reference_us`` does."""
    pooled = _pooled([before.cycle_compute_us, after.cycle_compute_us])
    tasks = {n: figures(_pooled([before.tasks[n].time_us, after.tasks[n].time_us])) for n in before.tasks}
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
              progress: bool = True, on_loop=None, lockstep: bool = True) -> BenchResult:
    """Run the controller on the WallClock for ``duration_s`` and measure a baseline beside it.

    ``recording``: "mcap" (the MCAP recorder writing ``log_path`` from its writer process,
    rows dropped rather than waited for), "trace" (the in-memory TraceBuffer) or None (off).
    ``on_setup`` is called with the real-time session once it is in force, just before
    the first cycle (to print its items); ``on_loop`` is ``run_sim``'s. ``lockstep``: run
    the same cycles back to back before and after (``lockstep_reference``; sim backend only).
    """
    from rtcore.app import run_sim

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
        return lockstep_run(cfg, scenario, duration_s=lockstep_s, cpus=rt.cpus, recording=recording is not None)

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

    try:
        run = run_sim(cfg, scenario, duration_s=duration_s, backend=backend, clock=clock,
                      make_sink=TraceBuffer if recording == "trace" else None,
                      log_path=log_path if recording == "mcap" else None, around_run=around_run,
                      on_loop=on_loop)
        base = base_proc.finish(timeout_s=duration_s + 30.0) if base_proc is not None else None
    finally:
        if base_proc is not None:
            base_proc.kill()
    reference_after = cpu_reference_us()
    stats = run.loop.executive.stats
    alarm_s, t_fault = run.loop.alarm_time_s, scenario.first_fault_s
    back_to_back = (lockstep_reference(lockstep_before, back_to_back_run(), stats, lockstep_s, rt.cpus,
                                       "TraceBuffer (in memory)" if recording is not None else "off")
                    if lockstep else None)
    sink = run.loop.sink
    if recording == "mcap":
        rec = {"recorder": f"McapRecorder (writer process) -> {log_path}",
               "dropped": int(sink.dropped_rows), "log_bytes": Path(log_path).stat().st_size}
    elif recording == "trace":
        rec = {"recorder": "TraceBuffer (in memory)", "dropped": sink.dropped}
    else:
        rec = {"recorder": "off", "dropped": 0}
    rec.update(on=recording is not None, rows=stats.cycles - rec["dropped"] if recording else 0)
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


class RecordingSwitch:
    """The record gate of ``compare_recording``: recording on in segments 0, 3, 4, 7, 8, ...
    and off in 1, 2, 5, 6, ... Each block of two segments holds one of each, on first and off
    first in turn (ABBA), so that a drift of the machine's load weighs on both modes alike.
    Each cycle's wake-up latency and record-task time go to its segment's histograms;
    ``last_k`` is the last cycle seen."""

    def __init__(self, executive: Executive, segment_cycles: int, segments: int):
        self.executive = executive
        self.segment_cycles = segment_cycles
        self.wake_us = [Histogram() for _ in range(segments)]
        self.record_us = [Histogram() for _ in range(segments)]
        # The tasks before the record, this cycle: does the writer process, busy in an "on"
        # segment on the other CPU, slow the cycle itself?
        self.before_record_us = [Histogram() for _ in range(segments)]
        self.last_k = -1
        self._record_stats = executive.stats.tasks["record"]
        self._before_record = [ts for n, ts in executive.stats.tasks.items() if n != "record"]
        self._previous_segment: int | None = None

    @staticmethod
    def is_on(segment: int) -> bool:
        return ((segment + 1) >> 1) & 1 == 0

    def segment_of(self, block: int, on: bool) -> int:
        """The segment of ``block`` in the given mode."""
        return 2 * block if self.is_on(2 * block) == on else 2 * block + 1

    def __call__(self, k: int) -> bool:
        i = k // self.segment_cycles
        if i < len(self.wake_us):
            self.wake_us[i].add_ns(self.executive.wake_latency_ns)
            self.before_record_us[i].add_ns(sum(ts.last_ns for ts in self._before_record))
        j = self._previous_segment           # the record task's last time is the cycle before's
        if j is not None and j < len(self.record_us):
            self.record_us[j].add_ns(self._record_stats.last_ns)
        self._previous_segment = i
        self.last_k = k
        return self.is_on(i)

    def complete_blocks(self) -> list[int]:
        """The blocks the run went through to their end, with cycles in both segments: a run
        that stopped early (a safe stop after consecutive deadline misses) leaves its last
        block cut and the rest empty, and every statistic compares the same blocks."""
        return [b for b in range(len(self.wake_us) // 2)
                if self.last_k >= (2 * b + 2) * self.segment_cycles - 1
                and self.wake_us[2 * b].n and self.wake_us[2 * b + 1].n]


def _pooled(hists: list[Histogram]) -> Histogram:
    out = Histogram()
    for h in hists:
        if h.n:
            out.merge(h)
    return out


def p99_change_interval(on: list[Histogram], off: list[Histogram], *, resamples: int = 1000,
                        seed: int = 0) -> tuple[float, float]:
    """95 % interval of the p99 change on vs off, %, by resampling the blocks (one on and
    one off segment each) with replacement: how far the machine's own variation from block
    to block moves the comparison."""
    import numpy as np

    on_counts = np.array([h.counts for h in on])
    off_counts = np.array([h.counts for h in off])
    bounds = np.array([[h.lo, h.hi, g.lo, g.hi] for h, g in zip(on, off)])
    rng = np.random.default_rng(seed)
    changes = []
    for _ in range(resamples):
        idx = rng.integers(0, len(on), len(on))
        b = bounds[idx]
        p_on = Histogram.from_counts(on_counts[idx].sum(axis=0), b[:, 0].min(), b[:, 1].max()).percentile(99)
        p_off = Histogram.from_counts(off_counts[idx].sum(axis=0), b[:, 2].min(), b[:, 3].max()).percentile(99)
        if p_off > 0:
            changes.append(100.0 * (p_on - p_off) / p_off)
    if not changes:
        return math.nan, math.nan
    lo, hi = np.percentile(changes, [2.5, 97.5])
    return float(lo), float(hi)


def segment_p99_median_change(on_p99_us, off_p99_us, *, resamples: int = 1000,
                              seed: int = 0) -> tuple[float, float, float]:
    """(change %, 95 % interval) of the median over segments of each segment's p99 wake-up
    latency, on vs off, the interval by resampling the blocks. Where a few segments hold a
    host stall (their p99 hundreds of us, the rest's below 1 us) the pooled p99 says in which
    mode the stalls fell; this says how the segments without one compare."""
    import numpy as np

    on, off = np.asarray(on_p99_us, float), np.asarray(off_p99_us, float)

    def change(a, b):
        mb = np.median(b)
        return 100.0 * (np.median(a) - mb) / mb if mb > 0 else math.nan

    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(on), (resamples, len(on)))
    boot = [change(on[i], off[i]) for i in idx]
    lo, hi = np.nanpercentile(boot, [2.5, 97.5])
    return float(change(on, off)), float(lo), float(hi)


def compare_recording(cfg: RtcoreConfig, scenario, *, duration_s: float, segment_s: float,
                      recording: str, log_path=None, backend: str = "sim", resamples: int = 1000) -> dict:
    """Recording on against off within one run: the recording is switched on and off every
    ``segment_s`` (``RecordingSwitch``, ABBA order) over ``duration_s`` rounded to whole
    blocks of two segments; each mode's wake-up latency pooled, with a block-bootstrap 95 %
    interval of the p99 change. "Off" is the record task returning at once, the recorder
    (its writer process) idle; "on" is every row put and written. No baseline: the two
    modes are each other's."""
    period_s = cfg.timing.period_ns * 1e-9
    segment_cycles = max(1, round(segment_s / period_s))
    blocks = max(1, round(duration_s / (2 * segment_cycles * period_s)))
    segments = 2 * blocks
    switch: list[RecordingSwitch] = []

    def install(loop):
        switch.append(RecordingSwitch(loop.executive, segment_cycles, segments))
        loop.record_gate = switch[0]

    r = run_bench(cfg, scenario, duration_s=segments * segment_cycles * period_s, backend=backend,
                  recording=recording, log_path=log_path, baseline=None, progress=True, on_loop=install,
                  lockstep=False)
    sw = switch[0]
    done = sw.complete_blocks()
    segs = {m: [sw.segment_of(b, on) for b in done] for m, on in (("on", True), ("off", False))}
    modes = {m: [sw.wake_us[i] for i in segs[m]] for m in segs}
    out = {"duration_s": r.report["duration_s"], "segment_s": segment_cycles * period_s,
           "blocks": blocks, "blocks_compared": len(done),
           "order": "ABBA (on, off, off, on, ...)", "recorder": recording,
           "stop_reason": r.report["stop_reason"], "cycles": r.report["cycles"],
           "deadline_misses": r.report["deadline_misses"], "skipped_periods": r.report["skipped_periods"],
           "cycle_compute_us": r.report["cycle_compute_us"], "recording": r.report["recording"],
           "machine": r.report["machine"], "date": r.report["date"], "load": r.report["load"]}
    for m in ("on", "off"):
        pooled = _pooled(modes[m])
        out[m] = {"cycles": pooled.n, "wake_latency_us": figures(pooled),
                  "record_task_us": figures(_pooled([sw.record_us[i] for i in segs[m]])),
                  "compute_before_record_us": figures(_pooled([sw.before_record_us[i] for i in segs[m]])),
                  "segment_wake_p99_us": [h.percentile(99) for h in modes[m]]}
    on99, off99 = out["on"]["wake_latency_us"]["p99"], out["off"]["wake_latency_us"]["p99"]
    out["wake_p99_change_pct"] = 100.0 * (on99 - off99) / off99 if off99 > 0 else math.nan
    lo, hi = p99_change_interval(modes["on"], modes["off"], resamples=resamples) if done else (math.nan,) * 2
    out["wake_p99_change_ci95_pct"] = [lo, hi]
    mid, lo, hi = (segment_p99_median_change(out["on"]["segment_wake_p99_us"],
                                             out["off"]["segment_wake_p99_us"], resamples=resamples)
                   if done else (math.nan,) * 3)
    out["segment_p99_median_change_pct"] = mid
    out["segment_p99_median_change_ci95_pct"] = [lo, hi]
    out["bootstrap_resamples"] = resamples
    return out


# -- the figure -------------------------------------------------------------------------------
def bench_figure(result: BenchResult, out_png, *, title: str = "") -> None:
    """Histograms (fraction of cycles per log-spaced bin): wake-up latency beside the
    baseline's, response time, cycle compute, per-task time."""
    from rtcore.plots import _pyplot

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

