"""The link's UDP socket (esaf2c_offboard.link.udp): kernel receive stamps, a burst in order, the fallback.

Real UDP on 127.0.0.1; each wait bounded by a count of loop passes, not by a wall-clock sleep.
"""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import Callable

import pytest

from esaf2c_offboard.link.mavlink import MavlinkLink
from esaf2c_offboard.link.udp import UdpEndpoint, kernel_stamps_supported


async def _passes(until: Callable[[], bool], limit: int = 200) -> int:
    """Let the loop run until ``until()`` or ``limit`` passes (each a zero-length select); the passes it took."""
    for n in range(limit):
        if until():
            return n
        await asyncio.sleep(0)
    return limit


def _sender() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


async def _held_in_queue(kernel_stamps: bool) -> tuple[int, int, int, list[tuple[bytes, int]]]:
    """One datagram sent while the loop is busy for 50 ms: (before the send, after it, the wake, what arrived)."""
    got: list[tuple[bytes, int]] = []
    ep = UdpEndpoint(lambda d, a, rx: got.append((d, rx)), local=("127.0.0.1", 0), kernel_stamps=kernel_stamps)
    assert ep.kernel_stamps == (kernel_stamps and kernel_stamps_supported())
    ep.start(asyncio.get_running_loop())
    tx = _sender()
    try:
        before = time.perf_counter_ns()
        tx.sendto(b"position", ep.sockname)
        sent = time.perf_counter_ns()
        time.sleep(0.05)   # the loop is busy (a long step): the datagram waits in the socket's queue
        woke = time.perf_counter_ns()
        await _passes(lambda: bool(got))
    finally:
        tx.close()
        ep.close()
    return before, sent, woke, got


@pytest.mark.skipif(not kernel_stamps_supported(), reason="the kernel stamps datagrams on Linux only")
def test_a_datagram_is_stamped_when_it_arrived_not_when_the_loop_got_to_it() -> None:
    # up to three tries: on a loaded machine the kernel may defer a loopback datagram's delivery (its softirq) past
    # the send's return, and then stamps it late too; a stamp taken when the loop read it is late in every try
    tries = []
    for _ in range(3):
        before, sent, woke, got = asyncio.run(_held_in_queue(True))
        assert [d for d, _ in got] == [b"position"]
        rx = got[0][1]
        tries.append((rx - before, rx - sent, woke - rx))
        # arrival between the send's start and its return (to the clocks' conversion, well under a millisecond)
        if before - 1_000_000 <= rx <= sent + 1_000_000:
            break
    else:
        pytest.fail(f"stamped after the send returned in each try (ns after the start, after the return, before "
                    f"the read): {tries}")
    assert woke - rx >= 45_000_000   # at least the 50 ms of the busy loop before the wake that read it


def test_without_kernel_stamps_a_datagram_is_stamped_when_read() -> None:
    before, sent, woke, got = asyncio.run(_held_in_queue(False))
    assert [d for d, _ in got] == [b"position"]
    assert got[0][1] >= woke   # its 50 ms in the queue are not in its stamp


def test_a_burst_arrives_whole_in_order_each_datagram_stamped_on_arrival() -> None:
    async def main() -> tuple[list[tuple[bytes, int]], int, int]:
        got: list[tuple[bytes, int]] = []
        ep = UdpEndpoint(lambda d, a, rx: got.append((d, rx)), local=("127.0.0.1", 0))
        ep.start(asyncio.get_running_loop())
        tx = _sender()
        try:
            before = time.perf_counter_ns()
            for i in range(20):
                tx.sendto(b"v%02d" % i, ep.sockname)   # loopback queues each before sendto returns
            sent = time.perf_counter_ns()
            await _passes(lambda: len(got) == 20)
        finally:
            tx.close()
            ep.close()
        return got, before, sent

    got, before, sent = asyncio.run(main())
    assert [d for d, _ in got] == [b"v%02d" % i for i in range(20)]
    stamps = [rx for _, rx in got]
    assert stamps == sorted(stamps)
    if kernel_stamps_supported():   # each stamped when it arrived, all before the loop read the first
        assert before - 1_000_000 <= stamps[0] and stamps[-1] <= sent + 1_000_000


def test_endpoint_needs_exactly_one_address_and_frees_its_port() -> None:
    with pytest.raises(ValueError, match="local .* or remote"):
        UdpEndpoint(lambda d, a, rx: None)
    with pytest.raises(ValueError, match="local .* or remote"):
        UdpEndpoint(lambda d, a, rx: None, local=("127.0.0.1", 0), remote=("127.0.0.1", 9))

    async def main() -> int:
        ep = UdpEndpoint(lambda d, a, rx: None, local=("127.0.0.1", 0))
        ep.start(asyncio.get_running_loop())
        port = ep.sockname[1]
        ep.close()
        return port

    port = asyncio.run(main())
    again = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        again.bind(("127.0.0.1", port))   # free again
    finally:
        again.close()


class _NoReaders(asyncio.SelectorEventLoop):
    """A loop without readers, as Windows' proactor loop is (that one does not run here)."""

    def add_reader(self, *args: object, **kwargs: object) -> None:
        raise NotImplementedError


def test_link_falls_back_to_asyncio_transport_where_the_loop_has_no_readers() -> None:
    async def main() -> tuple[bool, int, int]:
        link = MavlinkLink("udpin://127.0.0.1:0")
        await link.open()
        try:
            on_transport = not link.kernel_stamps
            tx = _sender()
            try:
                tx.sendto(b"\xfd\x00garbage", ("127.0.0.1", link.local_port))
                await _passes(lambda: link.state.counters.datagrams > 0)
            finally:
                tx.close()
            return on_transport, link.state.counters.datagrams, link.local_port
        finally:
            await link.close()

    loop = _NoReaders()
    try:
        on_transport, datagrams, port = loop.run_until_complete(main())
    finally:
        loop.close()
    assert on_transport
    assert datagrams == 1   # heard on asyncio's transport
    assert port > 0


@pytest.mark.skipif(not kernel_stamps_supported(), reason="the kernel stamps datagrams on Linux only")
def test_link_reads_udp_with_kernel_stamps_where_it_can() -> None:
    async def main() -> bool:
        link = MavlinkLink("udpin://127.0.0.1:0")
        await link.open()
        try:
            return link.kernel_stamps
        finally:
            await link.close()

    assert asyncio.run(main())


def test_a_datagram_of_many_frames_arrives_whole() -> None:
    """An autopilot packs several MAVLink frames into one datagram (PX4 up to its network buffer): read whole."""
    async def main() -> list[bytes]:
        got: list[bytes] = []
        ep = UdpEndpoint(lambda d, a, rx: got.append(d), local=("127.0.0.1", 0))
        ep.start(asyncio.get_running_loop())
        tx = _sender()
        try:
            tx.sendto(bytes(range(256)) * 24, ep.sockname)   # 6144 bytes: 22 frames of MAVLink 2's largest
            await _passes(lambda: bool(got))
        finally:
            tx.close()
            ep.close()
        return got

    assert asyncio.run(main()) == [bytes(range(256)) * 24]
