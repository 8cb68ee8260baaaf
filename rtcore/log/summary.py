"""``RunSummary``: the run's summary folded row by row in the writer process (records, gaps,
drops, alarms, mode changes, detection and accommodation, timing histograms), written at
close as the ``rtcore.summary`` metadata record.
"""

from __future__ import annotations

import math

import numpy as np

from rtcore.records import Mode
from rtcore.runtime.timing import Histogram


def _pct(h: Histogram) -> dict:
    if h.n == 0:
        return {"median": None, "p99": None, "max": None}
    return {"median": h.percentile(50), "p99": h.percentile(99), "max": h.hi}


class RunSummary:
    """What a log's rows say about the run, accumulated batch by batch (writer, recover, info).

    Sequence gaps, alarm onsets, mode and decision changes, timing histograms, overruns;
    ``result()`` adds fault detection and remedy delays against the scenario's fault times
    (detection: first alarm at or after the fault; remedy: first change of mode away from
    nominal at or after it). The accommodation delay proper (error back inside the
    tolerance for good) is ``rtcore.analysis.metrics.fault_summary``'s, which needs the whole run."""

    def __init__(self, columns, task_names, scenario_faults=(), period_s: float = 1e-3, *,
                 lockstep: bool = False):
        self.columns = tuple(columns)
        self.ix = {c: i for i, c in enumerate(self.columns)}
        self.task_names = tuple(task_names)
        self.faults = list(scenario_faults)
        self.period_s = period_s
        self.lockstep = lockstep          # wake-up latency means nothing under a lockstep clock
        self.records = 0
        self.first_seq = self.last_seq = None
        self.gaps: list[list[int]] = []
        self.missing = 0
        self.first_t = self.last_t = None
        self.first_stamp = self.last_stamp = None
        self.wake = Histogram()
        self.task_h = {t: Histogram() for t in self.task_names}
        self.overruns = {t: 0 for t in self.task_names}
        self.skipped = {t: 0 for t in self.task_names}
        self.overrun_cycles = 0
        self.clamped_cycles = 0
        self.alarms: list[dict] = []
        self.modes: list[dict] = []
        self.decisions: list[dict] = []
        self._prev = {"alarm_mask": 0, "mode": 0, "decision": 0}
        self.events: dict[str, int] = {}
        self.safe_stops: list[dict] = []
        self.stop: dict = {}
        self._task_cols = [self.ix.get(f"{t}_us") for t in self.task_names]

    def add_rows(self, rows: np.ndarray) -> None:
        if len(rows) == 0:
            return
        ix = self.ix
        seq = rows[:, ix["seq"]].astype(np.int64)
        prev = self.last_seq
        if prev is not None:
            seq_all = np.concatenate([[prev], seq])
        else:
            seq_all = seq
            self.first_seq = int(seq[0])
            self.first_t = float(rows[0, ix["t_s"]])
            self.first_stamp = int(rows[0, ix["stamp_ns"]])
        d = np.diff(seq_all)
        for i in np.flatnonzero(d != 1):
            if len(self.gaps) < 1000:
                self.gaps.append([int(seq_all[i]), int(d[i] - 1)])
            if d[i] > 1:
                self.missing += int(d[i] - 1)
        self.last_seq = int(seq[-1])
        self.last_t = float(rows[-1, ix["t_s"]])
        self.last_stamp = int(rows[-1, ix["stamp_ns"]])
        self.records += len(rows)
        t_s = rows[:, ix["t_s"]]
        stamps = rows[:, ix["stamp_ns"]]
        for name, key, out in (("alarm_mask", "mask", self.alarms), ("mode", "mode", self.modes),
                               ("decision", "decision", self.decisions)):
            if name not in ix:
                continue
            v = np.nan_to_num(rows[:, ix[name]]).astype(np.int64)
            v_all = np.concatenate([[self._prev[name]], v])
            for i in np.flatnonzero(np.diff(v_all) != 0):
                if len(out) < 1000:
                    out.append({"cycle": int(seq[i]), "t_s": float(t_s[i]),
                                "stamp_ns": int(stamps[i]) if stamps[i] == stamps[i] else 0,
                                "from": int(v_all[i]), key: int(v[i])})
            self._prev[name] = int(v[-1])
        if "clamp_mask" in ix:
            self.clamped_cycles += int(np.count_nonzero(np.nan_to_num(rows[:, ix["clamp_mask"]])))
        om = np.nan_to_num(rows[:, ix["overrun_mask"]]).astype(np.int64) if "overrun_mask" in ix else None
        sm = np.nan_to_num(rows[:, ix["skipped_mask"]]).astype(np.int64) if "skipped_mask" in ix else None
        if om is not None:
            self.overrun_cycles += int(np.count_nonzero(om))
        for b, t in enumerate(self.task_names):
            if om is not None:
                self.overruns[t] += int(np.count_nonzero(om & (1 << b)))
            if sm is not None:
                self.skipped[t] += int(np.count_nonzero(sm & (1 << b)))
        add_w = self.wake.add
        for v in ([] if self.lockstep else rows[:, ix["wake_latency_us"]].tolist()):
            if not math.isnan(v):
                add_w(v)
        for t, c in zip(self.task_names, self._task_cols):
            if c is None:
                continue
            add = self.task_h[t].add
            skipped = sm & (1 << self.task_names.index(t)) if sm is not None else None
            vals = rows[:, c] if skipped is None else rows[skipped == 0, c]
            for v in vals.tolist():
                if not math.isnan(v):
                    add(v)

    def add_event(self, ev: dict) -> None:
        k = ev.get("kind", "")
        self.events[k] = self.events.get(k, 0) + 1
        stopped = k == "safe_stop" or (k == "run_end" and ev.get("reason") in (
            "safe_stop", "deadline_misses", "task_error"))
        if stopped and len(self.safe_stops) < 100:
            self.safe_stops.append({kk: ev.get(kk) for kk in ("cycle", "t_s", "reason", "detail") if kk in ev})
        if k == "run_end":
            self.stop = {kk: v for kk, v in ev.items() if kk not in ("kind",)}

    def fault_report(self) -> list[dict]:
        out = []
        for f in self.faults:
            t_f = float(f.get("time_s", 0.0))
            det = next((a for a in self.alarms if a["t_s"] >= t_f - 1e-12 and a["mask"]), None)
            acc = next((m for m in self.modes if m["t_s"] >= t_f - 1e-12 and m["mode"] != 0), None)
            within = self.last_t is not None and t_f <= self.last_t
            out.append({"kind": f.get("kind"), "time_s": t_f, "in_log": within,
                        "detected_t_s": det["t_s"] if det else None,
                        "detection_delay_s": det["t_s"] - t_f if det else None,
                        "remedy_t_s": acc["t_s"] if acc else None,
                        "remedy_mode": acc["mode"] if acc else None,
                        "remedy_delay_s": acc["t_s"] - t_f if acc else None})
        return out

    def result(self, **extra) -> dict:
        span = (self.last_t - self.first_t) if self.records else 0.0
        stamp_span = (self.last_stamp - self.first_stamp) if self.records else 0
        return {
            "records": self.records, "first_seq": self.first_seq, "last_seq": self.last_seq,
            "missing_records": self.missing, "seq_gaps": self.gaps,
            "first_t_s": self.first_t, "last_t_s": self.last_t,
            "duration_s": span + self.period_s if self.records else 0.0,
            "first_stamp_ns": self.first_stamp, "last_stamp_ns": self.last_stamp,
            "rate_hz": (self.records - 1) / (stamp_span * 1e-9) if self.records > 1 and stamp_span > 0 else None,
            "clamped_cycles": self.clamped_cycles, "overrun_cycles": self.overrun_cycles,
            "alarms": self.alarms, "modes": self.modes, "decisions": self.decisions,
            "faults": self.fault_report(), "events": self.events, "safe_stops": self.safe_stops,
            "stop": self.stop,
            "timing": {
                "wake_latency_us": dict(self.wake.summary().as_dict(), histogram=self.wake.to_dict()),
                "tasks": {t: dict(h.summary().as_dict(), overruns=self.overruns[t], skipped=self.skipped[t],
                                  histogram=h.to_dict()) for t, h in self.task_h.items()},
            },
            **extra,
        }


_MODE_NAMES = {m.value: m.name.lower() for m in Mode}




