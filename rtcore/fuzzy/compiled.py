"""A fault tree's importance (Eqs. 37-39) compiled once, exact, on Python floats.

``rtcore.fuzzy.tree.importance`` builds every trapezoid of Eq. 38 from numpy alpha-cuts at
alpha 0 and 1: some hundred numpy calls on two-element arrays per tree, about 0.5 ms for the
paper's tree and 1-3 ms in the cycle that needs it, when its caches are cold. The supervisor
ranks the events in the cycle of the alarm, on the control thread; ``ImportanceKernel`` does
the same float operations in the same order, generated once per expression as straight-line
Python (no numpy, no per-gate call), and gives the same values bit for bit: IEEE arithmetic
rounds a float64 array element and a Python float alike. ``tree.importance`` stays the
reference that ``tests/test_fuzzy.py`` holds it to.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Mapping, Sequence

from rtcore.fuzzy.numbers import _ROUNDING_SLACK, FuzzyProbability
from rtcore.fuzzy.tree import (
    EventRef,
    Expr,
    GateKind,
    Not,
    Polarity,
    _refs,
    corner_trapezoid,
    event_names,
    importance,
    parse_expression,
    polarity,
    to_text,
)


class ImportanceKernel:
    """Eqs. 37-39 for one expression: the values of ``tree.importance``, bit for bit.

    The generated code (``source``) does, on Python floats, what the reference does on numpy
    arrays, in the same order:

    - each event's cut ends ``qL + a (pL - qL)`` and ``qR - a (qR - pR)`` at a = 0 and 1, as
      ``FuzzyProbability.alpha_cut`` computes them;
    - the top event's corners lo(0), lo(1), hi(1), hi(0): the probability of the expression
      (gate by gate as ``tree._gate_probability``, Shannon-expanded on repeated events as
      ``tree.probability``) at the matching ends, an event of mixed polarity enumerated over
      both (the min resp. max over the vertices, as ``tree.alpha_cuts``);
    - the corners repaired as ``numbers._from_ordered`` does; V summed by ``sum`` over the
      corners as ``numbers.v_index``; P_Ai with event i's corners all 0 (``numbers.ZERO``).
    """

    def __init__(self, expr: Expr, names: Sequence[str] | None = None):
        self.expr = expr
        # The order of every per-event sequence: ``names`` (each event of the expression once),
        # else the order of first appearance.
        self.names = tuple(names) if names is not None else event_names(expr)
        if sorted(self.names) != sorted(event_names(expr)):
            raise ValueError(f"names {list(self.names)} are not the events of {to_text(expr)!r}")
        n = len(self.names)
        pol = polarity(expr)
        args = [f"p{i}" for i in range(n)]
        lines = [f"def trapezoid({', '.join(args)}):"]
        # Event i's cut ends: lo(0), lo(1), hi(1), hi(0) as a{i}, b{i}, c{i}, d{i}.
        for i in range(n):
            lines.append(f"    qL, pL, pR, qR = p{i}")
            lines.append(f"    a{i}, b{i}, c{i}, d{i} = (qL + 0.0 * (pL - qL), qL + 1.0 * (pL - qL), "
                         f"qR - 1.0 * (qR - pR), qR - 0.0 * (qR - pR))")
        mixed = [i for i, name in enumerate(self.names) if pol[name] is Polarity.MIXED]
        # (corner, alpha's lo end, alpha's hi end, lo or hi side, extremum over the vertices)
        for k, (lo_end, hi_end, side, pick) in enumerate((("a", "d", "lo", "min"), ("b", "c", "lo", "min"),
                                                           ("b", "c", "hi", "max"), ("a", "d", "hi", "max"))):
            def end(i, lo_end=lo_end, hi_end=hi_end, side=side):
                increasing = pol[self.names[i]] is Polarity.INCREASING
                return f"{lo_end if increasing == (side == 'lo') else hi_end}{i}"
            variants = []
            for choice in itertools.product((0, 1), repeat=len(mixed)):
                var = {name: end(i) for i, name in enumerate(self.names)}
                for i, c in zip(mixed, choice):
                    var[self.names[i]] = f"{lo_end if c == 0 else hi_end}{i}"
                variants.append(probability_source(expr, var))
            value = variants[0] if len(variants) == 1 else f"{pick}({', '.join(variants)})"
            lines.append(f"    x{k} = {value}")
        lines.append("    return _repaired(x0, x1, x2, x3)")
        # V(P_Ai, P_A) = sum over corners of (P_A - P_Ai), P_Ai with event i's corners all 0.
        lines.append(f"def importance({', '.join(args)}):")
        lines.append(f"    t0, t1, t2, t3 = trapezoid({', '.join(args)})")
        for i in range(n):
            zeroed = ", ".join("_ZERO4" if j == i else a for j, a in enumerate(args))
            lines.append(f"    u0, u1, u2, u3 = trapezoid({zeroed})")
            # sum() of the four differences, as v_index: the builtin's own float summation.
            lines.append(f"    v{i} = sum((t0 - u0, t1 - u1, t2 - u2, t3 - u3))")
        lines.append(f"    return [{', '.join(f'v{i}' for i in range(n))}]")
        self.source = "\n".join(lines) + "\n"
        scope = {"_repaired": _repaired, "_ZERO4": (0.0, 0.0, 0.0, 0.0)}
        try:
            # Our own generated text over p0, p1, ... and a0 .. d<n> (event names never reach it).
            exec(compile(self.source, "<fault tree importance>", "exec"), scope)  # noqa: S102
        except (SyntaxError, RecursionError, MemoryError):
            # Nested deeper than Python's parser takes (some 200 parentheses): the reference.
            self.compiled = False
            self._trapezoid, self._importance = self._reference_trapezoid, self._reference_importance
        else:
            self.compiled = True
            self._trapezoid, self._importance = scope["trapezoid"], scope["importance"]

    def _events(self, corners) -> dict:
        return {n: FuzzyProbability(*c) for n, c in zip(self.names, corners)}

    def _reference_trapezoid(self, *corners):
        return corner_trapezoid(self.expr, self._events(corners)).corners

    def _reference_importance(self, *corners):
        values = importance(self.expr, self._events(corners))
        return [values[n] for n in self.names]

    def trapezoid(self, corners: Sequence[Sequence[float]]) -> tuple[float, float, float, float]:
        """The top event's corners (``corner_trapezoid``) from each event's (qL, pL, pR, qR),
        in ``names`` order."""
        return self._trapezoid(*corners)

    def importance(self, corners: Sequence[Sequence[float]]) -> list[float]:
        """V(P_Ai, P_A) per event (``importance``) from each event's (qL, pL, pR, qR), both in
        ``names`` order."""
        return self._importance(*corners)


def _repaired(c0: float, c1: float, c2: float, c3: float) -> tuple[float, float, float, float]:
    """``numbers._from_ordered`` on four floats: rounding repaired, anything larger raised."""
    if 0.0 <= c0 <= c1 <= c2 <= c3 <= 1.0:        # the usual case: nothing to repair
        return c0, c1, c2, c3
    slack = max(0.0, -min(c0, c1, c2, c3), max(c0, c1, c2, c3) - 1.0, c0 - c1, c1 - c2, c2 - c3)
    if slack > _ROUNDING_SLACK:
        raise ArithmeticError(f"computed corners {[c0, c1, c2, c3]} are not a fuzzy probability")
    c0 = min(max(c0, 0.0), 1.0)
    c1 = max(c0, min(max(c1, 0.0), 1.0))
    c2 = max(c1, min(max(c2, 0.0), 1.0))
    c3 = max(c2, min(max(c3, 0.0), 1.0))
    return c0, c1, c2, c3


def probability_source(expr: Expr, var: Mapping[str, str]) -> str:
    """Python source of ``probability(expr, values)`` with each event's value the variable
    ``var[name]``: the same operations in the same order (gate by gate as
    ``_gate_probability``; Shannon-expanded on repeated events, bit 0 before bit 1)."""
    counts: dict[str, int] = {}
    for ref in _refs(expr):
        counts[ref.name] = counts.get(ref.name, 0) + 1
    repeated = [n for n, c in counts.items() if c > 1]
    if not repeated:
        return _gate_source(expr, var)
    terms = []
    for bits in itertools.product((0.0, 1.0), repeat=len(repeated)):
        weight = "1.0" + "".join(f" * {var[n]}" if bit else f" * (1.0 - {var[n]})"
                                 for n, bit in zip(repeated, bits))
        fixed = {**var, **{n: repr(bit) for n, bit in zip(repeated, bits)}}
        terms.append(f"({weight}) * ({_gate_source(expr, fixed)})")
    return "0.0 + " + " + ".join(terms)


def _gate_source(expr: Expr, var: Mapping[str, str]) -> str:
    if isinstance(expr, EventRef):
        return var[expr.name]
    if isinstance(expr, Not):
        return f"(1.0 - {_gate_source(expr.operand, var)})"
    parts = [_gate_source(c, var) for c in expr.operands]
    if expr.kind is GateKind.AND:
        return "(" + " * ".join(parts) + ")"          # left to right, as out = out * x
    return "(1.0 - " + " * ".join(f"(1.0 - {p})" for p in parts) + ")"


@functools.lru_cache(maxsize=64)
def importance_kernel(top: str, names: tuple[str, ...]) -> ImportanceKernel:
    """The compiled kernel of a top-event expression over ``names`` (cached by both)."""
    return ImportanceKernel(parse_expression(top), names)
