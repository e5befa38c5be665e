"""Build axis controllers by name and axis from the shipped defaults (``defaults.toml``) plus overrides."""

from __future__ import annotations

import dataclasses
import functools
import tomllib
from importlib import resources
from typing import Any

from .base import AxisController, BatchAxisController
from .batch import BatchFuzzySlidingModeController
from .esaf2c import (
    ESAF2CConfig,
    FuzzySlidingModeController,
    IT2FSMCConfig,
    T1FSMCConfig,
)
from .pid import BatchPIDController, PIDConfig, PIDController

#: the gains and limits of one axis controller, any of the four
AxisControllerConfig = ESAF2CConfig | IT2FSMCConfig | T1FSMCConfig | PIDConfig

#: controller name -> config class.
CONFIGS: dict[str, type[AxisControllerConfig]] = {"esaf2c": ESAF2CConfig, "it2fsmc": IT2FSMCConfig,
                                                  "t1fsmc": T1FSMCConfig, "pid": PIDConfig}
NAMES = tuple(CONFIGS)
AXES = ("x", "y", "z")


@functools.lru_cache(maxsize=1)
def shipped_defaults() -> dict[str, dict[str, dict[str, Any]]]:
    """The package's ``defaults.toml``: name -> axis -> field -> value (read once)."""
    text = resources.files(__package__).joinpath("defaults.toml").read_text(encoding="utf-8")
    return tomllib.loads(text)


def controller_config(name: str, axis: str, **overrides: Any) -> AxisControllerConfig:
    """The frozen config of controller ``name`` on ``axis`` (x, y, z; NED) with ``overrides`` applied.

    ValueError naming an unknown name, axis or parameter (listing the valid ones) or a bad value.
    """
    if name not in CONFIGS:
        raise ValueError(f"unknown controller name {name!r}; valid: {', '.join(NAMES)}")
    if axis not in AXES:
        raise ValueError(f"unknown axis {axis!r}; valid: {', '.join(AXES)}")
    cls = CONFIGS[name]
    valid = [f.name for f in dataclasses.fields(cls)]
    for key in overrides:
        if key not in valid:
            raise ValueError(f"unknown parameter {key!r} for controller {name!r}; valid: {', '.join(valid)}")
    values = {k: v for k, v in shipped_defaults().get(name, {}).get(axis, {}).items() if k in valid}
    values.update(overrides)
    return cls(**values)


def controller_from_config(config: AxisControllerConfig, axis: str = "x") -> AxisController:
    """A fresh scalar controller for ``config`` (its type picks esaf2c / it2fsmc / t1fsmc / pid)."""
    if isinstance(config, PIDConfig):
        return PIDController(config, axis)
    if isinstance(config, (ESAF2CConfig, IT2FSMCConfig, T1FSMCConfig)):
        return FuzzySlidingModeController(config, axis)
    raise ValueError(f"not a controller config: {type(config).__name__}")


def batch_controller_from_config(config: AxisControllerConfig, n: int, axis: str = "x") -> BatchAxisController:
    """A fresh batch of ``n`` controllers for ``config``."""
    if isinstance(config, PIDConfig):
        return BatchPIDController(config, n, axis)
    if isinstance(config, (ESAF2CConfig, IT2FSMCConfig, T1FSMCConfig)):
        return BatchFuzzySlidingModeController(config, n, axis)
    raise ValueError(f"not a controller config: {type(config).__name__}")


def make_controller(name: str, axis: str, **overrides: Any) -> AxisController:
    """A fresh controller ``name`` (esaf2c, it2fsmc, t1fsmc, pid) for ``axis`` with shipped defaults + overrides."""
    return controller_from_config(controller_config(name, axis, **overrides), axis)


def make_batch_controller(name: str, axis: str, n: int, **overrides: Any) -> BatchAxisController:
    """``n`` independent controllers updated at once: ``update(e[N], edot[N], dt) -> u[N]``."""
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"batch size n must be an int >= 1, got {n!r}")
    return batch_controller_from_config(controller_config(name, axis, **overrides), n, axis)
