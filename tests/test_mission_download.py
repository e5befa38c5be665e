"""The vehicle's own mission: uploaded to the SITL with pymavlink, downloaded through the app's links (real UDP)."""

from __future__ import annotations

import asyncio
import csv
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from esaf2c_offboard.link.mavlink import MavlinkLink
from esaf2c_offboard.link.mission_protocol import MissionDownloadError, item_from_int
from esaf2c_offboard.link.wire import DIALECT
from esaf2c_offboard.mission.items import MissionItem
from esaf2c_offboard.mission.plan import EARTH_RADIUS_M
from sim_bridge.sitl.pytest_plugin import MavlinkClient

REL_ALT = DIALECT.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
#: (frame, command, param1-4, lat degE7, lon degE7, alt m): take-off, two waypoints (hold 2 s, 0 s), land
UPLOAD = [
    (REL_ALT, DIALECT.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 0.0, float("nan"), 473977420, 85455940, 2.0),
    (REL_ALT, DIALECT.MAV_CMD_NAV_WAYPOINT, 2.0, 0.5, 0.0, 0.0, 473977600, 85456100, 2.5),
    (REL_ALT, DIALECT.MAV_CMD_NAV_WAYPOINT, 0.0, 0.5, 0.0, 0.0, 473977800, 85455800, 3.0),
    (REL_ALT, DIALECT.MAV_CMD_NAV_LAND, 0.0, 0.0, 0.0, 0.0, 473977420, 85455940, 0.0),
]


def upload(sitl, items) -> int:
    """Upload ``items`` with a plain pymavlink client, as QGroundControl does; returns the MISSION_ACK type."""
    client = MavlinkClient(sitl)
    try:
        client.mav.mission_count_send(1, 1, len(items), DIALECT.MAV_MISSION_TYPE_MISSION)
        for _ in items:
            req = client.wait("MISSION_REQUEST_INT", 5.0)
            frame, command, p1, p2, p3, p4, x, y, z = items[req.seq]
            client.mav.mission_item_int_send(1, 1, req.seq, frame, command, 0, 1, p1, p2, p3, p4, x, y, z,
                                             DIALECT.MAV_MISSION_TYPE_MISSION)
        return int(client.wait("MISSION_ACK", 5.0).type)
    finally:
        client.close()


def expected(seq: int, item) -> MissionItem:
    frame, command, p1, p2, p3, p4, x, y, z = item
    return MissionItem(seq, frame, command, p1, p2, p3, p4, x * 1e-7, y * 1e-7, z)


def same(a: MissionItem, b: MissionItem) -> bool:
    """Equal field by field, NaN equal to NaN (an unset yaw), floats to float32 (MISSION_ITEM_INT's params)."""
    return all(getattr(a, f) == pytest.approx(getattr(b, f), rel=1e-6, abs=1e-9, nan_ok=True)
               for f in a.__dataclass_fields__)


def download(sitl, backend: str = "pymavlink", timeout_s: float = 10.0) -> list[MissionItem]:
    async def go():
        if backend == "mavsdk":
            from esaf2c_offboard.link.mavsdk_link import MavsdkLink
            link = MavsdkLink(sitl.url)
        else:
            link = MavlinkLink(sitl.url)
        try:
            await link.connect(10.0)
            return await link.download_mission(timeout_s)
        finally:
            await link.close()
    return asyncio.run(go())


@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
def test_px4_mission_uploaded_with_pymavlink_downloads_item_for_item(sitl_vehicle, backend):
    sitl = sitl_vehicle(autopilot="px4", speed=5.0)
    assert upload(sitl, UPLOAD) == DIALECT.MAV_MISSION_ACCEPTED
    items = download(sitl, backend)
    assert len(items) == 4
    for seq, (got, sent) in enumerate(zip(items, UPLOAD)):
        assert same(got, expected(seq, sent)), (got, sent)
    assert items[1].param1 == 2.0 and items[2].x == pytest.approx(47.39778) and items[2].z == 3.0


