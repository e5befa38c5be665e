"""The pure telemetry checks: final setpoint guard, sequence tracking, position validation, vehicle clock."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from esaf2c_offboard.control.limits import VelocityLimits
from esaf2c_offboard.link.telemetry import (
    LinkCounters,
    Position,
    PositionValidator,
    SequenceTracker,
    VehicleClock,
)

anything = st.floats(allow_nan=True, allow_infinity=True)


@given(anything, anything, anything)
def test_guard_never_lets_a_nonfinite_or_unlimited_value_through(vx, vy, vz):
    lim = VelocityLimits(xy_mps=1.5, up_mps=1.0, down_mps=0.5)
    (gx, gy, gz), changed = lim.guard((vx, vy, vz))
    assert all(math.isfinite(v) for v in (gx, gy, gz))
    assert math.hypot(gx, gy) <= 1.5 * (1.0 + 1e-12) and -1.0 <= gz <= 0.5
    assert changed == ((gx, gy, gz) != (vx, vy, vz) or any(math.isnan(v) for v in (vx, vy, vz)))


def test_guard_limits_a_diagonal_command_to_max_vel_xy_horizontally_keeping_its_direction():
    (gx, gy, gz), changed = VelocityLimits(xy_mps=1.0).guard((1.0, 1.0, 0.2))
    assert changed and math.hypot(gx, gy) == pytest.approx(1.0) and gx == pytest.approx(gy) and gz == 0.2
    assert VelocityLimits(xy_mps=1.0).guard((0.6, -0.8, 0.0)) == ((0.6, -0.8, 0.0), False)  # 1.0 m/s: untouched


@given(st.lists(st.integers(0, 255), min_size=1, max_size=60))
def test_in_order_sequences_count_exactly_the_skipped_numbers(steps):
    tracker, c = SequenceTracker(), LinkCounters()
    seq, expected_lost = 0, 0
    tracker.observe(seq, c)
    for gap in steps:
        gap = gap % 100
        seq = (seq + gap + 1) % 256
        expected_lost += gap
        tracker.observe(seq, c)
    assert (c.lost, c.duplicates, c.reordered) == (expected_lost, 0, 0)


def _p(t_s: float, x: float, vx: float = 0.0) -> Position:
    return Position(t_s, (x, 0.0, -1.0), (vx, 0.0, 0.0))


def test_validator_believes_a_first_position_only_after_consistent_samples_and_notices_a_confirmed_restart():
    v, c = PositionValidator(max_jump_m=0.5, confirm_samples=3), LinkCounters()
    assert [v.check(_p(10.0 + 0.01 * i, 0.01 * i, 1.0), c) for i in range(5)] == ["pending", "pending", "ok", "ok",
                                                                                     "ok"]
    assert v.check(_p(10.02, 0.0), c) == "backwards"
    assert v.check(_p(10.10, 0.7), c) == "jump"
    assert v.check(_p(10.05, 0.05), c) == "ok"                 # the jump did not stay: the old track goes on
    assert [v.check(_p(0.02 + 0.01 * i, 0.7), c) for i in range(3)] == ["backwards", "backwards", "restart"]
    assert v.check(_p(0.05, 0.71), c) == "ok"
    assert (c.rejected_backwards, c.rejected_jump, c.vehicle_restarts, c.position_resets) == (3, 1, 1, 0)


def test_one_forged_first_sample_or_time_at_zero_is_never_believed():
    v, c = PositionValidator(max_jump_m=1.0, confirm_samples=3), LinkCounters()
    assert v.check(_p(5.00, 50.0), c) == "pending"            # a point 50 m away, alone
    assert [v.check(_p(5.01 + 0.01 * i, 0.0), c) for i in range(3)] == ["jump", "pending", "ok"]
    assert v.last is not None and v.last.pos_ned_m[0] == 0.0
    assert v.check(_p(0.0, 0.0), c) == "backwards"             # one boot time back at 0: not a restart
    assert v.check(_p(5.04, 0.0), c) == "ok"
    assert (c.rejected_jump, c.vehicle_restarts) == (1, 0)


def test_a_jump_that_stays_consistent_is_a_reset_with_its_delta_and_one_that_does_not_stays_rejected():
    v, c = PositionValidator(max_jump_m=1.0, confirm_samples=4), LinkCounters()
    for i in range(4):
        v.check(_p(1.0 + 0.01 * i, 0.5 * 0.01 * i, 0.5), c)  # moving north at 0.5 m/s
    assert v.check(_p(1.10, 9.0), c) == "jump"                # a spike, then the old track
    assert v.check(_p(1.11, 0.055, 0.5), c) == "ok"
    verdicts = [v.check(_p(1.12 + 0.01 * i, 2.06 + 0.005 * i, 0.5), c) for i in range(4)]
    assert verdicts == ["jump", "jump", "jump", "reset"]
    assert v.reset_delta_ned_m == pytest.approx((2.0, 0.0, 0.0), abs=1e-9)  # 2.06 less 0.055 + 0.5 * 0.01
    assert v.check(_p(1.16, 2.08, 0.5), c) == "ok"
    assert (c.rejected_jump, c.position_resets) == (4, 1)


def test_an_announced_reset_is_taken_at_once_and_a_jump_after_a_long_gap_as_it_is():
    v, c = PositionValidator(max_jump_m=1.0, confirm_samples=3), LinkCounters()
    for i in range(3):
        v.check(_p(1.0 + 0.01 * i, 0.0), c)
    v.announce_reset()
    assert v.check(_p(1.03, -3.0), c) == "reset" and v.reset_delta_ned_m == pytest.approx((-3.0, 0.0, 0.0))
    assert [v.check(_p(3.0 + 0.01 * i, 0.0), c) for i in range(3)] == ["jump", "jump", "ok"]  # 2 s later
    assert c.position_resets == 1


@given(st.floats(0.5, 50.0))
def test_vehicle_clock_measures_the_speed_up_and_extrapolates_only_after_silence(k):
    clock = VehicleClock(window_s=0.2, grace_s=0.05)
    for i in range(30):
        wall = 0.01 * i
        clock.observe(100.0 + k * wall, wall)
    assert math.isclose(clock.speed, k, rel_tol=1e-6)
    last_v = 100.0 + k * 0.29
    assert clock.now(0.30) == last_v  # within the grace: the newest timestamp
    # past the grace: extrapolated from the newest message's arrival, so its age is never underestimated
    assert math.isclose(clock.now(0.29 + 0.05 + 0.1), last_v + 0.15 * k, rel_tol=1e-9)


def _feed(clock: VehicleClock, vehicle_s: float, wall_s: float, k: float, duration_s: float) -> tuple[float, float]:
    """Messages every 10 ms of wall time for ``duration_s`` with the vehicle ``k`` times faster; the last reading."""
    for _ in range(round(duration_s / 0.01)):
        vehicle_s += k * 0.01
        wall_s += 0.01
        clock.observe(vehicle_s, wall_s)
    return vehicle_s, wall_s


def test_vehicle_clock_keeps_its_speed_through_a_simulator_pause_then_times_a_link_cut_at_it():
    clock = VehicleClock()
    v, w = _feed(clock, 0.0, 0.0, 10.0, 3.0)
    assert math.isclose(clock.speed, 10.0, rel_tol=1e-6)
    w += 1.5                                 # the SITL paused 1.5 s (waited for the app, or was descheduled)
    v, w = _feed(clock, v, w, 10.0, 0.25)    # one window spans the pause: 2.5 sim s in 1.75 wall s
    assert math.isclose(clock.speed, 10.0, rel_tol=1e-6)
    # then the link is cut: 2 s of vehicle time pass in 0.2 s of wall time, not 1.4 s at the paused ratio
    assert clock.now(w + 0.2) == pytest.approx(v + 2.0, rel=1e-6)


def test_vehicle_clock_follows_a_lasting_change_of_speed_within_its_history():
    clock = VehicleClock()
    v, w = _feed(clock, 0.0, 0.0, 10.0, 3.0)
    v, w = _feed(clock, v, w, 2.0, 0.6)
    assert math.isclose(clock.speed, 10.0, rel_tol=1e-6)   # three slow windows of nine: outvoted
    _feed(clock, v, w, 2.0, 0.6)
    assert math.isclose(clock.speed, 2.0, rel_tol=1e-6)    # six of nine: the new pace


def test_vehicle_clock_outvotes_a_catch_up_burst_after_a_pause():
    clock = VehicleClock()
    v, w = _feed(clock, 0.0, 0.0, 5.0, 2.0)
    v, w = _feed(clock, v, w, 50.0, 0.2)     # the SITL replays a backlog ten times faster
    assert math.isclose(clock.speed, 5.0, rel_tol=1e-6)
