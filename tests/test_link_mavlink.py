"""The pymavlink link over real UDP/TCP on 127.0.0.1 against a pymavlink peer written here."""

from __future__ import annotations

import asyncio
import math

import pytest

from esaf2c_offboard.control.limits import VelocityLimits
from esaf2c_offboard.link import VehicleLink
from esaf2c_offboard.link.autopilot import ARDUPILOT, PX4
from esaf2c_offboard.link.mavlink import MavlinkLink
from esaf2c_offboard.link.wire import DIALECT, parse_bytes, setup_signing

PX4_OFFBOARD = PX4.custom_mode("OFFBOARD")


class _Buf:
    def __init__(self) -> None:
        self.data = b""

    def write(self, b: bytes) -> None:
        self.data = b


class Peer(asyncio.DatagramProtocol):
    """A vehicle-side MAVLink endpoint: encodes with its own system id, decodes what the app sends."""

    def __init__(self, system: int = 1, autopilot: int = DIALECT.MAV_AUTOPILOT_PX4, key: bytes | None = None) -> None:
        self.buf = _Buf()
        self.mav = DIALECT.MAVLink(self.buf, srcSystem=system, srcComponent=1)
        self.rx = DIALECT.MAVLink(None, 0, 0)
        self.rx.robust_parsing = True
        if key is not None:
            for m in (self.mav, self.rx):
                setup_signing(m, key, sign_outgoing=m is self.mav)
        self.autopilot = autopilot
        self.received: list = []
        self.transport: asyncio.DatagramTransport | None = None
        self.target: tuple[str, int] | None = None
        self.auto_ack = True

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        for m in self.rx.parse_buffer(data) or []:
            self.received.append(m)
            if m.get_type() == "COMMAND_LONG" and self.auto_ack:
                self.send(self.mav.command_ack_encode(m.command, DIALECT.MAV_RESULT_ACCEPTED))

    def encode(self, msg) -> bytes:
        self.mav.send(msg)
        return self.buf.data

    def send(self, msg, system: int | None = None) -> None:
        if system is not None:
            self.mav.srcSystem = system
        data = self.encode(msg)
        self.mav.srcSystem = self._system
        self.raw(data)

    def raw(self, data: bytes) -> None:
        assert self.transport is not None and self.target is not None
        self.transport.sendto(data, self.target)

    @property
    def _system(self) -> int:
        return self.rx_system

    def heartbeat(self, custom_mode: int = PX4_OFFBOARD, base_mode: int = 1) -> DIALECT.MAVLink_message:
        return self.mav.heartbeat_encode(DIALECT.MAV_TYPE_QUADROTOR, self.autopilot, base_mode, custom_mode,
                                     DIALECT.MAV_STATE_ACTIVE)

    def position(self, t_ms: int, pos=(0.0, 0.0, -1.0), vel=(0.0, 0.0, 0.0)) -> DIALECT.MAVLink_message:
        return self.mav.local_position_ned_encode(t_ms, *pos, *vel)

    def track(self, t_ms: int, pos=(0.0, 0.0, -1.0), n: int = 3) -> list:
        """``n`` positions 10 ms apart ending at ``t_ms``: a track the link believes (it confirms 3 by default)."""
        return [self.position(t_ms - 10 * (n - 1 - i), pos) for i in range(n)]

    def of_type(self, kind: str) -> list:
        return [m for m in self.received if m.get_type() == kind]


async def _pair(peer: Peer, **link_kwargs) -> MavlinkLink:
    loop = asyncio.get_running_loop()
    peer.rx_system = peer.mav.srcSystem
    await loop.create_datagram_endpoint(lambda: peer, local_addr=("127.0.0.1", 0))
    link = MavlinkLink("udpin://127.0.0.1:0", **link_kwargs)
    await link.open()
    peer.target = ("127.0.0.1", link.local_port)
    return link


async def _settle(pred, timeout_s: float = 2.0) -> bool:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while loop.time() < end:
        if pred():
            return True
        await asyncio.sleep(0.002)
    return pred()


async def _locked(peer: Peer, **kw) -> MavlinkLink:
    """A link locked to ``peer``: two HEARTBEATs, so the identity window ends on the second."""
    link = await _pair(peer, **kw)
    peer.send(peer.heartbeat())
    peer.send(peer.heartbeat())
    await link.connect(2.0)
    return link


