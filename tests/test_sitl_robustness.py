"""Hostile input over UDP: garbage, truncated frames, bad CRC, unknown ids, NaN and absurd values, signing."""

from __future__ import annotations

import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common

from esaf2c_offboard.link.mavlink import TYPE_MASK_VELOCITY_ONLY as VEL_ONLY
from esaf2c_offboard.link.wire import DIALECT
from sim_bridge.sitl.pytest_plugin import MavlinkClient

ARM, LAND, SET_MODE = DIALECT.MAV_CMD_COMPONENT_ARM_DISARM, DIALECT.MAV_CMD_NAV_LAND, DIALECT.MAV_CMD_DO_SET_MODE
KEY = bytes(range(32))


class Frames:
    """Encodes frames without sending them (a MAVLink 2 encoder writing into a list)."""

    def __init__(self, key: bytes | None = None) -> None:
        self.out: list[bytes] = []
        self.mav = common.MAVLink(self, srcSystem=255, srcComponent=190)
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = 10**12

    def write(self, buf: bytes) -> None:
        self.out.append(bytes(buf))

    def land(self) -> bytes:
        self.mav.command_long_send(1, 1, LAND, 0, 0, 0, 0, 0, 0, 0, 0)
        return self.out.pop()


@pytest.fixture
def px4(sitl_vehicle):
    sitl = sitl_vehicle(lockstep=True, rules={"prearm_delay_s": 0.0})
    c = MavlinkClient(sitl)
    yield sitl, c
    c.close()


def test_garbage_datagram_is_counted_and_next_datagram_still_parsed(px4) -> None:
    sitl, c = px4
    c.send_raw(b"\x00\x01garbage\xff" * 5)
    c.send_raw(Frames().land())
    assert c.wait("COMMAND_ACK").result == 0
    assert sitl.counters["rx_bad_frame"] >= 1


def test_truncated_frame_does_not_swallow_the_next_datagram(px4) -> None:
    sitl, c = px4
    frame = Frames().land()
    c.send_raw(frame[:12])                       # header and a bit: the parser would wait for more
    c.send_raw(frame)
    assert c.wait("COMMAND_ACK").command == LAND
    assert sitl.counters["rx_truncated"] == 1


def test_bad_crc_is_dropped_and_counted(px4) -> None:
    sitl, c = px4
    frame = bytearray(Frames().land())
    frame[-1] ^= 0xFF
    c.send_raw(bytes(frame))
    with pytest.raises(TimeoutError):
        c.wait("COMMAND_ACK", timeout_s=0.3)
    assert sitl.counters["rx_bad_crc"] == 1
    assert sitl.state().mode == "HOLD"


def test_unknown_message_id_is_counted(px4) -> None:
    sitl, c = px4
    header = struct.pack("<BBBBBBBHB", 0xFD, 2, 0, 0, 0, 255, 190, 0xEA60, 0)   # msgid 60000
    c.send_raw(header + b"\x01\x02" + b"\x00\x00")
    c.send_raw(Frames().land())
    c.wait("COMMAND_ACK")
    assert sitl.counters["rx_unknown_id"] == 1


def test_mavlink1_frames_are_accepted(px4) -> None:
    sitl, c = px4
    f = Frames()
    msg = common.MAVLink_command_long_message(1, 1, LAND, 0, 0, 0, 0, 0, 0, 0, 0)
    c.send_raw(msg.pack(f.mav, force_mavlink1=True))
    assert c.wait("COMMAND_ACK").result == 0
    assert sitl.state().mode == "LAND"


def test_non_finite_setpoints_rejected_and_absurd_ones_clamped(px4) -> None:
    sitl, c = px4
    nan, inf = float("nan"), float("inf")
    c.mav.set_position_target_local_ned_send(0, 1, 1, 1, VEL_ONLY, 0, 0, 0, nan, 0, 0, 0, 0, 0, 0, 0)
    c.mav.set_position_target_local_ned_send(0, 1, 1, 1, VEL_ONLY, 0, 0, 0, 0, inf, 0, 0, 0, 0, 0, 0)
    sitl.step(2)
    assert sitl.counters["setpoints_rejected_nonfinite"] == 2
    assert c.command(SET_MODE, 1, 6, 0).result == 1           # rejected setpoints do not count as a stream
    c.command(ARM, 1)
    for _ in range(40):
        c.mav.set_position_target_local_ned_send(0, 1, 1, 1, VEL_ONLY, 0, 0, 0, 1e6, 0, -1e6, 0, 0, 0, 0, 0)
        sitl.step(5)
        c.recv()
        if sitl.state().mode != "OFFBOARD":
            c.command(SET_MODE, 1, 6, 0)
    st = sitl.state()
    assert sitl.counters["setpoints_clamped"] >= 40
    assert st.vel_ned_mps[0] <= sitl.call(lambda s: s.rules.vel_max_xy_mps) + 0.1
    assert -st.vel_ned_mps[2] <= sitl.call(lambda s: s.rules.vel_max_up_mps) + 0.1


def test_setpoints_for_another_system_are_ignored(px4) -> None:
    sitl, c = px4
    c.mav.set_position_target_local_ned_send(0, 9, 1, 1, VEL_ONLY, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0)
    sitl.step(2)
    assert sitl.counters["rx_wrong_target"] == 1
    assert sitl.counters.get("setpoints_accepted", 0) == 0


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.binary(min_size=1, max_size=300), min_size=1, max_size=5))
def test_random_datagrams_never_stop_the_vehicle_answering(px4, junk: list[bytes]) -> None:
    sitl, c = px4
    for data in junk:
        c.send_raw(data)
    c.send_raw(Frames().land())
    assert c.wait("COMMAND_ACK", cond=lambda m: m.command == LAND).result == 0


@pytest.fixture
def signed(sitl_vehicle):
    sitl = sitl_vehicle(lockstep=True, signing_key=KEY, rules={"prearm_delay_s": 0.0})
    c = MavlinkClient(sitl, signing_key=KEY)
    yield sitl, c
    c.close()


def test_signing_signs_outgoing_and_accepts_signed_commands(signed) -> None:
    sitl, c = signed
    c.recv()
    sitl.step(1)
    raw = c.sock.recv(65535)
    assert raw[0] == 0xFD and raw[2] & 0x01                   # MAVLink 2, signed
    assert c.command(LAND).result == 0


def test_signing_refuses_unsigned_and_wrongly_signed_commands(signed) -> None:
    sitl, c = signed
    c.send_raw(Frames().land())
    c.send_raw(Frames(key=bytes(32)).land())
    with pytest.raises(TimeoutError):
        c.wait("COMMAND_ACK", timeout_s=0.3)
    assert sitl.state().mode == "HOLD"
    counters = sitl.counters
    assert counters["rx_unsigned_rejected"] == 1
    assert counters["rx_bad_signature"] == 1


def test_signing_lets_unsigned_heartbeats_in(signed) -> None:
    sitl, c = signed
    f = Frames()
    f.mav.heartbeat_send(6, 8, 0, 0, 0)                        # a GCS heartbeat, unsigned
    c.send_raw(f.out.pop())
    sitl.step(1)
    assert sitl.counters["rx_messages"] == 1
    assert sitl.counters.get("rx_unsigned_rejected", 0) == 0
