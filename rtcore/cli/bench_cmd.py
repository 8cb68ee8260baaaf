"""``rtcore bench``: the controller cycle on the wall clock, its latency beside a baseline.

Exit status: 0 when the run completed, 1 when it stopped early (safe stop, deadline
misses), 2 for bad arguments, config, or an unavailable backend / baseline (one line on
stderr).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import os
import sys
import tempfile
from pathlib import Path

from rtcore import jsonout
from rtcore.cli.args import live_address, number
from rtcore.config import RealtimeConfig, load_config

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2

_EPILOG = """\
what it does:
  Runs the full controller cycle (read, estimate, detect, supervise, control, write, record)
  on the WallClock at the configured rate (config timing.rate_hz, 1 kHz) for --duration
  seconds against the in-process plant (--backend sim) or the drive emulation on
  python-can's virtual bus (--backend can), with the timing.realtime set-up
  (SCHED_FIFO, affinity, mlockall, timer slack, /dev/cpu_dma_latency, gc) applied as far
  as permitted; each step is reported as granted / refused (errno) / not requested.
  Recording is on unless --no-log: the MCAP recorder (writer process) when available,
  else an in-memory BoundedTrace (constant memory for any --duration); the output says which.

  In parallel, on the CPUs not used by the loop, it measures a baseline: cyclictest
  (Debian package rt-tests) when installed, else the same executive running a task that
  does nothing. Compare p99 wake-up latencies as a ratio: on a shared machine the
  absolute figures move with the load, the ratio much less.

