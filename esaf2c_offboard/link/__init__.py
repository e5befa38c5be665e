"""MAVLink links to the vehicle: one small ``VehicleLink`` interface, two backends.

``pymavlink`` (default, ``link.mavlink``) and ``mavsdk`` (``link.mavsdk_link``, MAVSDK 4's
native binding). Frames: MAVLink local NED (m, m/s); times: the vehicle's clock (s).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

from esaf2c_offboard.control.limits import VelocityLimits
from esaf2c_offboard.link.autopilot import ARDUPILOT, FLAVOURS, PX4, Autopilot
from esaf2c_offboard.link.telemetry import LinkCounters, Position, VehicleClock
from esaf2c_offboard.link.url import DEFAULT_URL, LinkUrl, parse_url
from esaf2c_offboard.link.vehicle import VehicleCommands, VehicleState

if TYPE_CHECKING:   # the mission package reads the config, which reads this package's names
    from esaf2c_offboard.mission.items import MissionItem

BACKENDS = ("pymavlink", "mavsdk")


@runtime_checkable
class VehicleLink(Protocol):
    """What the flight and the CLI need from a link; both backends implement exactly this.

    ``state`` is what the vehicle reports, checked (mode, arming, clock, position, counters);
    ``commands`` what it is asked (mode, arming, take-off, message rates). The link itself opens
    its transport, waits for the vehicle, streams velocity setpoints through its final guard
    (``VelocityLimits``) and closes.
    """

    state: VehicleState
    commands: VehicleCommands
    #: the vehicle's MAVLink system id once connected (0 before)
    target_system: int

    async def open(self) -> None:
        """Bind or dial the transport, so the vehicle can be started against ``local_port``."""
        ...

    @property
    def local_port(self) -> int:
        """The local port the link listens on (0 when it has none or cannot tell)."""
        ...

    async def connect(self, timeout_s: float) -> Autopilot:
        """Open if needed and wait up to ``timeout_s`` (wall) for the vehicle's HEARTBEAT; TimeoutError if none."""
        ...

    async def close(self) -> None:
        """Stop everything the link started."""
        ...

    def send_velocity_ned(self, v_ned_mps: tuple[float, float, float]) -> tuple[tuple[float, float, float], int]:
        """Send one velocity-only setpoint (NED, m/s, yaw held) through the final guard: (what was sent, its
        ``perf_counter_ns``)."""
        ...

    async def download_mission(self, timeout_s: float) -> list[MissionItem]:
        """The mission stored on the vehicle, in order, within ``timeout_s`` wall s (``link.mission_protocol``);
        ``MissionDownloadError`` naming the step that failed."""
        ...


__all__ = [
    "ARDUPILOT", "BACKENDS", "DEFAULT_URL", "FLAVOURS", "PX4", "Autopilot", "LinkCounters",
    "LinkUrl", "Position", "VehicleClock", "VehicleCommands", "VehicleLink", "VehicleState", "VelocityLimits",
    "parse_url",
]