def test_ardupilot_mission_downloads_with_its_home_as_item_0(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="ardupilot", speed=5.0)
    assert download(sitl)[0].command == DIALECT.MAV_CMD_NAV_WAYPOINT          # empty: the home alone
    assert upload(sitl, UPLOAD) == DIALECT.MAV_MISSION_ACCEPTED
    items = download(sitl)
    home = sitl.config.home
    assert len(items) == 4
    assert (items[0].frame, items[0].x, items[0].y, items[0].z) == (
        DIALECT.MAV_FRAME_GLOBAL, pytest.approx(home.lat_deg), pytest.approx(home.lon_deg), home.alt_amsl_m)
    for seq in (1, 2, 3):
        assert same(items[seq], expected(seq, UPLOAD[seq]))


def test_an_empty_px4_mission_downloads_as_no_items(sitl_vehicle):
    assert download(sitl_vehicle(autopilot="px4", speed=5.0)) == []


class _Vehicle(asyncio.DatagramProtocol):
    """A vehicle that answers the mission list and item 0 of 3, then goes silent; it counts the requests."""

    def __init__(self) -> None:
        self.mav = DIALECT.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = DIALECT.MAVLink(None)
        self.requests: list[int] = []
        self.transport = None
        self.app = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    def send(self, msg) -> None:
        self.transport.sendto(msg.pack(self.mav), self.app)

    def datagram_received(self, data: bytes, addr) -> None:
        for m in self.rx.parse_buffer(data) or []:
            if m.get_type() == "MISSION_REQUEST_LIST":
                self.send(self.mav.mission_count_encode(255, 190, 3, 0))
            elif m.get_type() == "MISSION_REQUEST_INT":
                self.requests.append(m.seq)
                if m.seq == 0:
                    self.send(self.mav.mission_item_int_encode(255, 190, 0, REL_ALT, DIALECT.MAV_CMD_NAV_WAYPOINT,
                                                               1, 1, 0, 0, 0, 0, 473977420, 85455940, 2.0, 0))


async def _connected(command_timeout_s: float, command_retries: int) -> tuple[_Vehicle, MavlinkLink]:
    """A silent-after-item-0 vehicle on a UDP socket of its own and the app's link, connected to it."""
    vehicle = _Vehicle()
    await asyncio.get_running_loop().create_datagram_endpoint(lambda: vehicle, local_addr=("127.0.0.1", 0))
    link = MavlinkLink("udpin://127.0.0.1:0", command_timeout_s=command_timeout_s, command_retries=command_retries)
    await link.open()
    vehicle.app = ("127.0.0.1", link.local_port)
    for _ in range(2):
        vehicle.send(vehicle.mav.heartbeat_encode(DIALECT.MAV_TYPE_QUADROTOR, DIALECT.MAV_AUTOPILOT_PX4, 0, 0, 0))
    await link.connect(2.0)
    return vehicle, link


def test_a_vehicle_that_stops_answering_mid_download_is_a_bounded_error_naming_the_item():
    async def go():
        vehicle, link = await _connected(command_timeout_s=0.05, command_retries=3)
        t0 = time.monotonic()
        try:
            with pytest.raises(MissionDownloadError, match=r"no MISSION_ITEM_INT 1 \(of 3\) .* after 3 tries") as err:
                await link.download_mission(5.0)
        finally:
            await link.close()
        return time.monotonic() - t0, vehicle.requests, str(err.value)

    wall_s, requests, _ = asyncio.run(go())
    assert requests == [0, 1, 1, 1]
    assert wall_s < 2.0                       # 3 tries of 0.05 s, far inside the download's 5 s


def test_the_whole_download_is_bounded_even_when_every_try_would_fit():
    async def go():
        vehicle, link = await _connected(command_timeout_s=0.2, command_retries=20)
        t0 = time.monotonic()
        try:
            with pytest.raises(MissionDownloadError, match="before the download's time was up"):
                await link.download_mission(0.5)
        finally:
            await link.close()
        return time.monotonic() - t0

    assert asyncio.run(go()) < 1.5


