"""The fuzzy fault tree of the paper's Section V: expressions, top event, importance.

Pure maths, no IO: ``FaultTree.from_mapping`` takes the already-read ``fault_tree`` section
of a config (``rtcore.cli.fault_tree_cmd.load_tree`` reads one from a file).

  ``parse_expression``     the tree's text form (and, or, not, parentheses)
  ``alpha_cuts``           exact alpha-cuts of any expression (extension principle)
  ``exact_membership``     exact membership of any expression, from the alpha-cuts
  ``FaultTree``            top event (Eqs. 28-30), importance and ranking (Eqs. 37-39)

``importance`` and ``corner_trapezoid`` here build each trapezoid from numpy alpha-cuts;
``FaultTree.importance`` runs the same arithmetic compiled to Python floats
(``rtcore.fuzzy.compiled``), and these stay as its reference.

Eq. 39: "more efficient than removing fault X_i" means X_j.

What "the probability of the top event" means here. The paper's rule (Eq. 29) multiplies
at every gate, which is the probability of the Boolean top event for independent basic
events only when each event occurs once in the expression. When an event occurs more
than once, ``probability`` conditions on it (Shannon expansion:
P(f) = p P(f | x=1) + (1 - p) P(f | x=0)) so the crisp function is still the exact
probability; its cost is 2**r for r repeated events. That function is multilinear in the
event probabilities and monotone in every event that appears with one polarity only
(increasing if never negated, decreasing if always negated), so the alpha-cut of the top
event is f at the matching endpoint vector; for an event that appears both negated and
not, the extremes over the box are at its vertices (multilinearity), which ``alpha_cuts``
enumerates. Gate-by-gate corner arithmetic on such expressions (``fuzzy_and`` etc. applied
node by node) would be only an approximation; the tree never does that.
"""

from __future__ import annotations

import enum
import itertools
import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rtcore.fuzzy.numbers import (
    _BISECTION_STEPS,
    TIE_ABS_TOL,
    TIE_REL_TOL,
    ZERO,
    FuzzyProbability,
    _from_ordered,
    v_index,
)
from rtcore.schema import ConfigError, parse

if TYPE_CHECKING:
    from rtcore.fuzzy.compiled import ImportanceKernel

# --------------------------------------------------------------------------------------
# Expressions: parser
# --------------------------------------------------------------------------------------

class GateKind(enum.Enum):
    AND = "&"
    OR = "|"


class Polarity(enum.Enum):
    """How the top-event probability depends on one basic event."""

    INCREASING = "increasing"    # never negated
    DECREASING = "decreasing"    # always negated
    MIXED = "mixed"              # both: extremes found by vertex enumeration


@dataclass(frozen=True, slots=True)
class EventRef:
    name: str
    column: int      # 1-based position in the source text, for error messages


@dataclass(frozen=True, slots=True)
class Not:
    operand: Expr


@dataclass(frozen=True, slots=True)
class Gate:
    kind: GateKind
    operands: tuple[Expr, ...]


Expr = EventRef | Not | Gate


class ExpressionError(ValueError):
    """A fault-tree expression that does not parse, or names an unknown event."""

    def __init__(self, message: str, column: int, token: str):
        self.column = column
        self.token = token
        super().__init__(message)


_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_TOKEN = re.compile(r"\s*(?:(?P<ident>[A-Za-z_][A-Za-z0-9_]*)|(?P<op>[|&~()]))")


def _tokenize(text: str) -> list[tuple[str, int]]:
    tokens, pos = [], 0
    while True:
        while pos < len(text) and text[pos].isspace():
            pos += 1
        if pos == len(text):
            return tokens
        m = _TOKEN.match(text, pos)
        if m is None:
            raise ExpressionError(f"unexpected character {text[pos]!r} at column {pos + 1}",
                                  pos + 1, text[pos])
        tok = m.group("ident") or m.group("op")
        tokens.append((tok, m.start(m.lastgroup) + 1))
        pos = m.end()


