"""The vehicle's velocity response to a velocity setpoint: first order plus dead time, and its fit (pure).

Per NED axis the autopilot's velocity loop is modelled as

    v(t + theta) responds to u(t):   tau dv/dt = K u(t - theta) - v,

gain ``K`` (dimensionless), time constant ``tau_s`` and dead time ``delay_s`` (the whole loop's:
link both ways, our own step, the autopilot's control period). :func:`fit_fopdt` fits it to
sampled setpoints and measured velocities by least squares on the discrete model
``v[k+1] = a v[k] + b u[k - d]`` (``a = exp(-T / tau)``, ``b = K (1 - a)``, zero-order hold) for
every whole-sample dead time ``d``, keeps the best, and places the dead time between samples by a
parabola through the neighbouring residuals. It is scored by simulation, not by one-step
prediction (which always looks good when ``a`` is near 1): ``fit_pct`` is the variance of ``v``
that the simulated model accounts for, in percent. Works on arrays of any leading shape, so one
call fits every axis of every vehicle of a batch. This is not in the paper: it serves the delay
compensation (:mod:`.predictor`) and the identification of a user's vehicle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: the smallest and largest time constants a fit may report, s (outside: the data say nothing about tau).
TAU_MIN_S, TAU_MAX_S = 0.01, 10.0
#: up to this many series :func:`simulate_fopdt` steps on plain floats (numpy's per-step cost would dominate).
_FEW_SERIES = 16


@dataclass(frozen=True)
class ResponseModel:
    """First order plus dead time per NED axis: gain, time constant (s) and dead time (s), each (x, y, z)."""

    gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    tau_s: tuple[float, float, float] = (0.3, 0.3, 0.3)
    delay_s: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("gain", "tau_s", "delay_s"):
            value = getattr(self, name)
            if len(value) != 3 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in value):
                raise ValueError(f"ResponseModel.{name} must be 3 finite numbers, got {value!r}")
        if min(self.gain) <= 0.0 or min(self.tau_s) <= 0.0 or min(self.delay_s) < 0.0:
            raise ValueError(f"ResponseModel needs gain > 0, tau_s > 0 and delay_s >= 0, got {self!r}")


@dataclass(frozen=True)
class Fit:
    """A fitted first order plus dead time, arrays of the input's leading shape.

    ``gain``, ``tau_s``, ``delay_s`` as in :class:`ResponseModel`; ``fit_pct`` the variance
    accounted for by the simulated model (100 = perfect, <= 0 = no better than the mean);
    ``excitation_mps`` the standard deviation of the setpoint over the data (m/s).
    """

    gain: np.ndarray
    tau_s: np.ndarray
    delay_s: np.ndarray
    fit_pct: np.ndarray
    excitation_mps: np.ndarray


def simulate_fopdt(u: np.ndarray, v0: np.ndarray, gain: np.ndarray, tau_s: np.ndarray, delay_s: np.ndarray,
                   period_s: float) -> np.ndarray:
    """The model's velocity for setpoints ``u`` (..., L) sampled every ``period_s``, from ``v0`` (...).

    Before the data starts the setpoint is taken as ``u[..., 0]``; a dead time between samples
    splits each held setpoint over the two samples it straddles.
    """
    u = np.asarray(u, float)
    n = u.shape[-1]
    a = np.exp(-period_s / np.asarray(tau_s, float))[..., None]
    b = np.asarray(gain, float)[..., None] * (1.0 - a)
    shift = np.asarray(delay_s, float)[..., None] / period_s
    whole = np.floor(shift)
    frac = shift - whole
    idx = np.arange(n) - whole
    lo = np.take_along_axis(u, np.clip(idx, 0, n - 1).astype(int), axis=-1)
    hi = np.take_along_axis(u, np.clip(idx - 1, 0, n - 1).astype(int), axis=-1)
    drive = b * ((1.0 - frac) * lo + frac * hi)
    v = np.empty(u.shape)   # C order: its rows are views
    v[..., 0] = v0
    if v[..., 0].size <= _FEW_SERIES:   # a few series (one vehicle's axes): plain floats, same arithmetic
        rows = v.reshape(-1, n)
        for row, a_i, d_i in zip(rows, np.broadcast_to(a[..., 0], v.shape[:-1]).ravel().tolist(),
                                 drive.reshape(-1, n).tolist()):
            x = float(row[0])
            out = [x]
            for d in d_i[:-1]:
                x = a_i * x + d
                out.append(x)
            row[:] = out
        return v
    for k in range(n - 1):
        v[..., k + 1] = a[..., 0] * v[..., k] + drive[..., k]
    return v


def fit_pct(v: np.ndarray, v_model: np.ndarray) -> np.ndarray:
    """Variance of ``v`` accounted for by ``v_model`` along the last axis, percent."""
    var = np.var(v, axis=-1)
    err = np.var(v - v_model, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(var > 0.0, 100.0 * (1.0 - err / var), 0.0)


def fit_fopdt(u: np.ndarray, v: np.ndarray, period_s: float, max_delay_s: float = 0.3,
              unit_gain: bool = False) -> Fit:
    """Fit gain, time constant and dead time to setpoints ``u`` and velocities ``v`` (..., L), uniformly sampled.

    ``u[..., k]`` is the setpoint sent at sample ``k`` (held until the next), ``v[..., k]`` the velocity
    measured at it (m/s). Dead times from 0 to ``max_delay_s`` are tried. Where the data cannot
    determine a model (no excitation, a pole outside (0, 1)) the fit reports ``fit_pct`` -inf.
    ``unit_gain`` fixes the gain at 1 and fits the time constant and dead time only: an autopilot's
    velocity loop integrates its error, so its steady-state gain is 1, and fixing it keeps a fit on
    closed-loop data (where wind moves v as much as the setpoint does) from trading gain for tau.
    """
    u = np.asarray(u, float)
    v = np.asarray(v, float)
    if u.shape != v.shape or u.shape[-1] < 8:
        raise ValueError(f"fit_fopdt needs u and v of one shape with at least 8 samples, got {u.shape}, {v.shape}")
    if not period_s > 0.0:
        raise ValueError(f"fit_fopdt: period_s must be > 0, got {period_s!r}")
    n = u.shape[-1]
    d_max = int(min(round(max_delay_s / period_s), n // 2))
    y = v[..., d_max + 1:]
    x = v[..., d_max:-1]
    sxx = np.einsum("...k,...k->...", x, x)
    sxy = np.einsum("...k,...k->...", x, y)
    syy = np.einsum("...k,...k->...", y, y)
    # every dead time d at once: w[d] = u[..., d_max - d : n - 1 - d], the setpoint d samples before x
    windows = np.lib.stride_tricks.sliding_window_view(u[..., :n - 1], n - 1 - d_max, axis=-1)   # (..., d_max + 1, L')
    w = np.moveaxis(windows[..., ::-1, :], -2, 0)                                      # (d_max + 1, ..., L')
    sww = np.einsum("d...k,d...k->d...", w, w)
    sxw = np.einsum("...k,d...k->d...", x, w)
    swy = np.einsum("d...k,...k->d...", w, y)
    if unit_gain:   # y - w = a (x - w)
        sdd = sxx - 2.0 * sxw + sww
        ok = sdd > 1e-12
        with np.errstate(invalid="ignore", divide="ignore"):
            coef_a = np.where(ok, (sxy - sxw - swy + sww) / np.where(ok, sdd, 1.0), 0.0)
        coef_b = 1.0 - coef_a
    else:
        det = sxx * sww - sxw * sxw
        ok = det > 1e-12 * np.maximum(sxx * sww, 1e-300)
        with np.errstate(invalid="ignore", divide="ignore"):
            coef_a = np.where(ok, (sww * sxy - sxw * swy) / det, 0.0)
            coef_b = np.where(ok, (sxx * swy - sxw * sxy) / det, 0.0)
    a, b = coef_a, coef_b
    resid = syy - 2.0 * a * sxy - 2.0 * b * swy + a * a * sxx + 2.0 * a * b * sxw + b * b * sww
    good = ok & (a > 0.0) & (a < 1.0) & (b / np.where(a < 1.0, 1.0 - a, 1.0) > 0.0)
    cost = np.where(good, resid, np.inf)
    best = np.argmin(cost, axis=0)
    take = best[None]
    a = np.take_along_axis(coef_a, take, axis=0)[0]
    b = np.take_along_axis(coef_b, take, axis=0)[0]
    j0 = np.take_along_axis(cost, take, axis=0)[0]
    jm = np.take_along_axis(cost, np.maximum(take - 1, 0), axis=0)[0]
    jp = np.take_along_axis(cost, np.minimum(take + 1, d_max), axis=0)[0]
    with np.errstate(invalid="ignore", divide="ignore"):
        curv = jm - 2.0 * j0 + jp
        frac = np.where(np.isfinite(curv) & (curv > 0.0) & (best > 0) & (best < d_max),
                        0.5 * (jm - jp) / curv, 0.0)
    delay = (best + np.clip(frac, -0.5, 0.5)) * period_s
    valid = np.isfinite(j0)
    with np.errstate(invalid="ignore", divide="ignore"):
        tau = np.where(valid, -period_s / np.log(np.where(valid, a, 0.5)), 1.0)
        gain = np.where(valid, b / (1.0 - np.where(valid, a, 0.5)), 1.0)
    tau = np.clip(tau, TAU_MIN_S, TAU_MAX_S)
    score = fit_pct(v, simulate_fopdt(u, v[..., 0], gain, tau, delay, period_s))
    score = np.where(valid, score, -np.inf)
    return Fit(gain=gain, tau_s=tau, delay_s=delay, fit_pct=score, excitation_mps=np.std(u, axis=-1))
