"""The fuzzy supervisor's decisions on scripted evidence (deterministic, no plant)."""

import pytest

from rtcore.config import (
    EvidenceSpec,
    FallbackConfig,
    Hypothesis,
    Priority,
    Signal,
    SupervisorConfig,
)
from rtcore.control.supervisor import (
    Decision,
    Phase,
    RemedyKind,
    Supervisor,
    build_tree,
    evidence_update,
)
from rtcore.fuzzy.numbers import FuzzyProbability
from rtcore.fuzzy.tree import FaultTree

DT = 1e-3
PAPER_TREE = {
    "top": "X3 | (X1 & X2)",
    "events": {"X1": {"probability": [0.15, 0.20, 0.25, 0.30]},
               "X2": {"probability": [0.05, 0.06, 0.07, 0.10]},
               "X3": {"probability": [0.012, 0.014, 0.016, 0.018]}},
}


def _sup(tree=PAPER_TREE, **kw):
    cfg = SupervisorConfig(**kw)
    return Supervisor(cfg, build_tree(tree), DT, (90.0, 90.0))


def _feed(sup, n, *, track, sat=0, resid=0.0, alarm=False, tau=(40.0, 5.0), t0=0.0, every=10):
    out = []
    for k in range(n):
        t = t0 + k * DT
        sup.observe(t, track, sat, resid, alarm, tau)
        if k % every == 0:
            out.append(sup.decide(t))
    return out


def _events(out):
    return [e for evs, _ in out for e in evs]


def test_dynamics_evidence_tries_reconfiguration_first():
    sup = _sup()
    out = _feed(sup, 100, track=0.5, resid=2.5, alarm=True)
    ev = _events(out)
    assert [e.decision for e in ev[:2]] == [Decision.TRIGGER, Decision.APPLY_RECONFIGURATION]
    assert sup.order == (Hypothesis.DYNAMICS, Hypothesis.SATURATION)
    remedies = [r for _, r in out if r is not None]
    assert remedies[0].hypothesis is Hypothesis.DYNAMICS
    # The ranking is the fault tree's own (Eqs. 37-39) on the evidence-updated sets:
    # X3 raised by s = (2.5 - 1) / (3 - 1) = 0.75; X1 scaled by its ratio 0.5; X2 not seen: 0.
    p1 = [0.15, 0.20, 0.25, 0.30]
    p3 = [0.012, 0.014, 0.016, 0.018]
    updated = {"X1": FuzzyProbability(*(0.5 * c for c in p1)), "X2": FuzzyProbability(0, 0, 0, 0),
               "X3": FuzzyProbability(*(c + 0.75 * (1 - c) for c in p3))}
    ref = build_tree(PAPER_TREE).with_events(updated).importance()
    assert ev[0].importance == pytest.approx(ref)
    assert ev[0].ranking[0] == ["X3"]


def test_an_alarm_just_at_the_threshold_still_means_dynamics_when_nothing_saturates():
    # The priors rank X1 = X2 above X3; evidence that there is no saturation must win.
    for resid in (0.8, 1.0, 1.002):
        sup = _sup()
        _feed(sup, 50, track=0.5, resid=resid, alarm=True)
        assert sup.order[0] is Hypothesis.DYNAMICS, resid


def test_evidence_update_is_monotone_and_stays_a_trapezoid():
    prior = FuzzyProbability(0.05, 0.06, 0.07, 0.10)
    last = None
    for ratio in (0.0, 0.3, 0.99, 1.0, 1.5, 2.9, 3.0, 10.0):
        p = evidence_update(prior, ratio, 3.0)
        assert 0.0 <= p.qL <= p.pL <= p.pR <= p.qR <= 1.0
        if last is not None:
            assert all(a <= b for a, b in zip(last.corners, p.corners))
        last = p
    assert evidence_update(prior, 0.0, 3.0).corners == (0.0, 0.0, 0.0, 0.0)
    assert evidence_update(prior, 1.0, 3.0) == prior
    assert evidence_update(prior, 3.0, 3.0).corners == (1.0, 1.0, 1.0, 1.0)


