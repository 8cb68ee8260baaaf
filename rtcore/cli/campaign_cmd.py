"""``rtcore campaign``: thousands of seeded runs on a Dask cluster, with statistics and plots.

A campaign file (YAML, validated as the config is) names a base scenario, the healthy robots
and the faults to cross over it; every run's parameters follow from the file and its id, and
``rtcore sim --campaign FILE --run ID`` re-runs one. The runs are Dask tasks: a local cluster
of worker processes (--workers, default the core count), or an existing cluster
(--scheduler tcp://HOST:8786: ``dask scheduler`` on one machine, ``dask worker
tcp://HOST:8786 --nthreads 1`` on each of the others, all with rtcore installed). Each
robot's commissioning is one task, shared by all its runs.

The table (OUT/runs.parquet, one row per run: parameters, seed, software version and every
field of the run's ``rtcore sim --json``) is written as runs finish; --resume skips the runs
already in it. A run that fails, times out or loses its worker is retried once, then kept
as a failed row. Then: per fault class detection rate, delay quantiles and outcomes; the
false-alarm rate with its 95 % Clopper-Pearson interval; the threshold sweep; PNG plots
(OUT/delay_vs_fault_size.png, OUT/healthy_peak_vs_delta.png); OUT/summary.json.

The paper's question (config/campaigns/paper-mass-sweep.yaml): how do the detection delay
and the accommodation outcome change with the link-3 mass fault from +2 % to +50 %?

    name: paper-mass-sweep
    scenario: paper-fault
    seed: 1
    healthy_robots: 20
    fault_robots: 10
    faults:
      kind: [link_mass]
      link: [3]
      scale: [1.02, 1.05, 1.10, 1.15, 1.20, 1.30, 1.40, 1.50]
      time_s: [4.0]
    factors:
      model_error: [0.05]

Exit status 0 when every run completed, 1 when some failed, 2 for a bad file or option.
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import time
from pathlib import Path

from rtcore import jsonout
from rtcore.cli.args import COUNT, number
from rtcore.cli.main import EXIT_FAILED, EXIT_OK, EXIT_USAGE

SUMMARY_NAME = "summary.json"


def add_parser(sub) -> None:
    p = sub.add_parser("campaign", help="thousands of seeded runs on a Dask cluster, with statistics and plots",
                       description=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", metavar="FILE.yaml",
                   help="campaign file, or a shipped campaign's name (config/campaigns/NAME.yaml)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, tcp://HOST:8786")
    p.add_argument("--workers", type=COUNT, metavar="N",
                   help="worker processes of the local cluster (default: the core count)")
    p.add_argument("--out", metavar="DIR", help="where the table, summary and plots go (default: out/campaign-NAME)")
    p.add_argument("--resume", action="store_true", help="skip the runs already in DIR's table")
    p.add_argument("--in-flight", type=number(int, min=1), metavar="N",
                   help="runs submitted at a time (default: 2 x worker threads + 2)")
    p.add_argument("--summary-only", action="store_true",
                   help="run nothing: the summary and plots of the runs already in DIR's table")
    p.add_argument("--no-plots", action="store_true", help="write no PNG")
    p.add_argument("--json", action="store_true", help="print one JSON object (the summary)")
    p.set_defaults(func=run)


def software_version() -> str:
    """rtcore's version, and the source tree's git commit when it is a checkout."""
    from importlib.metadata import version

    out = f"rtcore {version('rtcore')}"
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "-C", str(here), "describe", "--always", "--dirty"], capture_output=True,
                                text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return out
    return f"{out} ({commit})" if commit else out


class Reporter:
    """Progress on stderr: a line rewritten in place on a terminal, else one every 10 s."""

    def __init__(self, name: str, stream=None):
        self.name, self.stream = name, stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty()
        self._last = 0.0

    def __call__(self, state, final: bool = False) -> None:
        now = time.monotonic()
        if not final and now - self._last < (1.0 if self.tty else 10.0):
            return
        self._last = now
        end = "\n" if final or not self.tty else ""
        start = "\r" if self.tty else ""
        print(f"{start}campaign {self.name}: {state.line()}", end=end, file=self.stream, flush=True)


def campaign_records(file: str):
    """The campaign of ``file`` and its run records, every one's config and scenario built."""
    from rtcore.campaign.spec import load_campaign
    from rtcore.cli.campaign_runs import check

    campaign = load_campaign(file)
    records = campaign.runs()
    check(records, campaign.source)
    return campaign, records


