"""The step's dynamic floor (``esaf2c-study floor``): a feasible command of the path's limits, above the kinematic
bound, higher on a slower vehicle; the CLI's bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim_bridge.cli import main as study_main
from sim_bridge.study.config import load_study_config
from sim_bridge.study.floor import floor_report, kinematic_floor_j, step_floor
from sim_bridge.world.environment import load_environment
from sim_bridge.world.params import load_vehicle_params

#: coarse knots and few iterations: the figures in docs/study.md take the defaults (0.1 s, 200)
COARSE = {"knot_s": 0.5, "window_s": 2.5, "max_iter": 5}


@pytest.fixture(scope="module")
def floors():
    cfg = load_study_config()
    base = load_vehicle_params()
    slow = dataclasses.replace(base, vel_kp_xy_ps=base.vel_kp_xy_ps / 2, vel_ki_xy_ps2=base.vel_ki_xy_ps2 / 2)
    env = load_environment()
    return cfg, step_floor(cfg, base, env, **COARSE), step_floor(cfg, slow, env, **COARSE)


def test_the_floor_flies_within_the_paths_limits_and_ends_on_the_target(floors):
    floor = floors[1]
    u = floor.command_ned_mps
    assert u.shape == (250, 3) and np.isfinite(u).all()
    assert np.hypot(u[:, 0], u[:, 1]).max() <= 1.0 + 1e-9   # max_vel_xy_mps, on the norm
    assert (-u[:, 2]).max() <= 1.0 + 1e-9 and u[:, 2].max() <= 0.7 + 1e-9
    du = np.diff(np.vstack([np.zeros(3), u]), axis=0)
    assert np.hypot(du[:, 0], du[:, 1]).max() <= 4.0 * 0.01 + 1e-9   # max_accel_mps2 over one period
    assert np.hypot(u[:, 0], u[:, 1]).max() > 0.95   # it does fly the step at the limit
    assert floor.terminal_error_m < 0.05


def test_the_floor_lies_above_the_kinematic_bound_and_rises_on_a_slower_velocity_loop(floors):
    cfg, floor, slow = floors
    run_s = cfg.timing.n_steps * cfg.timing.dt_s
    kin = kinematic_floor_j((0.7, 0.8), 1.0) / run_s
    ss = sum(r * r for r in floor.rmse_m.values())
    assert kin == pytest.approx(1.063 ** 3 / 3 / 30, rel=1e-3)
    # the vehicle's lag and the slew limit cost more than the straight line at the limit ...
    assert 1.5 * kin < ss < 3.0 * kin
    # ... and a velocity loop half as fast more again
    assert sum(r * r for r in slow.rmse_m.values()) > 1.15 * ss
    doc = floor_report(floor)
    assert doc["xy_sum_of_squares_m2"] == pytest.approx(ss)
    assert doc["kinematic_xy_sum_of_squares_m2"] == pytest.approx(kin)


@pytest.mark.parametrize("argv, says", [
    (["--plant", "heavy"], "unknown plant 'heavy'"),
    (["--knot-s", "0"], "knot_s"),
    (["--max-iter", "0"], "--max-iter"),
    (["--plant", "lossy"], "loses setpoints"),
    (["--app-set", "loop.nosuch=1"], "nosuch"),
])
def test_floor_cli_rejects_bad_input_with_exit_2(argv, says, capsys):
    assert study_main(["floor", *argv]) == 2
    assert says in capsys.readouterr().err