def test_saturation_evidence_tries_replanning_with_the_delivered_torque():
    sup = _sup()
    # Joint 2's drive delivers only 45 N m and the error grows; joint 3 is fine.
    out = _feed(sup, 100, track=1.4, sat=0b01, tau=(45.0, 5.0))
    ev = _events(out)
    assert ev[0].decision is Decision.TRIGGER and ev[1].decision is Decision.APPLY_REPLANNING
    rem = next(r for _, r in out if r is not None)
    assert rem.hypothesis is Hypothesis.SATURATION
    assert rem.available_torque_nm == pytest.approx((0.95 * 45.0, 90.0))


def test_no_trigger_on_tracking_error_alone_or_saturation_alone():
    # A = X3 | (X1 & X2): neither X1 nor X2 alone raises the accommodation signal.
    for kw in (dict(track=1.5), dict(track=0.2, sat=0b11)):
        sup = _sup()
        assert _events(_feed(sup, 200, **kw)) == []
        assert sup.phase is Phase.MONITORING


@pytest.mark.parametrize("forced,first", [(Priority.SATURATION, Hypothesis.SATURATION),
                                          (Priority.DYNAMICS, Hypothesis.DYNAMICS)])
def test_forced_priority_overrides_the_tree(forced, first):
    cfg = SupervisorConfig()
    sup = Supervisor(cfg, build_tree(PAPER_TREE), DT, (90.0, 90.0), priority=forced)
    evidence = dict(track=0.5, resid=2.5, alarm=True) if first is Hypothesis.SATURATION else \
        dict(track=1.4, sat=1)
    _feed(sup, 50, **evidence)
    assert sup.order[0] is first


def test_a_remedy_that_fails_is_followed_by_the_other_then_success():
    sup = _sup(window_s=0.2, settle_s=0.1)
    _feed(sup, 20, track=0.5, resid=2.5, alarm=True)                   # trigger, reconfigure at t=0
    assert sup.phase is Phase.TRYING_FIRST
    out = _feed(sup, 200, track=1.5, resid=2.5, alarm=True, t0=0.02)   # still outside at t = 0.2
    ev = _events(out)
    assert ev[0].decision is Decision.SWITCH and ev[1].decision is Decision.APPLY_REPLANNING
    assert ev[0].t_s == pytest.approx(0.2, abs=0.011)
    assert sup.phase is Phase.TRYING_SECOND
    out = _feed(sup, 300, track=0.3, t0=0.22)                           # inside from t = 0.22
    ev = _events(out)
    assert [e.decision for e in ev] == [Decision.ACCOMMODATED]
    assert ev[0].t_s == pytest.approx(0.42, abs=0.011)                 # judged window_s after the switch
    assert [h for _, h in sup.applied] == [Hypothesis.DYNAMICS, Hypothesis.SATURATION]


def test_both_remedies_failing_is_reported():
    # Without a fallback (tests/test_fallback.py has the slowdown and the stop).
    sup = _sup(window_s=0.1, settle_s=0.05, fallback=FallbackConfig(slowdown_factors=(), stop_within_s=None))
    _feed(sup, 400, track=1.5, resid=2.5, alarm=True)
    assert sup.phase is Phase.FAILED
    assert _events([(sup.events, None)])[-1].decision is Decision.FAILED


def test_another_tree_with_two_dynamics_events():
    tree = {"top": "X3 | X4 | (X1 & X2)",
            "events": {"X1": {"probability": [0.15, 0.2, 0.25, 0.3]},
                       "X2": {"probability": [0.3, 0.35, 0.4, 0.45]},
                       "X3": {"probability": [0.01, 0.02, 0.03, 0.04]},
                       "X4": {"probability": [0.001, 0.002, 0.003, 0.004]}}}
    cfg = dict(hypotheses={"X3": Hypothesis.DYNAMICS, "X4": Hypothesis.DYNAMICS, "X2": Hypothesis.SATURATION},
               evidence={"X1": EvidenceSpec(Signal.TRACKING_ERROR, 2.0),
                         "X2": EvidenceSpec(Signal.SATURATION, 3.0),
                         "X4": EvidenceSpec(Signal.RESIDUAL, 3.0)})
    # X4 carries the residual evidence here; X3 has none, so the estimator alarm maps to X4.
    sup = _sup(tree, **cfg)
    _feed(sup, 50, track=0.5, resid=3.0, alarm=True)
    assert sup.order[0] is Hypothesis.DYNAMICS
    sup = _sup(tree, **cfg)
    _feed(sup, 50, track=1.2, sat=0b10, tau=(10.0, 20.0))
    assert sup.order[0] is Hypothesis.SATURATION


