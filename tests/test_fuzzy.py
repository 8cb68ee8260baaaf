"""Fuzzy probability arithmetic and the fuzzy fault tree (paper §V, Eqs. 28-39)."""

from __future__ import annotations

import itertools
import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtcore.cli.fault_tree_cmd import load_tree
from rtcore.config import ConfigError
from rtcore.fuzzy.numbers import (
    ZERO,
    FuzzyProbability,
    fuzzy_and,
    fuzzy_max,
    fuzzy_min,
    fuzzy_not,
    fuzzy_or,
    le,
    product_membership,
    v_index,
)
from rtcore.fuzzy.tree import (
    BasicEvent,
    ExpressionError,
    FaultTree,
    Polarity,
    alpha_cuts,
    corner_trapezoid,
    exact_membership,
    importance,
    parse_expression,
    polarity,
    probability,
    rank,
    to_text,
)
from tests import strict_json

CONFIG = Path(__file__).resolve().parent.parent / "config"
PAPER_TREE = CONFIG / "fault_tree.yaml"
OTHER_TREE = CONFIG / "fault_tree_other.yaml"

F = FuzzyProbability
P = F(0.1, 0.2, 0.3, 0.4)
Q = F(0.5, 0.6, 0.7, 0.8)


# --- strategies -------------------------------------------------------------------------

unit = st.floats(0.0, 1.0, allow_nan=False)


@st.composite
def fuzzy(draw) -> FuzzyProbability:
    return F(*sorted(draw(st.lists(unit, min_size=4, max_size=4))))


@st.composite
def fuzzy_and_larger(draw) -> tuple[FuzzyProbability, FuzzyProbability]:
    """(P, P') with P <= P' in the order of Eq. 35."""
    small = draw(fuzzy())
    bumps = draw(st.lists(unit, min_size=4, max_size=4))
    raised = np.maximum.accumulate(
        [c + b * (1.0 - c) for c, b in zip(small.corners, bumps)])
    return small, F(*raised)


# --- Eqs. 31-32: the trapezoid ------------------------------------------------------------

def test_membership_hand_values():
    trap = F(0.1, 0.2, 0.3, 0.5)
    p = np.array([0.0, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 1.0])
    np.testing.assert_allclose(trap.membership(p), [0, 0, 0.5, 1, 1, 1, 0.5, 0, 0])
    assert trap.membership(np.zeros((2, 3))).shape == (2, 3)


def test_membership_crisp_edges():
    box = F(0.2, 0.2, 0.3, 0.3)
    np.testing.assert_array_equal(box.membership([0.1999, 0.2, 0.25, 0.3, 0.3001]), [0, 1, 1, 1, 0])
    point = F.crisp(0.3)
    np.testing.assert_array_equal(point.membership([0.2999, 0.3, 0.3001]), [0, 1, 0])


def test_alpha_cut():
    trap = F(0.1, 0.2, 0.3, 0.5)
    assert trap.alpha_cut(0.0) == pytest.approx((0.1, 0.5))
    assert trap.alpha_cut(0.5) == pytest.approx((0.15, 0.4))
    assert trap.alpha_cut(1.0) == pytest.approx((0.2, 0.3))
    lo, hi = trap.alpha_cut(np.array([0.0, 1.0]))
    np.testing.assert_allclose(lo, [0.1, 0.2])
    np.testing.assert_allclose(hi, [0.5, 0.3])
    with pytest.raises(ValueError, match="alpha"):
        trap.alpha_cut(1.5)


@pytest.mark.parametrize("corners, message", [
    ((0.1, 0.3, 0.2, 0.4), r"corners must be ordered .* pR=0.2 < pL=0.3"),
    ((0.1, 0.2, 0.3, 1.5), r"corner qR=1.5 is outside \[0, 1\]"),
    ((-0.1, 0.2, 0.3, 0.4), r"corner qL=-0.1 is outside"),
    ((0.1, float("nan"), 0.3, 0.4), r"corner pL must be finite"),
    ((0.1, 0.2, "x", 0.4), r"corner pR must be a number"),
])
def test_validation_names_the_corner(corners, message):
    with pytest.raises(ValueError, match=message):
        F(*corners)


# --- Eqs. 30, 34: corner arithmetic -------------------------------------------------------

