"""ESAF2C and its fuzzy sliding-mode comparison controllers (IT2-FSMC, T1-FSMC), one axis each.

u = y + u_robust, clamped to +-u_max (eq. 26), with y the defuzzified output (eq. 11) of the
9-rule IT2 TSK base (Table 1) reduced by EIASC (eqs. 9-10) on the inputs (e, edot) clamped to
the universe, and S = delta e + edot (eq. 19). Units: e in m, edot in m/s, u in m/s.

Adaptation (eqs. 27-30) is continuous-time and multiplied by dt, so ``lam`` is per second
and the law does not depend on the rate (the paper's discrete eq. (29) folds Ts = 0.01 in):
    dv/dt = lam * s_dz * W * phi - kappa * |s_dz| * v,
with eq. (29)'s weights W_l,i = f_lower_i / sum(f_upper + f_lower), W_r,i = f_upper_i / sum(...),
regressor phi = [1, e, edot] (clamped to the universe) for (v0, v1, v2), and
s_dz = S - deadzone * sat(S / deadzone)
(the paper's s_nabla: zero inside the dead zone, so adaptation and leakage stop there).
Eq. (30) as printed sets v to zero inside the boundary layer and drops the "v(t) +" term; we
take the reading under which the Lyapunov proof (33)-(34) holds. ``deadzone`` is its own
parameter, not iota: a dead zone as wide as iota freezes a transient-learned bias and leaves an
offset of about iota / delta. Each step solves this linear ODE exactly with S, W and phi held
over the step (v <- v exp(-x) + lam s_dz W phi (1 - exp(-x)) / (kappa |s_dz|), x = kappa |s_dz| dt),
so it is stable for any dt and has the continuous law's equilibrium. Adaptation freezes while
the output saturates at +-u_max in the direction of S (anti-windup), and the 54 parameters are
projected onto the ball of radius ``theta_max``. Consequents start at zero (paper, Section VI).

Variants (the paper's comparison): ESAF2C has the dead zone, leakage and beta sat(S / iota)
(eq. 25). IT2-FSMC is the same IT2 structure without them: no dead zone, no leakage and
beta sgn(S) (eqs. 23-24). T1-FSMC keeps ESAF2C's enhancements but uses type-1 sets
(lower = upper, so EIASC reduces to the weighted average), so the comparison with ESAF2C
isolates the footprint of uncertainty. IT2-FSMC keeps the output clamp, anti-windup and
projection: they are safety bounds of this implementation, not the paper's enhancements.

Scalar path for speed (the app calls it at 100-250 Hz with a 25 us budget per axis): plain
Python floats and lists, no numpy; the batch path (:mod:`.batch`) implements the same
equations over arrays of shape (N, 9).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from ..fuzzy.reduce import eiasc
from ..fuzzy.rules import N_PARAMS, T_NORMS, RuleBase, consequents
from ..fuzzy.sets import Partition
from .base import ControllerState, check_step, validate_config


def _check_fuzzy(cfg: FuzzyConfig) -> None:
    """Field validation shared by the fuzzy configs, ValueError naming the field."""
    names = {f.name for f in fields(cfg)}
    positive = tuple(n for n in ("delta", "lam", "beta", "u_max", "theta_max", "universe", "set_half_width",
                                 "iota") if n in names)
    non_negative = tuple(n for n in ("set_plateau", "set_lower_plateau", "kappa", "deadzone") if n in names)
    validate_config(cfg, positive=positive, non_negative=non_negative)
    kind = type(cfg).__name__
    if cfg.t_norm not in T_NORMS:
        raise ValueError(f"{kind}.t_norm must be one of {T_NORMS}, got {cfg.t_norm!r}")
    if cfg.set_lower_plateau > cfg.set_plateau:
        raise ValueError(f"{kind}.set_lower_plateau must be <= set_plateau = {cfg.set_plateau}, "
                         f"got {cfg.set_lower_plateau}")
    if cfg.set_half_width <= cfg.set_plateau:
        raise ValueError(f"{kind}.set_half_width must be > set_plateau = {cfg.set_plateau}, got {cfg.set_half_width}")
    if cfg.set_half_width <= 0.5 * cfg.universe:
        raise ValueError(f"{kind}.set_half_width must be > universe / 2 = {0.5 * cfg.universe} so that some rule "
                         f"fires everywhere, got {cfg.set_half_width}")


@dataclass(frozen=True)
class ESAF2CConfig:
    """ESAF2C tunables: delta (1/s, eq. 19), lam (1/s, eq. 29), kappa (s/m, eq. 30), iota (m/s, eq. 25),
    beta (m/s, eq. 23), deadzone (m/s, on S), u_max (m/s), theta_max (ball radius of the 54 parameters),
    universe / set_half_width / set_plateau / set_lower_plateau (input range and N/Z/P breakpoints, m or
    m/s: the upper and lower plateaus bound the footprint of uncertainty), t_norm.

    The paper gives delta (x 0.8, y 0.7, z 1.1) and the universe [-5, 5]; the other defaults are ours.
    """

    delta: float = 0.8
    lam: float = 5.0
    kappa: float = 0.1
    iota: float = 0.2
    beta: float = 0.2
    deadzone: float = 0.005
    u_max: float = 1.0
    theta_max: float = 5.0
    universe: float = 5.0
    set_half_width: float = 5.0
    set_plateau: float = 1.0
    set_lower_plateau: float = 0.0
    t_norm: str = "product"

    def __post_init__(self) -> None:
        _check_fuzzy(self)


@dataclass(frozen=True)
class IT2FSMCConfig:
    """IT2-FSMC tunables: the ESAF2C structure without dead zone, leakage or boundary layer (robust beta sgn(S))."""

    delta: float = 0.8
    lam: float = 5.0
    beta: float = 0.2
    u_max: float = 1.0
    theta_max: float = 5.0
    universe: float = 5.0
    set_half_width: float = 5.0
    set_plateau: float = 1.0
    set_lower_plateau: float = 0.0
    t_norm: str = "product"

    def __post_init__(self) -> None:
        _check_fuzzy(self)


@dataclass(frozen=True)
class T1FSMCConfig(ESAF2CConfig):
    """T1-FSMC tunables: ESAF2C's fields with type-1 sets; ``set_plateau`` is the type-1 plateau.

    Default plateau 0.5: the middle of the IT2 sets' footprint (lower plateau 0, upper plateau 1).
    A type-1 set has no footprint, so ``set_lower_plateau`` must stay 0 (it is inherited, not used).
    """

    set_plateau: float = 0.5

    def __post_init__(self) -> None:
        _check_fuzzy(self)
        if self.set_lower_plateau != 0.0:
            raise ValueError("T1FSMCConfig.set_lower_plateau: a type-1 set has no footprint of uncertainty "
                             f"(lower = upper = set_plateau); leave it 0, got {self.set_lower_plateau}")


FuzzyConfig = ESAF2CConfig | IT2FSMCConfig | T1FSMCConfig

#: config class -> controller name.
FUZZY_NAMES: dict[type, str] = {ESAF2CConfig: "esaf2c", IT2FSMCConfig: "it2fsmc", T1FSMCConfig: "t1fsmc"}


def rule_base_for(config: FuzzyConfig) -> RuleBase:
    """The rule base a config describes (type-1 sets for T1-FSMC)."""
    return RuleBase(Partition(config.universe, config.set_half_width, config.set_plateau,
                              type1=isinstance(config, T1FSMCConfig), lower_plateau=config.set_lower_plateau),
                    config.t_norm)


@dataclass(frozen=True, slots=True)
class FuzzyVariant:
    """What makes a fuzzy sliding-mode controller ESAF2C, IT2-FSMC or T1-FSMC, read once from its config.

    ``rule_base``: type-1 sets for T1-FSMC, and the t-norm (the product of eq. 7, or the minimum).
    ``smooth``: the robust term is beta sat(S / iota) (eq. 25), else beta sgn(S) (eqs. 23-24, IT2-FSMC).
    ``iota`` (m/s), ``deadzone`` (m/s, on S) and the leakage ``kappa`` (s/m) come from the config; IT2-FSMC has
    none of them: no boundary layer (iota 1, unused), no dead zone and no leakage (both 0).
    """

    name: str
    rule_base: RuleBase
    smooth: bool
    iota: float
    deadzone: float
    kappa: float

    @classmethod
    def of(cls, config: FuzzyConfig) -> FuzzyVariant:
        """The variant ``config``'s type names, with its rule base and robust-term, dead-zone and leakage values."""
        return cls(name=FUZZY_NAMES[type(config)], rule_base=rule_base_for(config),
                   smooth=not isinstance(config, IT2FSMCConfig), iota=float(getattr(config, "iota", 1.0)),
                   deadzone=float(getattr(config, "deadzone", 0.0)), kappa=float(getattr(config, "kappa", 0.0)))


