"""The take-off as flown: the climb that a :class:`~esaf2c_offboard.takeoff.Takeoff` has begun, started and watched.

``takeoff.py`` says who climbs and when the altitude is reached (pure); this starts the climb (the controllers on
its track, or MAV_CMD_NAV_TAKEOFF) and waits for the altitude, bounded by ``vehicle.takeoff_timeout_s``. The
flight (``flight.py``) sets the phases around it.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from esaf2c_offboard.link import VehicleLink
from esaf2c_offboard.step import StepPipeline
from esaf2c_offboard.takeoff import Takeoff, TakeoffState
from esaf2c_offboard.waits import FlightError, VehicleWaits

log = logging.getLogger(__name__)


async def start_climb(to: Takeoff, link: VehicleLink, pipeline: StepPipeline) -> None:
    """Start the climb ``to`` has begun: ``pipeline`` follows its track (the controllers climb straight up), else
    the autopilot is sent NAV_TAKEOFF (a FlightError when it refuses); in the case the mission clock starts with
    the climb."""
    alt = to.alt_m
    assert alt is not None
    if to.track is not None:
        pipeline.follow(to.track)
        log.info("taking off to %.2f m: the controllers climb straight up", alt)
        return
    if to.in_case:
        pipeline.restart_clock(to.start_s)
    log.info("taking off to %.2f m with MAV_CMD_NAV_TAKEOFF", alt)
    if not await link.commands.takeoff(alt):
        raise FlightError(f"MAV_CMD_NAV_TAKEOFF to {alt:.2f} m refused")


async def reach_altitude(to: Takeoff, waits: VehicleWaits, stopped: Callable[[], bool]) -> bool:
    """Wait until the take-off ``to`` reaches its altitude (True) or ``stopped()`` (False: a failsafe or the
    mission's end, which the mission loop acts on); a FlightError past ``vehicle.takeoff_timeout_s``."""
    vehicle = waits.vehicle

    def over() -> bool:
        p = vehicle.position
        done = to.update(p.pos_ned_m if p is not None else None, waits.loop_now()) == TakeoffState.REACHED
        return done or stopped()

    await waits.wait_until(over, to.timeout_s)
    if to.state != TakeoffState.REACHED:
        if stopped():
            return False
        raise FlightError(f"take-off to {to.alt_m:.2f} m not reached within {to.timeout_s:g} s")
    log.info("take-off: %.2f m reached after %.2f s", to.alt_m, to.duration_s)
    return True
