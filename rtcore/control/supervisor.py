"""Fuzzy supervisor: which accommodation to try first, and whether it worked (Sec. V, VI).

Every cycle the loop hands the supervisor the evidence a real controller has:

    tracking   max_j |q_r,j - q_j| / e_j                 (X1: path-tracking error)
    saturation the drives did not deliver the torque sent (or the clamp engaged)  (X2)
    residual   max_j |E_j| / delta_j, and the estimator's alarm                   (X3)

At its own rate (an optional executive task) it evaluates the fault tree's top event
crisply on that evidence: A = X3 | (X1 & X2) in the paper's tree is literally the
accommodation signal. When A fires, each event's prior fuzzy probability (from the
config; the paper's "statistical and probabilistic information about real equipment")
is updated by the evidence of the last ``evidence_window_s`` (``evidence_update``):

    ratio >= 1 (seen):     P' = P + s (1 - P) on every corner,  s = min((ratio - 1) / (full_at - 1), 1)
    ratio <  1 (not seen): P' = ratio * P on every corner        (no evidence at all: 0)

and the importance V(P_Ai, P_A) of Eqs. 37-39 ranks the events: the hypothesis whose
events rank first is tried first (``priority: auto``), unless the operator forces an
order. A remedy is judged from when it took effect: sooner when the evidence is clear
(inside the tolerance for ``early_settle_s`` and not rising: worked; outside for
``early_fail_s`` and not falling: failed), else ``window_s`` after, when it worked if the
tracking error has been inside for the last ``settle_s``. A failed remedy is followed by the
other (the first is kept: a slower trajectory is always valid, and eta is ~0 when the
dynamics did not change). An accommodated robot that leaves the tolerance for
``relapse_s`` tries the untried hypothesis, else falls back.

Remedies: DYNAMICS -> reconfiguration, Eq. 27 (the loop applies eta); SATURATION ->
replanning with the torque really available (the loop asks its replanner, which plans
off the control thread, and swaps the trajectory in between cycles). The fallback, once
both have failed (``supervisor.fallback``): the work cycle slowed factor by factor (time
scaling, through the replanner), then a controlled stop with the reason
(docs/supervisor.md).

Pure logic: no IO, no threads; decisions come back as ``SupervisorEvent`` records.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any

from rtcore.config import Hypothesis, Priority, Signal, SupervisorConfig
from rtcore.fuzzy.numbers import FuzzyProbability
from rtcore.fuzzy.tree import EventRef, FaultTree, GateKind, Not, rank
from rtcore.schema import ConfigError


class Phase(enum.Enum):
    MONITORING = "monitoring"
    TRYING_FIRST = "trying_first"
    TRYING_SECOND = "trying_second"
    ACCOMMODATED = "accommodated"
    SLOWING = "slowing"              # both remedies failed: the work cycle is slowed (fallback)
    DEGRADED = "degraded"            # inside the tolerance on a slowed work cycle
    STOPPED = "stopped"              # nothing held: a controlled stop was asked for
    FAILED = "failed"                # both remedies failed and no fallback is configured


# Read at the supervisor's rate: a member as a module constant (why: rtcore.control.estimator's LEARNING).
_MONITORING = Phase.MONITORING
_DYNAMICS, _SATURATION = Hypothesis.DYNAMICS, Hypothesis.SATURATION


class Decision(enum.IntEnum):
    """Codes of the record's ``decision`` column."""

    NONE = 0
    TRIGGER = 1
    APPLY_RECONFIGURATION = 2
    APPLY_REPLANNING = 3
    SWITCH = 4
    ACCOMMODATED = 5
    FAILED = 6
    SLOWDOWN = 7          # the work cycle slowed by a factor (fallback)
    STOP = 8              # a controlled stop (last resort)


_SIGNAL_INDEX = {Signal.TRACKING_ERROR: 0, Signal.SATURATION: 1, Signal.RESIDUAL: 2, Signal.MOMENTUM_RESIDUAL: 3}
_JUDGED = (Phase.TRYING_FIRST, Phase.TRYING_SECOND, Phase.SLOWING)
_HOLDING = (Phase.ACCOMMODATED, Phase.DEGRADED)


class RemedyKind(enum.Enum):
    RECONFIGURE = "reconfiguration"      # DYNAMICS: Eq. 27
    REPLAN = "replanning"                # SATURATION: Cahill's planning steps again
    SLOWDOWN = "slowdown"                # fallback: the work cycle slowed (time scaling)
    STOP = "stop"                        # last resort: a controlled stop