class _Parser:
    """Recursive descent.  or := and ('|' and)* ; and := unary ('&' unary)* ;
    unary := '~' unary | primary ; primary := NAME | '(' or ')'.  So ~ binds tightest."""

    def __init__(self, text: str):
        self.text = text
        self.tokens = _tokenize(text)
        self.i = 0

    def peek(self) -> tuple[str, int] | None:
        return self.tokens[self.i] if self.i < len(self.tokens) else None

    def fail(self, expected: str) -> ExpressionError:
        tok = self.peek()
        if tok is None:
            return ExpressionError(f"expected {expected} at end of expression",
                                   len(self.text) + 1, "")
        return ExpressionError(f"expected {expected} at column {tok[1]}, got {tok[0]!r}",
                               tok[1], tok[0])

    def gate(self, kind: GateKind, operand) -> Expr:
        items = [operand()]
        while (tok := self.peek()) is not None and tok[0] == kind.value:
            self.i += 1
            items.append(operand())
        return items[0] if len(items) == 1 else Gate(kind, tuple(items))

    def or_(self) -> Expr:
        return self.gate(GateKind.OR, self.and_)

    def and_(self) -> Expr:
        return self.gate(GateKind.AND, self.unary)

    def unary(self) -> Expr:
        tok = self.peek()
        if tok is not None and tok[0] == "~":
            self.i += 1
            return Not(self.unary())
        return self.primary()

    def primary(self) -> Expr:
        tok = self.peek()
        if tok is not None and tok[0] == "(":
            self.i += 1
            inner = self.or_()
            close = self.peek()
            if close is None or close[0] != ")":
                raise self.fail(f"')' to close '(' at column {tok[1]}")
            self.i += 1
            return inner
        if tok is not None and _IDENT.fullmatch(tok[0]):
            self.i += 1
            return EventRef(tok[0], tok[1])
        raise self.fail("an event name, '~' or '('")

    def parse(self) -> Expr:
        expr = self.or_()
        if self.peek() is not None:
            raise self.fail("'|', '&' or the end of the expression")
        return expr


def parse_expression(text: str, known: Iterable[str] | None = None) -> Expr:
    """Parse ``|`` (OR), ``&`` (AND), ``~`` (NOT), parentheses and event names (no eval).

    With ``known``, a name outside it raises ExpressionError naming the name and column.
    """
    if not isinstance(text, str):
        raise ExpressionError(f"expected an expression string, got {type(text).__name__}", 0, "")
    expr = _Parser(text).parse()
    if known is not None:
        known = set(known)
        for ref in _refs(expr):
            if ref.name not in known:
                listed = ", ".join(sorted(known)) or "none"
                raise ExpressionError(
                    f"unknown event {ref.name!r} at column {ref.column} (events: {listed})",
                    ref.column, ref.name)
    return expr


def _refs(expr: Expr) -> Iterable[EventRef]:
    """Every event occurrence, in source order."""
    if isinstance(expr, EventRef):
        yield expr
    elif isinstance(expr, Not):
        yield from _refs(expr.operand)
    else:
        for child in expr.operands:
            yield from _refs(child)


def _signed_refs(expr: Expr, negated: bool = False) -> Iterable[tuple[str, bool]]:
    if isinstance(expr, EventRef):
        yield expr.name, negated
    elif isinstance(expr, Not):
        yield from _signed_refs(expr.operand, not negated)
    else:
        for child in expr.operands:
            yield from _signed_refs(child, negated)


def event_names(expr: Expr) -> tuple[str, ...]:
    """Distinct event names in order of first appearance."""
    return tuple(dict.fromkeys(ref.name for ref in _refs(expr)))


def polarity(expr: Expr) -> dict[str, Polarity]:
    signs: dict[str, set[bool]] = {}
    for name, neg in _signed_refs(expr):
        signs.setdefault(name, set()).add(neg)
    return {name: (Polarity.MIXED if len(s) == 2
                   else Polarity.DECREASING if True in s else Polarity.INCREASING)
            for name, s in signs.items()}


