"""The tuning plants users have: a velocity loop without integral action, a fast loop, ArduCopter's GUIDED shaping."""

from __future__ import annotations

import math

import numpy as np
import pytest

from esaf2c_offboard.control.response import fit_fopdt
from sim_bridge.autopilot.plant import Quadrotor, QuadrotorBatch
from sim_bridge.autopilot.shaping import SetpointShaper, SetpointShaperBatch
from sim_bridge.study import tune
from sim_bridge.study.config import Seeds, StudyConfig, Timing, TuneRange, TuneSettings, load_study_config
from sim_bridge.world.environment import load_environment
from sim_bridge.world.params import VehicleParams, load_vehicle_params

CFG = load_study_config()
P = VehicleParams()
DT = 0.01
NEW = ("no_integral", "fast_loop", "guided")


def plant(name: str) -> VehicleParams:
    return P if name == "nominal" else CFG.perturbations[name].apply(P)


def velocity_step(params: VehicleParams, cmd: tuple[float, float, float], seconds: float) -> np.ndarray:
    """The velocities (T, 3) NED of a vehicle in hover at 1 m given ``cmd`` from t = 0, in calm air."""
    q = Quadrotor(params, pos_ned_m=(0.0, 0.0, -1.0))
    out = []
    for _ in range(round(seconds / DT)):
        q.step(cmd, DT)
        out.append(q.vel_ned_mps)
    return np.array(out)


