"""Connection strings as MAVSDK and pymavlink users write them.

``udpin://0.0.0.0:14540`` (listen; PX4 SITL's offboard port, the default),
``udpout://HOST:PORT`` (send first), ``tcp://HOST:PORT`` (ArduPilot SITL's 5760),
``serial:///dev/ttyACM0:921600`` (a companion computer's UART or USB link).
``udp://`` is accepted as MAVSDK's older spelling of ``udpin://``.
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass

DEFAULT_URL = "udpin://0.0.0.0:14540"
DEFAULT_BAUD = 57600
KINDS = ("udpin", "udpout", "tcp", "serial")


@dataclass(frozen=True)
class LinkUrl:
    """A parsed connection string: ``kind`` plus host and port, or device and baud."""

    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"serial://{self.device}:{self.baud}"
        return f"{self.kind}://{self.host}:{self.port}"


def _host_port(url: str, rest: str) -> tuple[str, int]:
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host:
        raise ValueError(f"connection string {url!r}: expected HOST:PORT after '://'")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"connection string {url!r}: port {port_text!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"connection string {url!r}: port {port} is outside 0-65535")
    return host, port


def parse_url(url: str) -> LinkUrl:
    """Parse a MAVSDK-style connection string; ValueError names what is wrong."""
    if not isinstance(url, str) or "://" not in url:
        raise ValueError(f"connection string {url!r}: expected KIND://..., KIND one of {', '.join(KINDS)}")
    scheme, rest = url.split("://", 1)
    scheme = scheme.lower()
    if scheme == "udp":
        scheme = "udpin"
    if scheme == "serial":
        device, sep, baud_text = rest.rpartition(":")
        if not sep:
            device, baud_text = rest, str(DEFAULT_BAUD)
        if not device:
            raise ValueError(f"connection string {url!r}: expected serial:///dev/DEVICE[:BAUD]")
        try:
            baud = int(baud_text)
        except ValueError:
            raise ValueError(f"connection string {url!r}: baud rate {baud_text!r} is not a number") from None
        if baud <= 0:
            raise ValueError(f"connection string {url!r}: baud rate must be positive")
        return LinkUrl("serial", device=device, baud=baud)
    if scheme not in KINDS:
        raise ValueError(f"connection string {url!r}: unknown kind {scheme!r}, expected one of {', '.join(KINDS)}")
    host, port = _host_port(url, rest)
    if scheme != "udpin" and port == 0:
        raise ValueError(f"connection string {url!r}: {scheme} needs a non-zero port")
    return LinkUrl(scheme, host=host, port=port)


def parse_address(text: str) -> tuple[str, int]:
    """``"HOST:PORT"`` (``link.vehicle_address``) as the (host, port) a UDP datagram's source reads; ValueError
    naming what is wrong.

    Decision: HOST is an IP address, not a name: a datagram's source is an address, and a name would need a
    lookup at every start whose answer may differ from what the vehicle sends from. IPv6 as ``[::1]:14580``.
    """
    host, sep, port_text = text.rpartition(":")
    host = host.removeprefix("[").removesuffix("]")
    if not sep or not host:
        raise ValueError(f"vehicle address {text!r}: expected HOST:PORT, HOST an IP address")
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        raise ValueError(f"vehicle address {text!r}: {host!r} is not an IP address") from None
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"vehicle address {text!r}: port {port_text!r} is not a number") from None
    if not 0 < port <= 65535:
        raise ValueError(f"vehicle address {text!r}: port {port} is outside 1-65535")
    return str(ip), port


def format_address(addr: tuple[str, int]) -> str:
    """A UDP source (host, port) as ``HOST:PORT``, as ``link.vehicle_address`` is written (IPv6 in brackets)."""
    return f"[{addr[0]}]:{addr[1]}" if ":" in addr[0] else f"{addr[0]}:{addr[1]}"
