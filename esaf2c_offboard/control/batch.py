"""Batched fuzzy sliding-mode controllers: N independent axes with one config, numpy over the 9 rules.

The same equations as :class:`~esaf2c_offboard.control.esaf2c.FuzzySlidingModeController`
(see its module docstring for the adaptive law and the variants); type reduction evaluates
every switch point at once (:mod:`esaf2c_offboard.fuzzy.batch`), which gives EIASC's optimum.
The parameters are stored rule-major, shape (54, N), so that every per-rule step is one
contiguous operation over the N systems, updated in place with preallocated work arrays;
``params`` gives a (N, 54) copy.
Units: e in m, edot in m/s, u in m/s; arrays of shape (N,).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..fuzzy.batch import clamp, consequents_rm, firing_rm, type_reduce_rm
from ..fuzzy.rules import N_PARAMS, N_RULES, RuleBase
from .base import ControllerState, check_batch_step
from .esaf2c import FuzzyConfig, FuzzyVariant

#: a constant of the update: one for every system, or one per system (N,) in a stacked batch
Value = float | np.ndarray


@dataclass(frozen=True)
class RowPartition:
    """A :class:`~esaf2c_offboard.fuzzy.sets.Partition`'s values per system, for a stacked batch (arrays (N,))."""

    universe: np.ndarray
    half_width: np.ndarray
    plateau: np.ndarray
    lower_plateau: np.ndarray
    type1: bool


@dataclass(frozen=True)
class RowRuleBase:
    """A rule base whose partition's values differ per system (what :func:`~esaf2c_offboard.fuzzy.batch.firing_rm`
    reads of a :class:`~esaf2c_offboard.fuzzy.rules.RuleBase`)."""

    partition: RowPartition
    t_norm: str


@dataclass(frozen=True)
class UpdateConstants:
    """The config and variant values the update reads (units of :class:`~.esaf2c.FuzzyConfig`)."""

    delta: Value
    universe: Value
    beta: Value
    u_max: Value
    lam: Value
    theta_max: Value
    iota: Value
    deadzone: Value
    kappa: Value
    smooth: bool
    rule_base: RuleBase | RowRuleBase

    @classmethod
    def of(cls, configs: Sequence[FuzzyConfig], n: int) -> UpdateConstants:
        """The constants of one config (floats), or of several stacked (each repeated over its ``n`` systems)."""
        variants = [FuzzyVariant.of(c) for c in configs]
        if len({(v.name, v.rule_base.t_norm) for v in variants}) != 1:
            raise ValueError("a stacked batch needs one controller type and one t-norm, got "
                             + ", ".join(f"{v.name} ({v.rule_base.t_norm})" for v in variants))

        def per_row(values: list[float]) -> Value:
            return values[0] if len(values) == 1 else np.repeat(np.asarray(values, dtype=float), n)

        parts = [v.rule_base.partition for v in variants]

        def rows(name: str) -> np.ndarray:
            return np.repeat(np.asarray([getattr(p, name) for p in parts], dtype=float), n)

        rule_base: RuleBase | RowRuleBase = variants[0].rule_base if len(configs) == 1 else RowRuleBase(
            RowPartition(rows("universe"), rows("half_width"), rows("plateau"), rows("lower_plateau"),
                         parts[0].type1),
            variants[0].rule_base.t_norm)
        return cls(**{f: per_row([float(getattr(c, f)) for c in configs])
                      for f in ("delta", "universe", "beta", "u_max", "lam", "theta_max")},
                   **{f: per_row([float(getattr(v, f)) for v in variants]) for f in ("iota", "deadzone", "kappa")},
                   smooth=variants[0].smooth, rule_base=rule_base)