def execute_campaign(campaign, records, out_dir: Path, *, scheduler=None, workers=None, resume=False,
                     in_flight=None, say=print, progress=None):
    """Run ``records`` (all or those not yet in ``out_dir``'s table); returns the table's rows.
    A table of another campaign in ``out_dir``, or one without ``resume``: ``TableRefused``."""
    from rtcore.campaign.engine import Cluster, base_row, execute
    from rtcore.campaign.table import Table, TableRefused
    from rtcore.cli import campaign_runs

    table = Table(out_dir)
    before = table.rows()
    if before and not resume:
        raise TableRefused(f"{out_dir} already holds {len(before)} runs of a campaign: --resume to go on, "
                         f"or another --out")
    other = {r["run.campaign_digest"] for r in before.values()} - {campaign.digest}
    if other:
        raise TableRefused(f"{out_dir} holds the runs of another campaign (digest {min(other)}, "
                         f"this file's is {campaign.digest}): another --out")
    done = {rid for rid, r in before.items() if r["run.status"] == "ok"}
    version = software_version()

    def row_of(record):
        return base_row(record, digest=campaign.digest, version=version,
                        command=f"rtcore sim --campaign {campaign.source} --run {record['run_id']}")

    cluster = Cluster.connect(scheduler, workers)
    try:
        say(f"campaign {campaign.name}: {len(records)} runs ({len(done)} already in {table.path.parent}), "
            f"{cluster.threads} worker threads, scheduler {cluster.scheduler_address}, dashboard {cluster.dashboard}")
        state = execute(records, cluster=cluster, table=table, run_fn=campaign_runs.run_record,
                        plan_fn=campaign_runs.commission_on_worker, plan_key=campaign_runs.plan_key,
                        row_of=row_of, progress=progress, in_flight=in_flight, done_ids=done)
        if progress is not None:
            progress(state, final=True)
    finally:
        cluster.close()
        table.combine()
    return list(table.rows().values()), table.path


def run(args) -> int:
    from rtcore.campaign.table import Table, TableRefused

    campaign, records = campaign_records(args.file)
    out_dir = Path(args.out) if args.out else Path("out") / f"campaign-{campaign.name}"

    def say(line):
        print(f"rtcore {line}", file=sys.stderr)

    def stop(signum, frame):
        raise KeyboardInterrupt

    if args.summary_only:
        table = Table(out_dir)
        rows = list(table.rows().values())
        if not rows or {r["run.campaign_digest"] for r in rows} != {campaign.digest}:
            print(f"rtcore campaign: {out_dir} holds no runs of this campaign", file=sys.stderr)
            return EXIT_USAGE
        return _summarize(args, campaign, out_dir, rows, table.combine())
    # SIGTERM (a service manager, kill) stops as Ctrl-C does: the runs in flight cancelled,
    # the table combined from every row written.
    before = signal.signal(signal.SIGTERM, stop)
    try:
        rows, table_path = execute_campaign(campaign, records, out_dir, scheduler=args.scheduler,
                                            workers=args.workers, resume=args.resume, in_flight=args.in_flight,
                                            say=say, progress=Reporter(campaign.name))
    except TableRefused as exc:
        print(f"rtcore campaign: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        print(f"rtcore campaign: cannot reach the scheduler {args.scheduler}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    finally:
        signal.signal(signal.SIGTERM, before)
    return _summarize(args, campaign, out_dir, rows, table_path)


def _summarize(args, campaign, out_dir: Path, rows: list[dict], table_path: Path) -> int:
    from rtcore.campaign import plots, summary

    result = summary.summarize(rows)
    result.update(campaign=campaign.name, file=campaign.source, table=str(table_path),
                  campaign_digest=campaign.digest, planned_runs=len(campaign.runs()))
    if not args.no_plots:
        made = []
        if plots.delay_figure(rows, out_dir / "delay_vs_fault_size.png", title=f"campaign {campaign.name}"):
            made.append(str(out_dir / "delay_vs_fault_size.png"))
        if plots.peak_figure(rows, result, out_dir / "healthy_peak_vs_delta.png", title=f"campaign {campaign.name}"):
            made.append(str(out_dir / "healthy_peak_vs_delta.png"))
        result["plots"] = made
    (out_dir / SUMMARY_NAME).write_text(jsonout.dumps(result, indent=2) + "\n")
    if args.json:
        print(jsonout.dumps(result, indent=2))
    else:
        print(summary.text(result))
        print(f"table: {table_path}")
        for p in result.get("plots", []):
            print(f"plot:  {p}")
    return EXIT_OK if result["failed"] == 0 else EXIT_FAILED
