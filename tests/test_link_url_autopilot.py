"""Connection strings and autopilot mode encodings."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from esaf2c_offboard.link.autopilot import (
    _APM_MODES,
    _PX4_MODES,
    ARDUPILOT,
    PX4,
    autopilot_from_heartbeat,
)
from esaf2c_offboard.link.url import DEFAULT_URL, LinkUrl, parse_url


@pytest.mark.parametrize("text, expected", [
    (DEFAULT_URL, LinkUrl("udpin", "0.0.0.0", 14540)),
    ("udp://127.0.0.1:14550", LinkUrl("udpin", "127.0.0.1", 14550)),
    ("udpout://192.168.1.5:14555", LinkUrl("udpout", "192.168.1.5", 14555)),
    ("tcp://127.0.0.1:5760", LinkUrl("tcp", "127.0.0.1", 5760)),
    ("serial:///dev/ttyACM0:921600", LinkUrl("serial", device="/dev/ttyACM0", baud=921600)),
    ("serial:///dev/ttyAMA0", LinkUrl("serial", device="/dev/ttyAMA0", baud=57600)),
])
def test_connection_strings_parse_as_mavsdk_and_pymavlink_users_write_them(text, expected):
    assert parse_url(text) == expected


@pytest.mark.parametrize("text, fragment", [
    ("14540", "expected KIND://"),
    ("udpin://0.0.0.0", "HOST:PORT"),
    ("udpin://0.0.0.0:port", "not a number"),
    ("tcp://127.0.0.1:70000", "outside 0-65535"),
    ("udpout://127.0.0.1:0", "non-zero port"),
    ("quic://h:1", "unknown kind"),
    ("serial:///dev/ttyS0:fast", "baud rate"),
])
def test_bad_connection_strings_say_what_is_wrong(text, fragment):
    with pytest.raises(ValueError, match=fragment):
        parse_url(text)


@given(st.sampled_from(sorted(_PX4_MODES)))
def test_px4_modes_round_trip_through_custom_mode(mode):
    assert PX4.mode_name(PX4.custom_mode(mode)) == mode


@given(st.sampled_from(sorted(_APM_MODES)))
def test_ardupilot_modes_round_trip_through_custom_mode(mode):
    assert ARDUPILOT.mode_name(ARDUPILOT.custom_mode(mode)) == mode


def test_mode_numbers_are_those_of_px4_and_arducopter():
    assert PX4.custom_mode("OFFBOARD") == 393216 and PX4.custom_mode("HOLD") == 0x3040000
    assert PX4.custom_mode("LAND") == 0x6040000 and PX4.mode_params("HOLD") == (1.0, 4.0, 3.0)
    assert ARDUPILOT.mode_params("GUIDED") == (1.0, 4.0, 0.0) and ARDUPILOT.custom_mode("LAND") == 9
    assert PX4.mode_name(0x7040000) == "UNKNOWN(117702656)"
    with pytest.raises(ValueError, match="no mode 'GUIDED'"):
        PX4.mode_params("GUIDED")


def test_flavour_comes_from_the_heartbeat_autopilot_field():
    assert autopilot_from_heartbeat(12) is PX4 and autopilot_from_heartbeat(3) is ARDUPILOT
    assert autopilot_from_heartbeat(8) is None
    assert ARDUPILOT.takeoff_command and not PX4.takeoff_command
