"""Detection, remedies and accommodation of a run, folded from its record rows in constant memory.

The one definition behind every report of a run: ``rtcore sim`` / ``demo`` (``--json``,
``out/summary.json``, through ``rtcore.cli.report``), the log writer's streaming summary
(``rtcore.log.summary``, the ``rtcore.summary`` record) and ``rtlog info``.
``FaultFigures.add_rows`` takes the rows in any split (one at a time, the writer's batches,
a whole trace) and gives the same result; ``rtcore.analysis.metrics.fault_summary`` and
``accommodation_delay_s`` are this fold over a whole trace.

Read from the record (docs/logging.md, "The record"), with ``T`` the fault time:

- **alarm**: bit 2 of ``alarm_mask`` (bits 0-1 say a joint's statistic is over delta once
  armed: not an alarm). An *onset* is a row with the bit set after one without it (or first).
- **detection**: the first alarm onset at or after ``T``; ``detection_delay_s`` is its
  ``t_s`` less ``T``. Onsets before ``T`` are false alarms (``false_alarms`` counts them);
  the estimator latches its alarm, so a false alarm leaves the fault itself undetected.
  Without a fault (``T`` None) every onset is a false alarm.
- **remedies**: onsets of ``mode`` bit 0 (Eq. 27 in force: reconfiguration, the dynamics
  remedy), bit 1 (a replanned trajectory swapped in: the saturation remedy) and bit 2 (the
  work cycle slowed: the fallback); ``reconfiguration_time_s`` / ``replanning_time_s`` /
  ``slowdown_time_s`` are the first of each, at any time,
  ``first_remedy`` the first of either at or after ``T``. ``decision_changes``: the rows where
  the ``decision`` column (the supervisor's last decision in that cycle) changes.
- **accommodation delay**: from ``T`` until every joint's |e| is back inside its tolerance
  and stays there to the end of the run (0 if it never left); None if it is outside at the
  end, or back for less than ``hold_s`` (one work cycle: a periodic excursion may be due).
- **error by phase**: the largest |e| per joint before ``T``, from ``T`` on, and once
  accommodated (from the later of the accommodation and the reconfiguration on).
- **tracking error** e = q_r - q: the true angle where the record has one (simulation),
  else the encoder's, as ``metrics.tracking_error`` (both are folded; which one counts is
  decided at the end, by whether any row had a true angle).

Every figure is a running count, a first or last time, or a running maximum: the state
does not grow with the run (the lists of remedies and decision changes are capped).
"""

from __future__ import annotations

import math

import numpy as np

# The record's ``decision`` codes (rtcore.control.supervisor.Decision; the analysis layer does
# not import the controller, tests/test_run_figures.py holds the two together).
DECISION_NAMES = {0: "none", 1: "trigger", 2: "apply_reconfiguration", 3: "apply_replanning",
                  4: "switch", 5: "accommodated", 6: "failed", 7: "slowdown", 8: "stop"}
REMEDY_BITS = ((1, "reconfiguration"), (2, "replanning"), (4, "slowdown"))   # mode bit -> remedy
MAX_LISTED = 1000       # remedies and decision changes kept (a chattering supervisor is capped)

_EPS_T = 1e-12          # t_s is k * period: "at or after T" with that much slack


def _ints(a: np.ndarray) -> np.ndarray:
    """A column of small integers (masks, mode, seq) as int64, NaN as 0."""
    nan = np.isnan(a)
    if nan.any():
        a = np.where(nan, 0.0, a)
    return a.astype(np.int64)


def _merge_max(old, new):
    """Running per-joint maximum; NaN propagates, as numpy's max over the whole array would."""
    return new if old is None else np.maximum(old, new)


class _ErrorTrack:
    """The error-dependent figures of one error source (true or encoder angle)."""

    __slots__ = ("any_outside", "fault_s", "last_outside_t", "post", "pre", "since_back",
                 "since_reconf", "tol")

    def __init__(self, fault_s: float, tolerance_rad):
        self.fault_s = fault_s
        self.tol = np.asarray(tolerance_rad, float)
        self.pre = self.post = None           # max |e| before T, from T on
        self.any_outside = False
        self.last_outside_t = None            # t_s of the last cycle outside the tolerance, from T on
        self.since_back = None                # max |e| since T and after the last cycle outside
        self.since_reconf = None              # max |e| from the reconfiguration on

    def add(self, t: np.ndarray, abs_e: np.ndarray, reconf_from: int | None) -> None:
        post = t >= self.fault_s - _EPS_T
        if not post.all():
            pre = ~post
            self.pre = _merge_max(self.pre, abs_e[pre].max(axis=0))
        if post.any():
            self.post = _merge_max(self.post, abs_e[post].max(axis=0))
            outside = np.flatnonzero((abs_e > self.tol).any(axis=1) & post)
            if outside.size:
                last = int(outside[-1])
                self.any_outside = True
                self.last_outside_t = float(t[last])
                tail = abs_e[last + 1:]
                self.since_back = tail.max(axis=0) if len(tail) else None
            else:
                self.since_back = _merge_max(self.since_back, abs_e[post].max(axis=0))
        if reconf_from is not None and reconf_from < len(t):
            self.since_reconf = _merge_max(self.since_reconf, abs_e[reconf_from:].max(axis=0))

    def delay(self, last_t: float | None, period_s: float, hold_s: float) -> float | None:
        if last_t is None:
            return None
        end = last_t + period_s
        if not self.any_outside:
            return 0.0 if end - self.fault_s >= hold_s else None
        back_s = self.last_outside_t + period_s
        if end - back_s < max(hold_s, period_s):
            return None
        return float(back_s - self.fault_s)

    def phases(self, delay, reconf_t, period_s) -> dict:
        acc = None
        if delay is not None:
            back_s = self.last_outside_t + period_s if self.any_outside else self.fault_s
            acc = self.since_reconf if reconf_t is not None and reconf_t > back_s else self.since_back
        return {name: (v.tolist() if v is not None else None)
                for name, v in (("pre_fault", self.pre), ("post_fault_peak", self.post),
                                ("post_accommodation", acc))}


