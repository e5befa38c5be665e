"""Scalar and batch twins for ``esaf2c-study bench``: one step of each form, the batch one at N = 1.

The scalar forms exist for the app's one-vehicle control step and the SITL's plant at 250 Hz times its
speed-up; the batch forms for the study, the tuner and a swarm. ``twin_<part>_scalar_us`` and
``twin_<part>_batch1_us`` (medians, us) say whether the batch form at N = 1 could stand in for the scalar
one: parts ``esaf2c`` and ``pid`` (one axis update), ``predictor`` (record and predict), ``plant`` (4 ms of
the SITL's quadrotor: body and onboard loops, four 1 ms substeps) and ``path`` (the control path's step).
The two forms are timed in alternating rounds, so a change of machine load meets both.
"""

from __future__ import annotations

import functools
import statistics
import time
from collections.abc import Callable

import numpy as np

from esaf2c_offboard.config import AppConfig
from esaf2c_offboard.control import make_batch_controller, make_controller
from esaf2c_offboard.control.path import BatchControlPath, ControlPath
from esaf2c_offboard.control.predictor import BatchPredictor, Predictor
from sim_bridge.autopilot.plant import Quadrotor, QuadrotorBatch
from sim_bridge.world.environment import EnvironmentConfig
from sim_bridge.world.params import VehicleParams

PARTS = ("esaf2c", "pid", "predictor", "plant", "path")
#: the figures :func:`suite` returns (``esaf2c-study bench --only twin`` selects them)
FIGURES = tuple(f"twin_{p}_{form}_us" for p in PARTS for form in ("scalar", "batch1"))

_HOVER_NED_M = (0.0, 0.0, -1.0)


def _mean_us(step: Callable[[], object], loops: int) -> float:
    t0 = time.perf_counter_ns()
    for _ in range(loops):
        step()
    return (time.perf_counter_ns() - t0) / loops / 1e3


def _pair(scalar: Callable[[], object], batch: Callable[[], object], rounds: int, loops: int) -> tuple[float, float]:
    """Median over ``rounds`` alternating rounds of the mean step time of each form (us)."""
    a, b = [], []
    for _ in range(rounds):
        a.append(_mean_us(scalar, loops))
        b.append(_mean_us(batch, loops))
    return statistics.median(a), statistics.median(b)


def _steps() -> dict[str, tuple[Callable[[], object], Callable[[], object]]]:
    """(scalar step, batch step at N = 1) of each part, on the app's default config and the default vehicle."""
    cfg = AppConfig()
    settings = cfg.loop.path_settings(cfg.vehicle.velocity_limits(), cfg.vehicle.max_accel_mps2)
    period_s = settings.period_s
    e1, edot1 = np.array([0.3]), np.array([-0.1])
    u1, pos1, vel1 = np.array([[0.1, 0.0, 0.0]]), np.array([[0.01, 0.0, -0.99]]), np.zeros((1, 3))
    steps: dict[str, tuple[Callable[[], object], Callable[[], object]]] = {}
    for name in ("esaf2c", "pid"):
        c, bc = make_controller(name, "x"), make_batch_controller(name, "x", 1)
        steps[name] = (functools.partial(c.update, 0.3, -0.1, period_s), functools.partial(bc.update, e1, edot1,
                                                                                          period_s))
    model = settings.initial_model()
    pred, bpred = Predictor(model), BatchPredictor(1, model, period_s)
    clock = [0.0]

    def predictor_step() -> object:
        clock[0] += period_s
        pred.record(clock[0], (0.1, 0.0, 0.0))
        return pred.predict(clock[0], _HOVER_NED_M, (0.0, 0.0, 0.0))

    def batch_predictor_step() -> object:
        bpred.record(u1)
        return bpred.predict(pos1, vel1)

    steps["predictor"] = (predictor_step, batch_predictor_step)
    params, env = VehicleParams(), EnvironmentConfig()
    quad, quads = Quadrotor(params, env, 0, _HOVER_NED_M), QuadrotorBatch(params, env, [0], np.array([_HOVER_NED_M]))
    cmd1 = np.array([[0.2, 0.0, 0.0]])
    steps["plant"] = (lambda: quad.step((0.2, 0.0, 0.0), 0.004), lambda: quads.step(cmd1, 0.004))
    path = ControlPath(settings, [make_controller("esaf2c", a) for a in "xyz"])
    bpath = BatchControlPath(settings, [[(slice(None), make_batch_controller("esaf2c", a, 1))] for a in "xyz"], 1)
    mission = [0.0]

    def path_step() -> object:
        mission[0] += period_s
        return path.step(mission[0], (0.01, 0.0, -0.99), (0.0, 0.0, 0.0), mission[0],
                         lambda t: (_HOVER_NED_M, (0.0, 0.0, 0.0)), period_s)

    def batch_path_step() -> object:
        return bpath.step(pos1, vel1, 0.0, lambda t, lead: (np.array([_HOVER_NED_M]), np.zeros((1, 3))))

    steps["path"] = (path_step, batch_path_step)
    return steps


def suite(quick: bool) -> dict[str, float]:
    """The twins' figures (see the module docstring); ``quick``: few rounds, noisy numbers."""
    rounds, loops = (3, 5) if quick else (15, 200)
    out = {}
    for part, (scalar, batch) in _steps().items():
        out[f"twin_{part}_scalar_us"], out[f"twin_{part}_batch1_us"] = _pair(scalar, batch, rounds, loops)
    return out
