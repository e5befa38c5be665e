"""The vehicle's home for vehicles that send HOME_POSITION only when asked (issue #25 item 5).

PX4 streams HOME_POSITION on some links only; MAVSDK asks for it with MAV_CMD_REQUEST_MESSAGE, and so does
:func:`wait_for_home`. Decision: it asks up to ``tries`` times, ``try_s`` wall seconds apart, then asks once
for GPS_GLOBAL_ORIGIN and falls back to it, or to the local frame's origin from the first
GLOBAL_POSITION_INT; ``VehicleState.home_source`` says which gave the home. Every wait is inside ``timeout_s``.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from esaf2c_offboard.link import VehicleLink
from esaf2c_offboard.link.wire import DIALECT


async def _until(pred: Callable[[], bool], timeout_s: float) -> bool:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while not pred():
        if loop.time() >= end:
            return False
        await asyncio.sleep(0.01)
    return True


async def wait_for_home(link: VehicleLink, timeout_s: float, tries: int = 3,
                        try_s: float = 1.0) -> tuple[float, float, float]:
    """The vehicle's home (lat, lon deg, alt AMSL m), asked for and waited on (module docstring), also set in
    ``link.state.home`` with ``home_source``; TimeoutError naming the three messages when none came in
    ``timeout_s`` wall s."""
    state = link.state
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    for _ in range(tries):
        if state.home is not None:
            break
        await link.commands.request_message(DIALECT.MAVLINK_MSG_ID_HOME_POSITION)
        await _until(lambda: state.home is not None, min(try_s, end - loop.time()))
        if loop.time() >= end:
            break
    if state.home is None and state.gps_origin is None and loop.time() < end:
        await link.commands.request_message(DIALECT.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
        await _until(lambda: state.gps_origin is not None or state.first_global_origin is not None,
                     min(try_s, end - loop.time()))
    if state.home is None:
        if state.gps_origin is not None:
            state.home, state.home_source = state.gps_origin, "GPS_GLOBAL_ORIGIN"
        elif state.first_global_origin is not None:
            state.home, state.home_source = state.first_global_origin, "GLOBAL_POSITION_INT"
        else:
            raise TimeoutError(f"no HOME_POSITION (asked {tries} times), GPS_GLOBAL_ORIGIN or GLOBAL_POSITION_INT "
                               f"within {timeout_s:g} s")
    return state.home
