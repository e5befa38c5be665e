"""The quadrotor plant: equilibrium, ground contact, onboard-loop limits, energy, mixer, perturbations."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_bridge.autopilot.loops import mix
from sim_bridge.autopilot.plant import Quadrotor
from sim_bridge.world.body import rotor_wrench
from sim_bridge.world.environment import EnvironmentConfig, load_environment
from sim_bridge.world.ground import GroundEffectConfig
from sim_bridge.world.params import VehicleParams, load_vehicle_params
from sim_bridge.world.wind import WindConfig

P = VehicleParams()
QUIET = EnvironmentConfig()
NO_GE = EnvironmentConfig(ground_effect=GroundEffectConfig(enabled=False))
DT = 0.01


def fly(q: Quadrotor, cmd, seconds: float, **kw) -> list[tuple]:
    """Step ``q`` with a constant command; return the state after every control step."""
    out = []
    for _ in range(int(round(seconds / DT))):
        q.step(cmd, DT, **kw)
        out.append(q.state)
    return out


def test_hover_equilibrium_holds_with_zero_command():
    q = Quadrotor(P, QUIET, pos_ned_m=(1.0, -2.0, -1.0), yaw_rad=0.3)
    fly(q, (0.0, 0.0, 0.0), 20.0)
    assert q.pos_ned_m == pytest.approx((1.0, -2.0, -1.0), abs=1e-9)
    assert q.vel_ned_mps == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    assert q.euler_rad == pytest.approx((0.0, 0.0, 0.3), abs=1e-9)
    assert sum(q.rotor_thrust_n) == pytest.approx(P.mass_kg * P.g_mps2, rel=1e-9)
    assert not q.on_ground


def test_hover_needs_about_sixty_percent_of_max_thrust():
    assert 0.55 <= P.hover_thrust_frac <= 0.65
    assert 0.4 <= P.mass_kg <= 0.5


def test_landed_vehicle_stays_on_the_ground_without_a_climb_command():
    q = Quadrotor(P, QUIET)
    assert q.on_ground
    for cmd in ((0.0, 0.0, 0.0), (1.0, 0.5, 0.5), (0.0, 0.0, -0.05)):
        fly(q, cmd, 1.0)
        assert q.on_ground
        assert q.pos_ned_m == (0.0, 0.0, 0.0)
        assert q.rotor_thrust_n == pytest.approx([P.idle_thrust_frac * P.rotor_thrust_max_n * 4 / 3] * 4, rel=1e-9)


def test_climb_command_takes_off_and_climb_rate_is_limited():
    q = Quadrotor(P, QUIET)
    fly(q, (0.0, 0.0, -5.0), 3.0)
    assert not q.on_ground
    assert -q.vel_ned_mps[2] == pytest.approx(P.climb_max_mps, rel=0.02)
    assert -q.pos_ned_m[2] > 2.0


def test_descent_rate_is_limited_and_touchdown_does_not_penetrate():
    q = Quadrotor(P, QUIET, pos_ned_m=(0.0, 0.0, -3.0))
    states = fly(q, (0.5, 0.0, 5.0), 2.0)
    assert q.vel_ned_mps[2] == pytest.approx(P.descent_max_mps, rel=0.03)
    states += fly(q, (0.5, 0.0, 5.0), 6.0)
    assert q.on_ground
    assert max(s[2] for s in states) == 0.0
    assert q.vel_ned_mps == (0.0, 0.0, 0.0)
    assert q.euler_rad[:2] == (0.0, 0.0)
    assert q.rates_body_radps == (0.0, 0.0, 0.0)


def test_horizontal_speed_and_tilt_are_limited():
    q = Quadrotor(P, QUIET, pos_ned_m=(0.0, 0.0, -5.0))
    states = fly(q, (10.0, 10.0, 0.0), 6.0)
    assert math.hypot(*q.vel_ned_mps[:2]) == pytest.approx(P.vel_xy_max_mps, rel=0.03)
    tilt = max(math.acos(math.cos(s[6]) * math.cos(s[7])) for s in states)
    assert P.tilt_max_rad * 0.9 < tilt <= P.tilt_max_rad + 0.02
    assert abs(q.pos_ned_m[2] + 5.0) < 0.3


def t63(q: Quadrotor, axis: int, cmd: float) -> float:
    target = [0.0, 0.0, 0.0]
    target[axis] = cmd
    for k in range(300):
        q.step(tuple(target), DT)
        if q.vel_ned_mps[axis] / cmd >= 1.0 - math.exp(-1.0):
            return (k + 1) * DT
    raise AssertionError("velocity never reached 63 %")


def test_velocity_loop_is_first_order_ish_with_a_time_constant_of_a_few_tenths():
    assert 0.2 <= t63(Quadrotor(P, QUIET, pos_ned_m=(0, 0, -5)), 0, 1.0) <= 0.45
    assert 0.15 <= t63(Quadrotor(P, QUIET, pos_ned_m=(0, 0, -5)), 2, -1.0) <= 0.4


def test_half_speed_velocity_loop_takes_about_twice_as_long():
    slow = dataclasses.replace(P, vel_loop_speed_scale=0.5)
    slow_t63 = t63(Quadrotor(slow, QUIET, pos_ned_m=(0, 0, -5)), 0, 1.0)
    ratio = slow_t63 / t63(Quadrotor(P, QUIET, pos_ned_m=(0, 0, -5)), 0, 1.0)
    assert 1.6 <= ratio <= 2.4


def test_command_latency_delays_the_response_by_exactly_the_latency():
    late = dataclasses.replace(P, cmd_latency_s=0.05)
    a = fly(Quadrotor(P, QUIET, pos_ned_m=(0, 0, -2)), (1.0, -0.5, -0.3), 2.0)
    b = fly(Quadrotor(late, QUIET, pos_ned_m=(0, 0, -2)), (1.0, -0.5, -0.3), 2.0)
    assert b[4][3:6] == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    for k in range(5, 200):
        assert b[k] == pytest.approx(a[k - 5], abs=1e-9)


def test_yaw_setpoint_is_tracked_and_held():
    q = Quadrotor(P, QUIET, pos_ned_m=(0, 0, -2))
    fly(q, (0.0, 0.0, 0.0), 3.0, yaw_sp_rad=1.0)
    fly(q, (0.0, 0.0, 0.0), 1.0)
    assert q.euler_rad[2] == pytest.approx(1.0, abs=5e-3)
    fly(q, (0.0, 0.0, 0.0), 4.0, yaw_sp_rad=3.0)
    fly(q, (0.0, 0.0, 0.0), 4.0, yaw_sp_rad=-3.0)
    assert q.euler_rad[2] == pytest.approx(-3.0, abs=5e-3)


def test_motor_lag_is_first_order_with_the_configured_time_constant():
    q = Quadrotor(P, NO_GE, pos_ned_m=(0, 0, -50))
    hover = q.rotor_thrust_n[0]
    for _ in range(3):
        q.step((0, 0, 0), DT, motors_on=False)
    assert q.rotor_thrust_n[0] == pytest.approx(hover * math.exp(-0.03 / P.motor_tau_s), rel=1e-12)


def test_disarmed_vehicle_falls_and_lands():
    q = Quadrotor(P, QUIET, pos_ned_m=(0, 0, -2))
    fly(q, (0.0, 0.0, 0.0), 1.5, motors_on=False)
    assert q.on_ground and q.pos_ned_m[2] == 0.0
    assert q.rotor_thrust_n == pytest.approx((0, 0, 0, 0), abs=1e-12)


def test_rotor_thrusts_stay_within_limits_under_a_full_climb():
    q = Quadrotor(P, NO_GE, pos_ned_m=(0, 0, -1))
    peak = 0.0
    for _ in range(100):
        q.step((3.0, 0.0, -5.0), DT)
        assert all(0.0 <= t <= P.rotor_thrust_max_n for t in q.rotor_thrust_n)
        peak = max(peak, *q.rotor_thrust_n)
    assert peak > 0.95 * P.rotor_thrust_max_n


def test_vehicle_with_a_weak_rotor_still_holds_hover():
    weak = dataclasses.replace(P, rotor_thrust_scale=(0.9, 1.0, 1.0, 1.0))
    q = Quadrotor(weak, QUIET, pos_ned_m=(0, 0, -1))
    for _ in range(500):
        x, y, z = q.pos_ned_m
        q.step((-x, -y, -1.0 - z), DT)
    assert q.pos_ned_m == pytest.approx((0.0, 0.0, -1.0), abs=0.02)
    assert abs(q.euler_rad[0]) < 0.01 and abs(q.euler_rad[1]) < 0.01


def test_battery_sag_lowers_thrust_per_command_and_max_thrust_over_flight_time():
    sag = dataclasses.replace(P, battery_sag_per_s=0.03)
    q = Quadrotor(sag, NO_GE, pos_ned_m=(0, 0, -100))
    fly(q, (0.0, 0.0, 0.0), 10.0)
    sag_accel_mps3 = 0.03 * P.g_mps2 / 0.7 ** 2
    assert q.vel_ned_mps[2] == pytest.approx(sag_accel_mps3 / P.vel_ki_z_ps2, rel=0.1)
    assert sum(q.rotor_thrust_n) == pytest.approx(P.mass_kg * P.g_mps2, rel=0.05)
    peak = max(max(q.rotor_thrust_n) for _ in fly(q, (0.0, 0.0, -5.0), 0.3))
    assert P.rotor_thrust_max_n * (1.0 - 0.03 * 10.3) * 0.97 <= peak <= P.rotor_thrust_max_n * (1.0 - 0.03 * 10.0)


def test_heavier_vehicle_climbs_late_until_the_onboard_integrator_catches_up():
    heavy = load_vehicle_params(None, mass_kg=P.mass_kg * 1.15)
    assert heavy.ff_mass_kg == P.mass_kg
    nominal, loaded = Quadrotor(P, QUIET), Quadrotor(heavy, QUIET)
    fly(nominal, (0.0, 0.0, -0.5), 1.5)
    fly(loaded, (0.0, 0.0, -0.5), 1.5)
    assert loaded.pos_ned_m[2] > nominal.pos_ned_m[2] + 0.02
    fly(loaded, (0.0, 0.0, -0.5), 4.0)
    assert loaded.vel_ned_mps[2] == pytest.approx(-0.5, abs=0.01)


def test_mean_wind_drags_a_falling_vehicle_to_the_wind_speed():
    env = load_environment(None, wind={"mean_ned_mps": [2.0, -1.0, 0.0]})
    lin = dataclasses.replace(P, drag_quad_ns2pm2=(0.0, 0.0, 0.0))
    q = Quadrotor(lin, env, pos_ned_m=(0, 0, -5000))
    fly(q, (0, 0, 0), 25.0, motors_on=False)
    assert q.vel_ned_mps[:2] == pytest.approx((2.0, -1.0), abs=1e-3)
    assert q.vel_ned_mps[2] == pytest.approx(lin.mass_kg * lin.g_mps2 / lin.drag_lin_nspm[2], rel=1e-3)
    assert q.wind_ned_mps == (2.0, -1.0, 0.0)


def rotational_energy(q: Quadrotor) -> float:
    p, r_, s = q.rates_body_radps
    return 0.5 * (P.ixx_kgm2 * p * p + P.iyy_kgm2 * r_ * r_ + P.izz_kgm2 * s * s)


def test_torque_free_rotation_keeps_rotational_energy_and_momentum():
    q = Quadrotor(P, NO_GE, pos_ned_m=(0, 0, -1000))
    q.set_state(rates_body_radps=(1.0, -2.0, 0.5), euler_rad=(0.1, -0.2, 0.3))
    e0 = rotational_energy(q)
    h0 = math.hypot(*(i * w for i, w in zip((P.ixx_kgm2, P.iyy_kgm2, P.izz_kgm2), q.rates_body_radps)))
    fly(q, (0, 0, 0), 1.0, motors_on=False)
    h1 = math.hypot(*(i * w for i, w in zip((P.ixx_kgm2, P.iyy_kgm2, P.izz_kgm2), q.rates_body_radps)))
    assert abs(rotational_energy(q) / e0 - 1.0) < 1e-9
    assert abs(h1 / h0 - 1.0) < 1e-9
    assert q.rates_body_radps != pytest.approx((1.0, -2.0, 0.5), abs=0.1)


def test_free_fall_keeps_potential_plus_kinetic_energy():
    frictionless = dataclasses.replace(P, drag_lin_nspm=(0, 0, 0), drag_quad_ns2pm2=(0, 0, 0))
    q = Quadrotor(frictionless, NO_GE, pos_ned_m=(0, 0, -1000))
    fly(q, (0, 0, 0), 1.0, motors_on=False)
    q.set_state(vel_ned_mps=(1.0, 2.0, -3.0))
    m, g = P.mass_kg, P.g_mps2

    def energy() -> float:
        return -m * g * q.pos_ned_m[2] + 0.5 * m * sum(v * v for v in q.vel_ned_mps)

    e0 = energy()
    fly(q, (0, 0, 0), 3.0, motors_on=False)
    assert q.vel_ned_mps[2] > 20.0
    assert abs(energy() / e0 - 1.0) < 1e-9


def test_energy_lost_in_a_fall_equals_the_work_of_drag():
    q = Quadrotor(P, NO_GE, pos_ned_m=(0, 0, -1000))
    fly(q, (0, 0, 0), 1.0, motors_on=False)
    q.set_state(vel_ned_mps=(3.0, -2.0, 0.0))
    m, g, h = P.mass_kg, P.g_mps2, P.substep_s

    def energy() -> float:
        return -m * g * q.pos_ned_m[2] + 0.5 * m * sum(v * v for v in q.vel_ned_mps)

    def drag_power() -> float:
        return sum((cl + cq * abs(v)) * v * v for cl, cq, v in zip(P.drag_lin_nspm, P.drag_quad_ns2pm2, q.vel_ned_mps))

    e0, powers = energy(), [drag_power()]
    for _ in range(2000):
        q.step((0, 0, 0), h, motors_on=False)
        powers.append(drag_power())
    work = h / 3.0 * (powers[0] + powers[-1] + 4.0 * sum(powers[1:-1:2]) + 2.0 * sum(powers[2:-1:2]))
    assert work > 5.0
    assert e0 - energy() == pytest.approx(work, rel=1e-7)


@settings(max_examples=200, deadline=None)
@given(st.floats(1.0, 6.0), st.floats(-0.05, 0.05), st.floats(-0.05, 0.05), st.floats(-0.01, 0.01))
def test_mixer_inverts_eq14_inside_the_thrust_limits(thrust, m1, m2, m3):
    t = mix(thrust, m1, m2, m3, P.arm_m, P.kq_over_kt_m, 10.0)
    assert all(0.0 <= ti <= 10.0 for ti in t)
    if min(t) > 0.0 and max(t) < 10.0:
        assert rotor_wrench(*t, P.arm_m, P.kq_over_kt_m) == pytest.approx((thrust, m1, m2, m3), abs=1e-12)


@settings(max_examples=200, deadline=None)
@given(st.floats(0.0, 8.0), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-0.02, 0.02))
def test_saturated_mixer_keeps_torques_before_collective_thrust(thrust, m1, m2, m3):
    tmax = P.rotor_thrust_max_n
    t = mix(thrust, m1, m2, m3, P.arm_m, P.kq_over_kt_m, tmax)
    assert all(0.0 <= ti <= tmax for ti in t)
    _, w1, w2, w3 = rotor_wrench(*t, P.arm_m, P.kq_over_kt_m)
    spread = max(abs(m1) / P.arm_m, abs(m2) / P.arm_m) + abs(m3) / (2 * P.kq_over_kt_m)
    if spread <= tmax / 2.0:
        assert (w1, w2, w3) == pytest.approx((m1, m2, m3), abs=1e-12)


def test_gusts_push_a_hovering_vehicle_off_its_spot():
    env = EnvironmentConfig(wind=WindConfig(gusts_enabled=True, gust_mean_interval_s=1.0))
    calm = Quadrotor(P, QUIET, pos_ned_m=(0, 0, -1))
    gusty = Quadrotor(P, env, seed=4, pos_ned_m=(0, 0, -1))
    fly(calm, (0, 0, 0), 6.0)
    states = fly(gusty, (0, 0, 0), 6.0)
    assert calm.pos_ned_m == pytest.approx((0, 0, -1), abs=1e-9)
    assert max(math.hypot(s[3], s[4]) for s in states) > 0.1


def test_bad_inputs_raise_value_errors_naming_the_problem():
    q = Quadrotor(P, QUIET)
    with pytest.raises(ValueError, match="dt_s"):
        q.step((0, 0, 0), 0.0105)
    with pytest.raises(ValueError, match="vel_sp_ned_mps"):
        q.step((0, float("nan"), 0), DT)
    with pytest.raises(ValueError, match="vel_sp_ned_mps"):
        q.step((0, 0), DT)
    with pytest.raises(ValueError, match="pos_ned_m"):
        Quadrotor(P, QUIET, pos_ned_m=(0, 0, float("inf")))
    with pytest.raises(ValueError, match="seed"):
        Quadrotor(P, QUIET, seed=-1)


command = st.tuples(st.floats(-20.0, 20.0), st.floats(-20.0, 20.0), st.floats(-20.0, 20.0))


@settings(max_examples=10, deadline=None)
@given(st.lists(command, min_size=1, max_size=8), st.integers(0, 2 ** 16))
def test_any_command_sequence_keeps_the_vehicle_finite_above_ground_and_within_limits(commands, seed):
    env = load_environment(None, wind={"dryden_enabled": True, "gusts_enabled": True}, noise={"enabled": True})
    q = Quadrotor(P, env, seed=seed, pos_ned_m=(0.0, 0.0, -0.5))
    for cmd in commands:
        for _ in range(25):
            q.step(cmd, DT)
            s = q.state
            assert all(math.isfinite(v) for v in s)
            assert s[2] <= 0.0
            assert math.acos(math.cos(s[6]) * math.cos(s[7])) < P.tilt_max_rad + 0.15
            assert math.hypot(s[3], s[4]) < P.vel_xy_max_mps + 2.5
            assert all(0.0 <= t <= P.rotor_thrust_max_n * 4.0 / 3.0 for t in q.rotor_thrust_n)
