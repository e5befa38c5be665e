"""The embedded control path (``esaf2c_offboard.embed``) flies RotorPy's Crazyflie in its ``cmd_vel`` mode.

RotorPy's ``cmd_vel`` is a velocity P loop (k_v = 10 1/s) without integral action against rotor drag: the plant
``no_integral`` and ``fast_loop`` of the tuner stand for. Its world frame is taken as ENU (NED = (y, x, -z)).
Constant wind is RotorPy's ``ConstantWind``; the Dryden gusts are ``sim_bridge.world.wind``'s (MIL-F-8785C, w20
2 m/s) behind RotorPy's wind interface, because RotorPy's own ``DrydenGust`` needs torch. RotorPy integrates
one RK23 step per 10 ms control step (``first_step``, loose tolerances): a few seconds a flight.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from esaf2c_offboard.config import controller_params, load_config
from esaf2c_offboard.control import AXES, controller_from_config
from esaf2c_offboard.control.path import ControlPath
from esaf2c_offboard.embed import make_control_path
from sim_bridge.world.wind import DrydenDiscrete, WindConfig

DT = 0.01
DURATION_S = 12.0
STEP_AT_S = 2.0   # the last 5 s are the second half of the 10 s after the step
HOVER_NED_M, TARGET_NED_M = (0.0, 0.0, -1.0), (0.7, 0.8, -1.2)
PLAIN_PID = ["controller.name=pid", *(f"controller.{a}.{k}={v}" for a in AXES
                                       for k, v in (("kp", 2.0), ("ki", 0.1), ("kd", 0.5)))]
CONTROLLERS = {"esaf2c": ["controller.name=esaf2c"], "it2fsmc": ["controller.name=it2fsmc"],
               "t1fsmc": ["controller.name=t1fsmc"], "pid": ["controller.name=pid"], "plain_pid": PLAIN_PID}


def reference(t_s: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Hover at 1 m, then (from 2 s) the step to (0.7, 0.8) m at 1.2 m (NED, m; zero velocity)."""
    return (TARGET_NED_M if t_s >= STEP_AT_S else HOVER_NED_M), (0.0, 0.0, 0.0)


class DrydenWind:
    """Turbulence (ENU, m/s) on a mean wind, as a RotorPy wind profile: ``update(t, position) -> vec3``."""

    def __init__(self, mean_enu_mps: tuple[float, float, float], seed: int) -> None:
        self.model = DrydenDiscrete(WindConfig(w20_mps=2.0, sample_time_s=DT))
        self.rng = np.random.default_rng(seed)
        self.state = self.model.initial(self.rng.standard_normal(5))
        self.mean = np.asarray(mean_enu_mps, float)

    def update(self, t: float, position: np.ndarray) -> np.ndarray:
        north, east, down = self.model.output(self.state)
        self.state = self.model.step(self.state, self.rng.standard_normal(5))
        return self.mean + np.array([east, north, -down])


@functools.cache
def fly(controller: str, wind: str) -> tuple[np.ndarray, np.ndarray]:
    """(the largest error over the last 5 s, the RMSE over the flight), per NED axis (m)."""
    pytest.importorskip("rotorpy")
    from rotorpy.vehicles.crazyflie_params import quad_params
    from rotorpy.vehicles.multirotor import Multirotor
    from rotorpy.wind.default_winds import ConstantWind

    ctl = make_control_path(load_config(None, CONTROLLERS[controller]))
    vehicle = Multirotor(quad_params, control_abstraction="cmd_vel",
                         integrator_kwargs={"method": "RK23", "first_step": DT, "rtol": 0.1, "atol": 0.01})
    state = {k: np.array(v, float) for k, v in vehicle.initial_state.items()}
    state["x"] = np.array([0.0, 0.0, 1.0])
    state["rotor_speeds"] = np.full(4, math.sqrt(quad_params["mass"] * 9.81 / 4 / quad_params["k_eta"]))
    profile = ConstantWind(1.0, 1.5, 0.0) if wind == "constant" else DrydenWind((1.0, 0.5, 0.0), 7)
    err = []
    for k in range(round(DURATION_S / DT)):
        t = k * DT
        x, v = state["x"], state["v"]
        pos, vel = (x[1], x[0], -x[2]), (v[1], v[0], -v[2])
        err.append(np.subtract(reference(t)[0], pos))
        u = ctl.step(t, pos, vel, reference)
        state["wind"] = profile.update(t, x)
        state = vehicle.step(state, {"cmd_v": np.array([u[1], u[0], -u[2]])}, DT)
    e = np.array(err)
    return np.max(np.abs(e[-round(5.0 / DT):]), axis=0), np.sqrt(np.mean(e * e, axis=0))


