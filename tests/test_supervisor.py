"""The fuzzy supervisor's decisions on scripted evidence (deterministic, no plant)."""

import pytest

from rtcore.config import EvidenceSpec, Hypothesis, Priority, Signal, SupervisorConfig
from rtcore.control.supervisor import Decision, Phase, Supervisor, build_tree, evidence_update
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
    sup = _sup(window_s=0.1, settle_s=0.05)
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
    assert sup.remedy_failed(0.06, "again") is None and sup.phase is Phase.FAILED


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
