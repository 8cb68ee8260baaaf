"""``rtlog``: inspect, plot, export, check and repair rtcore MCAP logs.

    rtlog info LOG              channels, counts, duration, gaps, faults, delays, timing
    rtlog plot LOG --out PNG    the paper's figures from a log (or --signals COL,...)
    rtlog export LOG            one channel as CSV (or parquet, with pyarrow); the CAN channel as a
                                candump log, ASC or BLF (--format candump|asc|blf)
    rtlog jitter LOG [--out PNG] wake-up latency and per-task time percentiles, overruns
    rtlog doctor LOG            structure check; names the damage
    rtlog recover LOG OUT       rebuild a readable, indexed file from a cut-off one

``info`` and ``jitter`` read the summary section and the ``rtcore.summary`` metadata
record written at close (constant time whatever the length of the run); on a file
without them (cut off by a crash) they fall back to a streaming scan and say so.
A missing, empty or non-MCAP file is one line on stderr and exit status 2. Output cut
short by its reader (``rtlog info | head``) ends quietly, exit status 0.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from pathlib import Path

from rtcore.tools.rtlog.doctor import doctor, recover
from rtcore.tools.rtlog.export import CAN_FORMATS, export_can, export_table
from rtcore.tools.rtlog.figures import (
    _scenario_fault_time,
    jitter_data,
    jitter_figure,
    signals_figure,
)
from rtcore.tools.rtlog.info import _config_plain, _fmt, log_info, print_info

from rtcore import jsonout
from rtcore.cli.args import OneLineParser, parse
from rtcore.log.reader import (
    LogError,
    read_log,
)
from rtcore.log.schemas import (
    LOG_CHANNEL_DOCS,
    META_SCENARIO,
    TOPIC_CAN,
    TOPIC_CYCLE,
)

EXIT_OK, EXIT_DAMAGED, EXIT_USAGE = 0, 1, 2



class Progress:
    """A one-line progress indicator on stderr (only when stderr is a terminal, or forced)."""

    def __init__(self, label: str, force: bool | None = None):
        self.label = label
        self.on = sys.stderr.isatty() if force is None else force
        self._last = 0.0
        self.shown = False

    def __call__(self, done: float, total: float) -> None:
        if not self.on or not total:
            return
        now = time.monotonic()
        if now - self._last >= 0.25:
            self._last = now
            self.shown = True
            print(f"\r{self.label}: {100.0 * done / total:5.1f} %", end="", file=sys.stderr, flush=True)

    def done(self) -> None:
        if self.shown:
            print("\r" + " " * (len(self.label) + 12) + "\r", end="", file=sys.stderr, flush=True)




# -- the command -----------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog="rtlog", description="Inspect, plot, export, check and repair rtcore MCAP logs "
                                  "(written by `rtcore sim --log`, `rtcore demo`, the daemon).",
        epilog="Channels:\n" + LOG_CHANNEL_DOCS, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    sub.required = True
    s = sub.add_parser("info", help="channels, counts, duration, gaps, faults, delays, timing",
                       description="Summarise a log from its summary section and rtcore.summary metadata "
                                   "(fast on any length); a file without them is scanned.")
    s.add_argument("log", metavar="LOG")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(func=_cmd_info)
    s = sub.add_parser("plot", help="the paper's figures from a log",
                       description="Joint angles desired vs actual, error against tolerance, torques against "
                                   "limits (rtcore.analysis.plots.tracking_figure); or chosen record columns.")
    s.add_argument("log", metavar="LOG")
    s.add_argument("--out", required=True, metavar="PNG")
    s.add_argument("--signals", metavar="COL,...",
                   help="plot these record columns instead (e.g. beta_hat2_rad_s2,beta_hat3_rad_s2,E2_rad_s,alarm_mask)")
    s.set_defaults(func=_cmd_plot)
    s = sub.add_parser("export", help="one channel as CSV or parquet; CAN frames as candump, ASC or BLF",
                       description="Write one channel as a table: /rtcore/cycle one column per record column; "
                                   "/joint_states by joint; the other channels flattened. --format candump|asc|blf "
                                   f"writes the {TOPIC_CAN} frames through python-can's writers (candump: "
                                   "`candump -l` format, which canplayer and python -m can.player replay), each "
                                   "frame at its own time (Unix s).")
    s.add_argument("log", metavar="LOG")
    s.add_argument("--format", choices=("csv", "parquet", *CAN_FORMATS), default="csv")
    s.add_argument("--channel", metavar="TOPIC",
                   help=f"default {TOPIC_CYCLE} ({TOPIC_CAN} for candump, asc, blf, the only channel they take)")
    s.add_argument("--can-channel", metavar="NAME",
                   help="candump: the interface name written on each frame (default: the run's bus.channel, else can0)")
    s.add_argument("--out", metavar="FILE", help="default: LOG with the format's suffix ('-': stdout, csv and candump)")
    s.set_defaults(func=_cmd_export)
    s = sub.add_parser("jitter", help="wake-up latency and per-task time percentiles, overruns",
                       description="Percentiles of the wake-up latency and of each task's time (from the "
                                   "histograms in rtcore.summary, or from the rows), overruns, budgets.")
    s.add_argument("log", metavar="LOG")
    s.add_argument("--out", metavar="PNG", help="also draw the histograms")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=_cmd_jitter)
    s = sub.add_parser("doctor", help="check a file's structure and name the damage",
                       description="Walk the file record by record: truncation (at which byte, inside what), "
                                   "missing summary / footer, CRC mismatches, statistics, sequence gaps, drops. "
                                   "Exit 0 if healthy, 1 if damaged.")
    s.add_argument("log", metavar="LOG")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=_cmd_doctor)
    s = sub.add_parser("recover", help="rebuild a readable indexed file from a cut-off one",
                       description="Copy every complete chunk (and the complete messages of a chunk cut off at "
                                   "the end), schemas, channels, metadata and attachments into a new, indexed "
                                   "file; recompute rtcore.summary if it was lost.")
    s.add_argument("log", metavar="LOG")
    s.add_argument("out", metavar="OUT")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=_cmd_recover)
    return p


def _cmd_info(args) -> int:
    prog = Progress("scanning")
    r = log_info(args.log, progress=prog)
    prog.done()
    if args.json:
        print(jsonout.dumps(r, indent=2))
    else:
        print_info(r)
    return EXIT_OK


def _cmd_plot(args) -> int:
    from rtcore.analysis.plots import tracking_figure

    prog = Progress("reading")
    data = read_log(args.log, progress=prog)
    prog.done()
    if len(data.rows) == 0:
        raise LogError(f"{args.log}: no cycles to plot")
    title = f"{Path(args.log).name}"
    sc = data.metadata.get(META_SCENARIO, {}).get("name")
    if sc:
        title += f": scenario {sc}"
    if args.signals:
        sig = [s.strip() for s in args.signals.split(",") if s.strip()]
        bad = [s for s in sig if s not in data.layout.index]
        if bad:
            raise LogError(f"{args.log}: no column {bad[0]!r} (columns: {', '.join(data.layout.columns)})")
        signals_figure(data.rows, data.layout, sig, args.out, title=title)
    else:
        ctl = _config_plain(data.metadata).get("control", {})
        tracking_figure(data.rows, data.layout, ctl.get("tolerance_rad", (0.005, 0.0025)), args.out,
                        title=title, torque_limit_nm=ctl.get("torque_limit_nm"),
                        fault_time_s=_scenario_fault_time(data.metadata))
    print(f"{args.out}: {len(data.rows)} cycles")
    return EXIT_OK


def _cmd_export(args) -> int:
    suffix = {"candump": "log"}.get(args.format, args.format)
    out = args.out or str(Path(args.log).with_suffix("." + suffix))
    if args.format in CAN_FORMATS:
        if args.channel not in (None, TOPIC_CAN):
            raise LogError(f"--format {args.format} exports {TOPIC_CAN} only, not {args.channel}")
        if out == "-" and args.format != "candump":
            raise LogError(f"{args.format} cannot go to stdout; give --out FILE")
        prog = Progress("reading")
        # python-can's writer closes its file when done: to stdout, it gets one of its own.
        target = open(os.dup(sys.stdout.fileno()), "w") if out == "-" else out  # noqa: SIM115
        n = export_can(args.log, args.format, target, channel_name=args.can_channel, progress=prog)
        prog.done()
        if out != "-":
            print(f"{out}: {n} CAN frames ({args.format})")
        return EXIT_OK
    args.channel = args.channel or TOPIC_CYCLE
    if args.format == "parquet":
        try:
            import pyarrow
            import pyarrow.parquet as pq
        except ImportError:
            raise LogError("parquet export needs pyarrow: `.venv/bin/pip install pyarrow` "
                           "(or use --format csv)") from None
        if out == "-":
            raise LogError("parquet cannot go to stdout; give --out FILE")
    prog = Progress("reading")
    cols, rows = export_table(args.log, args.channel, progress=prog)
    prog.done()
    if args.format == "parquet":
        table = pyarrow.table({c: [r[i] for r in rows] for i, c in enumerate(cols)})
        pq.write_table(table, out)
    else:
        fh = sys.stdout if out == "-" else open(out, "w", newline="")
        try:
            w = csv.writer(fh)
            w.writerow(cols)
            for r in rows:
                w.writerow(["" if v is None else (repr(v) if isinstance(v, float) else v) for v in r])
        finally:
            if fh is not sys.stdout:
                fh.close()
    if out != "-":
        print(f"{out}: {len(rows)} rows x {len(cols)} columns ({args.channel})")
    return EXIT_OK


def _cmd_jitter(args) -> int:
    prog = Progress("reading")
    j = jitter_data(args.log, progress=prog)
    prog.done()
    table = {}
    for n, h in j["series"].items():
        s = h.summary().as_dict()
        s["budget_us"] = j["budgets"].get(n)
        s["overruns"] = j["overruns"].get(n)
        table[n] = s
    if args.out:
        jitter_figure(j["series"], j["budgets"], args.out, title=Path(args.log).name)
    if args.json:
        print(jsonout.dumps({"source": j["source"], "records": j["records"], "overrun_cycles": j["overrun_cycles"],
                          "series": table, "plot": args.out}, indent=2))
        return EXIT_OK
    print(f"{args.log}: {j['records']} cycles, {j['overrun_cycles']} with an overrun (from the {j['source']})")
    print("  [us]             count      min   median      p99    p99.9      max   budget  overruns")
    for n, s in table.items():
        if not s["count"]:
            print(f"  {n:<14}{0:>8}  (not measured{': lockstep run' if n == 'wake_latency' else ''})")
            continue
        print(f"  {n:<14}{s['count']:>8}{s['min']:9.1f}{s['median']:9.1f}{s['p99']:9.1f}{s['p999']:9.1f}"
              f"{s['max']:9.1f}{_fmt(s['budget_us'], '9.0f'):>9}{'' if s['overruns'] is None else s['overruns']:>10}")
    if args.out:
        print(f"  plot: {args.out}")
    return EXIT_OK


def _cmd_doctor(args) -> int:
    prog = Progress("checking")
    r = doctor(args.log, progress=prog)
    prog.done()
    if args.json:
        print(jsonout.dumps(r, indent=2))
    else:
        print(f"{r['file']}: {'OK' if r['ok'] else 'DAMAGED'}: {r['size_bytes']} bytes, {r['chunks']} chunks, "
              f"{r['messages']} messages")
        for p in r["problems"]:
            print(f"  problem: {p}")
        for n in r["notes"]:
            print(f"  note: {n}")
        if not r["ok"] and r["truncated_at"] is not None:
            print(f"  fix: rtlog recover {args.log} OUT.mcap")
    return EXIT_OK if r["ok"] else EXIT_DAMAGED


def _cmd_recover(args) -> int:
    prog = Progress("recovering")
    r = recover(args.log, args.out, progress=prog)
    prog.done()
    if args.json:
        print(jsonout.dumps(r, indent=2))
    else:
        cut = f", source cut off at byte {r['truncated_at']}" if r["truncated_at"] is not None else ""
        print(f"{r['output']}: {r['messages']} messages from {r['complete_chunks']} complete chunk(s)"
              f" + {r['salvaged_messages']} salvaged from a cut-off chunk{cut}"
              + (f"; {r['bad_chunks']} damaged chunk(s) skipped" if r["bad_chunks"] else "")
              + (f"; {r['unreadable_bytes']} bytes from byte {r['truncated_at_record']} are no MCAP records"
                 if r["unreadable_bytes"] else ""))
    # Whole chunks, or bytes, that could not be read are data lost, not a cut-off tail: not a success.
    return EXIT_DAMAGED if r["bad_chunks"] or r["unreadable_bytes"] else EXIT_OK


def main(argv=None) -> int:
    args = parse(build_parser(), sys.argv[1:] if argv is None else argv)
    if isinstance(args, int):
        return args
    try:
        return args.func(args)
    except BrokenPipeError:
        # The reader went away (`rtlog info | head`): what it wanted it has; nothing to say.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)                 # what is still buffered for stdout goes nowhere
        return EXIT_OK
    except LogError as exc:
        print(f"rtlog: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ValueError as exc:
        # Content that does not parse where a record is whole (metadata has no CRC): damage.
        print(f"rtlog: {args.log}: damaged content: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        print(f"rtlog: {exc.filename or ''}: {exc.strerror}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("rtlog: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
