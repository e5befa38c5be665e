"""OFFBOARD over UDP: the setpoint-stream rule, setpoints flown, and the offboard-loss failsafe."""

from __future__ import annotations

import pytest

from esaf2c_offboard.link.mavlink import TYPE_MASK_VELOCITY_ONLY as VEL_ONLY
from esaf2c_offboard.link.wire import DIALECT
from sim_bridge.autopilot.modes import px4_custom_mode
from sim_bridge.autopilot.rules import MASK_VX, MASK_VY, MASK_VZ, MASK_X, MASK_Y, MASK_Z, MavResult
from sim_bridge.sitl.pytest_plugin import MavlinkClient

ARM, SET_MODE = DIALECT.MAV_CMD_COMPONENT_ARM_DISARM, DIALECT.MAV_CMD_DO_SET_MODE
ACCEPTED, TEMPORARILY_REJECTED = MavResult.ACCEPTED, MavResult.TEMPORARILY_REJECTED
#: SET_POSITION_TARGET_LOCAL_NED type_mask: position only, the velocity-only mask with the two swapped.
POS_ONLY = VEL_ONLY ^ (MASK_X | MASK_Y | MASK_Z | MASK_VX | MASK_VY | MASK_VZ)
OFFBOARD, HOLD, LAND = px4_custom_mode(6), px4_custom_mode(4, 3), px4_custom_mode(4, 6)


def stream(sitl, c: MavlinkClient, seconds: float, vel=(0.0, 0.0, 0.0), pos=(0.0, 0.0, 0.0),
           mask: int = VEL_ONLY, frame: int = 1, hz: float = 20.0, yaw: float = 0.0) -> None:
    """Send setpoints at ``hz`` (sim time) while the lockstep SITL advances ``seconds``."""
    steps = max(1, round(1.0 / hz / sitl.config.control_dt_s))
    for _ in range(round(seconds * hz)):
        c.mav.set_position_target_local_ned_send(0, 1, 1, frame, mask, *pos, *vel, 0, 0, 0, yaw, 0)
        sitl.step(steps)
        c.recv()


@pytest.fixture
def flying(sitl_vehicle):
    """A PX4 SITL armed in OFFBOARD, climbed to about 2 m with a velocity stream."""
    sitl = sitl_vehicle(lockstep=True, rules={"prearm_delay_s": 0.0})
    c = MavlinkClient(sitl)
    assert c.command(ARM, 1).result == ACCEPTED
    stream(sitl, c, 0.3, vel=(0.0, 0.0, -1.0))
    assert c.command(SET_MODE, 1, 6, 0).result == ACCEPTED
    stream(sitl, c, 3.0, vel=(0.0, 0.0, -1.0))
    assert sitl.state().alt_m > 1.5
    yield sitl, c
    c.close()


def test_offboard_refused_without_setpoint_stream(sitl_vehicle) -> None:
    sitl = sitl_vehicle(lockstep=True, rules={"prearm_delay_s": 0.0})
    c = MavlinkClient(sitl)
    try:
        c.mav.command_long_send(1, 1, SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
        msgs = []
        while not any(m.get_type() == "COMMAND_ACK" for m in msgs):
            msgs += c.recv(0.5)
        assert next(m for m in msgs if m.get_type() == "COMMAND_ACK").result == TEMPORARILY_REJECTED
        assert any(m.get_type() == "STATUSTEXT" and "Offboard" in m.text for m in msgs)
        stream(sitl, c, 0.2, hz=5.0)          # one setpoint, then silence: 0.6 s old is below 2 Hz
        sitl.advance(0.6)
        assert c.command(SET_MODE, 1, 6, 0).result == TEMPORARILY_REJECTED
        stream(sitl, c, 1.0, hz=5.0)
        assert c.command(SET_MODE, 1, 6, 0).result == ACCEPTED
        assert c.wait("HEARTBEAT", cond=lambda m: m.custom_mode == OFFBOARD)
    finally:
        c.close()


def test_offboard_velocity_setpoints_are_flown(flying) -> None:
    sitl, c = flying
    stream(sitl, c, 3.0, vel=(1.0, -0.5, 0.0))
    st = sitl.state()
    assert st.vel_ned_mps[0] == pytest.approx(1.0, abs=0.15)
    assert st.vel_ned_mps[1] == pytest.approx(-0.5, abs=0.15)
    assert st.mode == "OFFBOARD"


def test_offboard_position_setpoint_is_reached(flying) -> None:
    sitl, c = flying
    stream(sitl, c, 8.0, pos=(2.0, 1.0, -3.0), mask=POS_ONLY)
    x, y, z = sitl.state().pos_ned_m
    assert (x, y, z) == pytest.approx((2.0, 1.0, -3.0), abs=0.2)


def test_offboard_body_frame_velocity_follows_heading(flying) -> None:
    sitl, c = flying
    with_yaw = VEL_ONLY & ~1024                                 # velocity + absolute yaw
    stream(sitl, c, 3.0, mask=with_yaw, yaw=1.5708)
    assert sitl.state().euler_rad[2] == pytest.approx(1.5708, abs=0.05)
    stream(sitl, c, 3.0, vel=(1.0, 0.0, 0.0), mask=with_yaw, yaw=1.5708, frame=8)   # BODY_NED forward
    vn, ve, _ = sitl.state().vel_ned_mps
    assert ve == pytest.approx(1.0, abs=0.15) and abs(vn) < 0.15


def test_offboard_loss_triggers_hold_failsafe(flying) -> None:
    sitl, c = flying
    sitl.advance(0.9)                                           # under COM_OF_LOSS_T = 1 s
    assert sitl.state().mode == "OFFBOARD"
    sitl.advance(0.2)
    st = sitl.state()
    assert st.mode == "HOLD" and st.armed and not st.landed
    assert c.wait("HEARTBEAT", cond=lambda m: m.custom_mode == HOLD)
    alt = st.alt_m
    st = sitl.advance(3.0)
    assert st.alt_m == pytest.approx(alt, abs=0.4)


def test_offboard_loss_action_land_lands(sitl_vehicle) -> None:
    sitl = sitl_vehicle(lockstep=True, rules={"prearm_delay_s": 0.0, "offboard_loss_action": "land"})
    c = MavlinkClient(sitl)
    try:
        c.command(ARM, 1)
        stream(sitl, c, 0.3, vel=(0.0, 0.0, -1.0))
        assert c.command(SET_MODE, 1, 6, 0).result == ACCEPTED
        stream(sitl, c, 2.0, vel=(0.0, 0.0, -1.0))
        st = sitl.advance(1.2)
        assert st.mode == "LAND"
        assert any(m.get_type() == "STATUSTEXT" and "Failsafe" in m.text for m in c.recv())
        st = sitl.wait_until(lambda s: not s.armed, 15.0)
        assert st.landed
    finally:
        c.close()


def test_cut_link_triggers_the_failsafe_and_counts_the_drops(flying) -> None:
    sitl, c = flying
    sitl.cut_link(1.5, direction="rx")
    stream(sitl, c, 1.4, vel=(0.0, 0.0, 0.0))                   # sent, but the link drops them
    assert sitl.state().mode == "HOLD"
    assert sitl.counters["faults_rx_cut"] == 28