def test_and_or_not_hand_values():
    assert (P & Q).corners == pytest.approx((0.05, 0.12, 0.21, 0.32))
    # 1 - (0.9*0.5, 0.8*0.4, 0.7*0.3, 0.6*0.2)
    assert (P | Q).corners == pytest.approx((0.55, 0.68, 0.79, 0.88))
    assert (~P).corners == pytest.approx((0.6, 0.7, 0.8, 0.9))
    assert fuzzy_or(P, P, P).corners == pytest.approx(tuple(1 - (1 - c) ** 3 for c in P.corners))
    assert fuzzy_and(P, F.crisp(1.0)) == P


@settings(max_examples=200)
@given(fuzzy(), fuzzy(), fuzzy())
def test_results_stay_trapezoids_in_unit_interval(a, b, c):
    # The constructor validates, so an unordered or out-of-range result would raise here;
    # the explicit checks say what is meant.
    for r in (fuzzy_and(a, b, c), fuzzy_or(a, b, c), fuzzy_not(a), a & (b | ~c)):
        cs = np.array(r.corners)
        assert np.all(np.diff(cs) >= 0) and cs.min() >= 0 and cs.max() <= 1


@settings(max_examples=200)
@given(fuzzy_and_larger(), fuzzy())
def test_and_or_monotone_in_each_argument(pair, other):
    small, large = pair
    assert le(small, large)
    for op in (fuzzy_and, fuzzy_or):
        assert le(op(small, other), op(large, other))
        assert le(op(other, small), op(other, large))
    assert le(fuzzy_not(large), fuzzy_not(small))


@settings(max_examples=100)
@given(fuzzy(), fuzzy(), fuzzy(), st.lists(unit, min_size=1, max_size=5))
def test_exact_alpha_cuts_are_nested_ordered_intervals(a, b, c, alphas):
    events = {"A": a, "B": b, "C": c}
    alphas = np.sort(alphas)
    lo, hi = alpha_cuts("(A & ~B) | (B & C) | ~(A | C)", events, alphas)   # B mixed polarity
    assert np.all(lo <= hi + 1e-15)
    assert np.all(np.diff(lo) >= -1e-15) and np.all(np.diff(hi) <= 1e-15)
    assert lo.min() >= -1e-15 and hi.max() <= 1 + 1e-15


# --- Eq. 33: exact product, against the alpha-cut construction ----------------------------

@pytest.mark.parametrize("pi, pj", [
    (F(0.1, 0.2, 0.3, 0.5), F(0.2, 0.4, 0.5, 0.6)),
    (F(0.0, 0.1, 0.2, 1.0), F(0.3, 0.35, 0.9, 0.95)),
    (F(0.2, 0.2, 0.3, 0.5), F(0.1, 0.3, 0.4, 0.4)),     # one zero-width side each: linear
    (F(0.2, 0.2, 0.3, 0.3), F(0.4, 0.4, 0.6, 0.6)),     # both crisp: crisp edges
])
def test_eq33_matches_alpha_cut_construction(pi, pj):
    grid = np.linspace(0.0, 1.0, 4001)
    closed = product_membership(pi, pj, grid)
    via_cuts = exact_membership("A & B", {"A": pi, "B": pj}, grid)
    np.testing.assert_allclose(closed, via_cuts, atol=1e-9)
    # ...and the alpha-cut of the product is the product of the alpha-cuts, by construction
    for alpha in (0.0, 0.25, 0.5, 0.75):
        lo_i, hi_i = pi.alpha_cut(alpha)
        lo_j, hi_j = pj.alpha_cut(alpha)
        if lo_i * lo_j < pi.pL * pj.pL:
            assert product_membership(pi, pj, lo_i * lo_j) == pytest.approx(alpha, abs=1e-12)
        if hi_i * hi_j > pi.pR * pj.pR:
            assert product_membership(pi, pj, hi_i * hi_j) == pytest.approx(alpha, abs=1e-12)


