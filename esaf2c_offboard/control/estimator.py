"""The loop's response model estimated online from what the loop sees (pure; ``loop.predict_s = "auto"``).

Every control step gives one sample per axis: the setpoint sent and the velocity the vehicle
then reported, both stamped with the vehicle time of the position sample. Every ``refit_s`` the
last ``window_s`` of them are fitted with :func:`~.response.fit_fopdt` (gain, time constant, and
the dead time from a sample's stamp to the moment its setpoint shows in the velocity: the link
both ways, our own step and the autopilot's period). A fit replaces an axis's model only when the
setpoints moved enough to say something (``min_excitation_mps``), the fitted model explains
the velocity (``min_fit_pct``) and its time constant is one a velocity loop has (``max_tau_s``);
otherwise the axis keeps what it had (at first the prior). The gain is fixed at 1 by default
(``unit_gain``): on closed-loop data in wind a free gain trades itself for the time constant (fits
of gain 4, tau 5 s were seen on the SITL in gusts), while an autopilot's velocity loop integrates
its error and so has a steady-state gain of 1. Estimates
are rounded to 0.1 ms and 1e-4 (finer is noise, and a rounding error of the fit must not make one
vehicle's path depend on how many others share its batch). The
stamps the app sees jitter, so :class:`UniformSampler` puts them on a uniform grid first (setpoint
held, velocity interpolated). Arrays of shape (N, 3): one estimator serves a swarm or a study batch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .response import ResponseModel, fit_fopdt


@dataclass(frozen=True)
class EstimatorSettings:
    """How the online estimate is made (s): the window fitted, how much data the first fit needs, the refit
    period; the acceptance thresholds; the dead-time range searched; whether the gain is fixed at 1."""

    window_s: float = 4.0
    first_fit_s: float = 1.0
    refit_s: float = 1.0
    min_excitation_mps: float = 0.1
    min_fit_pct: float = 80.0
    max_delay_s: float = 0.3
    max_tau_s: float = 2.0
    unit_gain: bool = True


class ResponseEstimator:
    """Online first-order-plus-dead-time estimate for N vehicles x 3 axes, sampled every ``period_s``."""

    def __init__(self, n: int, period_s: float, prior: ResponseModel,
                 settings: EstimatorSettings = EstimatorSettings(), phase: np.ndarray | None = None) -> None:
        """``phase`` (N,): each vehicle's refits come this many samples later (default none), so a swarm can
        spread its vehicles' refits over the refit period instead of fitting them all in one step."""
        self.n = n
        self.period_s = period_s
        self.settings = settings
        self.length = max(int(round(settings.window_s / period_s)), 16)
        self._every = max(int(round(settings.refit_s / period_s)), 1)
        self._first = min(max(int(round(settings.first_fit_s / period_s)), 16), self.length)
        self._u = np.zeros((n, 3, self.length))
        self._v = np.zeros((n, 3, self.length))
        self._count = np.zeros(n, dtype=int)
        self._phase = np.zeros(n, dtype=int) if phase is None else np.asarray(phase, dtype=int)
        full = np.ones((n, 3))
        self.gain = full * np.asarray(prior.gain, float)
        self.tau_s = full * np.asarray(prior.tau_s, float)
        self.delay_s = full * np.asarray(prior.delay_s, float)
        self.fit_pct = np.full((n, 3), np.nan)
        self.updates = np.zeros((n, 3), dtype=int)

    def reset(self, which: np.ndarray | None = None) -> None:
        """Drop the window (a gap in the samples: what follows does not continue what was)."""
        if which is None:
            self._count[:] = 0
        else:
            self._count[which] = 0

    def record(self, u_ned_mps: np.ndarray, vel_ned_mps: np.ndarray, which: np.ndarray | None = None) -> bool:
        """One period's setpoints and velocities (N, 3); True when a refit changed some model."""
        slot = None
        if which is None:
            slot = self._count % self.length
            idx = np.arange(self.n)
        else:
            idx = np.flatnonzero(which)
            slot = self._count[idx] % self.length
        self._u[idx, :, slot] = u_ned_mps[idx]
        self._v[idx, :, slot] = vel_ned_mps[idx]
        self._count[idx] += 1
        late = self._count - self._first - self._phase
        due = (late >= 0) & (late % self._every == 0)
        if which is not None:
            due &= which
        if not due.any():
            return False
        changed = False
        sizes = np.minimum(self._count, self.length)
        for size in sorted(set(sizes[due].tolist())):   # not np.unique: its first call imports numpy.ma (20 ms)
            changed |= self._refit(due & (sizes == size), size)
        return changed

    def record_one(self, u_ned_mps: tuple[float, float, float], vel_ned_mps: tuple[float, float, float]) -> bool:
        """:meth:`record` of a one-vehicle estimator (the app's) from plain floats: the same window and refits,
        without the array bookkeeping a batch needs, which would cost more than the rest of the app's step."""
        if self.n != 1:
            raise ValueError(f"record_one is for a one-vehicle estimator, this one has {self.n}")
        count = int(self._count[0])
        slot = count % self.length
        self._u[0, :, slot] = u_ned_mps
        self._v[0, :, slot] = vel_ned_mps
        count += 1
        self._count[0] = count
        if count < self._first or (count - self._first) % self._every != 0:
            return False
        return self._refit(np.ones(1, dtype=bool), min(count, self.length))

    def _refit(self, due: np.ndarray, size: int) -> bool:
        idx = np.flatnonzero(due)
        ages = np.arange(size, 0, -1)   # oldest first: the newest sample is age 1
        order = (self._count[idx, None] - ages[None, :]) % self.length
        u = np.take_along_axis(self._u[idx], order[:, None, :], axis=2)
        v = np.take_along_axis(self._v[idx], order[:, None, :], axis=2)
        s = self.settings
        fit = fit_fopdt(u, v, self.period_s, s.max_delay_s, s.unit_gain)
        ok = (fit.excitation_mps >= s.min_excitation_mps) & (fit.fit_pct >= s.min_fit_pct) & (fit.tau_s <= s.max_tau_s)
        if not ok.any():
            return False
        for name in ("gain", "tau_s", "delay_s"):
            arr = getattr(self, name)
            sub = arr[idx]
            sub[ok] = np.round(getattr(fit, name)[ok], 4)
            arr[idx] = sub
        sub = self.fit_pct[idx]
        sub[ok] = fit.fit_pct[ok]
        self.fit_pct[idx] = sub
        cnt = self.updates[idx]
        cnt[ok] += 1
        self.updates[idx] = cnt
        return True

    def model(self, i: int = 0) -> ResponseModel:
        """Vehicle ``i``'s current model."""
        g, tau, delay = self.gain[i], self.tau_s[i], self.delay_s[i]
        return ResponseModel((float(g[0]), float(g[1]), float(g[2])), (float(tau[0]), float(tau[1]), float(tau[2])),
                             (float(delay[0]), float(delay[1]), float(delay[2])))


