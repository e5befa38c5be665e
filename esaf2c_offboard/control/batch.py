"""Batched fuzzy sliding-mode controllers: N independent axes with one config, numpy over (N, 9).

The same equations as :class:`~esaf2c_offboard.control.esaf2c.FuzzySlidingModeController`
(see its module docstring for the adaptive law and the variants); type reduction evaluates
every switch point at once (:mod:`esaf2c_offboard.fuzzy.batch`), which gives EIASC's optimum.
Units: e in m, edot in m/s, u in m/s; arrays of shape (N,).
"""

from __future__ import annotations

import numpy as np

from ..fuzzy.batch import batch_consequents, batch_firing, batch_y_left, batch_y_right
from ..fuzzy.rules import N_PARAMS
from .base import check_batch_step
from .esaf2c import FUZZY_NAMES, FuzzyConfig, IT2FSMCConfig, rule_base_for


class BatchFuzzySlidingModeController:
    """N axes of ESAF2C, IT2-FSMC or T1-FSMC updated at once; ``params`` has shape (N, 54)."""

    def __init__(self, config: FuzzyConfig, n: int, axis: str = "x") -> None:
        if n < 1:
            raise ValueError(f"batch size n must be >= 1, got {n}")
        self.config = config
        self.axis = axis
        self.n = n
        self.name = FUZZY_NAMES[type(config)]
        self.rule_base = rule_base_for(config)
        self._smooth = not isinstance(config, IT2FSMCConfig)
        self._kappa = float(getattr(config, "kappa", 0.0))
        self._deadzone = float(getattr(config, "deadzone", 0.0))
        self._iota = float(getattr(config, "iota", 1.0))
        self.reset()

    def reset(self) -> None:
        """All consequents back to zero."""
        self.params = np.zeros((self.n, N_PARAMS))
        self.s = np.zeros(self.n)
        self.y_fuzzy = np.zeros(self.n)
        self.u_robust = np.zeros(self.n)

    def update(self, e: np.ndarray, edot: np.ndarray, dt: float) -> np.ndarray:
        """One step for N systems, eqs. (19), (7), (9)-(11), (23)-(30): e (m), edot (m/s), dt (s) -> u (m/s)."""
        e, edot = check_batch_step(e, edot, dt, self.n)
        c = self.config
        s = c.delta * e + edot
        ec = np.clip(e, -c.universe, c.universe)
        dc = np.clip(edot, -c.universe, c.universe)
        fl, fu = batch_firing(self.rule_base, ec, dc)
        yl, yr = batch_consequents(self.params, ec, dc)
        y = 0.5 * (batch_y_left(yl, fl, fu) + batch_y_right(yr, fl, fu))
        if self._smooth:
            robust = c.beta * np.clip(s / self._iota, -1.0, 1.0)
        else:
            robust = c.beta * np.sign(s)
        u_raw = y + robust
        u = np.clip(u_raw, -c.u_max, c.u_max)
        dz = self._deadzone
        s_dz = np.where(s > dz, s - dz, np.where(s < -dz, s + dz, 0.0))
        frozen = ((u_raw >= c.u_max) & (s > 0.0)) | ((u_raw <= -c.u_max) & (s < 0.0))
        s_dz = np.where(frozen, 0.0, s_dz)
        x = self._kappa * np.abs(s_dz) * dt
        leak = np.exp(-x)
        with np.errstate(invalid="ignore", divide="ignore"):
            step = np.where(x > 0.0, -np.expm1(-x) / x * dt, dt)
        g = c.lam * s_dz * step / (np.sum(fl, axis=1) + np.sum(fu, axis=1))
        phi = np.stack([np.ones(self.n), ec, dc], axis=1)
        p = self.params * leak[:, None]
        p += np.einsum("nks,nj->nksj", np.stack([fl, fu], axis=2), g[:, None] * phi).reshape(self.n, N_PARAMS)
        norm = np.sqrt(np.einsum("ij,ij->i", p, p))
        if np.any(norm > c.theta_max):
            p *= np.where(norm > c.theta_max, c.theta_max / np.maximum(norm, 1e-300), 1.0)[:, None]
        self.params = p
        self.s = s
        self.y_fuzzy = y
        self.u_robust = robust
        return u
