"""The home from vehicles that send HOME_POSITION only when asked, and the fallbacks (real UDP on 127.0.0.1)."""

from __future__ import annotations

import asyncio
import math

import pytest

from esaf2c_offboard.link.home import wait_for_home
from esaf2c_offboard.link.mavlink import MavlinkLink
from esaf2c_offboard.link.vehicle import EARTH_RADIUS_M
from esaf2c_offboard.link.wire import DIALECT
from sim_bridge.sitl.config import StreamRates

HOME = (47.3977420, 8.5455940, 488.0)


def test_a_sitl_that_sends_home_only_on_request_gives_it_when_asked(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", speed=5.0, streams=StreamRates(home_position=0.0))

    async def go():
        link = MavlinkLink(sitl.url)
        try:
            await link.connect(5.0)
            loop = asyncio.get_running_loop()
            end = loop.time() + 10.0
            while (link.state.position is None or link.state.position.t_s < 2.5) and loop.time() < end:
                await asyncio.sleep(0.01)            # 2.5 s of sim: a streamed HOME_POSITION (0.5 Hz) would be here
            assert link.state.position.t_s >= 2.5
            passive = link.state.home
            home = await wait_for_home(link, 5.0)
        finally:
            await link.close()
        return passive, home, link.state.home_source

    passive, home, source = asyncio.run(go())
    h = sitl.config.home
    assert passive is None
    assert home == pytest.approx((h.lat_deg, h.lon_deg, h.alt_amsl_m)) and source == "HOME_POSITION"


class _Vehicle(asyncio.DatagramProtocol):
    """A PX4-like vehicle that refuses REQUEST_MESSAGE for HOME_POSITION; it answers one for GPS_GLOBAL_ORIGIN
    when ``origin``, and streams GLOBAL_POSITION_INT at ``HOME`` with its local position 10 m north when
    ``streams``."""

    def __init__(self, origin: bool, streams: bool) -> None:
        self.mav = DIALECT.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = DIALECT.MAVLink(None)
        self.origin, self.streams = origin, streams
        self.home_requests = 0
        self.transport = None
        self.app = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    def send(self, msg) -> None:
        self.transport.sendto(msg.pack(self.mav), self.app)

    def datagram_received(self, data: bytes, addr) -> None:
        for m in self.rx.parse_buffer(data) or []:
            if m.get_type() != "COMMAND_LONG" or m.command != DIALECT.MAV_CMD_REQUEST_MESSAGE:
                continue
            wanted = int(m.param1)
            self.home_requests += wanted == DIALECT.MAVLINK_MSG_ID_HOME_POSITION
            ok = wanted == DIALECT.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN and self.origin
            self.send(self.mav.command_ack_encode(m.command, DIALECT.MAV_RESULT_ACCEPTED if ok
                                                  else DIALECT.MAV_RESULT_UNSUPPORTED))
            if ok:
                self.send(self.mav.gps_global_origin_encode(round(HOME[0] * 1e7), round(HOME[1] * 1e7),
                                                            round(HOME[2] * 1e3)))

    async def run(self) -> None:
        t_ms = 1000
        while True:
            t_ms += 20
            self.send(self.mav.heartbeat_encode(DIALECT.MAV_TYPE_QUADROTOR, DIALECT.MAV_AUTOPILOT_PX4, 0, 0, 0))
            if self.streams:
                self.send(self.mav.local_position_ned_encode(t_ms, 10.0, 0.0, 0.0, 0.0, 0.0, 0.0))
                self.send(self.mav.global_position_int_encode(t_ms, round(HOME[0] * 1e7), round(HOME[1] * 1e7),
                                                              round(HOME[2] * 1e3), 0, 0, 0, 0, 0))
            await asyncio.sleep(0.02)


def _home_from(origin: bool, streams: bool, timeout_s: float = 5.0):
    async def go():
        vehicle = _Vehicle(origin, streams)
        await asyncio.get_running_loop().create_datagram_endpoint(lambda: vehicle, local_addr=("127.0.0.1", 0))
        link = MavlinkLink("udpin://127.0.0.1:0", command_timeout_s=0.05, command_retries=2)
        await link.open()
        vehicle.app = ("127.0.0.1", link.local_port)
        task = asyncio.create_task(vehicle.run())
        loop = asyncio.get_running_loop()
        try:
            await link.connect(2.0)
            t0 = loop.time()
            try:
                home = await wait_for_home(link, timeout_s, tries=3, try_s=0.1)
            except TimeoutError as exc:
                home = exc
            return home, link.state.home_source, vehicle.home_requests, loop.time() - t0
        finally:
            task.cancel()
            await link.close()
    return asyncio.run(go())


def test_a_vehicle_without_home_position_gives_its_gps_global_origin():
    home, source, asked, _ = _home_from(origin=True, streams=True)
    assert source == "GPS_GLOBAL_ORIGIN" and home == pytest.approx(HOME) and asked == 3


def test_without_either_the_first_global_position_less_the_local_one_is_the_home():
    home, source, _, _ = _home_from(origin=False, streams=True)
    assert source == "GLOBAL_POSITION_INT"
    north_m = math.radians(HOME[0] - home[0]) * EARTH_RADIUS_M
    assert north_m == pytest.approx(10.0, abs=0.02) and home[1] == pytest.approx(HOME[1]) and home[2] == HOME[2]


def test_a_vehicle_that_gives_no_home_at_all_is_a_bounded_timeout_naming_the_messages():
    err, source, _, wall_s = _home_from(origin=False, streams=False, timeout_s=1.0)
    assert isinstance(err, TimeoutError) and "GPS_GLOBAL_ORIGIN or GLOBAL_POSITION_INT" in str(err)
    assert source is None and wall_s < 1.5
