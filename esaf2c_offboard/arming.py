"""Getting the vehicle ready, as MAVSDK's offboard example does: connect, a valid position, one source only,
OFFBOARD / GUIDED and arm.

Each step is bounded (:class:`~esaf2c_offboard.waits.VehicleWaits`) and ends in a
:class:`~esaf2c_offboard.waits.FlightError` naming what was not reached; the flight (``flight.py``) sets the
phases around them.
"""

from __future__ import annotations

import logging

from esaf2c_offboard.config import VehicleConfig
from esaf2c_offboard.link import VehicleLink
from esaf2c_offboard.link.vehicle import VehicleState
from esaf2c_offboard.waits import FlightError, VehicleWaits

log = logging.getLogger(__name__)


async def connect(link: VehicleLink, waits: VehicleWaits, timeout_s: float) -> None:
    """Wait for the vehicle's HEARTBEAT (``link.connect_timeout_s``); :class:`Interrupted` on a signal first."""
    try:
        autopilot = await waits.unless_signalled(link.connect(timeout_s))
    except TimeoutError as exc:
        raise FlightError(str(exc)) from None
    log.info("connected to %s, mode %s", autopilot.name, link.state.mode or "?")
    refuse_second_source(link.state)


async def wait_for_position(waits: VehicleWaits, timeout_s: float) -> None:
    """Wait for a valid LOCAL_POSITION_NED (``vehicle.position_timeout_s``, on the wall clock until the vehicle's
    has started); a FlightError after it, or when a second source was heard after the connect."""
    v = waits.vehicle
    if not await waits.wait_until(lambda: v.position is not None or v.source_conflict is not None, timeout_s,
                                  wall_fallback=True):
        raise FlightError(f"no valid LOCAL_POSITION_NED within {timeout_s:g} s")
    refuse_second_source(v)     # a second source heard after the connect (the forger never sends a position)


def refuse_second_source(vehicle: VehicleState) -> None:
    """Before arming, two sources claiming the vehicle end the flight with the link's one line naming both
    and the setting that picks one; after arming the link keeps the locked source and counts the other."""
    if vehicle.source_conflict:
        raise FlightError(vehicle.source_conflict)


async def enter_offboard_and_arm(link: VehicleLink, waits: VehicleWaits, cfg: VehicleConfig) -> None:
    """Ask for OFFBOARD / GUIDED (checked in the HEARTBEAT), then arm, each retried every
    ``vehicle.arm_retry_s`` until both hold or ``vehicle.ready_timeout_s`` has passed (a FlightError naming the
    mode, the arming and the autopilot's last message)."""
    vehicle = link.state
    autopilot = vehicle.autopilot
    assert autopilot is not None
    want, timeout = autopilot.offboard_mode, cfg.ready_timeout_s
    deadline = waits.deadline(timeout)
    while True:
        refuse_second_source(vehicle)
        if vehicle.mode != want:
            await link.commands.set_mode(want)
            await waits.wait_until(lambda: vehicle.mode == want, 1.0)
        if vehicle.mode == want and not vehicle.armed:
            await link.commands.arm()
            await waits.wait_until(lambda: vehicle.armed, 1.0)
        if vehicle.mode == want and vehicle.armed:
            log.info("%s and armed", want)
            return
        if deadline.passed():
            last = vehicle.statustexts[-1] if vehicle.statustexts else "none"
            raise FlightError(f"vehicle not ready within vehicle.ready_timeout_s = {timeout:g} s "
                              f"(mode {vehicle.mode or '?'}, armed {vehicle.armed}; last autopilot message: {last})")
        await waits.pause(cfg.arm_retry_s)
