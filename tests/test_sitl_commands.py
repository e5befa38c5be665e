"""Every command of the SITL answered by the right COMMAND_ACK, and the streams, over UDP on 127.0.0.1."""

from __future__ import annotations

import math

import pytest

from esaf2c_offboard.link.wire import DIALECT
from sim_bridge.autopilot.modes import px4_custom_mode
from sim_bridge.autopilot.rules import MavResult
from sim_bridge.sitl.pytest_plugin import MavlinkClient

ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = (
    MavResult.ACCEPTED, MavResult.TEMPORARILY_REJECTED, MavResult.DENIED, MavResult.UNSUPPORTED, MavResult.FAILED)
ARM, SET_MODE = DIALECT.MAV_CMD_COMPONENT_ARM_DISARM, DIALECT.MAV_CMD_DO_SET_MODE
TAKEOFF, LAND, RTL = DIALECT.MAV_CMD_NAV_TAKEOFF, DIALECT.MAV_CMD_NAV_LAND, DIALECT.MAV_CMD_NAV_RETURN_TO_LAUNCH
REQUEST_MESSAGE, REBOOT = DIALECT.MAV_CMD_REQUEST_MESSAGE, DIALECT.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN
SET_INTERVAL, GET_INTERVAL = DIALECT.MAV_CMD_SET_MESSAGE_INTERVAL, DIALECT.MAV_CMD_GET_MESSAGE_INTERVAL
NAN = float("nan")


