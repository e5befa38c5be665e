"""The 9-rule TSK rule base of Table 1 over (e, edot), firing intervals (eqs. 6-7), and one whole evaluation.

Rule i = 3 * row(e) + row(edot) with rows N, Z, P, so r1 = (N, N), r2 = (N, Z), ... r9 = (P, P)
as in Table 1. Each rule has the interval consequent ``[v_l, v_r]`` with
``v_l = v0l + v1l e + v2l edot`` and ``v_r`` likewise; the 54 parameters are stored rule by
rule as ``(v0l, v1l, v2l, v0r, v1r, v2r)``. Scalar path: plain floats, no numpy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from .reduce import eiasc
from .sets import Partition

N_RULES = 9
N_PARAMS = 6 * N_RULES
#: labels of the rules in Table 1 order, (e set, edot set).
RULE_LABELS = tuple((a, b) for a in "NZP" for b in "NZP")
T_NORMS = ("product", "min")


def _shape(adx: float, half_width: float, plateau: float) -> float:
    """Symmetric unit-height trapezoid at distance ``adx`` >= 0 from its centre."""
    if adx <= plateau:
        return 1.0
    if adx >= half_width:
        return 0.0
    return (half_width - adx) / (half_width - plateau)


@dataclass(frozen=True)
class RuleBase:
    """Antecedents of the 9-rule base: the same N/Z/P partition on e and on edot, and the t-norm.

    The paper's text says the firing interval uses the minimum t-norm but its eq. (7) is
    the product; we default to the product (eq. 7, smooth in the inputs, which the
    gradient law assumes) and keep ``"min"`` as an option.
    """

    partition: Partition = field(default_factory=Partition)
    t_norm: str = "product"

    def __post_init__(self) -> None:
        if self.t_norm not in T_NORMS:
            raise ValueError(f"RuleBase parameter t_norm must be one of {T_NORMS}, got {self.t_norm!r}")

    def memberships(self, x: float) -> tuple[float, float, float, float, float, float]:
        """``(lower N, lower Z, lower P, upper N, upper Z, upper P)`` at ``x`` clamped to the universe, eqs. (3)-(4)."""
        p = self.partition
        u = p.universe
        x = -u if x < -u else (u if x > u else x)
        b = p.half_width
        d = p.plateau
        c = d if p.type1 else p.lower_plateau
        dn = x + u
        dp = u - x
        az = -x if x < 0.0 else x
        return (_shape(dn, b, c), _shape(az, b, c), _shape(dp, b, c),
                _shape(dn, b, d), _shape(az, b, d), _shape(dp, b, d))

    def firing(self, e: float, edot: float) -> tuple[list[float], list[float]]:
        """Firing intervals ``(f_lower[9], f_upper[9])`` of Table 1's rules, eq. (7)."""
        le0, le1, le2, ue0, ue1, ue2 = self.memberships(e)
        ld0, ld1, ld2, ud0, ud1, ud2 = self.memberships(edot)
        if self.t_norm == "product":
            fl = [le0 * ld0, le0 * ld1, le0 * ld2, le1 * ld0, le1 * ld1, le1 * ld2, le2 * ld0, le2 * ld1, le2 * ld2]
            fu = [ue0 * ud0, ue0 * ud1, ue0 * ud2, ue1 * ud0, ue1 * ud1, ue1 * ud2, ue2 * ud0, ue2 * ud1, ue2 * ud2]
        else:
            fl = [min(a, b) for a in (le0, le1, le2) for b in (ld0, ld1, ld2)]
            fu = [min(a, b) for a in (ue0, ue1, ue2) for b in (ud0, ud1, ud2)]
        return fl, fu


def consequents(params: Sequence[float], e: float, edot: float) -> tuple[list[float], list[float]]:
    """Rule consequent intervals ``(y_left[9], y_right[9])`` of Table 1, each ordered so left <= right.

    Eq. (29) adapts v_l and v_r with different weights, so a rule's v_l may pass its v_r;
    we take the interval as (min, max) of the two, which is what centre-of-sets needs.
    """
    yl = []
    yr = []
    for k in range(0, N_PARAMS, 6):
        a = params[k] + params[k + 1] * e + params[k + 2] * edot
        b = params[k + 3] + params[k + 4] * e + params[k + 5] * edot
        if a <= b:
            yl.append(a)
            yr.append(b)
        else:
            yl.append(b)
            yr.append(a)
    return yl, yr


def reduce_eiasc(fl: Sequence[float], fu: Sequence[float], yl: Sequence[float],
                 yr: Sequence[float]) -> tuple[float, float]:
    """Unchecked EIASC type reduction (eqs. 9-10) of already validated lists; the scalar fast path."""
    return eiasc(list(fl), list(fu), list(yl), list(yr))


def it2_evaluate(rule_base: RuleBase, params: Sequence[float], e: float, edot: float) -> float:
    """One whole IT2 evaluation: memberships, firing (eq. 7), EIASC (eqs. 9-10), defuzzification (eq. 11).

    Inputs are clamped to the universe before they enter the antecedents and the
    consequents. Raises ValueError for non-finite inputs, a wrong parameter count, or when
    no rule fires (impossible with the shipped shoulder partition).
    """
    if not (math.isfinite(e) and math.isfinite(edot)):
        raise ValueError(f"it2_evaluate: inputs must be finite, got e={e!r}, edot={edot!r}")
    if len(params) != N_PARAMS:
        raise ValueError(f"it2_evaluate: params must hold {N_PARAMS} numbers, got {len(params)}")
    clamp = rule_base.partition.clamp
    e = clamp(e)
    edot = clamp(edot)
    fl, fu = rule_base.firing(e, edot)
    if max(fu) <= 0.0:
        raise ValueError("it2_evaluate: no rule fires")
    yl, yr = consequents(params, e, edot)
    y_l, y_r = reduce_eiasc(fl, fu, yl, yr)
    return 0.5 * (y_l + y_r)
