"""Band-limited white position noise: variance = power / Ts, held per sample, seeded."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim_bridge.autopilot.plant import Quadrotor, QuadrotorBatch
from sim_bridge.world.environment import EnvironmentConfig
from sim_bridge.world.noise import BLOCK_ROWS, NoiseConfig, NormalStream, noise_std_m
from sim_bridge.world.params import VehicleParams

NOISY = EnvironmentConfig(noise=NoiseConfig(enabled=True))


def test_noise_std_is_the_square_root_of_power_over_sample_time():
    assert noise_std_m(1e-4, 0.01) == pytest.approx(0.1)
    assert NoiseConfig(power_m2s=2e-5, sample_time_s=0.02).variance_m2 == pytest.approx(1e-3)
    with pytest.raises(ValueError, match="sample_time_s"):
        noise_std_m(1e-4, 0.0)


def test_measured_noise_has_the_configured_variance_for_each_vehicle_power():
    powers = [1e-6, 1e-5, 1e-4] * 40
    b = QuadrotorBatch(VehicleParams(), NOISY, list(range(120)), noise_power=powers)
    samples = []
    for _ in range(150):
        samples.append(b.measured_pos_ned_m() - b.pos_ned_m)
        b.step(np.zeros((120, 3)), 0.01)
    e = np.array(samples)
    for j, power in enumerate((1e-6, 1e-5, 1e-4)):
        ej = e[:, j::3, :]
        assert np.var(ej) == pytest.approx(power / 0.01, rel=0.04)
        assert abs(np.mean(ej)) < 0.05 * np.sqrt(power / 0.01)
        flat = ej.reshape(-1, 3)
        assert abs(np.corrcoef(flat[:, 0], flat[:, 2])[0, 1]) < 0.03


def test_noise_sample_is_held_for_its_sample_time():
    env = EnvironmentConfig(noise=NoiseConfig(enabled=True, sample_time_s=0.05, power_m2s=1e-4))
    q = Quadrotor(VehicleParams(), env, seed=2)
    seen = []
    for _ in range(20):
        seen.append(q.measured_pos_ned_m())
        q.step((0.0, 0.0, 0.0), 0.01)
    blocks = [seen[i:i + 5] for i in range(0, 20, 5)]
    assert all(len(set(block)) == 1 for block in blocks)
    assert len({block[0] for block in blocks}) == 4
    assert q.on_ground and q.pos_ned_m == (0.0, 0.0, 0.0)


def test_noise_off_means_the_measurement_is_the_truth():
    q = Quadrotor(VehicleParams(), EnvironmentConfig(), pos_ned_m=(1.0, 2.0, -3.0))
    q.step((0.2, 0.0, 0.0), 0.01)
    assert q.measured_pos_ned_m() == q.pos_ned_m


def test_streams_repeat_per_seed_and_source_and_differ_otherwise():
    a, b = NormalStream(4, 3, 3), NormalStream(4, 3, 3)
    rows_a = [a.next_row() for _ in range(BLOCK_ROWS + 5)]
    assert rows_a == [b.next_row() for _ in range(BLOCK_ROWS + 5)]
    assert rows_a[0] != NormalStream(5, 3, 3).next_row()
    assert rows_a[0] != NormalStream(4, 1, 3).next_row()
    block = NormalStream(4, 3, 3).next_block()
    assert block.tolist() == rows_a[:BLOCK_ROWS]


def test_same_seed_gives_the_same_noisy_measurements():
    q1, q2, q3 = Quadrotor(seed=8, env=NOISY), Quadrotor(seed=8, env=NOISY), Quadrotor(seed=9, env=NOISY)
    m1, m2, m3 = [], [], []
    for _ in range(50):
        for q, m in ((q1, m1), (q2, m2), (q3, m3)):
            q.step((0.0, 0.0, -0.5), 0.01)
            m.append(q.measured_pos_ned_m())
    assert m1 == m2 and m1 != m3
    louder = dataclasses.replace(NOISY, noise=dataclasses.replace(NOISY.noise, power_m2s=4e-5))
    q4 = Quadrotor(seed=8, env=louder)
    base = np.array(Quadrotor(seed=8, env=NOISY).measured_pos_ned_m())
    assert np.array(q4.measured_pos_ned_m()) == pytest.approx(2.0 * base)
