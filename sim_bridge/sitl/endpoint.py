"""One UDP link of the SITL (offboard or GCS): its socket, peers, MAVLink encoder and parser, stream schedule."""

from __future__ import annotations

import asyncio
import logging
from collections import Counter
from collections.abc import Callable
from types import ModuleType
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega, common

from esaf2c_offboard.link.wire import DIALECT, setup_signing
from sim_bridge.sitl.config import STREAMS, SitlConfig

log = logging.getLogger(__name__)

#: the vehicle's MAVLink component id (its system id is ``SitlConfig.system_id``)
COMPONENT_ID = 1
#: peers a link answers at most (the configured one is kept; the oldest learned one goes)
MAX_PEERS = 8


def dialect_for(autopilot: str) -> ModuleType:
    """The dialect a flavour speaks: ArduPilot's ``ardupilotmega``, PX4's ``common``."""
    return ardupilotmega if autopilot == "ardupilot" else common


def _allow_unsigned(mav: Any, msg_id: int) -> bool:
    """With signing on, only HEARTBEAT may arrive unsigned (a GCS's heartbeats)."""
    return msg_id == DIALECT.MAVLINK_MSG_ID_HEARTBEAT


class _Writer:
    """File-like sink for pymavlink's encoder: hands each packed frame to the endpoint's ``transmit``."""

    def __init__(self, ep: Endpoint) -> None:
        self._ep = ep

    def write(self, buf: bytes) -> None:
        self._ep.transmit(self._ep, bytes(buf))


class Endpoint(asyncio.DatagramProtocol):
    """One UDP link: frames it encodes go to ``transmit(ep, frame)``, datagrams it receives to ``receive(ep, data,
    addr)``; send errors are counted in ``counters["tx_errors"]``."""

    def __init__(self, name: str, link_id: int, remote: tuple[str, int],
                 transmit: Callable[[Endpoint, bytes], None],
                 receive: Callable[[Endpoint, bytes, tuple[str, int]], None], counters: Counter[str]) -> None:
        self.name = name
        self.link_id = link_id
        self.peers: list[tuple[str, int]] = [remote]
        self.transmit = transmit
        self._receive = receive
        self._counters = counters
        self.transport: asyncio.DatagramTransport | None = None
        self.tx: Any = None
        self.rx: Any = None
        self.intervals: dict[int, float] = {}
        self.next_t: dict[int, float] = {}

    def reset(self, config: SitlConfig, now_s: float) -> None:
        """New encoder/parser and the configured stream schedule from sim time ``now_s`` (at start, after a reboot)."""
        dialect = dialect_for(config.autopilot)
        self.tx = dialect.MAVLink(_Writer(self), srcSystem=config.system_id, srcComponent=COMPONENT_ID)
        self.rx = dialect.MAVLink(None, srcSystem=config.system_id, srcComponent=COMPONENT_ID)
        self.rx.robust_parsing = True
        if config.signing_key is not None:
            setup_signing(self.tx, config.signing_key, link_id=self.link_id)
            setup_signing(self.rx, config.signing_key, sign_outgoing=False, allow_unsigned=_allow_unsigned)
        self.intervals = {mid: self.default_interval_s(config, mid) for mid in STREAMS.values()}
        self.next_t = {mid: now_s for mid in STREAMS.values()}

    @staticmethod
    def default_interval_s(config: SitlConfig, mid: int) -> float:
        """The configured interval of stream ``mid`` (s; 0 = off)."""
        hz = getattr(config.streams, next(k for k, m in STREAMS.items() if m == mid))
        return 1.0 / hz if hz > 0 else 0.0

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self._receive(self, data, addr)

    def error_received(self, exc: Exception) -> None:
        self._counters["tx_errors"] += 1
        log.debug("%s link: %s", self.name, exc)

    def send_to(self, buf: bytes, peer: tuple[str, int]) -> None:
        """Send one datagram now (a delayed one may find the socket closed at shutdown)."""
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(buf, peer)

    def learn(self, addr: tuple[str, int]) -> None:
        """Answer whoever talks to us: add the sender to the peers (at most :data:`MAX_PEERS`)."""
        if addr in self.peers:
            return
        self.peers.append(addr)
        if len(self.peers) > MAX_PEERS:
            del self.peers[1]