def to_text(expr: Expr) -> str:
    """Canonical text with full parentheses around inner gates."""
    if isinstance(expr, EventRef):
        return expr.name
    if isinstance(expr, Not):
        inner = to_text(expr.operand)
        return f"~{inner}" if isinstance(expr.operand, (EventRef, Not)) else f"~({inner})"
    parts = [to_text(c) if not isinstance(c, Gate) else f"({to_text(c)})" for c in expr.operands]
    return f" {expr.kind.value} ".join(parts)


# --------------------------------------------------------------------------------------
# Crisp probability of an expression, and the fuzzy extension
# --------------------------------------------------------------------------------------

def _gate_probability(expr: Expr, values: Mapping[str, Any]) -> Any:
    if isinstance(expr, EventRef):
        return values[expr.name]
    if isinstance(expr, Not):
        return 1.0 - _gate_probability(expr.operand, values)
    parts = [_gate_probability(c, values) for c in expr.operands]
    if expr.kind is GateKind.AND:
        out = parts[0]
        for x in parts[1:]:
            out = out * x
        return out
    miss = 1.0 - parts[0]
    for x in parts[1:]:
        miss = miss * (1.0 - x)
    return 1.0 - miss


def probability(expr: Expr, values: Mapping[str, Any]) -> Any:
    """Exact probability of the Boolean expression for independent basic events.

    Gate by gate (Eq. 29) where each event occurs once; conditioned on every repeated event
    otherwise (see the module docstring). Vectorised: values may be numpy arrays.
    """
    counts: dict[str, int] = {}
    for ref in _refs(expr):
        counts[ref.name] = counts.get(ref.name, 0) + 1
    repeated = [n for n, c in counts.items() if c > 1]
    if not repeated:
        return _gate_probability(expr, values)
    total = 0.0
    for bits in itertools.product((0.0, 1.0), repeat=len(repeated)):
        weight, fixed = 1.0, dict(values)
        for name, bit in zip(repeated, bits):
            weight = weight * (values[name] if bit else 1.0 - values[name])
            fixed[name] = bit
        total = total + weight * _gate_probability(expr, fixed)
    return total


def _as_expr(expr: Expr | str, events: Mapping[str, FuzzyProbability]) -> Expr:
    return parse_expression(expr, events) if isinstance(expr, str) else expr


def alpha_cuts(expr: Expr | str, events: Mapping[str, FuzzyProbability],
               alpha: Any) -> tuple[np.ndarray, np.ndarray]:
    """Exact alpha-cuts [lo, hi] of the expression's fuzzy probability (extension principle).

    The probability is monotone in each event of one polarity, so the cut is the value at
    the matching endpoint vector; events of mixed polarity are enumerated over both
    endpoints (the extremes of a multilinear function over a box are at its vertices).
    """
    expr = _as_expr(expr, events)
    a = np.asarray(alpha, dtype=float)
    cuts = {name: events[name].alpha_cut(a) for name in event_names(expr)}
    pol = polarity(expr)
    low = {n: (lo if pol[n] is Polarity.INCREASING else hi) for n, (lo, hi) in cuts.items()}
    high = {n: (hi if pol[n] is Polarity.INCREASING else lo) for n, (lo, hi) in cuts.items()}
    mixed = [n for n, s in pol.items() if s is Polarity.MIXED]
    if not mixed:
        return (np.asarray(probability(expr, low), dtype=float),
                np.asarray(probability(expr, high), dtype=float))
    lo_best = hi_best = None
    for choice in itertools.product((0, 1), repeat=len(mixed)):
        picked = {n: cuts[n][c] for n, c in zip(mixed, choice)}
        at_low = np.asarray(probability(expr, {**low, **picked}), dtype=float)
        at_high = np.asarray(probability(expr, {**high, **picked}), dtype=float)
        lo_best = at_low if lo_best is None else np.minimum(lo_best, at_low)
        hi_best = at_high if hi_best is None else np.maximum(hi_best, at_high)
    return lo_best, hi_best


def corner_trapezoid(expr: Expr | str, events: Mapping[str, FuzzyProbability]) -> FuzzyProbability:
    """The standard trapezoidal result (Eq. 30): the exact cuts at alpha 0 and 1 joined by lines."""
    lo, hi = alpha_cuts(expr, events, np.array([0.0, 1.0]))
    return _from_ordered((lo[0], lo[1], hi[1], hi[0]))


