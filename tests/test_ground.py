"""Cheeseman-Bennett ground effect: the formula, its clamp, and its lift on take-off."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_bridge.autopilot.plant import Quadrotor
from sim_bridge.world.environment import EnvironmentConfig
from sim_bridge.world.ground import GroundEffectConfig, ground_effect_ratio, ground_effect_ratio_array
from sim_bridge.world.params import VehicleParams


@settings(max_examples=200, deadline=None)
@given(st.floats(0.02, 1.0), st.floats(0.5, 20.0))
def test_ratio_matches_cheeseman_bennett_above_the_clamp(radius, height_over_radius):
    h = radius * height_over_radius
    assert ground_effect_ratio(h, radius) == pytest.approx(1.0 / (1.0 - (radius / (4.0 * h)) ** 2), rel=1e-12)
    vectorised = ground_effect_ratio_array(np.array([h]), radius)[0]
    assert vectorised == pytest.approx(ground_effect_ratio(h, radius), rel=1e-15)


@settings(max_examples=100, deadline=None)
@given(st.floats(-5.0, 0.05))
def test_ratio_is_clamped_at_half_a_rotor_radius(height):
    assert ground_effect_ratio(height, 0.1) == pytest.approx(4.0 / 3.0, rel=1e-12)
    assert ground_effect_ratio(height, 0.1, min_height_over_radius=1.0) == pytest.approx(1.0 / (1.0 - 1.0 / 16.0))


def test_ratio_falls_monotonically_to_one_away_from_the_ground():
    heights = np.linspace(0.05, 5.0, 200)
    r = ground_effect_ratio_array(heights, 0.1)
    assert np.all(np.diff(r) < 0.0)
    assert r[-1] == pytest.approx(1.0, abs=1e-4)


def test_bad_ground_effect_inputs_raise_value_errors():
    with pytest.raises(ValueError, match="rotor_radius_m"):
        ground_effect_ratio(0.1, 0.0)
    with pytest.raises(ValueError, match="height_m"):
        ground_effect_ratio(float("nan"), 0.1)
    with pytest.raises(ValueError, match="min_height_over_radius"):
        GroundEffectConfig(min_height_over_radius=0.25)


def test_ground_effect_adds_lift_on_take_off():
    on = Quadrotor(VehicleParams(), EnvironmentConfig())
    off = Quadrotor(VehicleParams(), EnvironmentConfig(ground_effect=GroundEffectConfig(enabled=False)))
    for _ in range(15):
        on.step((0.0, 0.0, -0.5), 0.01)
        off.step((0.0, 0.0, -0.5), 0.01)
    assert not on.on_ground
    assert -on.pos_ned_m[2] > -off.pos_ned_m[2] + 0.005
    assert -on.vel_ned_mps[2] > -off.vel_ned_mps[2]


def test_hover_equilibrium_holds_deep_in_ground_effect():
    near = Quadrotor(VehicleParams(), EnvironmentConfig(), pos_ned_m=(0.0, 0.0, -0.02))
    for _ in range(100):
        near.step((0.0, 0.0, 0.0), 0.01)
    ratio = ground_effect_ratio(0.02 + VehicleParams().rotor_height_m, VehicleParams().rotor_radius_m)
    assert ratio > 1.1
    assert near.pos_ned_m[2] == pytest.approx(-0.02, abs=1e-9)
    assert sum(near.rotor_thrust_n) == pytest.approx(VehicleParams().mass_kg * VehicleParams().g_mps2, rel=1e-9)
