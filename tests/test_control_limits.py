"""The one velocity limit (horizontal norm, vertical clamp) in its scalar, per-row and combined forms."""

from __future__ import annotations

import numpy as np
import pytest

from esaf2c_offboard.control.limits import VelocityLimits, clamp_rows
from sim_bridge.autopilot.rules import VehicleRules, rules_within_plant
from sim_bridge.world.params import VehicleParams


def test_clamp_keeps_direction_and_limits_norm_and_vertical():
    lim = VelocityLimits(xy_mps=1.0, up_mps=0.5, down_mps=0.3)
    assert lim.clamp((3.0, 4.0, -2.0)) == pytest.approx((0.6, 0.8, -0.5), abs=1e-15)
    assert lim.clamp((0.3, -0.4, 1.0)) == (0.3, -0.4, 0.3)


def test_clamp_rows_with_per_row_limits_equals_each_vehicles_clamp():
    rng = np.random.default_rng(3)
    v = rng.normal(0.0, 3.0, (50, 3))
    lims = [VelocityLimits(*rng.uniform(0.2, 4.0, 3)) for _ in range(50)]
    got = clamp_rows(v, np.array([x.xy_mps for x in lims]), np.array([x.up_mps for x in lims]),
                     np.array([x.down_mps for x in lims]))
    want = np.array([lim.clamp(tuple(row)) for lim, row in zip(lims, v)])
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(lims[0].clamp_batch(v), np.array([lims[0].clamp(tuple(r)) for r in v]))


def test_rules_within_plant_take_the_tighter_limit_of_each():
    rules = rules_within_plant(VehicleRules(vel_max_xy_mps=12.0, vel_max_up_mps=0.5, vel_max_down_mps=1.5),
                               VehicleParams(vel_xy_max_mps=3.0, climb_max_mps=1.0, descent_max_mps=0.7))
    assert rules.velocity_limits() == VelocityLimits(3.0, 0.5, 0.7)
