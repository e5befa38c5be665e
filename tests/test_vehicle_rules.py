"""The autopilot rules of sim_bridge.autopilot, driven in-process with the real plant (no UDP)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from esaf2c_offboard.link.mavlink import TYPE_MASK_VELOCITY_ONLY as VEL_ONLY
from sim_bridge.autopilot.modes import px4_custom_mode
from sim_bridge.autopilot.plant import Quadrotor
from sim_bridge.autopilot.rules import (
    FORCE_MAGIC,
    FRAME_BODY_NED,
    FRAME_LOCAL_NED,
    MASK_VX,
    MASK_VY,
    MASK_VZ,
    MASK_X,
    MASK_Y,
    MASK_Z,
    MavResult,
    PlantSample,
    Setpoint,
    SetpointResult,
    Vehicle,
    VehicleRules,
    rules_within_plant,
)
from sim_bridge.world.body import wrap_pi
from sim_bridge.world.params import load_vehicle_params

DT = 0.01
#: SET_POSITION_TARGET_LOCAL_NED type_mask: position only, the velocity-only mask with the two swapped.
POS_ONLY = VEL_ONLY ^ (MASK_X | MASK_Y | MASK_Z | MASK_VX | MASK_VY | MASK_VZ)


class Rig:
    """A Vehicle on the real plant, stepped in sim time."""

    def __init__(self, autopilot: str = "px4", **rules: object) -> None:
        params = load_vehicle_params()
        self.plant = Quadrotor(params, seed=0)
        base = VehicleRules.for_autopilot(autopilot, prearm_delay_s=0.0, **rules)
        self.vehicle = Vehicle(rules_within_plant(base, params), sample=self.sample())

    @property
    def t(self) -> float:
        return self.plant.t_s

    def sample(self) -> PlantSample:
        q = self.plant
        return PlantSample(q.t_s, q.pos_ned_m, q.vel_ned_mps, q.euler_rad[2], q.on_ground)

    def run(self, seconds: float, setpoint: Setpoint | None = None, every: int = 5) -> None:
        for i in range(int(round(seconds / DT))):
            if setpoint is not None and i % every == 0:
                self.vehicle.setpoint(self.t, setpoint)
            act = self.vehicle.step(self.t, self.sample())
            self.plant.step(act.vel_sp_ned_mps, DT, act.yaw_sp_rad, act.motors_on)

    def mode(self, name: str) -> MavResult:
        return self.vehicle.set_mode(self.t, self.vehicle.mode_by_name(name)).result


def climb(vz: float = -0.8) -> Setpoint:
    return Setpoint(FRAME_LOCAL_NED, VEL_ONLY, vel_mps=(0.0, 0.0, vz))


def test_px4_custom_mode_matches_px4_encoding() -> None:
    assert px4_custom_mode(6) == 393216
    assert px4_custom_mode(4, 3) == 0x3040000
    assert px4_custom_mode(4, 6) == 0x6040000


def test_arming_refused_during_prearm_delay_with_reason_then_allowed() -> None:
    v = Vehicle(VehicleRules(prearm_delay_s=5.0))
    out = v.arm(1.0)
    assert out.result == MavResult.TEMPORARILY_REJECTED
    assert "Need Position Estimate" in out.text
    assert any("Need Position Estimate" in text for _, text in v.pop_messages())
    assert not v.armed
    assert v.arm(5.0).result == MavResult.ACCEPTED and v.armed


def test_force_arm_skips_prearm_checks() -> None:
    v = Vehicle(VehicleRules(prearm_delay_s=5.0))
    assert v.arm(0.5, force=True).result == MavResult.ACCEPTED


def test_px4_refuses_offboard_without_recent_setpoint() -> None:
    rig = Rig()
    assert rig.mode("OFFBOARD") == MavResult.TEMPORARILY_REJECTED
    rig.vehicle.setpoint(rig.t, climb())
    rig.run(0.6)                      # the only setpoint is now 0.6 s old: below 2 Hz
    assert rig.mode("OFFBOARD") == MavResult.TEMPORARILY_REJECTED
    rig.run(0.3, climb(), every=10)   # streaming at 10 Hz
    assert rig.mode("OFFBOARD") == MavResult.ACCEPTED
    assert rig.vehicle.mode.name == "OFFBOARD"


def test_px4_offboard_velocity_lifts_off_and_loss_triggers_hold() -> None:
    rig = Rig()
    assert rig.vehicle.arm(rig.t).result == MavResult.ACCEPTED
    rig.run(0.2, climb())
    assert rig.mode("OFFBOARD") == MavResult.ACCEPTED
    rig.run(3.0, climb())
    assert not rig.vehicle.landed
    assert rig.plant.pos_ned_m[2] < -1.5
    rig.run(0.9)                      # under COM_OF_LOSS_T: still offboard
    assert rig.vehicle.mode.name == "OFFBOARD"
    rig.run(0.2)
    assert rig.vehicle.mode.name == "HOLD"
    z_hold = rig.plant.pos_ned_m[2]
    rig.run(3.0)
    assert abs(rig.plant.pos_ned_m[2] - z_hold) < 0.5


def test_px4_offboard_loss_action_land_lands_and_disarms() -> None:
    rig = Rig(offboard_loss_action="land")
    rig.vehicle.arm(rig.t)
    rig.run(0.2, climb())
    rig.mode("OFFBOARD")
    rig.run(1.5, climb())
    rig.run(1.2)
    assert rig.vehicle.mode.name == "LAND"
    rig.run(8.0)
    assert rig.vehicle.landed and not rig.vehicle.armed


def test_px4_preflight_auto_disarm_after_arming_without_takeoff() -> None:
    rig = Rig()
    rig.vehicle.arm(rig.t)
    rig.run(9.8)
    assert rig.vehicle.armed
    rig.run(0.3)
    assert not rig.vehicle.armed


def test_disarm_in_flight_refused_unless_forced() -> None:
    rig = Rig()
    rig.vehicle.arm(rig.t)
    assert rig.vehicle.takeoff(rig.t, 2.0).result == MavResult.ACCEPTED
    rig.run(3.0)
    assert not rig.vehicle.landed
    assert rig.vehicle.disarm(rig.t).result == MavResult.DENIED
    assert rig.vehicle.armed
    assert rig.vehicle.disarm(rig.t, force=True).result == MavResult.ACCEPTED
    assert not rig.vehicle.armed


def test_px4_takeoff_reaches_altitude_then_holds_and_land_disarms() -> None:
    rig = Rig()
    rig.vehicle.arm(rig.t)
    rig.vehicle.takeoff(rig.t, 2.0)
    assert rig.vehicle.mode.name == "TAKEOFF"
    rig.run(5.0)
    assert rig.vehicle.mode.name == "HOLD"
    assert -rig.plant.pos_ned_m[2] == pytest.approx(2.0, abs=0.25)
    assert rig.vehicle.land(rig.t).result == MavResult.ACCEPTED
    rig.run(5.0)
    assert rig.vehicle.landed
    rig.run(2.1)
    assert not rig.vehicle.armed


def test_ardupilot_guided_ignores_velocity_on_ground_until_takeoff() -> None:
    rig = Rig("ardupilot")
    assert rig.mode("GUIDED") == MavResult.ACCEPTED
    rig.vehicle.arm(rig.t)
    rig.run(2.0, climb())
    assert rig.vehicle.landed and rig.plant.pos_ned_m[2] == 0.0
    assert rig.vehicle.takeoff(rig.t, 1.0).result == MavResult.ACCEPTED
    rig.run(3.0)
    assert -rig.plant.pos_ned_m[2] == pytest.approx(1.0, abs=0.2)


def test_ardupilot_takeoff_refused_outside_guided_or_disarmed() -> None:
    rig = Rig("ardupilot")
    assert rig.vehicle.takeoff(rig.t, 1.0).result == MavResult.FAILED     # STABILIZE
    rig.mode("GUIDED")
    assert rig.vehicle.takeoff(rig.t, 1.0).result == MavResult.FAILED     # not armed
    rig.vehicle.arm(rig.t)
    assert rig.vehicle.takeoff(rig.t, -1.0).result == MavResult.FAILED    # below the vehicle


def test_ardupilot_guided_velocity_stops_after_guid_timeout() -> None:
    rig = Rig("ardupilot")
    rig.mode("GUIDED")
    rig.vehicle.arm(rig.t)
    rig.vehicle.takeoff(rig.t, 1.5)
    rig.run(3.0)
    rig.run(2.0, Setpoint(FRAME_LOCAL_NED, VEL_ONLY, vel_mps=(1.0, 0.0, 0.0)))
    assert rig.plant.vel_ned_mps[0] > 0.8
    rig.run(2.8)                       # under GUID_TIMEOUT: still moving
    assert rig.plant.vel_ned_mps[0] > 0.8
    rig.run(3.0)
    assert abs(rig.plant.vel_ned_mps[0]) < 0.15
    assert rig.vehicle.mode.name == "GUIDED"


def test_ardupilot_ignores_setpoints_outside_guided() -> None:
    rig = Rig("ardupilot")
    assert rig.vehicle.setpoint(rig.t, climb()) == SetpointResult.IGNORED_MODE


def test_setpoint_non_finite_used_field_rejected_ignored_field_allowed() -> None:
    v = Vehicle(VehicleRules())
    nan = float("nan")
    bad = Setpoint(FRAME_LOCAL_NED, VEL_ONLY, vel_mps=(nan, 0.0, 0.0))
    assert v.setpoint(0.0, bad) == SetpointResult.REJECTED_NONFINITE
    assert v.last_setpoint_age_s(0.0) == math.inf
    ok = Setpoint(FRAME_LOCAL_NED, VEL_ONLY, pos_m=(nan, nan, nan), vel_mps=(0.5, 0.0, 0.0), yaw_rad=nan)
    assert v.setpoint(0.0, ok) == SetpointResult.ACCEPTED


def test_px4_rejects_body_ned_position_and_unknown_frames() -> None:
    v = Vehicle(VehicleRules())
    assert v.setpoint(0.0, Setpoint(FRAME_BODY_NED, POS_ONLY, pos_m=(1.0, 0.0, -1.0))) == SetpointResult.REJECTED_FRAME
    assert v.setpoint(0.0, Setpoint(6, VEL_ONLY)) == SetpointResult.REJECTED_FRAME
    assert v.setpoint(0.0, Setpoint(FRAME_LOCAL_NED, 0xFFF)) == SetpointResult.REJECTED_MASK


@settings(max_examples=50, deadline=None)
@given(st.floats(-1e9, 1e9), st.floats(-1e9, 1e9), st.floats(-1e9, 1e9))
def test_absurd_velocity_setpoints_are_clamped_to_the_limits(vx: float, vy: float, vz: float) -> None:
    rules = VehicleRules()
    v = Vehicle(rules)
    v.arm(10.0)
    res = v.setpoint(10.0, Setpoint(FRAME_LOCAL_NED, VEL_ONLY, vel_mps=(vx, vy, vz)))
    assert res in (SetpointResult.ACCEPTED, SetpointResult.CLAMPED)
    v.set_mode(10.0, v.mode_by_name("OFFBOARD"))
    act = v.step(10.01, PlantSample(10.01, (0.0, 0.0, -5.0), (0.0, 0.0, 0.0), 0.0, False))
    cx, cy, cz = act.vel_sp_ned_mps
    assert math.hypot(cx, cy) <= rules.vel_max_xy_mps + 1e-9
    assert -rules.vel_max_up_mps - 1e-9 <= cz <= rules.vel_max_down_mps + 1e-9
    assert all(math.isfinite(c) for c in act.vel_sp_ned_mps)


def test_body_ned_velocity_is_rotated_by_heading() -> None:
    v = Vehicle(VehicleRules(), sample=PlantSample(0.0, (0.0, 0.0, -3.0), (0.0, 0.0, 0.0), math.pi / 2, False))
    v.arm(10.0, force=True)
    v.setpoint(10.0, Setpoint(FRAME_BODY_NED, VEL_ONLY, vel_mps=(1.0, 0.0, 0.0)))
    v.set_mode(10.0, v.mode_by_name("OFFBOARD"))
    act = v.step(10.01, PlantSample(10.01, (0.0, 0.0, -3.0), (0.0, 0.0, 0.0), math.pi / 2, False))
    assert act.vel_sp_ned_mps[0] == pytest.approx(0.0, abs=1e-9)
    assert act.vel_sp_ned_mps[1] == pytest.approx(1.0)


def test_position_setpoint_with_feed_forward_adds_p_term() -> None:
    rules = VehicleRules()
    v = Vehicle(rules, sample=PlantSample(0.0, (0.0, 0.0, -3.0), (0.0, 0.0, 0.0), 0.0, False))
    v.arm(10.0, force=True)
    mask = 1024 | 2048 | 64 | 128 | 256   # position + velocity, no accel, no yaw
    v.setpoint(10.0, Setpoint(FRAME_LOCAL_NED, mask, pos_m=(1.0, 0.0, -3.0), vel_mps=(0.5, 0.0, 0.0)))
    v.set_mode(10.0, v.mode_by_name("OFFBOARD"))
    act = v.step(10.01, PlantSample(10.01, (0.0, 0.0, -3.0), (0.0, 0.0, 0.0), 0.0, False))
    assert act.vel_sp_ned_mps[0] == pytest.approx(0.5 + rules.pos_gain_xy * 1.0)


def test_yaw_rate_setpoint_integrates_yaw() -> None:
    s = PlantSample(10.0, (0.0, 0.0, -3.0), (0.0, 0.0, 0.0), 0.0, False)
    v = Vehicle(VehicleRules(), sample=s)
    v.arm(10.0, force=True)
    v.step(10.0, s)
    mask = VEL_ONLY & ~2048               # velocity + yaw rate
    v.setpoint(10.0, Setpoint(FRAME_LOCAL_NED, mask, vel_mps=(0.0, 0.0, 0.0), yaw_rate_radps=0.5))
    v.set_mode(10.0, v.mode_by_name("OFFBOARD"))
    yaw = None
    for i in range(1, 51):
        yaw = v.step(10.0 + i * 0.01, s).yaw_sp_rad
    assert yaw == pytest.approx(0.25, abs=1e-6)


def test_unknown_mode_and_unavailable_mode_refused() -> None:
    v = Vehicle(VehicleRules(prearm_delay_s=0.0))
    assert v.set_mode(0.0, None).result == MavResult.DENIED
    assert v.set_mode(0.0, v.mode_by_name("MANUAL")).result == MavResult.TEMPORARILY_REJECTED
    assert v.mode.name == "HOLD"


def test_force_magic_is_21196() -> None:
    assert FORCE_MAGIC == 21196


def test_bad_rules_raise_value_error_naming_the_field() -> None:
    with pytest.raises(ValueError, match="offboard_loss_timeout_s"):
        VehicleRules(offboard_loss_timeout_s=float("nan"))
    with pytest.raises(ValueError, match="boot_mode"):
        VehicleRules(boot_mode="GUIDED")
    with pytest.raises(ValueError, match="autopilot"):
        VehicleRules.for_autopilot("inav")


def test_rtl_climbs_returns_home_and_lands() -> None:
    rig = Rig(rtl_alt_m=3.0)
    rig.vehicle.arm(rig.t)
    rig.vehicle.takeoff(rig.t, 2.0)
    rig.run(4.0)
    rig.vehicle.setpoint(rig.t, Setpoint(FRAME_LOCAL_NED, POS_ONLY, pos_m=(4.0, 0.0, -2.0)))
    rig.mode("OFFBOARD")
    rig.run(8.0, Setpoint(FRAME_LOCAL_NED, POS_ONLY, pos_m=(4.0, 0.0, -2.0)))
    assert rig.plant.pos_ned_m[0] == pytest.approx(4.0, abs=0.2)
    assert rig.vehicle.return_to_launch(rig.t).result == MavResult.ACCEPTED
    rig.run(3.0)
    assert -rig.plant.pos_ned_m[2] > 2.7                    # climbed to RTL_RETURN_ALT first
    rig.run(20.0)
    x, y, z = rig.plant.pos_ned_m
    assert rig.vehicle.landed and not rig.vehicle.armed
    assert math.hypot(x, y) < 0.5 and z == 0.0


def test_wrap_pi_equals_the_modulo_formula_the_rules_used_on_setpoint_yaws():
    """The rules once wrapped yaw setpoints by (a + pi) % 2 pi - pi; the one wrap_pi agrees on |a| <= 100 rad."""
    angles = [i * 0.01 - 100.0 for i in range(20001)] + [-math.pi, math.pi, 0.0, 3 * math.pi, -3 * math.pi]
    for a in angles:
        w = wrap_pi(a)
        assert -math.pi <= w < math.pi
        assert w == pytest.approx((a + math.pi) % (2.0 * math.pi) - math.pi, abs=1e-12)
