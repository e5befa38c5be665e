"""Tracking metrics shared by the app's flight summary and the offline study.

Pure functions of sampled signals (time in s, positions in m, commands in m/s).
Rise time is 10 % to 90 % of the step and settling is the 2 % band, as in
python-control's ``step_info``; a metric that never happens is ``None``.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

ArrayLike = Sequence[float] | np.ndarray


def rmse(reference: ArrayLike, actual: ArrayLike) -> float:
    """Root mean square of ``reference - actual``, eq. (35); unit of the inputs."""
    r = np.asarray(reference, dtype=float)
    y = np.asarray(actual, dtype=float)
    if r.shape != y.shape or r.size == 0:
        raise ValueError(f"rmse needs two equal non-empty arrays, got shapes {r.shape} and {y.shape}")
    return float(np.sqrt(np.mean((r - y) ** 2)))


def max_abs_error(reference: ArrayLike, actual: ArrayLike) -> float:
    """Largest ``|reference - actual|``; unit of the inputs."""
    return float(np.max(np.abs(np.asarray(reference, float) - np.asarray(actual, float))))


def rise_time(t_s: ArrayLike, y: ArrayLike, y0: float, y_final: float,
              low: float = 0.1, high: float = 0.9) -> float | None:
    """Time from first crossing ``low`` to first crossing ``high`` of the step ``y0 -> y_final``, s.

    Works for steps in either direction; ``None`` when the response never reaches ``high``.
    """
    t = np.asarray(t_s, float)
    span = y_final - y0
    if span == 0.0:
        return None
    frac = (np.asarray(y, float) - y0) / span
    lo = np.flatnonzero(frac >= low)
    hi = np.flatnonzero(frac >= high)
    if lo.size == 0 or hi.size == 0:
        return None
    return float(t[hi[0]] - t[lo[0]])


def settling_time(t_s: ArrayLike, y: ArrayLike, y0: float, y_final: float,
                  band: float = 0.02, t_step_s: float | None = None) -> float | None:
    """Time after the step at which ``y`` enters and then stays within ``band`` of the step, s.

    The band is a fraction of ``|y_final - y0|``; ``t_step_s`` (default: the first sample)
    is the moment of the step. ``None`` when the response is outside the band at the end.
    """
    t = np.asarray(t_s, float)
    yy = np.asarray(y, float)
    t0 = t[0] if t_step_s is None else t_step_s
    tol = band * abs(y_final - y0)
    if tol == 0.0:
        return None
    outside = np.flatnonzero((np.abs(yy - y_final) > tol) & (t >= t0))
    if outside.size and outside[-1] == len(yy) - 1:
        return None
    if outside.size == 0:
        return float(max(t[t >= t0][0] - t0, 0.0)) if np.any(t >= t0) else None
    return float(t[outside[-1] + 1] - t0)


def control_effort(u: ArrayLike, dt_s: float) -> float:
    """Integral of ``u**2`` over time, (m/s)^2 s: how hard the controller worked."""
    uu = np.asarray(u, float)
    return float(np.sum(uu * uu) * dt_s)


def total_variation(u: ArrayLike) -> float:
    """Sum of ``|u[k+1] - u[k]|``, m/s: large values mean chattering or limit cycles."""
    uu = np.asarray(u, float)
    return float(np.sum(np.abs(np.diff(uu)))) if uu.size > 1 else 0.0


def time_at_limit(u: ArrayLike, limit: float, dt_s: float, tol: float = 1e-9) -> float:
    """Time spent with ``|u|`` at or beyond ``limit``, s."""
    uu = np.abs(np.asarray(u, float))
    return float(np.count_nonzero(uu >= limit - tol) * dt_s)


def percentile(values: ArrayLike, q: float) -> float | None:
    """The ``q``-th percentile (0-100) or ``None`` for no values."""
    v = np.asarray(values, float)
    return float(np.percentile(v, q)) if v.size else None