def test_eq33_as_printed_is_a_misprint():
    """The paper divides by dpL_i alone inside the root; that misses the alpha-cut curve."""
    pi, pj = F(0.1, 0.2, 0.3, 0.5), F(0.2, 0.4, 0.5, 0.6)
    dli, dlj = pi.pL - pi.qL, pj.pL - pj.qL
    h = (dli * pj.pL + dlj * pi.pL) / (dli * dlj)
    p = 0.5 * (pi.qL * pj.qL + pi.pL * pj.pL)
    printed = 1 - h / 2 + np.sqrt((p - pi.pL * pj.pL) / dli + (h / 2) ** 2)
    exact = float(exact_membership("A & B", {"A": pi, "B": pj}, p))
    assert abs(printed - exact) > 0.1
    assert float(product_membership(pi, pj, p)) == pytest.approx(exact, abs=1e-12)


def test_exact_membership_of_one_event_is_its_trapezoid():
    trap = F(0.1, 0.2, 0.3, 0.5)
    grid = np.linspace(0, 1, 1001)
    np.testing.assert_allclose(exact_membership("A", {"A": trap}, grid), trap.membership(grid),
                               atol=1e-12)


def test_trapezoid_is_exact_at_support_and_core_only():
    tree = load_tree(PAPER_TREE)
    top = tree.top_event()
    lo, hi = tree.top_alpha_cuts(np.array([0.0, 1.0]))
    assert (lo[0], lo[1], hi[1], hi[0]) == pytest.approx(top.corners, abs=1e-15)
    mid = 0.5 * (top.pR + top.qR)                 # the right side is curved in truth
    assert abs(float(tree.top_membership(mid)) - float(top.membership(mid))) > 1e-3


# --- repeated events and polarity ---------------------------------------------------------

def test_repeated_events_give_the_boolean_probability():
    a, b = 0.3, 0.6
    vals = {"A": a, "B": b}
    assert probability(parse_expression("A & A"), vals) == pytest.approx(a)
    assert probability(parse_expression("A | ~A"), vals) == pytest.approx(1.0)
    assert probability(parse_expression("A & ~A"), vals) == pytest.approx(0.0, abs=1e-15)
    assert probability(parse_expression("A & (A | B)"), vals) == pytest.approx(a)   # absorption
    # Gate-by-gate arithmetic would give a * (1 - (1-a)(1-b)) = 0.216 here, not 0.3.


def test_mixed_polarity_alpha_cut_is_the_true_range():
    events = {"S": F(0.2, 0.4, 0.5, 0.9), "B": F(0.1, 0.2, 0.3, 0.4), "C": F(0.6, 0.7, 0.8, 0.9)}
    expr = parse_expression("(S & B) | (~S & C)")          # a multiplexer: s b + (1 - s) c
    assert polarity(expr)["S"] is Polarity.MIXED
    for alpha in (0.0, 0.5, 1.0):
        lo, hi = alpha_cuts(expr, events, alpha)
        grids = [np.linspace(*events[n].alpha_cut(alpha), 41) for n in ("S", "B", "C")]
        s, b, c = np.meshgrid(*grids, indexing="ij")
        brute = s * b + (1 - s) * c
        assert float(lo) == pytest.approx(brute.min(), abs=1e-12)
        assert float(hi) == pytest.approx(brute.max(), abs=1e-12)


# --- Eqs. 35-36: order and V --------------------------------------------------------------

@settings(max_examples=200)
@given(fuzzy(), fuzzy())
def test_v_index_properties(a, b):
    assert v_index(a, a) == 0.0
    assert v_index(a, b) == pytest.approx(-v_index(b, a), abs=1e-15)
    if le(a, b):
        assert v_index(a, b) >= 0.0


@settings(max_examples=200)
@given(fuzzy(), fuzzy())
def test_order_relation_via_min_max(a, b):
    assert le(a, b) == (fuzzy_min(a, b) == a) == (fuzzy_max(a, b) == b)
    assert le(fuzzy_min(a, b), fuzzy_max(a, b))


def test_v_index_hand_value():
    # (0.5-0.1) + (0.6-0.2) + (0.7-0.3) + (0.8-0.4): the last term is qR_j - qR_i (Eq. 36 fixed)
    assert v_index(P, Q) == pytest.approx(1.6)
    assert v_index(F(0.1, 0.1, 0.1, 0.1), F(0.1, 0.1, 0.1, 0.5)) == pytest.approx(0.4)


# --- Eqs. 37-39: importance and ranking ---------------------------------------------------