def test_both_backends_are_what_the_flight_and_the_cli_need():
    from esaf2c_offboard.link.mavsdk_link import MavsdkLink

    for link in (MavlinkLink("udpin://127.0.0.1:0"), MavsdkLink("udpin://127.0.0.1:14599")):  # neither opened
        assert isinstance(link, VehicleLink)


def test_link_identifies_px4_and_its_system_and_answers_the_source_address():
    async def go():
        peer = Peer(system=7)
        link = await _pair(peer, heartbeat_hz=50.0)
        peer.send(peer.heartbeat())
        autopilot = await link.connect(2.0)
        assert autopilot is PX4 and link.target_system == 7 and link.target_component == 1
        assert link.state.mode == "OFFBOARD"
        assert await _settle(lambda: len(peer.of_type("HEARTBEAT")) >= 3)
        hb = peer.of_type("HEARTBEAT")[0]
        assert hb.type == DIALECT.MAV_TYPE_ONBOARD_CONTROLLER and hb.autopilot == DIALECT.MAV_AUTOPILOT_INVALID
        assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 191
        await link.close()

    asyncio.run(go())


def test_link_identifies_ardupilot_from_its_heartbeat():
    async def go():
        peer = Peer(system=1, autopilot=DIALECT.MAV_AUTOPILOT_ARDUPILOTMEGA)
        link = await _pair(peer)
        peer.send(peer.heartbeat(custom_mode=4))
        assert await link.connect(2.0) is ARDUPILOT
        assert link.state.mode == "GUIDED"
        await link.close()

    asyncio.run(go())


def test_heartbeat_rate_follows_the_configured_hz():
    async def go():
        peer = Peer()
        link = await _locked(peer, heartbeat_hz=20.0)
        n0 = len(peer.of_type("HEARTBEAT"))
        await asyncio.sleep(0.5)
        n = len(peer.of_type("HEARTBEAT")) - n0
        await link.close()
        return n

    n = asyncio.run(go())
    assert 7 <= n <= 12  # 20 Hz for 0.5 s


def test_gcs_heartbeats_do_not_lock_and_other_systems_are_ignored_and_counted():
    async def go():
        peer = Peer(system=1)
        link = await _pair(peer)
        gcs = peer.mav.heartbeat_encode(DIALECT.MAV_TYPE_GCS, DIALECT.MAV_AUTOPILOT_INVALID, 0, 0,
                                        DIALECT.MAV_STATE_ACTIVE)
        peer.send(gcs, system=255)
        await asyncio.sleep(0.05)
        assert link.state.autopilot is None
        peer.send(peer.heartbeat())
        await link.connect(2.0)
        peer.send(peer.position(1000, pos=(5.0, 5.0, -5.0)), system=2)
        peer.send(peer.heartbeat(custom_mode=PX4.custom_mode("LAND")), system=2)
        for m in peer.track(1010, pos=(0.1, 0.2, -1.0)):
            peer.send(m)
        assert await _settle(lambda: link.state.position is not None)
        assert link.state.position.pos_ned_m == pytest.approx((0.1, 0.2, -1.0))
        assert link.state.counters.foreign_system == 2
        assert link.state.mode == "OFFBOARD"
        await link.close()

    asyncio.run(go())


def test_garbage_datagram_does_not_swallow_the_next_valid_one_and_bad_crc_is_counted():
    async def go():
        peer = Peer()
        link = await _locked(peer)
        *before, last = [peer.encode(m) for m in peer.track(2000, pos=(0.3, 0.0, -1.0))]
        for frame in before:
            peer.raw(frame)
        peer.raw(b"\xfd\x40" + b"\x00" * 5)  # a v2 start byte announcing 64 bytes that never come
        peer.raw(last)
        assert await _settle(lambda: link.state.position is not None)
        corrupt = bytearray(peer.encode(peer.position(2010, pos=(0.4, 0.0, -1.0))))
        corrupt[-1] ^= 0xFF
        peer.raw(bytes(corrupt))
        peer.raw(peer.encode(peer.position(2020, pos=(0.5, 0.0, -1.0))))
        assert await _settle(lambda: link.state.position.t_s == pytest.approx(2.02))
        assert link.state.counters.bad_crc == 1
        assert link.state.position.pos_ned_m[0] == pytest.approx(0.5)
        await link.close()

    asyncio.run(go())


