"""A mission item as the MAVLink mission protocol and QGroundControl's plan file both carry it (pure).

One currency for the missions users already have: an item downloaded from the vehicle (MISSION_ITEM_INT)
and a simple item of a ``.plan`` file become the same :class:`MissionItem`, which the mission code turns
into what the app flies or refuses, naming the item.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class MissionItem:
    """One mission item: MAV_CMD ``command`` in MAV_FRAME ``frame`` with its seven parameters.

    ``param1``-``param4`` as the command defines them (e.g. NAV_WAYPOINT's hold time, s); ``x``, ``y``: latitude
    and longitude in degrees for the global frames (MISSION_ITEM_INT's degE7 already divided by 1e7), or local
    north and east in metres for the local frames; ``z``: altitude in metres, relative to home, AMSL or
    terrain as ``frame`` says (up). ``seq`` is the item's index in its mission.
    """

    seq: int
    frame: int
    command: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    autocontinue: bool = True