def random_steps_fit(params: VehicleParams):
    """``fit_fopdt`` of 12 s of random velocity steps (1 s each, +-0.5 m/s, z +-0.2 m/s) from hover."""
    levels = np.random.default_rng(1).uniform(-0.5, 0.5, size=(12, 3)) * (1.0, 1.0, 0.4)
    q = Quadrotor(params, pos_ned_m=(0.0, 0.0, -1.0))
    u, v = [], []
    for k in range(1200):
        u.append(levels[k // 100])
        v.append(q.vel_ned_mps)
        q.step(levels[k // 100], DT)
    return fit_fopdt(np.array(u).T, np.array(v).T, DT, 0.5)


def test_the_new_plants_are_tuning_plants_of_the_shipped_config():
    assert set(NEW) <= set(CFG.tune.plants)
    assert set(NEW) <= set(StudyConfig().tune.plants)


def test_without_integral_action_a_velocity_step_holds_rotorpys_share_and_the_nominal_loop_all_of_it():
    held = velocity_step(plant("no_integral"), (0.5, 0.0, -0.2), 5.0)[-1]
    # RotorPy's Crazyflie in cmd_vel: k_v / (k_v + c_d / m) = 10 / 10.244 (x, y) and 10 / 10.180 (z)
    assert held[0] == pytest.approx(0.5 * 10 / 10.244, abs=0.001)
    assert held[2] == pytest.approx(-0.2 * 10 / 10.180, abs=0.001)
    nominal = velocity_step(P, (0.5, 0.0, -0.2), 5.0)[-1]
    assert nominal[0] == pytest.approx(0.5, abs=0.001)
    assert nominal[2] == pytest.approx(-0.2, abs=0.001)


def test_the_fast_loop_has_a_time_constant_near_a_tenth_of_a_second_and_a_small_dead_time():
    fast, nominal = random_steps_fit(plant("fast_loop")), random_steps_fit(P)
    assert np.all(fast.fit_pct > 95.0)
    assert np.all((0.1 <= fast.tau_s) & (fast.tau_s <= 0.2))
    assert np.all(fast.delay_s <= 0.08)
    assert np.all(nominal.tau_s >= 0.28)         # the nominal loop: about twice as slow
    assert fast.delay_s[0] < nominal.delay_s[0] - 0.03


def test_guided_shaping_never_exceeds_its_acceleration_and_jerk_and_reaches_the_command():
    a_xy, j_xy, a_z, j_z = 2.5, 5.0, 1.0, 5.0
    sh = SetpointShaper(a_xy, j_xy, a_z, j_z)
    rng = np.random.default_rng(3)
    cmds = np.repeat(rng.uniform(-1.5, 1.5, size=(20, 3)) * (1.0, 1.0, 0.5), 400, axis=0)   # a new one every 4 s
    v = np.array([sh.step(c, DT) for c in cmds])
    acc = np.diff(np.vstack([np.zeros(3), v]), axis=0) / DT
    jerk = np.diff(np.vstack([np.zeros(3), acc]), axis=0) / DT
    assert np.max(np.hypot(acc[:, 0], acc[:, 1])) <= a_xy + 1e-9
    assert np.max(np.abs(acc[:, 2])) <= a_z + 1e-9
    assert np.max(np.hypot(jerk[:, 0], jerk[:, 1])) <= j_xy + 1e-9
    assert np.max(np.abs(jerk[:, 2])) <= j_z + 1e-9
    assert np.max(np.hypot(acc[:, 0], acc[:, 1])) > 0.99 * a_xy      # the limits are reached, not just respected
    ends = np.arange(399, cmds.shape[0], 400)
    assert np.max(np.abs(v[ends] - cmds[ends])) < 0.01                # within 4 s it flies the command
    batch = SetpointShaperBatch(2, [a_xy, 0.0], [j_xy, 0.0], [a_z, 0.0], [j_z, 0.0])
    again = SetpointShaper(a_xy, j_xy, a_z, j_z)
    for c in cmds[:900]:
        out = batch.step(np.vstack([c, c]), DT)
        assert np.max(np.abs(out[0] - again.step(c, DT))) < 1e-12
        assert np.array_equal(out[1], c)                               # a vehicle without shaping flies the command


def test_guided_plant_lags_a_step_by_its_shaping_and_the_batch_flies_it_as_the_scalar():
    guided = plant("guided")
    v = velocity_step(guided, (1.0, 0.0, 0.0), 4.0)[:, 0]
    nominal = velocity_step(P, (1.0, 0.0, 0.0), 4.0)[:, 0]
    # the shaped setpoint rises at <= 2.5 m/s^2 after a jerk-limited start: 0.5 m/s takes >= 0.2 s + 0.2 s
    assert np.argmax(v > 0.5) * DT >= 0.5
    assert np.argmax(v > 0.5) * DT >= np.argmax(nominal > 0.5) * DT + 0.25
    assert v[-1] == pytest.approx(1.0, abs=0.01)
    env = load_environment(None, wind={"dryden_enabled": True, "gusts_enabled": True})
    params = [guided, P, plant("no_integral"), plant("fast_loop")]
    b = QuadrotorBatch(params, env, [4] * 4)
    singles = [Quadrotor(p, env, 4) for p in params]
    for k in range(300):
        cmd = np.array([[0.8, -0.3, -0.6 if k < 150 else 0.2]] * 4)
        b.step(cmd, DT)
        for q in singles:
            q.step(tuple(cmd[0]), DT)
    assert np.max(np.abs(b.state - np.array([q.state for q in singles]))) < 1e-9


def test_half_a_shaping_limit_pair_is_refused_naming_both_keys():
    with pytest.raises(ValueError, match="sp_accel_xy_mps2 = 2.5 and sp_jerk_xy_mps3 = 0.0"):
        load_vehicle_params(None, sp_accel_xy_mps2=2.5)
    with pytest.raises(ValueError, match="sp_jerk_z_mps3"):
        load_vehicle_params(None, sp_jerk_z_mps3=5.0)


def test_a_tiny_tune_flies_each_new_plant_to_finite_costs():
    ranges = {"pid": {"kp": TuneRange(0.5, 5.0, True), "kd": TuneRange(0.01, 1.0)}}
    cfg = StudyConfig(timing=Timing(duration_s=1.0, dt_s=0.01, split_s=0.5),
                      seeds=Seeds(train_first=50000, train_count=2),
                      tune=TuneSettings(budget=4, population=4, plants=NEW, ranges=ranges))
    out = tune.tune(cfg, "pid", 4, "disturbance", P, load_environment(None))
    assert out["plants"] == list(NEW)
    for axis in "xyz":
        assert math.isfinite(out["cost"][axis]) and 0.0 < out["cost"][axis] < 2.0
