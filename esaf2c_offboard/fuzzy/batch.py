"""Vectorised IT2 evaluation for a batch of N systems at once, arrays of shape (N, M); for the Monte Carlo study.

Same equations as the scalar path (eqs. 3-4, 7, 9-11). Type reduction evaluates eq. (9)/(10)
at every switch point with cumulative sums and takes the min/max: the exact optimum that
EIASC finds by its early stop, without a data-dependent loop, so it vectorises.
"""

from __future__ import annotations

import numpy as np

from .reduce import REL_TINY
from .rules import N_PARAMS, RuleBase


def _shape(adx: np.ndarray, half_width: float, plateau: float) -> np.ndarray:
    """Symmetric unit-height trapezoid at distance ``adx`` >= 0, elementwise."""
    return np.clip((half_width - adx) / (half_width - plateau), 0.0, 1.0)


def batch_memberships(rule_base: RuleBase, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper memberships of (N, Z, P), each of shape (N, 3), at ``x`` (N,) clamped to the universe."""
    p = rule_base.partition
    u = p.universe
    x = np.clip(x, -u, u)
    b = p.half_width
    d = p.plateau
    c = d if p.type1 else 0.0
    dist = np.stack([x + u, np.abs(x), u - x], axis=1)
    return _shape(dist, b, c), _shape(dist, b, d)


def batch_firing(rule_base: RuleBase, e: np.ndarray, edot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Firing intervals ``(f_lower, f_upper)`` of shape (N, 9) in Table 1 order, eq. (7)."""
    le, ue = batch_memberships(rule_base, e)
    ld, ud = batch_memberships(rule_base, edot)
    n = e.shape[0]
    if rule_base.t_norm == "product":
        fl = (le[:, :, None] * ld[:, None, :]).reshape(n, 9)
        fu = (ue[:, :, None] * ud[:, None, :]).reshape(n, 9)
    else:
        fl = np.minimum(le[:, :, None], ld[:, None, :]).reshape(n, 9)
        fu = np.minimum(ue[:, :, None], ud[:, None, :]).reshape(n, 9)
    return fl, fu


def batch_consequents(params: np.ndarray, e: np.ndarray, edot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ordered consequent intervals ``(y_left, y_right)`` of shape (N, 9) from ``params`` of shape (N, 54)."""
    p = params.reshape(-1, 9, 6)
    a = p[:, :, 0] + p[:, :, 1] * e[:, None] + p[:, :, 2] * edot[:, None]
    b = p[:, :, 3] + p[:, :, 4] * e[:, None] + p[:, :, 5] * edot[:, None]
    return np.minimum(a, b), np.maximum(a, b)


def batch_y_left(y: np.ndarray, f_lower: np.ndarray, f_upper: np.ndarray) -> np.ndarray:
    """``y_l`` of eq. (9) for each row: the minimum over switch points L = 0..M, shape (N,).

    The L = 0 sums do not depend on the order, so only ``y`` and ``f_upper - f_lower`` are
    sorted, together in one call as the real and imaginary parts of a complex array (numpy
    sorts complex numbers by real part, then imaginary part; the result does not depend on
    how ties are ordered). The increments are >= 0, so the denominators never cancel; a
    switch point with a zero denominator has a zero numerator (all its weights are 0),
    gives NaN and is ignored by ``fmin``.
    """
    z = np.sort(y + 1j * (f_upper - f_lower), axis=1)
    ys = z.real
    dw = z.imag
    num0 = np.einsum("ij,ij->i", y, f_lower)
    den0 = np.sum(f_lower, axis=1)
    num = np.cumsum(ys * dw, axis=1)
    num += num0[:, None]
    den = np.cumsum(dw, axis=1)
    den += den0[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        start = num0 / den0
        ratio = num / den
    return np.fmin(start, np.fmin.reduce(ratio, axis=1))


def batch_y_right(y: np.ndarray, f_lower: np.ndarray, f_upper: np.ndarray) -> np.ndarray:
    """``y_r`` of eq. (10) for each row, as ``-y_l(-y)`` (upper firings on the largest consequents), shape (N,)."""
    return -batch_y_left(-y, f_lower, f_upper)


def batch_type_reduce(f_lower: np.ndarray, f_upper: np.ndarray, y_left: np.ndarray,
                      y_right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre-of-sets ``(y_l, y_r)`` of shape (N,) for inputs of shape (N, M), eqs. (9)-(10).

    Same checks as :func:`~esaf2c_offboard.fuzzy.type_reduce`: ValueError on NaN, unequal
    shapes, ``f_lower > f_upper``, ``y_left > y_right`` or a system with no firing at all;
    tiny firings count as zero, as there (``REL_TINY``).
    """
    arrays = [np.asarray(a, dtype=float) for a in (f_lower, f_upper, y_left, y_right)]
    names = ("f_lower", "f_upper", "y_left", "y_right")
    shape = arrays[0].shape
    if len(shape) != 2 or shape[1] < 1:
        raise ValueError(f"batch_type_reduce: f_lower must have shape (N, M) with M >= 1, got {shape}")
    for name, a in zip(names, arrays):
        if a.shape != shape:
            raise ValueError(f"batch_type_reduce: {name} has shape {a.shape}, expected {shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"batch_type_reduce: {name} contains non-finite values")
    fl, fu, yl, yr = arrays
    if np.any(fl < 0.0) or np.any(fl > fu):
        raise ValueError("batch_type_reduce: firings must satisfy 0 <= f_lower <= f_upper")
    if np.any(yl > yr):
        raise ValueError("batch_type_reduce: y_left > y_right for some rule")
    tiny = np.maximum(np.finfo(float).tiny, REL_TINY * np.max(fu, axis=1, keepdims=True))
    fl = np.where(fl < tiny, 0.0, fl)
    fu = np.where(fu < tiny, 0.0, fu)
    if np.any(np.max(fu, axis=1) <= 0.0):
        raise ValueError("batch_type_reduce: all firings are zero for some system, the output is undefined")
    return batch_y_left(yl, fl, fu), batch_y_right(yr, fl, fu)


def batch_it2_evaluate(rule_base: RuleBase, params: np.ndarray, e: np.ndarray, edot: np.ndarray) -> np.ndarray:
    """Whole IT2 evaluation (eqs. 3-4, 7, 9-11) for N systems: params (N, 54), e and edot (N,) -> y (N,)."""
    if params.ndim != 2 or params.shape[1] != N_PARAMS:
        raise ValueError(f"batch_it2_evaluate: params must have shape (N, {N_PARAMS}), got {params.shape}")
    u = rule_base.partition.universe
    e = np.clip(e, -u, u)
    edot = np.clip(edot, -u, u)
    fl, fu = batch_firing(rule_base, e, edot)
    yl, yr = batch_consequents(params, e, edot)
    return 0.5 * (batch_y_left(yl, fl, fu) + batch_y_right(yr, fl, fu))
