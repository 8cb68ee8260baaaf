"""A campaign table's statistics: detection by fault class, the false-alarm rate, the delta sweep.

Counted over the runs that completed (``run.status = ok``):

- per fault class (``run.fault_class``: kind, link or joint, profile, time): runs, detection
  rate, detection and accommodation delay quantiles, the runs' outcomes (the report's
  ``outcome``) and what the detector did (``Detection``), and the same per fault scale;
- the false-alarm rate: healthy runs with an alarm / healthy runs, with its two-sided 95 %
  Clopper-Pearson interval (exact binomial: the beta distribution's 2.5 % and 97.5 % points);
- the delta sweep: for each threshold ``k`` x delta of ``RATIO_LEVELS``, from the recorded
  detection statistic (``rtcore.analysis.detection_stats``): healthy runs that would alarm,
  faulted runs that would alarm before the fault, and the detection delay of the others.
  A run that alarmed is undetermined for thresholds above its statistic's peak at the alarm.
"""

from __future__ import annotations

import enum

import numpy as np

from rtcore.analysis.detection_stats import RATIO_LEVELS, level_key

QUANTILES = (0.1, 0.5, 0.9)


class Detection(enum.Enum):
    """What the detector did in a run (how the run ended for the robot is its report's
    ``outcome``: healthy, accommodated, degraded, not_accommodated, stopped)."""

    QUIET = "quiet"                # healthy robot, no alarm
    FALSE_ALARM = "false_alarm"    # an alarm on a healthy robot, or before the fault
    DETECTED = "detected"          # the fault detected, no alarm before it
    MISSED = "missed"              # the fault never detected


def detection(row: dict) -> Detection:
    """The detector's part in a completed run, from its report's columns."""
    if (row.get("false_alarms") or 0) > 0:
        return Detection.FALSE_ALARM
    if row["run.kind"] == "healthy":
        return Detection.QUIET
    return Detection.DETECTED if row.get("detected") else Detection.MISSED


def _counts(values) -> dict:
    out: dict[str, int] = {}
    for v in values:
        key = v.value if isinstance(v, Detection) else str(v)
        out[key] = out.get(key, 0) + 1
    return dict(sorted(out.items()))


def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> tuple[float | None, float | None]:
    """The exact two-sided interval of a binomial proportion k / n (None, None for n = 0)."""
    from scipy.stats import beta

    if n == 0:
        return None, None
    a = 1.0 - confidence
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def _quantiles(values) -> dict | None:
    v = np.asarray([x for x in values if x is not None], float)
    if v.size == 0:
        return None
    return {f"p{round(100 * q)}": float(np.quantile(v, q)) for q in QUANTILES} | {"max": float(v.max()),
                                                                                   "n": int(v.size)}


def _peak_ratio(row: dict) -> float | None:
    return row.get("peak_detection_ratio_pre_fault")


def _alarmed(row: dict) -> bool:
    return row.get("alarm_time_s") is not None


def sweep(ok: list[dict]) -> list[dict]:
    """The delta sweep (module docstring), one entry per threshold multiple ``k``."""
    healthy = [r for r in ok if r["run.kind"] == "healthy"]
    faulted = [r for r in ok if r["run.kind"] == "faulted"]
    out = []
    for k in RATIO_LEVELS:
        h_alarm = sum(1 for r in healthy if (_peak_ratio(r) or 0.0) >= k)
        h_unknown = sum(1 for r in healthy if (_peak_ratio(r) or 0.0) < k and _alarmed(r))
        delays, missed, unknown, pre = [], 0, 0, 0
        by_class: dict[str, dict] = {}
        for r in faulted:
            c = by_class.setdefault(r["run.fault_class"], {"detected": 0, "missed": 0, "undetermined": 0,
                                                           "pre_fault_alarms": 0, "delays": []})
            if (_peak_ratio(r) or 0.0) >= k:
                pre += 1
                c["pre_fault_alarms"] += 1
                continue
            d = r.get(f"first_passage_after_fault_s.{level_key(k)}")
            if d is not None:
                delays.append(d)
                c["detected"] += 1
                c["delays"].append(d)
            elif _alarmed(r):
                unknown += 1
                c["undetermined"] += 1
            else:
                missed += 1
                c["missed"] += 1
        for c in by_class.values():
            c["detection_delay_s"] = _quantiles(c.pop("delays"))
        determined = len(healthy) - h_unknown
        _, hi = clopper_pearson(h_alarm, determined)
        out.append({"threshold_scale": k, "healthy_alarms": h_alarm, "healthy_undetermined": h_unknown,
                    "false_alarm_rate": h_alarm / determined if determined else None,
                    "false_alarm_rate_upper_95": hi, "faulted_pre_fault_alarms": pre,
                    "detected": len(delays), "missed": missed, "faulted_undetermined": unknown,
                    "detection_delay_s": _quantiles(delays), "by_fault_class": by_class})
    return out


