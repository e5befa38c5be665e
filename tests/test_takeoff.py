"""The take-off's state machine, without a SITL (as PX4's Takeoff test)."""

from __future__ import annotations

import pytest

from esaf2c_offboard.takeoff import Takeoff, TakeoffState


def make(in_case: bool = False) -> Takeoff:
    return Takeoff(in_case=in_case, tolerance_m=0.15, timeout_s=10.0)


def test_px4_climbs_with_the_controllers_on_a_track_straight_above_the_start():
    to = make()
    assert to.begin(1.0, (0.3, -0.2, 0.0), by_command=False, now_s=5.0) == TakeoffState.CLIMBING
    assert to.track is not None
    ref, _ = to.track.reference(30.0)
    assert ref == pytest.approx((0.3, -0.2, -1.0))
    assert to.update((0.3, -0.2, -0.5), 6.0) == TakeoffState.CLIMBING
    assert to.update((0.3, -0.2, -0.86), 7.25) == TakeoffState.REACHED
    assert to.duration_s == pytest.approx(2.25) and to.track is None
    assert to.mission_start_ned_m() == (0.3, -0.2, -1.0)
    assert to.report() == {"alt_m": 1.0, "in_case": False, "reached": True, "duration_s": pytest.approx(2.25)}


def test_ardupilot_climbs_on_its_command_and_the_log_follows_the_takeoff_altitude():
    from esaf2c_offboard.mission import Mission
    from esaf2c_offboard.mission.config import MissionConfig, Waypoint

    to = make()
    assert to.begin(1.5, (0.0, 0.0, 0.0), by_command=True, now_s=0.0) == TakeoffState.COMMANDED
    assert to.track is None
    mission = Mission(MissionConfig(points=(Waypoint(2.0, 1.0, 1.5, 5.0),)), (0.0, 0.0, 0.0))
    assert to.climb_reference((0.1, 0.2, -0.4), 1.0, mission) == (0.1, 0.2, -1.5)


def test_in_the_case_the_controllers_fly_the_mission_and_the_climb_is_only_watched():
    from esaf2c_offboard.mission import Mission
    from esaf2c_offboard.mission.config import MissionConfig, Waypoint

    to = make(in_case=True)
    assert to.begin(1.0, (0.0, 0.0, 0.0), by_command=False, now_s=0.0) == TakeoffState.IN_CASE
    assert to.track is None
    mission = Mission(MissionConfig(points=(Waypoint(2.0, 1.0, 1.0, 5.0),)), (0.0, 0.0, 0.0))
    assert to.climb_reference((0.1, 0.2, -0.4), 1.0, mission) == mission.reference(1.0)[0]
    assert to.update((0.0, 0.0, -0.9), 3.0) == TakeoffState.REACHED


def test_a_takeoff_not_reached_within_its_timeout_fails_and_stays_failed():
    to = make()
    to.begin(1.0, (0.0, 0.0, 0.0), by_command=False, now_s=0.0)
    assert to.update(None, 9.9) == TakeoffState.CLIMBING
    assert to.update((0.0, 0.0, -0.3), 10.1) == TakeoffState.FAILED
    assert to.update((0.0, 0.0, -1.0), 10.2) == TakeoffState.FAILED
    assert to.report()["reached"] is False and to.report()["duration_s"] is None


def test_before_it_begins_nothing_is_reached():
    to = make()
    assert to.update((0.0, 0.0, -5.0), 1.0) == TakeoffState.IDLE
    assert to.report() == {"alt_m": None, "in_case": False, "reached": False, "duration_s": None}
