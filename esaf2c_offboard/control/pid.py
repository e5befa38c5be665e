"""PID position controller per axis producing a velocity command: the paper's conventional baseline.

u = kp e + ki I + kd D (m/s). The derivative acts on the given ``edot`` (the caller computes
it from the measured velocity and the reference rate, i.e. derivative on measurement, no
derivative kick), optionally low-pass filtered with time constant ``tau_d``. Anti-windup by
conditional integration (the integral stops while the output is saturated in the
direction of e) plus a clamp ``|ki I| <= i_max``; the output is clamped to ``+-u_max``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .base import ControllerState, check_batch_step, check_step, validate_config


@dataclass(frozen=True)
class PIDConfig:
    """PID gains and limits. kp (1/s), ki (1/s^2), kd (dimensionless), tau_d (s, 0 = unfiltered), limits (m/s)."""

    kp: float = 1.5
    ki: float = 0.1
    kd: float = 0.1
    tau_d: float = 0.0
    i_max: float = 0.5
    u_max: float = 1.0

    def __post_init__(self) -> None:
        validate_config(self, positive=("u_max",), non_negative=("kp", "ki", "kd", "tau_d", "i_max"))


class PIDController:
    """Scalar PID for one axis; see the module docstring for the anti-windup and derivative choices."""

    name = "pid"

    def __init__(self, config: PIDConfig = PIDConfig(), axis: str = "x") -> None:
        self.config = config
        self.axis = axis
        self.reset()

    def reset(self) -> None:
        """Zero integral, derivative filter and last output."""
        self._integral = 0.0
        self._d = 0.0
        self._d_init = False
        self._e = 0.0
        self._edot = 0.0
        self._u = 0.0

    def update(self, e: float, edot: float, dt: float) -> float:
        """One step: e (m), edot (m/s), dt (s) -> velocity command (m/s)."""
        check_step(e, edot, dt)
        c = self.config
        if c.tau_d > 0.0 and self._d_init:
            self._d += dt / (c.tau_d + dt) * (edot - self._d)
        else:
            self._d = edot
            self._d_init = True
        integral = self._integral + e * dt
        if c.ki > 0.0:
            i_lim = c.i_max / c.ki
            integral = -i_lim if integral < -i_lim else (i_lim if integral > i_lim else integral)
        u = c.kp * e + c.ki * integral + c.kd * self._d
        if (u > c.u_max and e > 0.0) or (u < -c.u_max and e < 0.0):
            integral = self._integral
            u = c.kp * e + c.ki * integral + c.kd * self._d
        self._integral = integral
        u = -c.u_max if u < -c.u_max else (c.u_max if u > c.u_max else u)
        self._e, self._edot, self._u = e, edot, u
        return u

    @property
    def state(self) -> ControllerState:
        """Snapshot after the last update (fuzzy fields empty)."""
        return ControllerState(e=self._e, edot=self._edot, u=self._u, integral=self._integral)


class BatchPIDController:
    """N independent PIDs with the same config; arrays of shape (N,), same equations as :class:`PIDController`."""

    name = "pid"

    def __init__(self, config: PIDConfig, n: int, axis: str = "x") -> None:
        if n < 1:
            raise ValueError(f"batch size n must be >= 1, got {n}")
        self.config = config
        self.axis = axis
        self.n = n
        self.reset()

    def reset(self) -> None:
        """Zero integrals and filters."""
        self.integral = np.zeros(self.n)
        self._d = np.zeros(self.n)
        self._d_init = np.zeros(self.n, dtype=bool)   # per system: its first step sets the filter
        self._u = np.zeros(self.n)

    def update(self, e: np.ndarray, edot: np.ndarray, dt: float | np.ndarray) -> np.ndarray:
        """One step for N systems: e (m), edot (m/s) of shape (N,), dt (s; or one per system, 0 = not stepped:
        its integral and derivative filter stay as they were) -> u (m/s) of shape (N,)."""
        e, edot = check_batch_step(e, edot, dt, self.n)
        c = self.config
        if c.tau_d > 0.0:
            first = ~self._d_init & (dt > 0.0)
            self._d = np.where(first, edot, self._d + dt / (c.tau_d + dt) * (edot - self._d))
        else:
            self._d = edot.copy()
        self._d_init |= dt > 0.0
        integral = self.integral + e * dt
        if c.ki > 0.0:
            i_lim = c.i_max / c.ki
            integral = np.clip(integral, -i_lim, i_lim)
        u = c.kp * e + c.ki * integral + c.kd * self._d
        wind = ((u > c.u_max) & (e > 0.0)) | ((u < -c.u_max) & (e < 0.0))
        integral = np.where(wind, self.integral, integral)
        u = c.kp * e + c.ki * integral + c.kd * self._d
        self.integral = integral
        u_mps: np.ndarray = np.clip(u, -c.u_max, c.u_max)
        self._u = np.where(dt > 0.0, u_mps, self._u) if isinstance(dt, np.ndarray) else u_mps
        return u_mps

    def states(self) -> list[ControllerState]:
        """Every system after its last step: its output and integral."""
        return [ControllerState(u=u, integral=i) for u, i in zip(self._u.tolist(), self.integral.tolist())]
