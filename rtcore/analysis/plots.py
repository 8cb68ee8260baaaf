"""Figures drawn from per-cycle records (matplotlib, Agg: no display needed)."""

from __future__ import annotations

import numpy as np

from rtcore.analysis.metrics import tracking_error
from rtcore.records import RecordLayout


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, out_png, title: str, dpi: int) -> None:
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out_png, dpi=dpi)
    plt.close(fig)


def tracking_figure(rows: np.ndarray, layout: RecordLayout, tolerance_rad, out_png, *, title: str = "",
                    torque_limit_nm=None, fault_time_s=None) -> None:
    """Joint angles desired vs actual (the paper's Figs. 4a / 5a), the error against its tolerance,
    and the torques against their limits: one column per joint."""
    plt = _pyplot()
    t = layout.col(rows, "t_s")
    q_ref = layout.pair(rows, "q", "ref_rad")
    q_act = layout.pair(rows, "q", "true_rad")
    if np.isnan(q_act).all():
        q_act = layout.pair(rows, "q", "meas_rad")
    e = tracking_error(rows, layout)
    tau = layout.pair(rows, "tau", "nm")
    fig, axes = plt.subplots(3, 2, figsize=(12, 8), sharex=True)
    for j, name in enumerate(("joint 2", "joint 3")):
        ax = axes[0, j]
        ax.plot(t, np.degrees(q_ref[:, j]), "-", lw=1.2, label="desired")
        ax.plot(t, np.degrees(q_act[:, j]), "--", lw=1.0, label="real")
        ax.set_ylabel("angle [deg]")
        ax.set_title(name)
        ax.legend(loc="upper right", fontsize=8)
        ax = axes[1, j]
        ax.plot(t, 1e3 * e[:, j], lw=0.8)
        for s in (-1, 1):
            ax.axhline(s * 1e3 * tolerance_rad[j], color="r", ls=":", lw=1)
        ax.set_ylabel("error [mrad]")
        ax = axes[2, j]
        ax.plot(t, tau[:, j], lw=0.8)
        if torque_limit_nm is not None:
            for s in (-1, 1):
                ax.axhline(s * torque_limit_nm[j], color="r", ls=":", lw=1)
        ax.set_ylabel("torque [N m]")
        ax.set_xlabel("t [s]")
        if fault_time_s is not None:
            for a in axes[:, j]:
                a.axvline(fault_time_s, color="k", ls="-.", lw=0.8)
    _save(plt, fig, out_png, title, dpi=110)


def fault_figure(with_acc, without_acc, layout: RecordLayout, tolerance_rad, fault_time_s, out_png, *,
                 title: str = "", window_s: tuple[float, float] | None = None) -> None:
    """The paper's Figs. 4-6 from two runs of one scenario (rows of each):
    per joint, (a) desired and real angle without accommodation (Figs. 4a / 5a), (b) the
    NN output eta (Figs. 4b / 5b), (c) desired and real angle with reconfiguration (Fig. 6),
    and (d) both runs' tracking errors against the tolerance."""
    plt = _pyplot()

    def sel(rows):
        t = layout.col(rows, "t_s")
        m = np.ones_like(t, bool) if window_s is None else (t >= window_s[0]) & (t <= window_s[1])
        return rows[m], t[m]

    (rw, tw), (rn, tn) = sel(with_acc), sel(without_acc)
    fig, axes = plt.subplots(4, 2, figsize=(13, 11), sharex=True)
    for j, name in enumerate(("link 2", "link 3")):
        for row, rows, t, label in ((0, rn, tn, "without accommodation"), (2, rw, tw, "with reconfiguration")):
            ax = axes[row, j]
            ax.plot(t, np.degrees(layout.pair(rows, "q", "ref_rad")[:, j]), "-", lw=1.1, label="desired")
            ax.plot(t, np.degrees(layout.pair(rows, "q", "true_rad")[:, j]), "--", lw=1.0, label="real")
            ax.set_ylabel("angle [deg]")
            ax.set_title(f"{name}: {label}", fontsize=10)
            ax.legend(loc="upper right", fontsize=7)
        ax = axes[1, j]
        ax.plot(tn, layout.pair(rn, "beta_hat", "rad_s2")[:, j], lw=0.8, label="without accommodation")
        ax.plot(tw, layout.pair(rw, "beta_hat", "rad_s2")[:, j], lw=0.8, label="with reconfiguration")
        ax.set_ylabel("NN output beta_hat [rad/s^2]")
        ax.set_title(f"{name}: neural network output", fontsize=10)
        ax.legend(loc="upper left", fontsize=7)
        ax = axes[3, j]
        ax.plot(tn, 1e3 * tracking_error(rn, layout)[:, j], lw=0.8, label="without accommodation")
        ax.plot(tw, 1e3 * tracking_error(rw, layout)[:, j], lw=0.8, label="with reconfiguration")
        for s in (-1, 1):
            ax.axhline(s * 1e3 * tolerance_rad[j], color="r", ls=":", lw=1)
        ax.set_ylabel("error [mrad]")
        ax.set_xlabel("t [s]")
        ax.legend(loc="upper left", fontsize=7)
        for a in axes[:, j]:
            a.axvline(fault_time_s, color="k", ls="-.", lw=0.8)
    _save(plt, fig, out_png, title, dpi=100)