#: a gap between samples over this (s) restarts the estimator's grid (:class:`UniformSampler`, the batch path)
MAX_GAP_S = 0.1


class UniformSampler:
    """Irregular samples (stamp, setpoint, velocity) of one vehicle onto a grid of ``period_s``.

    The setpoint is held from its stamp (zero-order hold, as the autopilot applies it), the velocity
    is interpolated between its stamps. A gap over ``max_gap_s`` restarts the grid (and says so).
    """

    def __init__(self, period_s: float, max_gap_s: float = MAX_GAP_S) -> None:
        self.period_s = period_s
        self.max_gap_s = max_gap_s
        self._last: tuple[float, tuple[float, float, float], tuple[float, float, float]] | None = None
        self._next_t = math.nan

    def reset(self) -> None:
        """Start again at the next sample."""
        self._last = None

    def add(self, t_s: float, u: tuple[float, float, float], v: tuple[float, float, float]
            ) -> tuple[list[tuple[tuple[float, float, float], tuple[float, float, float]]], bool]:
        """The grid points (setpoint, velocity) completed by this sample, and whether the grid restarted."""
        last = self._last
        self._last = (t_s, u, v)
        if last is None or t_s - last[0] > self.max_gap_s or t_s <= last[0]:
            self._next_t = t_s
            return [(u, v)], last is not None
        out: list[tuple[tuple[float, float, float], tuple[float, float, float]]] = []
        t0, u0, v0 = last
        while self._next_t + self.period_s <= t_s + 1e-9:
            self._next_t += self.period_s
            if self._next_t >= t_s - 1e-9:   # on the grid (to rounding): the sample itself
                out.append((u, v))
                continue
            w = (self._next_t - t0) / (t_s - t0)
            out.append((u0, (v0[0] + w * (v[0] - v0[0]), v0[1] + w * (v[1] - v0[1]), v0[2] + w * (v[2] - v0[2]))))
        return out, False