def _sup_alpha(holds, shape) -> tuple[np.ndarray, np.ndarray]:
    """sup{alpha in [0, 1] : holds(alpha)} for a predicate true on [0, a*], and holds(0)."""
    ones = np.ones(shape)
    at_one = holds(ones)
    at_zero = holds(np.zeros(shape))
    ok, bad = np.zeros(shape), ones.copy()
    for _ in range(_BISECTION_STEPS):
        mid = 0.5 * (ok + bad)
        good = holds(mid)
        ok, bad = np.where(good, mid, ok), np.where(good, bad, mid)
    return np.where(at_one, 1.0, np.where(at_zero, ok, 0.0)), at_zero


def exact_membership(expr: Expr | str, events: Mapping[str, FuzzyProbability],
                     p_grid: Any) -> np.ndarray:
    """Exact membership of the expression's fuzzy probability at each p (via alpha-cuts).

    mu(p) = sup{alpha : lo(alpha) <= p <= hi(alpha)}; lo rises and hi falls with alpha, so
    each side is found by bisection on alpha (to float resolution).
    """
    expr = _as_expr(expr, events)
    p = np.asarray(p_grid, dtype=float)
    left, left_any = _sup_alpha(lambda a: alpha_cuts(expr, events, a)[0] <= p, p.shape)
    right, right_any = _sup_alpha(lambda a: alpha_cuts(expr, events, a)[1] >= p, p.shape)
    return np.where(left_any & right_any, np.minimum(left, right), 0.0)


# --------------------------------------------------------------------------------------
# Importance and ranking (Eqs. 37-39)
# --------------------------------------------------------------------------------------

def importance(expr: Expr | str, events: Mapping[str, FuzzyProbability]) -> dict[str, float]:
    """V(P_Ai, P_A) for each event i, P_Ai being the top event with P_i set to crisp 0 (Eq. 38).

    For an event that is never negated P_Ai <= P_A, so V >= 0: the improvement from
    eliminating X_i. A negated (protective) event gives V <= 0: eliminating it makes A worse.
    """
    expr = _as_expr(expr, events)
    top = corner_trapezoid(expr, events)
    return {name: v_index(corner_trapezoid(expr, {**events, name: ZERO}), top)
            for name in event_names(expr)}


def rank(values: Mapping[str, float], rel_tol: float = TIE_REL_TOL,
         abs_tol: float = TIE_ABS_TOL) -> list[list[str]]:
    """Names grouped by value, largest first (Eq. 39); values within tolerance are one group,
    listed in the order of ``values``. Each group is compared with its first (largest) member, so ties cannot chain across a
    wide range.
    """
    groups: list[list[str]] = []
    lead = 0.0
    for name in sorted(values, key=lambda n: -values[n]):
        if groups and math.isclose(values[name], lead, rel_tol=rel_tol, abs_tol=abs_tol):
            groups[-1].append(name)
        else:
            groups.append([name])
            lead = values[name]
    order = {name: i for i, name in enumerate(values)}
    # Within a tie, the caller's order, not rounding noise, decides who is listed first.
    return [sorted(group, key=order.__getitem__) for group in groups]


# --------------------------------------------------------------------------------------
# Fault tree
# --------------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class BasicEvent:
    name: str
    label: str
    probability: FuzzyProbability


@dataclass(frozen=True)
class _EventSpec:
    probability: tuple[float, float, float, float]   # corners qL, pL, pR, qR in [0, 1]
    label: str = ""                                   # what the event means (default: its name)


@dataclass(frozen=True)
class _TreeSpec:
    top: str                          # expression over event names: | OR, & AND, ~ NOT, ( )
    events: dict[str, _EventSpec]     # basic events by name
    label: str = "top event"          # what the top event means


