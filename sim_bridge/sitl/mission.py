"""The SITL vehicle's mission: a store and the vehicle's side of the MAVLink mission protocol.

Upload: MISSION_COUNT -> MISSION_REQUEST_INT for each item -> MISSION_ITEM_INT -> MISSION_ACK. Download:
MISSION_REQUEST_LIST -> MISSION_COUNT -> MISSION_REQUEST_INT (or the older MISSION_REQUEST) -> MISSION_ITEM_INT
-> the client's MISSION_ACK. Only the mission itself (MAV_MISSION_TYPE_MISSION) is kept; a fence or rally
upload is refused with MAV_MISSION_UNSUPPORTED and downloads as 0 items. A new MISSION_COUNT starts the upload
again; the stored mission survives a reboot, as on the autopilots. Decision, as ArduPilot does: on the
``ardupilot`` flavour item 0 is the home (NAV_WAYPOINT in MAV_FRAME_GLOBAL, altitude AMSL), whatever an upload
sent as item 0, and an empty mission downloads as that one item; on ``px4`` items are kept as uploaded.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from esaf2c_offboard.link.wire import DIALECT

#: the most items an upload may announce (more is refused with MAV_MISSION_NO_SPACE)
MAX_ITEMS = 1000
_MISSION = DIALECT.MAV_MISSION_TYPE_MISSION
#: a stored item: MISSION_ITEM_INT's frame, command, current, autocontinue, param1-4, x, y (int), z
Item = tuple[int, int, int, int, float, float, float, float, int, int, float]


@dataclass
class MissionStore:
    """The stored mission and the upload in progress; ``home_item`` is ArduPilot's item 0 (None on PX4)."""

    home_item: Item | None = None
    items: list[Item] = field(default_factory=list)
    _upload: list[Item] = field(default_factory=list)
    _upload_count: int = 0

    def stored(self) -> list[Item]:
        """What a download gives: ArduPilot's home first, then the uploaded items."""
        if self.home_item is None:
            return list(self.items)
        return [self.home_item, *self.items[1:]]


def home_item(lat_deg: float, lon_deg: float, alt_amsl_m: float) -> Item:
    """ArduPilot's item 0: the home as a NAV_WAYPOINT in MAV_FRAME_GLOBAL (degE7, m AMSL)."""
    return (DIALECT.MAV_FRAME_GLOBAL, DIALECT.MAV_CMD_NAV_WAYPOINT, 0, 1, 0.0, 0.0, 0.0, 0.0,
            round(lat_deg * 1e7), round(lon_deg * 1e7), float(alt_amsl_m))


def on_count(store: MissionStore, tx: Any, msg: Any) -> None:
    """MISSION_COUNT from a client: an upload starts (0 items clears the mission at once)."""
    to = (msg.get_srcSystem(), msg.get_srcComponent())
    if msg.mission_type != _MISSION:
        tx.mission_ack_send(*to, DIALECT.MAV_MISSION_UNSUPPORTED, msg.mission_type)
        return
    if msg.count > MAX_ITEMS:
        tx.mission_ack_send(*to, DIALECT.MAV_MISSION_NO_SPACE, _MISSION)
        return
    store._upload, store._upload_count = [], int(msg.count)
    if msg.count == 0:
        store.items = []
        tx.mission_ack_send(*to, DIALECT.MAV_MISSION_ACCEPTED, _MISSION)
        return
    tx.mission_request_int_send(*to, 0, _MISSION)


def on_item(store: MissionStore, tx: Any, msg: Any) -> bool:
    """MISSION_ITEM_INT of an upload: stored and the next one asked for; the last ends the upload with
    MISSION_ACK. One out of order is answered by asking again for the one expected. False when no upload
    expects it (nothing sent)."""
    to = (msg.get_srcSystem(), msg.get_srcComponent())
    expected = len(store._upload)
    if msg.mission_type != _MISSION or expected >= store._upload_count:
        return False
    if msg.seq == expected:
        store._upload.append((int(msg.frame), int(msg.command), int(msg.current), int(msg.autocontinue),
                              float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4),
                              int(msg.x), int(msg.y), float(msg.z)))
        expected += 1
    if expected < store._upload_count:
        tx.mission_request_int_send(*to, expected, _MISSION)
        return True
    store.items, store._upload, store._upload_count = store._upload, [], 0
    tx.mission_ack_send(*to, DIALECT.MAV_MISSION_ACCEPTED, _MISSION)
    return True


def on_request_list(store: MissionStore, tx: Any, msg: Any) -> None:
    """MISSION_REQUEST_LIST: MISSION_COUNT of the stored mission (0 for fence and rally points)."""
    count = len(store.stored()) if msg.mission_type == _MISSION else 0
    tx.mission_count_send(msg.get_srcSystem(), msg.get_srcComponent(), count, msg.mission_type)


def on_request(store: MissionStore, tx: Any, msg: Any) -> None:
    """MISSION_REQUEST_INT or MISSION_REQUEST: that item as MISSION_ITEM_INT, or MISSION_ACK INVALID_SEQUENCE."""
    to = (msg.get_srcSystem(), msg.get_srcComponent())
    items = store.stored() if msg.mission_type == _MISSION else []
    if not 0 <= msg.seq < len(items):
        tx.mission_ack_send(*to, DIALECT.MAV_MISSION_INVALID_SEQUENCE, msg.mission_type)
        return
    frame, command, _, autocontinue, p1, p2, p3, p4, x, y, z = items[msg.seq]
    tx.mission_item_int_send(*to, msg.seq, frame, command, int(msg.seq == 0), autocontinue, p1, p2, p3, p4, x, y,
                             z, _MISSION)


def on_clear_all(store: MissionStore, tx: Any, msg: Any) -> None:
    """MISSION_CLEAR_ALL: the mission is cleared (ArduPilot keeps its home) and acknowledged."""
    if msg.mission_type == _MISSION:
        store.items, store._upload, store._upload_count = [], [], 0
    tx.mission_ack_send(msg.get_srcSystem(), msg.get_srcComponent(), DIALECT.MAV_MISSION_ACCEPTED, msg.mission_type)
