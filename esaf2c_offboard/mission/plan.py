"""QGroundControl plan files and MAVLink mission items as a route to fly (pure but the file reader).

:func:`read_plan` parses a ``.plan`` (QGC's JSON) into :class:`~.items.MissionItem`\\ s, its planned home and
speeds; :func:`mission_from_items` turns items, from a plan or downloaded from the vehicle, into a
:class:`Route` in the local NED frame about the home, refusing what the app cannot fly before take-off;
:func:`route_trajectory` makes it a trajectory through every waypoint with smooth corners.

Decision: latitude and longitude go to north and east on the local tangent plane at the home
(flat earth, WGS-84 equatorial radius, ``cos(lat_home)`` on east): under 1 mm in 100 m, plenty for a plan's
distances. Altitudes are up: the relative frames' as they are, the AMSL frames' minus the home's.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import all as mavlink  # the dialect the link loads: one copy in memory

from .items import MissionItem
from .trajectory import Trajectory, TrajectoryError, load_splines

EARTH_RADIUS_M = 6378137.0
CMD = mavlink
#: the commands flown: take-off, waypoint (param1 hold s), loiter time (param1 s), land, return to launch, speed
FLOWN = (CMD.MAV_CMD_NAV_TAKEOFF, CMD.MAV_CMD_NAV_WAYPOINT, CMD.MAV_CMD_NAV_LOITER_TIME, CMD.MAV_CMD_NAV_LAND,
         CMD.MAV_CMD_NAV_RETURN_TO_LAUNCH, CMD.MAV_CMD_DO_CHANGE_SPEED)
RELATIVE_FRAMES = (CMD.MAV_FRAME_GLOBAL_RELATIVE_ALT, CMD.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
AMSL_FRAMES = (CMD.MAV_FRAME_GLOBAL, CMD.MAV_FRAME_GLOBAL_INT)
#: knots closer than this are one point, m
SAME_POINT_M = 1e-6


class PlanError(ValueError):
    """A plan or mission the app cannot fly, naming the item (index, command number and name) or the file's field."""


@dataclass(frozen=True)
class Plan:
    """What a ``.plan`` file holds for the app: its simple items, planned home (lat deg, lon deg, alt m AMSL),
    and speed (m/s; QGC's ``hoverSpeed``, a multicopter's, else ``cruiseSpeed``; None when neither)."""

    items: tuple[MissionItem, ...]
    home_lat_lon_alt: tuple[float, float, float]
    speed_mps: float | None


@dataclass(frozen=True)
class RoutePoint:
    """A point of the route: NED about the home (m), the hold there (s), the speed of the leg to it (m/s)."""

    ned_m: tuple[float, float, float]
    hold_s: float
    speed_mps: float
    seq: int


@dataclass(frozen=True)
class Route:
    """A mission in the local frame: the take-off altitude (m, up) and the points after it."""

    takeoff_alt_m: float
    points: tuple[RoutePoint, ...]


def command_name(command: int) -> str:
    """MAV_CMD ``command``'s name from pymavlink's enums, or ``MAV_CMD_<n>`` when it is not one."""
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"MAV_CMD_{command}"


def _describe(item: MissionItem) -> str:
    return f"mission item {item.seq} ({item.command} {command_name(item.command)})"


def read_plan(path: str | Path) -> Plan:
    """The ``.plan`` file's simple items, planned home and speed; PlanError naming the field or item otherwise.

    A complex item (survey, corridor scan, structure scan) is refused naming its index and type. scipy's splines
    are loaded here (:func:`~.trajectory.load_splines`): a plan read is a route to fly, whose trajectory a
    program may build after the take-off.
    """
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PlanError(f"{path}: not a readable plan file: {exc}") from None
    mission = data.get("mission") if isinstance(data, dict) else None
    if not isinstance(mission, dict) or data.get("fileType") != "Plan":
        raise PlanError(f"{path}: not a QGroundControl plan (fileType \"Plan\" with a \"mission\" object)")
    home = mission.get("plannedHomePosition")
    if not (isinstance(home, list) and len(home) == 3 and all(_finite(h) for h in home)):
        raise PlanError(f"{path}: mission.plannedHomePosition: expected [lat, lon, alt AMSL], got {home!r}")
    speed = next((float(mission[k]) for k in ("hoverSpeed", "cruiseSpeed")
                  if _finite(mission.get(k)) and float(mission[k]) > 0.0), None)
    raw = mission.get("items")
    if not isinstance(raw, list):
        raise PlanError(f"{path}: mission.items: expected a list")
    plan = Plan(tuple(_item(path, i, it) for i, it in enumerate(raw)), (float(home[0]), float(home[1]),
                                                                          float(home[2])), speed)
    load_splines()
    return plan


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _item(path: str | Path, i: int, it: Any) -> MissionItem:
    """One simple item of the plan as a MissionItem (``null`` parameters as NaN, QGC's "unchanged")."""
    if not isinstance(it, dict):
        raise PlanError(f"{path}: mission.items[{i}]: expected an object")
    if it.get("type") != "SimpleItem":
        raise PlanError(f"{path}: mission.items[{i}]: a {it.get('complexItemType', it.get('type'))!r} complex item "
                        "cannot be flown (only simple items)")
    params = it.get("params")
    command, frame = it.get("command"), it.get("frame")
    if not (isinstance(command, int) and isinstance(frame, int) and isinstance(params, list) and len(params) == 7):
        raise PlanError(f"{path}: mission.items[{i}]: expected integer command and frame and 7 params")
    values = []
    for j, p in enumerate(params):
        if p is not None and not _finite(p):
            raise PlanError(f"{path}: mission.items[{i}].params[{j}]: {p!r} is not a number")
        values.append(math.nan if p is None else float(p))
    param1, param2, param3, param4, x, y, z = values
    return MissionItem(i, frame, command, param1, param2, param3, param4, x, y, z,
                       autocontinue=bool(it.get("autoContinue", True)))


