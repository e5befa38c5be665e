"""``mission.source = "vehicle"``: the mission stored on the vehicle, downloaded, as a route about its home.

The one module of the mission package that talks to the vehicle: the mission protocol
(``link.mission_protocol``) and the home (``link.home``) underneath, :func:`~esaf2c_offboard.mission.plan.
mission_from_items` on top.
"""

from __future__ import annotations

import logging

from esaf2c_offboard.link import ARDUPILOT, VehicleLink
from esaf2c_offboard.link.home import wait_for_home
from esaf2c_offboard.link.mission_protocol import MissionDownloadError
from esaf2c_offboard.mission.plan import PlanError, Route, mission_from_items

log = logging.getLogger(__name__)


async def download_route(link: VehicleLink, timeout_s: float, cruise_mps: float) -> Route:
    """The vehicle's mission as a route (``mission.download_timeout_s`` for the download and for the home).

    ArduPilot's item 0 is its home, not a place to fly: it is dropped. The route's local frame is the
    vehicle's, whose origin is taken to be its home (as the plan's is its planned home). A download that fails
    or an item the app cannot fly is a :class:`MissionDownloadError` whose message starts ``mission.source =
    "vehicle":``.
    """
    vehicle = link.state
    try:
        items = await link.download_mission(timeout_s)
        home = await wait_for_home(link, timeout_s)
        if vehicle.autopilot == ARDUPILOT and items and items[0].seq == 0:
            items = items[1:]
        route = mission_from_items(items, home, cruise_mps)
    except (MissionDownloadError, TimeoutError, PlanError) as exc:
        raise MissionDownloadError(f"mission.source = \"vehicle\": {exc}") from None
    log.info("the vehicle's mission: %d items, %d points to fly, home %.7f %.7f %.1f m (%s)", len(items),
             len(route.points), *home, vehicle.home_source)
    return route