class BatchFuzzySlidingModeController:
    """N axes of ESAF2C, IT2-FSMC or T1-FSMC updated at once; ``params`` has shape (N, 54)."""

    def __init__(self, config: FuzzyConfig, n: int, axis: str = "x") -> None:
        if n < 1:
            raise ValueError(f"batch size n must be >= 1, got {n}")
        self.config = config
        self.variant = FuzzyVariant.of(config)
        self.name = self.variant.name
        self.axis = axis
        self.n = n
        self._k = UpdateConstants.of([config], n)
        self.reset()

    @classmethod
    def stacked(cls, configs: Sequence[FuzzyConfig], n: int, axes: str = "xyz") -> BatchFuzzySlidingModeController:
        """One batch of ``len(configs) * n`` systems: config k (axis ``axes[k]``) flies systems k n to (k + 1) n - 1.

        One controller type and t-norm; the other values may differ per config. A swarm flies its vehicles'
        three axes as one batch: the update costs a numpy call per operation whatever the batch size, so one
        call over 3 N systems takes about half the time of three over N (a swarm's latency). Its ``config`` and
        ``variant`` are the first config's; the update reads every config's values.
        """
        ctrl = cls(configs[0], n * len(configs), axes)
        ctrl._k = UpdateConstants.of(list(configs), n)
        return ctrl

    @property
    def params(self) -> np.ndarray:
        """A copy of the 54 consequent coefficients of each system, shape (N, 54), rule by rule as (v0l, ..., v2r).

        A copy, so that a value read between steps stays as it was; assign to set them.
        """
        return np.ascontiguousarray(self._params_rm.T)

    @params.setter
    def params(self, value: np.ndarray) -> None:
        value = np.asarray(value, dtype=float)
        if value.shape != (self.n, N_PARAMS):
            raise ValueError(f"params must have shape ({self.n}, {N_PARAMS}), got {value.shape}")
        self._params_rm = np.ascontiguousarray(value.T)

    def reset(self) -> None:
        """All consequents back to zero."""
        self._params_rm = np.zeros((N_PARAMS, self.n))
        self._phi = np.empty((3, self.n))  # regressor [1, e, edot], inputs clamped to the universe
        self._phi[0] = 1.0
        self._weights = np.empty((N_RULES, 2, self.n))
        self._scratch = np.empty((N_RULES, 2, self.n))
        self.s = np.zeros(self.n)
        self.y_fuzzy = np.zeros(self.n)
        self.u_robust = np.zeros(self.n)

    def update(self, e: np.ndarray, edot: np.ndarray, dt: float | np.ndarray) -> np.ndarray:
        """One step for N systems, eqs. (19), (7), (9)-(11), (23)-(30): e (m), edot (m/s), dt (s) -> u (m/s).

        ``dt`` may be one per system; a system given 0 is not stepped: the adaptive law moves its consequents by
        dt, so they stay as they were.
        """
        e, edot = check_batch_step(e, edot, dt, self.n)
        c = v = self._k
        n = self.n
        s = c.delta * e
        s += edot
        phi = self._phi
        clamp(e, -c.universe, c.universe, out=phi[1])
        clamp(edot, -c.universe, c.universe, out=phi[2])
        fl, fu = firing_rm(v.rule_base, phi[1:])
        p = self._params_rm
        yl, yr = consequents_rm(p, phi)
        y_l, y_r = type_reduce_rm(yl, yr, fl, fu)
        y = y_l + y_r
        y *= 0.5
        if v.smooth:
            robust = s / v.iota
            clamp(robust, -1.0, 1.0, out=robust)
        else:
            robust = np.sign(s)
        robust *= c.beta
        u_raw = y + robust
        u = clamp(u_raw, -c.u_max, c.u_max)
        dz = v.deadzone
        s_dz = s - clamp(s, -dz, dz)
        frozen = ((u_raw >= c.u_max) & (s > 0.0)) | ((u_raw <= -c.u_max) & (s < 0.0))
        s_dz[frozen] = 0.0
        x = np.abs(s_dz)
        x *= v.kappa
        x *= dt
        with np.errstate(invalid="ignore", divide="ignore"):
            step = np.where(x > 0.0, -np.expm1(-x) / x * dt, dt)
        g = c.lam * s_dz * step / (np.sum(fl, axis=0) + np.sum(fu, axis=0))
        w = self._weights
        np.multiply(fl, g, out=w[:, 0])
        np.multiply(fu, g, out=w[:, 1])
        p *= np.exp(-x)
        by_term = p.reshape(N_RULES, 2, 3, n)
        by_term[:, :, 0] += w
        for j in (1, 2):
            by_term[:, :, j] += np.multiply(w, phi[j], out=self._scratch)
        norm = np.sqrt(np.einsum("kn,kn->n", p, p))
        if np.any(norm > c.theta_max):
            p *= np.where(norm > c.theta_max, c.theta_max / np.maximum(norm, 1e-300), 1.0)
        if isinstance(dt, np.ndarray):   # systems not stepped (dt 0) keep what their last step showed
            stepped = dt > 0.0
            s, y, robust = (np.where(stepped, new, old) for new, old in
                            ((s, self.s), (y, self.y_fuzzy), (robust, self.u_robust)))
        self.s = s
        self.y_fuzzy = y
        self.u_robust = robust
        return u

    def states(self) -> list[ControllerState]:
        """Every system after its last step: S, the fuzzy output, the robust term and the 54 consequents."""
        return [ControllerState(s=s, y_fuzzy=y, u_robust=r, params=tuple(p)) for s, y, r, p in
                zip(self.s.tolist(), self.y_fuzzy.tolist(), self.u_robust.tolist(), self._params_rm.T.tolist())]
