"""How a flight ends: the landing (the autopilot's land mode until it is accepted, then touchdown and disarm,
bounded), or what a failsafe, an error or a signal asks for instead, through the :class:`Ending` view of the flight.

The landing's waits are not interruptible (a signal during the landing lets it go on; a second one abandons it);
past ``vehicle.land_timeout_s`` it says what it last saw and leaves the autopilot's own failsafe in charge.
"""

from __future__ import annotations

import logging
from typing import Protocol

from esaf2c_offboard.link import VehicleLink
from esaf2c_offboard.phases import Action, Phase
from esaf2c_offboard.recovery import Recovering, last_seen
from esaf2c_offboard.step import Failsafe
from esaf2c_offboard.stepper import Stepper
from esaf2c_offboard.waits import VehicleWaits

log = logging.getLogger(__name__)
#: after touchdown: how long the autopilot may take to disarm by itself, then how long after our DISARM (vehicle s)
AUTO_DISARM_S, DISARM_S = 3.0, 2.0


class Ending(Recovering, Protocol):
    """What the end of a flight uses of it: its stepper (a swarm's stagger) and where it says why the landing was
    not confirmed (None: landed, or no landing was asked for)."""

    stepper: Stepper
    land_failure: str | None


async def finish(flight: Ending, fs: Failsafe | None) -> bool:
    """The end of a flight that flew, after the failsafe ``fs`` (None: none): land unless ``fs`` holds or let the
    pilot have the vehicle (phase ``released``); True when it is on the ground."""
    if fs is None or fs.action == Action.LAND:
        return await land_flight(flight)
    if fs.action != Action.HOLD:
        flight.phase = Phase.RELEASED
    return flight.vehicle.on_ground


async def abort(flight: Ending, armed_by_us: bool) -> bool:
    """After an error or a signal: nothing to do before the app armed the vehicle (it exits at once); else land
    (or hold, as ``failsafe.signal_action`` says); True when it is on the ground."""
    vehicle = flight.vehicle
    if not armed_by_us or not vehicle.armed or vehicle.autopilot is None:
        flight.phase = Phase.RELEASED
        return vehicle.on_ground
    if flight.waits.signal is not None and flight.cfg.failsafe.signal_action == Action.HOLD:
        flight.phase = Phase.HOLD
        await flight.link.commands.set_mode(vehicle.autopilot.hold_mode)
        return vehicle.on_ground
    return await land_flight(flight)


async def land_flight(flight: Ending) -> bool:
    """Land (:func:`land`), after a swarm's stagger (hold for the stepper's ``land_delay_s``) unless a signal
    hurries it; True once on the ground, else ``flight.land_failure`` says why not."""
    delay = flight.stepper.land_delay_s
    autopilot = flight.vehicle.autopilot
    assert autopilot is not None
    if delay > 0.0 and flight.waits.signal is None and not flight.vehicle.on_ground:
        flight.phase = Phase.HOLD
        await flight.link.commands.set_mode(autopilot.hold_mode)
        await flight.waits.pause(delay, interruptible=False)
    flight.phase = Phase.LAND
    flight.land_failure = await land(flight.link, flight.waits, flight.cfg.vehicle.land_timeout_s)
    return flight.land_failure is None


async def land(link: VehicleLink, waits: VehicleWaits, timeout_s: float) -> str | None:
    """Land within ``timeout_s`` of vehicle time (``vehicle.land_timeout_s``): None once on the ground (disarmed,
    or said to be still armed), else why not, with what was last seen (logged as an error). Decision: an armed
    vehicle is put in its LAND mode first wherever it is, so one left armed ends in the autopilot's own landing."""
    vehicle = link.state
    autopilot = vehicle.autopilot
    assert autopilot is not None
    deadline = waits.deadline(timeout_s)
    # armed, LAND is asked for even on the ground: a signal just after arming found the vehicle "on the ground"
    # while it had lifted off, its disarm was refused ("not landed") and it was left armed in HOLD
    while vehicle.mode != autopilot.land_mode and (vehicle.armed or not vehicle.on_ground):
        await link.commands.set_mode(autopilot.land_mode)
        if await waits.wait_until(lambda: vehicle.mode == autopilot.land_mode or vehicle.on_ground, 1.0,
                                  interruptible=False):
            break
        if deadline.passed():
            return not_landed(link, f"vehicle did not accept {autopilot.land_mode} within "
                                    f"vehicle.land_timeout_s = {timeout_s:g} s")
    log.info("landing")
    if not await waits.wait_until(lambda: vehicle.on_ground, deadline.remaining_s(), interruptible=False):
        return not_landed(link, f"not landed within vehicle.land_timeout_s = {timeout_s:g} s")
    if vehicle.armed and not await waits.wait_until(lambda: not vehicle.armed, AUTO_DISARM_S, interruptible=False):
        await link.commands.disarm()
        await waits.wait_until(lambda: not vehicle.armed, DISARM_S, interruptible=False)
    log.info("landed%s", "" if not vehicle.armed else " (still armed)")
    return None


def not_landed(link: VehicleLink, why: str) -> str:
    """The landing was not confirmed: ``why`` and what was last seen; the autopilot's own failsafe is in charge."""
    failure = f"{why} (last seen: {last_seen(link.state)})"
    log.error("%s; exiting, the autopilot's own failsafe in charge", failure)
    return failure
