"""The one small interface every axis controller implements, its state view, and shared helpers.

One controller per axis. ``e = x_d - x`` (m) along the axis, ``edot`` its rate (m/s; computed
by the caller from the measured velocity and the reference rate, the controller never
differentiates ``e``), ``dt`` the step (s); ``update`` returns the velocity command ``u``
(m/s) along the same axis, positive ``e`` asking for positive ``u``. Axes are NED.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class ControllerState:
    """Read-only snapshot of a controller after its last ``update``, for logs and plots.

    ``s`` is the sliding variable S of eq. (19) (paper symbol, also readable as ``S``),
    ``y_fuzzy`` the defuzzified fuzzy output of eq. (11) and ``y_l``/``y_r`` its type-reduced
    interval (m/s), ``u_robust`` the robust term of eq. (23)/(25) (m/s), ``u`` the clamped
    command (m/s), ``params`` the 54 consequent coefficients rule by rule as
    (v0l, v1l, v2l, v0r, v1r, v2r), ``f_lower``/``f_upper`` the 9 firing intervals,
    ``integral`` the PID integral of e (m s). A PID leaves the fuzzy fields at 0 / ().
    """

    e: float = 0.0
    edot: float = 0.0
    s: float = 0.0
    y_fuzzy: float = 0.0
    y_l: float = 0.0
    y_r: float = 0.0
    u_robust: float = 0.0
    u: float = 0.0
    params: tuple[float, ...] = ()
    f_lower: tuple[float, ...] = ()
    f_upper: tuple[float, ...] = ()
    integral: float = 0.0
    adapting: bool = False

    @property
    def S(self) -> float:
        """The sliding variable S of eq. (19), alias of ``s``."""
        return self.s


@runtime_checkable
class AxisController(Protocol):
    """A single-axis position controller producing a velocity command (m/s)."""

    name: str
    axis: str

    def update(self, e: float, edot: float, dt: float) -> float:
        """One control step: error (m), error rate (m/s), step (s) -> velocity command (m/s)."""
        ...

    def reset(self) -> None:
        """Back to the initial state (zero consequents, zero integral)."""
        ...

    @property
    def state(self) -> ControllerState:
        """Snapshot after the last update."""
        ...


@runtime_checkable
class BatchAxisController(Protocol):
    """N independent single-axis controllers updated at once: arrays of shape (N,)."""

    name: str
    axis: str
    n: int

    def update(self, e: np.ndarray, edot: np.ndarray, dt: float | np.ndarray) -> np.ndarray:
        """One step for all N systems: e (m), edot (m/s), dt (s: one, or one per system, 0 = not stepped)
        -> u (m/s), each of shape (N,)."""
        ...

    def states(self) -> list[ControllerState]:
        """Every system after its last step (what a batch keeps per system; the other fields 0 / ())."""
        ...

    def reset(self) -> None:
        """Back to the initial state."""
        ...


def check_step(e: float, edot: float, dt: float) -> None:
    """ValueError unless e, edot and dt are finite and dt > 0."""
    if not (math.isfinite(e) and math.isfinite(edot) and math.isfinite(dt)) or dt <= 0.0:
        for name, value in (("e", e), ("edot", edot), ("dt", dt)):
            if not math.isfinite(value):
                raise ValueError(f"update: {name} must be finite, got {value!r}")
        raise ValueError(f"update: dt must be > 0 s, got {dt!r}")


def check_batch_step(e: np.ndarray, edot: np.ndarray, dt: float | np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``e`` and ``edot`` as float arrays of shape (n,), ValueError on a wrong shape, a non-finite value or a bad dt.

    ``dt`` is one step for every system (s, > 0) or one per system, shape (n,), each >= 0: a system given 0 is
    not stepped (a swarm's vehicle whose position did not arrive), its state stays as it was.
    """
    e = np.asarray(e, dtype=float)
    edot = np.asarray(edot, dtype=float)
    for name, a in (("e", e), ("edot", edot)):
        if a.shape != (n,):
            raise ValueError(f"update: {name} must have shape ({n},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"update: {name} contains non-finite values")
    if isinstance(dt, np.ndarray):
        if dt.shape != (n,) or not np.all(np.isfinite(dt)) or np.any(dt < 0.0):
            raise ValueError(f"update: a dt array must have shape ({n},) with finite values >= 0 s, got {dt!r}")
    elif not math.isfinite(dt) or dt <= 0.0:
        raise ValueError(f"update: dt must be finite and > 0 s, got {dt!r}")
    return e, edot


def validate_config(cfg: object, positive: tuple[str, ...], non_negative: tuple[str, ...] = ()) -> None:
    """ValueError naming the field unless every float field is finite, and the listed ones > 0 / >= 0."""
    kind = type(cfg).__name__
    for f in fields(cfg):  # type: ignore[arg-type]
        value = getattr(cfg, f.name)
        if isinstance(value, bool) or f.type in ("str", str):
            continue
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"{kind}.{f.name} must be a finite number, got {value!r}")
    for name in positive:
        if getattr(cfg, name) <= 0.0:
            raise ValueError(f"{kind}.{name} must be > 0, got {getattr(cfg, name)!r}")
    for name in non_negative:
        if getattr(cfg, name) < 0.0:
            raise ValueError(f"{kind}.{name} must be >= 0, got {getattr(cfg, name)!r}")