def test_paper_tree_x1_x2_tie_above_x3():
    tree = load_tree(PAPER_TREE)
    v = tree.importance()
    assert v["X1"] == v["X2"]
    assert v["X1"] > v["X3"] > 0
    assert tree.ranking() == [["X1", "X2"], ["X3"]]
    # The chosen sets reproduce the paper's example to its three decimals.
    assert round(v["X1"], 3) == 0.066 and round(v["X3"], 3) == 0.059
    # Independent check, Eq. 29 corner by corner: V1 = sum m(1 - x3), V3 = sum x3(1 - m).
    x1, x2, x3 = (np.array(tree.probabilities[n].corners) for n in ("X1", "X2", "X3"))
    m = x1 * x2
    np.testing.assert_allclose(tree.top_event().corners, 1 - (1 - x3) * (1 - m))
    assert v["X1"] == pytest.approx(np.sum(m * (1 - x3)))
    assert v["X3"] == pytest.approx(np.sum(x3 * (1 - m)))


def test_other_tree_hand_computed_ranking():
    events = {"A": F(0.4, 0.5, 0.5, 0.6), "B": F(0.1, 0.2, 0.2, 0.3), "C": F.crisp(0.1)}
    # top = a (1 - (1-b)(1-c)) = (0.076, 0.14, 0.14, 0.222), sum 0.578
    assert corner_trapezoid("A & (B | C)", events).corners == pytest.approx(
        (0.076, 0.14, 0.14, 0.222))
    v = importance("A & (B | C)", events)
    assert v == pytest.approx({"A": 0.578,           # top -> 0
                               "B": 0.578 - 0.2,     # a c = (0.04, 0.05, 0.05, 0.06)
                               "C": 0.578 - 0.42})   # a b = (0.04, 0.10, 0.10, 0.18)
    assert rank(v) == [["A"], ["B"], ["C"]]
    events["C"] = events["B"]
    assert rank(importance("A & (B | C)", events)) == [["A"], ["B", "C"]]


def test_rank_tolerance_is_relative_and_does_not_chain():
    assert rank({"a": 1.0, "b": 1.0 + 1e-12, "c": 0.5}) == [["a", "b"], ["c"]]
    assert rank({"a": 1.0, "b": 1.0 - 1e-6}) == [["a"], ["b"]]
    assert rank({"a": 0.0, "b": 0.0}) == [["a", "b"]]
    step = 0.6e-9
    chain = {f"e{i}": 1.0 - i * step for i in range(4)}        # neighbours within 1e-9
    groups = rank(chain)
    assert len(groups) > 1 and groups[0][0] == "e0"


def test_shipped_other_tree():
    tree = load_tree(OTHER_TREE)
    pr = {n: np.array(p.corners) for n, p in tree.probabilities.items()}
    flip = {n: pr[n][::-1] for n in ("HB", "ACC")}    # negated: low end of P_A takes their high end
    expect = 1 - ((1 - pr["ENC"]) * (1 - pr["CAN"] * (1 - flip["HB"]))
                  * (1 - pr["DER"] * (1 - (1 - pr["TEMP"]) * (1 - pr["SUPPLY"])))
                  * (1 - pr["MASS"] * (1 - flip["ACC"])))
    np.testing.assert_allclose(tree.top_event().corners, expect, rtol=1e-12)
    v = tree.importance()
    assert v["HB"] < 0 and v["ACC"] < 0                 # barriers: removing them hurts
    assert all(v[n] > 0 for n in tree.names if n not in ("HB", "ACC"))
    ranking = tree.ranking()
    assert ranking[0] == ["DER"] and ranking[-1] == ["ACC"]
    top = tree.top_event()
    for name in ("ENC", "CAN", "DER", "TEMP", "SUPPLY", "MASS"):
        assert le(tree.with_events({name: ZERO}).top_event(), top)   # Eq. 35 for P_Ai <= P_A


def test_with_events_replaces_and_keeps_original():
    tree = load_tree(PAPER_TREE)
    before = tree.top_event()
    cut = tree.with_events({"X2": ZERO})
    assert cut.top_event().corners == pytest.approx(tree.probabilities["X3"].corners)
    assert tree.top_event() == before
    with pytest.raises(KeyError, match="X9"):
        tree.with_events({"X9": ZERO})


# --- parser -------------------------------------------------------------------------------