def test_parse_bytes_gives_what_pymavlinks_parse_buffer_gives():
    """One frame, two, a frame with junk or a truncated frame after it, junk before one, nothing: the same
    messages (type, fields) and the same bytes left in the parser as pymavlink's own ``parse_buffer``."""
    tx = DIALECT.MAVLink(None, srcSystem=1, srcComponent=1)
    pos = bytes(DIALECT.MAVLink_local_position_ned_message(10, 1.0, 2.0, 3.0, 0.1, 0.2, 0.3).pack(tx))
    hb = bytes(DIALECT.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3).pack(tx))
    cases = [pos, pos + hb, pos + b"\x00\x01junk", pos + hb[:7], b"junk" + pos, b"", hb + pos + hb]
    for data in cases:
        ours, theirs = (DIALECT.MAVLink(None) for _ in range(2))
        ours.robust_parsing = theirs.robust_parsing = True
        got = parse_bytes(ours, data)
        want = theirs.parse_buffer(data) or []
        assert [(m.get_type(), m.to_dict()) for m in got] == [(m.get_type(), m.to_dict()) for m in want], data
        assert ours.buf_len() == theirs.buf_len()
    assert [m.get_type() for m in parse_bytes(DIALECT.MAVLink(None), hb + pos + hb)] == [
        "HEARTBEAT", "LOCAL_POSITION_NED", "HEARTBEAT"]


def test_lost_duplicate_and_reordered_packets_are_counted():
    async def go():
        peer = Peer()
        link = await _locked(peer)
        frames = [peer.encode(peer.position(3000 + 10 * i, pos=(0.01 * i, 0.0, -1.0))) for i in range(8)]
        for i in (0, 1, 4, 4, 3, 5, 6, 7):  # 2 skipped at 4, one duplicate, 3 late: 1 lost, 1 reordered
            peer.raw(frames[i])
        await _settle(lambda: link.state.counters.messages >= 9)
        c = link.state.counters
        await link.close()
        return c

    c = asyncio.run(go())
    assert (c.lost, c.duplicates, c.reordered) == (1, 1, 1)


def test_nonfinite_jumping_and_backwards_positions_are_rejected_and_counted():
    async def go():
        peer = Peer()
        link = await _locked(peer, max_jump_m=1.0)
        for m in peer.track(4000, pos=(0.0, 0.0, -1.0)):
            peer.send(m)
        peer.send(peer.position(4010, pos=(math.nan, 0.0, -1.0)))
        peer.send(peer.position(4020, vel=(math.inf, 0.0, 0.0)))
        peer.send(peer.position(4030, pos=(2.0, 0.0, -1.0)))
        peer.send(peer.position(3990, pos=(0.0, 0.0, -1.0)))
        peer.send(peer.position(4050, pos=(0.1, 0.0, -1.0)))
        assert await _settle(lambda: link.state.position is not None and link.state.position.t_s == pytest.approx(4.05))
        c = link.state.counters
        await link.close()
        return c

    c = asyncio.run(go())
    assert (c.rejected_nonfinite, c.rejected_jump, c.rejected_backwards) == (2, 1, 1)


def test_vehicle_restart_is_noticed_when_time_boot_goes_back_to_zero():
    async def go():
        peer = Peer()
        link = await _locked(peer)
        for m in peer.track(60_010) + peer.track(170, pos=(0.0, 0.0, 0.0)):  # a reboot: believed once confirmed
            peer.send(m)
        assert await _settle(lambda: link.state.restarts == 1)
        assert link.state.position.t_s == pytest.approx(0.17)
        await link.close()

    asyncio.run(go())


def test_every_setpoint_on_the_wire_is_finite_limited_and_velocity_only():
    async def go():
        peer = Peer()
        link = await _locked(peer, limits=VelocityLimits(1.0, 0.8, 0.5))
        for v in ((math.nan, 0.2, 0.1), (5.0, -5.0, -5.0), (0.1, 0.2, 9.0), (0.3, -0.4, 0.2)):
            link.send_velocity_ned(v)
        assert await _settle(lambda: len(peer.of_type("SET_POSITION_TARGET_LOCAL_NED")) == 4)
        got = [(m.vx, m.vy, m.vz) for m in peer.of_type("SET_POSITION_TARGET_LOCAL_NED")]
        masks = {m.type_mask for m in peer.of_type("SET_POSITION_TARGET_LOCAL_NED")}
        frames = {m.coordinate_frame for m in peer.of_type("SET_POSITION_TARGET_LOCAL_NED")}
        guarded = link.state.counters.setpoints_guarded
        await link.close()
        return got, masks, frames, guarded

    got, masks, frames, guarded = asyncio.run(go())
    assert got[0] == pytest.approx((0.0, 0.2, 0.1))
    assert got[1] == pytest.approx((math.sqrt(0.5), -math.sqrt(0.5), -0.8))  # the horizontal norm, direction kept
    assert got[2] == pytest.approx((0.1, 0.2, 0.5))
    assert got[3] == pytest.approx((0.3, -0.4, 0.2))
    (mask,) = masks
    ignored = {e.name.removeprefix("POSITION_TARGET_TYPEMASK_")
               for bit, e in DIALECT.enums["POSITION_TARGET_TYPEMASK"].items() if mask & bit and bit & (bit - 1) == 0}
    assert ignored == {"X_IGNORE", "Y_IGNORE", "Z_IGNORE", "AX_IGNORE", "AY_IGNORE", "AZ_IGNORE", "YAW_IGNORE",
                       "YAW_RATE_IGNORE"}  # velocity only, yaw held
    assert frames == {DIALECT.MAV_FRAME_LOCAL_NED} and guarded == 3