@dataclass(frozen=True, slots=True)
class SupervisorEvent:
    t_s: float
    decision: Decision
    hypothesis: Hypothesis | None
    reason: str
    importance: dict | None = None
    ranking: list | None = None


@dataclass(frozen=True, slots=True)
class Remedy:
    """What the loop must do now."""

    kind: RemedyKind
    hypothesis: Hypothesis | None = None
    available_torque_nm: tuple[float, float] | None = None   # REPLAN: plan within this
    slowdown: float | None = None          # SLOWDOWN: speed relative to the plan in force before the fallback
    reason: str = ""                       # STOP: why


class Supervisor:
    """See the module docstring. ``observe`` every cycle, ``decide`` at the supervisor's rate."""

    def __init__(self, cfg: SupervisorConfig, tree: FaultTree, period_s: float, torque_limit_nm,
                 priority: Priority | None = None):
        self.cfg = cfg
        self.tree = tree
        self.period_s = period_s
        self.torque_limit_nm = tuple(float(x) for x in torque_limit_nm)
        self.priority = priority or cfg.priority
        names = set(tree.names)
        for section in ("hypotheses", "evidence"):
            for ev in getattr(cfg, section):
                if ev not in names:
                    raise ConfigError(None, f"supervisor.{section}.{ev}", f"no event {ev!r} in the fault tree")
        self._top = crisp_predicate(tree.expr)
        # The trigger's ranking, prepared here, before the drives are enabled: the tree compiled
        # for importance (rtcore.fuzzy.compiled.ImportanceKernel: exact, on Python floats), each
        # event's prior corners, and which of them the evidence moves. The cycle of the alarm
        # then only moves those corners and runs the compiled code (docs/supervisor.md).
        self._kernel = tree.kernel                     # over the events in declaration order
        self._names = self._kernel.names
        priors = tree.probabilities
        self._prior_corners = tuple(priors[n].corners for n in self._names)
        position = {n: i for i, n in enumerate(self._names)}
        self._evidence_plan = tuple((position[ev], priors[ev].corners, _SIGNAL_INDEX[es.signal], es.full_at)
                                    for ev, es in cfg.evidence.items())
        self._hypothesis_of = dict(cfg.hypotheses)
        # The trigger's reason names the signals the evidence uses (the momentum observer's only
        # when an event takes it).
        used = {es.signal for es in cfg.evidence.values()}
        self._reason_text = (tuple(s.value for s in _SIGNAL_INDEX
                                   if s is not Signal.MOMENTUM_RESIDUAL or s in used), self.priority.value)
        # What the priors alone say (every signal just at its trigger, ratio 1, leaves the
        # corners as they are); computing it here also runs the trigger's code once, at start-up.
        self.prior_order, self.prior_importance, self.prior_ranking = self._rank((1.0, 1.0, 1.0, 1.0))
        # decide() runs at the supervisor's rate on every cycle's evidence: the event -> signal
        # mapping resolved once (an enum-keyed dict costs a Python-level __hash__ per lookup).
        self._no_evidence = dict.fromkeys(tree.names, False)   # an event with no evidence is not observed
        self._event_signal = tuple((ev, _SIGNAL_INDEX[es.signal]) for ev, es in cfg.evidence.items())
        self._n_window = max(1, round(cfg.evidence_window_s / period_s))
        # Constant-memory evidence: ring buffers over the evidence window.
        n = self._n_window
        self._track = [0.0] * n
        self._resid = [0.0] * n
        self._momentum = [0.0] * n
        self._sat = [0] * n
        self._delivered = [[0.0, 0.0] for _ in range(n)]
        self._i = 0
        self._alarm = False
        self._momentum_alarm = False
        self._inside_since: float | None = 0.0
        self._outside_since: float | None = None
        # The error's trend (rising, falling) in constant memory: its peak over the bucket of
        # trend_s being filled, over the last whole one, and over the whole ones before it
        # since the remedy took effect.
        self._bucket_peak = 0.0
        self._bucket_t0 = 0.0
        self._last_peak: float | None = None
        self._before_peak: float | None = None
        self.phase = Phase.MONITORING
        self.order: tuple[Hypothesis, Hypothesis] | None = None
        self.applied: list[tuple[float, Hypothesis]] = []
        self.events: list[SupervisorEvent] = []
        self._applied_at = 0.0
        self._fallback = cfg.fallback
        self._slowdown_step = 0               # factors of the fallback tried so far
        self.slowdown = 1.0                   # the work cycle's speed relative to the plan before the fallback
        self._failed_at: float | None = None  # when the second remedy failed
        self.stop_reason: str | None = None
        self._verdict_text = ""
        self._no_speed_fits = ""          # the planner's reason, once it found no speed fits
        self._limit_seen: list[float | None] = [None, None]   # per joint, at its last saturation

    # -- every cycle ---------------------------------------------------------------------
    def observe(self, t_s: float, tracking_ratio: float, saturated_mask: int, residual_ratio: float,
                alarm: bool, tau_actual_nm, momentum_ratio: float = 0.0, momentum_alarm: bool = False) -> None:
        """One cycle's evidence; ``saturated_mask`` bit j: joint j's drive did not deliver;
        ``momentum_ratio``, ``momentum_alarm``: the momentum observer's (max_j excess_j / delta_j,
        its latched crossing), for an event whose evidence is ``momentum_residual``."""
        i = self._i
        self._track[i] = tracking_ratio
        self._resid[i] = residual_ratio
        self._momentum[i] = momentum_ratio
        self._sat[i] = saturated_mask
        d = self._delivered[i]
        d[0], d[1] = abs(tau_actual_nm[0]), abs(tau_actual_nm[1])
        self._i = (i + 1) % self._n_window
        self._alarm = self._alarm or alarm
        self._momentum_alarm = self._momentum_alarm or momentum_alarm
        if tracking_ratio < 1.0:
            if self._inside_since is None:
                self._inside_since = t_s
                self._outside_since = None
        elif self._outside_since is None:
            self._outside_since = t_s
            self._inside_since = None
        self._bucket_peak = max(self._bucket_peak, tracking_ratio)
        if t_s - self._bucket_t0 >= self.cfg.trend_s:
            last = self._last_peak
            if last is not None:
                self._before_peak = last if self._before_peak is None else max(self._before_peak, last)
            self._last_peak = self._bucket_peak
            self._bucket_peak = 0.0
            self._bucket_t0 = t_s

    # -- at the supervisor's rate ------------------------------------------------------------
    def _flags(self) -> dict[str, bool]:
        """Crisp truth of each event on the recent evidence (signals in ``_SIGNAL_INDEX`` order)."""
        truth = (max(self._track) >= self.cfg.tracking_trigger,
                 self._saturation_ratio() >= 1.0,
                 self._alarm, self._momentum_alarm)
        flags = self._no_evidence.copy()
        for ev, i in self._event_signal:
            flags[ev] = truth[i]
        return flags

    def _saturation_ratio(self) -> float:
        """The fraction of the window's cycles with a saturated drive, over its trigger."""
        n = self._n_window
        return (n - self._sat.count(0)) / n / self.cfg.saturation_trigger

    def _ratios(self) -> tuple[float, float, float, float]:
        """The window's evidence ratio of each signal, in ``_SIGNAL_INDEX`` order."""
        return max(self._track), self._saturation_ratio(), max(self._resid), max(self._momentum)

    def _importance_ranking(self, corners) -> tuple[dict, list]:
        """Importance (Eqs. 37-38) and its ranking (Eq. 39) from every event's corners, both
        in the tree's declaration order."""
        importance = dict(zip(self._names, self._kernel.importance(corners)))
        return importance, rank(importance)

    def _rank(self, ratios: tuple[float, float, float, float]) -> tuple[tuple[Hypothesis, Hypothesis], dict, list]:
        """The hypotheses' order on the evidence ``ratios`` (``_ratios``), with the importance
        values and the ranking it follows from."""
        corners = list(self._prior_corners)
        for i, prior, signal, full_at in self._evidence_plan:
            corners[i] = evidence_corners(prior, ratios[signal], full_at)
        importance, ranking = self._importance_ranking(corners)
        hypothesis = self._hypothesis_of
        order: list[Hypothesis] = []
        for group in ranking:
            for ev in group:
                h = hypothesis.get(ev)
                if h is not None and h not in order:
                    order.append(h)
        # A tie between the two hypotheses' events keeps the paper's default: dynamics first.
        for group in ranking:
            hs = [hypothesis[ev] for ev in group if ev in hypothesis]
            if hs:
                if order[0] is _SATURATION and _DYNAMICS in hs and _SATURATION in hs:
                    order = [_DYNAMICS, _SATURATION]
                break
        return (order[0], order[1]), importance, ranking

    def _available_torque(self) -> tuple[float, float]:
        """Per joint: the limit, or for a joint seen saturated the torque it did deliver then:
        in the evidence window, else the last time it was seen saturated (a remedy tried
        first may have kept the drive off its limit since)."""
        out = []
        for j in range(2):
            lim = self.torque_limit_nm[j]
            seen = [d[j] for d, m in zip(self._delivered, self._sat) if m >> j & 1]
            if seen:
                self._limit_seen[j] = max(seen)
            got = self._limit_seen[j]
            out.append(min(lim, self.cfg.available_torque_margin * got) if got is not None else lim)
        return out[0], out[1]

    def _emit(self, t, decision, hypothesis, reason, **kw) -> SupervisorEvent:
        ev = SupervisorEvent(t, decision, hypothesis, reason, **kw)
        self.events.append(ev)
        return ev

    def decide(self, t_s: float) -> tuple[list[SupervisorEvent], Remedy | None]:
        """Advance the decision logic; returns the new events and the remedy to apply now."""
        new: list[SupervisorEvent] = []
        remedy = None
        phase = self.phase
        if phase is _MONITORING:
            flags = self._flags()
            if self._top(flags):
                ratios = self._ratios()
                order, importance, ranking = self._rank(ratios)
                if self.priority is Priority.DYNAMICS:
                    order = (Hypothesis.DYNAMICS, Hypothesis.SATURATION)
                elif self.priority is Priority.SATURATION:
                    order = (Hypothesis.SATURATION, Hypothesis.DYNAMICS)
                self.order = order
                self._available_torque()       # what saturated drives deliver now, for a later replan
                true_events = [e for e, v in flags.items() if v]
                signals, priority = self._reason_text
                ratio_txt = ", ".join(f"{s} {r:.2f}" for s, r in zip(signals, ratios))
                new.append(self._emit(
                    t_s, Decision.TRIGGER, order[0],
                    f"top event true on {', '.join(true_events)} ({ratio_txt}); "
                    f"priority {priority}: {order[0].value} first",
                    importance=importance, ranking=ranking))
                remedy = self._apply(t_s, order[0], new, first=True)
        elif phase in _JUDGED:
            verdict = self._judge(t_s)
            if verdict is True:
                if phase is Phase.SLOWING:
                    self.phase = Phase.DEGRADED
                    new.append(self._emit(t_s, Decision.ACCOMMODATED, None,
                                          f"error inside the tolerance at {self.slowdown:.3g} of the planned speed"))
                else:
                    self.phase = Phase.ACCOMMODATED
                    h = self.applied[-1][1]
                    new.append(self._emit(t_s, Decision.ACCOMMODATED, h,
                                          f"error inside the tolerance {self._verdict_text} after {h.value}"))
            elif verdict is False:
                if phase is Phase.TRYING_FIRST:
                    h = self.order[1]
                    new.append(self._emit(t_s, Decision.SWITCH, h,
                                          f"{self.order[0].value} did not bring the error inside the tolerance "
                                          f"({self._verdict_text}): trying {h.value}"))
                    remedy = self._apply(t_s, h, new, first=False)
                else:
                    what = ("neither remedy brought" if phase is Phase.TRYING_SECOND
                            else f"slowing to {self.slowdown:.3g} of the planned speed did not bring")
                    remedy = self._fall_back(t_s, f"{what} the error inside the tolerance "
                                                  f"({self._verdict_text})", new)
            elif phase is Phase.SLOWING:
                remedy = self._stop_if_late(t_s, new)
        elif phase in _HOLDING and self._outside_since is not None \
                and t_s - self._outside_since >= self.cfg.relapse_s:
            # Accommodated, then out again: a remedy judged early that does not hold over the
            # whole work cycle, or another fault. The other hypothesis first, if it is untried.
            why = f"the error left the tolerance again for {t_s - self._outside_since:.3f} s"
            tried = {h for _, h in self.applied}
            if phase is Phase.ACCOMMODATED and len(tried) < 2:
                h = self.order[1] if self.order[0] in tried else self.order[0]
                new.append(self._emit(t_s, Decision.SWITCH, h, f"{why}: trying {h.value}"))
                remedy = self._apply(t_s, h, new, first=False)
            else:
                remedy = self._fall_back(t_s, why, new)
        return new, remedy

    # -- judging a remedy -------------------------------------------------------------------
    def _trend(self) -> tuple[bool, bool]:
        """(rising, falling): the error's peak over the last trend_s against its peak over the
        trend windows before it since the remedy took effect; neither until there are both."""
        last, before = self._last_peak, self._before_peak
        if last is None or before is None:
            return False, False
        return last > before, last < before

    def _evidently_failing(self, t_s: float) -> bool:
        """Outside for ``early_fail_s`` and, on a trend measured since the remedy took effect,
        not falling."""
        out = self._outside_since
        if out is None or t_s - out < self.cfg.early_fail_s or self._before_peak is None:
            return False
        return not self._trend()[1]

    def _judge(self, t_s: float) -> bool | None:
        """Whether the remedy in force worked (True), failed (False) or is still being judged
        (None). It is judged ``window_s`` after it took effect (worked: the error inside the
        tolerance for the last ``settle_s``), or sooner when the evidence is clear: inside for
        ``early_settle_s`` and not rising (worked), outside for ``early_fail_s`` and not falling
        (failed)."""
        cfg = self.cfg
        inside = self._inside_since
        rising, _ = self._trend()
        if inside is not None and t_s - inside >= cfg.early_settle_s and not rising \
                and t_s - self._applied_at >= cfg.early_settle_s:
            self._verdict_text = f"for {min(t_s - inside, t_s - self._applied_at):.2f} s since it took effect, not rising"
            return True
        if self._evidently_failing(t_s) and t_s - self._applied_at >= cfg.early_fail_s:
            self._verdict_text = f"outside for {t_s - self._outside_since:.2f} s and not falling"
            return False
        if t_s - self._applied_at >= cfg.window_s:
            if inside is not None and t_s - inside >= cfg.settle_s:
                self._verdict_text = f"for {cfg.settle_s:g} s"
                return True
            self._verdict_text = f"within {cfg.window_s:g} s"
            return False
        return None

    def remedy_in_force(self, t_s: float) -> None:
        """The loop put the remedy asked for into force now (a trajectory swapped in): it is
        judged from here (a slowdown from the end of its ramp), on the error's trend from here."""
        self._applied_at = t_s + (self._fallback.ramp_s if self.phase is Phase.SLOWING else 0.0)
        self._restart_trend(t_s)

    def _restart_trend(self, t_s: float) -> None:
        self._bucket_peak = 0.0
        self._bucket_t0 = t_s
        self._last_peak = self._before_peak = None

    # -- the fallback: time scaling, then a controlled stop ---------------------------------
    def _fall_back(self, t_s: float, reason: str, new: list) -> Remedy | None:
        """The remedies in force did not hold: the next slowdown factor, or the controlled stop
        once the factors are used up or ``stop_within_s`` has passed; ``FAILED`` without a
        fallback."""
        fb = self._fallback
        if self._failed_at is None:
            self._failed_at = t_s
        if not fb.slowdown_factors and fb.stop_within_s is None:
            self.phase = Phase.FAILED
            new.append(self._emit(t_s, Decision.FAILED, None, reason))
            return None
        if self._no_speed_fits:
            return self._stop(t_s, f"{reason}; no speed fits the torque left ({self._no_speed_fits})", new)
        if self._slowdown_step < len(fb.slowdown_factors) and not self._stop_due(t_s):
            factor = fb.slowdown_factors[self._slowdown_step]
            self._slowdown_step += 1
            relative = factor / self.slowdown
            self.slowdown = factor
            self.phase = Phase.SLOWING
            self._applied_at = t_s
            self._restart_trend(t_s)
            new.append(self._emit(t_s, Decision.SLOWDOWN, None,
                                  f"{reason}: slowing the work cycle to {factor:.3g} of the planned speed"))
            return Remedy(RemedyKind.SLOWDOWN, slowdown=relative)
        if fb.stop_within_s is None:
            self.phase = Phase.FAILED
            new.append(self._emit(t_s, Decision.FAILED, None, f"{reason}; no slower speed to try"))
            return None
        return self._stop(t_s, reason, new)

    def _stop_due(self, t_s: float) -> bool:
        """``stop_within_s`` has passed since the second remedy failed."""
        within = self._fallback.stop_within_s
        return within is not None and self._failed_at is not None and t_s - self._failed_at >= within

    def _stop_if_late(self, t_s: float, new: list) -> Remedy | None:
        if self._stop_due(t_s) and self._inside_since is None:
            return self._stop(t_s, f"the error is still outside the tolerance {self._fallback.stop_within_s:g} s "
                                   f"after the second remedy failed", new)
        return None

    def _stop(self, t_s: float, reason: str, new: list) -> Remedy:
        self.phase = Phase.STOPPED
        self.stop_reason = reason
        new.append(self._emit(t_s, Decision.STOP, None, f"{reason}: controlled stop"))
        return Remedy(RemedyKind.STOP, reason=reason)

    def remedy_failed(self, t_s: float, reason: str, no_speed_fits: bool = False) -> Remedy | None:
        """The remedy in force could not be carried out (no trajectory within the limits):
        switch to the other one now, or fall back if it was the second. ``no_speed_fits``: the
        planner found that the torque left cannot hold the arm on the path even at rest, so
        no slowdown can help: the fallback goes straight to the controlled stop."""
        new: list[SupervisorEvent] = []
        if no_speed_fits:
            self._no_speed_fits = reason
        if self.phase is Phase.TRYING_FIRST:
            h = self.order[1]
            new.append(self._emit(t_s, Decision.SWITCH, h, f"{reason}: trying {h.value}"))
            return self._apply(t_s, h, new, first=False)
        if self.phase in (Phase.TRYING_SECOND, Phase.SLOWING):
            return self._fall_back(t_s, reason, new)
        return None

    def _apply(self, t_s, h: Hypothesis, new: list, first: bool) -> Remedy:
        self.phase = Phase.TRYING_FIRST if first else Phase.TRYING_SECOND
        self._applied_at = t_s
        self._restart_trend(t_s)
        self.applied.append((t_s, h))
        if h is Hypothesis.DYNAMICS:
            new.append(self._emit(t_s, Decision.APPLY_RECONFIGURATION, h, "control law reconfigured (Eq. 27)"))
            return Remedy(RemedyKind.RECONFIGURE, h)
        r = Remedy(RemedyKind.REPLAN, h, self._available_torque())
        lim = ", ".join(f"{x:.1f}" for x in r.available_torque_nm)
        new.append(self._emit(t_s, Decision.APPLY_REPLANNING, h,
                              f"replanning within the torque delivered: ({lim}) N m"))
        return r