def test_parser_precedence_and_text():
    assert to_text(parse_expression("A | B & C")) == "A | (B & C)"
    assert to_text(parse_expression("~A & B")) == "~A & B"
    assert to_text(parse_expression(" ~ ( A | B ) ")) == "~(A | B)"
    assert to_text(parse_expression("X3 | (X1 & X2)")) == "X3 | (X1 & X2)"
    assert to_text(parse_expression("((A))&B&C")) == "A & B & C"


@pytest.mark.parametrize("text, column, token, message", [
    ("X1 &", 5, "", "at end of expression"),
    ("X1 & & X2", 6, "&", "got '&'"),
    ("(X1 | X2", 9, "", "')' to close '(' at column 1"),
    ("X1 X2", 4, "X2", "got 'X2'"),
    ("X1 + X2", 4, "+", "unexpected character '+' at column 4"),
    ("", 1, "", "expected an event name"),
    ("X1 | )", 6, ")", "got ')'"),
])
def test_parser_errors_name_position_and_token(text, column, token, message):
    with pytest.raises(ExpressionError, match=re.escape(message)) as err:
        parse_expression(text)
    assert (err.value.column, err.value.token) == (column, token)


def test_unknown_event_named():
    with pytest.raises(ExpressionError, match=r"unknown event 'X9' at column 6") as err:
        parse_expression("X1 | X9", ["X1", "X2"])
    assert err.value.token == "X9"
    with pytest.raises(ValueError, match="not used"):
        FaultTree("X1", (BasicEvent("X1", "", P), BasicEvent("X2", "", Q)))


# --- config errors ------------------------------------------------------------------------

GOOD = """\
fault_tree:
  top: "X3 | (X1 & X2)"
  events:
    X1: {label: a, probability: [0.1, 0.2, 0.3, 0.4]}
    X2: {label: b, probability: [0.1, 0.2, 0.3, 0.4]}
    X3: {label: c, probability: [0.1, 0.2, 0.3, 0.4]}
"""


@pytest.mark.parametrize("old, new, key, message", [
    ("X2: {label: b, probability: [0.1, 0.2, 0.3, 0.4]}",
     "X2: {label: b, probability: [0.1, 0.4, 0.3, 0.5]}",
     "fault_tree.events.X2.probability", "corners must be ordered"),
    ("[0.1, 0.2, 0.3, 0.4]}\n    X3", "[0.1, 0.2, 1.3, 1.4]}\n    X3",
     "fault_tree.events.X2.probability", "corner pR=1.3 is outside"),
    ("X1: {label: a, probability: [0.1, 0.2, 0.3, 0.4]}",
     "X1: {label: a, probability: [0.1, 0.2, 0.3]}",
     "fault_tree.events.X1.probability", "expected 4 items"),
    ("X1: {label: a,", "X1: {lable: a,", "fault_tree.events.X1.lable", "unknown key"),
    ('top: "X3 | (X1 & X2)"', 'top: "X3 | (X1 & X2"', "fault_tree.top", "')' to close"),
    ('top: "X3 | (X1 & X2)"', 'top: "X3 | (X1 & X4)"', "fault_tree.top", "unknown event 'X4'"),
    ('top: "X3 | (X1 & X2)"', 'top: "X3 | X1"', "fault_tree.events.X2", "not used"),
    ("fault_tree:", "fault_tre:", "fault_tree", "missing required key"),
])
def test_config_errors_name_file_and_key(tmp_path, old, new, key, message):
    assert old in GOOD
    path = tmp_path / "tree.yaml"
    path.write_text(GOOD.replace(old, new, 1))
    with pytest.raises(ConfigError) as err:
        load_tree(path)
    assert err.value.key == key
    assert str(err.value).startswith(f"{path}: {key}: ")
    assert message in str(err.value)


def test_good_config_loads(tmp_path):
    path = tmp_path / "tree.yaml"
    path.write_text(GOOD)
    tree = load_tree(path)
    assert tree.names == ("X1", "X2", "X3") and tree.labels["X2"] == "b"


# --- CLI ----------------------------------------------------------------------------------

def _cli(argv: list[str]) -> int:
    from rtcore.cli.main import main

    return main(argv)


def test_cli_json_on_shipped_tree(capsys):
    assert _cli(["fault-tree", str(PAPER_TREE), "--json"]) == 0
    out = capsys.readouterr().out
    report = strict_json.loads(out)                     # exactly one JSON document
    tree = load_tree(PAPER_TREE)
    assert report["top_event"] == pytest.approx(list(tree.top_event().corners))
    assert report["importance"] == pytest.approx(tree.importance())
    assert report["ranking"] == [["X1", "X2"], ["X3"]]


