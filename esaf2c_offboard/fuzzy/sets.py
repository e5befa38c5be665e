"""Interval type-2 trapezoidal fuzzy sets, eqs. (3)-(4), and the N/Z/P partition of one input.

Inputs are dimensionless numbers on the universe of discourse (the controller feeds
e in m and edot in m/s, clamped to the universe).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: which side of a set extends to infinity: a left shoulder (N) is 1 for every x left of its
#: plateau, a right shoulder (P) likewise to the right; "none" is the bounded trapezoid of eqs. (3)-(4).
SIDES = ("none", "left", "right")


def _trapezoid(x: float, m: float, half_width: float, plateau: float, height: float, side: str) -> float:
    """One trapezoid of eq. (3)/(4): zero outside ``m +- half_width``, ``height`` on ``m +- plateau``."""
    dx = x - m
    if side == "left" and dx <= 0.0:
        return height
    if side == "right" and dx >= 0.0:
        return height
    adx = abs(dx)
    if adx >= half_width:
        return 0.0
    if adx <= plateau:
        return height
    return height * (half_width - adx) / (half_width - plateau)


@dataclass(frozen=True)
class IT2Trapezoid:
    """An interval type-2 trapezoidal set, eqs. (3)-(4).

    Eq. (3) is the LOWER membership function (height ``w``, half-width ``a``, plateau
    half-width ``c``) and eq. (4) the UPPER one (height 1, half-width ``b``, plateau ``d``),
    despite the paper's typesetting; ``a <= b``, ``c <= d`` and ``0 < w <= 1`` make
    lower <= upper everywhere. The paper's simplification is ``a = b, c = 0, w = 1``
    (:meth:`simplified`). A type-1 set is the degenerate case ``a = b, c = d, w = 1``
    (:meth:`type1`). ``side`` turns the set into a left (N) or right (P) shoulder.
    At the corner points we take the continuous value (the paper's case split is
    half-open, which only matters on a set of measure zero).
    """

    m: float
    a: float
    b: float
    c: float = 0.0
    d: float = 0.0
    w: float = 1.0
    side: str = "none"

    def __post_init__(self) -> None:
        for name in ("m", "a", "b", "c", "d", "w"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"IT2Trapezoid parameter {name} must be a finite number, got {value!r}")
        if self.side not in SIDES:
            raise ValueError(f"IT2Trapezoid parameter side must be one of {SIDES}, got {self.side!r}")
        if self.c < 0.0:
            raise ValueError(f"IT2Trapezoid parameter c (lower plateau) must be >= 0, got {self.c}")
        if self.a <= self.c:
            raise ValueError(f"IT2Trapezoid parameter a (lower half-width) must be > c = {self.c}, got {self.a}")
        if self.b <= self.d:
            raise ValueError(f"IT2Trapezoid parameter b (upper half-width) must be > d = {self.d}, got {self.b}")
        if self.a > self.b:
            raise ValueError(f"IT2Trapezoid parameter a (lower half-width) must be <= b = {self.b}, got {self.a}")
        if self.c > self.d:
            raise ValueError(f"IT2Trapezoid parameter c (lower plateau) must be <= d = {self.d}, got {self.c}")
        if not 0.0 < self.w <= 1.0:
            raise ValueError(f"IT2Trapezoid parameter w (lower height) must be in (0, 1], got {self.w}")

    @classmethod
    def simplified(cls, m: float, b: float, d: float, side: str = "none", c: float = 0.0) -> IT2Trapezoid:
        """The paper's simplified set (a = b, w = 1; c = 0 in the paper, a triangular lower MF) under a
        trapezoidal upper MF; ``c`` > 0 gives the lower MF a plateau, narrowing the footprint."""
        return cls(m=m, a=b, b=b, c=c, d=d, w=1.0, side=side)

    @classmethod
    def type1(cls, m: float, b: float, d: float, side: str = "none") -> IT2Trapezoid:
        """A type-1 trapezoid as the degenerate IT2 set with lower = upper (a = b, c = d, w = 1)."""
        return cls(m=m, a=b, b=b, c=d, d=d, w=1.0, side=side)

    @property
    def is_type1(self) -> bool:
        """True when lower and upper membership functions coincide."""
        return self.a == self.b and self.c == self.d and self.w == 1.0

    def lower(self, x: float) -> float:
        """Lower membership degree, eq. (3)."""
        return _trapezoid(x, self.m, self.a, self.c, self.w, self.side)

    def upper(self, x: float) -> float:
        """Upper membership degree, eq. (4)."""
        return _trapezoid(x, self.m, self.b, self.d, 1.0, self.side)

    def membership(self, x: float) -> tuple[float, float]:
        """The membership interval ``(lower, upper)`` at ``x``."""
        if not math.isfinite(x):
            raise ValueError(f"membership input must be finite, got {x!r}")
        return self.lower(x), self.upper(x)


@dataclass(frozen=True)
class Partition:
    """The three sets N, Z, P of one input over the universe ``[-universe, universe]``.

    N is a left shoulder centred at ``-universe``, Z a set centred at 0, P a right
    shoulder at ``+universe``, all with the same half-width and plateaus, as in the
    paper's Fig. 3 with its simplification a = b, w = 1. The footprint of uncertainty lies
    between the upper plateau ``plateau`` (d) and the lower one ``lower_plateau`` (c; the paper's
    0, a triangle): both are tunable, so a study can ask what a tuned footprint buys over type-1
    (c = d). ``type1`` makes lower = upper (the upper MF's shape) for the T1-FSMC comparison.
    """

    universe: float = 5.0
    half_width: float = 5.0
    plateau: float = 1.0
    type1: bool = False
    lower_plateau: float = 0.0

    def __post_init__(self) -> None:
        for name in ("universe", "half_width", "plateau", "lower_plateau"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"Partition parameter {name} must be a finite number, got {value!r}")
        if self.universe <= 0.0:
            raise ValueError(f"Partition parameter universe must be > 0, got {self.universe}")
        if self.plateau < 0.0:
            raise ValueError(f"Partition parameter plateau must be >= 0, got {self.plateau}")
        if not 0.0 <= self.lower_plateau <= self.plateau:
            raise ValueError(f"Partition parameter lower_plateau must be in [0, plateau = {self.plateau}], "
                             f"got {self.lower_plateau}")
        if self.half_width <= self.plateau:
            raise ValueError(f"Partition parameter half_width must be > plateau = {self.plateau}, "
                             f"got {self.half_width}")
        if self.half_width <= 0.5 * self.universe:
            raise ValueError(f"Partition parameter half_width must be > universe / 2 = {0.5 * self.universe} "
                             f"so that some rule fires everywhere, got {self.half_width}")

    def sets(self) -> tuple[IT2Trapezoid, IT2Trapezoid, IT2Trapezoid]:
        """The sets (N, Z, P)."""
        u, b, d = float(self.universe), float(self.half_width), float(self.plateau)
        if self.type1:
            make = IT2Trapezoid.type1
            return make(-u, b, d, "left"), make(0.0, b, d), make(u, b, d, "right")
        c = float(self.lower_plateau)
        make = IT2Trapezoid.simplified
        return make(-u, b, d, "left", c), make(0.0, b, d, c=c), make(u, b, d, "right", c)

    def clamp(self, x: float) -> float:
        """``x`` clamped to the universe of discourse."""
        u = self.universe
        return -u if x < -u else (u if x > u else x)
