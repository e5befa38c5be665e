"""The reported velocity's bias estimate of the control path (``loop.velocity_bias_tau_s``, control/bias.py)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from esaf2c_offboard.config import load_config
from esaf2c_offboard.control import controller_config, make_batch_controller, make_controller
from esaf2c_offboard.control.bias import BatchVelocityBias, BiasSettings, VelocityBias
from esaf2c_offboard.control.path import BatchControlPath, ControlPath, PathSettings

ROOT = Path(__file__).resolve().parents[1]
TRUE_BIAS = np.array([-0.024, 0.010, 0.0])   # m/s: ArduCopter SITL's vx in a still 2 m/s-wind hover, and a y one


def hover(tau_b_s: float, seed: int = 3) -> tuple[np.ndarray, ControlPath]:
    """ESAF2C holds (0, 0, -1) over a first-order velocity loop (tau 0.5 s) whose reported velocity is off its
    motion by TRUE_BIAS, with 0.01 m/s of noise, 30 s at 50 Hz; the positions (N, 3) of the last 10 s."""
    cfg = load_config(None, [f"loop.velocity_bias_tau_s={tau_b_s}", "loop.rate_hz=50.0", "loop.predict_s=0.0"])
    path = ControlPath(cfg.loop.path_settings(cfg.vehicle.velocity_limits(), cfg.vehicle.max_accel_mps2),
                       [make_controller("esaf2c", a) for a in "xyz"])
    rng = np.random.default_rng(seed)
    x, v, dt = np.array([0.0, 0.0, -1.0]), np.zeros(3), 0.02
    held = []
    for k in range(1500):
        meas = v + TRUE_BIAS + rng.normal(0.0, 0.01, 3)
        out = path.step(k * dt, tuple(x), tuple(meas), k * dt, lambda t: ((0.0, 0.0, -1.0), (0.0, 0.0, 0.0)), dt)
        for _ in range(4):   # the plant at 200 Hz
            v = v + (np.array(out.u) - v) * (dt / 4) / 0.5
            x = x + v * dt / 4
        if k >= 1000:
            held.append(x.copy())
    return np.array(held), path


def test_a_biased_velocity_holds_esaf2c_off_the_point_and_the_estimate_takes_it_out() -> None:
    off, _ = hover(0.0)
    on, path = hover(5.0)
    delta_x = controller_config("esaf2c", "x").delta
    # without it S = edot + delta e is zero with e = b / delta (eq. 19): x holds TRUE_BIAS / delta off the point
    assert abs(off[:, 0].mean()) == pytest.approx(abs(TRUE_BIAS[0]) / delta_x, rel=0.25)
    assert abs(off[:, 0].mean()) > 0.012
    assert np.abs(on.mean(axis=0) - (0.0, 0.0, -1.0)).max() < 0.002
    assert path.bias is not None
    assert np.allclose(path.bias.bias, TRUE_BIAS, atol=0.002)


def test_the_batch_estimate_is_the_scalar_one_for_each_vehicle_through_gaps_jumps_and_nan() -> None:
    s = BiasSettings(tau_s=2.0, max_mps=0.05)
    n = 3
    scalar = [VelocityBias(s) for _ in range(n)]
    batch = BatchVelocityBias(n, s)
    rng = np.random.default_rng(0)
    pos = np.zeros((n, 3))
    for k in range(400):
        which = rng.random(n) < 0.7
        dt = rng.choice([0.01, 0.02, 0.2], size=n, p=[0.6, 0.3, 0.1])   # 0.2 s: past the gap, restarts
        vel = rng.normal(0.0, 0.05, (n, 3)) + (0.03, -0.08, 0.0)   # y's bias above max_mps: clamped
        pos = pos + np.where(which[:, None], (vel - (0.03, -0.08, 0.0)) * dt[:, None], 0.0)
        if k == 200:
            pos[1] += 0.5        # a position reset on vehicle 1
        if k == 300:
            vel[2, 0] = math.nan  # a NaN velocity on vehicle 2
        got = batch.correct(pos, vel, dt, which)
        for i in np.flatnonzero(which):
            want = scalar[i].correct(tuple(pos[i]), tuple(vel[i]), float(dt[i]))
            assert np.allclose(got[i], want, atol=1e-12, equal_nan=True)
    for i in range(n):
        assert np.allclose(batch.bias[i], scalar[i].bias, atol=1e-12)
        assert batch.bias[i, 0] == pytest.approx(0.03, abs=0.01)
        assert -0.05 <= batch.bias[i, 1] < -0.045   # held at max_mps, never past it
        assert np.isfinite(batch.bias[i]).all()   # the reset's step and the NaN dropped


def test_off_by_default_and_the_batch_path_flies_it_as_the_scalar_path() -> None:
    assert load_config(None).loop.path_settings(*_limits()).bias.on is False
    settings = PathSettings(bias=BiasSettings(5.0, 0.1), predict_s=0.0)
    scalar = ControlPath(settings, [make_controller("esaf2c", a) for a in "xyz"])
    batch = BatchControlPath(settings, [[(slice(None), make_batch_controller("esaf2c", a, 1))] for a in "xyz"], 1)
    rng = np.random.default_rng(1)
    x, v, dt = np.array([0.3, -0.2, -1.0]), np.zeros(3), 0.01
    for k in range(600):
        meas = v + TRUE_BIAS + rng.normal(0.0, 0.02, 3)
        one = scalar.step(k * dt, tuple(x), tuple(meas), k * dt, lambda t: ((0.0, 0.0, -1.0), (0.0, 0.0, 0.0)), dt)
        many = batch.step(x[None], meas[None], k * dt,
                          lambda t, d: (np.array([[0.0, 0.0, -1.0]]), np.zeros((1, 3))))
        assert np.allclose(one.u, many.u[0], atol=1e-9)
        v = v + (np.array(one.u) - v) * dt / 0.3
        x = x + v * dt


def _limits() -> tuple[Any, float]:
    cfg = load_config(None)
    return cfg.vehicle.velocity_limits(), cfg.vehicle.max_accel_mps2


def test_the_shipped_ardupilot_config_estimates_the_bias() -> None:
    cfg = load_config(ROOT / "configs" / "ardupilot-sitl.toml")
    assert cfg.loop.path_settings(*_limits()).bias == BiasSettings(5.0, 0.1)
