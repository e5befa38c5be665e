"""The landing: the autopilot's land mode until it is accepted, then touchdown and disarm, bounded.

The waits are not interruptible (a signal during the landing lets it go on; a second one abandons it); past
``vehicle.land_timeout_s`` it says what it last saw and leaves the autopilot's own failsafe in charge. The flight
(``flight.py``) sets the phases around it. Decision: these lines log as the flight (logger
``esaf2c_offboard.flight``), where they were written first and where a user's log filter looks for them.
"""

from __future__ import annotations

import logging

from esaf2c_offboard.link import VehicleLink
from esaf2c_offboard.recovery import last_seen
from esaf2c_offboard.waits import VehicleWaits

log = logging.getLogger("esaf2c_offboard.flight")
#: after touchdown: how long the autopilot may take to disarm by itself, then how long after our DISARM (vehicle s)
AUTO_DISARM_S, DISARM_S = 3.0, 2.0


async def hold(link: VehicleLink, waits: VehicleWaits, delay_s: float) -> None:
    """Hold (the autopilot's hold mode) for ``delay_s`` of vehicle time: a swarm's stagger before it lands."""
    assert link.state.autopilot is not None
    await link.commands.set_mode(link.state.autopilot.hold_mode)
    await waits.pause(delay_s, interruptible=False)


async def land(link: VehicleLink, waits: VehicleWaits, timeout_s: float) -> str | None:
    """Land within ``timeout_s`` of vehicle time (``vehicle.land_timeout_s``): None once on the ground (disarmed,
    or said to be still armed), else why not, with what was last seen (logged as an error)."""
    vehicle = link.state
    autopilot = vehicle.autopilot
    assert autopilot is not None
    deadline = waits.deadline(timeout_s)
    while vehicle.mode != autopilot.land_mode and not vehicle.on_ground:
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