def by_fault_class(ok: list[dict]) -> dict:
    classes: dict[str, list[dict]] = {}
    for r in ok:
        classes.setdefault(r["run.fault_class"], []).append(r)
    out = {}
    for name, rows in classes.items():
        entry = {"runs": len(rows), "outcomes": _counts(r.get("outcome") for r in rows),
                 "detection": _counts(detection(r) for r in rows)}
        if name != "healthy":
            det = sum(1 for r in rows if r.get("detected"))
            entry.update({"detected": det, "detection_rate": det / len(rows),
                          "detection_delay_s": _quantiles(r.get("detection_delay_s") for r in rows),
                          "accommodation_delay_s": _quantiles(r.get("accommodation_delay_s") for r in rows),
                          "by_scale": _by_scale(rows)})
        out[name] = entry
    return out


def _by_scale(rows: list[dict]) -> list[dict]:
    scales = sorted({r["param.fault.scale"] for r in rows})
    out = []
    for s in scales:
        at = [r for r in rows if r["param.fault.scale"] == s]
        det = [r for r in at if r.get("detected")]
        out.append({"scale": s, "runs": len(at), "detected": len(det),
                    "detection_delay_s": _quantiles(r.get("detection_delay_s") for r in at),
                    "outcomes": _counts(r.get("outcome") for r in at),
                    "accommodation_delay_s": _quantiles(r.get("accommodation_delay_s") for r in at)})
    return out


def summarize(rows: list[dict]) -> dict:
    """The campaign's figures from its table's rows (``rtcore.campaign.table.read_table``)."""
    ok = [r for r in rows if r.get("run.status") == "ok"]
    failed = [r for r in rows if r.get("run.status") == "failed"]
    healthy = [r for r in ok if r["run.kind"] == "healthy"]
    false_alarms = sum(1 for r in healthy if (r.get("false_alarms") or 0) > 0)
    lo, hi = clopper_pearson(false_alarms, len(healthy))
    peaks = [p for p in (_peak_ratio(r) for r in healthy) if p is not None]
    wall = [r["run.wall_s"] for r in ok if r.get("run.wall_s") is not None]
    return {
        "runs": len(rows), "completed": len(ok), "failed": len(failed),
        "failures": [{"run": r["run.id"], "error": r.get("run.error")} for r in failed],
        "healthy_runs": len(healthy), "false_alarms": false_alarms,
        "false_alarm_rate": false_alarms / len(healthy) if healthy else None,
        "false_alarm_rate_lower_95": lo, "false_alarm_rate_upper_95": hi,
        "healthy_peak_ratio_max": max(peaks) if peaks else None,
        "run_wall_s": _quantiles(wall),
        "fault_classes": by_fault_class(ok),
        "threshold_sweep": sweep(ok),
    }


def _fmt_q(q, scale=1e3, unit="ms") -> str:
    if q is None:
        return "-"
    return f"{scale * q['p50']:.0f} {unit} (p10 {scale * q['p10']:.0f}, p90 {scale * q['p90']:.0f})"


def text(summary: dict) -> str:
    """The summary as a few lines of text."""
    s = summary
    hi = s["false_alarm_rate_upper_95"]
    planned = s.get("planned_runs", s["runs"])
    lines = [f"{s['completed']} of {s['runs']} runs completed, {s['failed']} failed"
             + (f" ({planned - s['runs']} of the campaign's {planned} not run yet)" if planned > s["runs"] else ""),
             f"false alarms: {s['false_alarms']} of {s['healthy_runs']} healthy runs"
             + ("" if hi is None else f" (rate <= {hi:.3g} at 95 %, Clopper-Pearson)")]
    for name, c in s["fault_classes"].items():
        outcomes = ", ".join(f"{k} {v}" for k, v in c["outcomes"].items())
        if name == "healthy":
            lines.append(f"healthy: {c['runs']} runs; detector: "
                         f"{', '.join(f'{k} {v}' for k, v in c['detection'].items())}; outcomes: {outcomes}")
            continue
        lines.append(f"{name}: {c['runs']} runs, detected {c['detected']} ({100 * c['detection_rate']:.0f} %), "
                     f"delay {_fmt_q(c['detection_delay_s'])}, accommodation {_fmt_q(c['accommodation_delay_s'])}; "
                     f"outcomes: {outcomes}")
        for b in c["by_scale"]:
            lines.append(f"  scale {b['scale']:g}: detected {b['detected']}/{b['runs']}, delay "
                         f"{_fmt_q(b['detection_delay_s'])}; "
                         f"{', '.join(f'{k} {v}' for k, v in b['outcomes'].items())}")
    lines.append("threshold sweep (delta x k): false-alarm rate [upper 95 %], detection delay p50, undetermined")
    for w in s["threshold_sweep"]:
        rate = w["false_alarm_rate"]
        up = w["false_alarm_rate_upper_95"]
        d = w["detection_delay_s"]
        delay = "-" if d is None else f"{1e3 * d['p50']:.0f} ms"
        lines.append(f"  k {w['threshold_scale']:<6g} {'-' if rate is None else f'{rate:.3f}'} "
                     f"[{'-' if up is None else f'{up:.3f}'}]  {delay}  "
                     f"{w['healthy_undetermined'] + w['faulted_undetermined']}")
    return "\n".join(lines)
