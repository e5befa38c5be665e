"""Vehicle and environment configuration: TOML files equal the defaults, bad input is named."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from sim_bridge.world.environment import EnvironmentConfig, load_environment
from sim_bridge.world.params import VehicleParams, load_vehicle_params

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_vehicle_toml_equals_the_dataclass_defaults():
    assert load_vehicle_params(CONFIGS / "vehicle-ardrone.toml") == VehicleParams()
    assert load_vehicle_params() == VehicleParams()


def test_app_loop_vehicle_is_the_nominal_one_with_the_app_loops_20_ms():
    assert load_vehicle_params(CONFIGS / "vehicle-app-loop.toml") == dataclasses.replace(
        VehicleParams(), cmd_latency_s=0.02)


def test_environment_toml_equals_the_dataclass_defaults():
    assert load_environment(CONFIGS / "environment.toml") == EnvironmentConfig()
    assert load_environment() == EnvironmentConfig()


def test_vehicle_overrides_apply_and_a_mass_change_is_hidden_from_the_feed_forward():
    p = load_vehicle_params(CONFIGS / "vehicle-ardrone.toml", mass_kg=0.5, cmd_latency_s=0.05)
    assert (p.mass_kg, p.ff_mass_kg, p.cmd_latency_s) == (0.5, 0.429, 0.05)
    told = load_vehicle_params(None, mass_kg=0.5, ff_mass_kg=0.5)
    assert told.ff_mass_kg == 0.5
    weak = load_vehicle_params({"vehicle": {"rotor_thrust_scale": [0.9, 1, 1, 1]}})
    assert weak.rotor_thrust_scale == (0.9, 1.0, 1.0, 1.0)


def test_environment_overrides_by_section_and_by_dotted_key():
    env = load_environment(CONFIGS / "environment.toml", wind={"gusts_enabled": True}, **{"noise.power_m2s": 1e-4})
    assert env.wind.gusts_enabled and not env.wind.dryden_enabled
    assert env.noise.power_m2s == 1e-4 and env.noise.variance_m2 == pytest.approx(1e-2)
    assert env.wind.mean_ned_mps == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("overrides, message", [
    ({"mass_kg": -1.0}, "mass_kg"),
    ({"mass_kg": float("nan")}, "mass_kg"),
    ({"tilt_max_rad": 1.6}, "tilt_max_rad"),
    ({"tilt_max_rad": 0.0}, "tilt_max_rad"),
    ({"rotor_thrust_scale": (1.0, 1.0, 1.0)}, "rotor_thrust_scale"),
    ({"drag_lin_nspm": (0.1, -0.1, 0.1)}, "drag_lin_nspm"),
    ({"cmd_latency_s": 0.0105}, "cmd_latency_s"),
    ({"rotor_thrust_max_n": 0.5}, "hover"),
    ({"substep_s": 0.002}, "substep_s"),
    ({"mass_kgg": 0.4}, "mass_kgg"),
    ({"motor_tau_s": "fast"}, "motor_tau_s"),
])
def test_bad_vehicle_values_raise_value_errors_naming_the_key(overrides, message):
    with pytest.raises(ValueError, match=message):
        load_vehicle_params(None, **overrides)


@pytest.mark.parametrize("kwargs, message", [
    ({"wind": {"w20_mps": -1.0}}, "w20_mps"),
    ({"wind": {"gust_duration_s": 0.0}}, "gust_duration_s"),
    ({"wind": {"dryden_enabled": "yes"}}, "dryden_enabled"),
    ({"wind": {"mean_ned_mps": [1.0, 2.0]}}, "mean_ned_mps"),
    ({"noise": {"power_m2s": -1e-5}}, "power_m2s"),
    ({"noise": {"seed": -2}}, "seed"),
    ({"ground_effect": {"min_height_over_radius": 0.2}}, "min_height_over_radius"),
    ({"turbulence": {"on": True}}, "turbulence"),
    ({"wind": {"gust_speed": 2.0}}, "gust_speed"),
])
def test_bad_environment_values_raise_value_errors_naming_the_key(kwargs, message):
    with pytest.raises(ValueError, match=message):
        load_environment(None, **kwargs)


def test_missing_or_broken_files_raise_value_errors(tmp_path):
    with pytest.raises(ValueError, match="nope.toml': No such file"):
        load_vehicle_params(tmp_path / "nope.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("mass_kg = = 1\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_environment(broken)
