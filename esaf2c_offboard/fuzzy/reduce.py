"""Centre-of-sets type reduction, eqs. (8)-(10): EIASC (default), KM, EKM and an exhaustive reference.

Given M rules with firing intervals ``[f_lower_i, f_upper_i]`` and consequent intervals
``[y_left_i, y_right_i]``, ``y_l`` is the smallest and ``y_r`` the largest weighted
average reachable with weights inside the firing intervals (eqs. 9-10). Units are those
of the consequents (m/s for the controllers). The ``*_sorted`` functions are the scalar
fast path (plain floats, consequents already sorted ascending, inputs already validated);
:func:`type_reduce` is the checked public entry.
"""

from __future__ import annotations

import math
import operator
import sys
from collections.abc import Callable, Sequence
from itertools import chain

import numpy as np

Floats = Sequence[float]
_TINY = sys.float_info.min
#: firings below this fraction of the largest one count as zero in :func:`type_reduce`.
REL_TINY = 1e-12


def _eiasc_left(order: Sequence[int], y: Floats, dw: Floats, a: float, b: float) -> float:
    """``y_l`` by EIASC (Wu & Nie 2011), eq. (9), visiting the rules in ``order`` (indices by ascending ``y``).

    ``dw = f_upper - f_lower``; ``a = sum(y * f_lower)`` and ``b = sum(f_lower)`` over all
    rules (the L = 0 start). Rules 1..L take the upper firing, the rest the lower one; L grows
    until the average stops falling. A zero denominator (no lower firing and no upper firing
    yet) just continues, so all-zero lower firings work. Sorting indices instead of
    ``(y, dw)`` rows saves building the tuples (about 0.2 us a side at M = 9).
    """
    i = order[0]
    it = iter(order)
    next(it)
    for j in it:
        a += y[i] * dw[i]
        b += dw[i]
        if b > 0.0:
            yl = a / b
            if yl <= y[j]:
                return yl
        i = j
    return (a + y[i] * dw[i]) / (b + dw[i]) if b <= 0.0 else a / b


def _eiasc_right(order: Sequence[int], y: Floats, dw: Floats, a: float, b: float) -> float:
    """``y_r`` by EIASC, eq. (10), ``order`` as in :func:`_eiasc_left`; rules R+1..M take the upper firing.

    ``a`` and ``b`` are the same sums as there (the R = M start).
    """
    i = order[-1]
    it = reversed(order)
    next(it)
    for j in it:
        a += y[i] * dw[i]
        b += dw[i]
        if b > 0.0:
            yr = a / b
            if yr >= y[j]:
                return yr
        i = j
    return (a + y[i] * dw[i]) / (b + dw[i]) if b <= 0.0 else a / b


def eiasc_left_rows(rows: Sequence[tuple[float, float]], a: float, b: float) -> float:
    """``y_l`` by EIASC, eq. (9), of rows ``(y, f_upper - f_lower)`` sorted by y; ``a``, ``b`` as in ``_eiasc_left``."""
    return _eiasc_left(range(len(rows)), [r[0] for r in rows], [r[1] for r in rows], a, b)


def eiasc_right_rows(rows: Sequence[tuple[float, float]], a: float, b: float) -> float:
    """``y_r`` by EIASC, eq. (10), of rows ``(y, f_upper - f_lower)`` sorted by y; ``a``, ``b`` as in the left."""
    return _eiasc_right(range(len(rows)), [r[0] for r in rows], [r[1] for r in rows], a, b)


def eiasc(f_lower: Sequence[float], f_upper: Sequence[float], y_left: Sequence[float],
          y_right: Sequence[float]) -> tuple[float, float]:
    """Unchecked EIASC ``(y_l, y_r)`` of validated lists or tuples in any order, eqs. (9)-(10); the scalar fast path."""
    dw = list(map(operator.sub, f_upper, f_lower))
    b = sum(f_lower)
    rules = range(len(dw))
    a_left = sum(map(operator.mul, y_left, f_lower))
    a_right = sum(map(operator.mul, y_right, f_lower))
    return (_eiasc_left(sorted(rules, key=y_left.__getitem__), y_left, dw, a_left, b),
            _eiasc_right(sorted(rules, key=y_right.__getitem__), y_right, dw, a_right, b))


