"""pytest plugin (entry point ``pytest11``): fixtures that start a SITL vehicle on a free port.

``sitl_vehicle`` is a factory: ``sitl = sitl_vehicle(autopilot="px4", speed=10.0)`` starts a
vehicle in its own thread, bound to a free port on 127.0.0.1 and streaming to another free
port that the client listens on (``sitl.url``, e.g. ``udpin://127.0.0.1:PORT``), and returns a
:class:`~sim_bridge.sitl.handle.SitlHandle`. Every vehicle the test started is stopped at teardown.
``sitl_swarm`` is its swarm form: ``swarm = sitl_swarm(3, speed=10.0)`` starts one swarm SITL of 3
vehicles (system ids 1..3, homes on the spawn grid), each streaming to its own free port
(``swarm.urls``), and returns a :class:`SwarmHandle`.
"""

from __future__ import annotations

import itertools
import os
import socket
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:
    from sim_bridge.sitl.config import SitlConfig
    from sim_bridge.sitl.faults import LinkFaults
    from sim_bridge.sitl.handle import SitlHandle
    from sim_bridge.world.environment import EnvironmentConfig
    from sim_bridge.world.params import VehicleParams

# the SITL (plant, numpy, scipy, pymavlink dialects) is imported when a fixture is first used, not
# when pytest loads the plugin, so test sessions that never fly pay nothing.


#: the ports :func:`free_udp_port` hands out: a band of ``PORT_BAND`` per pytest-xdist worker from ``PORT_BASE``,
#: below Linux's ephemeral range (32768-60999), so no port the OS picks for a ``bind(0)`` falls in one
PORT_BASE, PORT_BAND = 20000, 1000
_turn = itertools.count()


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port on ``host`` that nothing is bound to right now, from this test process's own band.

    Decision: not the OS's ``bind(0)`` port: two xdist workers asking at once could both be given a port the OS
    had just taken back, and a test's client then heard another test's SITL (two datagrams too many, once in a
    busy run). Each worker (``PYTEST_XDIST_WORKER`` ``gwN``; none: band 0) takes its ports in turn from a band
    of its own, skipping any that is bound."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    band = int(worker[2:]) % 12 if worker[2:].isdigit() else 0
    first = PORT_BASE + band * PORT_BAND
    for _ in range(PORT_BAND):
        port = first + next(_turn) % PORT_BAND
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
        return port
    raise OSError(f"no free UDP port in {first}-{first + PORT_BAND - 1} on {host}")


def make_sitl_config(autopilot: str = "px4", speed: float = 10.0, lockstep: bool = False, seed: int = 0,
                     pace: str = "app", env: str | EnvironmentConfig = "", vehicle: str | VehicleParams = "",
                     faults: LinkFaults | None = None,
                     signing_key: bytes | None = None, rules: dict[str, Any] | None = None,
                     **overrides: Any) -> SitlConfig:
    """A SITL config on free 127.0.0.1 ports; ``env``/``vehicle`` are TOML paths or config objects,
    ``rules`` overrides autopilot timings (e.g. prearm_delay_s). ``pace`` is "app" (``SitlConfig.pace``): a test's
    flight does not depend on the machine's load; a test client that sends no setpoint sees the wall-clock pace."""
    from sim_bridge.autopilot.rules import VehicleRules
    from sim_bridge.sitl.config import SitlConfig
    from sim_bridge.sitl.faults import LinkFaults

    cfg = SitlConfig(autopilot=autopilot, bind_host="127.0.0.1", local_port=0, remote_host="127.0.0.1",
                     remote_port=free_udp_port(), gcs_local_port=0, gcs_remote_port=free_udp_port(),
                     speed=speed, lockstep=lockstep, pace=pace, seed=seed, environment=env, vehicle=vehicle,
                     faults=faults or LinkFaults(), signing_key=signing_key)
    rules_of_flavour: dict[str, Any] = {autopilot: VehicleRules.for_autopilot(autopilot, **(rules or {}))}
    return replace(cfg, **rules_of_flavour, **overrides)


@pytest.fixture
def sitl_vehicle() -> Iterator[Callable[..., SitlHandle]]:
    """Factory fixture: ``sitl_vehicle(autopilot=, speed=, lockstep=, seed=, env=, faults=, rules=, ...)`` -> handle."""
    handles: list[SitlHandle] = []

    from sim_bridge.sitl.handle import SitlHandle

    def start(**kwargs: Any) -> SitlHandle:
        handle = SitlHandle(make_sitl_config(**kwargs)).start()
        handles.append(handle)
        return handle

    yield start
    for handle in handles:
        handle.stop()


class SwarmHandle:
    """What :func:`sitl_swarm` returns: the running :class:`~sim_bridge.sitl.handle.SitlHandle` of a swarm SITL."""

    def __init__(self, handle: SitlHandle, urls: list[str]) -> None:
        self.handle = handle
        self.urls = urls

    def state(self, i: int) -> Any:
        """Vehicle ``i``'s :class:`~sim_bridge.sitl.server.SitlSnapshot` (its local NED frame)."""
        def vehicle_state(swarm: Any) -> Any:   # the handle holds a SwarmSitl, whose state takes the vehicle
            return swarm.state(i)
        return self.handle.call(vehicle_state)

    def call(self, fn: Callable[[Any], Any]) -> Any:
        """Run ``fn(swarm_sitl)`` in the SITL's thread (see :meth:`SitlHandle.call`)."""
        return self.handle.call(fn)