@dataclass(frozen=True)
class FaultTree:
    """A top event over named basic events (Eqs. 28-30), with importance ranking (Eqs. 37-39)."""

    top: str
    events: tuple[BasicEvent, ...]
    label: str = "top event"
    expr: Expr = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        names = [e.name for e in self.events]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate event names in {names}")
        expr = parse_expression(self.top, names)
        unused = [n for n in names if n not in event_names(expr)]
        if unused:
            raise ValueError(f"event {unused[0]!r} is not used in the top expression {self.top!r}")
        object.__setattr__(self, "expr", expr)

    # --- construction -------------------------------------------------------------------

    @classmethod
    def from_mapping(cls, data: Any, *, file: str | Path | None = None,
                     key: str = "fault_tree") -> FaultTree:
        """Build from the ``fault_tree`` section of a config; ConfigError names file and key."""
        tree = parse(_TreeSpec, data, file=file, key=key)
        events = []
        for name, ev in tree.events.items():
            if not _IDENT.fullmatch(name):
                raise ConfigError(file, f"{key}.events.{name}",
                                  "event names must be identifiers (letters, digits, _)")
            try:
                prob = FuzzyProbability(*ev.probability)
            except ValueError as exc:
                raise ConfigError(file, f"{key}.events.{name}.probability", str(exc)) from None
            events.append(BasicEvent(name, ev.label or name, prob))
        try:
            expr = parse_expression(tree.top, tree.events)
        except ExpressionError as exc:
            raise ConfigError(file, f"{key}.top", str(exc)) from None
        used = set(event_names(expr))
        for name in tree.events:
            if name not in used:
                raise ConfigError(file, f"{key}.events.{name}",
                                  f"declared but not used in {key}.top {tree.top!r}")
        return cls(tree.top, tuple(events), tree.label)

    def with_events(self, replace: Mapping[str, FuzzyProbability]) -> FaultTree:
        """The same tree with some events' probabilities replaced (e.g. from evidence)."""
        known = self.probabilities
        for name, prob in replace.items():
            if name not in known:
                raise KeyError(f"unknown event {name!r} (events: {', '.join(known)})")
            if not isinstance(prob, FuzzyProbability):
                raise TypeError(f"event {name!r}: expected a FuzzyProbability, got {prob!r}")
        events = tuple(BasicEvent(e.name, e.label, replace.get(e.name, e.probability))
                       for e in self.events)
        return FaultTree(self.top, events, self.label)

    # --- queries ------------------------------------------------------------------------

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(e.name for e in self.events)

    @property
    def probabilities(self) -> dict[str, FuzzyProbability]:
        return {e.name: e.probability for e in self.events}

    @property
    def labels(self) -> dict[str, str]:
        return {e.name: e.label for e in self.events}

    def top_event(self) -> FuzzyProbability:
        """P_A as a trapezoid: exact at the support and the core (Eq. 30)."""
        return corner_trapezoid(self.expr, self.probabilities)

    def top_alpha_cuts(self, alpha: Any) -> tuple[np.ndarray, np.ndarray]:
        return alpha_cuts(self.expr, self.probabilities, alpha)

    def top_membership(self, p_grid: Any) -> np.ndarray:
        """Exact membership of P_A (the trapezoid's sides are curves in truth)."""
        return exact_membership(self.expr, self.probabilities, p_grid)

    @property
    def kernel(self) -> ImportanceKernel:
        """The top expression compiled for importance over the events in declaration order
        (``rtcore.fuzzy.compiled.ImportanceKernel``, cached by the expression's text and the names)."""
        from rtcore.fuzzy.compiled import importance_kernel  # it imports this module

        return importance_kernel(self.top, self.names)

    def importance(self) -> dict[str, float]:
        """V(P_Ai, P_A) per event (Eqs. 37-39), in declaration order; by the compiled kernel,
        equal bit for bit to the module's ``importance`` (the alpha-cut reference)."""
        return dict(zip(self.names, self.kernel.importance([e.probability.corners for e in self.events])))

    def ranking(self, rel_tol: float = TIE_REL_TOL) -> list[list[str]]:
        """Events by importance, most important first; ties share a group."""
        return rank(self.importance(), rel_tol=rel_tol)


