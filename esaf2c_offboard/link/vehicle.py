"""The vehicle as a link sees it: the state its messages report, checked, and the commands it takes.

Each backend owns one :class:`VehicleState`, which it feeds with HEARTBEAT, EXTENDED_SYS_STATE,
STATUSTEXT, time stamps and LOCAL_POSITION_NED however it receives them, and one
:class:`VehicleCommands`, built on its own COMMAND_LONG primitive. Frames: MAVLink local NED
(m, m/s); times: the vehicle's clock (s) unless a name says wall.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

from esaf2c_offboard.link.autopilot import Autopilot
from esaf2c_offboard.link.telemetry import LinkCounters, Position, PositionValidator, VehicleClock
from esaf2c_offboard.link.wire import DIALECT

log = logging.getLogger(__name__)
vehicle_log = logging.getLogger("esaf2c_offboard.vehicle")

#: A backend's COMMAND_LONG: ``await send(command, *params)`` -> the vehicle's MAV_RESULT, or None without an ACK.
CommandSender = Callable[..., Awaitable[int | None]]
#: A time stamp this far behind the clock (vehicle s) is a late message, not the clock (a restart shows in positions).
_LATE_STAMP_S = 5.0
#: what :meth:`VehicleState.note_second_source` advises by default: the settings that pick one source
PICK_ONE_SOURCE = ('set link.vehicle_address = "HOST:PORT" to the vehicle\'s address, '
                   "or sign the link (link.signing_key)")
#: the mean earth radius of the flat-earth conversions, m
EARTH_RADIUS_M = 6_371_000.0
#: Accepted positions kept for the control loop until it steps on them; older ones beyond are dropped (missed).
POSITION_BACKLOG = 8


@dataclass
class VehicleState:
    """What the locked vehicle reported, checked: flavour, mode, arming, landed state, clock, position, texts.

    ``custom_mode`` is -1 before the first HEARTBEAT; ``heartbeat_wall_s`` is the wall time (monotonic s) of
    the last one (0 before it). ``counters`` count what arrived and what was thrown away, ``restarts`` the
    reboots noticed (time_boot_ms going back), ``reset_shift_ned_m`` the sum of the position resets' jumps
    (NED, m: where the local frame has moved since the first position).
    """

    validator: PositionValidator = field(default_factory=PositionValidator)
    autopilot: Autopilot | None = None
    custom_mode: int = -1
    base_mode: int = 0
    landed_state: int = DIALECT.MAV_LANDED_STATE_UNDEFINED
    heartbeat_wall_s: float = 0.0
    clock: VehicleClock = field(default_factory=VehicleClock)
    position: Position | None = None
    restarts: int = 0
    reset_shift_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    odometry_reset_counter: int | None = None
    counters: LinkCounters = field(default_factory=LinkCounters)
    statustexts: deque[str] = field(default_factory=lambda: deque(maxlen=50))
    #: the vehicle's home: latitude, longitude (deg), altitude AMSL (m); None before one (``link.home``)
    home: tuple[float, float, float] | None = None
    #: which message gave :attr:`home`: "HOME_POSITION", "GPS_GLOBAL_ORIGIN" or "GLOBAL_POSITION_INT"
    home_source: str | None = None
    #: the last GPS_GLOBAL_ORIGIN (the local frame's origin): lat, lon (deg), alt AMSL (m)
    gps_origin: tuple[float, float, float] | None = None
    #: the local frame's origin from the first GLOBAL_POSITION_INT less the local position then (flat earth)
    first_global_origin: tuple[float, float, float] | None = None
    #: set once a second source claims the vehicle (see :meth:`note_second_source`): the one line to refuse with
    source_conflict: str | None = None
    #: called after each accepted position (a swarm batches the vehicles whose positions arrived together)
    on_position: Callable[[], None] | None = field(default=None, repr=False)
    #: what :meth:`next_position` awaits (None while it does not wait): a bare future, woken in one loop pass
    _position_waiter: asyncio.Future[None] | None = field(default=None, repr=False)
    _unstepped: deque[Position] = field(default_factory=lambda: deque(maxlen=POSITION_BACKLOG), repr=False)

    # -- fed by the backend ------------------------------------------------------------------
    def on_heartbeat(self, custom_mode: int, base_mode: int) -> None:
        """The vehicle's HEARTBEAT: its mode (logged when it changes) and base mode flags."""
        if custom_mode != self.custom_mode and self.autopilot is not None and self.custom_mode >= 0:
            log.info("vehicle mode %s -> %s", self.mode, self.autopilot.mode_name(custom_mode))
        self.custom_mode = custom_mode
        self.base_mode = base_mode
        self.heartbeat_wall_s = time.monotonic()

    def on_statustext(self, text: str, severity: int) -> None:
        """A STATUSTEXT: kept (the last 50) and logged, as a warning from MAV_SEVERITY_WARNING up."""
        self.statustexts.append(text)
        vehicle_log.log(logging.WARNING if severity <= DIALECT.MAV_SEVERITY_WARNING else logging.INFO, "%s", text)

    def observe_time(self, t_s: float) -> None:
        """A time_boot_ms of another message (SYSTEM_TIME, ATTITUDE) for the clock; a stale one is ignored."""
        now = time.monotonic()
        if self.clock.started and t_s < self.clock.now(now) - _LATE_STAMP_S:
            return
        self.clock.observe(t_s, now)

    def on_odometry_reset_counter(self, reset_counter: int) -> None:
        """ODOMETRY's ``reset_counter`` (uint8): a change announces an estimator reset to the position validator."""
        if self.odometry_reset_counter is not None and reset_counter != self.odometry_reset_counter:
            log.info("vehicle estimator reset (ODOMETRY reset_counter %d -> %d)", self.odometry_reset_counter,
                     reset_counter)
            self.validator.announce_reset()
        self.odometry_reset_counter = reset_counter

    def on_home_position(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> None:
        """A HOME_POSITION: the home, when it is a place on earth (not 0, 0)."""
        if _on_earth(lat_deg, lon_deg):
            self.home, self.home_source = (lat_deg, lon_deg, alt_amsl_m), "HOME_POSITION"

    def on_gps_origin(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> None:
        """A GPS_GLOBAL_ORIGIN: kept for :func:`link.home.wait_for_home`'s fallback."""
        if _on_earth(lat_deg, lon_deg):
            self.gps_origin = (lat_deg, lon_deg, alt_amsl_m)

    def on_global_position(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> None:
        """A GLOBAL_POSITION_INT: the first one after a valid local position gives the local frame's origin
        (the global position less the local one, flat earth: metres over a take-off field)."""
        if self.first_global_origin is not None or self.position is None or not _on_earth(lat_deg, lon_deg):
            return
        n, e, d = self.position.pos_ned_m
        lat0 = lat_deg - math.degrees(n / EARTH_RADIUS_M)
        lon0 = lon_deg - math.degrees(e / (EARTH_RADIUS_M * math.cos(math.radians(lat_deg))))
        self.first_global_origin = (lat0, lon0, alt_amsl_m + d)

    def note_second_source(self, system: int, locked: str, other: str, advice: str = PICK_ONE_SOURCE) -> None:
        """A source at ``other`` claims vehicle ``system``, which the link locked at ``locked``: sets
        :attr:`source_conflict` (the first pair heard is kept), the line the flight refuses to arm with, ending
        with ``advice`` (the settings that pick one)."""
        if self.source_conflict is not None:
            return
        self.source_conflict = (f"two sources claim vehicle system {system}: {locked} (heard first) and {other}; "
                                f"{advice}")
        log.warning("%s", self.source_conflict)

    def note_second_vehicle(self, locked: tuple[int, str], other: tuple[int, str]) -> None:
        """An autopilot of another system (``other``: system id, address) is heard beside the locked one while
        ``link.target_system`` is 0 ("the first autopilot heard"): which one the user means is a guess, so this is a
        conflict as :meth:`note_second_source`'s, refused before arming and counted in flight."""
        if self.source_conflict is not None:
            return
        self.source_conflict = (f"two vehicles on this link: system {locked[0]} at {locked[1]} (heard first) and "
                                f"system {other[0]} at {other[1]}; set link.target_system to the one to fly")
        log.warning("%s", self.source_conflict)

    def accept_position(self, pos: Position) -> None:
        """Validate a LOCAL_POSITION_NED; an accepted one (a restart's or a reset's too) sets the clock and the
        position."""
        verdict = self.validator.check(pos, self.counters)
        if verdict == "restart":
            self.restarts += 1
            log.warning("vehicle restarted (time_boot_ms went back to %.3f s)", pos.t_s)
        elif verdict == "reset":
            d = self.validator.reset_delta_ned_m
            self.reset_shift_ned_m = (self.reset_shift_ned_m[0] + d[0], self.reset_shift_ned_m[1] + d[1],
                                      self.reset_shift_ned_m[2] + d[2])
            log.warning("vehicle position reset: its local frame jumped by NED %.2f %.2f %.2f m", *d)
        elif verdict != "ok":
            return
        self.clock.observe(pos.t_s, time.monotonic())
        self.position = pos
        self._unstepped.append(pos)
        _wake(self._position_waiter)
        if self.on_position is not None:
            self.on_position()

    # -- read by the flight ------------------------------------------------------------------
    @property
    def mode(self) -> str:
        """The vehicle's current mode name from its last HEARTBEAT ("" before one)."""
        if self.autopilot is None or self.custom_mode < 0:
            return ""
        return self.autopilot.mode_name(self.custom_mode)

    @property
    def armed(self) -> bool:
        """True while the last HEARTBEAT says armed."""
        return bool(self.base_mode & DIALECT.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def on_ground(self) -> bool:
        """True when EXTENDED_SYS_STATE says landed, or when disarmed."""
        return self.landed_state == DIALECT.MAV_LANDED_STATE_ON_GROUND or not self.armed

    def now_s(self) -> float:
        """The vehicle's clock now, s (extrapolated between its timestamps)."""
        return self.clock.now(time.monotonic())

    async def next_position(self, timeout_s: float) -> Position | None:
        """The oldest accepted position not returned yet, waiting up to ``timeout_s`` wall seconds (None if none came).

        Positions that arrive together (a sped-up SITL, a radio or router that batches datagrams) are each
        returned in turn, so the vehicle-clock loop steps on every one and no control period goes without a
        step; only beyond :data:`POSITION_BACKLOG` unread ones are the oldest dropped.
        """
        if not self._unstepped:
            loop = asyncio.get_running_loop()
            waiter = self._position_waiter = loop.create_future()
            timer = loop.call_later(timeout_s, _wake, waiter)
            try:
                await waiter
            finally:
                timer.cancel()
                self._position_waiter = None
            if not self._unstepped:
                return None
        return self._unstepped.popleft()

    def pop_position(self) -> Position | None:
        """:meth:`next_position` without waiting: the oldest unread accepted position, or None."""
        return self._unstepped.popleft() if self._unstepped else None


def _wake(waiter: asyncio.Future[None] | None) -> None:
    """End the wait of :meth:`VehicleState.next_position` (a position came, or its timeout passed).

    Decision: a bare future and a timer, not ``asyncio.wait_for`` on an event: that one wraps the wait in a task
    of its own, three passes of the loop from the datagram to the step instead of one (docs/speed.md)."""
    if waiter is not None and not waiter.done():
        waiter.set_result(None)


def _on_earth(lat_deg: float, lon_deg: float) -> bool:
    return (math.isfinite(lat_deg) and math.isfinite(lon_deg) and abs(lat_deg) <= 90.0 and abs(lon_deg) <= 180.0
            and (lat_deg, lon_deg) != (0.0, 0.0))


class VehicleCommands:
    """The commands both backends send the same way, on the backend's ``send`` (COMMAND_LONG -> MAV_RESULT)."""

    def __init__(self, send: CommandSender, state: VehicleState) -> None:
        self._send = send
        self._state = state

    async def _accepted(self, command: int, *params: float) -> bool:
        result = await self._send(command, *params)
        return result is not None and result == int(DIALECT.MAV_RESULT_ACCEPTED)

    async def set_mode(self, mode: str) -> bool:
        """Ask for ``mode`` with MAV_CMD_DO_SET_MODE; True once ACKed (the HEARTBEAT is checked by the caller)."""
        autopilot = self._state.autopilot
        assert autopilot is not None
        return await self._accepted(DIALECT.MAV_CMD_DO_SET_MODE, *autopilot.mode_params(mode))

    async def arm(self) -> bool:
        """Ask to arm; True when accepted."""
        return await self._accepted(DIALECT.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    async def disarm(self) -> bool:
        """Ask to disarm; True when accepted."""
        return await self._accepted(DIALECT.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)

    async def takeoff(self, alt_m: float) -> bool:
        """MAV_CMD_NAV_TAKEOFF to ``alt_m`` above home (ArduCopter in GUIDED), yaw and place unchanged (NaN)."""
        nan = math.nan
        return await self._accepted(DIALECT.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, alt_m)

    async def request_message(self, msg_id: int) -> bool:
        """MAV_CMD_REQUEST_MESSAGE for message ``msg_id`` (sent once, after the ACK); True when accepted."""
        return await self._accepted(DIALECT.MAV_CMD_REQUEST_MESSAGE, float(msg_id))

    async def request_rates(self, position_hz: float, stop: tuple[str, ...] = ()) -> None:
        """SET_MESSAGE_INTERVAL: LOCAL_POSITION_NED at ``position_hz``, EXTENDED_SYS_STATE at 5 Hz, and the
        messages named in ``stop`` off (interval -1)."""
        wanted = [(DIALECT.MAVLINK_MSG_ID_LOCAL_POSITION_NED, position_hz),
                  (DIALECT.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0),
                  *((getattr(DIALECT, f"MAVLINK_MSG_ID_{name}"), 0.0) for name in stop)]
        for msg_id, hz in wanted:
            result = await self._send(DIALECT.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz if hz > 0.0 else -1.0)
            if result != DIALECT.MAV_RESULT_ACCEPTED:
                log.warning("vehicle did not accept message %d at %s (result %s)", msg_id,
                            f"{hz:g} Hz" if hz > 0.0 else "off", result)
