"""UDP for the link: a non-blocking socket read from the event loop's reader, each datagram stamped by the kernel.

asyncio's datagram transport hands a protocol one datagram per call and no ancillary data, so the time a
datagram is stamped with is when Python got to it: whatever it waited in the socket's queue (behind the
others of a burst, or while the loop ran a step) was missing from the latency figure. :class:`UdpEndpoint`
reads the socket itself (``loop.add_reader``: asyncio's selector loops and uvloop alike) with ``recvmsg``:

- On Linux every datagram carries the kernel's receive time (``SO_TIMESTAMPNS``, ``CLOCK_REALTIME``), turned
  into ``time.perf_counter_ns()``'s clock (the one the send is stamped on) with the offset of the two clocks
  read as it is read. So the app's latency runs from the datagram's arrival at this host to its setpoint's
  ``sendto``, its queueing included. Elsewhere (no such option) the stamp is the time it is read, as before.
- A wake reads on while the datagram it read had waited in the queue over :data:`WAITED_NS` (a backlog: the
  loop was held, a fast SITL's stream) and stops at one that had not, without the ``recvmsg`` that finds the
  queue empty: uvloop's transport reads until that one on every wake, asyncio's reads one datagram a wake (a
  backlog then drains at one datagram a pass of the loop). A swarm's burst is one datagram on each of its
  sockets, which one ``epoll_wait`` reports together: reading each until empty made 2.7 ``recvmsg`` per vehicle
  step of a swarm of 10 instead of 1.4. Without kernel stamps a wake reads until the queue is empty.

Decisions: a kernel stamp later than its read, or older than :data:`MAX_STAMP_AGE_NS` (the realtime clock was
stepped between the two reads), is replaced by the time it was read. A send that finds the socket's buffer full is
dropped and counted (``on_dropped``; the link's ``sends_dropped``), never queued: a velocity setpoint queued behind
others is stale when it leaves, and the next step sends a fresh one. Errors the kernel reports on a socket (an ICMP
port unreachable on a connected ``udpout`` socket while the vehicle is not up yet) are logged at debug level and
the reading goes on, as asyncio's ``error_received`` did.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import struct
import sys
import time
from collections.abc import Callable

log = logging.getLogger(__name__)

#: Linux's SO_TIMESTAMPNS (= SCM_TIMESTAMPNS) of the generic socket ABI: x86, x86-64, ARM, ARM64, RISC-V, MIPS,
#: PowerPC (Python's ``socket`` module does not name it). On other CPUs the option is another number: not used.
SO_TIMESTAMPNS = 35
_GENERIC_ABI = ("x86_64", "i686", "i386", "aarch64", "armv7l", "armv6l", "armv8l", "arm64", "riscv64", "mips",
                "mips64", "ppc64le", "ppc64")
#: one ``struct timespec`` (seconds, nanoseconds) as the kernel writes it on a 64-bit host
_TIMESPEC = struct.Struct("@qq")
#: the most datagrams one wake reads before the loop runs anything else
MAX_PER_WAKE = 64
#: a datagram read this soon after it arrived (ns) leaves no backlog behind it: the wake stops there (over a
#: swarm's burst, whose last datagrams wait for the loop to read the others': 50 x 25 us at N = 50)
WAITED_NS = 2_000_000
#: a kernel stamp older than this when read (ns) is taken as a clock step, not as queueing
MAX_STAMP_AGE_NS = 1_000_000_000
#: the largest datagram read: UDP's largest payload (an autopilot packs several frames into one datagram, PX4 up
#: to its network buffer; asyncio's transport read up to 256 KiB, uvloop's 64 KiB)
BUFFER_BYTES = 65535

Address = tuple[str, int]
#: what a datagram is handed to: (its bytes, its source address, its arrival in ``perf_counter_ns``)
OnDatagram = Callable[[bytes, Address, int], None]


def kernel_stamps_supported() -> bool:
    """True where the kernel can stamp each datagram for us (Linux on a CPU of the generic socket ABI, 64-bit)."""
    import platform

    return sys.platform.startswith("linux") and platform.machine() in _GENERIC_ABI and _TIMESPEC.size == 16


class UdpEndpoint:
    """One UDP socket on the running loop's reader; datagrams go to ``on_datagram`` with their arrival time.

    ``local`` binds (``udpin``); ``remote`` connects (``udpout``: only that peer is heard). ``kernel_stamps``
    asks for the kernel's stamps; the attribute of that name says whether it gives them (module docstring)."""

    def __init__(self, on_datagram: OnDatagram, local: Address | None = None, remote: Address | None = None,
                 on_dropped: Callable[[], None] | None = None, kernel_stamps: bool = True) -> None:
        if (local is None) == (remote is None):
            raise ValueError("UdpEndpoint: give local (bind) or remote (connect), not both or neither")
        self._on_datagram = on_datagram
        family = socket.AF_INET6 if ":" in (local or remote or ("", 0))[0] else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.kernel_stamps = False
        self._on_dropped = on_dropped
        self._loop: asyncio.AbstractEventLoop | None = None
        try:
            self.sock.setblocking(False)
            if local is not None:
                self.sock.bind(local)
            else:
                assert remote is not None
                self.sock.connect(remote)
            if kernel_stamps and kernel_stamps_supported():
                try:
                    self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                    self.kernel_stamps = True
                except OSError as exc:
                    log.debug("SO_TIMESTAMPNS refused (%s): datagrams stamped when read", exc)
        except OSError:
            self.sock.close()
            raise
        self._ancillary = socket.CMSG_SPACE(_TIMESPEC.size) if self.kernel_stamps else 0

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        """Start reading on ``loop``; NotImplementedError where the loop has no readers (Windows' proactor)."""
        loop.add_reader(self.sock.fileno(), self._readable)
        self._loop = loop

    @property
    def sockname(self) -> Address:
        """The local address bound (host, port)."""
        name = self.sock.getsockname()
        return name[0], name[1]

    def sendto(self, data: bytes, addr: Address | None = None) -> None:
        """Send one datagram (to ``addr``, or to the connected peer); a full buffer drops it (counted)."""
        try:
            if addr is None:
                self.sock.send(data)
            else:
                self.sock.sendto(data, addr)
        except (BlockingIOError, InterruptedError):
            if self._on_dropped is not None:
                self._on_dropped()
        except OSError as exc:   # ICMP errors of an earlier datagram (no listener yet), a network down
            log.debug("UDP send: %s", exc)

    def _readable(self) -> None:
        """The socket is readable: its datagrams, each with its stamp, while they had waited (module docstring)."""
        sock, anc_size = self.sock, self._ancillary
        for _ in range(MAX_PER_WAKE):
            try:
                data, ancillary, _flags, addr = sock.recvmsg(BUFFER_BYTES, anc_size)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                log.debug("UDP receive: %s", exc)
                return
            now = rx = time.perf_counter_ns()
            for level, kind, payload in ancillary:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= _TIMESPEC.size:
                    sec, nsec = _TIMESPEC.unpack_from(payload)
                    offset, now = _realtime_to_perf_ns()
                    stamped = sec * 1_000_000_000 + nsec + offset
                    if now - MAX_STAMP_AGE_NS <= stamped <= now:
                        rx = stamped
            self._on_datagram(data, (addr[0], addr[1]), rx)
            if sock.fileno() < 0 or (anc_size and now - rx < WAITED_NS):   # closed by the handler; no backlog
                return

    def close(self) -> None:
        """Stop reading and close the socket (its port is free when this returns)."""
        if self._loop is not None and not self._loop.is_closed():
            self._loop.remove_reader(self.sock.fileno())
        self._loop = None
        self.sock.close()


def _realtime_to_perf_ns() -> tuple[int, int]:
    """What turns CLOCK_REALTIME into ``perf_counter_ns()``'s clock now (ns, to add), and ``perf_counter_ns()`` after.
    Decision: the realtime read is bracketed by two perf_counter reads and the narrowest of up to three brackets is
    kept, so a preemption between the two clocks' reads does not move the offset (it moved a stamp by its length,
    out of order with its burst)."""
    width = offset = after = 0
    for attempt in range(3):
        before, real, end = time.perf_counter_ns(), time.time_ns(), time.perf_counter_ns()
        if attempt == 0 or end - before < width:
            width, offset, after = end - before, (before + end) // 2 - real, end
        if width < 20_000:
            break
    return offset, after