def eiasc_left_sorted(y: Floats, fl: Floats, fu: Floats) -> float:
    """``y_l`` by EIASC for ``y`` sorted ascending, eq. (9)."""
    return _eiasc_left(range(len(y)), y, list(map(operator.sub, fu, fl)), sum(map(operator.mul, y, fl)), sum(fl))


def eiasc_right_sorted(y: Floats, fl: Floats, fu: Floats) -> float:
    """``y_r`` by EIASC for ``y`` sorted ascending, eq. (10)."""
    return _eiasc_right(range(len(y)), y, list(map(operator.sub, fu, fl)), sum(map(operator.mul, y, fl)), sum(fl))


def _switch_value(y: Floats, w_first: Floats, w_rest: Floats, k: int) -> tuple[float, float]:
    """Numerator and denominator with weights ``w_first`` on rules ``< k`` and ``w_rest`` on the others."""
    a = 0.0
    b = 0.0
    for i in range(len(y)):
        w = w_first[i] if i < k else w_rest[i]
        a += y[i] * w
        b += w
    return a, b


def exhaustive_left_sorted(y: Floats, fl: Floats, fu: Floats) -> float:
    """Reference ``y_l``: the minimum of eq. (9) over every switch point L = 0..M with a positive denominator."""
    best = math.inf
    for k in range(len(y) + 1):
        a, b = _switch_value(y, fu, fl, k)
        if b > 0.0:
            best = min(best, a / b)
    return best


def exhaustive_right_sorted(y: Floats, fl: Floats, fu: Floats) -> float:
    """Reference ``y_r``: the maximum of eq. (10) over every switch point R = 0..M with a positive denominator."""
    best = -math.inf
    for k in range(len(y) + 1):
        a, b = _switch_value(y, fl, fu, k)
        if b > 0.0:
            best = max(best, a / b)
    return best


def _first_valid_left(fl: Floats, fu: Floats) -> int:
    """Smallest switch point whose eq. (9) denominator is positive."""
    if sum(fl) > 0.0:
        return 0
    return next(i for i, f in enumerate(fu) if f > 0.0) + 1


def _last_valid_right(fl: Floats, fu: Floats) -> int:
    """Largest switch point whose eq. (10) denominator is positive."""
    n = len(fl)
    if sum(fl) > 0.0:
        return n
    return max(i for i, f in enumerate(fu) if f > 0.0)


def _shift(y: Floats, w_first: Floats, w_rest: Floats, a: float, b: float, k: int,
           k_new: int) -> tuple[float, float]:
    """Sums for switch point ``k_new`` from those for ``k``, incrementally (EKM), or from scratch on cancellation."""
    s = 1.0 if k_new > k else -1.0
    b_old = b
    for i in range(min(k, k_new), max(k, k_new)):
        dw = w_first[i] - w_rest[i]
        a += s * y[i] * dw
        b += s * dw
    if b <= _CANCEL * b_old:
        return _switch_value(y, w_first, w_rest, k_new)
    return a, b


