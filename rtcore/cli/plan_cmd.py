"""``rtcore plan``: Cahill's Steps 1-4 (paper Sec. III) for a scenario, executed and verified.

Prints the gains (Eq. 18), the durations (trial, time-optimal, with the Eq. 19 reserve),
the compensation-torque margins, the Kalman low-pass's measured benefit and the figures of
the executed Step 4 run; ``--out`` writes the Step 4 trajectory (the trajectory file format
of ``rtcore.planning.trajectory``, with ``kp``, ``kv`` and ``tolerance_rad`` in its metadata) for
``rtcore sim --trajectory``; ``--plot`` draws the s-s' phase plane, q_d'' and the torques.
"""

from __future__ import annotations

import sys

import numpy as np

from rtcore import jsonout

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def add_parser(sub) -> None:
    p = sub.add_parser(
        "plan", help="time-optimal planning to a prescribed tolerance (Cahill's Steps 1-4)",
        description="Plan the scenario's path time-optimally under the torque limits, identify the "
                    "acceleration disturbance q_d'' from a trial run (Eq. 12, Kalman low-pass), set "
                    "the gains for the prescribed tolerance (Eq. 18), hold the compensation torque "
                    "in reserve (Eqs. 14, 19), replan, and run the result on the scenario's plant. "
                    "Exit 0 if the executed run stays inside the tolerance and the torque limits, "
                    "1 if not, 2 on a bad config or an infeasible request.")
    p.add_argument("--config", metavar="FILE", help="controller config (default: config/rtcore.yaml)")
    p.add_argument("--scenario", metavar="NAME|FILE", default="nominal",
                   help="shipped scenario name or a YAML file (default: nominal); its faults are "
                        "left out: the plan is made for the healthy robot")
    p.add_argument("--out", metavar="TRAJ", help="write the Step 4 trajectory (CSV, rtcore-trajectory v1)")
    p.add_argument("--plot", metavar="PNG", help="phase plane, q_d'' raw vs filtered, torques vs limits")
    p.add_argument("--no-verify", action="store_true", help="skip the Step 4 verification run")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the summary")
    p.set_defaults(func=run)


def _pair(v, scale=1.0, fmt="{:.4g}") -> str:
    return "(" + ", ".join(fmt.format(x * scale) for x in v) + ")"


def print_summary(r: dict) -> None:
    print(f"scenario {r['scenario']}: Cahill's Steps 1-4 at {r['rate_hz']:g} Hz")
    t = r["trial"]
    print(f"  trial ({r['trial_timing']} timing, {t['traversals']} traversals, hand-set kp {_pair(t['kp'])}): "
          f"traversal {r['duration_nominal_s']:.4f} s, clamped cycles {t['clamped_cycles']}, "
          f"max |e| {_pair(t['max_abs_error_rad'], 1e3)} mrad")
    k = r["kalman"]
    if "factor" in k:
        print(f"  q_d'' max |filtered| {_pair(r['max_abs_qdd_disturbance_rad_s2'])} rad/s^2; Kalman low-pass "
              f"(RTS) cuts the rms error against the true q_d'' by {_pair(k['factor'], fmt='{:.1f}')} "
              f"(causal filter alone {_pair(k['causal_factor'], fmt='{:.1f}')})")
    print(f"  kp {_pair(r['kp'])} 1/s^2   kv {_pair(r['kv'])} 1/s   (Eq. 18, e = "
          f"{r['tolerance_fraction']:g} x {_pair(r['tolerance_rad'], 1e3)} mrad)")
    m = r["tau_cm_margin_nm"]
    print(f"  tau_cm margins low {_pair(m['low'])} high {_pair(m['high'])} N m "
          f"(Eq. 10 alone: low {_pair(r['tau_cm_margin_eq10_nm']['low'])} high "
          f"{_pair(r['tau_cm_margin_eq10_nm']['high'])}; {len(r['margin_rounds'])} margin rounds)")
    print(f"  duration: time-optimal {r['duration_optimal_s']:.4f} s, with reserve "
          f"{r['duration_with_reserve_s']:.4f} s; planning {r['planning_time_s']:.3f} s")
    if "max_abs_error_rad" in r:
        tol = r["tolerance_rad"]
        print(f"  Step 4 run ({r['verify_duration_s']:g} s): max |e| {_pair(r['max_abs_error_rad'], 1e3)} mrad, "
              f"tolerance {_pair(tol, 1e3)} mrad -> {'inside' if r['within_tolerance'] else 'OUTSIDE'}")
        print(f"  max |tau| {_pair(r['max_abs_torque_nm'])} N m (commanded {_pair(r['max_abs_torque_cmd_nm'])}), "
              f"clamped cycles {r['clamped_cycles']}")


