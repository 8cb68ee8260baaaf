"""Trapezoidal fuzzy probabilities of the paper's Section V (Eqs. 30-36).

Pure maths, no IO. Contents, with the paper's equation numbers:
  ``FuzzyProbability``     P = (qL, pL, pR, qR) on [0, 1] and its membership (Eqs. 31-32)
  ``fuzzy_and/or/not``     corner arithmetic: product, 1 - prod(1 - P), complement (Eqs. 30, 34)
  ``product_membership``   exact membership of a product of two fuzzy probabilities (Eq. 33)
  ``le``, ``fuzzy_min/max`` the order relation (Eq. 35)
  ``v_index``              the difference index V (Eq. 36)

Misprints in the paper, corrected here:
  Eq. 33: the square roots divide by ``dpL_i`` (``dpR_i``); solving the alpha-cut equation
          ``(qL_i + a dpL_i)(qL_j + a dpL_j) = p`` for ``a`` gives ``dpL_i * dpL_j``
          (resp. ``dpR_i * dpR_j``); ``h^R`` also has a stray parenthesis.
  Eq. 34: the right-hand side carries subscript j for the complement of P_i.
  Eq. 36: the last term (qR_i - qR_i) is (qR_j - qR_i).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

CORNERS = ("qL", "pL", "pR", "qR")

# Importance values closer than this are one rank (a tie). Relative, because V scales with
# the probabilities; the absolute floor makes two zeros a tie.
TIE_REL_TOL = 1e-9
TIE_ABS_TOL = 1e-12

# Bisection steps for exact_membership: 2**-60 is below float resolution on [0, 1].
_BISECTION_STEPS = 60

# How far rounding may push computed corners out of [0, 1] or out of order.
_ROUNDING_SLACK = 1e-12


# --------------------------------------------------------------------------------------
# Fuzzy probability (Eqs. 31-32)
# --------------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class FuzzyProbability:
    """Trapezoidal fuzzy probability (qL, pL, pR, qR), 0 <= qL <= pL <= pR <= qR <= 1 (Eq. 31).

    Membership 1 on [pL, pR], linear to 0 at qL and qR (Eq. 32). A zero-width side
    (qL == pL or pR == qR) is a crisp edge; all four equal is a crisp probability.
    """

    qL: float
    pL: float
    pR: float
    qR: float

    def __post_init__(self) -> None:
        for name in CORNERS:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
                # ValueError like every other bad corner, so callers catch one type.
                raise ValueError(f"corner {name} must be a number, got {value!r}")  # noqa: TRY004
            value = float(value)
            if not math.isfinite(value):
                raise ValueError(f"corner {name} must be finite, got {value!r}")
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"corner {name}={value:g} is outside [0, 1]")
            object.__setattr__(self, name, value)
        for lower, upper in itertools.pairwise(CORNERS):
            if getattr(self, upper) < getattr(self, lower):
                raise ValueError(
                    f"corners must be ordered qL <= pL <= pR <= qR, but "
                    f"{upper}={getattr(self, upper):g} < {lower}={getattr(self, lower):g}")

    @classmethod
    def crisp(cls, p: float) -> FuzzyProbability:
        """An ordinary probability as a degenerate trapezoid."""
        return cls(p, p, p, p)

    @classmethod
    def from_corners(cls, corners: Sequence[float]) -> FuzzyProbability:
        if len(corners) != 4:
            raise ValueError(f"expected 4 corners (qL, pL, pR, qR), got {len(corners)}")
        return cls(*corners)

    @property
    def corners(self) -> tuple[float, float, float, float]:
        return (self.qL, self.pL, self.pR, self.qR)

    def membership(self, p: Any) -> np.ndarray:
        """Eq. 32, vectorised; returns an array shaped like ``p``."""
        p = np.asarray(p, dtype=float)
        mu = np.where((p >= self.pL) & (p <= self.pR), 1.0, 0.0)
        if self.pL > self.qL:
            rising = (p > self.qL) & (p < self.pL)
            mu = np.where(rising, (p - self.qL) / (self.pL - self.qL), mu)
        if self.qR > self.pR:
            falling = (p > self.pR) & (p < self.qR)
            mu = np.where(falling, (self.qR - p) / (self.qR - self.pR), mu)
        return mu

    def alpha_cut(self, alpha: Any) -> tuple[Any, Any]:
        """The alpha-cut [lo, hi] = [qL + a (pL - qL), qR - a (qR - pR)]; vectorised in alpha."""
        a = np.asarray(alpha, dtype=float)
        if np.any(~np.isfinite(a)) or np.any((a < 0.0) | (a > 1.0)):
            raise ValueError(f"alpha must lie in [0, 1], got {alpha!r}")
        lo = self.qL + a * (self.pL - self.qL)
        hi = self.qR - a * (self.qR - self.pR)
        if a.ndim == 0:
            return float(lo), float(hi)
        return lo, hi

    def __and__(self, other: FuzzyProbability) -> FuzzyProbability:
        return fuzzy_and(self, other)

    def __or__(self, other: FuzzyProbability) -> FuzzyProbability:
        return fuzzy_or(self, other)

    def __invert__(self) -> FuzzyProbability:
        return fuzzy_not(self)


ZERO = FuzzyProbability.crisp(0.0)


def _from_ordered(corners: Iterable[float]) -> FuzzyProbability:
    """Trapezoid from computed corners that are exact in exact arithmetic.

    The Shannon sum (repeated events) can land a few ulp outside [0, 1] or out of order;
    that is rounding, so it is repaired. Anything larger is a bug and is not hidden.
    """
    c = np.asarray(list(corners), dtype=float)
    slack = max(0.0, -c.min(), c.max() - 1.0, float(np.max(c[:-1] - c[1:], initial=0.0)))
    if slack > _ROUNDING_SLACK:
        raise ArithmeticError(f"computed corners {c.tolist()} are not a fuzzy probability")
    c = np.maximum.accumulate(np.clip(c, 0.0, 1.0))
    return FuzzyProbability(*(float(v) for v in c))


def fuzzy_and(*ps: FuzzyProbability) -> FuzzyProbability:
    """AND of independent events: the product, corner by corner (Eq. 30)."""
    if not ps:
        raise ValueError("fuzzy_and needs at least one operand")
    # Rounding is monotone, so products of ordered corners stay ordered: no repair needed.
    return FuzzyProbability(*np.prod([p.corners for p in ps], axis=0))


def fuzzy_or(*ps: FuzzyProbability) -> FuzzyProbability:
    """OR of independent events: 1 - prod(1 - P), corner by corner (Eqs. 29-30)."""
    if not ps:
        raise ValueError("fuzzy_or needs at least one operand")
    return FuzzyProbability(*(1.0 - np.prod([1.0 - np.asarray(p.corners) for p in ps], axis=0)))


def fuzzy_not(p: FuzzyProbability) -> FuzzyProbability:
    """Complement 1 - P = (1 - qR, 1 - pR, 1 - pL, 1 - qL) (Eq. 34)."""
    return FuzzyProbability(1.0 - p.qR, 1.0 - p.pR, 1.0 - p.pL, 1.0 - p.qL)


def product_membership(pi: FuzzyProbability, pj: FuzzyProbability, p: Any) -> np.ndarray:
    """Exact membership of the product P_i P_j (Eq. 33, denominators corrected).

    Left side, p in (qL_i qL_j, pL_i pL_j), with b = 1 - alpha measured down from the core:
    (pL_i - b dpL_i)(pL_j - b dpL_j) = p, whose root in [0, 1] gives
    mu = 1 - h/2 + sqrt((p - pL_i pL_j) / (dpL_i dpL_j) + (h/2)^2),
    h = (dpL_i pL_j + dpL_j pL_i) / (dpL_i dpL_j). The right side is the mirror image.
    When only one side width is zero the equation is linear; both zero is a crisp edge.
    """
    p = np.asarray(p, dtype=float)
    mu = np.where((p >= pi.pL * pj.pL) & (p <= pi.pR * pj.pR), 1.0, 0.0)

    dli, dlj = pi.pL - pi.qL, pj.pL - pj.qL
    core_lo, support_lo = pi.pL * pj.pL, pi.qL * pj.qL
    rising = (p > support_lo) & (p < core_lo)
    quad, lin = dli * dlj, dli * pj.pL + dlj * pi.pL
    if quad > 0.0:
        h = lin / quad
        root = np.sqrt(np.maximum((p - core_lo) / quad + (h / 2.0) ** 2, 0.0))
        mu = np.where(rising, 1.0 - h / 2.0 + root, mu)
    elif lin > 0.0:
        mu = np.where(rising, 1.0 - (core_lo - p) / lin, mu)

    dri, drj = pi.qR - pi.pR, pj.qR - pj.pR
    core_hi, support_hi = pi.pR * pj.pR, pi.qR * pj.qR
    falling = (p > core_hi) & (p < support_hi)
    quad, lin = dri * drj, dri * pj.pR + drj * pi.pR
    if quad > 0.0:
        h = lin / quad
        root = np.sqrt(np.maximum((p - core_hi) / quad + (h / 2.0) ** 2, 0.0))
        mu = np.where(falling, 1.0 + h / 2.0 - root, mu)
    elif lin > 0.0:
        mu = np.where(falling, 1.0 - (p - core_hi) / lin, mu)
    return np.clip(mu, 0.0, 1.0)


# --------------------------------------------------------------------------------------
# Order relation and difference index (Eqs. 35-36)
# --------------------------------------------------------------------------------------

def fuzzy_min(pi: FuzzyProbability, pj: FuzzyProbability) -> FuzzyProbability:
    """min(P_i, P_j) by the extension principle, as a trapezoid.

    min is monotone, so its alpha-cut is [min(lo_i, lo_j), min(hi_i, hi_j)]. Those are
    linear in alpha unless two sides cross; the corner-wise trapezoid is exact at alpha 0
    and 1 and everywhere when the sides do not cross (in particular whenever le() holds
    one way or the other).
    """
    return FuzzyProbability(*np.minimum(pi.corners, pj.corners))


def fuzzy_max(pi: FuzzyProbability, pj: FuzzyProbability) -> FuzzyProbability:
    """max(P_i, P_j) by the extension principle, as a trapezoid (see ``fuzzy_min``)."""
    return FuzzyProbability(*np.maximum(pi.corners, pj.corners))


def le(pi: FuzzyProbability, pj: FuzzyProbability) -> bool:
    """P_i <= P_j (Eq. 35): min(P_i, P_j) = P_i, equivalently max(P_i, P_j) = P_j.

    Both hold exactly when every alpha-cut endpoint of P_i is <= that of P_j; the endpoints
    are linear in alpha, so checking alpha = 0 and 1, i.e. the four corners, suffices.
    """
    return all(a <= b for a, b in zip(pi.corners, pj.corners))


def v_index(pi: FuzzyProbability, pj: FuzzyProbability) -> float:
    """V(P_i, P_j) = sum over corners of (P_j - P_i) (Eq. 36, last term corrected).

    Non-negative when P_i <= P_j; antisymmetric; zero for equal arguments.
    """
    return float(sum(b - a for a, b in zip(pi.corners, pj.corners)))




