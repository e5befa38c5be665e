"""Vectorised IT2 evaluation for a batch of N systems at once, arrays of shape (N, M); for the Monte Carlo study.

Same equations as the scalar path (eqs. 3-4, 7, 9-11). Type reduction evaluates eq. (9)/(10)
at every switch point with cumulative sums and takes the min/max: the exact optimum that
EIASC finds by its early stop, without a data-dependent loop, so it vectorises. Inside, the
arrays are rule-major, shape (M, N) (the ``*_rm`` helpers): every per-rule step is then one
contiguous numpy operation over the N systems.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from .reduce import REL_TINY
from .rules import N_RULES


class PartitionValues(Protocol):
    """What the batch memberships read of a partition: a :class:`~.sets.Partition` (floats) or one per system."""

    @property
    def universe(self) -> float | np.ndarray: ...
    @property
    def half_width(self) -> float | np.ndarray: ...
    @property
    def plateau(self) -> float | np.ndarray: ...
    @property
    def lower_plateau(self) -> float | np.ndarray: ...
    @property
    def type1(self) -> bool: ...


class RuleBaseValues(Protocol):
    """What the batch firing reads of a rule base: a :class:`~.rules.RuleBase` or one with per-system values."""

    @property
    def partition(self) -> PartitionValues: ...
    @property
    def t_norm(self) -> str: ...


def clamp(x: np.ndarray, lo: float | np.ndarray, hi: float | np.ndarray,
          out: np.ndarray | None = None) -> np.ndarray:
    """``x`` clamped to ``[lo, hi]`` elementwise, as ``np.clip`` for finite input; two ufunc calls, a few us cheaper."""
    low: np.ndarray = np.maximum(x, lo, out=out)
    clamped: np.ndarray = np.minimum(low, hi, out=low)
    return clamped


def memberships_rm(rule_base: RuleBaseValues, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper memberships of (N, Z, P), each of shape ``(3,) + x.shape``, at ``x`` clamped to the universe."""
    p = rule_base.partition
    u = p.universe
    x = clamp(x, -u, u)
    b = p.half_width
    d = p.plateau
    c = d if p.type1 else p.lower_plateau
    # the distance to each set's centre, then the symmetric unit-height trapezoid of eqs. (3)-(4)
    t = np.empty((3,) + x.shape)
    np.add(x, u, out=t[0])
    np.abs(x, out=t[1])
    np.subtract(u, x, out=t[2])
    np.subtract(b, t, out=t)
    lower = np.divide(t, b - c)
    return clamp(lower, 0.0, 1.0, out=lower), clamp(np.divide(t, b - d, out=t), 0.0, 1.0, out=t)


def firing_rm(rule_base: RuleBaseValues, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Firing intervals ``(f_lower, f_upper)`` of shape (9, N), rules in Table 1 order, eq. (7).

    ``inputs`` is ``[e, edot]`` of shape (2, N); both go through the memberships at once.
    """
    lower, upper = memberships_rm(rule_base, inputs)
    n = inputs.shape[1]
    t_norm = np.multiply if rule_base.t_norm == "product" else np.minimum
    return (t_norm(lower[:, None, 0], lower[None, :, 1]).reshape(N_RULES, n),
            t_norm(upper[:, None, 0], upper[None, :, 1]).reshape(N_RULES, n))


def consequents_rm(params_rm: np.ndarray, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ordered consequent intervals ``(y_left, y_right)`` of shape (9, N) from ``params_rm`` (54, N).

    ``phi`` is the regressor ``[1, e, edot]`` of shape (3, N), inputs already clamped.
    """
    v = np.einsum("ksjn,jn->ksn", params_rm.reshape(N_RULES, 2, 3, -1), phi)
    return np.minimum(v[:, 0], v[:, 1]), np.maximum(v[:, 0], v[:, 1])


def regressor_rm(e: np.ndarray, edot: np.ndarray) -> np.ndarray:
    """The consequents' regressor ``[1, e, edot]``, shape (3, N)."""
    return np.stack((np.ones_like(e), e, edot))


def _min_switch(z: np.ndarray, num0: np.ndarray, den0: np.ndarray) -> np.ndarray:
    """Minimum of eq. (9) over all switch points, shape (K,); ``z = y + 1j * (f_upper - f_lower)`` of shape (M, K).

    ``num0`` and ``den0`` are the L = 0 sums ``sum(y * f_lower)`` and ``sum(f_lower)``, which do
    not depend on the order, so only ``y`` and the increments are sorted, together in one call
    as the real and imaginary parts (numpy sorts complex numbers by real part, then imaginary
    part; the result does not depend on how ties are ordered); ``z`` is sorted in place, along
    the rules (measured faster than transposing to sort each system's row). The increments are
    >= 0, so the denominators never cancel; a switch point with a zero denominator has a zero
    numerator (all its weights are 0), gives NaN and is ignored by ``fmin``. After the sort,
    ``z`` holds ``y * dw + 1j * dw`` and one complex running sum gives numerators and denominators.
    """
    z.sort(axis=0)
    np.multiply(z.real, z.imag, out=z.real)
    z.real[0] += num0
    z.imag[0] += den0
    for k in range(1, z.shape[0]):
        z[k] += z[k - 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        start = num0 / den0
        ratio = z.real / z.imag
    y: np.ndarray = np.fmin(start, np.fmin.reduce(ratio, axis=0))
    return y


def type_reduce_rm(y_left: np.ndarray, y_right: np.ndarray, f_lower: np.ndarray,
                   f_upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unchecked ``(y_l, y_r)`` of shape (N,) from rule-major (M, N) inputs, eqs. (9)-(10).

    ``y_r`` is ``-y_l(-y_right)`` (upper firings on the largest consequents); both sides are
    sorted and summed together as 2N systems.
    """
    n = y_left.shape[1]
    z = np.empty((y_left.shape[0], 2 * n), dtype=complex)
    z.real[:, :n] = y_left
    np.negative(y_right, out=z.real[:, n:])
    np.subtract(f_upper, f_lower, out=z.imag[:, :n])
    z.imag[:, n:] = z.imag[:, :n]
    num0 = np.empty(2 * n)
    num0[:n] = np.einsum("ij,ij->j", y_left, f_lower)
    num0[n:] = np.einsum("ij,ij->j", y_right, f_lower)
    np.negative(num0[n:], out=num0[n:])
    den0 = np.sum(f_lower, axis=0)
    y = _min_switch(z, num0, np.concatenate((den0, den0)))
    right = y[n:]
    np.negative(right, out=right)
    return y[:n], right


def batch_y_left(y: np.ndarray, f_lower: np.ndarray, f_upper: np.ndarray) -> np.ndarray:
    """``y_l`` of eq. (9) for each row: the minimum over switch points L = 0..M, shape (N,)."""
    z = np.empty(y.shape[::-1], dtype=complex)
    z.real = y.T
    np.subtract(f_upper.T, f_lower.T, out=z.imag)
    return _min_switch(z, np.einsum("ij,ij->i", y, f_lower), np.sum(f_lower, axis=1))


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

