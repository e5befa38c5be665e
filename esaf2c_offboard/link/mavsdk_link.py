"""The MAVSDK 4 backend (``link.backend = "mavsdk"``): the same VehicleLink on MAVSDK's native binding.

For users who already run MAVSDK. Setpoints go through MAVSDK's Offboard plugin
(``set_velocity_ned``; MAVSDK sends yaw too, so the yaw measured at connection is held);
HEARTBEAT, LOCAL_POSITION_NED (with its time_boot_ms, so the vehicle clock works as in
the pymavlink backend), EXTENDED_SYS_STATE and STATUSTEXT come through MAVSDK's
MavlinkDirect plugin, and commands through its ``send_command`` (MAVSDK retries and waits
for the COMMAND_ACK). MAVSDK's own timers run on the wall clock. Signing is not offered.

Identity: MAVSDK merges every source of one system id and tells nobody where a message came from, so it
can neither lock to one source nor see two. Decision: on ``udpin`` this backend first listens on the port
itself (a :class:`~esaf2c_offboard.link.mavlink.MavlinkLink`, through its identity window) before MAVSDK
binds it; a second source claiming the vehicle heard there, or a vehicle heard elsewhere than
``link.vehicle_address``, sets ``state.source_conflict`` and the flight refuses to arm. A source that starts
claiming the vehicle after that window is not seen: fly ``link.backend = "pymavlink"`` with
``link.vehicle_address`` or signing where a forger may appear in flight. ``udpout``, TCP and serial carry one
source each.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from typing import Any

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync, MavlinkMessage
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
from mavsdk.logging import log_subscribe

from esaf2c_offboard.control.limits import VelocityLimits
from esaf2c_offboard.link.autopilot import Autopilot, autopilot_from_heartbeat, forced_flavour
from esaf2c_offboard.link.mavlink import MavlinkLink
from esaf2c_offboard.link.mission_protocol import MissionDownloadError, item_from_message
from esaf2c_offboard.link.telemetry import Position, PositionValidator
from esaf2c_offboard.link.url import LinkUrl, format_address, parse_address, parse_url
from esaf2c_offboard.link.vehicle import VehicleCommands, VehicleState
from esaf2c_offboard.link.wire import DIALECT
from esaf2c_offboard.mission.items import MissionItem

log = logging.getLogger(__name__)
_AUTOPILOT = DIALECT.MAV_COMP_ID_AUTOPILOT1  # the component MAVSDK's commands go to
#: the advice of this backend's source conflict: it cannot drop the other source, the pymavlink one can
_MAVSDK_ADVICE = ('link.backend = "mavsdk" cannot drop either: use link.backend = "pymavlink" with '
                  'link.vehicle_address = "HOST:PORT", or remove the other source')


def _mavsdk_log(level: Any, message: str, file: str | None, line: int) -> bool:
    log.debug("mavsdk: %s", message)
    return True


def mavsdk_url(url: LinkUrl) -> str:
    """Our connection string in MAVSDK 4's spelling (the same, except serial's device path)."""
    if url.kind == "serial":
        return f"serial://{url.device}:{url.baud}"
    return f"{url.kind}://{url.host}:{url.port}"


class MavsdkLink:
    """A VehicleLink over MAVSDK 4 (``mavsdk.asyncio``); see the module docstring."""

    def __init__(self, url: str | LinkUrl, *, source_system: int = 1, target_system: int = 0,
                 limits: VelocityLimits | None = None, max_jump_m: float = 1.0, confirm_samples: int = 3,
                 autopilot: str = "auto", vehicle_address: str = "", identity_window_s: float = 1.5) -> None:
        self.url = parse_url(url) if isinstance(url, str) else url
        if self.url.kind == "udpin" and self.url.port == 0:
            raise ValueError("the mavsdk backend needs a fixed UDP port (udpin://HOST:PORT with PORT > 0)")
        self.vehicle_address = format_address(parse_address(vehicle_address)) if vehicle_address else ""
        self._listener: MavlinkLink | None = None
        if self.url.kind == "udpin":
            self._listener = MavlinkLink(self.url, source_system=source_system, target_system=target_system,
                                         autopilot=autopilot, identity_window_s=identity_window_s)
        self._forced_autopilot = forced_flavour(autopilot)
        self.source_system = source_system
        self.want_system = target_system
        self.limits = limits if limits is not None else VelocityLimits()
        self.state = VehicleState(validator=PositionValidator(max_jump_m=max_jump_m, confirm_samples=confirm_samples))
        self.commands = VehicleCommands(self.command, self.state)
        self.target_system = 0
        self.yaw_deg = 0.0
        self._mavsdk: Mavsdk | None = None
        self._system: Any = None
        self._direct: MavlinkDirectAsync | None = None
        self._offboard: OffboardAsync | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._pending: set[asyncio.Task[Any]] = set()
        self._locked = asyncio.Event()

    async def open(self) -> None:
        """Bind a ``udpin`` port for the identity window (MAVSDK takes it over in :meth:`connect`), or start
        MAVSDK (its mavsdk_server) on any other URL."""
        if self._listener is not None:
            await self._listener.open()
            return
        await self._start_mavsdk()

    async def _start_mavsdk(self) -> None:
        log_subscribe(_mavsdk_log)
        self._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        await self._mavsdk.add_any_connection(mavsdk_url(self.url))

    @property
    def local_port(self) -> int:
        """The UDP port MAVSDK listens on: the URL's with ``udpin`` (a fixed one), else 0 (MAVSDK does not say)."""
        return self.url.port if self.url.kind == "udpin" else 0

    async def connect(self, timeout_s: float) -> Autopilot:
        """Open if needed, check the vehicle's identity on ``udpin`` (module docstring), then wait for MAVSDK's
        first autopilot and its HEARTBEAT; returns its flavour."""
        if self._mavsdk is None and (self._listener is None or self._listener.local_port == 0):
            await self.open()
        if self._listener is not None:
            await self._check_identity(timeout_s)
        assert self._mavsdk is not None
        self._system = await self._mavsdk.first_autopilot(timeout_s=timeout_s)
        if self._system is None:
            raise TimeoutError(f"no autopilot on {self.url} within {timeout_s:g} s (mavsdk)")
        self._direct = MavlinkDirectAsync(self._system)
        self._offboard = OffboardAsync(self._system)
        for name, handler in (("HEARTBEAT", self._on_heartbeat), ("LOCAL_POSITION_NED", self._on_position),
                              ("EXTENDED_SYS_STATE", self._on_extended_sys_state),
                              ("STATUSTEXT", self._on_statustext), ("ATTITUDE", self._on_attitude),
                              ("ODOMETRY", self._on_odometry), ("HOME_POSITION", self._on_home_position),
                              ("GPS_GLOBAL_ORIGIN", self._on_gps_global_origin),
                              ("GLOBAL_POSITION_INT", self._on_global_position_int)):
            self._tasks.append(asyncio.create_task(self._subscribe(name, handler)))
        try:
            await asyncio.wait_for(self._locked.wait(), timeout_s)
        except TimeoutError:
            raise TimeoutError(f"no autopilot HEARTBEAT on {self.url} within {timeout_s:g} s (mavsdk)") from None
        assert self.state.autopilot is not None
        return self.state.autopilot

    async def _check_identity(self, timeout_s: float) -> None:
        """Listen through the identity window with pymavlink, then hand the port to MAVSDK."""
        listener = self._listener
        assert listener is not None
        try:
            await listener.connect(timeout_s)
        finally:
            await listener.close()
            self._listener = None
        heard, system = listener.vehicle_source, listener.target_system
        conflict = listener.state.source_conflict
        if conflict is not None:
            self.state.source_conflict = conflict.rsplit("; ", 1)[0] + "; " + _MAVSDK_ADVICE
        elif self.vehicle_address and heard is not None and heard != self.vehicle_address:
            self.state.source_conflict = (f"vehicle system {system} heard at {heard}, not at link.vehicle_address = "
                                          f"{self.vehicle_address}; {_MAVSDK_ADVICE}")
        if self.state.source_conflict is not None:
            log.warning("%s", self.state.source_conflict)
        await self._start_mavsdk()

    async def close(self) -> None:
        """Stop the subscriptions and MAVSDK."""
        if self._listener is not None:
            await self._listener.close()
        for task in self._tasks + list(self._pending):
            task.cancel()
        if self._tasks or self._pending:
            await asyncio.wait(self._tasks + list(self._pending), timeout=2.0)
        self._tasks.clear()
        self._pending.clear()
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None

    # -- sending -------------------------------------------------------------------------
    def send_velocity_ned(self, v_ned_mps: tuple[float, float, float]) -> tuple[tuple[float, float, float], int]:
        """Hand one velocity setpoint (final guard applied, yaw held) to MAVSDK's Offboard plugin."""
        v, changed = self.limits.guard(v_ned_mps)
        counters = self.state.counters
        if changed:
            counters.setpoints_guarded += 1
        if self._offboard is not None:
            setpoint = VelocityNedYaw(v[0], v[1], v[2], self.yaw_deg)
            task = asyncio.ensure_future(self._offboard.set_velocity_ned(setpoint))
            self._pending.add(task)
            task.add_done_callback(self._pending.discard)
            counters.setpoints_sent += 1
        return v, time.perf_counter_ns()

    async def command(self, command: int, *params: float) -> int | None:
        """COMMAND_LONG through MAVSDK (it retries and waits); MAV_RESULT or None without an ACK."""
        assert self._direct is not None
        p = list(params) + [0.0] * (7 - len(params))
        fields = {"target_system": self.target_system, "target_component": _AUTOPILOT, "command": command,
                  "confirmation": 0, **{f"param{i + 1}": (None if math.isnan(x) else x) for i, x in enumerate(p)}}
        fields = {k: (0.0 if v is None else v) for k, v in fields.items()}
        msg = MavlinkMessage("COMMAND_LONG", self.source_system, DIALECT.MAV_COMP_ID_ONBOARD_COMPUTER,
                             self.target_system, _AUTOPILOT, json.dumps(fields))
        try:
            ack = await self._direct.send_command(msg)
        except Exception as exc:  # noqa: BLE001 - MAVSDK raises its own error types for "no ACK"
            log.debug("command %d: %s", command, exc)
            return None
        try:
            return int(json.loads(ack.fields_json)["result"])
        except (ValueError, KeyError, TypeError):
            return None

    async def download_mission(self, timeout_s: float) -> list[MissionItem]:
        """The mission stored on the vehicle, through MAVSDK's ``mission_raw.download_mission()`` (MAVSDK retries
        on its own timers), within ``timeout_s`` wall s; MissionDownloadError names what failed."""
        assert self._system is not None
        plugin = MissionRawAsync(self._system)
        try:
            items = await asyncio.wait_for(plugin.download_mission(), timeout_s)
        except TimeoutError:
            await plugin.cancel_mission_download()
            raise MissionDownloadError(f"mission download (mavsdk): not done within {timeout_s:g} s") from None
        except Exception as exc:  # noqa: BLE001 - MAVSDK raises its own MissionRawError for a failed download
            raise MissionDownloadError(f"mission download (mavsdk): {exc}") from None
        return [item_from_message(m) for m in items]

    # -- receiving -----------------------------------------------------------------------
    async def _subscribe(self, name: str, handler: Any) -> None:
        assert self._direct is not None
        counters = self.state.counters
        async for msg in self._direct.subscribe_message(name):
            rx_ns = time.perf_counter_ns()
            counters.datagrams += 1
            if self.state.autopilot is not None and msg.system_id != self.target_system:
                counters.foreign_system += 1
                continue
            try:
                fields = json.loads(msg.fields_json)
            except ValueError:
                counters.bad_data += 1
                continue
            counters.messages += 1
            handler(msg, fields, rx_ns)

    def _on_heartbeat(self, msg: Any, f: dict[str, Any], rx_ns: int) -> None:
        if self.state.autopilot is None:
            flavour = self._forced_autopilot or autopilot_from_heartbeat(int(f["autopilot"]))
            if flavour is None or (self.want_system and msg.system_id != self.want_system):
                return
            self.state.autopilot, self.target_system = flavour, msg.system_id
            log.info("vehicle (mavsdk): system %d, %s", msg.system_id, flavour.name)
            self._locked.set()
        self.state.on_heartbeat(int(f["custom_mode"]), int(f["base_mode"]))

    def _on_extended_sys_state(self, msg: Any, f: dict[str, Any], rx_ns: int) -> None:
        self.state.landed_state = int(f["landed_state"])

    def _on_statustext(self, msg: Any, f: dict[str, Any], rx_ns: int) -> None:
        self.state.on_statustext(str(f.get("text", "")), int(f.get("severity", DIALECT.MAV_SEVERITY_INFO)))

    def _on_attitude(self, msg: Any, f: dict[str, Any], rx_ns: int) -> None:
        if self.state.position is None:
            self.yaw_deg = math.degrees(float(f["yaw"]))

    def _on_odometry(self, msg: Any, f: dict[str, Any], rx_ns: int) -> None:
        self.state.on_odometry_reset_counter(int(f["reset_counter"]))

    def _on_home_position(self, msg: Any, f: dict[str, Any], rx_ns: int) -> None:
        self.state.on_home_position(int(f["latitude"]) * 1e-7, int(f["longitude"]) * 1e-7, int(f["altitude"]) * 1e-3)

    def _on_gps_global_origin(self, msg: Any, f: dict[str, Any], rx_ns: int) -> None:
        self.state.on_gps_origin(int(f["latitude"]) * 1e-7, int(f["longitude"]) * 1e-7, int(f["altitude"]) * 1e-3)

    def _on_global_position_int(self, msg: Any, f: dict[str, Any], rx_ns: int) -> None:
        self.state.on_global_position(int(f["lat"]) * 1e-7, int(f["lon"]) * 1e-7, int(f["alt"]) * 1e-3)

    def _on_position(self, msg: Any, f: dict[str, Any], rx_ns: int) -> None:
        self.state.accept_position(Position(int(f["time_boot_ms"]) / 1000.0,
                                            (float(f["x"]), float(f["y"]), float(f["z"])),
                                            (float(f["vx"]), float(f["vy"]), float(f["vz"])), rx_ns))