def test_cli_table(capsys):
    assert _cli(["fault-tree", str(PAPER_TREE)]) == 0
    out = capsys.readouterr().out
    assert "1=    X1" in out and "1=    X2" in out and "3     X3" in out
    assert "0.065922" in out and "0.058922" in out


@pytest.mark.parametrize("content", [None, "fault_tree: {top: 'X1 &', events: {}}", "- a list"])
def test_cli_bad_file_exit_2_one_line(tmp_path, capsys, content):
    path = tmp_path / "bad.yaml"
    if content is not None:
        path.write_text(content)
    assert _cli(["fault-tree", str(path), "--json"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and "Traceback" not in captured.err


def test_cli_plot(tmp_path, capsys):
    png = tmp_path / "tree.png"
    assert _cli(["fault-tree", str(OTHER_TREE), "--json", "--plot", str(png)]) == 0
    assert strict_json.loads(capsys.readouterr().out)["plot"] == str(png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert _cli(["fault-tree", str(OTHER_TREE), "--plot", str(tmp_path / "no" / "x.png")]) == 2


def test_cli_help_describes_the_format(capsys):
    assert _cli(["fault-tree", "--help"]) == 0
    out = capsys.readouterr().out
    assert "fault_tree:" in out and "--plot PNG" in out and "V(P_Ai, P_A)" in out


def test_every_event_combination_of_paper_tree_matches_boolean_truth_table():
    """Crisp 0/1 probabilities must reproduce A = X3 | (X1 & X2) (Eq. 28)."""
    expr = parse_expression("X3 | (X1 & X2)")
    for x1, x2, x3 in itertools.product((0.0, 1.0), repeat=3):
        vals = {"X1": x1, "X2": x2, "X3": x3}
        assert probability(expr, vals) == float(bool(x3) or (bool(x1) and bool(x2)))


# --- the compiled importance kernel against the alpha-cut reference ------------------------
# FaultTree.importance and the supervisor's trigger run ImportanceKernel; the module's
# importance() / corner_trapezoid() (numpy alpha-cuts) are kept as the reference, and the
# kernel must give the same floats, bit for bit (the same operations in the same order).

def _kernel_and_reference(text, events):
    from rtcore.fuzzy.compiled import ImportanceKernel

    expr = parse_expression(text, events)
    kernel = ImportanceKernel(expr)
    corners = [events[n].corners for n in kernel.names]
    got = dict(zip(kernel.names, kernel.importance(corners)))
    return kernel.trapezoid(corners), got, corner_trapezoid(expr, events).corners, importance(expr, events)


def _assert_same_floats(got: dict, ref: dict):
    assert list(got) == list(ref)
    for name, value in ref.items():        # ==, and the same sign of zero: bit for bit
        assert got[name] == value and math.copysign(1, got[name]) == math.copysign(1, value), name


@pytest.mark.parametrize("path", [PAPER_TREE, OTHER_TREE])
def test_kernel_is_the_alpha_cut_reference_on_the_shipped_trees(path):
    tree = load_tree(path)
    ref = importance(tree.expr, tree.probabilities)
    _assert_same_floats(tree.importance(), {n: ref[n] for n in tree.names})
    assert tree.kernel.trapezoid([e.probability.corners for e in tree.events]) == tree.top_event().corners
    # ... and on the trees the supervisor ranks: every event raised, lowered, certain or absent.
    for scale in (0.0, 0.3, 1.0):
        for lift in (0.0, 0.5, 1.0):
            moved = {n: F(*(scale * c + lift * (1 - scale * c) for c in p.corners))
                     for n, p in tree.probabilities.items()}
            other = tree.with_events(moved)
            ref = importance(other.expr, other.probabilities)
            _assert_same_floats(other.importance(), {n: ref[n] for n in other.names})


HAND_TREES = [
    "A",
    "~A",
    "A & A",                                  # repeated: P = p, not p^2
    "A | ~A",                                 # certain whatever A is
    "(A & B) | (A & C)",                      # A repeated
    "(A & ~B) | (B & C)",                     # B of mixed polarity
    "~(A | B) & (C | ~~D) | A & ~C",          # A and C mixed, D under a double negation
    "(A | B | C | D) & ~(A & B & C & D)",     # every event mixed and repeated
    "X3 | (X1 & X2) | (X1 & ~X4) | (X3 & X4)",
]
HAND_EVENTS = {"A": F(0.1, 0.2, 0.3, 0.4), "B": F(0.5, 0.5, 0.6, 0.9), "C": F.crisp(0.25),
               "D": F(0.0, 0.0, 0.01, 0.02), "X1": F(0.15, 0.2, 0.25, 0.3), "X2": F(0.05, 0.06, 0.07, 0.1),
               "X3": F(0.012, 0.014, 0.016, 0.018), "X4": F(0.9, 0.95, 0.97, 0.99)}


@pytest.mark.parametrize("text", HAND_TREES)
@pytest.mark.parametrize("variant", ["as given", "certain", "impossible", "crisp"])
def test_kernel_is_the_alpha_cut_reference_on_repeated_and_negated_events(text, variant):
    names = set(re.findall(r"[A-Za-z_]\w*", text))
    events = {n: p for n, p in HAND_EVENTS.items() if n in names}
    first = min(events)
    if variant == "certain":
        events[first] = F.crisp(1.0)
    elif variant == "impossible":
        events[first] = ZERO
    elif variant == "crisp":
        events = {n: F.crisp(p.pL) for n, p in events.items()}
    top, got, ref_top, ref = _kernel_and_reference(text, events)
    assert top == ref_top
    _assert_same_floats(got, ref)


_NAMES = ("A", "B", "C", "D")
_expressions = st.recursive(
    st.sampled_from(_NAMES),
    lambda inner: st.one_of(
        inner.map(lambda e: f"~{e}"),
        st.tuples(st.sampled_from([" & ", " | "]), st.lists(inner, min_size=2, max_size=3)).map(
            lambda t: "(" + t[0].join(t[1]) + ")")),
    max_leaves=7)


@settings(max_examples=150, deadline=None)
@given(_expressions, st.lists(fuzzy(), min_size=4, max_size=4))
def test_kernel_is_the_alpha_cut_reference_on_random_trees(text, sets):
    events = {n: p for n, p in zip(_NAMES, sets) if re.search(rf"\b{n}\b", text)}
    try:
        ref_top = corner_trapezoid(text, events).corners
        ref = importance(text, events)
    except ArithmeticError:                    # the reference refuses: so must the kernel
        with pytest.raises(ArithmeticError):
            _kernel_and_reference(text, events)
        return
    top, got, _, _ = _kernel_and_reference(text, events)
    assert top == ref_top
    _assert_same_floats(got, ref)


def test_kernel_takes_the_order_it_is_given_and_only_the_expressions_events():
    from rtcore.fuzzy.compiled import ImportanceKernel

    expr = parse_expression("X3 | (X1 & X2)")
    assert ImportanceKernel(expr).names == ("X3", "X1", "X2")          # first appearance
    kernel = ImportanceKernel(expr, ("X1", "X2", "X3"))
    corners = [HAND_EVENTS[n].corners for n in kernel.names]
    assert kernel.importance(corners) == [importance(expr, HAND_EVENTS)[n] for n in kernel.names]
    with pytest.raises(ValueError, match="not the events"):
        ImportanceKernel(expr, ("X1", "X2"))
    assert load_tree(PAPER_TREE).kernel is load_tree(PAPER_TREE).kernel   # compiled once per tree text


def test_a_tree_too_deep_to_compile_falls_back_to_the_reference():
    from rtcore.fuzzy.compiled import ImportanceKernel

    text = "A & " + "~" * 250 + "(B | C)"          # 250 nested parentheses once written out
    events = {"A": F(0.1, 0.2, 0.3, 0.4), "B": F(0.2, 0.3, 0.3, 0.5), "C": F.crisp(0.1)}
    kernel = ImportanceKernel(parse_expression(text))
    assert not kernel.compiled
    corners = [events[n].corners for n in kernel.names]
    assert kernel.importance(corners) == [importance(text, events)[n] for n in kernel.names]
    assert kernel.trapezoid(corners) == corner_trapezoid(text, events).corners
    assert ImportanceKernel(parse_expression("A & ~(B | C)")).compiled
