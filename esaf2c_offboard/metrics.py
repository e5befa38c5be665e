"""Tracking metrics shared by the app's flight summary and the offline study.

Pure functions of sampled signals (time in s, positions in m, commands in m/s).
Rise time is 10 % to 90 % of the step and settling is the 2 % band, as in
python-control's ``step_info``; a metric that never happens is ``None``. The streaming forms
(:class:`RunningRmse`, :class:`StepResponse`, :class:`LogHistogram`) take one sample at a time
in bounded memory, for a flight of any length.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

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


class RunningRmse:
    """Root mean square of ``reference - actual`` over a stream, eq. (35), from a running sum of squares.

    Equal to :func:`rmse` over the same samples to rounding (a plain float sum: relative error at most
    n * 2.2e-16, 4e-10 for two hours at 250 Hz).
    """

    def __init__(self) -> None:
        self.n = 0
        self._sum_sq = 0.0

    def add(self, reference: float, actual: float) -> None:
        """One sample (unit of the inputs)."""
        d = reference - actual
        self._sum_sq += d * d
        self.n += 1

    def value(self) -> float | None:
        """The RMSE so far, ``None`` before a sample."""
        return math.sqrt(self._sum_sq / self.n) if self.n else None


class StepResponse:
    """Rise and settling times of the step ``y0 -> y_final`` at ``t_step_s``, online over samples in time order.

    Equal to :func:`rise_time` and :func:`settling_time` over the same samples: the first samples at the
    ``low`` and ``high`` fractions, and the first sample after the last one outside the ``band``.
    """

    def __init__(self, y0: float, y_final: float, t_step_s: float,
                 low: float = 0.1, high: float = 0.9, band: float = 0.02) -> None:
        self._y0, self._span, self._yf, self._t0 = y0, y_final - y0, y_final, t_step_s
        self._low, self._high, self._tol = low, high, band * abs(y_final - y0)
        self._t_low: float | None = None
        self._t_high: float | None = None
        self._t_inside: float | None = None   # first sample after the last one outside the band
        self._outside = False                 # the newest sample (at or after the step) is outside it

    def add(self, t_s: float, y: float) -> None:
        """One sample: time (s), response (unit of the step)."""
        if self._span != 0.0 and self._t_high is None:
            frac = (y - self._y0) / self._span
            if self._t_low is None and frac >= self._low:
                self._t_low = t_s
            if frac >= self._high:
                self._t_high = t_s
        if t_s < self._t0:
            return
        if abs(y - self._yf) > self._tol:
            self._outside, self._t_inside = True, None
        elif self._t_inside is None:
            self._outside, self._t_inside = False, t_s

    def rise_time(self) -> float | None:
        """10 % to 90 % (``low`` to ``high``) time, s; ``None`` when ``high`` was never reached."""
        if self._t_low is None or self._t_high is None:
            return None
        return self._t_high - self._t_low

    def settling_time(self) -> float | None:
        """Time after the step from which the response stayed within the band, s; ``None`` when outside at the end."""
        if self._tol == 0.0 or self._outside or self._t_inside is None:
            return None
        return max(self._t_inside - self._t0, 0.0)


class LogHistogram:
    """Percentiles of a stream of positive values from a fixed histogram of log-spaced bins (bounded memory).

    Bins from ``lo`` to ``hi`` (values beyond go to the end bins), each ``1 + rel_width`` times the previous;
    a value is represented by its bin's geometric centre, clamped to the exact minimum and maximum seen. A
    percentile interpolates between the two order statistics around its rank as :func:`numpy.percentile`
    does (linear), so it is within ``rel_width / 2`` (relative) of numpy's on the same values inside
    [``lo``, ``hi``]. Defaults: 1 to 1e7 (latency in us: 1 us to 10 s), 0.1 % bins (16 119 of them,
    0.05 % error: 1.5 us at 3 ms).
    """

    def __init__(self, lo: float = 1.0, hi: float = 1e7, rel_width: float = 1e-3) -> None:
        self._lo = lo
        self._log_r = math.log1p(rel_width)
        self._counts = np.zeros(int(math.ceil(math.log(hi / lo) / self._log_r)), dtype=np.int64)
        self.n = 0
        self.min = math.inf
        self.max = -math.inf

    def add(self, x: float) -> None:
        """One value (finite, unit of ``lo``)."""
        i = int(math.log(x / self._lo) / self._log_r) if x > self._lo else 0
        self._counts[min(i, len(self._counts) - 1)] += 1
        self.n += 1
        self.min = min(self.min, x)
        self.max = max(self.max, x)

    def merge(self, other: LogHistogram) -> None:
        """Add ``other``'s values (a histogram of the same bins) to this one."""
        if len(other._counts) != len(self._counts) or other._lo != self._lo or other._log_r != self._log_r:
            raise ValueError("LogHistogram.merge: the histograms' bins differ")
        self._counts += other._counts
        self.n += other.n
        self.min = min(self.min, other.min)
        self.max = max(self.max, other.max)

    def _order_statistic(self, cum: np.ndarray, k: int) -> float:
        i = int(np.searchsorted(cum, k, side="right"))
        centre = self._lo * math.exp((i + 0.5) * self._log_r)
        return min(max(centre, self.min), self.max)

    def percentile(self, q: float) -> float | None:
        """The ``q``-th percentile (0-100), ``None`` before a value."""
        if self.n == 0:
            return None
        cum = np.cumsum(self._counts)
        h = (self.n - 1) * q / 100.0
        k = int(math.floor(h))
        lower = self._order_statistic(cum, k)
        if k + 1 >= self.n:
            return lower
        return lower + (h - k) * (self._order_statistic(cum, k + 1) - lower)
