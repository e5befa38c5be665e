"""The default link: pymavlink's MAVLink 2 codec on the asyncio loop, no threads.

UDP (``udpin``/``udpout``): a socket read from the loop's reader (:mod:`.udp`: each datagram stamped with its
arrival by the kernel where it can, a backlog read in one wake; asyncio's datagram transport where the loop has no
readers); every datagram is parsed on its own with fresh parser state, so a garbage datagram never swallows the
next valid one. TCP and serial are byte streams and keep one parser across reads. Only the locked vehicle (system and
component of the first autopilot HEARTBEAT, or ``target_system``, and on UDP the address,
host and port, that HEARTBEAT came from) is listened to; everything else is dropped and
counted. Positions are LOCAL_POSITION_NED (NED, m, m/s).

Identity: a source claims the vehicle when it sends the vehicle's system id with its component id, or an
autopilot HEARTBEAT with its system id. On ``udpin`` a claimant from another address than the locked one is
dropped and counted (``foreign_source``) and, unless the identity is certain, sets
``VehicleState.source_conflict``, the line the flight refuses to arm with. The identity is certain with
``vehicle_address`` (only that address is ever heard; nothing else can lock) or with signing that rejects
unsigned packets (a second source that signs is the vehicle through a second path). Decision, the identity
window: :meth:`MavlinkLink.connect` returns only after the locked source's second HEARTBEAT (one heartbeat
period, in the vehicle's own time, so a sped-up SITL is not slowed), or ``identity_window_s`` wall seconds
after the first (1.5 s: MAVLink's heartbeat is 1 Hz, so any other source sending heartbeats, let alone its
position streams, is heard in it). Conflicts heard later are set all the same; before arming the flight
refuses on them, in flight it keeps the locked source and the counter counts the other. ``udpout`` (a
connected socket hears only its peer), TCP and serial carry one source each; this link cannot see two there.

The address lock does not stop a sender that can send from the vehicle's address (a host on its network
spoofing UDP, a process on the companion computer): MAVLink 2 signing (``signing_key``) does.
A vehicle whose MAVLink endpoint moves to another port mid-flight (a restarted router) is no
longer heard: its position goes stale and the stale-position failsafe acts.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from typing import Any

from esaf2c_offboard.control.limits import VelocityLimits
from esaf2c_offboard.link.autopilot import Autopilot, autopilot_from_heartbeat, forced_flavour
from esaf2c_offboard.link.mission_protocol import MissionDownload, MissionDownloadError
from esaf2c_offboard.link.telemetry import Position, PositionValidator, SequenceTracker
from esaf2c_offboard.link.udp import UdpEndpoint
from esaf2c_offboard.link.url import LinkUrl, format_address, parse_address, parse_url
from esaf2c_offboard.link.vehicle import VehicleCommands, VehicleState
from esaf2c_offboard.link.wire import DIALECT, parse_bytes, reset_parser, setup_signing, unknown_header
from esaf2c_offboard.mission.items import MissionItem

log = logging.getLogger(__name__)

#: SET_POSITION_TARGET_LOCAL_NED type_mask: velocity only; position, acceleration, yaw and yaw rate ignored (yaw held).
TYPE_MASK_VELOCITY_ONLY = (
    DIALECT.POSITION_TARGET_TYPEMASK_X_IGNORE | DIALECT.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | DIALECT.POSITION_TARGET_TYPEMASK_Z_IGNORE | DIALECT.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | DIALECT.POSITION_TARGET_TYPEMASK_AY_IGNORE | DIALECT.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | DIALECT.POSITION_TARGET_TYPEMASK_YAW_IGNORE | DIALECT.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
#: HEARTBEATs from these are other clients (ground stations, companions like us), never the vehicle.
_NOT_VEHICLES = (DIALECT.MAV_TYPE_GCS, DIALECT.MAV_TYPE_ONBOARD_CONTROLLER)


class _Writer:
    """The file-like object pymavlink writes encoded packets to."""

    def __init__(self, link: MavlinkLink) -> None:
        self._link = link

    def write(self, buf: bytes) -> None:
        self._link._write(buf)


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, link: MavlinkLink) -> None:
        self._link = link
        self.closed = asyncio.Event()

    def connection_lost(self, exc: Exception | None) -> None:
        self.closed.set()

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self._link._on_datagram(data, addr, time.perf_counter_ns())

    def error_received(self, exc: Exception) -> None:
        log.debug("UDP error: %s", exc)


class _Stream(asyncio.Protocol):
    def __init__(self, link: MavlinkLink) -> None:
        self._link = link

    def data_received(self, data: bytes) -> None:
        self._link._on_bytes(data)

    def connection_lost(self, exc: Exception | None) -> None:
        log.warning("link closed by the other end%s", f": {exc}" if exc else "")


class MavlinkLink:
    """A VehicleLink over pymavlink: heartbeat, vehicle lock, telemetry checks, commands.

    ``signing_key`` (32 bytes) signs everything sent (MAVLink 2 signing) and rejects
    unsigned incoming packets unless ``accept_unsigned``. ``limits`` is the final guard of
    every velocity setpoint. ``autopilot`` is ``"auto"`` (from the HEARTBEAT), ``"px4"`` or
    ``"ardupilot"``. ``vehicle_address`` (``"HOST:PORT"``, ``link.vehicle_address``) is the only UDP source
    heard; ``identity_window_s`` bounds the identity window (wall s, see the module docstring).
    ``kernel_stamps``: UDP datagrams stamped by the kernel where it can (:mod:`.udp`), else when read.
    """

    def __init__(self, url: str | LinkUrl, *, source_system: int = 1,
                 source_component: int = DIALECT.MAV_COMP_ID_ONBOARD_COMPUTER,
                 target_system: int = 0, signing_key: bytes | None = None, accept_unsigned: bool = False,
                 limits: VelocityLimits | None = None, max_jump_m: float = 1.0, confirm_samples: int = 3,
                 heartbeat_hz: float = 1.0, command_timeout_s: float = 0.5, command_retries: int = 3,
                 autopilot: str = "auto", vehicle_address: str = "", identity_window_s: float = 1.5,
                 kernel_stamps: bool = True) -> None:
        self.url = parse_url(url) if isinstance(url, str) else url
        self._pinned = parse_address(vehicle_address) if vehicle_address else None
        self._identity_certain = self._pinned is not None or (signing_key is not None and not accept_unsigned)
        self.identity_window_s = identity_window_s
        self._want_kernel_stamps = kernel_stamps
        self._forced_autopilot = forced_flavour(autopilot)
        self.mav = DIALECT.MAVLink(_Writer(self), srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True
        if signing_key is not None:
            setup_signing(self.mav, signing_key, link_id=1,
                          allow_unsigned=(lambda _mav, _msg_id: True) if accept_unsigned else None)
        self.limits = limits if limits is not None else VelocityLimits()
        self.heartbeat_hz = heartbeat_hz
        self.command_timeout_s = command_timeout_s
        self.command_retries = command_retries
        self.want_system = target_system
        self.state = VehicleState(validator=PositionValidator(max_jump_m=max_jump_m, confirm_samples=confirm_samples))
        self.commands = VehicleCommands(self.command, self.state)
        self.target_system = 0
        self.target_component = 0
        self._seq = SequenceTracker()
        self._handlers: dict[str, Callable[[Any, int], None] | None] = {}   # message type -> its _on_ handler
        self._udp: UdpEndpoint | None = None   # UDP on the loop's reader; else a transport:
        self._transport: asyncio.BaseTransport | None = None
        self._protocol: asyncio.BaseProtocol | None = None
        self._peer: tuple[str, int] | None = None
        self._vehicle_addr: tuple[str, int] | None = None  # UDP: where the locked vehicle's HEARTBEAT came from
        self._locked = asyncio.Event()
        self._identified = asyncio.Event()   # the identity window is over (second HEARTBEAT of the locked source)
        self._locked_heartbeats = 0
        self._acks: dict[int, asyncio.Future[int]] = {}
        self._heartbeat_task: asyncio.Task[None] | None = None
        self._mission: MissionDownload | None = None

    # -- lifecycle ---------------------------------------------------------------------
    async def open(self) -> None:
        """Open the transport and start sending our HEARTBEAT."""
        loop = asyncio.get_running_loop()
        u = self.url
        if u.kind in ("udpin", "udpout"):
            self._peer = self._pinned if u.kind == "udpin" else (u.host, u.port)
            await self._open_udp(loop)
        elif u.kind == "tcp":
            self._transport, _ = await loop.create_connection(lambda: _Stream(self), u.host, u.port)
        else:
            try:
                import serial_asyncio
            except ImportError:
                raise ValueError("serial links need pyserial-asyncio: pip install 'esaf2c-offboard[serial]'") from None
            self._transport, _ = await serial_asyncio.create_serial_connection(
                loop, lambda: _Stream(self), u.device, baudrate=u.baud)
        self._heartbeat_task = asyncio.create_task(self._heartbeat_loop())

    async def _open_udp(self, loop: asyncio.AbstractEventLoop) -> None:
        """The UDP socket on the loop's reader (:mod:`.udp`), or asyncio's datagram transport where the loop has
        no readers (Windows' proactor loop)."""
        u = self.url
        where = {"local": (u.host, u.port)} if u.kind == "udpin" else {"remote": (u.host, u.port)}
        udp = UdpEndpoint(self._on_datagram, on_dropped=self._dropped_send, kernel_stamps=self._want_kernel_stamps,
                          **where)
        try:
            udp.start(loop)
        except NotImplementedError:
            udp.close()
            here, there = ((u.host, u.port), None) if u.kind == "udpin" else (None, (u.host, u.port))
            self._transport, self._protocol = await loop.create_datagram_endpoint(
                lambda: _Datagrams(self), local_addr=here, remote_addr=there)
            return
        self._udp = udp

    def _dropped_send(self) -> None:
        self.state.counters.sends_dropped += 1

    @property
    def kernel_stamps(self) -> bool:
        """True when the kernel stamps each datagram's arrival (UDP on Linux, :mod:`.udp`), so a position's
        ``rx_ns`` and the latency from it include the time it waited in the socket's queue."""
        return self._udp is not None and self._udp.kernel_stamps

    @property
    def local_port(self) -> int:
        """Our local port (the one we listen on with ``udpin://127.0.0.1:0``); 0 before ``open`` and on serial."""
        if self._udp is not None:
            return self._udp.sockname[1]
        if self._transport is None:
            return 0
        sock = self._transport.get_extra_info("sockname")
        return int(sock[1]) if sock else 0

    @property
    def vehicle_source(self) -> str | None:
        """The locked vehicle's UDP source as ``HOST:PORT``; None before the lock and on TCP and serial."""
        return format_address(self._vehicle_addr) if self._vehicle_addr is not None else None

    async def connect(self, timeout_s: float) -> Autopilot:
        """Open if needed, wait for the vehicle's HEARTBEAT and then the identity window (module docstring);
        returns its flavour. A second source heard meanwhile is in ``state.source_conflict``, not raised."""
        if self._transport is None and self._udp is None:
            await self.open()
        try:
            await asyncio.wait_for(self._locked.wait(), timeout_s)
        except TimeoutError:
            where = f" from {format_address(self._pinned)} (link.vehicle_address)" if self._pinned else ""
            raise TimeoutError(f"no autopilot HEARTBEAT on {self.url}{where} within {timeout_s:g} s") from None
        if not self._identity_certain and self.url.kind == "udpin":
            try:
                await asyncio.wait_for(self._identified.wait(), self.identity_window_s)
            except TimeoutError:
                log.debug("identity window of %g s over without a second HEARTBEAT", self.identity_window_s)
        assert self.state.autopilot is not None
        return self.state.autopilot

    async def close(self) -> None:
        """Stop the heartbeat and close the transport; a UDP port is free again when this returns."""
        if self._heartbeat_task is not None:
            self._heartbeat_task.cancel()
            try:
                await self._heartbeat_task
            except asyncio.CancelledError:
                pass
            self._heartbeat_task = None
        if self._udp is not None:
            self._udp.close()
            self._udp = None
        if self._transport is not None:
            self._transport.close()
            self._transport = None
            if isinstance(self._protocol, _Datagrams):
                await asyncio.wait_for(self._protocol.closed.wait(), 1.0)

    # -- sending -----------------------------------------------------------------------
    def _write(self, buf: bytes) -> None:
        udp = self._udp
        if udp is not None:
            if self.url.kind == "udpout":
                udp.sendto(buf)
            elif self._peer is not None:
                udp.sendto(buf, self._peer)
            return
        t: Any = self._transport
        if t is None or t.is_closing():
            return
        if self.url.kind == "udpout":
            t.sendto(buf)
        elif self.url.kind == "udpin":
            if self._peer is not None:
                t.sendto(buf, self._peer)
        else:
            t.write(buf)

    def send_velocity_ned(self, v_ned_mps: tuple[float, float, float]) -> tuple[tuple[float, float, float], int]:
        """Send one velocity-only setpoint (yaw held) through the final guard.

        Returns the setpoint actually sent and ``perf_counter_ns()`` after sending.
        """
        v, changed = self.limits.guard(v_ned_mps)
        counters = self.state.counters
        if changed:
            counters.setpoints_guarded += 1
        boot_ms = int(self.state.now_s() * 1000) & 0xFFFFFFFF
        self.mav.set_position_target_local_ned_send(
            boot_ms, self.target_system, self.target_component, DIALECT.MAV_FRAME_LOCAL_NED,
            TYPE_MASK_VELOCITY_ONLY, 0.0, 0.0, 0.0, v[0], v[1], v[2], 0.0, 0.0, 0.0, 0.0, 0.0)
        counters.setpoints_sent += 1
        return v, time.perf_counter_ns()

    async def _heartbeat_loop(self) -> None:
        while True:
            self.mav.heartbeat_send(DIALECT.MAV_TYPE_ONBOARD_CONTROLLER, DIALECT.MAV_AUTOPILOT_INVALID, 0, 0,
                                    DIALECT.MAV_STATE_ACTIVE)
            await asyncio.sleep(1.0 / (self.heartbeat_hz * self.state.clock.speed))

    async def command(self, command: int, *params: float, timeout_s: float | None = None) -> int | None:
        """Send COMMAND_LONG and wait for its COMMAND_ACK; returns MAV_RESULT or None (no ACK)."""
        p = list(params) + [0.0] * (7 - len(params))
        timeout = self.command_timeout_s if timeout_s is None else timeout_s
        fut: asyncio.Future[int] = asyncio.get_running_loop().create_future()
        self._acks[command] = fut
        try:
            for attempt in range(self.command_retries):
                self.mav.command_long_send(self.target_system, self.target_component, command, attempt, *p)
                try:
                    return await asyncio.wait_for(asyncio.shield(fut), timeout)
                except TimeoutError:
                    continue
            return None
        finally:
            self._acks.pop(command, None)

    async def download_mission(self, timeout_s: float) -> list[MissionItem]:
        """The mission stored on the vehicle (``mission_protocol``), each try ``command_timeout_s``, each step
        ``command_retries`` tries, all within ``timeout_s`` wall s; MissionDownloadError names what failed."""
        if self._mission is not None:
            raise MissionDownloadError("mission download: one is running already")
        self._mission = MissionDownload(self.mav, (self.target_system, self.target_component),
                                        self.command_timeout_s, self.command_retries)
        try:
            return await self._mission.run(timeout_s)
        finally:
            self._mission = None

    # -- receiving ---------------------------------------------------------------------
    def _on_datagram(self, data: bytes, addr: tuple[str, int], rx_ns: int | None = None) -> None:
        """One UDP datagram that arrived at ``rx_ns`` (``perf_counter_ns``; None: now), parsed on its own; one that
        ends mid-frame is a truncated frame, counted as bad data."""
        self.state.counters.datagrams += 1
        reset_parser(self.mav)
        self._parse(data, addr, time.perf_counter_ns() if rx_ns is None else rx_ns)
        if self.mav.buf_len() > 0:
            self.state.counters.bad_data += 1

    def _on_bytes(self, data: bytes) -> None:
        self.state.counters.datagrams += 1
        self._parse(data, None, time.perf_counter_ns())

    def _parse(self, data: bytes, addr: tuple[str, int] | None, rx_ns: int) -> None:
        try:
            msgs = parse_bytes(self.mav, data)
        except DIALECT.MAVError as exc:
            self.state.counters.bad_data += 1
            log.debug("undecodable data: %s", exc)
            return
        for msg in msgs:
            self._dispatch(msg, addr, rx_ns)

    def _dispatch(self, msg: Any, addr: tuple[str, int] | None, rx_ns: int) -> None:
        kind = msg.get_type()
        counters = self.state.counters
        if kind == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if "CRC" in reason:
                counters.bad_crc += 1
            elif "signature" in reason:
                counters.bad_signature += 1
            else:
                counters.bad_data += 1
            return
        if kind.startswith("UNKNOWN"):
            counters.unknown_msgid += 1
            self._observe_unknown(msg, addr)
            return
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        if not self._locked.is_set():
            if kind == "HEARTBEAT" and (self._pinned is None or addr == self._pinned):
                self._try_lock(msg, src_sys, src_comp, addr)
            if not self._locked.is_set():
                if addr is not None and self._pinned is not None and addr != self._pinned:
                    counters.foreign_address += 1
                return
        if addr is not None and addr != self._vehicle_addr:
            self._from_elsewhere(msg, kind, src_sys, src_comp, addr)
            return
        if src_sys != self.target_system:
            counters.foreign_system += 1
            self._other_vehicle(msg, kind, src_sys, addr)
            return
        if src_comp != self.target_component:
            return
        counters.messages += 1
        self._seq.observe(msg.get_seq(), counters)
        try:
            handler = self._handlers[kind]
        except KeyError:
            handler = self._handlers[kind] = getattr(self, f"_on_{kind.lower()}", None)
        if handler is not None:
            handler(msg, rx_ns)

    def _observe_unknown(self, msg: Any, addr: tuple[str, int] | None) -> None:
        """A message id no dialect knows: counted as ``unknown_msgid`` (by the caller); when it is the locked
        vehicle's (address and ids, and its signature when signing), its sequence number still counts, so it
        leaves no gap that would read as lost. Its CRC cannot be checked without the id's CRC_EXTRA."""
        header = unknown_header(self.mav, msg)
        if not self._locked.is_set() or (addr is not None and addr != self._vehicle_addr):
            return
        if (header.srcSystem, header.srcComponent) != (self.target_system, self.target_component):
            return
        if self.mav.signing.secret_key is not None and not (
                header.incompat_flags & DIALECT.MAVLINK_IFLAG_SIGNED
                and self.mav.check_signature(msg.get_msgbuf(), header.srcSystem, header.srcComponent)):
            return
        self._seq.observe(header.seq, self.state.counters)

    def _from_elsewhere(self, msg: Any, kind: str, src_sys: int, src_comp: int, addr: tuple[str, int]) -> None:
        """A message from another address than the locked vehicle's, counted ``foreign_address``; a claimant of
        the vehicle (its ids, or an autopilot HEARTBEAT with its system id) also ``foreign_source`` and, unless
        the identity is certain, a source conflict."""
        counters = self.state.counters
        counters.foreign_address += 1
        claims = src_sys == self.target_system and (src_comp == self.target_component or (
            kind == "HEARTBEAT" and msg.type not in _NOT_VEHICLES and msg.autopilot != DIALECT.MAV_AUTOPILOT_INVALID))
        if not claims:
            self._other_vehicle(msg, kind, src_sys, addr)
            return
        counters.foreign_source += 1
        if not self._identity_certain and self._vehicle_addr is not None:
            self.state.note_second_source(src_sys, format_address(self._vehicle_addr), format_address(addr))
            self._identified.set()

    def _other_vehicle(self, msg: Any, kind: str, src_sys: int, addr: tuple[str, int] | None) -> None:
        """An autopilot HEARTBEAT of another system than the locked one, with ``target_system`` 0 (the first
        heard): a second vehicle on the link (:meth:`VehicleState.note_second_vehicle`). Decision: with a
        ``target_system`` set, or the identity certain (``vehicle_address``, signing), other systems are only
        counted (``foreign_system``): the user has said which vehicle is theirs."""
        if (kind != "HEARTBEAT" or self.want_system or self._identity_certain or msg.type in _NOT_VEHICLES
                or msg.autopilot == DIALECT.MAV_AUTOPILOT_INVALID):
            return
        here = self._vehicle_addr if self._vehicle_addr is not None else addr
        self.state.note_second_vehicle(
            (self.target_system, format_address(here) if here is not None else str(self.url)),
            (src_sys, format_address(addr) if addr is not None else str(self.url)))
        self._identified.set()

    def _try_lock(self, msg: Any, src_sys: int, src_comp: int, addr: tuple[str, int] | None) -> None:
        flavour = autopilot_from_heartbeat(msg.autopilot)
        if msg.type in _NOT_VEHICLES or msg.autopilot == DIALECT.MAV_AUTOPILOT_INVALID:
            return
        if self.want_system and src_sys != self.want_system:
            return
        if flavour is None and self._forced_autopilot is None:
            log.warning("system %d autopilot %d is neither PX4 nor ArduPilot; ignored", src_sys, msg.autopilot)
            return
        autopilot = self._forced_autopilot or flavour
        assert autopilot is not None
        self.state.autopilot = autopilot
        self.target_system, self.target_component = src_sys, src_comp
        self._vehicle_addr = addr
        if addr is not None and self.url.kind == "udpin":
            self._peer = addr
        log.info("vehicle: system %d component %d%s, %s", src_sys, src_comp,
                 f" at {addr[0]}:{addr[1]}" if addr is not None else "", autopilot.name)
        self._locked.set()

    def _on_heartbeat(self, msg: Any, rx_ns: int) -> None:
        self._locked_heartbeats += 1
        if self._locked_heartbeats >= 2:
            self._identified.set()
        self.state.on_heartbeat(int(msg.custom_mode), int(msg.base_mode))

    def _on_extended_sys_state(self, msg: Any, rx_ns: int) -> None:
        self.state.landed_state = int(msg.landed_state)

    def _on_statustext(self, msg: Any, rx_ns: int) -> None:
        text = msg.text.decode("utf-8", "replace") if isinstance(msg.text, bytes) else str(msg.text)
        self.state.on_statustext(text, int(msg.severity))

    def _on_command_ack(self, msg: Any, rx_ns: int) -> None:
        fut = self._acks.get(int(msg.command))
        if fut is not None and not fut.done() and msg.result != DIALECT.MAV_RESULT_IN_PROGRESS:
            fut.set_result(int(msg.result))

    def _on_mission_count(self, msg: Any, rx_ns: int) -> None:
        if self._mission is not None:
            self._mission.feed(msg)

    _on_mission_item_int = _on_mission_ack = _on_mission_count

    def _on_system_time(self, msg: Any, rx_ns: int) -> None:
        self.state.observe_time(msg.time_boot_ms / 1000.0)

    def _on_attitude(self, msg: Any, rx_ns: int) -> None:
        self.state.observe_time(msg.time_boot_ms / 1000.0)

    def _on_odometry(self, msg: Any, rx_ns: int) -> None:
        self.state.on_odometry_reset_counter(int(msg.reset_counter))

    def _on_home_position(self, msg: Any, rx_ns: int) -> None:
        self.state.on_home_position(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)

    def _on_gps_global_origin(self, msg: Any, rx_ns: int) -> None:
        self.state.on_gps_origin(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)

    def _on_global_position_int(self, msg: Any, rx_ns: int) -> None:
        self.state.on_global_position(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)

    def _on_local_position_ned(self, msg: Any, rx_ns: int) -> None:
        self.state.accept_position(Position(msg.time_boot_ms / 1000.0, (msg.x, msg.y, msg.z),
                                            (msg.vx, msg.vy, msg.vz), rx_ns))