@pytest.fixture
def px4(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", lockstep=True, rules={"prearm_delay_s": 1.0})
    client = MavlinkClient(sitl)
    yield sitl, client
    client.close()


def test_heartbeat_is_a_px4_quadrotor_in_hold(px4) -> None:
    sitl, c = px4
    hb = c.wait("HEARTBEAT")
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.type == 2 and hb.autopilot == 12
    assert hb.custom_mode == px4_custom_mode(4, 3)
    assert hb.base_mode & 1 and not hb.base_mode & 128


def test_arm_refused_before_prearm_delay_with_statustext_then_accepted(px4) -> None:
    sitl, c = px4
    c.wait("HEARTBEAT")
    c.mav.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
    msgs = []
    while not any(m.get_type() == "COMMAND_ACK" for m in msgs):
        msgs += c.recv(0.5)
    ack = next(m for m in msgs if m.get_type() == "COMMAND_ACK")
    assert ack.result == TEMPORARILY_REJECTED
    assert any(m.get_type() == "STATUSTEXT" and "Need Position Estimate" in m.text for m in msgs)
    sitl.advance(1.0)
    assert c.command(ARM, 1).result == ACCEPTED
    assert sitl.state().armed
    assert c.wait("HEARTBEAT", cond=lambda m: m.base_mode & 128).base_mode & 128


def test_disarm_in_flight_denied_unless_forced(px4) -> None:
    sitl, c = px4
    sitl.advance(1.0)
    assert c.command(ARM, 1).result == ACCEPTED
    assert c.command(TAKEOFF, 0, 0, 0, NAN, NAN, NAN, NAN).result == ACCEPTED
    sitl.wait_until(lambda s: s.alt_m > 1.0, 10.0)
    assert c.command(ARM, 0).result == DENIED
    assert sitl.state().armed
    assert c.command(ARM, 0, 21196).result == ACCEPTED
    assert not sitl.state().armed


def test_takeoff_then_land_reports_landed_states_and_auto_disarms(px4) -> None:
    sitl, c = px4
    sitl.advance(1.0)
    c.command(ARM, 1)
    assert c.command(TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 488.0 + 2.0).result == ACCEPTED
    assert c.wait("EXTENDED_SYS_STATE", cond=lambda m: m.landed_state == 3).landed_state == 3     # TAKEOFF
    st = sitl.wait_until(lambda s: s.mode == "HOLD", 10.0)
    assert st.alt_m == pytest.approx(2.0, abs=0.3)
    assert c.wait("EXTENDED_SYS_STATE", cond=lambda m: m.landed_state == 2)                      # IN_AIR
    assert c.command(LAND).result == ACCEPTED
    assert c.wait("HEARTBEAT", cond=lambda m: m.custom_mode == px4_custom_mode(4, 6))
    st = sitl.wait_until(lambda s: not s.armed, 15.0)
    assert st.landed and st.alt_m == 0.0


def test_takeoff_denied_when_disarmed(px4) -> None:
    sitl, c = px4
    assert c.command(TAKEOFF, 0, 0, 0, NAN, NAN, NAN, NAN).result == DENIED


def test_do_set_mode_accepts_px4_modes_and_refuses_unknown(px4) -> None:
    sitl, c = px4
    assert c.command(SET_MODE, 1, 3, 0).result == ACCEPTED                      # POSCTL
    assert c.wait("HEARTBEAT", cond=lambda m: m.custom_mode == px4_custom_mode(3)).custom_mode == px4_custom_mode(3)
    assert c.command(SET_MODE, 1, 9, 0).result == DENIED                        # no such main mode
    assert c.command(SET_MODE, 1, 1, 0).result == TEMPORARILY_REJECTED          # MANUAL: no RC
    assert c.command(SET_MODE, 0, 4, 3).result == DENIED                        # custom flag missing
    assert c.command(SET_MODE, 1, NAN, 0).result == DENIED
    assert sitl.counters["rx_bad_values"] == 1


def test_set_mode_message_is_acked_with_its_message_id(px4) -> None:
    sitl, c = px4
    c.mav.set_mode_send(1, 1, px4_custom_mode(4, 6))
    ack = c.wait("COMMAND_ACK", cond=lambda m: m.command == 11)
    assert ack.result == ACCEPTED
    assert sitl.state().mode == "LAND"


def test_command_int_is_handled_like_command_long(px4) -> None:
    sitl, c = px4
    c.mav.command_int_send(1, 1, 0, LAND, 0, 0, 0, 0, 0, 0, 0, 0, 0.0)
    assert c.wait("COMMAND_ACK", cond=lambda m: m.command == LAND).result == ACCEPTED
    assert sitl.state().mode == "LAND"


def test_unknown_command_gets_unsupported(px4) -> None:
    sitl, c = px4
    assert c.command(31000).result == UNSUPPORTED
    assert c.command(REQUEST_MESSAGE, 9999).result == UNSUPPORTED


def test_commands_for_other_systems_are_ignored_and_counted(px4) -> None:
    sitl, c = px4
    c.mav.command_long_send(7, 1, LAND, 0, 0, 0, 0, 0, 0, 0, 0)
    with pytest.raises(TimeoutError):
        c.wait("COMMAND_ACK", timeout_s=0.3)
    assert sitl.counters["rx_wrong_target"] == 1
    assert sitl.state().mode == "HOLD"
    c.mav.command_long_send(0, 0, LAND, 0, 0, 0, 0, 0, 0, 0, 0)                 # broadcast is ours
    assert c.wait("COMMAND_ACK").result == ACCEPTED


def test_request_message_sends_home_position_and_autopilot_version(px4) -> None:
    sitl, c = px4
    c.recv()
    assert c.command(REQUEST_MESSAGE, 242).result == ACCEPTED
    home = c.wait("HOME_POSITION")
    assert home.latitude == 473977420 and home.longitude == 85455940 and home.altitude == 488000
    assert c.command(REQUEST_MESSAGE, 148).result == ACCEPTED
    ver = c.wait("AUTOPILOT_VERSION")
    assert ver.capabilities & 0x80 and ver.capabilities & 0x2000                # local setpoints, MAVLink 2


def test_set_message_interval_changes_the_stream_rate_in_sim_time(px4) -> None:
    sitl, c = px4
    assert c.command(SET_INTERVAL, 32, 4000).result == ACCEPTED                 # 250 Hz
    c.recv()
    n = 0
    for _ in range(10):                                                         # drain often: 250 Hz fills a socket
        sitl.advance(0.1)
        n += sum(m.get_type() == "LOCAL_POSITION_NED" for m in c.recv())
    assert 248 <= n <= 252
    assert c.command(SET_INTERVAL, 32, -1).result == ACCEPTED                   # off
    c.recv()
    sitl.advance(0.5)
    assert not any(m.get_type() == "LOCAL_POSITION_NED" for m in c.recv())
    assert c.command(SET_INTERVAL, 32, 0).result == ACCEPTED                    # default 50 Hz
    c.recv()
    sitl.advance(1.0)
    assert 48 <= sum(m.get_type() == "LOCAL_POSITION_NED" for m in c.recv()) <= 52
    assert c.command(SET_INTERVAL, 31, 10000).result == UNSUPPORTED             # not a stream here
    assert c.command(GET_INTERVAL, 32).result == ACCEPTED
    assert c.wait("MESSAGE_INTERVAL").interval_us == 20000


def test_timestamps_are_sim_time_since_boot(px4) -> None:
    sitl, c = px4
    sitl.advance(3.0)
    c.recv()
    sitl.step(1)
    lp = c.wait("LOCAL_POSITION_NED")
    assert lp.time_boot_ms == pytest.approx(sitl.state().t_s * 1000.0, abs=20)
    c.mav.timesync_send(0, 123456789)
    ts = c.wait("TIMESYNC", cond=lambda m: m.ts1 == 123456789)
    assert ts.tc1 == pytest.approx(sitl.state().t_s * 1e9, abs=2e7)


def test_reboot_command_restarts_the_boot_clock(px4) -> None:
    sitl, c = px4
    sitl.advance(2.0)
    assert c.command(REBOOT, 1).result == ACCEPTED
    st = sitl.state()
    assert st.boot_s < 0.05 and st.t_s >= 2.0
    assert c.wait("LOCAL_POSITION_NED").time_boot_ms < 100


def test_sys_status_health_bits_follow_prearm_checks(px4) -> None:
    sitl, c = px4
    prearm = 0x10000000
    early = c.wait("SYS_STATUS")
    assert not early.onboard_control_sensors_health & prearm
    sitl.advance(1.5)
    late = c.wait("SYS_STATUS", cond=lambda m: m.onboard_control_sensors_health & prearm)
    assert late.onboard_control_sensors_present & 0x7 == 0x7                    # gyro, accel, mag


def test_global_position_follows_local_position_around_home(px4) -> None:
    sitl, c = px4
    sitl.advance(1.0)
    c.command(ARM, 1)
    c.command(TAKEOFF, 0, 0, 0, NAN, NAN, NAN, NAN)
    sitl.wait_until(lambda s: s.mode == "HOLD", 10.0)
    c.recv()
    gp = c.wait("GLOBAL_POSITION_INT")
    st = sitl.state()
    assert gp.relative_alt == pytest.approx(st.alt_m * 1000.0, abs=150)
    assert gp.alt == pytest.approx(488000 + st.alt_m * 1000.0, abs=150)
    assert math.isclose(gp.lat, 473977420, abs_tol=50)


def test_ardupilot_heartbeat_and_guided_takeoff_acks(sitl_vehicle) -> None:
    sitl = sitl_vehicle(autopilot="ardupilot", lockstep=True, rules={"prearm_delay_s": 0.0})
    c = MavlinkClient(sitl)
    try:
        hb = c.wait("HEARTBEAT")
        assert hb.autopilot == 3 and hb.custom_mode == 0                         # STABILIZE
        assert c.command(TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0).result == FAILED         # not GUIDED
        assert c.command(SET_MODE, 1, 4).result == ACCEPTED
        assert c.command(ARM, 1).result == ACCEPTED
        assert c.command(TAKEOFF, 0, 0, 0, 0, 0, 0, 1.5).result == ACCEPTED
        st = sitl.wait_until(lambda s: s.alt_m > 1.3, 10.0)
        assert st.mode == "GUIDED"
        assert c.command(SET_MODE, 1, 3).result == FAILED                       # AUTO: no mission
        assert c.command(SET_MODE, 1, 9).result == ACCEPTED                     # LAND
        st = sitl.wait_until(lambda s: not s.armed, 15.0)
        assert st.landed
    finally:
        c.close()


def test_parameters_read_and_set_the_autopilot_rules(px4) -> None:
    sitl, c = px4
    c.mav.param_request_list_send(1, 1)
    values = {}
    while len(values) < 8:
        m = c.wait("PARAM_VALUE")
        values[m.param_id] = m.param_value
    assert values["COM_OF_LOSS_T"] == pytest.approx(1.0) and values["MIS_TAKEOFF_ALT"] == pytest.approx(2.5)
    c.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 2.5, 9)
    assert c.wait("PARAM_VALUE", cond=lambda m: m.param_id == "COM_OF_LOSS_T").param_value == pytest.approx(2.5)
    assert sitl.call(lambda s: s.vehicle.rules.offboard_loss_timeout_s) == 2.5
    c.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", -1.0, 9)                       # refused: the old value echoes
    assert c.wait("PARAM_VALUE", cond=lambda m: m.param_id == "COM_OF_LOSS_T").param_value == pytest.approx(2.5)
    c.mav.param_request_read_send(1, 1, b"MPC_LAND_SPEED", -1)
    assert c.wait("PARAM_VALUE").param_value == pytest.approx(0.7)