def mission_from_items(items: Sequence[MissionItem], home_lat_lon_alt: tuple[float, float, float],
                       speed_mps: float) -> Route:
    """The route of ``items`` in the local NED frame about the home (lat deg, lon deg, alt m AMSL).

    Flown: NAV_TAKEOFF (the altitude the flight climbs to, straight up where the vehicle stands; its
    position is not flown), NAV_WAYPOINT (param1 the hold, s), NAV_LOITER_TIME (param1 the time, s),
    NAV_LAND (its point at the altitude reached; the flight then lands), NAV_RETURN_TO_LAUNCH (the home at
    the altitude reached; then lands), DO_CHANGE_SPEED (param2 the speed, m/s, for the legs after it).
    Latitude and longitude 0, 0 mean "where the vehicle is". ``speed_mps`` is the speed before any
    DO_CHANGE_SPEED; the caller caps it (the config's ``mission.cruise_mps``). Anything else is refused
    naming the item: other commands, other frames (terrain, local), items after a land or a return.
    """
    points: list[RoutePoint] = []
    takeoff_alt: float | None = None
    speed = speed_mps
    end: MissionItem | None = None
    for item in items:
        if item.command not in FLOWN:
            raise PlanError(f"{_describe(item)}: the app flies only NAV_TAKEOFF, NAV_WAYPOINT, NAV_LOITER_TIME, "
                            "NAV_LAND, NAV_RETURN_TO_LAUNCH and DO_CHANGE_SPEED")
        if end is not None:
            raise PlanError(f"{_describe(item)}: after {_describe(end)}, which ends the mission")
        if item.command == CMD.MAV_CMD_DO_CHANGE_SPEED:
            if _finite(item.param2) and item.param2 > 0.0:
                speed = min(item.param2, speed_mps)
            elif item.param2 != -1.0:
                raise PlanError(f"{_describe(item)}: param2 speed {item.param2!r} m/s is not positive (or -1)")
            continue
        here = points[-1].ned_m if points else None
        if item.command == CMD.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            alt = -here[2] if here is not None else takeoff_alt
            if alt is None:
                raise PlanError(f"{_describe(item)}: a return with no altitude before it")
            points.append(RoutePoint((0.0, 0.0, -alt), 0.0, speed, item.seq))
            end = item
            continue
        ned = _local(item, home_lat_lon_alt, here)
        if item.command == CMD.MAV_CMD_NAV_TAKEOFF:
            if points or takeoff_alt is not None:
                raise PlanError(f"{_describe(item)}: a take-off after the mission started")
            takeoff_alt = -ned[2]
            continue
        if item.command == CMD.MAV_CMD_NAV_LAND:
            alt = -here[2] if here is not None else takeoff_alt
            if alt is None:
                raise PlanError(f"{_describe(item)}: a landing with no altitude before it")
            ned = (ned[0], ned[1], -alt)
            end = item
        hold = item.param1 if item.command in (CMD.MAV_CMD_NAV_WAYPOINT, CMD.MAV_CMD_NAV_LOITER_TIME) else 0.0
        if not (_finite(hold) and hold >= 0.0) and not math.isnan(hold):
            raise PlanError(f"{_describe(item)}: param1 hold {hold!r} s is not a time")
        points.append(RoutePoint(ned, 0.0 if math.isnan(hold) else hold, speed, item.seq))
    if not points:
        raise PlanError("the mission has no waypoint to fly")
    first_alt = takeoff_alt if takeoff_alt is not None else -points[0].ned_m[2]
    if first_alt <= 0.0:
        raise PlanError(f"the mission's first altitude {first_alt:g} m is not above the home")
    return Route(first_alt, tuple(points))