@pytest.mark.parametrize("wind", ["constant", "dryden"])
@pytest.mark.parametrize("controller", list(CONTROLLERS))
def test_every_controller_through_the_path_holds_the_crazyflie_within_5_cm_over_the_last_5_s(controller, wind):
    last5, _ = fly(controller, wind)
    assert np.all(last5 < 0.05), f"{controller} in {wind} wind: last-5 s error {last5.round(4)} m (x, y, z)"


@pytest.mark.parametrize("wind", ["constant", "dryden"])
def test_esaf2c_x_and_y_rmse_is_within_10_percent_of_a_plain_pid_on_the_crazyflie(wind):
    _, esaf2c = fly("esaf2c", wind)
    _, pid = fly("plain_pid", wind)
    assert np.all(esaf2c[:2] <= 1.1 * pid[:2]), f"ESAF2C {esaf2c[:2].round(4)} m against PID {pid[:2].round(4)} m"


def test_the_embedded_step_is_the_apps_control_path_bit_for_bit():
    cfg = load_config(None, ["controller.name=esaf2c"])
    ctl = make_control_path(cfg)
    app = ControlPath(cfg.loop.path_settings(cfg.vehicle.velocity_limits(), cfg.vehicle.max_accel_mps2),
                      [controller_from_config(controller_params(cfg, a), a) for a in AXES])
    rng = np.random.default_rng(2)
    for k in range(300):
        pos, vel = tuple(rng.normal(0.0, 0.3, 3)), tuple(rng.normal(0.0, 0.2, 3))
        dt = DT if k == 0 else k * DT - (k - 1) * DT      # the time between the samples, as the app's vehicle clock
        assert ctl.step(k * DT, pos, vel, reference) == app.step(k * DT, pos, vel, k * DT, reference, dt).u


def test_a_nan_or_repeated_sample_is_dropped_counted_and_answered_with_a_hold():
    ctl = make_control_path()
    assert ctl.step(0.0, (0.0, 0.0, -1.0), (0.0, 0.0, 0.0), (1.0, 0.0, -1.0)) != (0.0, 0.0, 0.0)
    assert ctl.step(0.01, (math.nan, 0.0, -1.0), (0.0, 0.0, 0.0), (1.0, 0.0, -1.0)) == (0.0, 0.0, 0.0)
    assert ctl.step(0.0, (0.0, 0.0, -1.0), (0.0, 0.0, 0.0), (1.0, 0.0, -1.0)) == (0.0, 0.0, 0.0)
    assert ctl.dropped == 2
    u = ctl.step(0.02, (0.0, 0.0, -1.0), (0.0, 0.0, 0.0), (1.0, 0.0, -1.0))
    assert all(math.isfinite(v) for v in u) and 0.0 < u[0] <= 1.0       # within the app's 1 m/s limit
    with pytest.raises(ValueError, match="reference must be 3 finite NED coordinates"):
        ctl.step(0.03, (0.0, 0.0, -1.0), (0.0, 0.0, 0.0), (1.0, math.inf, -1.0))
    with pytest.raises(ValueError, match="3 numbers each"):
        ctl.step(0.03, (0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, -1.0))