def plan_figure(result, out_png, *, title: str = "", torque_limit_nm=None) -> None:
    """The phase plane s-s' (time-optimal vs with reserve), q_d'' raw vs filtered (vs true),
    and the Step 4 run's torques against the limits and the reserve."""
    from rtcore.analysis.metrics import tracking_error
    from rtcore.analysis.plots import _pyplot

    plt = _pyplot()
    fig, axes = plt.subplots(3, 2, figsize=(12, 10))
    ax = axes[0, 0]
    for sol, name in ((result.optimal, "time-optimal"), (result.reserve, "with reserve (Eq. 19)")):
        ax.plot(sol.grid_s, sol.grid_sd, lw=1.2, label=f"{name}: {sol.duration_s:.3f} s")
    ax.set_xlabel("s")
    ax.set_ylabel("s' [1/s]")
    ax.set_title("phase plane")
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    rows, layout = result.verification_rows, result.verification_layout
    if rows is not None:
        t = layout.col(rows, "t_s")
        e = tracking_error(rows, layout)
        for j in range(2):
            ax.plot(t, e[:, j] / result.tolerance_rad[j], lw=0.7, label=f"joint {j + 2}")
        ax.axhline(1.0, color="r", ls=":")
        ax.axhline(-1.0, color="r", ls=":")
        ax.set_ylabel("e / tolerance")
        ax.set_xlabel("t [s]")
        ax.set_title("Step 4 run: tracking error")
        ax.legend(fontsize=8)
    d = result.disturbance
    for j in range(2):
        ax = axes[1, j]
        ax.plot(d.t_s, d.raw[:, j], color="0.8", lw=0.4, label="raw (Eq. 12, finite differences)")
        if d.true is not None:
            ax.plot(d.t_s, d.true[:, j], lw=0.8, label="true")
        ax.plot(d.t_s, d.filtered[:, j], lw=1.2, label="Kalman + RTS")
        untrusted = np.nonzero(~d.trusted)[0]
        for part in np.split(untrusted, np.nonzero(np.diff(untrusted) > 1)[0] + 1) if len(untrusted) else ():
            ax.axvspan(d.t_s[part[0]], d.t_s[part[-1]], color="k", alpha=0.08, lw=0)
        span = 4.0 * max(float(np.abs(d.filtered[:, j]).max()), 0.1)
        ax.set_ylim(-span, span)
        ax.set_ylabel("q_d'' [rad/s^2]")
        ax.set_title(f"joint {j + 2}: identified q_d'' (trial; shaded: smoother unsettled, unused)")
        ax.legend(fontsize=7, loc="upper right")
    if rows is not None:
        t = layout.col(rows, "t_s")
        tau = layout.pair(rows, "tau", "cmd_nm")
        n = min(len(t), 3 * result.trajectory.samples)
        lim = result.reserve.limits
        for j in range(2):
            ax = axes[2, j]
            ax.plot(t[:n], tau[:n, j], lw=0.8, label="commanded")
            if torque_limit_nm is not None:
                for s in (-1, 1):
                    ax.axhline(s * torque_limit_nm[j], color="r", ls=":", lw=1)
            ax.axhline(lim.upper_nm[j], color="g", ls="--", lw=0.8, label="limit less reserve")
            ax.axhline(lim.lower_nm[j], color="g", ls="--", lw=0.8)
            ax.set_ylabel("torque [N m]")
            ax.set_xlabel("t [s]")
            ax.set_title(f"joint {j + 2}: Step 4 torque")
            ax.legend(fontsize=7, loc="upper right")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def run(args) -> int:
    from rtcore.cli.wiring import load_scenario, plan_scenario
    from rtcore.config import load_config
    from rtcore.planning.topp import PlanningError

    cfg = load_config(args.config)
    scenario = load_scenario(args.scenario)

    def progress(msg: str) -> None:
        print(f"rtcore plan: {msg}", file=sys.stderr, flush=True)

    try:
        result = plan_scenario(cfg, scenario, verify=not args.no_verify, use_cache=False, progress=progress)
    except PlanningError as exc:
        print(f"rtcore plan: cannot plan scenario {scenario.name!r}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    report = result.report()
    report["scenario"] = scenario.name
    if args.out:
        result.trajectory.save(args.out)
        report["out"] = args.out
    if args.plot:
        plan_figure(result, args.plot, title=f"rtcore plan --scenario {scenario.name}",
                    torque_limit_nm=cfg.control.torque_limit_nm)
        report["plot"] = args.plot
    if args.json:
        print(jsonout.dumps(report, indent=2))
    else:
        print_summary(report)
        for key in ("out", "plot"):
            if key in report:
                print(f"  {key}: {report[key]}")
    if "within_tolerance" in report and not (report["within_tolerance"] and report["torque_within_limits"]):
        return EXIT_FAILED
    return EXIT_OK
