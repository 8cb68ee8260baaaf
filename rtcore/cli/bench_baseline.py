"""The benchmark's baselines and machine: rt-tests' ``cyclictest`` or an idle executive on
the same clock, run beside the benchmark (on another CPU when there is one); the
machine's description and a CPU reference workload.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import shutil
import subprocess
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

from rtcore.config import RealtimeConfig
from rtcore.runtime.clock import WallClock
from rtcore.runtime.executive import Executive, ExecutiveStats, OverrunPolicy, Task
from rtcore.runtime.realtime import RealtimeSession
from rtcore.runtime.timing import Histogram

# -- figures of a histogram, shared by the benchmark and its baselines ---------------------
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


def pool_histograms(hists: list[Histogram]) -> Histogram:
    out = Histogram()
    for h in hists:
        if h.n:
            out.merge(h)
    return out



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
            cmd = [sys.executable, "-c", "from rtcore.cli.bench_baseline import _python_baseline_main as m; m()", arg]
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
    comparable across runs only beside this one (docs/realtime.md)."""
    import time

    times = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        _reference_workload()
        times.append(time.perf_counter_ns() - t0)
    times.sort()
    return times[len(times) // 2] / 1000.0