def test_config_must_name_tree_events():
    from rtcore.schema import ConfigError

    with pytest.raises(ConfigError, match="supervisor.hypotheses.X9"):
        Supervisor(SupervisorConfig(hypotheses={"X9": Hypothesis.DYNAMICS, "X2": Hypothesis.SATURATION}),
                   build_tree(PAPER_TREE), DT, (90, 90))
    assert isinstance(build_tree(PAPER_TREE), FaultTree)


def test_a_remedy_that_cannot_be_carried_out_switches_at_once():
    sup = _sup()
    _feed(sup, 20, track=1.4, sat=0b01, tau=(45.0, 5.0))            # saturation first
    assert sup.phase is Phase.TRYING_FIRST and sup.order[0] is Hypothesis.SATURATION
    rem = sup.remedy_failed(0.05, "replanning failed: static torque beyond a limit")
    assert rem.hypothesis is Hypothesis.DYNAMICS and sup.phase is Phase.TRYING_SECOND
    assert sup.events[-2].decision is Decision.SWITCH and "static torque" in sup.events[-2].reason
    rem = sup.remedy_failed(0.06, "again")               # the second failed too: the fallback
    assert rem.kind is RemedyKind.SLOWDOWN and sup.phase is Phase.SLOWING


@pytest.mark.parametrize("text", [
    "X3 | (X1 & X2)",                        # the paper's tree (Eq. 28)
    "A & B & C | ~D",
    "~(A | B) & (C | ~~D) | A & ~C",
    "(A | B | C | D) & ~(A & B & C & D)",
])
def test_crisp_predicate_agrees_with_python_boolean_logic(text):
    """The compiled top event against Python's own evaluation of the same expression
    (~ & | map to not and or, with the same precedence), on every truth assignment."""
    import itertools
    import re

    from rtcore.control.supervisor import crisp_predicate
    from rtcore.fuzzy.tree import parse_expression

    names = sorted(set(re.findall(r"[A-Za-z_]\w*", text)))
    python_text = text.replace("~", " not ").replace("&", " and ").replace("|", " or ")
    predicate = crisp_predicate(parse_expression(text))
    for values in itertools.product((False, True), repeat=len(names)):
        truth = dict(zip(names, values))
        assert predicate(truth) is eval(python_text, {}, truth), truth  # noqa: S307  test oracle


def test_the_supervisor_decides_on_the_evidence_of_its_own_cycle(cfg):
    # The loop gathers the cycle's evidence (in detect) before the supervise task decides.
    from rtcore.cli.wiring import load_scenario, run_sim

    seen = []

    def hook(loop):
        sup = loop.supervisor
        observe, decide = sup.observe, sup.decide
        last = {}

        def observing(t_s, *a):
            last["t"] = t_s
            return observe(t_s, *a)

        def deciding(t_s):
            seen.append((t_s, last.get("t")))
            return decide(t_s)

        sup.observe, sup.decide = observing, deciding

    run_sim(cfg, load_scenario("nominal"), duration_s=0.2, on_loop=hook)
    assert len(seen) >= 15
    assert all(observed == t for t, observed in seen)


# --- the trigger's ranking against the implementation it replaced -------------------------
# The supervisor ranks with the compiled kernel (rtcore.fuzzy.tree.ImportanceKernel) and its
# prepared priors. The oracle is the ranking as it was computed before (commit 4859b69): the
# tree rebuilt with the evidence-updated events, importance by numpy alpha-cuts
# (rtcore.fuzzy.tree.importance, kept as the reference), the same order rule. Decisions,
# hypothesis order, ranking and importance values must be the same floats, bit for bit.