class FuzzySlidingModeController:
    """One axis of ESAF2C, IT2-FSMC or T1-FSMC (chosen by the config's type); see the module docstring."""

    def __init__(self, config: FuzzyConfig = ESAF2CConfig(), axis: str = "x") -> None:
        self.config = config
        self.variant = FuzzyVariant.of(config)
        self.name = self.variant.name
        self.axis = axis
        self.reset()

    def reset(self) -> None:
        """Consequents back to zero (paper), last-step values cleared."""
        self._params = [0.0] * N_PARAMS
        self._fl: list[float] = []
        self._fu: list[float] = []
        self._last = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False)

    @property
    def params(self) -> tuple[float, ...]:
        """The 54 consequent coefficients, rule by rule (v0l, v1l, v2l, v0r, v1r, v2r)."""
        return tuple(self._params)

    def set_params(self, params: tuple[float, ...] | list[float]) -> None:
        """Replace the 54 consequent coefficients (e.g. warm start from a log); ValueError on a bad count or value."""
        values = [float(v) for v in params]
        if len(values) != N_PARAMS or not all(math.isfinite(v) for v in values):
            raise ValueError(f"set_params needs {N_PARAMS} finite numbers, got {len(values)}")
        self._params = values

    def update(self, e: float, edot: float, dt: float) -> float:
        """One step, eqs. (19), (7), (9)-(11), (23)-(30): e (m), edot (m/s), dt (s) -> velocity command (m/s)."""
        check_step(e, edot, dt)
        c = self.config
        s = c.delta * e + edot
        lim = c.universe
        ec = -lim if e < -lim else (lim if e > lim else e)
        dc = -lim if edot < -lim else (lim if edot > lim else edot)
        v = self.variant
        fl, fu = v.rule_base.firing(ec, dc)
        p = self._params
        yl, yr = consequents(p, ec, dc)
        y_l, y_r = eiasc(fl, fu, yl, yr)
        y = 0.5 * (y_l + y_r)
        if v.smooth:
            r = s / v.iota
            robust = c.beta * (-1.0 if r < -1.0 else (1.0 if r > 1.0 else r))
        else:
            robust = c.beta if s > 0.0 else (-c.beta if s < 0.0 else 0.0)
        u_raw = y + robust
        u_max = c.u_max
        u = -u_max if u_raw < -u_max else (u_max if u_raw > u_max else u_raw)
        dz = v.deadzone
        s_dz = s - dz if s > dz else (s + dz if s < -dz else 0.0)
        adapting = s_dz != 0.0 and not ((u_raw >= u_max and s > 0.0) or (u_raw <= -u_max and s < 0.0))
        if adapting:
            if v.kappa > 0.0:
                x = v.kappa * abs(s_dz) * dt
                leak = math.exp(-x)
                step = -math.expm1(-x) / x * dt
            else:
                leak = 1.0
                step = dt
            g = c.lam * s_dz * step / (sum(fl) + sum(fu))
            j = 0
            for i in range(9):
                gl = g * fl[i]
                gr = g * fu[i]
                p[j] = p[j] * leak + gl
                p[j + 1] = p[j + 1] * leak + gl * ec
                p[j + 2] = p[j + 2] * leak + gl * dc
                p[j + 3] = p[j + 3] * leak + gr
                p[j + 4] = p[j + 4] * leak + gr * ec
                p[j + 5] = p[j + 5] * leak + gr * dc
                j += 6
            norm = math.hypot(*p)
            if norm > c.theta_max:
                scale = c.theta_max / norm
                for j in range(N_PARAMS):
                    p[j] *= scale
        self._fl = fl
        self._fu = fu
        self._last = (e, edot, s, y, y_l, y_r, robust, u, adapting)
        return u

    @property
    def state(self) -> ControllerState:
        """Snapshot after the last update, built on access."""
        e, edot, s, y, y_l, y_r, robust, u, adapting = self._last
        return ControllerState(e=e, edot=edot, s=s, y_fuzzy=y, y_l=y_l, y_r=y_r, u_robust=robust, u=u,
                               params=tuple(self._params), f_lower=tuple(self._fl), f_upper=tuple(self._fu),
                               adapting=adapting)
