"""Delay compensation: the vehicle's state predicted over the loop's dead time (pure; beyond the paper).

A setpoint computed from the position sample taken at vehicle time ``t`` acts on the vehicle
only at ``t + theta`` (link both ways, our step, the autopilot's control period: the dead time of
:class:`~.response.ResponseModel`). By then the setpoints already sent, still "in flight", have
moved it. The predictor advances the sampled position and velocity from ``t`` to ``t + theta``
through the first-order velocity response, driven by exactly those setpoints: the ones stamped
(with the sample time they were computed from) in ``[t - theta, t)``, each held until the next.
The controllers then act on the predicted state, as a Smith predictor does, so a dead time
no longer sits inside their loop. With ``theta = 0`` the prediction is the sample itself.

Time before the first recorded setpoint is flown at constant velocity (no setpoint is known, so
none is assumed). Scalar form (:class:`Predictor`, the app's 100-250 Hz loop: plain floats) and
batch form (:class:`BatchPredictor`, arrays of shape (N, 3)) give the same numbers to 1e-12.
Frames: NED; positions m, velocities m/s, times s.
"""

from __future__ import annotations

import itertools
import math
from collections import deque

import numpy as np

from .response import ResponseModel

Vec3 = tuple[float, float, float]


class Predictor:
    """The state of one vehicle predicted over its loop's dead time; see the module docstring."""

    def __init__(self, model: ResponseModel, max_delay_s: float = 0.5) -> None:
        self.max_delay_s = max_delay_s
        self._history: deque[tuple[float, Vec3]] = deque()
        self.set_model(model)

    def set_model(self, model: ResponseModel) -> None:
        """Use ``model`` from now on (an online estimate replaces the prior)."""
        self.model = model
        self._delay = tuple(min(d, self.max_delay_s) for d in model.delay_s)
        self._horizon = max(self._delay)

    @property
    def delay_s(self) -> Vec3:
        """The dead time predicted over, per axis (s)."""
        return self._delay  # type: ignore[return-value]

    def reset(self) -> None:
        """Forget the setpoints in flight (after a pause in control: nothing we sent is still acting)."""
        self._history.clear()

    def record(self, t_s: float, u_ned_mps: Vec3) -> None:
        """The setpoint computed from the sample at ``t_s`` was sent."""
        h = self._history
        h.append((t_s, u_ned_mps))
        keep = t_s - self.max_delay_s   # as long as any model may look back, so a new model finds its inputs
        while len(h) > 1 and h[1][0] <= keep:
            h.popleft()

    def predict(self, t_s: float, pos_ned_m: Vec3, vel_ned_mps: Vec3) -> tuple[Vec3, Vec3]:
        """Position and velocity at ``t_s + dead time`` (per axis) from the sample at ``t_s``.

        Only the setpoints acting after ``t_s - dead time`` are flown: the search for the first of them
        starts at the newest (the stamps increase, as :meth:`record`'s pruning assumes), so a step costs the
        dead time's setpoints, not the whole kept history's.
        """
        if self._horizon <= 0.0:
            return pos_ned_m, vel_ned_mps
        m = self.model
        out_p = list(pos_ned_m)
        out_v = list(vel_ned_mps)
        hist = self._history
        first = hist[0][0] if hist else t_s
        j = len(hist) - 1
        earliest = t_s - self._horizon
        while j > 0 and hist[j][0] > earliest:
            j -= 1
        acting = list(itertools.islice(hist, max(j, 0), None))
        stamps = [s_j for s_j, _ in acting]
        ends = [min(end, t_s) for end in stamps[1:]]   # each setpoint is held until the next, the last until t_s
        ends.append(t_s)
        exp = math.exp
        for axis in range(3):
            theta = self._delay[axis]
            if theta <= 0.0:
                continue
            p, v = out_p[axis], out_v[axis]
            k, tau = m.gain[axis], m.tau_s[axis]
            start = t_s - theta
            if first > start:
                p += v * (min(first, t_s) - start)
            i = len(stamps) - 1
            while i > 0 and stamps[i] > start:
                i -= 1
            for s_j, end, (_, u) in zip(stamps[i:], ends[i:], acting[i:]):
                h = end - (s_j if s_j > start else start)
                if h <= 0.0:
                    continue
                vss = k * u[axis]
                a = exp(-h / tau)
                dv = v - vss
                p += vss * h + dv * tau * (1.0 - a)
                v = vss + dv * a
            out_p[axis], out_v[axis] = p, v
        return (out_p[0], out_p[1], out_p[2]), (out_v[0], out_v[1], out_v[2])


