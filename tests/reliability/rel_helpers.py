"""Shared pieces of the reliability tests: frame encoders, the fuzz generator, an in-process flight.

Every datagram the fuzz sends is generated here from a seeded numpy generator, so a failure
replays with the same seed. Frames: MAVLink 2 (``common`` / ``ardupilotmega`` dialect).
"""

from __future__ import annotations

import asyncio
import math
import socket
import time
from collections.abc import Awaitable, Callable, Sequence
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from esaf2c_offboard.cli import make_link
from esaf2c_offboard.config import load_config
from esaf2c_offboard.flight import Flight
from esaf2c_offboard.link.autopilot import FLAVOURS
from esaf2c_offboard.link.mavlink import TYPE_MASK_VELOCITY_ONLY as VEL_ONLY
from esaf2c_offboard.link.wire import DIALECT, setup_signing
from esaf2c_offboard.report import FlightResult
from sim_bridge.autopilot.rules import MASK_VX, MASK_VY, MASK_VZ, MASK_X, MASK_Y, MASK_Z

#: SET_POSITION_TARGET_LOCAL_NED type_mask: position only, the velocity-only mask with the two swapped.
POS_ONLY = VEL_ONLY ^ (MASK_X | MASK_Y | MASK_Z | MASK_VX | MASK_VY | MASK_VZ)
ARM, SET_MODE = DIALECT.MAV_CMD_COMPONENT_ARM_DISARM, DIALECT.MAV_CMD_DO_SET_MODE
TAKEOFF, LAND = DIALECT.MAV_CMD_NAV_TAKEOFF, DIALECT.MAV_CMD_NAV_LAND
SET_INTERVAL, REQUEST_MESSAGE = DIALECT.MAV_CMD_SET_MESSAGE_INTERVAL, DIALECT.MAV_CMD_REQUEST_MESSAGE
REBOOT = DIALECT.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN
LOCAL_POSITION_NED = DIALECT.MAVLINK_MSG_ID_LOCAL_POSITION_NED
NAN, INF = math.nan, math.inf


def slow_enabled(config: Any) -> bool:
    """True for the long runs: ``--runslow`` or ``ESAF2C_RUNSLOW=1`` (tests/conftest.py)."""
    return bool(config.getoption("--runslow"))


class Encoder:
    """Encodes MAVLink 2 frames into a list instead of sending them (optionally signed)."""

    def __init__(self, system: int = 255, component: int = 190, key: bytes | None = None) -> None:
        self.out: list[bytes] = []
        self.mav = mavlink2.MAVLink(self, srcSystem=system, srcComponent=component)
        if key is not None:
            setup_signing(self.mav, key, link_id=7)

    def write(self, buf: bytes) -> None:
        """File-like sink of pymavlink's encoder."""
        self.out.append(bytes(buf))

    def frame(self, msg: Any) -> bytes:
        """One encoded frame of ``msg``."""
        self.mav.send(msg)
        return self.out.pop()


def vehicle_corpus(system: int = 1) -> list[bytes]:
    """Valid frames a vehicle sends (and the fuzz mutates), from system ``system`` component 1."""
    e = Encoder(system, 1)
    m = e.mav
    msgs = [
        m.heartbeat_encode(2, 12, 129, 6 << 16, 4),
        m.local_position_ned_encode(12_345, 0.7, 0.8, -1.0, 0.01, -0.02, 0.0),
        m.attitude_encode(12_345, 0.01, -0.02, 0.3, 0.0, 0.0, 0.0),
        m.command_ack_encode(176, 0),
        m.extended_sys_state_encode(0, 2),
        m.statustext_encode(4, b"Failsafe activated: no offboard setpoints"),
        m.sys_status_encode(1, 1, 1, 200, 16200, 500, 90, 0, 0, 0, 0, 0, 0),
        m.global_position_int_encode(12_345, 473977420, 85455940, 489000, 1000, 0, 0, 0, 0),
    ]
    return [e.frame(x) for x in msgs]


