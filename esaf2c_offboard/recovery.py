"""The mission loop, the failsafe actions' bodies and what was last seen of the vehicle: what the flight
(``flight.py``, the sequencer) does while the mission flies and when it cannot go on as planned, through the
:class:`Recovering` view of it.

HOLD switches to the autopilot's hold mode, a pilot's mode is left alone (no more setpoints); both may wait for
OFFBOARD / GUIDED to be handed back (``failsafe.resume_on_mode_return``). A rebooted vehicle (``wait``) is
commanded nothing until the pilot arms it and hands the mode back.
"""

from __future__ import annotations

import logging
from typing import Protocol

from esaf2c_offboard.link import VehicleLink
from esaf2c_offboard.link.vehicle import VehicleState
from esaf2c_offboard.link.wire import DIALECT
from esaf2c_offboard.phases import Action, Phase
from esaf2c_offboard.step import Failsafe, FailsafeReason
from esaf2c_offboard.stepper import Flying

log = logging.getLogger(__name__)


class Recovering(Flying, Protocol):
    """What the failsafe actions use of the flight: its link, its phase, the failsafe that has it (None: none) and
    the labels of those that tripped (and, as every stepper, its waits)."""

    link: VehicleLink
    phase: Phase
    failsafe: Failsafe | None
    failsafe_history: list[str]

    async def request_rates(self) -> None: ...


async def fly_mission(flight: Recovering) -> None:
    """Fly until the mission's end or a failsafe that ends it. On each wake (``VehicleWaits.wake``) a signal heard
    outside a control step becomes a failsafe (``failsafe.signal_action``); a failsafe acts (:func:`recover`)
    and, when the pilot hands the mode back, control resumes."""
    assert flight.pipeline is not None
    while True:
        await flight.waits.woken()
        if flight.pipeline.mission_done:
            log.info("mission complete")
            return
        signal = flight.waits.signal
        if signal is not None and flight.failsafe is None:
            flight.failsafe = Failsafe(FailsafeReason.SIGNAL, Action(flight.cfg.failsafe.signal_action),
                                       flight.vehicle.now_s(), signal)
            flight.failsafe_history.append(flight.failsafe.label)
        fs = flight.failsafe
        if fs is None:
            continue
        log.warning("failsafe: %s -> %s", fs.label, fs.action)
        if await recover(flight, fs):
            flight.failsafe = None
            continue
        return


async def recover(flight: Recovering, fs: Failsafe) -> bool:
    """Act on a failsafe; True when control resumes (the pilot handed the mode back)."""
    autopilot = flight.vehicle.autopilot
    assert autopilot is not None
    if fs.action in (Action.LAND, Action.EXIT):
        return False
    if fs.action == Action.WAIT:
        return await wait_for_restarted_vehicle(flight)
    if fs.action == Action.HOLD:
        flight.phase = Phase.HOLD
        await flight.link.commands.set_mode(autopilot.hold_mode)
    else:
        log.warning("pilot took the vehicle (mode %s): no more setpoints", flight.vehicle.mode)
        flight.phase = Phase.RELEASED
    if not flight.cfg.failsafe.resume_on_mode_return or flight.waits.signal is not None:
        return False
    return await wait_for_hand_back(flight, flight.cfg.failsafe.mode_return_wait_s)


async def wait_for_restarted_vehicle(flight: Recovering) -> bool:
    """``on_vehicle_restart = "wait"``: command nothing until the pilot hands the rebooted vehicle back.

    The reboot reset the autopilot's message intervals, so they are asked for again. Control resumes only when
    the pilot has armed it and handed OFFBOARD / GUIDED back; the app never arms a vehicle that rebooted.
    Mission time resumes where the reboot stopped it, in the local frame the autopilot reports now.
    """
    assert flight.vehicle.autopilot is not None and flight.pipeline is not None
    flight.phase = Phase.RELEASED
    log.warning("vehicle rebooted: commanding nothing until it is armed and %s is handed back",
                flight.vehicle.autopilot.offboard_mode)
    flight.pipeline.vehicle_restarted()
    await flight.request_rates()
    return flight.waits.signal is None and await wait_for_hand_back(flight, flight.cfg.failsafe.restart_wait_s)


async def wait_for_hand_back(flight: Recovering, timeout_s: float) -> bool:
    """Stream zero velocity (phase ``wait_mode``) until OFFBOARD / GUIDED is handed back, armed, with a fresh
    position, in a HEARTBEAT newer than the wait's start; True then (phase ``control``), False after
    ``timeout_s`` of vehicle time. PX4 accepts OFFBOARD only while setpoints stream."""
    vehicle, autopilot, pipeline = flight.vehicle, flight.vehicle.autopilot, flight.pipeline
    assert autopilot is not None and pipeline is not None
    flight.phase = Phase.WAIT_MODE
    log.info("waiting up to %g s for %s to be handed back", timeout_s, autopilot.offboard_mode)
    mark = vehicle.heartbeat_wall_s
    away = [vehicle.mode != autopilot.offboard_mode]  # already out of it (our HOLD, the pilot's mode)

    def handed_back() -> bool:
        if vehicle.heartbeat_wall_s <= mark:
            return False
        if vehicle.mode != autopilot.offboard_mode:
            away[0] = True
            return False
        p = vehicle.position
        fresh = p is not None and vehicle.now_s() - p.t_s <= flight.cfg.failsafe.position_max_age_s
        return away[0] and vehicle.armed and fresh

    back = await flight.waits.wait_until(handed_back, timeout_s)
    if back:
        log.info("%s handed back: resuming control", autopilot.offboard_mode)
        pipeline.resume()   # it hovered under the autopilot: nothing in flight, no derivative kick
        flight.phase = Phase.CONTROL
    return back


def last_seen(v: VehicleState) -> str:
    """What was last seen of the vehicle: mode, armed, altitude (m, up), landed state, the position's age (s)."""
    p = v.position
    state = DIALECT.enums["MAV_LANDED_STATE"].get(v.landed_state)
    where = f"altitude {-p.pos_ned_m[2]:.2f} m, position {v.now_s() - p.t_s:.1f} s old" if p else "no position"
    return f"mode {v.mode or '?'}, armed {v.armed}, {where}, landed state {state.name if state else v.landed_state}"
