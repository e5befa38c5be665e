"""Who may command the vehicle: MAVLink 2 signing between the app and the SITL, an intruder on the same port."""

from __future__ import annotations

import asyncio
import socket
import time

import pytest

from esaf2c_offboard.flight import Flight
from rel_helpers import (
    ARM,
    LAND,
    REQUEST_MESSAGE,
    SET_MODE,
    VEL_ONLY,
    Encoder,
    fly,
    send_to_vehicle,
    until_mission_time,
)
from sim_bridge.sitl.pytest_plugin import MavlinkClient

KEY = bytes(range(101, 133))
WRONG = bytes(range(32))
FORCE = 21196
PX4_LAND = (4, 6)


def intruder_frames(key: bytes | None, system: int, component: int) -> list[bytes]:
    """What an intruder tries: arm or force-disarm, LAND three ways, OFFBOARD, and a setpoint that moves it."""
    e = Encoder(system, component, key)
    m = e.mav
    msgs = [
        m.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0),
        m.command_long_encode(1, 1, ARM, 0, 0, FORCE, 0, 0, 0, 0, 0),
        m.command_long_encode(1, 1, SET_MODE, 0, 1, *PX4_LAND, 0, 0, 0, 0),
        m.command_long_encode(1, 1, SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0),
        m.set_mode_encode(1, 1, PX4_LAND[0] << 16 | PX4_LAND[1] << 24),
        m.command_long_encode(1, 1, LAND, 0, 0, 0, 0, 0, 0, 0, 0),
        m.set_position_target_local_ned_encode(0, 1, 1, 1, VEL_ONLY, 0, 0, 0, 1.0, -1.0, 0.7, 0, 0, 0, 0, 0),
    ]
    return [e.frame(x) for x in msgs]


def all_intruders() -> tuple[list[bytes], list[bytes]]:
    """(unsigned frames, wrongly signed frames), from a GCS id and spoofing the app's own 1/191."""
    unsigned = intruder_frames(None, 255, 190) + intruder_frames(None, 1, 191)
    wrong = intruder_frames(WRONG, 255, 190) + intruder_frames(WRONG, 1, 191)
    return unsigned, wrong


def test_intruder_cannot_arm_switch_mode_move_or_spoof_while_the_signed_app_flies(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", speed=4.0, signing_key=KEY, rules={"prearm_delay_s": 0.0})
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sent = {"unsigned": 0, "wrong": 0, "spoofed": 0}

    def attack() -> None:
        unsigned, wrong = all_intruders()
        for f in unsigned:
            sock.sendto(f, sitl.vehicle_address)
        for f in wrong:
            sock.sendto(f, sitl.vehicle_address)
        sent["unsigned"] += len(unsigned)
        sent["wrong"] += len(wrong)

    try:
        for _ in range(5):                                    # on the ground: try to arm and take it
            attack()
            time.sleep(0.02)
        st = sitl.wait_until(lambda s: s.t_s > 1.0, 10.0)
        assert not st.armed and st.mode == "HOLD" and st.landed

        spoof = Encoder(1, 1)

        async def scenario(flight: Flight) -> int:
            await until_mission_time(flight, 0.5)
            n = 0
            while flight.phase == "control":                  # in flight: every 25 ms until the app lands
                attack()
                t_ms = int((flight.vehicle.position.t_s + 0.005) * 1000)   # and to the app: "I am at 3 m east, LAND"
                for msg in (spoof.mav.local_position_ned_encode(t_ms, 0.0, 3.0, -1.0, 0, 0, 0),
                            spoof.mav.heartbeat_encode(2, 12, 129, PX4_LAND[0] << 16 | PX4_LAND[1] << 24, 4)):
                    sock.sendto(spoof.frame(msg), ("127.0.0.1", sitl.config.remote_port))
                    sent["spoofed"] += 1
                n += 1
                await asyncio.sleep(0.025)
            return n

        result, _, bursts = fly(sitl, [f'link.signing_key="{KEY.hex()}"',
                                            "mission.points=[{x_m=0.3, y_m=-0.2, alt_m=1.0, hold_s=5.0}]"],
                                     scenario)
    finally:
        sock.close()
    c = sitl.counters
    assert bursts >= 20
    assert result.exit_code == 0 and result.failsafe is None and result.landed, result.exit_reason
    assert all(v < 0.1 for v in result.summary["rmse_settled_m"].values()), result.summary["rmse_settled_m"]
    assert c["rx_unsigned_rejected"] == sent["unsigned"]           # every unsigned frame refused and counted
    assert c["rx_bad_signature"] == sent["wrong"]                  # every wrongly signed frame refused and counted
    assert c.get("ack_accepted", 0) > 0 and c["setpoints_accepted"] > 0   # the app's signed traffic got in
    assert result.summary["counters"]["bad_signature"] >= sent["spoofed"] > 0   # the app refused the spoofs
    assert max(abs(smp.pos[1] + 0.2) for smp in result.samples if smp.phase == "control") < 0.5
    assert not sitl.state().armed


def test_replayed_signed_frame_is_refused_and_counted(sitl_vehicle):
    sitl = sitl_vehicle(lockstep=True, signing_key=KEY)
    c = MavlinkClient(sitl, signing_key=KEY)
    try:
        e = Encoder(255, 190, KEY)
        frame = e.frame(e.mav.command_long_encode(1, 1, REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0))
        c.send_raw(frame)
        assert c.wait("COMMAND_ACK", timeout_s=2.0).result == 0
        c.send_raw(frame)                                     # the same bytes again: an old timestamp
        with pytest.raises(TimeoutError):
            c.wait("COMMAND_ACK", timeout_s=0.3)
    finally:
        c.close()
    assert sitl.counters["rx_bad_signature"] == 1


def test_unsigned_arm_and_mode_change_are_refused_in_lockstep_and_the_signed_ones_obeyed(sitl_vehicle):
    sitl = sitl_vehicle(lockstep=True, signing_key=KEY, rules={"prearm_delay_s": 0.0})
    owner = MavlinkClient(sitl, source_system=254, signing_key=KEY)
    try:
        unsigned, wrong = all_intruders()
        send_to_vehicle(sitl, *unsigned, *wrong)
        sitl.advance(0.5)
        st = sitl.state()
        assert not st.armed and st.mode == "HOLD" and st.vel_ned_mps == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
        assert owner.command(ARM, 1).result == 0
        assert sitl.state().armed
    finally:
        owner.close()
    assert sitl.counters["rx_unsigned_rejected"] == len(unsigned)
    assert sitl.counters["rx_bad_signature"] == len(wrong)
