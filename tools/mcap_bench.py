"""Benchmark of the MCAP recorder: a long synthetic log at the control rate.

    python -m rtcore.tools.mcap_bench --duration 3600 --out /tmp/hour.mcap

Rows come from a real lockstep run (10 s of the nominal scenario, so the values and
their compressibility are a real run's), repeated with fresh seq / t_s / stamp_ns, and
go through ``McapRecorder`` exactly as the loop's record task puts them. Reports the
control thread's cost of ``put`` (median, p99, max us), the writer process's CPU per
cycle, the file size (and per hour at the rate), and how long ``rtlog info`` takes.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from rtcore import jsonout


def make_log(out, duration_s: float, *, lossless: bool = True, progress=True) -> dict:
    from rtcore.cli.wiring import load_scenario, run_sim
    from rtcore.config import load_config
    from rtcore.log.metadata import run_metadata
    from rtcore.log.recorder import McapRecorder
    from rtcore.runtime.timing import Histogram

    cfg = load_config()
    scenario = load_scenario("nominal")
    base = run_sim(cfg, scenario, duration_s=10.0)
    layout = base.loop.layout
    rows = [tuple(r) for r in base.rows.tolist()]
    ix = layout.index
    assert (ix["seq"], ix["t_s"], ix["stamp_ns"]) == (0, 1, 2), "seq, t_s, stamp_ns lead the row"
    period_s = 1.0 / cfg.timing.rate_hz
    period_ns = cfg.timing.period_ns
    meta, att, faults = run_metadata(cfg, scenario, layout=layout, backend="synthetic", lossless=lossless,
                                     extra={"synthetic": True})
    rec = McapRecorder(out, layout, lossless=lossless, metadata=meta, attachments=att, scenario_faults=faults,
                       rate_hz=cfg.timing.rate_hz).start()
    n = round(duration_s * cfg.timing.rate_hz)
    put_us = Histogram()
    clock = time.perf_counter_ns
    t0 = time.monotonic()
    last = t0
    nb = len(rows)
    for k in range(n):
        row = (k, k * period_s, k * period_ns) + rows[k % nb][3:]
        a = clock()
        rec.put(row)
        put_us.add((clock() - a) / 1000.0)
        if progress and k % 10000 == 0 and time.monotonic() - last > 1.0:
            last = time.monotonic()
            print(f"\rsynthetic log: {100.0 * k / n:5.1f} % ({k} cycles)", end="", file=sys.stderr, flush=True)
    rec.close(stop={"reason": "completed", "detail": "synthetic", "cycles": n})
    wall = time.monotonic() - t0
    if progress:
        print("\r" + " " * 50 + "\r", end="", file=sys.stderr)
    size = os.path.getsize(out)
    t1 = time.perf_counter()
    from rtcore.tools.rtlog.info import log_info

    info = log_info(out)
    info_s = time.perf_counter() - t1
    return {"cycles": n, "records": info.get("records"), "missing_records": info.get("missing_records"),
            "lossless": lossless, "waits_for_space": rec.waits, "dropped_rows": rec.dropped_rows,
            "put_us": put_us.summary().as_dict(), "writer_cpu_us_per_cycle": info["writer"]["cpu_us_per_cycle"],
            "writer_cpu_s": info["writer"]["cpu_s"], "wall_s": wall, "size_bytes": size,
            "bytes_per_cycle": size / n, "size_per_hour_at_rate_mb": size / n * cfg.timing.rate_hz * 3600 / 1e6,
            "rtlog_info_s": info_s, "file": str(out)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m rtcore.tools.mcap_bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=60.0, metavar="S", help="simulated seconds (3600: one hour)")
    p.add_argument("--out", default="/tmp/rtcore-bench.mcap", metavar="FILE.mcap")
    p.add_argument("--lossy", action="store_true", help="drop when the ring is full instead of waiting")
    args = p.parse_args(argv)
    print(jsonout.dumps(make_log(args.out, args.duration, lossless=not args.lossy), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