def crisp_predicate(expr):
    """The fault tree's top expression as a function of a mapping event -> bool (the
    accommodation signal evaluated on crisp evidence; compiled once, cheap per call)."""
    if isinstance(expr, EventRef):
        name = expr.name
        return lambda v: v[name]
    if isinstance(expr, Not):
        inner = crisp_predicate(expr.operand)
        return lambda v: not inner(v)
    parts = tuple(crisp_predicate(e) for e in expr.operands)
    # Loops, not all()/any() over a generator: no generator object per gate and call.
    if expr.kind is GateKind.AND:
        def all_of(v):
            for p in parts:
                if not p(v):
                    return False
            return True
        return all_of

    def any_of(v):
        for p in parts:
            if p(v):
                return True
        return False
    return any_of


def evidence_update(prior: FuzzyProbability, ratio: float, full_at: float) -> FuzzyProbability:
    """An event's fuzzy probability given its evidence ratio (1 = at its trigger level).

    Evidence above the trigger raises every corner towards 1 (certain at ``full_at``);
    evidence below it scales the corners down towards 0, so an event that is plainly not
    happening cannot outrank one that is on the strength of its prior alone. Monotone in
    ``ratio`` and keeps the corners ordered in [0, 1]."""
    return FuzzyProbability(*evidence_corners(prior.corners, ratio, full_at))


def evidence_corners(corners, ratio: float, full_at: float) -> tuple[float, float, float, float]:
    """``evidence_update`` on bare corners (qL, pL, pR, qR): the same arithmetic, without
    building a FuzzyProbability unless the result is not one (which then raises as it would)."""
    qL, pL, pR, qR = corners
    if ratio >= 1.0:
        s = min((ratio - 1.0) / (full_at - 1.0), 1.0)
        out = (qL + s * (1.0 - qL), pL + s * (1.0 - pL), pR + s * (1.0 - pR), qR + s * (1.0 - qR))
    else:
        r = max(ratio, 0.0)
        out = (r * qL, r * pL, r * pR, r * qR)
    if not 0.0 <= out[0] <= out[1] <= out[2] <= out[3] <= 1.0:     # NaN included
        return FuzzyProbability(*out).corners    # raises ValueError naming the corner
    return out


def build_tree(data: Any, file=None) -> FaultTree:
    """The controller config's ``fault_tree`` section as a FaultTree (errors name the key)."""
    return FaultTree.from_mapping(data, file=file, key="fault_tree")

