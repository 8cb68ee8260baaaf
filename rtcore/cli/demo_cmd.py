"""``rtcore demo``: the main job on its embedded default, as ``make demo`` runs it."""

from __future__ import annotations

import sys

from rtcore import jsonout
from rtcore.cli.main import EXIT_FAILED, EXIT_OK, EXIT_USAGE
from rtcore.cli.report import fmt_pair, print_sim_summary, sim_report
from rtcore.cli.sim_cmd import run_logged
from rtcore.config import load_config


def add_parser(sub) -> None:
    p = sub.add_parser(
        "demo", help="the main job on its embedded default (what `make demo` runs)",
        description="Run the embedded default end to end in simulation and leave its summary "
                    "(summary.json) and figures (*.png) in --out.")
    p.add_argument("--out", default="out", metavar="DIR", help="output folder (default: out)")
    p.add_argument("--config", metavar="FILE", help="controller config (default: config/rtcore.yaml)")
    p.add_argument("--log", metavar="FILE.mcap", help="MCAP log of every cycle (default: OUT/run.mcap)")
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from rtcore.analysis.plots import fault_figure, tracking_figure
    from rtcore.cli.wiring import load_scenario, plan_scenario, run_sim

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = load_config(args.config)
    scenario = load_scenario("paper-fault")
    print(f"rtcore demo: scenario {scenario.name}: Cahill's Steps 1-4 (toppra), then the fault run",
          file=sys.stderr)
    plan = plan_scenario(cfg, scenario)
    traj, kp, kv = plan.trajectory, plan.kp, plan.kv
    log_path = args.log or str(out / "run.mcap")
    run = run_logged(run_sim, log_path, cfg, scenario, trajectory=traj, kp=kp, kv=kv)
    if run is None:
        return EXIT_USAGE
    bare = run_sim(cfg, scenario, trajectory=traj, kp=kp, kv=kv, accommodation=False)
    report = sim_report(run)
    report["plan"] = plan.report()
    report["without_accommodation"] = {k: v for k, v in sim_report(bare).items()
                                       if k not in ("timing", "cycle_compute_us", "between_cycles_us")}
    report["log"] = log_path
    png = out / "tracking.png"
    tracking_figure(run.rows, run.loop.layout, cfg.control.tolerance_rad, png,
                    title=f"rtcore demo: scenario {scenario.name} (with accommodation)",
                    torque_limit_nm=cfg.control.torque_limit_nm,
                    fault_time_s=report.get("fault_time_s"))
    fig = out / "paper_figs_4_6.png"
    fault_figure(run.rows, bare.rows, run.loop.layout, cfg.control.tolerance_rad, report["fault_time_s"], fig,
                 title="paper-fault: +10 % link-3 mass at t = 4 s (cf. the paper's Figs. 4-6)",
                 window_s=(report["fault_time_s"] - 1.0, scenario.duration_s))
    report["plots"] = [str(png), str(fig)]
    (out / "summary.json").write_text(jsonout.dumps(report, indent=2))
    print_sim_summary(report)
    b = report["without_accommodation"]
    print(f"  without accommodation: max |e| after the fault "
          f"{fmt_pair(b['error_by_phase_rad']['post_fault_peak'], 1e3)} mrad "
          f"(tolerance {fmt_pair(cfg.control.tolerance_rad, 1e3)} mrad)")
    print(f"  plan: kp {fmt_pair(plan.kp)}, kv {fmt_pair(plan.kv)}, traversal "
          f"{plan.reserve.duration_s:.3f} s (time-optimal without reserve {plan.optimal.duration_s:.3f} s)")
    print(f"  summary: {out / 'summary.json'}\n  figures: {png}, {fig}\n  log:     {log_path}")
    return EXIT_OK if run.result.reason.value == "completed" else EXIT_FAILED