figures (us; min, median, p99, p999, max):
  wake_latency_us   wake-up time - release time (after sleep then spin)
  response_time_us  release -> end of the write task (the torque reached the HAL)
  cycle_compute_us  wake-up -> end of the last task (the executive's bookkeeping between tasks
                    included; the cycle stores its times raw, the histograms are filled later)
  between_cycles_us the HAL's simulated hardware after each cycle, before the sleep (--backend
                    sim: the arm's physics over the period and the encoder sample, which the
                    real drives do while the controller sleeps); not in the cycle compute
  accounting_us     the executive filling the histograms from a batch of 512 cycles' raw
                    times: one series in the slack after a cycle, or what the slack did not
                    reach when the next batch fills (that cycle's deadline counts it); not in
                    the cycle compute (the fold at the end of the run is not timed)
  tasks             each task's time per run
  deadline misses   cycles that ended after release + period; skipped periods counted apart
  alarm_cycle       the cycle in which the supervisor triggered (its remedy chosen and applied):
                    each task's time then, when the cycle ended after its release, whether it
                    missed its deadline; supervisor_cycles: every cycle with a decision (null /
                    empty when the supervisor never decided, e.g. --scenario nominal)
  cpu_reference_us  a fixed pure-Python workload timed before and after the run: the CPU's
                    speed then (a shared VM's varies up to 2x by the hour); compare compute
                    across runs as cycle_compute_per_reference
  lockstep_reference  the same cycles run back to back just before and after (lockstep clock, no
                    sleep, on the loop's CPU, up to 60 s each; --backend sim): the code's cost
                    with warm caches.
                    compute_wall_to_lockstep = wall-clock median / that median: what the idle
                    time between cycles costs (caches and predictors cooled meanwhile; on a KVM
                    guest 1.5-2.3x, and spinning the idle time instead did not lower it)

examples:
  rtcore bench --duration 60
  rtcore bench --duration 60 --no-log --json > off.json
  rtcore bench --duration 10 --plot bench.png
  rtcore bench --duration 60 --suggest-budgets    # budgets for config/rtcore.yaml, from this machine
  rtcore bench --duration 20 --scenario paper-fault --json    # with the alarm cycle (alarm_cycle)
  rtcore bench --duration 30 --no-log --spin-us 0 --no-realtime     # plain sleeping, no set-up
"""


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "bench", help="benchmark the controller cycle on the wall clock against a baseline",
        description="Run the controller on the wall clock and report wake-up latency, response "
                    "time, cycle compute, per-task time and deadline misses, beside a baseline "
                    "(cyclictest or an idle Python loop) measured in the same run.",
        epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", metavar="FILE", help="controller config (default: config/rtcore.yaml)")
    p.add_argument("--scenario", metavar="NAME|FILE", default="nominal",
                   help="scenario whose plant and path are used (default: nominal)")
    p.add_argument("--duration", type=number(float, gt=0.0), default=10.0, metavar="S",
                   help="run length, s (default: 10)")
    p.add_argument("--backend", choices=("sim", "can"), default="sim",
                   help="sim: in-process plant; can: drive emulation on python-can's virtual bus")
    p.add_argument("--no-log", action="store_true", help="recording off")
    p.add_argument("--log", metavar="FILE.mcap",
                   help="keep the MCAP log here (default: a temporary file, deleted)")
    p.add_argument("--live", type=live_address, metavar="[HOST:]PORT",
                   help="serve the run over the Foxglove WebSocket protocol as rtcore run --live does "
                        "(needs recording; 0: any free port)")
    p.add_argument("--live-client", action="store_true",
                   help="with --live: connect a client subscribed to every channel for the whole run (a "
                        "process of its own): the wake-up and compute figures with a viewer connected")
    p.add_argument("--baseline", choices=("auto", "cyclictest", "python", "none"), default="auto",
                   help="auto: cyclictest when installed, else the idle Python loop (default: auto)")
    p.add_argument("--spin-us", type=number(float, min=0.0), metavar="US",
                   help="override timing.spin_us: spin this long before each release (0: plain sleep)")
    p.add_argument("--sleep-slice-us", type=number(float, min=0.0), metavar="US",
                   help="override timing.sleep_slice_us: sleep in pieces no longer than this (0: one sleep)")
    p.add_argument("--no-realtime", action="store_true",
                   help="apply none of the timing.realtime set-up (to see what it buys)")
    p.add_argument("--compare-recording", action="store_true",
                   help="instead: one --duration run with the recording switched on and off every "
                        "--segment-s (ABBA order), each mode's wake-up latency pooled, and a "
                        "bootstrap 95 %% interval of the p99 change (no baseline)")
    p.add_argument("--segment-s", type=number(float, gt=0.0), default=0.5, metavar="S",
                   help="--compare-recording: length of an on or off segment, s (default: 0.5)")
    p.add_argument("--no-lockstep", action="store_true",
                   help="skip the back-to-back (lockstep) runs of the same cycles before and after the wall-clock one")
    p.add_argument("--suggest-budgets", action="store_true",
                   help="after the summary, print the timing.tasks block of config/rtcore.yaml with "
                        "budgets measured in this run (each task's p99.9 with a margin, rounded up; the "
                        "rule is printed with them; the JSON output always has them as suggested_budgets)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the summary")
    p.add_argument("--plot", metavar="PNG", help="write the latency and time histograms")
    p.set_defaults(func=run)
    return p


def _fail(msg: str) -> int:
    print(f"rtcore bench: {msg}", file=sys.stderr)
    return EXIT_USAGE


def _recording(args) -> tuple[str | None, str | None, bool]:
    """(recording kind, log path, whether the log is temporary) for the run."""
    if args.no_log:
        return None, None, False
    if importlib.util.find_spec("rtcore.log.writer") is None:
        return "trace", None, False
    if args.log:
        return "mcap", args.log, False
    fd, name = tempfile.mkstemp(prefix="rtcore-bench-", suffix=".mcap")
    os.close(fd)
    return "mcap", name, True


def run(args) -> int:
    from rtcore.cli.bench import bench_figure, run_bench
    from rtcore.cli.bench_baseline import choose_baseline
    from rtcore.cli.wiring import load_scenario, run_end_s
    from rtcore.drivers.base import HalError

    cfg = load_config(args.config)
    timing = cfg.timing
    if args.spin_us is not None:
        timing = dataclasses.replace(timing, spin_us=args.spin_us)
    if args.sleep_slice_us is not None:
        timing = dataclasses.replace(timing, sleep_slice_us=args.sleep_slice_us)
    if args.no_realtime:
        timing = dataclasses.replace(timing, realtime=RealtimeConfig(gc_freeze=False, gc_disable=False))
    cfg = dataclasses.replace(cfg, timing=timing)
    scenario = load_scenario(args.scenario)
    run_end_s(scenario, args.duration)
    if args.baseline == "cyclictest" and choose_baseline("auto") != "cyclictest":
        return _fail("--baseline cyclictest: cyclictest is not installed (apt-get install rt-tests)")
    if args.plot:
        try:
            Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            return _fail(f"--plot {args.plot}: {exc.strerror}")
    if args.compare_recording:          # before _recording(), which may make a temporary log
        if args.no_log:
            return _fail("--compare-recording needs recording (drop --no-log)")
        if args.suggest_budgets:
            return _fail("--suggest-budgets measures one run: not with --compare-recording, whose "
                         "record task switches between two modes")
        if 2 * args.segment_s > args.duration:
            return _fail(f"--compare-recording: --duration {args.duration:g} s holds no block of two "
                         f"--segment-s {args.segment_s:g} s segments")
    if args.live is not None and (args.no_log or args.compare_recording):
        return _fail("--live serves the recorder's channels: not with --no-log or --compare-recording")
    if args.live_client and args.live is None:
        return _fail("--live-client connects to --live: give --live [HOST:]PORT (0: any free port)")
    recording, log_path, temporary = _recording(args)
    what = {None: "off", "trace": "BoundedTrace (in memory: rtcore/log/ is not installed)",
            "mcap": f"MCAP recorder -> {log_path}{' (temporary)' if temporary else ''}"}[recording]

    def show_setup(session):
        print(f"rtcore bench: {args.duration:g} s at {cfg.timing.rate_hz:g} Hz, backend {args.backend}, "
              f"recording: {what}", file=sys.stderr)
        for item in session.items:
            print(f"  realtime {item}", file=sys.stderr)

    if args.compare_recording:
        return _compare(args, cfg, scenario, recording, log_path, temporary)
    try:
        result = run_bench(cfg, scenario, duration_s=args.duration, backend=args.backend,
                           recording=recording, log_path=log_path, baseline=args.baseline,
                           on_setup=show_setup, lockstep=not args.no_lockstep, live=args.live,
                           live_client=args.live_client)
    except HalError as exc:
        return _fail(f"--backend {args.backend}: {exc}")
    except (RuntimeError, OSError) as exc:      # the recorder's errors name its file
        return _fail(str(exc))
    finally:
        if temporary:
            Path(log_path).unlink(missing_ok=True)
    report = result.report
    if temporary:
        report["recording"]["recorder"] += " (temporary, deleted)"
    if args.plot:
        bench_figure(result, args.plot,
                     title=f"rtcore bench: {report['machine']['kernel']}, {report['date']}")
        report["plot"] = args.plot
    if args.json:
        print(jsonout.dumps(report, indent=2))
    else:
        print_summary(report)
        if args.suggest_budgets:
            print_budgets(report, cfg.timing)
    return EXIT_OK if report["stop_reason"] == "completed" else EXIT_FAILED


def _compare(args, cfg, scenario, recording, log_path, temporary) -> int:
    from rtcore.cli.bench_compare import compare_recording
    from rtcore.drivers.base import HalError

    print(f"rtcore bench: recording on / off every {args.segment_s:g} s for {args.duration:g} s, "
          f"recorder {recording}", file=sys.stderr)
    try:
        out = compare_recording(cfg, scenario, duration_s=args.duration, segment_s=args.segment_s,
                                recording=recording, log_path=log_path, backend=args.backend)
    except (HalError, RuntimeError, OSError) as exc:
        return _fail(str(exc))
    finally:
        if temporary:
            Path(log_path).unlink(missing_ok=True)
    if args.json:
        print(jsonout.dumps(out, indent=2))
        return EXIT_OK if out["stop_reason"] == "completed" else EXIT_FAILED
    print(f"recording on vs off: {out['blocks']} blocks of two {out['segment_s']:g}-s segments, "
          f"{out['order']}, recorder {recording}; {out['cycles']} cycles, "
          f"{out['deadline_misses']} deadline misses, stop: {out['stop_reason']}")
    if out["blocks_compared"] < out["blocks"]:
        print(f"  the run stopped early: {out['blocks_compared']} complete blocks compared")
    print(f"  {'[us]':<20}{'min':>9}{'median':>9}{'p99':>9}{'p99.9':>9}{'max':>9}")
    for m in ("on", "off"):
        print(_row(f"wake-up, {m}", out[m]["wake_latency_us"]) + f"  ({out[m]['cycles']} cycles)")
        print(_row(f"record task, {m}", out[m]["record_task_us"]))
        print(_row(f"tasks before it, {m}", out[m]["compute_before_record_us"]))
    lo, hi = out["wake_p99_change_ci95_pct"]
    print(f"  p99 wake-up latency change, on vs off: {out['wake_p99_change_pct']:+.1f} % "
          f"(95 % interval over blocks {lo:+.1f} .. {hi:+.1f} %)")
    lo, hi = out["segment_p99_median_change_ci95_pct"]
    print(f"  median over segments of each segment's p99, on vs off: "
          f"{out['segment_p99_median_change_pct']:+.1f} % ({lo:+.1f} .. {hi:+.1f} %)")
    return EXIT_OK if out["stop_reason"] == "completed" else EXIT_FAILED


def print_budgets(report: dict, timing) -> None:
    """The suggested ``timing.tasks`` block, with what makes this run a poor measure of them."""
    from rtcore.cli.bench import budgets_yaml

    suggested = report["suggested_budgets"]
    fits = "fits in" if suggested["fits_period"] else "does NOT fit in"
    print(f"budgets measured in this run ({suggested['rule']}): all tasks at their budgets "
          f"take {suggested['sum_us']:g} us, which {fits} the {suggested['period_us']:g}-us period "
          f"(optional tasks are skipped past timing.cycle_budget_us, {timing.cycle_budget_us:g} us)")
    if report["detection"]["alarm_time_s"] is not None:
        print(f"  note: the estimator alarmed at {report['detection']['alarm_time_s']:.3f} s; from then "
              "on the cycle did a fault's work (detect's budget is that of a faulty robot)")
    if not report["recording"]["on"]:
        print("  note: recording was off; the record task's budget is too low for a recorded run")
    skipped = {n: t["skipped"] for n, t in report["tasks"].items() if t["skipped"]}
    if skipped:
        print("  note: skipped in overrunning cycles, so measured in the others only: "
              + ", ".join(f"{n} ({k} times)" for n, k in skipped.items()))
    print("timing:")
    print(budgets_yaml(suggested, timing.tasks))


def _row(name: str, f: dict) -> str:
    return (f"  {name:<20}" + "".join(f"{f[k]:9.1f}" for k in ("min", "median", "p99", "p999", "max")))


def print_summary(r: dict) -> None:
    m, load = r["machine"], r["load"] or {}
    print(f"rtcore bench {r['date']}: {r['cycles']} cycles in {r['duration_s']:g} s at {r['rate_hz']:g} Hz, "
          f"backend {r['backend']}, stop: {r['stop_reason']}")
    print(f"  machine {m['node']}: {m['cpu_model']} x{m['cpus']}, Linux {m['kernel']} "
          f"({'PREEMPT_RT' if m['preempt_rt'] else m['kernel_version']}), {m['python']}")
    if load:
        print(f"  load during the run: {load['cpu_busy_pct']:.0f} % of all CPUs busy "
              f"(this process {load['own_cpu_pct']:.0f} %, baseline {load['baseline_cpu_pct']:.0f} %, "
              f"everything else {load['other_cpu_pct']:.0f} %), steal {load['cpu_steal_pct']:.1f} %, "
              f"loadavg {load['loadavg'][0]:.2f}")
    print(f"  recording: {r['recording']['recorder']}")
    det = r["detection"]
    if det["armed_at_s"] is None:
        print("  fault estimator: learning the healthy robot the whole run (never armed, so no detection)")
    else:
        unjudged = det["rows_without_baseline"]
        print(f"  fault estimator armed at {det['armed_at_s']:.3f} s"
              + (f"; {unjudged} rows of the work cycle, skipped while it learned, had no healthy "
                 f"baseline then and are not judged (until a replan drops the baseline)"
                 if unjudged else ""))
    if det["alarm_time_s"] is not None:
        what = "a FALSE alarm: the robot had no fault then" if det["false_alarm"] else "the scenario's fault"
        print(f"  fault alarm at {det['alarm_time_s']:.3f} s ({what}); the cycle's work differs from then on")
    ac = r.get("alarm_cycle")
    if ac is not None:
        t = ac["tasks_us"]
        print(f"  alarm cycle {ac['cycle']} (the supervisor triggered at {ac['t_s']:.3f} s: "
              f"{', '.join(ac['decisions'])}): supervise {t['supervise']:.1f} us, tasks "
              f"{ac['compute_us']:.1f} us, ended {ac['end_after_release_us']:.1f} us after its release, "
              f"deadline {'MISSED' if ac['deadline_missed'] else 'met'}"
              + (f"; over budget: {', '.join(ac['over_budget'])}" if ac["over_budget"] else ""))
    print(f"  deadline misses {r['deadline_misses']} ({r['deadline_miss_pct']:.3f} %), "
          f"skipped periods {r['skipped_periods']}, longest miss streak {r['longest_miss_streak']}, "
          f"task overruns {r['overruns']}, late sleeps {r['late_sleeps']} (spin {r['spin_us']:g} us)")
    print(f"  {'[us]':<20}{'min':>9}{'median':>9}{'p99':>9}{'p99.9':>9}{'max':>9}")
    print(_row("wake-up latency", r["wake_latency_us"]))
    b = r["baseline"]
    if b is not None:
        if b.get("error"):
            print(f"  baseline {b['name']}: failed: {b['error']}")
        else:
            print(_row(f"  baseline ({b['name']})", b["wake_latency_us"]))
    print(_row("response time", r["response_time_us"]))
    print(_row("cycle compute", r["cycle_compute_us"]))
    if r.get("first_cycle_compute_us") is not None:
        k = r["kernels"]
        print(f"  first cycle's compute {r['first_cycle_compute_us']:.1f} us (p99 of the run "
              f"{r['cycle_compute_us']['p99']:.1f}); kernels: {k['loaded_from_cache']} loaded from the cache, "
              f"{k['compiled']} compiled, {k['seconds']:.2f} s at start-up")
    if r["between_cycles_us"]["count"]:
        print(_row("between cycles", r["between_cycles_us"]) + "  (the simulated plant, after each cycle)")
    if r["accounting_us"]["count"]:
        print(_row("accounting", r["accounting_us"]) + "  (histograms from the raw times, in the slack)")
    ref = r["cpu_reference_us"]
    print(f"  CPU reference workload {ref['before']:.1f} us before, {ref['after']:.1f} us after: "
          f"median cycle compute = {r['cycle_compute_per_reference']:.2f} x the reference")
    for n, t in r["tasks"].items():
        print(_row(f"  {n}", t) + f"  budget {t['budget_us']:g}, overruns {t['overruns']}"
              + (f", skipped {t['skipped']}" if t["skipped"] else ""))
    lk = r.get("lockstep_reference")
    if lk:
        print(_row("same, back to back", lk["cycle_compute_us"])
              + f"  (lockstep, {lk['cycles']} cycles before and after: medians "
                f"{lk['median_before_us']:.1f}, {lk['median_after_us']:.1f}; recording {lk['recorder']})")
        print(f"  median cycle compute on the wall clock = {r['compute_wall_to_lockstep']:.2f} x back to back "
              f"(per task: " + ", ".join(
                  f"{n} {r['tasks'][n]['median'] / t['median']:.2f}" for n, t in lk["tasks"].items()
                  if t["median"] == t["median"] and t["median"] > 0) + ")")
    if "wake_p99_ratio" in r:
        print(f"  p99 wake-up latency / baseline's p99: {r['wake_p99_ratio']:.2f}")
    if b is not None and not b.get("error"):
        print(f"  wake-ups later than a period: {r['wake_later_than_period']} here, "
              f"{b['wake_later_than_period']} of the baseline's {b['wake_latency_us']['count']}")
    refused = [i for i in r["realtime"] if i["grant"] == "refused"]
    if refused:
        print("  refused: " + "; ".join(f"{i['name']} ({i['detail']})" for i in refused))
    if r.get("plot"):
        print(f"  plot: {r['plot']}")