def reference_rank(sup, ratios):
    import math

    from rtcore.fuzzy.tree import importance, rank

    by_signal = dict(zip((Signal.TRACKING_ERROR, Signal.SATURATION, Signal.RESIDUAL, Signal.MOMENTUM_RESIDUAL), ratios))
    raised = {}
    for ev, es in sup.cfg.evidence.items():
        prior, ratio = sup.tree.probabilities[ev], by_signal[es.signal]
        if ratio >= 1.0:
            s = min((ratio - 1.0) / (es.full_at - 1.0), 1.0)
            raised[ev] = FuzzyProbability(*(c + s * (1.0 - c) for c in prior.corners))
        else:
            raised[ev] = FuzzyProbability(*(max(ratio, 0.0) * c for c in prior.corners))
    tree = sup.tree.with_events(raised)
    values = importance(tree.expr, tree.probabilities)
    values = {name: values[name] for name in tree.names}
    ranking = rank(values)
    order = []
    for group in ranking:
        for ev in group:
            h = sup.cfg.hypotheses.get(ev)
            if h is not None and h not in order:
                order.append(h)
    for group in ranking:
        hs = {sup.cfg.hypotheses.get(ev) for ev in group} - {None}
        if hs == set(Hypothesis) and order[0] is Hypothesis.SATURATION:
            order = [Hypothesis.DYNAMICS, Hypothesis.SATURATION]
        if hs:
            break
    assert all(not math.isnan(v) for v in values.values())
    return (order[0], order[1]), values, ranking


class ReferenceSupervisor(Supervisor):
    """The supervisor with the oracle's ranking."""

    def _rank(self, ratios):
        return reference_rank(self, ratios)


def _same(got, ref):
    import math

    (order, values, ranking), (ref_order, ref_values, ref_ranking) = got, ref
    assert order == ref_order and ranking == ref_ranking
    assert list(values) == list(ref_values)
    assert all(values[n] == ref_values[n] and math.copysign(1, values[n]) == math.copysign(1, ref_values[n])
               for n in values), (values, ref_values)


OTHER_TREE_FILE = {
    "top": "ENC | (CAN & ~HB) | (DER & (TEMP | SUPPLY)) | (MASS & ~ACC)",
    "events": {"ENC": {"probability": [0.001, 0.002, 0.003, 0.005]},
               "CAN": {"probability": [0.01, 0.02, 0.03, 0.05]},
               "HB": {"probability": [0.90, 0.95, 0.97, 0.99]},
               "DER": {"probability": [0.10, 0.20, 0.30, 0.40]},
               "TEMP": {"probability": [0.02, 0.03, 0.04, 0.06]},
               "SUPPLY": {"probability": [0.01, 0.015, 0.02, 0.03]},
               "MASS": {"probability": [0.05, 0.08, 0.10, 0.15]},
               "ACC": {"probability": [0.80, 0.90, 0.95, 0.98]}},
}
REPEATED_TREE = {   # X1 and X3 repeated, X4 a barrier of mixed polarity without evidence
    "top": "X3 | (X1 & X2) | (X1 & ~X4) | (X3 & X4)",
    "events": {**PAPER_TREE["events"], "X4": {"probability": [0.90, 0.95, 0.97, 0.99]}},
}
TWO_DYNAMICS_TREE = {
    "top": "X3 | X4 | (X1 & X2)",
    "events": {"X1": {"probability": [0.15, 0.2, 0.25, 0.3]},
               "X2": {"probability": [0.3, 0.35, 0.4, 0.45]},
               "X3": {"probability": [0.01, 0.02, 0.03, 0.04]},
               "X4": {"probability": [0.001, 0.002, 0.003, 0.004]}},
}
SUPERVISED_TREES = {
    "paper": (PAPER_TREE, {}),
    "shipped other": (OTHER_TREE_FILE, dict(
        hypotheses={"MASS": Hypothesis.DYNAMICS, "DER": Hypothesis.SATURATION},
        evidence={"ENC": EvidenceSpec(Signal.TRACKING_ERROR, 2.0), "DER": EvidenceSpec(Signal.SATURATION, 3.0),
                  "MASS": EvidenceSpec(Signal.RESIDUAL, 3.0)})),
    "repeated and negated": (REPEATED_TREE, {}),
    "two dynamics events": (TWO_DYNAMICS_TREE, dict(
        hypotheses={"X3": Hypothesis.DYNAMICS, "X4": Hypothesis.DYNAMICS, "X2": Hypothesis.SATURATION},
        evidence={"X1": EvidenceSpec(Signal.TRACKING_ERROR, 2.0), "X2": EvidenceSpec(Signal.SATURATION, 3.0),
                  "X4": EvidenceSpec(Signal.RESIDUAL, 3.0)})),
}
# Evidence ratios the trigger can see: none, below, at and just past the trigger, past full_at.
RATIOS = (0.0, 0.3, 0.99, 1.0, 1.002, 1.5, 2.0, 3.0, 10.0)


