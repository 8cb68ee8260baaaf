"""``rtcore bench --compare-recording``: recording switched on and off in alternate segments
of one run, and bootstrap intervals for the change of the cycle's p99.
"""

from __future__ import annotations

import math

from rtcore.cli.bench import figures, run_bench
from rtcore.cli.bench_baseline import pool_histograms
from rtcore.config import RtcoreConfig
from rtcore.runtime.executive import Executive
from rtcore.runtime.timing import Histogram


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
        pooled = pool_histograms(modes[m])
        out[m] = {"cycles": pooled.n, "wake_latency_us": figures(pooled),
                  "record_task_us": figures(pool_histograms([sw.record_us[i] for i in segs[m]])),
                  "compute_before_record_us": figures(pool_histograms([sw.before_record_us[i] for i in segs[m]])),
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