class FaultFigures:
    """Detection, remedies and accommodation against a fault at ``fault_time_s`` (None: a
    healthy run), folded from record rows (``columns``: the record's column names)."""

    def __init__(self, columns, fault_time_s: float | None, tolerance_rad=None, period_s: float = 1e-3):
        ix = {c: i for i, c in enumerate(columns)}
        self.fault_s = None if fault_time_s is None else float(fault_time_s)
        self.period_s = float(period_s)
        self._i = {name: ix.get(name) for name in ("seq", "t_s", "alarm_mask", "mode", "decision")}
        # alarm_mask, mode, decision: a batch where none changes needs no transition search.
        self._state_cols = [self._i[c] for c in ("alarm_mask", "mode", "decision")]
        self._state_cols_ok = None not in self._state_cols
        pairs = {src: (ix.get(f"q2_{src}"), ix.get(f"q3_{src}")) for src in ("ref_rad", "true_rad", "meas_rad")}
        self._ref = pairs["ref_rad"] if None not in pairs["ref_rad"] else None
        self._src = {s: pairs[f"{s}_rad"] for s in ("true", "meas") if None not in pairs[f"{s}_rad"]}
        track = self.fault_s is not None and tolerance_rad is not None and self._ref is not None
        self._tracks = {s: _ErrorTrack(self.fault_s, tolerance_rad) for s in self._src} if track else {}
        self._true_seen = False
        self.records = 0
        self.first_t = self.last_t = None
        self._prev_alarm = False
        self._prev_mode = 0
        self._prev_decision = 0
        self.alarm_onsets = 0
        self.alarm_time_s = None            # the first alarm onset, at any time
        self.false_alarms = 0
        self.detection_time_s = None
        self.over_threshold_cycles = 0
        self.over_threshold_cycles_pre_fault = 0
        self.reconfiguration_time_s = None
        self.replanning_time_s = None
        self.slowdown_time_s = None
        self.remedies: list[dict] = []
        self.first_remedy = None
        self.decision_changes: list[dict] = []

    def _col(self, rows, name, default=0.0) -> np.ndarray:
        i = self._i[name]
        return rows[:, i] if i is not None else np.full(len(rows), default)

    def add_rows(self, rows: np.ndarray) -> FaultFigures:
        n = len(rows)
        if n == 0:
            return self
        t = self._col(rows, "t_s", math.nan)
        if self.first_t is None:
            self.first_t = float(t[0])
        self.last_t = float(t[-1])
        self.records += n
        fault = self.fault_s
        before = t < fault - _EPS_T if fault is not None else np.ones(n, bool)
        if self._state_cols_ok:
            st = rows[:, self._state_cols]
            if (st == (float(self._prev_alarm) * 4.0, float(self._prev_mode), float(self._prev_decision))).all():
                # Nothing changes in this batch (the alarm bit as before and no over-threshold
                # bit, the same mode and decision): only the error figures move.
                self._add_error(rows, t, 0 if self.reconfiguration_time_s is not None else None)
                return self
        self._add_transitions(rows, t, before)
        return self

    def _add_transitions(self, rows, t, before) -> None:
        fault = self.fault_s
        seq = _ints(self._col(rows, "seq", -1.0))
        mask = _ints(self._col(rows, "alarm_mask"))
        alarm = (mask & 4) != 0
        onset = alarm & ~np.concatenate(([self._prev_alarm], alarm[:-1]))
        self._prev_alarm = bool(alarm[-1])
        on = np.flatnonzero(onset)
        if on.size:
            self.alarm_onsets += int(on.size)
            if self.alarm_time_s is None:
                self.alarm_time_s = float(t[on[0]])
            false = before[on]
            self.false_alarms += int(np.count_nonzero(false))
            if self.detection_time_s is None and not false.all():
                self.detection_time_s = float(t[on[np.argmin(false)]])
        over = (mask & 3) != 0
        self.over_threshold_cycles += int(np.count_nonzero(over))
        if fault is not None:
            self.over_threshold_cycles_pre_fault += int(np.count_nonzero(over & before))

        mode = _ints(self._col(rows, "mode"))
        prev_mode = np.concatenate(([self._prev_mode], mode[:-1]))
        self._prev_mode = int(mode[-1])
        rises = []
        for bit, name in REMEDY_BITS:
            for i in np.flatnonzero((mode & bit) & ~(prev_mode & bit)).tolist():
                rises.append((i, bit, name))
        for i, bit, name in sorted(rises):
            tr = {"t_s": float(t[i]), "cycle": int(seq[i]), "remedy": name, "mode": int(mode[i])}
            if bit == 1 and self.reconfiguration_time_s is None:
                self.reconfiguration_time_s = tr["t_s"]
            if bit == 2 and self.replanning_time_s is None:
                self.replanning_time_s = tr["t_s"]
            if bit == 4 and self.slowdown_time_s is None:
                self.slowdown_time_s = tr["t_s"]
            if self.first_remedy is None and (fault is None or not before[i]):
                self.first_remedy = tr
            if len(self.remedies) < MAX_LISTED:
                self.remedies.append(tr)

        dec = _ints(self._col(rows, "decision"))
        changed = np.flatnonzero(dec != np.concatenate(([self._prev_decision], dec[:-1])))
        self._prev_decision = int(dec[-1])
        for i in changed[: max(0, MAX_LISTED - len(self.decision_changes))].tolist():
            d = int(dec[i])
            self.decision_changes.append({"t_s": float(t[i]), "cycle": int(seq[i]), "decision": d,
                                          "name": DECISION_NAMES.get(d, str(d))})

        # The first row of this batch from which Eq. 27 is in force (0: before the batch).
        reconf_from = None
        if self.reconfiguration_time_s is not None:
            bit0 = np.flatnonzero(mode & 1)
            reconf_from = 0 if self.reconfiguration_time_s < t[0] else (int(bit0[0]) if bit0.size else None)
        self._add_error(rows, t, reconf_from)

    def _add_error(self, rows, t, reconf_from) -> None:
        if not self._tracks:
            return
        ref = rows[:, list(self._ref)]
        for src, cols in self._src.items():
            if src == "meas" and self._true_seen:
                continue        # the true angle counts from now on: the encoder's is not needed
            q = rows[:, list(cols)]
            if src == "true" and not self._true_seen and not np.isnan(q).all():
                self._true_seen = True
            self._tracks[src].add(t, np.abs(ref - q), reconf_from)

    @property
    def error_source(self) -> str | None:
        """Which angle the tracking error is taken from: ``true`` where any row had one."""
        if "true" in self._tracks and (self._true_seen or "meas" not in self._tracks):
            return "true"
        return "meas" if "meas" in self._tracks else None

    def accommodation_delay_s(self, hold_s: float = 0.0) -> float | None:
        src = self.error_source
        return self._tracks[src].delay(self.last_t, self.period_s, hold_s) if src else None

    def result(self, hold_s: float = 0.0) -> dict:
        """The figures under ``rtcore sim --json``'s names; ``hold_s``: how long the error must
        have stayed inside before the run ends for the accommodation to count."""
        out = {}
        fault = self.fault_s
        if fault is not None:
            det = self.detection_time_s
            src = self.error_source
            delay = self.accommodation_delay_s(hold_s)
            empty = {"pre_fault": None, "post_fault_peak": None, "post_accommodation": None}
            out.update({
                "fault_time_s": fault,
                "fault_in_run": self.last_t is not None and fault <= self.last_t + _EPS_T,
                "detected": det is not None,
                "detection_time_s": det,
                "detection_delay_s": det - fault if det is not None else None,
                "false_alarms": self.false_alarms,
                "over_threshold_cycles_pre_fault": self.over_threshold_cycles_pre_fault,
                "accommodation_delay_s": delay,
                "error_by_phase_rad": (self._tracks[src].phases(delay, self.reconfiguration_time_s, self.period_s)
                                       if src else empty),
            })
        else:
            out["false_alarms"] = self.false_alarms
        fr = self.first_remedy
        out.update({
            "alarm_time_s": self.alarm_time_s,
            "alarm_onsets": self.alarm_onsets,
            "over_threshold_cycles": self.over_threshold_cycles,
            "reconfiguration_time_s": self.reconfiguration_time_s,
            "replanning_time_s": self.replanning_time_s,
            "slowdown_time_s": self.slowdown_time_s,
            "first_remedy": fr,
            "remedy_delay_s": fr["t_s"] - fault if fr is not None and fault is not None else None,
            "remedies": list(self.remedies),
            "decision_changes": list(self.decision_changes),
        })
        return out
