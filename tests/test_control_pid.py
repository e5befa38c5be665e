"""The PID baseline: convergence on both plants, derivative on the given rate, anti-windup, limits, batch."""

from __future__ import annotations

import math

import numpy as np
import pytest

from esaf2c_offboard.control import (
    PIDConfig,
    PIDController,
    make_batch_controller,
    make_controller,
)

DT_S = 0.01
TAU_S = 0.3


def step_response(c, plant: str, t_s: float = 15.0, x_ref: float = 1.0, bias: float = 0.0):
    x = v = 0.0
    xs, us = [], []
    for _ in range(round(t_s / DT_S)):
        u = c.update(x_ref - x, -v, DT_S)
        if plant == "velocity":
            v += DT_S * (u + bias - v) / TAU_S
        else:
            v += DT_S * (u + bias)
        x += DT_S * v
        xs.append(x)
        us.append(u)
    return np.array(xs), np.array(us)


def test_pid_settles_a_step_on_the_velocity_loop_plant():
    c = make_controller("pid", "x", kp=1.5, ki=0.1, kd=0.1, u_max=1.0)
    xs, _ = step_response(c, "velocity")
    assert np.max(np.abs(xs[int(6.0 / DT_S):] - 1.0)) < 0.02
    assert np.max(xs) < 1.05


def test_pid_settles_a_step_on_the_double_integrator():
    c = make_controller("pid", "x", kp=1.0, ki=0.0, kd=1.6, u_max=1.0)
    xs, _ = step_response(c, "double")
    assert np.max(np.abs(xs[int(10.0 / DT_S):] - 1.0)) < 0.02


def test_integral_removes_a_constant_disturbance():
    c = make_controller("pid", "x", kp=1.5, ki=0.5, kd=0.1, i_max=1.0)
    xs, _ = step_response(c, "velocity", t_s=40.0, bias=-0.3)
    assert abs(xs[-1] - 1.0) < 0.01
    assert c.state.integral * 0.5 == pytest.approx(0.3, abs=0.01)


def test_derivative_acts_on_the_given_rate_and_can_be_filtered():
    raw = PIDController(PIDConfig(kp=0.0, ki=0.0, kd=0.5))
    assert raw.update(0.0, 1.0, DT_S) == pytest.approx(0.5)
    filt = PIDController(PIDConfig(kp=0.0, ki=0.0, kd=0.5, tau_d=0.09))
    filt.update(0.0, 0.0, DT_S)
    assert filt.update(0.0, 1.0, DT_S) == pytest.approx(0.5 * 0.1)


def test_integral_does_not_wind_up_while_saturated():
    c = PIDController(PIDConfig(kp=2.0, ki=1.0, kd=0.0, u_max=1.0, i_max=10.0))
    for _ in range(500):
        assert c.update(5.0, 0.0, DT_S) == 1.0
    assert c.state.integral == 0.0
    # once the error reverses the output leaves saturation at once
    assert c.update(-0.2, 0.0, DT_S) == pytest.approx(2.0 * -0.2 + 1.0 * -0.2 * DT_S)


def test_integral_term_is_clamped_to_i_max():
    c = PIDController(PIDConfig(kp=0.0, ki=1.0, kd=0.0, u_max=5.0, i_max=0.5))
    for _ in range(300):
        u = c.update(1.0, 0.0, DT_S)
    assert u == pytest.approx(0.5)


def test_output_limits_hold():
    c = make_controller("pid", "y", u_max=0.7)
    for e in (-100.0, -1.0, 0.3, 100.0):
        assert abs(c.update(e, 3.0 * e, DT_S)) <= 0.7


def test_pid_state_has_empty_fuzzy_fields():
    c = make_controller("pid", "z", kp=1.5, ki=0.1, kd=0.1)
    c.update(0.4, 0.0, DT_S)
    s = c.state
    assert s.params == () and s.y_fuzzy == 0.0 and s.S == 0.0
    assert s.u == pytest.approx(c.config.kp * 0.4 + c.config.ki * 0.4 * DT_S)


def test_bad_input_and_config_raise():
    c = make_controller("pid", "x")
    with pytest.raises(ValueError, match="e must be finite"):
        c.update(math.nan, 0.0, DT_S)
    with pytest.raises(ValueError, match="dt must be > 0"):
        c.update(0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match=r"PIDConfig.kp must be >= 0"):
        PIDConfig(kp=-1.0)
    with pytest.raises(ValueError, match=r"PIDConfig.u_max must be > 0"):
        PIDConfig(u_max=0.0)


def test_batch_pid_equals_scalar():
    kw = dict(kp=1.5, ki=0.4, kd=0.2, tau_d=0.05, u_max=1.0, i_max=0.3)
    refs = np.array([2.0, -0.5, 0.1])
    batch = make_batch_controller("pid", "x", 3, **kw)
    scalars = [make_controller("pid", "x", **kw) for _ in refs]
    x = np.zeros(3)
    v = np.zeros(3)
    for _ in range(400):
        ub = batch.update(refs - x, -v, DT_S)
        us = [c.update(r - xi, -vi, DT_S) for c, r, xi, vi in zip(scalars, refs, x, v)]
        assert np.allclose(ub, us, atol=1e-12)
        v = v + DT_S * (ub - v) / TAU_S
        x = x + DT_S * v