def test_set_mode_sends_do_set_mode_with_the_flavours_numbers_and_reads_the_ack():
    async def go():
        peer = Peer()
        link = await _locked(peer)
        ok = await link.commands.set_mode("HOLD")
        peer.auto_ack = False
        link.command_retries, link.command_timeout_s = 2, 0.05
        no_ack = await link.commands.arm()
        cmds = peer.of_type("COMMAND_LONG")
        await link.close()
        return ok, no_ack, cmds

    ok, no_ack, cmds = asyncio.run(go())
    assert ok is True and no_ack is False
    mode = cmds[0]
    assert mode.command == DIALECT.MAV_CMD_DO_SET_MODE and mode.param1 == DIALECT.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert (mode.param2, mode.param3) == (4, 3)  # PX4's HOLD: main mode AUTO, sub mode LOITER
    arms = [c for c in cmds if c.command == DIALECT.MAV_CMD_COMPONENT_ARM_DISARM]
    assert len(arms) == 2 and [c.confirmation for c in arms] == [0, 1]


def test_signed_link_signs_what_it_sends_and_rejects_unsigned_packets():
    key = bytes(range(32))

    async def go():
        peer = Peer(key=key)
        link = await _pair(peer, signing_key=key)
        peer.send(peer.heartbeat())
        await link.connect(2.0)
        unsigned = DIALECT.MAVLink(_Buf(), srcSystem=1, srcComponent=1)
        unsigned.send(unsigned.local_position_ned_encode(5000, 9.0, 0.0, -1.0, 0, 0, 0))
        peer.raw(unsigned.file.data)
        for m in peer.track(5010, pos=(0.2, 0.0, -1.0)):
            peer.send(m)
        link.send_velocity_ned((0.1, 0.0, 0.0))
        assert await _settle(lambda: peer.of_type("SET_POSITION_TARGET_LOCAL_NED") and link.state.position is not None)
        sp = peer.of_type("SET_POSITION_TARGET_LOCAL_NED")[0]
        pos, bad = link.state.position, link.state.counters.bad_signature
        await link.close()
        return sp, pos, bad, peer.rx.signing.goodsig_count

    sp, pos, bad, good = asyncio.run(go())
    assert sp.vx == pytest.approx(0.1) and good >= 1
    assert pos.pos_ned_m[0] == pytest.approx(0.2) and bad == 1


def test_tcp_link_reads_a_byte_stream_split_anywhere():
    async def go():
        peer = Peer()
        sent: list[bytes] = []

        async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            data = b"".join(peer.encode(m) for m in [peer.heartbeat(), *peer.track(7000, pos=(0.7, 0.8, -1.0))])
            writer.write(data[:5])
            await writer.drain()
            await asyncio.sleep(0.01)
            writer.write(data[5:])
            await writer.drain()
            sent.append(await reader.read(1024))
            await asyncio.sleep(0.2)
            writer.close()

        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        link = MavlinkLink(f"tcp://127.0.0.1:{port}", heartbeat_hz=50.0)
        assert await link.connect(2.0) is PX4
        assert await _settle(lambda: link.state.position is not None and bool(sent))
        await link.close()
        server.close()
        return link.state.position, sent[0]

    pos, sent = asyncio.run(go())
    assert pos.pos_ned_m == pytest.approx((0.7, 0.8, -1.0))
    rx = DIALECT.MAVLink(None)
    assert any(m.get_type() == "HEARTBEAT" for m in rx.parse_buffer(sent) or [])


