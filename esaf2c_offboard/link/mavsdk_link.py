"""The MAVSDK 4 backend (``link.backend = "mavsdk"``): the same VehicleLink on MAVSDK's native binding.

For users who already run MAVSDK. Setpoints go through MAVSDK's Offboard plugin
(``set_velocity_ned``; MAVSDK sends yaw too, so the yaw measured at connection is held);
HEARTBEAT, LOCAL_POSITION_NED (with its time_boot_ms, so the vehicle clock works as in
the pymavlink backend), EXTENDED_SYS_STATE and STATUSTEXT come through MAVSDK's
MavlinkDirect plugin, and commands through its ``send_command`` (MAVSDK retries and waits
for the COMMAND_ACK). MAVSDK's own timers run on the wall clock. Signing is not offered.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from collections import deque
from typing import Any

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync, MavlinkMessage
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
from mavsdk.logging import log_subscribe

from esaf2c_offboard.link.autopilot import FLAVOURS, Autopilot, autopilot_from_heartbeat
from esaf2c_offboard.link.telemetry import (
    LinkCounters,
    Position,
    PositionValidator,
    VehicleClock,
    VehicleStateView,
    VelocityLimits,
)
from esaf2c_offboard.link.url import LinkUrl, parse_url
from esaf2c_offboard.link.wire import DIALECT

log = logging.getLogger(__name__)
vehicle_log = logging.getLogger("esaf2c_offboard.vehicle")
_AUTOPILOT = DIALECT.MAV_COMP_ID_AUTOPILOT1  # the component MAVSDK's commands go to


def _mavsdk_log(level: Any, message: str, file: str | None, line: int) -> bool:
    log.debug("mavsdk: %s", message)
    return True


def mavsdk_url(url: LinkUrl) -> str:
    """Our connection string in MAVSDK 4's spelling (the same, except serial's device path)."""
    if url.kind == "serial":
        return f"serial://{url.device}:{url.baud}"
    return f"{url.kind}://{url.host}:{url.port}"


class MavsdkLink(VehicleStateView):
    """A VehicleLink over MAVSDK 4 (``mavsdk.asyncio``); see the module docstring."""

    def __init__(self, url: str | LinkUrl, *, source_system: int = 1, target_system: int = 0,
                 limits: VelocityLimits | None = None, max_jump_m: float = 1.0,
                 autopilot: str = "auto") -> None:
        self.url = parse_url(url) if isinstance(url, str) else url
        if self.url.kind == "udpin" and self.url.port == 0:
            raise ValueError("the mavsdk backend needs a fixed UDP port (udpin://HOST:PORT with PORT > 0)")
        if autopilot != "auto" and autopilot not in FLAVOURS:
            raise ValueError(f"autopilot {autopilot!r}: expected auto, px4 or ardupilot")
        self._forced_autopilot = FLAVOURS.get(autopilot)
        self.source_system = source_system
        self.want_system = target_system
        self.limits = limits if limits is not None else VelocityLimits()
        self.counters = LinkCounters()
        self.clock = VehicleClock()
        self.validator = PositionValidator(max_jump_m=max_jump_m)
        self.autopilot: Autopilot | None = None
        self.target_system = 0
        self.custom_mode = -1
        self.base_mode = 0
        self.landed_state = 0
        self.heartbeat_wall_s = 0.0
        self.position: Position | None = None
        self.restarts = 0
        self.statustexts: deque[str] = deque(maxlen=50)
        self.yaw_deg = 0.0
        self._mavsdk: Mavsdk | None = None
        self._system: Any = None
        self._direct: MavlinkDirectAsync | None = None
        self._offboard: OffboardAsync | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._pending: set[asyncio.Task[Any]] = set()
        self._locked = asyncio.Event()
        self._position_event = asyncio.Event()

    async def connect(self, timeout_s: float) -> Autopilot:
        """Start MAVSDK on the URL, wait for the first autopilot and its HEARTBEAT."""
        log_subscribe(_mavsdk_log)
        self._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        await self._mavsdk.add_any_connection(mavsdk_url(self.url))
        self._system = await self._mavsdk.first_autopilot(timeout_s=timeout_s)
        if self._system is None:
            raise TimeoutError(f"no autopilot on {self.url} within {timeout_s:g} s (mavsdk)")
        self._direct = MavlinkDirectAsync(self._system)
        self._offboard = OffboardAsync(self._system)
        for name, handler in (("HEARTBEAT", self._on_heartbeat), ("LOCAL_POSITION_NED", self._on_position),
                              ("EXTENDED_SYS_STATE", self._on_extended_sys_state),
                              ("STATUSTEXT", self._on_statustext), ("ATTITUDE", self._on_attitude)):
            self._tasks.append(asyncio.create_task(self._subscribe(name, handler)))
        try:
            await asyncio.wait_for(self._locked.wait(), timeout_s)
        except TimeoutError:
            raise TimeoutError(f"no autopilot HEARTBEAT on {self.url} within {timeout_s:g} s (mavsdk)") from None
        assert self.autopilot is not None
        return self.autopilot

    async def close(self) -> None:
        """Stop the subscriptions and MAVSDK."""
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
        if changed:
            self.counters.setpoints_guarded += 1
        if self._offboard is not None:
            task = asyncio.ensure_future(self._offboard.set_velocity_ned(VelocityNedYaw(v[0], v[1], v[2], self.yaw_deg)))
            self._pending.add(task)
            task.add_done_callback(self._pending.discard)
            self.counters.setpoints_sent += 1
        return v, time.perf_counter_ns()

    async def command(self, command: int, *params: float) -> int | None:
        """COMMAND_LONG through MAVSDK (it retries and waits); MAV_RESULT or None without an ACK."""
        assert self._direct is not None
        p = list(params) + [0.0] * (7 - len(params))
        fields = {"target_system": self.target_system, "target_component": _AUTOPILOT, "command": command,
                  "confirmation": 0, **{f"param{i + 1}": (None if math.isnan(x) else x) for i, x in enumerate(p)}}
        fields = {k: (0.0 if v is None else v) for k, v in fields.items()}
        msg = MavlinkMessage("COMMAND_LONG", self.source_system, DIALECT.MAV_COMP_ID_ONBOARD_COMPUTER, self.target_system,
                             _AUTOPILOT, json.dumps(fields))
        try:
            ack = await self._direct.send_command(msg)
        except Exception as exc:  # noqa: BLE001 - MAVSDK raises its own error types for "no ACK"
            log.debug("command %d: %s", command, exc)
            return None
        try:
            return int(json.loads(ack.fields_json)["result"])
        except (ValueError, KeyError, TypeError):
            return None

    # -- receiving -----------------------------------------------------------------------
    async def _subscribe(self, name: str, handler: Any) -> None:
        assert self._direct is not None
        async for msg in self._direct.subscribe_message(name):
            rx_ns = time.perf_counter_ns()
            self.counters.datagrams += 1
            if self.autopilot is not None and msg.system_id != self.target_system:
                self.counters.foreign_system += 1
                continue
            try:
                fields = json.loads(msg.fields_json)
            except ValueError:
                self.counters.bad_data += 1
                continue
            self.counters.messages += 1
            handler(msg, fields, rx_ns)

    def _on_heartbeat(self, msg: Any, f: dict[str, Any], rx_ns: int) -> None:
        if self.autopilot is None:
            flavour = self._forced_autopilot or autopilot_from_heartbeat(int(f["autopilot"]))
            if flavour is None or (self.want_system and msg.system_id != self.want_system):
                return
            self.autopilot, self.target_system = flavour, msg.system_id
            log.info("vehicle (mavsdk): system %d, %s", msg.system_id, flavour.name)
            self._locked.set()
        self.custom_mode = int(f["custom_mode"])
        self.base_mode = int(f["base_mode"])
        self.heartbeat_wall_s = time.monotonic()

    def _on_extended_sys_state(self, msg: Any, f: dict[str, Any], rx_ns: int) -> None:
        self.landed_state = int(f["landed_state"])

    def _on_statustext(self, msg: Any, f: dict[str, Any], rx_ns: int) -> None:
        text = str(f.get("text", ""))
        self.statustexts.append(text)
        severity = int(f.get("severity", DIALECT.MAV_SEVERITY_INFO))
        vehicle_log.log(logging.WARNING if severity <= DIALECT.MAV_SEVERITY_WARNING else logging.INFO, "%s", text)

    def _on_attitude(self, msg: Any, f: dict[str, Any], rx_ns: int) -> None:
        if self.position is None:
            self.yaw_deg = math.degrees(float(f["yaw"]))

    def _on_position(self, msg: Any, f: dict[str, Any], rx_ns: int) -> None:
        self._accept_position(Position(int(f["time_boot_ms"]) / 1000.0, (float(f["x"]), float(f["y"]), float(f["z"])),
                                       (float(f["vx"]), float(f["vy"]), float(f["vz"])), rx_ns))