def _step_position(s: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Position (m) reached ``s`` seconds after a unit velocity setpoint step (from rest): s - tau (1 - e^(-s/tau))."""
    p: np.ndarray = s - tau * -np.expm1(-s / tau)
    return p


class BatchPredictor:
    """:class:`Predictor` for N vehicles stepped together every ``period_s``; arrays (N, 3).

    The batch is stepped at a fixed period (the study, the tuner, a swarm's common tick), so a
    setpoint ``m`` periods old always covers the same part of the horizon and the prediction is a
    fixed linear combination of the sample and the setpoints in flight: weights computed once per
    model (:meth:`set_model`), one multiply-add per step. Same numbers as :class:`Predictor` fed
    the same uniformly spaced stamps. Models are per vehicle and axis, (N, 3) arrays.
    """

    def __init__(self, n: int, model: ResponseModel, period_s: float, max_delay_s: float = 0.5) -> None:
        if n < 1 or not period_s > 0.0:
            raise ValueError(f"BatchPredictor needs n >= 1 and period_s > 0, got {n}, {period_s!r}")
        self.n = n
        self.period_s = period_s
        self.max_delay_s = max_delay_s
        self.slots = int(math.ceil(max_delay_s / period_s - 1e-9)) + 1
        self._u = np.zeros((self.slots, n, 3))   # [m] = the setpoint sent m + 1 periods ago
        self._count = np.zeros(n, dtype=int)
        full = np.ones((n, 3))
        self.set_model(full * np.asarray(model.gain, float), full * np.asarray(model.tau_s, float),
                       full * np.asarray(model.delay_s, float))

    def set_model(self, gain: np.ndarray, tau_s: np.ndarray, delay_s: np.ndarray,
                  which: np.ndarray | None = None) -> None:
        """Use these (N, 3) model arrays from now on, for every vehicle or only where ``which`` (N,) is True."""
        gain, tau, delay = (np.asarray(x, float) for x in (gain, tau_s, delay_s))
        delay = np.minimum(delay, self.max_delay_s)
        if which is None:
            self.gain, self.tau_s, self.delay_s = gain.copy(), tau.copy(), delay.copy()
        else:
            self.gain[which], self.tau_s[which], self.delay_s[which] = gain[which], tau[which], delay[which]
        d, k, tau = self.delay_s, self.gain, self.tau_s
        self._cv = np.exp(-d / tau)                       # the sampled velocity's share of the predicted one
        self._cp = tau * -np.expm1(-d / tau)              # and of the position, s
        m = np.arange(self.slots)[:, None, None]
        start = np.maximum(d - (m + 1) * self.period_s, 0.0)  # where setpoint m's interval starts, s after t
        end = np.maximum(d - m * self.period_s, 0.0)
        rem_a, rem_b = d - start, d - end                 # time from its start / its end to the horizon
        self._wv = k * (np.exp(-rem_b / tau) - np.exp(-rem_a / tau))
        self._wp = k * (_step_position(rem_a, tau) - _step_position(rem_b, tau))
        self._needed = (end > start).sum(axis=0).max(axis=-1) if self.slots else np.zeros(self.n, int)

    def reset(self, which: np.ndarray | None = None) -> None:
        """Forget the setpoints in flight (of every vehicle, or where ``which`` is True)."""
        if which is None:
            self._count[:] = 0
        else:
            self._count[which] = 0

    def record(self, u_ned_mps: np.ndarray, which: np.ndarray | None = None) -> None:
        """The setpoints (N, 3) of this period were sent (by every vehicle, or only where ``which`` (N,) is True:
        the others did not step, and their setpoints in flight stay as they were)."""
        if which is None:
            self._u[1:] = self._u[:-1]
            self._u[0] = u_ned_mps
            self._count += 1
            return
        self._u[1:, which] = self._u[:-1, which]
        self._u[0, which] = u_ned_mps[which]
        self._count[which] += 1

    @property
    def newest(self) -> np.ndarray:
        """The setpoints (N, 3) recorded last (zeros before any)."""
        newest: np.ndarray = self._u[0]
        return newest

    def hold(self, periods: np.ndarray) -> None:
        """The last setpoints stayed in effect ``periods`` (N,) more periods than one (a position stream slower
        than the loop): they fill as many more slots, as :class:`Predictor` flies a setpoint until the next stamp."""
        for j in range(min(int(periods.max(initial=0)), self.slots)):
            rows = periods > j
            self._u[1:, rows] = self._u[:-1, rows]
            self._count[rows] += 1

    def predict(self, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity (N, 3) one dead time after the samples (N, 3) of this period."""
        if not np.any(self.delay_s > 0.0):
            return pos_ned_m, vel_ned_mps
        u = self._u
        short = self._count < self._needed
        if short.any():   # start-up: fly the time before the first setpoint at constant velocity (u = v / K)
            known = np.arange(self.slots)[:, None] < self._count[None, :]
            u = np.where(known[:, :, None], u, (vel_ned_mps / self.gain)[None])
        p = pos_ned_m + self._cp * vel_ned_mps + np.einsum("mna,mna->na", self._wp, u)
        v = self._cv * vel_ned_mps + np.einsum("mna,mna->na", self._wv, u)
        return p, v
