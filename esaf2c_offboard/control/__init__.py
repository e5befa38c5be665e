"""Axis controllers producing velocity commands (m/s, NED): ESAF2C, IT2-FSMC, T1-FSMC and PID. Pure computation.

``make_controller(name, axis, **overrides)`` returns a fresh controller with
``update(e, edot, dt) -> u``, ``reset()`` and a read-only ``state``.
"""

from __future__ import annotations

from .base import AxisController, BatchAxisController, ControllerState
from .batch import BatchFuzzySlidingModeController
from .esaf2c import (
    ESAF2CConfig,
    FuzzySlidingModeController,
    IT2FSMCConfig,
    T1FSMCConfig,
)
from .factory import (
    AXES,
    CONFIGS,
    NAMES,
    AxisControllerConfig,
    batch_controller_from_config,
    controller_config,
    controller_from_config,
    make_batch_controller,
    make_controller,
    shipped_defaults,
)
from .pid import BatchPIDController, PIDConfig, PIDController

__all__ = [
                      "AXES",
                      "CONFIGS",
                      "NAMES",
                      "AxisController",
                      "BatchAxisController",
                      "BatchFuzzySlidingModeController",
                      "BatchPIDController",
                      "AxisControllerConfig",
                      "ControllerState",
                      "ESAF2CConfig",
                      "FuzzySlidingModeController",
                      "IT2FSMCConfig",
                      "PIDConfig",
                      "PIDController",
                      "T1FSMCConfig",
                      "batch_controller_from_config",
                      "controller_config",
                      "controller_from_config",
                      "make_batch_controller",
                      "make_controller",
                      "shipped_defaults",
]
