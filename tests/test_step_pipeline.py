"""The step pipeline on its own: real control path, a vehicle state fed by hand, the send and the log as lists."""

from __future__ import annotations

import math

import pytest

from esaf2c_offboard.config import load_config
from esaf2c_offboard.link.autopilot import PX4
from esaf2c_offboard.link.telemetry import Position
from esaf2c_offboard.link.vehicle import VehicleState
from esaf2c_offboard.link.wire import DIALECT
from esaf2c_offboard.mission import Mission
from esaf2c_offboard.phases import Action, Phase
from esaf2c_offboard.step import MODE_CONFIRM_S, Failsafe, FailsafeReason, StepPipeline, StepRecord
from esaf2c_offboard.stepper import SoloStepper

HOVER = "mission.points=[{x_m=0.0, y_m=0.0, alt_m=1.0, hold_s=10.0}]"


class Rig:
    """A pipeline at 100 Hz hovering at 1 m, with what it sends, records and trips kept."""

    def __init__(self, *overrides: str) -> None:
        self.cfg = load_config(None, ["loop.rate_hz=100", HOVER, *overrides])
        self.vehicle = VehicleState()
        self.vehicle.autopilot = PX4
        self.set_mode("OFFBOARD")
        self.sent: list[tuple[float, float, float]] = []
        self.records: list[tuple[Phase, tuple[float, float, float]]] = []
        self.trips: list[Failsafe] = []
        path = SoloStepper(self.cfg).control_path()
        self.pipeline = StepPipeline(
            self.cfg.failsafe, period_s=0.01, vehicle_clock=True, vehicle=self.vehicle, path=path,
            track=Mission(self.cfg.mission, (0.0, 0.0, -1.0)), send=self.send,
            record=lambda st, sent, lat, phase: self.records.append((phase, sent)), on_trip=self.trips.append)

    def set_mode(self, mode: str) -> None:
        self.vehicle.on_heartbeat(PX4.custom_mode(mode), DIALECT.MAV_MODE_FLAG_SAFETY_ARMED)

    def send(self, u: tuple[float, float, float]) -> tuple[tuple[float, float, float], int]:
        self.sent.append(u)
        return u, 0

    def step(self, t_s: float, pos: tuple[float, float, float] = (0.0, 0.0, -1.0), *, now_s: float | None = None,
             fresh: bool = True) -> StepRecord:
        st = StepRecord(Position(t_s, pos, (0.0, 0.0, 0.0)), fresh, t_s, t_s if now_s is None else now_s, 0.0,
                        Phase.CONTROL)
        self.pipeline.step(st)
        return st


def test_a_step_on_the_reference_sends_the_paths_setpoint_and_records_it():
    rig = Rig()
    for k in range(5):
        st = rig.step(10.0 + 0.01 * k, (0.0, 0.0, -0.9))
    assert len(rig.sent) == 5 and rig.records[-1] == (Phase.CONTROL, st.u)
    assert st.t_m == pytest.approx(0.04) and st.dt == pytest.approx(0.01)
    assert st.e[2] == pytest.approx(-0.1, abs=1e-3) and st.u[2] < 0.0     # below the reference: climb (z down)
    assert rig.trips == []


def test_the_mode_taken_trips_after_its_confirmation_with_the_mode_as_detail():
    rig = Rig()
    rig.step(10.0)
    rig.set_mode("POSCTL")
    rig.step(10.01)
    assert rig.trips == [] and len(rig.sent) == 1                      # no setpoint at once, not tripped yet
    rig.step(10.01 + MODE_CONFIRM_S + 1e-3)
    assert [(f.reason, f.action, f.detail, f.label) for f in rig.trips] == [
        (FailsafeReason.MODE_TAKEN, Action.RELEASE, "POSCTL", "mode_taken:POSCTL")]


def test_a_stale_position_sends_zero_velocity_then_trips_its_action():
    rig = Rig("failsafe.position_max_age_s=0.3", "failsafe.stale_zero_s=0.5")
    rig.step(10.0)
    rig.step(10.0, now_s=10.4, fresh=False)
    assert rig.sent[-1] == (0.0, 0.0, 0.0) and rig.records[-1][0] == Phase.STALE and rig.trips == []
    rig.step(10.0, now_s=10.95, fresh=False)
    assert [(f.reason, f.action) for f in rig.trips] == [(FailsafeReason.STALE_POSITION, Action.HOLD)]
    assert rig.pipeline.stale_since_s == pytest.approx(10.4)


def test_outside_the_fence_trips_geofence_and_sends_nothing():
    rig = Rig()
    rig.step(10.0, (20.0, 0.0, -1.0))
    assert rig.sent == [] and [f.reason for f in rig.trips] == [FailsafeReason.GEOFENCE]


def test_a_runaway_error_sends_zero_and_lands():
    rig = Rig("failsafe.max_error_m=0.5", "failsafe.fence_north_m=[-50.0, 50.0]")
    rig.step(10.0, (3.0, 0.0, -1.0))
    assert rig.sent == [(0.0, 0.0, 0.0)] and rig.records == []
    assert [(f.reason, f.action, f.label) for f in rig.trips] == [
        (FailsafeReason.RUNAWAY_ERROR, Action.LAND, "runaway_error")]


def test_a_guard_after_the_path_ends_the_step_before_the_send():
    rig = Rig()
    st = StepRecord(Position(10.0, (0.0, 0.0, -0.9), (0.0, 0.0, 0.0)), True, 10.0, 10.0, 0.0, Phase.CONTROL)
    rig.pipeline.step(st, guard=lambda s: True)
    assert rig.sent == [] and rig.records == [] and not all(math.isclose(u, 0.0) for u in st.u)


def test_the_mission_ends_at_its_duration_and_counts_missed_deadlines_up_to_it():
    rig = Rig()
    for k in [*range(10), *range(13, 1000), 1030]:
        rig.step(10.0 + 0.01 * k)
    assert rig.pipeline.mission_done and rig.pipeline.missed_deadlines == 3


def test_a_held_mission_clock_stands_still_over_its_steps_and_counts_the_time_held():
    rig = Rig()
    for k in range(15):
        st = rig.step(10.0 + 0.01 * k)
        if 5 <= k < 10:
            rig.pipeline.hold_clock(st)
            assert st.t_m == pytest.approx(0.04)
    assert st.t_m == pytest.approx(0.09) and rig.pipeline.mission_time_s() == pytest.approx(0.09)
    assert rig.pipeline.held_s == pytest.approx(0.05)


def test_a_vehicle_restart_trips_before_anything_else():
    rig = Rig()
    rig.step(10.0)
    rig.vehicle.restarts += 1
    rig.step(0.5, (20.0, 0.0, -1.0))        # outside the fence too: the restart has priority
    assert [(f.reason, f.action) for f in rig.trips] == [(FailsafeReason.VEHICLE_RESTART, Action.EXIT)]