def test_mission_item_int_integers_become_degrees_and_metres():
    wp = item_from_int(1, REL_ALT, DIALECT.MAV_CMD_NAV_WAYPOINT, (2.0, 0, 0, 0), 473977420, 85455940, 2.5, 1)
    assert (wp.x, wp.y, wp.z, wp.param1, wp.autocontinue) == (pytest.approx(47.397742), pytest.approx(8.545594),
                                                              2.5, 2.0, True)
    local = item_from_int(2, DIALECT.MAV_FRAME_LOCAL_NED, DIALECT.MAV_CMD_NAV_WAYPOINT, (0, 0, 0, 0), 15000, -2500,
                          -1.0, 0)
    assert (local.x, local.y, local.autocontinue) == (pytest.approx(1.5), pytest.approx(-0.25), False)
    speed = item_from_int(3, DIALECT.MAV_FRAME_MISSION, DIALECT.MAV_CMD_DO_CHANGE_SPEED, (1, 3.0, -1, 0), 7, 0, 0.0, 1)
    assert (speed.param2, speed.x) == (3.0, 7.0)


def _local_item(cmd: int, north_m: float, east_m: float, alt_m: float, home, p1: float = 0.0):
    """An item at ``north_m``, ``east_m`` from the home (flat earth, as the app converts), ``alt_m`` above it."""
    lat = home.lat_deg + math.degrees(north_m / EARTH_RADIUS_M)
    lon = home.lon_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(home.lat_deg))))
    return (REL_ALT, cmd, p1, 0.0, 0.0, float("nan"), round(lat * 1e7), round(lon * 1e7), alt_m)


def _fly_vehicle_mission(sitl, tmp_path: Path) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "esaf2c_offboard", "--url", sitl.url, "--set", 'mission.source="vehicle"',
           "--set", "mission.hold_end_s=0.5", "--set", f'log.dir="{tmp_path}"', "--set", "link.connect_timeout_s=20.0"]
    return subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=120)


def test_the_vehicles_own_mission_flies_passing_every_waypoint_within_20_cm(sitl_vehicle, tmp_path):
    sitl = sitl_vehicle(autopilot="px4", speed=2.0)
    home = sitl.config.home
    wp = DIALECT.MAV_CMD_NAV_WAYPOINT
    mission = [_local_item(DIALECT.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 1.0, home),
               _local_item(wp, 0.6, 0.0, 1.0, home, p1=0.5), _local_item(wp, 0.6, 0.6, 1.2, home),
               _local_item(wp, 0.0, 0.6, 1.0, home), _local_item(wp, 0.0, 0.0, 1.0, home),
               _local_item(DIALECT.MAV_CMD_NAV_LAND, 0.0, 0.0, 0.0, home)]
    assert upload(sitl, mission) == DIALECT.MAV_MISSION_ACCEPTED
    proc = _fly_vehicle_mission(sitl, tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "landed yes" in proc.stdout and sitl.state().landed
    (log,) = tmp_path.glob("*.csv")
    with log.open() as f:
        flown = np.array([[float(r["x_m"]), float(r["y_m"]), float(r["z_m"])] for r in csv.DictReader(f)
                          if r["phase"] == "control"])
    for north, east, alt in ((0.6, 0.0, 1.0), (0.6, 0.6, 1.2), (0.0, 0.6, 1.0), (0.0, 0.0, 1.0)):
        miss = np.linalg.norm(flown - np.array([north, east, -alt]), axis=1).min()
        assert miss < 0.2, (north, east, alt, miss)


def test_a_vehicle_mission_with_a_do_jump_is_refused_before_take_off_naming_the_item(sitl_vehicle, tmp_path):
    sitl = sitl_vehicle(autopilot="px4", speed=5.0)
    home = sitl.config.home
    jump = (DIALECT.MAV_FRAME_MISSION, DIALECT.MAV_CMD_DO_JUMP, 1.0, 3.0, 0.0, 0.0, 0, 0, 0.0)
    mission = [_local_item(DIALECT.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 1.0, home),
               _local_item(DIALECT.MAV_CMD_NAV_WAYPOINT, 0.5, 0.0, 1.0, home), jump]
    assert upload(sitl, mission) == DIALECT.MAV_MISSION_ACCEPTED
    proc = _fly_vehicle_mission(sitl, tmp_path)
    assert proc.returncode == 1
    assert "mission item 2 (177 MAV_CMD_DO_JUMP)" in proc.stdout
    assert sitl.counters.get("setpoints_accepted", 0) == 0 and not sitl.state().armed
