"""A campaign's figures (PNG): delay against fault size, the healthy peak statistic against delta."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rtcore.analysis.plots import _pyplot, _save
from rtcore.campaign.summary import Detection, detection


def delay_figure(rows: list[dict], out_png: str | Path, title: str = "") -> bool:
    """Detection and accommodation delay against the fault's scale, one series per fault
    class (a run never detected or never back inside the tolerance is drawn at the top).
    False when the table has no faulted run."""
    faulted = [r for r in rows if r.get("run.status") == "ok" and r["run.kind"] == "faulted"]
    if not faulted:
        return False
    plt = _pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    for name in sorted({r["run.fault_class"] for r in faulted}):
        at = [r for r in faulted if r["run.fault_class"] == name]
        for ax, col in zip(axes, ("detection_delay_s", "accommodation_delay_s")):
            x = np.array([r["param.fault.scale"] for r in at])
            y = np.array([np.nan if r.get(col) is None else r[col] for r in at], float)
            dots = ax.plot(x, 1e3 * y, "o", alpha=0.5, ms=4, label=name)[0]
            never = np.isnan(y)
            if never.any():
                top = max(np.nanmax(1e3 * y) * 1.1, 1.0) if (~never).any() else 1.0
                ax.plot(x[never], np.full(never.sum(), top), "x", color=dots.get_color())
            med = [(s, np.nanmedian(y[x == s])) for s in np.unique(x) if (~np.isnan(y[x == s])).any()]
            if med:
                ax.plot(*zip(*[(s, 1e3 * m) for s, m in med]), "-", color=dots.get_color())
    axes[0].set_ylabel("detection delay [ms]\n(x: not detected)")
    axes[1].set_ylabel("accommodation delay [ms]\n(x: never back inside)")
    axes[1].set_xlabel("fault scale")
    axes[0].legend(fontsize=7)
    for ax in axes:
        ax.grid(alpha=0.3)
    _save(plt, fig, out_png, title, 110)
    return True


def peak_figure(rows: list[dict], summary: dict, out_png: str | Path, title: str = "") -> bool:
    """The healthy runs' peak statistic (max_j of peak |Edet_j| / delta_j while armed) as a
    histogram, and the sweep's false-alarm rate with its 95 % upper bound against the
    threshold multiple k. False when there is no healthy run."""
    healthy = [r for r in rows if r.get("run.status") == "ok" and r["run.kind"] == "healthy"
               and r.get("peak_detection_ratio_pre_fault") is not None]
    if not healthy:
        return False
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    peaks = np.array([r["peak_detection_ratio_pre_fault"] for r in healthy])
    alarmed = np.array([detection(r) is Detection.FALSE_ALARM for r in healthy])
    bins = np.geomspace(max(peaks.min(), 1e-3) / 1.1, max(peaks.max(), 4.0) * 1.1, 40)
    ax.hist([peaks[~alarmed], peaks[alarmed]], bins=bins, stacked=True, label=["no alarm", "alarm"],
            color=["tab:blue", "tab:red"], alpha=0.7)
    ax.set_xscale("log")
    ax.set_xlabel("healthy peak statistic / delta  (threshold multiple k)")
    ax.set_ylabel("healthy runs")
    ax.axvline(1.0, color="k", ls="--", lw=1, label="delta (k = 1)")
    rate = ax.twinx()
    sw = summary["threshold_sweep"]
    k = [w["threshold_scale"] for w in sw]
    rate.plot(k, [w["false_alarm_rate"] for w in sw], "-o", color="tab:green", ms=3, label="false-alarm rate")
    rate.plot(k, [w["false_alarm_rate_upper_95"] for w in sw], ":", color="tab:green", label="upper 95 %")
    rate.set_ylabel("false-alarm rate")
    rate.set_ylim(0, 1)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = rate.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper left")
    _save(plt, fig, out_png, title, 110)
    return True
