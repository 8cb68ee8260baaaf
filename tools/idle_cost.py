"""What an idle stretch between calls costs: pieces of the cycle timed back to back and after a gap.

    .venv/bin/python -m rtcore.tools.idle_cost [--gap-us 800] [--rounds 1500] [--no-realtime] [--json]

Builds the nominal loop (a lockstep ``run_sim`` of 4.2 s, so the estimator is armed) and
times pieces of its cycle: the NN estimator's forward pass (numpy), the plant's forward
dynamics and the controller's model evaluation (closures on floats), one numpy call alone
(np.dot of the NN's first layer's size) and the executive's histogram fold of one batch (512
cycles of this run, its ~10 series in turn; the executive spreads them over ~10 slacks). A sample is
one untimed call of a piece, an idle stretch, then the timed call: the cost of a call after
that much idle time since the piece last ran. In each round every piece gives one sample;
the modes take turns round by round, so that a drift of the machine's speed weighs on all
of them alike:

  back_to_back   no gap (the untimed call just before)
  spin           --gap-us spent in a Python loop on the clock
  sliced_sleep   --gap-us of time.sleep in slices of at most 100 us (the WallClock's way)
  sleep          one time.sleep of --gap-us

With the timing.realtime set-up of config/rtcore.yaml (SCHED_FIFO, the loop's CPU,
/dev/cpu_dma_latency at 0, the collector off) unless --no-realtime. Prints the median and
p90 per piece and mode, and each median over back_to_back's: on a KVM guest the numpy
forward pass cost ~3x after an 800-us sleep and ~2x after an 800-us spin (docs/realtime.md).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time

from rtcore import jsonout

MODES = ("back_to_back", "spin", "sliced_sleep", "sleep")
SLICE_NS = 100_000


def _idle(mode: str, gap_ns: int) -> None:
    if mode == "back_to_back":
        return
    clock = time.perf_counter_ns
    end = clock() + gap_ns
    if mode == "spin":
        while clock() < end:
            pass
    elif mode == "sliced_sleep":
        while (left := end - clock()) > 0:
            time.sleep(min(left, SLICE_NS) * 1e-9)
    else:
        time.sleep(gap_ns * 1e-9)


def pieces():
    """name -> zero-argument callable, from a nominal loop after 4.2 s (armed estimator)."""
    from rtcore.cli.wiring import load_scenario, run_sim
    from rtcore.config import load_config

    run = run_sim(load_config(), load_scenario("nominal"), duration_s=4.2)
    loop = run.loop
    est, arm, model = loop.fault_estimator, loop.hal.plant.arm, loop.controller.model
    x = [loop.q[0], loop.q[1], loop.qd[0], loop.qd[1]]
    q2, q3, v2, v3 = x
    # One numpy call alone (the size of the NN's first layer), and the executive's histogram
    # fold (rtcore.runtime.timing.SampleBatch) of a full batch of this run's own cycles: the rows as
    # the executive stores them, the supervisor absent from 9 rows in 10 as in the loop.
    import numpy as np

    from rtcore.runtime.timing import Histogram, SampleBatch

    w, v, out = est.W1.copy(), est._x.copy(), np.empty(est.W1.shape[0])
    names = list(loop.executive.stats.tasks)
    rows = run.trace.view()[-512:]
    lay = loop.layout
    batch = SampleBatch([Histogram() for _ in range(3 + len(names))])
    for r, rec in enumerate(rows):
        task_ns = [round(rec[lay.index[f"{n}_us"]] * 1000) for n in names]
        ran = sum(1 << i for i, t in enumerate(task_ns) if t > 0)
        base = r * batch.stride
        batch.rows[base] = (ran << 3) | 0b111
        batch.rows[base + 1] = 100 * r % 20_000                       # a wake-up latency, ns
        batch.rows[base + 2] = sum(task_ns[:names.index("write") + 1])
        batch.rows[base + 3] = sum(task_ns)
        for i, t in enumerate(task_ns):
            batch.rows[base + 4 + i] = t
    full = batch._views[0]
    series = len(batch.histograms)

    def fold_batch():
        """A whole batch's fold, its series one step after another (first-step set-up included)."""
        batch._schedule(full, batch.capacity)
        for _ in range(series):
            batch.fold_step()

    return {
        "nn_forward": lambda: est._forward(x),
        "plant_accel_f": lambda: arm.accel_f(q2, q3, v2, v3, 10.0, 5.0),
        "model_dynamics_f": lambda: model.dynamics_f(q2, q3, v2, v3, v2, v3),
        "numpy_dot_35x5": lambda: np.dot(w, v, out=out),
        "histogram_fold_batch": fold_batch,
    }


def measure(gap_us: float, rounds: int) -> dict:
    fns = pieces()
    gap_ns = round(gap_us * 1000)
    times = {m: {n: [] for n in fns} for m in MODES}
    clock = time.perf_counter_ns
    for r in range(rounds * len(MODES)):
        mode = MODES[r % len(MODES)]
        for name, fn in fns.items():
            fn()
            _idle(mode, gap_ns)
            t0 = clock()
            fn()
            times[mode][name].append(clock() - t0)
    out = {}
    for name in fns:
        base = None
        out[name] = {}
        for mode in MODES:
            v = sorted(times[mode][name])
            med, p90 = v[len(v) // 2] / 1000.0, v[int(0.9 * len(v))] / 1000.0
            base = med if base is None else base
            out[name][mode] = {"median_us": med, "p90_us": p90, "over_back_to_back": med / base,
                               "samples": len(v)}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m rtcore.tools.idle_cost", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--gap-us", type=float, default=800.0, help="idle time before each round, us (default 800)")
    p.add_argument("--rounds", type=int, default=1500, help="rounds per mode (default 1500)")
    p.add_argument("--no-realtime", action="store_true", help="apply none of timing.realtime")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    if args.gap_us < 0 or args.rounds < 1:
        p.error("--gap-us must be >= 0 and --rounds >= 1")
    from rtcore.config import load_config
    from rtcore.runtime.realtime import RealtimeSession

    session = contextlib.nullcontext() if args.no_realtime else RealtimeSession(load_config().timing.realtime)
    with session:
        result = measure(args.gap_us, args.rounds)
    report = {"gap_us": args.gap_us, "rounds_per_mode": args.rounds, "realtime": not args.no_realtime,
              "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "pieces": result}
    if args.json:
        print(jsonout.dumps(report, indent=2))
        return 0
    print(f"idle cost: {args.rounds} rounds per mode, gap {args.gap_us:g} us, "
          f"realtime set-up {'off' if args.no_realtime else 'on'}; median us (p90), x back to back")
    print(f"  {'':18}" + "".join(f"{m:>22}" for m in MODES))
    for name, modes in result.items():
        print(f"  {name:18}" + "".join(
            f"{v['median_us']:9.2f} ({v['p90_us']:6.2f}) {v['over_back_to_back']:4.2f}" for v in modes.values()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
