"""The batched plant flies exactly like the scalar one, vehicle by vehicle, and repeats per seed."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim_bridge.autopilot.plant import Quadrotor, QuadrotorBatch
from sim_bridge.world.environment import load_environment
from sim_bridge.world.params import VehicleParams

P = VehicleParams()
STORMY = load_environment(None, wind={"dryden_enabled": True, "gusts_enabled": True, "gust_mean_interval_s": 2.0},
                          noise={"enabled": True})
REF = np.array([0.7, 0.8, -1.0])
DT = 0.01


def position_loop(meas: np.ndarray, vel: np.ndarray) -> np.ndarray:
    """A plain PD position loop on top of the plant (NED, m -> m/s), like the controllers under test."""
    return np.clip(0.9 * (REF - meas) - 0.1 * vel, -2.0, 2.0)


def fly_scalar(q: Quadrotor, steps: int) -> np.ndarray:
    out = []
    for _ in range(steps):
        u = position_loop(np.array(q.measured_pos_ned_m()), np.array(q.vel_ned_mps))
        q.step(tuple(u), DT)
        out.append(q.state + q.measured_pos_ned_m() + q.wind_ned_mps + (float(q.on_ground),))
    return np.array(out)


def fly_batch(b: QuadrotorBatch, steps: int) -> np.ndarray:
    out = []
    for _ in range(steps):
        b.step(position_loop(b.measured_pos_ned_m(), b.vel_ned_mps), DT)
        out.append(np.hstack([b.state, b.measured_pos_ned_m(), b.wind_ned_mps, b.on_ground[:, None]]))
    return np.array(out).transpose(1, 0, 2)


def with_noise_power(env, power: float):
    return dataclasses.replace(env, noise=dataclasses.replace(env.noise, power_m2s=power))


def test_batch_matches_scalar_to_1e9_on_several_seeds_with_every_disturbance():
    seeds, powers = [0, 1, 7, 123], [1e-6, 1e-5, 1e-4, 0.0]
    b = QuadrotorBatch(P, STORMY, seeds, noise_power=powers)
    assert b.on_ground.all()
    batch = fly_batch(b, 300)
    for i, (seed, power) in enumerate(zip(seeds, powers)):
        scalar = fly_scalar(Quadrotor(P, with_noise_power(STORMY, power), seed), 300)
        assert np.max(np.abs(batch[i] - scalar)) < 1e-9
    assert not batch[:, -1, -1].any()
    assert np.ptp(batch[:, -1, 0]) > 1e-3


def test_batch_with_per_vehicle_perturbations_matches_each_scalar_vehicle():
    perturbed = [P, dataclasses.replace(P, mass_kg=P.mass_kg * 1.15, ff_mass_kg=P.mass_kg),
                 dataclasses.replace(P, rotor_thrust_scale=(0.9, 1.0, 1.0, 1.0)),
                 dataclasses.replace(P, battery_sag_per_s=0.05), dataclasses.replace(P, vel_loop_speed_scale=0.5),
                 dataclasses.replace(P, cmd_latency_s=0.05), dataclasses.replace(P, arm_m=0.2, kq_over_kt_m=0.025)]
    seeds = [5] * len(perturbed)
    batch = fly_batch(QuadrotorBatch(perturbed, STORMY, seeds), 300)
    for i, params in enumerate(perturbed):
        scalar = fly_scalar(Quadrotor(params, STORMY, 5), 300)
        assert np.max(np.abs(batch[i] - scalar)) < 1e-9
        moved = np.max(np.abs(batch[i, :, :3] - batch[0, :, :3]))
        if 0 < i < 6:
            assert moved > 1e-3
    assert moved < 1e-12, "arm and K_q/K_T only change the rotor split, which the onboard mixer inverts"


def test_batch_starting_in_the_air_holds_hover_like_the_scalar():
    pos = np.array([[0.0, 0.0, -1.0], [2.0, 1.0, -3.0], [0.0, 0.0, 0.0]])
    b = QuadrotorBatch(P, load_environment(), [0, 1, 2], pos_ned_m=pos, yaw_rad=[0.0, 1.0, -2.0])
    for _ in range(100):
        b.step(np.zeros((3, 3)), DT)
    assert np.max(np.abs(b.pos_ned_m - pos)) < 1e-9
    assert b.on_ground.tolist() == [False, False, True]
    assert b.euler_rad[:, 2] == pytest.approx([0.0, 1.0, -2.0], abs=1e-9)


def test_same_seed_gives_the_same_flight_twice_and_other_seeds_differ():
    a = fly_batch(QuadrotorBatch(P, STORMY, [3, 3, 4]), 150)
    b = fly_batch(QuadrotorBatch(P, STORMY, [3, 3, 4]), 150)
    assert np.array_equal(a, b)
    assert np.array_equal(a[0], a[1])
    assert np.max(np.abs(a[0] - a[2])) > 1e-3
    s1 = fly_scalar(Quadrotor(P, STORMY, 3), 150)
    s2 = fly_scalar(Quadrotor(P, STORMY, 3), 150)
    assert np.array_equal(s1, s2)


def test_batch_rejects_bad_shapes_and_values():
    b = QuadrotorBatch(P, STORMY, [0, 1])
    with pytest.raises(ValueError, match="vel_sp_ned_mps"):
        b.step(np.zeros((3, 3)), DT)
    with pytest.raises(ValueError, match="vel_sp_ned_mps"):
        b.step(np.full((2, 3), np.nan), DT)
    with pytest.raises(ValueError, match="dt_s"):
        b.step(np.zeros((2, 3)), 0.0015)
    with pytest.raises(ValueError, match="params"):
        QuadrotorBatch([P], STORMY, [0, 1])
    with pytest.raises(ValueError, match="noise_power"):
        QuadrotorBatch(P, STORMY, [0, 1], noise_power=[1e-5, -1.0])
    with pytest.raises(ValueError, match="seeds"):
        QuadrotorBatch(P, STORMY, [])
    with pytest.raises(ValueError, match="pos_ned_m"):
        QuadrotorBatch(P, STORMY, [0, 1], pos_ned_m=np.zeros((3, 3)))


def test_batch_yaw_setpoints_and_disarming_match_the_scalar_path():
    pos = np.array([[0.0, 0.0, -2.0], [1.0, 0.0, -2.0], [0.0, 1.0, 0.0]])
    b = QuadrotorBatch(P, STORMY, [0, 1, 2], pos_ned_m=pos)
    qs = [Quadrotor(P, STORMY, seed, pos_ned_m=tuple(p)) for seed, p in zip([0, 1, 2], pos)]
    yaw_sp = np.array([1.0, -2.5, 0.5])
    arm = np.array([True, False, True])
    cmd = np.array([[0.5, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.3, -0.8]])
    for k in range(120):
        b.step(cmd, DT, yaw_sp_rad=yaw_sp, motors_on=arm if k >= 20 else True)
        for i, q in enumerate(qs):
            q.step(tuple(cmd[i]), DT, yaw_sp_rad=float(yaw_sp[i]), motors_on=bool(arm[i]) if k >= 20 else True)
    assert np.max(np.abs(b.state - np.array([q.state for q in qs]))) < 1e-9
    assert b.on_ground.tolist() == [q.on_ground for q in qs] == [False, True, False]
    assert np.max(np.abs(b.rotor_thrust_n - np.array([q.rotor_thrust_n for q in qs]))) < 1e-9


def test_batch_with_per_vehicle_wind_switch_matches_calm_and_windy_scalars():
    calm = load_environment(None, noise={"enabled": True}, wind={"mean_ned_mps": [0.5, 0.0, 0.0]})
    windy = dataclasses.replace(calm, wind=dataclasses.replace(calm.wind, dryden_enabled=True, gusts_enabled=True,
                                                               gust_mean_interval_s=1.0))
    b = QuadrotorBatch(P, windy, [1, 1, 2], pos_ned_m=(0.0, 0.0, -1.0), wind_on=[True, False, True])
    qs = [Quadrotor(P, windy, 1, (0, 0, -1)), Quadrotor(P, calm, 1, (0, 0, -1)), Quadrotor(P, windy, 2, (0, 0, -1))]
    for _ in range(150):
        b.step(np.zeros((3, 3)), DT)
        for q in qs:
            q.step((0.0, 0.0, 0.0), DT)
        assert np.max(np.abs(b.wind_ned_mps - np.array([q.wind_ned_mps for q in qs]))) < 1e-12
    assert np.max(np.abs(b.state - np.array([q.state for q in qs]))) < 1e-9
    assert np.max(np.abs(b.measured_pos_ned_m() - np.array([q.measured_pos_ned_m() for q in qs]))) < 1e-9
    with pytest.raises(ValueError, match="wind_on"):
        QuadrotorBatch(P, windy, [0, 1], wind_on=[1, 0])