def _km(y: Floats, w_first: Floats, w_rest: Floats, left: bool, k: int | None, incremental: bool) -> float:
    """KM (``k`` None: start from the mid firings) or EKM (start at switch point ``k``, incremental sums).

    The switch point is the number of consequents below the current value; a consequent
    equal to the value (a tie, often made by rounding) is tried on both sides and the better
    side kept, so KM cannot stall on a tie that is not the optimum. EKM's incremental sums only
    choose the switch point: the value returned is recomputed from scratch there, because the
    rounding of a large firing that was added and removed again can exceed 1e-9 of a small
    remaining denominator (e.g. firings 1 and 1e-6), which the per-step cancellation check misses.
    """
    n = len(y)
    k_min = _first_valid_left(w_rest, w_first) if left else 0
    k_max = n if left else _last_valid_right(w_first, w_rest)
    if k is None:
        a = sum(yi * (f + r) for yi, f, r in zip(y, w_first, w_rest))
        b = sum(f + r for f, r in zip(w_first, w_rest))
        k = -1
    else:
        k = max(k_min, min(k_max, k))
        a, b = _switch_value(y, w_first, w_rest, k)
    value = a / b
    for _ in range(2 * n + 4):
        below = sum(1 for v in y if v < value)
        upto = below + sum(1 for v in y if v == value)
        options = []
        for cand in sorted({max(k_min, min(k_max, below)), max(k_min, min(k_max, upto))}):
            if incremental and k >= 0:
                ca, cb = _shift(y, w_first, w_rest, a, b, k, cand)
            else:
                ca, cb = _switch_value(y, w_first, w_rest, cand)
            options.append((ca / cb, cand, ca, cb))
        best = min(options) if left else max(options)
        if best[1] == k:
            break
        value, k, a, b = best
    if incremental:
        a, b = _switch_value(y, w_first, w_rest, k)
        value = a / b
    return value


def km_left_sorted(y: Floats, fl: Floats, fu: Floats) -> float:
    """``y_l`` by the Karnik-Mendel iteration, eq. (9), for ``y`` sorted ascending."""
    return _km(y, fu, fl, True, None, False)


def km_right_sorted(y: Floats, fl: Floats, fu: Floats) -> float:
    """``y_r`` by the Karnik-Mendel iteration, eq. (10), for ``y`` sorted ascending."""
    return _km(y, fl, fu, False, None, False)


#: EKM recomputes its sums from scratch when an incremental update cancels the denominator
#: below this fraction of its previous value (the incremental sums would have lost the digits).
_CANCEL = 1e-6


def ekm_left_sorted(y: Floats, fl: Floats, fu: Floats) -> float:
    """``y_l`` by the enhanced KM algorithm (Wu & Mendel 2009): start at k = M/2.4, update sums incrementally."""
    return _km(y, fu, fl, True, round(len(y) / 2.4), True)


def ekm_right_sorted(y: Floats, fl: Floats, fu: Floats) -> float:
    """``y_r`` by the enhanced KM algorithm: start at k = M/1.7, update sums incrementally."""
    return _km(y, fl, fu, False, round(len(y) / 1.7), True)


SortedReducer = Callable[[Floats, Floats, Floats], float]

#: method name -> (left, right) reducers on sorted consequents.
METHODS: dict[str, tuple[SortedReducer, SortedReducer]] = {
    "eiasc": (eiasc_left_sorted, eiasc_right_sorted),
    "km": (km_left_sorted, km_right_sorted),
    "ekm": (ekm_left_sorted, ekm_right_sorted),
    "exhaustive": (exhaustive_left_sorted, exhaustive_right_sorted),
}


_NAMES = ("f_lower", "f_upper", "y_left", "y_right")
_PLAIN = (list, tuple)


def _as_floats(arrays: tuple[Floats, Floats, Floats, Floats]) -> tuple[Sequence[float], ...]:
    """The four arrays as finite real sequences (lists or tuples), or ValueError naming the array and index.

    Lists and tuples are used as they are (no copy: this is on the measured path), numpy
    arrays become lists; every element must be a real number. Fast path: four plain lists or
    tuples of equal nonzero length whose sums add up to a finite number pass in one check;
    anything else (including a finite input whose sums overflow) gets the full check below.
    """
    fl, fu, yl, yr = arrays
    if type(fl) in _PLAIN and type(fu) in _PLAIN and type(yl) in _PLAIN and type(yr) in _PLAIN:
        try:
            finite = math.isfinite(sum(fl) + sum(fu) + sum(yl) + sum(yr))
        except TypeError:
            finite = False
        if finite and len(fl) == len(fu) == len(yl) == len(yr) != 0:
            return arrays
    return _as_floats_checked(arrays)


