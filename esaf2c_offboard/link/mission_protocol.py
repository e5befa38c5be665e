"""The vehicle's own mission, downloaded with the MAVLink mission protocol (issue #24 item 3).

MISSION_REQUEST_LIST -> MISSION_COUNT, then MISSION_REQUEST_INT -> MISSION_ITEM_INT for each item, then our
MISSION_ACK, as QGroundControl and MAVSDK download. Every wait is bounded (``try_timeout_s`` a try, ``tries``
tries, and ``timeout_s`` for the whole download); a failure raises :class:`MissionDownloadError` naming the
step. Items come back as they are stored, in order: on ArduPilot item 0 is the home, which the mission code
skips. The conversion of MISSION_ITEM_INT's integers to :class:`MissionItem` is pure.
"""

from __future__ import annotations

import asyncio
import functools
from collections.abc import Callable
from typing import Any

from esaf2c_offboard.link.wire import DIALECT
from esaf2c_offboard.mission.items import MissionItem

#: frames whose MISSION_ITEM_INT x, y are latitude and longitude in degE7
GLOBAL_FRAMES = frozenset(getattr(DIALECT, f"MAV_FRAME_GLOBAL{s}") for s in (
    "", "_INT", "_RELATIVE_ALT", "_RELATIVE_ALT_INT", "_TERRAIN_ALT", "_TERRAIN_ALT_INT"))
#: frames whose MISSION_ITEM_INT x, y are metres times 1e4 (the MAVLink definition of MISSION_ITEM_INT)
LOCAL_FRAMES = frozenset({DIALECT.MAV_FRAME_LOCAL_NED, DIALECT.MAV_FRAME_LOCAL_ENU, DIALECT.MAV_FRAME_LOCAL_OFFSET_NED,
                          DIALECT.MAV_FRAME_BODY_NED, DIALECT.MAV_FRAME_BODY_OFFSET_NED, DIALECT.MAV_FRAME_BODY_FRD,
                          DIALECT.MAV_FRAME_LOCAL_FRD, DIALECT.MAV_FRAME_LOCAL_FLU})


class MissionDownloadError(Exception):
    """The mission download failed; the message names the step (and the item) that did."""


def item_from_int(seq: int, frame: int, command: int, params: tuple[float, float, float, float], x: int, y: int,
                  z: float, autocontinue: int) -> MissionItem:
    """A MISSION_ITEM_INT's fields as a :class:`MissionItem`: degE7 -> degrees in the global frames, m * 1e4 -> m
    in the local ones. Decision: in any other frame (MAV_FRAME_MISSION of a non-navigation command) x and y are
    that command's params 5 and 6, kept as they are (as floats)."""
    scale = 1e-7 if frame in GLOBAL_FRAMES else 1e-4 if frame in LOCAL_FRAMES else 1.0
    return MissionItem(seq=int(seq), frame=int(frame), command=int(command), param1=float(params[0]),
                       param2=float(params[1]), param3=float(params[2]), param4=float(params[3]),
                       x=x * scale, y=y * scale, z=float(z), autocontinue=bool(autocontinue))


def item_from_message(msg: Any) -> MissionItem:
    """A MISSION_ITEM_INT message (pymavlink's, or MAVSDK mission_raw's item: the same field names)."""
    return item_from_int(msg.seq, msg.frame, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4),
                         msg.x, msg.y, msg.z, msg.autocontinue)


def _result_name(result: int) -> str:
    entry = DIALECT.enums["MAV_MISSION_RESULT"].get(int(result))
    return entry.name if entry is not None else str(result)


def _is_item(seq: int, msg: Any) -> bool:
    """Whether ``msg`` is the MISSION_ITEM_INT of item ``seq``."""
    return bool(msg.get_type() == "MISSION_ITEM_INT" and msg.seq == seq)


class MissionDownload:
    """One download through a pymavlink ``mav`` (its ``*_send`` methods) to ``target``; the link hands it the
    mission messages the locked vehicle sends (:meth:`feed`)."""

    def __init__(self, mav: Any, target: tuple[int, int], try_timeout_s: float, tries: int) -> None:
        self._mav = mav
        self._target = target
        self._try_timeout_s = try_timeout_s
        self._tries = tries
        self._inbox: asyncio.Queue[Any] = asyncio.Queue()

    def feed(self, msg: Any) -> None:
        """A MISSION_COUNT, MISSION_ITEM_INT or MISSION_ACK from the vehicle."""
        self._inbox.put_nowait(msg)

    async def run(self, timeout_s: float) -> list[MissionItem]:
        """The whole download, bounded by ``timeout_s`` (wall s) over all its tries."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        ts, tc = self._target
        mission = DIALECT.MAV_MISSION_TYPE_MISSION
        count_msg = await self._ask(lambda: self._mav.mission_request_list_send(ts, tc, mission),
                                    lambda m: m.get_type() == "MISSION_COUNT", "MISSION_COUNT", deadline)
        count = int(count_msg.count)
        items = []
        for seq in range(count):
            msg = await self._ask(functools.partial(self._mav.mission_request_int_send, ts, tc, seq, mission),
                                  functools.partial(_is_item, seq), f"MISSION_ITEM_INT {seq} (of {count})", deadline)
            items.append(item_from_message(msg))
        self._mav.mission_ack_send(ts, tc, DIALECT.MAV_MISSION_ACCEPTED, mission)
        return items

    async def _ask(self, send: Callable[[], None], wanted: Callable[[Any], bool], what: str, deadline: float) -> Any:
        loop = asyncio.get_running_loop()
        for _ in range(self._tries):
            send()
            try_end = min(loop.time() + self._try_timeout_s, deadline)
            while (left := try_end - loop.time()) > 0.0:
                try:
                    msg = await asyncio.wait_for(self._inbox.get(), left)
                except TimeoutError:
                    break
                if wanted(msg):
                    return msg
                if msg.get_type() == "MISSION_ACK" and msg.type != DIALECT.MAV_MISSION_ACCEPTED:
                    raise MissionDownloadError(f"mission download: the vehicle refused while we waited for {what}: "
                                               f"{_result_name(msg.type)}")
            if loop.time() >= deadline:
                raise MissionDownloadError(f"mission download: no {what} from the vehicle before the download's "
                                           f"time was up")
        raise MissionDownloadError(f"mission download: no {what} from the vehicle after {self._tries} tries of "
                                   f"{self._try_timeout_s:g} s")
