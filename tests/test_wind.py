"""Wind: Dryden turbulence statistics against MIL-F-8785C, and the 1-cos gust train."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge.autopilot.plant import Quadrotor
from sim_bridge.world.environment import EnvironmentConfig
from sim_bridge.world.noise import NormalStream
from sim_bridge.world.params import VehicleParams
from sim_bridge.world.wind import FT_M, DrydenDiscrete, GustTrain, WindConfig, dryden_scales, gust_shape

CFG = WindConfig(dryden_enabled=True, gusts_enabled=True)


def test_dryden_scales_follow_mil_f_8785c_low_altitude():
    sc = dryden_scales(100 * FT_M, 10.0)
    base = 0.177 + 0.000823 * 100
    assert sc.length_w_m == pytest.approx(100 * FT_M)
    assert sc.length_u_m == pytest.approx(100 / base ** 1.2 * FT_M)
    assert sc.sigma_w_mps == pytest.approx(1.0)
    assert sc.sigma_u_mps == pytest.approx(1.0 / base ** 0.4)
    assert dryden_scales(0.5, 10.0) == dryden_scales(10 * FT_M, 10.0)


def ensemble(cfg: WindConfig, n: int, steps: int, seed: int = 0) -> np.ndarray:
    """(steps, 3, n) Dryden samples of n independent vehicles, each from its stationary start."""
    d = DrydenDiscrete(cfg)
    rng = np.random.default_rng(seed)
    s = d.initial(rng.standard_normal((5, n)))
    out = np.empty((steps, 3, n))
    for k in range(steps):
        out[k] = d.output(s)
        s = d.step(s, rng.standard_normal((5, n)))
    return out


def autocorrelation(x: np.ndarray, lag: int) -> float:
    return float(np.mean(x[:-lag] * x[lag:]) / np.mean(x * x))


def test_dryden_component_std_and_correlation_match_the_spec_over_a_long_sample():
    cfg = WindConfig(dryden_enabled=True, w20_mps=4.0, dryden_airspeed_mps=5.0)
    sc = dryden_scales(cfg.dryden_height_m, cfg.w20_mps)
    w = ensemble(cfg, 2000, 1500)
    for axis, sigma in enumerate((sc.sigma_u_mps, sc.sigma_v_mps, sc.sigma_w_mps)):
        assert np.std(w[:, axis]) == pytest.approx(sigma, rel=0.03)
        assert abs(np.mean(w[:, axis])) < 0.05 * sigma
    t_u = sc.length_u_m / cfg.dryden_airspeed_mps
    assert autocorrelation(w[:, 0], round(t_u / 0.01)) == pytest.approx(math.exp(-1.0), abs=0.03)
    t_w = sc.length_w_m / cfg.dryden_airspeed_mps
    for tau in (0.5 * t_w, t_w, 2.0 * t_w):
        expected = math.exp(-tau / t_w) * (1.0 - tau / (2.0 * t_w))
        assert autocorrelation(w[:, 2], round(tau / 0.01)) == pytest.approx(expected, abs=0.03)
    assert abs(float(np.mean(w[:, 0] * w[:, 2]))) < 0.05 * sc.sigma_u_mps * sc.sigma_w_mps


def test_gust_shape_is_one_minus_cosine_peaking_at_one_halfway():
    assert gust_shape(2.5, 5.0) == 1.0
    assert gust_shape(0.0, 5.0) == 0.0 and gust_shape(-0.1, 5.0) == 0.0 and gust_shape(5.0, 5.0) == 0.0
    assert gust_shape(1.25, 5.0) == pytest.approx(0.5)
    taus = np.linspace(0.0, 2.5, 100)
    assert np.all(np.diff([gust_shape(t, 5.0) for t in taus]) > 0.0)
    assert gust_shape(1.0, 5.0) == pytest.approx(gust_shape(4.0, 5.0))


def test_gust_peak_equals_the_configured_velocity_and_gusts_never_overlap():
    train = GustTrain(CFG, seed=11)
    peaks_h, peaks_z, gaps, signs = [], [], [], set()
    last_end = 0.0
    for _ in range(400):
        start, end, peak = train.start_s, train.end_s, train.peak_ned_mps
        assert start >= last_end and end - start == pytest.approx(CFG.gust_duration_s)
        gaps.append(start - last_end)
        samples = [train.at(start + k * 0.01) for k in range(int(CFG.gust_duration_s / 0.01))]
        peaks_h.append(max(math.hypot(g[0], g[1]) for g in samples))
        peaks_z.append(max(abs(g[2]) for g in samples))
        signs.add(math.copysign(1.0, peak[2]))
        last_end = end
        train.at(end)
    assert peaks_h == pytest.approx([CFG.gust_velocity_mps] * 400, rel=1e-9)
    assert peaks_z == pytest.approx([CFG.gust_velocity_z_mps] * 400, rel=1e-9)
    assert np.mean(gaps) == pytest.approx(CFG.gust_mean_interval_s, rel=0.12)
    assert signs == {1.0, -1.0}


def test_gust_directions_cover_the_horizon():
    train = GustTrain(CFG, seed=3)
    azimuths = []
    for _ in range(300):
        azimuths.append(math.atan2(train.peak_ned_mps[1], train.peak_ned_mps[0]))
        train.at(train.end_s)
    counts, _ = np.histogram(azimuths, bins=4, range=(-math.pi, math.pi))
    assert counts.min() > 50


def test_gust_trains_repeat_per_seed():
    a, b, c = GustTrain(CFG, 5), GustTrain(CFG, 5), GustTrain(CFG, 6)
    ts = np.arange(0.0, 60.0, 0.01)
    wa = [a.at(t) for t in ts]
    assert wa == [b.at(t) for t in ts]
    assert wa != [c.at(t) for t in ts]


def test_plant_wind_is_mean_plus_dryden_plus_gust_on_the_sample_clock():
    cfg = WindConfig(dryden_enabled=True, gusts_enabled=True, mean_ned_mps=(1.0, 0.0, 0.0), sample_time_s=0.02)
    q = Quadrotor(VehicleParams(), EnvironmentConfig(wind=cfg), seed=9, pos_ned_m=(0, 0, -1))
    d, g = DrydenDiscrete(cfg), GustTrain(cfg, 9)
    stream = NormalStream(9, cfg.dryden_seed, 5)
    s = d.initial(stream.next_row())
    for k in range(300):
        if k and k % 2 == 0:
            s = d.step(s, stream.next_row())
        u, v, w = d.output(s)
        gx, gy, gz = g.at((k // 2) * 0.02)
        assert q.wind_ned_mps == pytest.approx((1.0 + u + gx, v + gy, w + gz), abs=1e-15)
        q.step((0.0, 0.0, 0.0), 0.01)