def _as_floats_checked(arrays: tuple[Floats, Floats, Floats, Floats]) -> tuple[Sequence[float], ...]:
    """:func:`_as_floats` array by array, converting numpy arrays and iterables; ValueError on the first bad one."""
    out = []
    for name, a in zip(_NAMES, arrays):
        if isinstance(a, np.ndarray):
            a = a.tolist()
        elif not isinstance(a, (list, tuple)):
            try:
                a = list(a)
            except TypeError:
                raise ValueError(f"type_reduce: {name} must be a 1-D sequence of numbers") from None
        try:
            finite = math.isfinite(sum(a))
        except TypeError:
            raise ValueError(f"type_reduce: {name} must be a 1-D sequence of real numbers") from None
        if not finite and not all(map(math.isfinite, a)):
            i = next(i for i, v in enumerate(a) if not math.isfinite(v))
            raise ValueError(f"type_reduce: {name}[{i}] is not finite ({a[i]})")
        out.append(a)
    n = len(out[0])
    if n == 0:
        raise ValueError("type_reduce: needs at least one rule (M >= 1), got empty arrays")
    if not len(out[1]) == len(out[2]) == len(out[3]) == n:
        raise ValueError("type_reduce: arrays must have equal length, got lengths "
                         + ", ".join(f"{name} {len(v)}" for name, v in zip(_NAMES, out)))
    return tuple(out)


def _first_bad(test: Callable[[float, float], bool], xs: Sequence[float], ys: Sequence[float]) -> int:
    """Index of the first pair for which ``test`` holds."""
    return next(i for i, (x, y) in enumerate(zip(xs, ys)) if test(x, y))


def type_reduce(f_lower: Floats, f_upper: Floats, y_left: Floats, y_right: Floats,
                method: str = "eiasc") -> tuple[float, float]:
    """Centre-of-sets type reduction ``[y_l, y_r]``, eqs. (8)-(10).

    Arrays of equal length M >= 1; consequents in any order (sorted inside). Firings must
    satisfy ``0 <= f_lower <= f_upper`` and consequents ``y_left <= y_right`` per rule.
    ``method`` is ``"eiasc"`` (the paper's choice), ``"km"``, ``"ekm"`` or ``"exhaustive"``.
    All upper firings zero is a ValueError: the output is undefined and the caller decides.
    Firings below ``REL_TINY`` (1e-12) times the largest one, or subnormal, count as zero:
    y_l and y_r jump where a firing reaches zero, and below that ratio the floating-point
    sums cannot tell a tiny firing from none, so each method would land on either side.
    """
    if method not in METHODS:
        raise ValueError(f"type_reduce: unknown method {method!r}; valid: {sorted(METHODS)}")
    fl, fu, yl, yr = _as_floats((f_lower, f_upper, y_left, y_right))
    if min(fl) < 0.0:
        i = list(fl).index(min(fl))
        raise ValueError(f"type_reduce: f_lower[{i}] = {fl[i]} is negative")
    if any(map(operator.gt, fl, fu)):
        i = _first_bad(operator.gt, fl, fu)
        raise ValueError(f"type_reduce: f_lower[{i}] = {fl[i]} > f_upper[{i}] = {fu[i]}")
    if any(map(operator.gt, yl, yr)):
        i = _first_bad(operator.gt, yl, yr)
        raise ValueError(f"type_reduce: y_left[{i}] = {yl[i]} > y_right[{i}] = {yr[i]}")
    top = max(fu)
    if top <= 0.0:
        raise ValueError("type_reduce: all firings are zero, the output is undefined")
    tiny = max(_TINY, REL_TINY * top)
    if min(filter(None, chain(fl, fu))) < tiny:
        fl = [0.0 if v < tiny else v for v in fl]
        fu = [0.0 if v < tiny else v for v in fu]
    if method == "eiasc":
        return eiasc(fl, fu, yl, yr)
    left, right = METHODS[method]
    rows_l = sorted(zip(yl, fl, fu))
    rows_r = sorted(zip(yr, fl, fu))
    return (left([r[0] for r in rows_l], [r[1] for r in rows_l], [r[2] for r in rows_l]),
            right([r[0] for r in rows_r], [r[1] for r in rows_r], [r[2] for r in rows_r]))