def test_serial_link_reads_and_writes_a_uart_here_a_pty():
    import os
    import tty

    async def go():
        master, slave = os.openpty()
        tty.setraw(slave)
        peer = Peer()
        link = MavlinkLink(f"serial://{os.ttyname(slave)}:921600", heartbeat_hz=50.0)
        await link.open()
        os.write(master, b"".join(peer.encode(m) for m in [peer.heartbeat(), *peer.track(8000, pos=(0.1, 0.2, -0.3))]))
        assert await link.connect(2.0) is PX4
        assert await _settle(lambda: link.state.position is not None)
        await asyncio.sleep(0.1)
        out = os.read(master, 4096)
        pos = link.state.position
        await link.close()
        os.close(master)
        os.close(slave)
        return pos, out

    pos, out = asyncio.run(go())
    assert pos.pos_ned_m == pytest.approx((0.1, 0.2, -0.3))
    rx = DIALECT.MAVLink(None)
    assert any(m.get_type() == "HEARTBEAT" for m in rx.parse_buffer(out) or [])


def test_the_vehicles_ids_from_another_udp_port_are_dropped_and_counted_as_foreign_source():
    async def go():
        peer = Peer(system=1)
        link = await _locked(peer)
        forger = Peer(system=1)                              # same ids, its own socket: another port
        forger.rx_system = 1
        await asyncio.get_running_loop().create_datagram_endpoint(lambda: forger, local_addr=("127.0.0.1", 0))
        forger.target = peer.target
        for m in peer.track(1000, pos=(0.1, 0.0, -1.0)):
            peer.send(m)
        forged = [forger.heartbeat(custom_mode=PX4.custom_mode("LAND")), *forger.track(1100, pos=(50.0, -50.0, -80.0)),
                  forger.position(1200, pos=(math.nan, 0.0, -1.0)), *forger.track(20, pos=(0.0, 0.0, 0.0))]
        for m in forged:
            forger.send(m)
        peer.send(peer.position(1010, pos=(0.11, 0.0, -1.0)))
        assert await _settle(lambda: link.state.position is not None and link.state.position.t_s == pytest.approx(1.01))
        await asyncio.sleep(0.05)
        c, state = link.state.counters, link.state
        await link.close()
        return c, state, len(forged)

    c, state, n = asyncio.run(go())
    assert c.foreign_source == c.foreign_address == n and c.foreign_system == 0
    assert "127.0.0.1" in state.source_conflict and "link.vehicle_address" in state.source_conflict
    assert state.mode == "OFFBOARD" and state.restarts == 0 and state.position.pos_ned_m[0] == pytest.approx(0.11)
    assert (c.rejected_nonfinite, c.rejected_jump, c.rejected_backwards, c.lost) == (0, 0, 0, 0)


class _UnknownId(DIALECT.MAVLink_message):
    """A frame with a message id no pymavlink dialect knows, packed by pymavlink's own framing. Its CRC is made
    with a CRC_EXTRA of our choosing (the real one is unknown here too): the receiver cannot check it anyway."""

    def __init__(self, msg_id: int, payload: bytes) -> None:
        super().__init__(msg_id, f"UNKNOWN_{msg_id}")
        self._body = payload

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        return self._pack(mav, 0x5A, self._body, force_mavlink1=force_mavlink1)


def test_px4_development_and_unknown_message_ids_count_as_unknown_not_as_bad_data_or_lost():
    px4_ids = (8, 380, 410, 411)  # sent by PX4, in no pymavlink dialect

    async def go():
        peer = Peer()
        link = await _locked(peer)
        unknown = 0
        for i in range(5):
            for msg_id in px4_ids:
                peer.send(_UnknownId(msg_id, bytes(range(1, 21))))
                unknown += 1
            peer.send(peer.mav.current_mode_encode(0, PX4_OFFBOARD, PX4_OFFBOARD))  # 436: development dialect
            peer.send(peer.position(1000 + 10 * i))
        assert await _settle(lambda: link.state.counters.datagrams >= 1 + 6 * 5)
        c = link.state.counters
        await link.close()
        return c, unknown

    c, unknown = asyncio.run(go())
    assert c.unknown_msgid == unknown == 20
    assert (c.bad_data, c.bad_crc, c.lost, c.duplicates, c.reordered) == (0, 0, 0, 0, 0)
    assert c.messages == 2 + 2 * 5  # two HEARTBEATs, then CURRENT_MODE and LOCAL_POSITION_NED decoded
