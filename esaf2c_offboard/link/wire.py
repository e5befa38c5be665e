"""MAVLink on the wire, once for the app, the SITL and the tests: the dialect, datagram parsing, signing.

Everything numeric comes from pymavlink's generated dialect (``DIALECT.MAV_CMD_*``,
``DIALECT.MAVLINK_MSG_ID_*``); only the signing epoch, which pymavlink keeps inside
``mavutil.mavfile.setup_signing``, is restated here.

The dialect is pymavlink's ``all``: ``ardupilotmega`` (whose enums, such as COPTER_MODE, the app reads) plus
``development`` and the other public dialects, with the same CRC_EXTRA for every message they share. PX4
streams development messages (CURRENT_MODE, 436) that ``ardupilotmega`` does not know; ``all`` decodes them.
Ids no pymavlink dialect knows (PX4 also sends 8, 380, 410 and 411) arrive as ``MAVLink_unknown``, whose
header :func:`unknown_header` reads.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import all as DIALECT

__all__ = [
    "DIALECT",
    "SIGNING_EPOCH_S",
    "parse_bytes",
    "parse_datagram",
    "reset_parser",
    "setup_signing",
    "signing_timestamp",
    "unknown_header",
]

#: MAVLink 2 signing epoch, 2015-01-01 00:00 UTC in Unix seconds (as ``mavutil.mavfile.setup_signing``);
#: signing timestamps count 10 us steps from it.
SIGNING_EPOCH_S = 1420070400

#: what a parser expects first: a MAVLink 1 header plus its magic and length byte (pymavlink's reset value).
_EXPECTED_AT_START = DIALECT.HEADER_LEN_V1 + 2


def reset_parser(mav: Any) -> None:
    """Forget any partial frame ``mav`` holds, so the next bytes are read as the start of a packet."""
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = _EXPECTED_AT_START
    mav.have_prefix_error = False


def parse_bytes(mav: Any, data: bytes) -> list[Any]:
    """The messages ``mav`` completes with ``data``, as pymavlink's ``parse_buffer`` gives them. That one calls
    its parser once more after the last message even when the buffer is empty (which returns nothing); this
    stops there, so a datagram of one frame costs one parser call, not two."""
    m = mav.parse_char(data)
    msgs = []
    while m is not None:
        msgs.append(m)
        if mav.buf_len() == 0:
            break
        m = mav.parse_char(b"")
    return msgs


def parse_datagram(mav: Any, data: bytes) -> tuple[list[Any], bool]:
    """Parse one UDP datagram on its own with parser ``mav``: (messages, truncated).

    A datagram is a unit on UDP: a parser left mid-frame by garbage must never swallow the next valid
    packet, so the parser state is reset first. ``truncated`` is True when the datagram ended inside a
    frame. Undecodable input raises pymavlink's errors (``MAVError``, ``struct.error``, ...) to the caller,
    which counts them.
    """
    reset_parser(mav)
    msgs = parse_bytes(mav, data)
    return msgs, mav.buf_len() > 0


def unknown_header(mav: Any, msg: Any) -> Any:
    """The ``MAVLink_header`` (seq, system, component, flags) of a frame pymavlink returned as ``MAVLink_unknown``.

    pymavlink hands such a frame back without a header, and before its CRC check (which needs the id's
    CRC_EXTRA); the header is read here from the frame's bytes with ``mav``'s own header unpackers, as its
    ``decode`` reads one. Nothing beyond the header is checked.
    """
    buf = msg.get_msgbuf()
    if buf[0] == DIALECT.PROTOCOL_MARKER_V1:
        _, mlen, seq, system, component, msg_id = mav.mav10_unpacker.unpack(buf[:DIALECT.HEADER_LEN_V1])
        flags = 0
    else:
        _, mlen, flags, _, seq, system, component, id_low, id_high = mav.mav20_unpacker.unpack(
            buf[:DIALECT.HEADER_LEN_V2])
        msg_id = id_low | id_high << 16
    return DIALECT.MAVLink_header(msg_id, flags, 0, mlen, seq, system, component)


def signing_timestamp(now_unix_s: float | None = None) -> int:
    """The MAVLink 2 signing timestamp (10 us units since :data:`SIGNING_EPOCH_S`) at ``now_unix_s`` (default: now)."""
    now = time.time() if now_unix_s is None else now_unix_s
    return int((max(now, SIGNING_EPOCH_S) - SIGNING_EPOCH_S) * 100_000)


def setup_signing(mav: Any, key: bytes, *, link_id: int = 0, sign_outgoing: bool = True,
                  allow_unsigned: Callable[[Any, int], bool] | None = None) -> None:
    """Sign what ``mav`` sends and check what it parses with the 32-byte ``key`` (MAVLink 2 signing).

    ``allow_unsigned(mav, msg_id)`` decides which unsigned packets are still accepted (None: none).
    """
    if len(key) != 32:
        raise ValueError(f"signing key must be 32 bytes, got {len(key)}")
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = sign_outgoing
    mav.signing.link_id = link_id
    mav.signing.timestamp = signing_timestamp()
    mav.signing.allow_unsigned_callback = allow_unsigned