def _local(item: MissionItem, home: tuple[float, float, float],
           here: tuple[float, float, float] | None) -> tuple[float, float, float]:
    """The item's point in the local NED frame about ``home`` (m); PlanError for a frame not flown."""
    if item.frame in RELATIVE_FRAMES:
        alt = item.z
    elif item.frame in AMSL_FRAMES:
        alt = item.z - home[2]
    else:
        entry = mavlink.enums["MAV_FRAME"].get(item.frame)
        raise PlanError(f"{_describe(item)}: frame {item.frame} ({entry.name if entry else '?'}) is not flown "
                        "(relative or AMSL global frames only)")
    if not (_finite(item.x) and _finite(item.y) and _finite(alt)):
        raise PlanError(f"{_describe(item)}: latitude, longitude and altitude must be numbers")
    if item.x == 0.0 and item.y == 0.0:
        north, east = (here[0], here[1]) if here is not None else (0.0, 0.0)
    else:
        lat0 = math.radians(home[0])
        north = math.radians(item.x - home[0]) * EARTH_RADIUS_M
        east = math.radians(item.y - home[1]) * EARTH_RADIUS_M * math.cos(lat0)
    return (north, east, -alt)


def route_trajectory(route: Route, start_ned_m: tuple[float, float, float], accel_mps2: float) -> Trajectory:
    """The route flown from ``start_ned_m`` (where the take-off ends) as a trajectory (NED, m).

    A piecewise cubic Hermite spline (scipy's ``CubicHermiteSpline``) through every point: it stops (at
    rest) at the start, at a point with a hold (for the hold) and at the last; it passes the others with
    the mean of the legs' velocities (the corner smoothed around the point, through it; a reversal stops
    there). Decision: each leg takes its distance over its speed, stretched until the spline's speed stays
    within the leg's speed and its acceleration within ``accel_mps2`` (``mission.route_accel_mps2``).
    """
    pts = [np.asarray(start_ned_m, dtype=float)]
    holds, speeds = [0.0], [0.0]
    for p in route.points:
        q = np.asarray(p.ned_m, dtype=float)
        if np.linalg.norm(q - pts[-1]) < SAME_POINT_M:
            holds[-1] += p.hold_s
            continue
        pts.append(q)
        holds.append(p.hold_s)
        speeds.append(p.speed_mps)
    vel = [np.zeros(3) for _ in pts]
    for i in range(1, len(pts) - 1):
        if holds[i] == 0.0:
            u_in = (pts[i] - pts[i - 1]) / np.linalg.norm(pts[i] - pts[i - 1])
            u_out = (pts[i + 1] - pts[i]) / np.linalg.norm(pts[i + 1] - pts[i])
            vel[i] = 0.5 * (speeds[i] * u_in + speeds[i + 1] * u_out)
    t, knots, knot_vel = [0.0], [pts[0]], [vel[0]]
    if holds[0] > 0.0:
        t.append(holds[0])
        knots.append(pts[0])
        knot_vel.append(vel[0])
    for i in range(1, len(pts)):
        dur = _leg_duration(pts[i - 1], pts[i], vel[i - 1], vel[i], speeds[i], accel_mps2)
        t.append(t[-1] + dur)
        knots.append(pts[i])
        knot_vel.append(vel[i])
        if holds[i] > 0.0:
            t.append(t[-1] + holds[i])
            knots.append(pts[i])
            knot_vel.append(vel[i])
    if len(t) < 2:
        raise TrajectoryError("the route does not move")
    from scipy.interpolate import CubicHermiteSpline  # lazily (load_splines)

    spline = CubicHermiteSpline(np.array(t), np.array(knots), np.array(knot_vel), axis=0)
    vel_pp = spline.derivative()
    return Trajectory(spline, vel_pp, vel_pp.derivative(), t[-1])


def _leg_duration(p0: np.ndarray, p1: np.ndarray, v0: np.ndarray, v1: np.ndarray, speed_mps: float,
                  accel_mps2: float) -> float:
    """The time of a leg: distance / speed, stretched until its Hermite cubic's speed and acceleration fit."""
    dur = float(np.linalg.norm(p1 - p0)) / speed_mps
    s = np.linspace(0.0, 1.0, 41)[:, None]
    for _ in range(50):
        # the Hermite basis and its derivatives on the unit interval, scaled to the leg's time
        d = p1 - p0
        v = (6 * s - 6 * s ** 2) * d / dur + (1 - 4 * s + 3 * s ** 2) * v0 + (3 * s ** 2 - 2 * s) * v1
        a = (6 - 12 * s) * d / dur ** 2 + (6 * s - 4) * v0 / dur + (6 * s - 2) * v1 / dur
        over = max(float(np.linalg.norm(v, axis=1).max()) / speed_mps,
                   math.sqrt(float(np.linalg.norm(a, axis=1).max()) / accel_mps2))
        if over <= 1.0 + 1e-3:
            break
        dur *= min(over, 1.5)
    return dur
