"""MAVLink links to the vehicle: one small ``VehicleLink`` interface, two backends.

``pymavlink`` (default, ``link.mavlink``) and ``mavsdk`` (``link.mavsdk_link``, MAVSDK 4's
native binding). Frames: MAVLink local NED (m, m/s); times: the vehicle's clock (s).
"""

from __future__ import annotations

from typing import Protocol

from esaf2c_offboard.link.autopilot import ARDUPILOT, FLAVOURS, PX4, Autopilot
from esaf2c_offboard.link.telemetry import (
    LinkCounters,
    Position,
    VehicleClock,
    VelocityLimits,
)
from esaf2c_offboard.link.url import DEFAULT_URL, LinkUrl, parse_url

BACKENDS = ("pymavlink", "mavsdk")


class VehicleLink(Protocol):
    """What the flight needs from a link; both backends implement exactly this."""

    autopilot: Autopilot | None
    counters: LinkCounters
    clock: VehicleClock
    position: Position | None
    restarts: int
    statustexts: object

    async def connect(self, timeout_s: float) -> Autopilot: ...
    async def close(self) -> None: ...
    @property
    def mode(self) -> str: ...
    @property
    def armed(self) -> bool: ...
    @property
    def on_ground(self) -> bool: ...
    def vehicle_time_s(self) -> float: ...
    def heartbeat_age_s(self) -> float: ...
    async def next_position(self, timeout_s: float) -> Position | None: ...
    def send_velocity_ned(self, v_ned_mps: tuple[float, float, float]) -> tuple[tuple[float, float, float], int]: ...
    async def set_mode(self, mode: str) -> bool: ...
    async def arm(self) -> bool: ...
    async def disarm(self) -> bool: ...
    async def takeoff(self, alt_m: float) -> bool: ...
    async def request_rates(self, position_hz: float) -> None: ...


__all__ = [
    "ARDUPILOT", "BACKENDS", "DEFAULT_URL", "FLAVOURS", "PX4", "Autopilot", "LinkCounters",
    "LinkUrl", "Position", "VehicleClock", "VehicleLink", "VelocityLimits", "parse_url",
]