def command_corpus(system: int = 255, component: int = 190) -> list[bytes]:
    """Valid frames a ground station or companion sends to vehicle 1/1 (and the fuzz mutates)."""
    e = Encoder(system, component)
    m = e.mav
    msgs = [
        m.heartbeat_encode(6, 8, 0, 0, 4),
        m.set_position_target_local_ned_encode(0, 1, 1, 1, VEL_ONLY, 0, 0, 0, 0.1, 0.0, -0.1, 0, 0, 0, 0, 0),
        m.command_long_encode(1, 1, REQUEST_MESSAGE, 0, DIALECT.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0),
        m.command_long_encode(1, 1, SET_INTERVAL, 0, LOCAL_POSITION_NED, 20000, 0, 0, 0, 0, 0),
        m.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1),
        m.timesync_encode(0, 123),
        m.mission_request_list_encode(1, 1, 0),
    ]
    return [e.frame(x) for x in msgs]


def hostile_value_frames(system: int = 255, component: int = 190) -> list[bytes]:
    """Valid frames (good CRC) whose fields are NaN, infinite or absurd: each must be refused or clamped.

    None of them may change the vehicle's mode or arming: non-finite setpoints are rejected, absurd
    ones clamped, commands with absurd parameters denied.
    """
    e = Encoder(system, component)
    m = e.mav
    out = []
    for bad in (NAN, INF, -INF, 1e38, -1e38):
        out.append(m.set_position_target_local_ned_encode(0, 1, 1, 1, VEL_ONLY, 0, 0, 0, bad, 0, 0, 0, 0, 0, 0, 0))
        out.append(m.set_position_target_local_ned_encode(0, 1, 1, 1, VEL_ONLY, 0, 0, 0, 0, 0, bad, 0, 0, 0, 0, 0))
        out.append(m.set_position_target_local_ned_encode(0, 1, 1, 1, POS_ONLY, bad, bad, bad, 0, 0, 0, 0, 0, 0, 0, 0))
        out.append(m.command_long_encode(1, 1, ARM, 0, bad, 0, 0, 0, 0, 0, 0))
        out.append(m.command_long_encode(1, 1, SET_MODE, 0, 1, bad, 0, 0, 0, 0, 0))
        out.append(m.command_long_encode(1, 1, SET_INTERVAL, 0, LOCAL_POSITION_NED, bad, 0, 0, 0, 0, 0))
        out.append(m.command_long_encode(1, 1, REQUEST_MESSAGE, 0, bad, 0, 0, 0, 0, 0, 0))
        out.append(m.param_set_encode(1, 1, b"COM_OF_LOSS_T", bad, 9))
    for bad in (1e38, -1e38):
        out.append(m.command_long_encode(1, 1, TAKEOFF, 0, 0, 0, 0, 0, 0, 0, bad))
    out.append(m.set_position_target_local_ned_encode(0, 1, 1, 1, 0xFFFF, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    out.append(m.set_position_target_local_ned_encode(0, 1, 1, 77, VEL_ONLY, 0, 0, 0, 0.1, 0, 0, 0, 0, 0, 0, 0))
    out.append(m.command_long_encode(1, 1, 60_000, 0, NAN, NAN, NAN, NAN, NAN, NAN, NAN))
    out.append(m.command_long_encode(1, 1, REBOOT, 0, 1, 0, 0, 0, 0, 0, 0))     # reboot while armed: denied
    out.append(m.param_set_encode(1, 1, b"NO_SUCH_PARAM", 1.0, 9))
    return [e.frame(x) for x in out]


def hostile_telemetry_frames(system: int = 1) -> list[bytes]:
    """Valid-CRC LOCAL_POSITION_NED / ATTITUDE from ``system`` with NaN, infinite or absurd fields.

    Their time_boot_ms is 0, so a validator must refuse them for their values, never take their
    time as the vehicle's.
    """
    e = Encoder(system, 1)
    m = e.mav
    out = []
    for bad in (NAN, INF, -INF):
        out.append(m.local_position_ned_encode(0, bad, 0, -1, 0, 0, 0))
        out.append(m.local_position_ned_encode(0, 0, 0, -1, 0, 0, bad))
        out.append(m.attitude_encode(0, bad, bad, bad, bad, bad, bad))
    return [e.frame(x) for x in out]


class FuzzGenerator:
    """Seeded generator of hostile datagrams from a corpus of valid frames (numpy random bytes).

    Kinds, drawn uniformly: random bytes (1-280), a frame cut short, a frame with 1-4 bytes
    overwritten (bad CRC, bad header), a frame whose length byte lies, a frame with an unknown
    message id, a valid frame with NaN/inf/absurd fields (``hostile``), two frames glued with junk.
    """

    KINDS = ("random", "truncated", "mutated", "bad_length", "unknown_id", "hostile", "glued")

    def __init__(self, corpus: Sequence[bytes], hostile: Sequence[bytes], seed: int) -> None:
        self.corpus = [bytes(f) for f in corpus]
        self.hostile = [bytes(f) for f in hostile]
        self.rng = np.random.default_rng(seed)
        self.kinds: dict[str, int] = dict.fromkeys(self.KINDS, 0)

    def batch(self, n: int) -> list[bytes]:
        """``n`` datagrams."""
        rng = self.rng
        kinds = rng.integers(0, len(self.KINDS), n)
        picks = rng.integers(0, len(self.corpus), n)
        noise = rng.integers(0, 256, (n, 288), dtype=np.uint8)
        sizes = rng.integers(1, 281, n)
        out: list[bytes] = []
        for i in range(n):
            kind = self.KINDS[kinds[i]]
            self.kinds[kind] += 1
            f = self.corpus[picks[i]]
            if kind == "random":
                out.append(noise[i, : sizes[i]].tobytes())
            elif kind == "truncated":
                out.append(f[: 1 + int(sizes[i]) % (len(f) - 1)])
            elif kind == "mutated":
                b = bytearray(f)
                for j in range(1 + int(noise[i, 0]) % 4):
                    b[int(noise[i, 1 + 2 * j]) % len(b)] = int(noise[i, 2 + 2 * j])
                out.append(bytes(b))
            elif kind == "bad_length":
                b = bytearray(f)
                b[1] = (b[1] + 1 + int(noise[i, 0]) % 254) % 256
                out.append(bytes(b))
            elif kind == "unknown_id":
                b = bytearray(f)
                b[7], b[8], b[9] = 0xEE, 0xEE, 0x0E       # msgid 0x0EEEEE: no dialect knows it
                out.append(bytes(b))
            elif kind == "hostile":
                out.append(self.hostile[(int(noise[i, 0]) << 8 | int(noise[i, 1])) % len(self.hostile)])
            else:
                out.append(f + noise[i, : sizes[i] % 40].tobytes() + self.corpus[(picks[i] + 1) % len(self.corpus)])
        return out


def udp_socket_queue(port: int) -> tuple[int, int]:
    """(bytes waiting, datagrams dropped by the kernel) of the IPv4 UDP socket bound to ``port`` (Linux /proc)."""
    with open("/proc/net/udp", encoding="ascii") as fh:
        for line in fh.readlines()[1:]:
            f = line.split()
            if int(f[1].rsplit(":", 1)[1], 16) == port:
                return int(f[4].split(":")[1], 16), int(f[12])
    raise LookupError(f"no UDP socket on port {port}")


class Blaster:
    """Sends datagrams to one UDP address from its own socket on 127.0.0.1, in bursts."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sent = 0

    def send(self, datagrams: Sequence[bytes]) -> None:
        """Send each datagram once."""
        for d in datagrams:
            self.sock.sendto(d, self.target)
        self.sent += len(datagrams)

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()


def fly(sitl: Any, overrides: Sequence[str], scenario: Callable[[Flight], Awaitable[Any]] | None = None,
        timeout_s: float = 60.0) -> tuple[FlightResult, Flight, Any]:
    """Fly one flight of the app (in this process) against ``sitl``; returns (result, flight, scenario's value)."""
    cfg = load_config(None, [f'link.url="{sitl.url}"', 'log.dir=""', "link.connect_timeout_s=5.0", *overrides])

    async def main() -> tuple[FlightResult, Flight, Any]:
        link = make_link(cfg)
        flight = Flight(cfg, link)
        side = asyncio.create_task(scenario(flight)) if scenario else None
        try:
            result = await asyncio.wait_for(flight.run(), timeout_s)
        finally:
            await link.close()
        value = None
        if side is not None:
            if not side.done():
                side.cancel()
            await asyncio.wait([side], timeout=1.0)
            if not side.cancelled():
                if side.exception() is not None:
                    raise side.exception()  # type: ignore[misc]
                value = side.result()
        return result, flight, value

    return asyncio.run(main())


async def until(pred: Callable[[], bool], timeout_s: float = 20.0, what: str = "condition") -> None:
    """Wait (wall-bounded, polling every 5 ms) until ``pred()``; TimeoutError naming ``what``."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return
        await asyncio.sleep(0.005)
    raise TimeoutError(f"{what} not reached within {timeout_s} s")


class LoopLag:
    """The longest wall-clock gap (s) between the wake-ups of a task that sleeps ``poll_s`` in the running loop.

    A stall of the loop (the process descheduled on a loaded machine, the GIL held by the SITL's thread)
    delays every task of the loop alike, so ``max_s`` bounds how late any of them woke since :meth:`start`.
    """

    def __init__(self, poll_s: float = 0.005) -> None:
        self.poll_s = poll_s
        self.max_s = 0.0
        self._task: asyncio.Task[None] | None = None

    def start(self) -> None:
        """Start measuring (from inside the loop)."""
        self._task = asyncio.get_running_loop().create_task(self._watch())

    def stop(self) -> float:
        """Stop measuring; the longest gap seen, s."""
        if self._task is not None:
            self._task.cancel()
        return self.max_s

    async def _watch(self) -> None:
        last = time.monotonic()
        while True:
            await asyncio.sleep(self.poll_s)
            now = time.monotonic()
            self.max_s = max(self.max_s, now - last)
            last = now


async def until_mission_time(flight: Flight, t_s: float, timeout_s: float = 20.0) -> None:
    """Wait until the flight's mission clock reaches ``t_s`` (vehicle seconds)."""
    def reached() -> bool:
        p, pl = flight.vehicle.position, flight.pipeline
        t0 = pl.t0_s if pl is not None and pl.track is flight.mission else None   # past the take-off
        return t0 is not None and p is not None and p.t_s - t0 >= t_s
    await until(reached, timeout_s, f"mission time {t_s} s")


def mode_command(sitl: Any, mode: str, system: int = 255, key: bytes | None = None) -> bytes:
    """A DO_SET_MODE frame for ``mode`` in the SITL's flavour, from ``system`` (a pilot's GCS)."""
    e = Encoder(system, 190, key)
    return e.frame(e.mav.command_long_encode(1, 1, SET_MODE, 0,
                                             *FLAVOURS[sitl.config.autopilot].mode_params(mode), 0, 0, 0, 0))


def arm_command(system: int = 255, key: bytes | None = None) -> bytes:
    """A COMPONENT_ARM_DISARM (arm) frame for vehicle 1/1, from ``system`` (a pilot's GCS)."""
    e = Encoder(system, 190, key)
    return e.frame(e.mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))


def send_to_vehicle(sitl: Any, *frames: bytes) -> None:
    """Send frames to the SITL's offboard port from a fresh socket (another user of the same port)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for f in frames:
            s.sendto(f, sitl.vehicle_address)
