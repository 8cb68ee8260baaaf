"""``rtlog plot`` and ``rtlog jitter``: signals and timing of a log as figures.
"""

from __future__ import annotations

import json
from pathlib import Path

from rtcore.tools.rtlog.info import _config_plain, _indexed_summary

from rtcore.log.reader import (
    read_log,
)
from rtcore.log.schemas import (
    META_RUN,
    META_SCENARIO,
    META_SUMMARY,
)
from rtcore.log.summary import RunSummary
from rtcore.runtime.timing import Histogram


# -- plot -------------------------------------------------------------------------------------
def _scenario_fault_time(metadata) -> float | None:
    import yaml

    sc = metadata.get(META_SCENARIO, {}).get("yaml")
    if not sc:
        return None
    faults = (yaml.safe_load(sc) or {}).get("faults") or []
    return float(faults[0]["time_s"]) if faults else None


def signals_figure(rows, layout, signals, out_png, *, title: str = "") -> None:
    """One panel per signal (record column) against t_s."""
    from rtcore.analysis.plots import _pyplot

    plt = _pyplot()
    t = layout.col(rows, "t_s")
    fig, axes = plt.subplots(len(signals), 1, figsize=(11, 2.2 * len(signals) + 0.6), sharex=True, squeeze=False)
    for ax, s in zip(axes[:, 0], signals):
        ax.plot(t, layout.col(rows, s), lw=0.8)
        ax.set_ylabel(s, fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t [s]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


# -- jitter -----------------------------------------------------------------------------------
def jitter_data(path, *, progress=None) -> dict:
    """{series: Histogram} of wake-up latency and per-task time, overruns, budgets."""
    got = _indexed_summary(Path(path))
    metadata = got[1] if got is not None else None
    run = json.loads(metadata[META_SUMMARY]["json"]) if metadata and META_SUMMARY in metadata else None
    source = "summary"
    if run is None:
        data = read_log(path, progress=progress)
        metadata = data.metadata
        rs = RunSummary(data.layout.columns, data.layout.task_names, (), 1.0 / data.rate_hz,
                        lockstep=data.meta_json(META_RUN, "lossless", False))
        rs.add_rows(data.rows)
        run = rs.result()
        source = "rows"
    tm = run["timing"]
    budgets = {t: (v or {}).get("budget_us") for t, v in
               (_config_plain(metadata).get("timing", {}).get("tasks", {}) or {}).items()}
    series = {"wake_latency": Histogram.from_dict(tm["wake_latency_us"]["histogram"])}
    overruns = {}
    for t, v in tm["tasks"].items():
        series[t] = Histogram.from_dict(v["histogram"])
        overruns[t] = v.get("overruns", 0)
    return {"series": series, "overruns": overruns, "budgets": budgets, "source": source,
            "overrun_cycles": run.get("overrun_cycles"), "records": run.get("records")}


def jitter_figure(series: dict, budgets: dict, out_png, *, title: str = "") -> None:
    from rtcore.analysis.plots import _pyplot

    plt = _pyplot()
    names = [n for n, h in series.items() if h.n]
    fig, axes = plt.subplots(len(names), 1, figsize=(10, 1.9 * len(names) + 0.6), squeeze=False)
    for ax, n in zip(axes[:, 0], names):
        edges, counts = series[n].bins()
        ax.step(edges, counts, where="pre", lw=1)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylabel(n, fontsize=8)
        for p, ls in ((50, "--"), (99, ":")):
            ax.axvline(series[n].percentile(p), color="k", ls=ls, lw=0.8)
        if budgets.get(n):
            ax.axvline(budgets[n], color="r", lw=1)
    axes[-1, 0].set_xlabel("time [us]  (dashed: median, dotted: p99, red: budget)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)