@pytest.mark.parametrize("tree", list(SUPERVISED_TREES))
def test_the_trigger_ranks_as_the_alpha_cut_reference(tree):
    import itertools

    data, kw = SUPERVISED_TREES[tree]
    sup = _sup(data, **kw)
    for ratios in itertools.product(RATIOS, repeat=3):
        _same(sup._rank(ratios), reference_rank(sup, ratios))
    # What the supervisor prepared at start-up is the priors' own ranking.
    _same((sup.prior_order, sup.prior_importance, sup.prior_ranking), reference_rank(sup, (1.0, 1.0, 1.0)))


def test_the_priors_alone_would_try_replanning_first():
    sup = _sup()
    assert sup.prior_ranking == [["X1", "X2"], ["X3"]]
    assert sup.prior_order == (Hypothesis.SATURATION, Hypothesis.DYNAMICS)


@pytest.mark.parametrize("tree", list(SUPERVISED_TREES))
@pytest.mark.parametrize("evidence", [
    dict(track=0.5, resid=2.5, alarm=True),            # dynamics
    dict(track=0.5, resid=1.0, alarm=True),            # an alarm just at its threshold
    dict(track=1.4, sat=0b01, tau=(45.0, 5.0)),        # saturation
    dict(track=1.2, sat=0b10, resid=3.0, alarm=True, tau=(10.0, 20.0)),
    dict(track=2.5, sat=0b11, resid=0.9, alarm=True),  # everything
])
def test_decisions_are_those_of_the_reference_supervisor(tree, evidence):
    data, kw = SUPERVISED_TREES[tree]
    cfg = SupervisorConfig(window_s=0.2, settle_s=0.1, **kw)
    new = Supervisor(cfg, build_tree(data), DT, (90.0, 90.0))
    ref = ReferenceSupervisor(cfg, build_tree(data), DT, (90.0, 90.0))
    outs = []
    for sup in (new, ref):
        out = _feed(sup, 60, **evidence)
        out += _feed(sup, 300, track=1.5, resid=2.5, alarm=True, t0=0.06)    # the first remedy fails
        out += _feed(sup, 300, track=0.3, t0=0.36)                            # the second works
        outs.append(out)
    assert new.events[0].decision is Decision.TRIGGER
    assert new.events == ref.events            # every field: time, decision, reason, importance, ranking
    assert [r for _, r in outs[0]] == [r for _, r in outs[1]]
    assert new.order == ref.order and new.phase is ref.phase and new.applied == ref.applied


@pytest.mark.parametrize("scenario", ["paper-fault", "derating"])
def test_the_loop_decides_as_with_the_reference_ranking(cfg, scenario, monkeypatch):
    """The shipped scenarios in lockstep: the same supervisor events with the reference's
    ranking as with the kernel's (the records' digests are held by rtcore.tools.lockstep_digest)."""
    from rtcore.cli.wiring import load_scenario, planned_trajectory, run_sim

    sc = load_scenario(scenario)
    traj, kp, kv = planned_trajectory(cfg, sc)
    runs = []
    for reference in (False, True):
        if reference:
            monkeypatch.setattr(Supervisor, "_rank", reference_rank)
        run = run_sim(cfg, sc, trajectory=traj, kp=kp, kv=kv, duration_s=4.3)
        runs.append(run)
    from rtcore.tools.lockstep_digest import digest

    new, ref = (r.loop.supervisor_events for r in runs)
    assert new and new[0].decision is Decision.TRIGGER
    assert new == ref
    assert digest(runs[0].rows, runs[0].loop.layout.columns) == digest(runs[1].rows, runs[1].loop.layout.columns)