@pytest.fixture
def sitl_swarm() -> Iterator[Callable[..., SwarmHandle]]:
    """Factory fixture: ``sitl_swarm(n, spacing_m=4.0, autopilot=, speed=, ...)`` -> :class:`SwarmHandle`."""
    handles: list[SitlHandle] = []

    from sim_bridge.sitl.handle import SitlHandle
    from sim_bridge.sitl.swarm import SwarmSitl, instance_config, spawn_points

    def start(n: int, spacing_m: float = 4.0, **kwargs: Any) -> SwarmHandle:
        base = make_sitl_config(**kwargs)
        base = replace(base, swarm=replace(base.swarm, vehicles=n, spacing_m=spacing_m))
        configs = [replace(instance_config(base, i, p), remote_port=free_udp_port(), gcs_remote_port=free_udp_port())
                   for i, p in enumerate(spawn_points(n, spacing_m, base.swarm.columns))]
        handle = SitlHandle(base, lambda cfg: SwarmSitl(cfg, configs)).start()
        handles.append(handle)
        return SwarmHandle(handle, [f"udpin://{c.remote_host}:{c.remote_port}" for c in configs])

    yield start
    for handle in handles:
        handle.stop()


class MavlinkClient:
    """A plain pymavlink client on a UDP socket where a SITL sends (system 255, component 190).

    ``gcs=True`` uses the SITL's ground-station link instead of the offboard link.

    Each datagram is parsed on its own. With a lockstep SITL, :meth:`wait` steps the sim while it
    waits, so tests never sleep to let sim time pass.
    """

    def __init__(self, handle: SitlHandle, source_system: int = 255, source_component: int = 190,
                 signing_key: bytes | None = None, gcs: bool = False) -> None:
        from esaf2c_offboard.link.wire import setup_signing
        from sim_bridge.sitl.endpoint import dialect_for

        self.handle = handle
        self.dialect = dialect_for(handle.config.autopilot)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        cfg = handle.config
        self.sock.bind((cfg.remote_host, cfg.gcs_remote_port if gcs else cfg.remote_port))
        self.target = (cfg.bind_host, handle.ports[1]) if gcs else handle.vehicle_address
        self.mav = self.dialect.MAVLink(self, srcSystem=source_system, srcComponent=source_component)
        self.parser = self.dialect.MAVLink(None)
        self.parser.robust_parsing = True
        self._pending: deque[Any] = deque()
        if signing_key is not None:
            setup_signing(self.mav, signing_key)
            setup_signing(self.parser, signing_key, sign_outgoing=False)

    def write(self, buf: bytes) -> None:
        """File-like sink of :attr:`mav`: send one frame to the vehicle."""
        self.sock.sendto(bytes(buf), self.target)

    def send_raw(self, data: bytes) -> None:
        """Send a datagram as is (garbage, truncated frames, ...)."""
        self.sock.sendto(data, self.target)

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()

    def recv(self, timeout_s: float = 0.0) -> list[Any]:
        """Every message not yet consumed, and those arriving within ``timeout_s`` wall seconds (0: what is queued)."""
        from esaf2c_offboard.link.wire import parse_datagram

        out: list[Any] = list(self._pending)
        self._pending.clear()
        self.sock.settimeout(max(timeout_s, 0.0))
        while True:
            try:
                data = self.sock.recv(65535)
            except (BlockingIOError, TimeoutError):
                return out
            out.extend(m for m in parse_datagram(self.parser, data)[0] if m.get_type() != "BAD_DATA")
            self.sock.settimeout(0.0)

    def wait(self, kind: str, timeout_s: float = 5.0, cond: Callable[[Any], bool] | None = None) -> Any:
        """The next message of type ``kind`` (matching ``cond``); TimeoutError after ``timeout_s`` wall s."""
        end = time.monotonic() + timeout_s
        lockstep = self.handle.config.lockstep
        first = True
        while time.monotonic() < end:
            # lockstep: give a reply that needs no sim time (an ACK) a moment before stepping
            self._pending.extend(self.recv(0.02 if first or not lockstep else 0.0))
            first = False
            while self._pending:
                m = self._pending.popleft()
                if m.get_type() == kind and (cond is None or cond(m)):
                    return m
            if lockstep:
                self.handle.step(1)
        raise TimeoutError(f"no {kind} within {timeout_s} s")

    def command(self, command: int, *params: float, timeout_s: float = 5.0) -> Any:
        """COMMAND_LONG to 1/1 with up to 7 params; returns its COMMAND_ACK."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.recv()
        self.mav.command_long_send(1, 1, command, 0, *p)
        return self.wait("COMMAND_ACK", timeout_s, lambda m: m.command == command)
