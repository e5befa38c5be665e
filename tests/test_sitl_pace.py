"""``pace = "app"``: the SITL waits for the app's setpoint after each position, bounded, as PX4's lockstep."""

from __future__ import annotations

import pytest

from esaf2c_offboard.link.mavlink import TYPE_MASK_VELOCITY_ONLY as VEL_ONLY
from esaf2c_offboard.link.wire import DIALECT
from sim_bridge.autopilot.rules import MavResult
from sim_bridge.sitl.pytest_plugin import MavlinkClient

#: SITL flights on the wall clock: run beside a busy core with --cpu-hog
pytestmark = pytest.mark.timing

ARM, SET_MODE = DIALECT.MAV_CMD_COMPONENT_ARM_DISARM, DIALECT.MAV_CMD_DO_SET_MODE


def setpoint(c: MavlinkClient) -> None:
    c.mav.set_position_target_local_ned_send(0, 1, 1, 1, VEL_ONLY, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)


def position(c: MavlinkClient, after_s: float = -1.0) -> float:
    """The time (vehicle s) of the next LOCAL_POSITION_NED later than ``after_s``."""
    return c.wait("LOCAL_POSITION_NED", 5.0, lambda m: m.time_boot_ms / 1e3 > after_s + 1e-6).time_boot_ms / 1e3


def offboard(sitl, c: MavlinkClient) -> None:
    """Armed in OFFBOARD, the setpoint stream answered once."""
    assert c.command(ARM, 1).result == MavResult.ACCEPTED
    setpoint(c)
    assert c.command(SET_MODE, 1, 6, 0).result == MavResult.ACCEPTED
    sitl.wait_until(lambda st: st.mode == "OFFBOARD", 5.0)


def newest_position(c: MavlinkClient) -> float:
    """The time (vehicle s) of the newest LOCAL_POSITION_NED once they stop coming for 0.3 s of wall time (-1: none
    came)."""
    newest = -1.0
    while msgs := c.recv(0.3):
        newest = max([newest] + [m.time_boot_ms / 1e3 for m in msgs if m.get_type() == "LOCAL_POSITION_NED"])
    return newest


def test_paced_sim_waits_for_the_answer_to_each_position(sitl_vehicle) -> None:
    sitl = sitl_vehicle(speed=5.0, pace_timeout_s=10.0, rules={"prearm_delay_s": 0.0})
    c = MavlinkClient(sitl)
    try:
        offboard(sitl, c)
        t = newest_position(c)                    # unanswered: the sim stays at this position
        assert sitl.state().t_s <= t + sitl.config.control_dt_s + 1e-9
        assert sitl.counters.get("pace_timeouts", 0) == 0
        setpoint(c)
        t = position(c, t)
        for _ in range(20):                       # answered: each position comes, the next 20 ms on (50 Hz)
            setpoint(c)
            t_next = position(c, t)
            assert t_next - t == pytest.approx(0.02, abs=1e-6)
            t = t_next
        assert newest_position(c) == -1.0         # unanswered again: no further position comes
        assert sitl.state().t_s <= t + sitl.config.control_dt_s + 1e-9
    finally:
        c.close()


def test_silent_app_sees_time_pass_after_the_pace_timeout(sitl_vehicle) -> None:
    sitl = sitl_vehicle(speed=5.0, pace_timeout_s=0.05, rules={"prearm_delay_s": 0.0, "offboard_loss_timeout_s": 1.0})
    c = MavlinkClient(sitl)
    try:
        offboard(sitl, c)
        t0 = sitl.state().t_s
        st = sitl.wait_until(lambda st: st.mode == "HOLD", 5.0)    # offboard loss: 1 s without setpoints
        assert st.t_s - t0 >= 1.0
        assert sitl.counters["pace_timeouts"] == 1                  # one wait, then the wall clock's pace
    finally:
        c.close()


def test_wall_pace_does_not_wait_for_setpoints(sitl_vehicle) -> None:
    sitl = sitl_vehicle(speed=5.0, pace="wall", pace_timeout_s=10.0, rules={"prearm_delay_s": 0.0})
    c = MavlinkClient(sitl)
    try:
        offboard(sitl, c)
        t = position(c)
        assert position(c, t + 0.5) > t + 0.5                       # unanswered, positions go on
        assert sitl.counters.get("pace_waits", 0) == 0
    finally:
        c.close()
