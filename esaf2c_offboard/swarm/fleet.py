"""The swarm's flights: one :class:`~esaf2c_offboard.flight.Flight` per vehicle, sharing a frame and a guard.

Each vehicle keeps the single-vehicle state machine and failsafes (its own link, its own clock),
flying the mission about its formation slot in the common frame (``formation``). What the swarm
adds: every vehicle waits for all homes before it flies (the frame is fixed once); a control step
checks the separation guard before it sends; a vehicle's failsafe lands the others when
``swarm.on_vehicle_failsafe = "land_all"``; take-off and landing are staggered by ``swarm.stagger_s``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import replace

import numpy as np

from esaf2c_offboard.config import AppConfig, SwarmConfig
from esaf2c_offboard.flight import ZERO, Flight, FlightError, _Step
from esaf2c_offboard.link import VehicleLink
from esaf2c_offboard.log import FlightLog
from esaf2c_offboard.mission import Mission
from esaf2c_offboard.phases import Action, Phase
from esaf2c_offboard.swarm.formation import (
    Vec3,
    formation_slots,
    home_offsets_ned,
    separation,
)

log = logging.getLogger(__name__)
#: a braking vehicle resumes only once the predicted distance clears ``min_separation_m`` by this factor
RELEASE_MARGIN = 1.25


class Swarm:
    """What the vehicles share: the common frame, the latest common-frame states, the guard's counts."""

    def __init__(self, cfg: AppConfig, n: int) -> None:
        self.cfg = cfg
        self.scfg: SwarmConfig = cfg.swarm
        self.n = n
        self.slots = formation_slots(cfg.swarm, n)
        self.homes: list[tuple[float, float, float] | None] = [None] * n
        self.gone = [False] * n                 # flights that ended before the frame was fixed
        self.offsets: list[Vec3] | None = None  # home i in the common frame, NED m
        self.pos = np.zeros((n, 3))
        self.vel = np.zeros((n, 3))
        self.flying = np.zeros(n, dtype=bool)
        self.min_separation_m = math.inf
        self.separation_holds = 0
        self.flights: list[SwarmFlight] = []
        self.landing_all: str | None = None

    def frame_ready(self) -> bool:
        """Fix the common frame once every vehicle still flying has reported its home; True once fixed."""
        if self.offsets is None and all(h is not None or g for h, g in zip(self.homes, self.gone)):
            known = [h for h in self.homes if h is not None]
            if known:
                mean = home_offsets_ned(known)
                it = iter(mean)
                self.offsets = [next(it) if h is not None else (0.0, 0.0, 0.0) for h in self.homes]
                log.info("swarm frame fixed: homes at %s m", ", ".join(
                    f"({o[0]:.1f}, {o[1]:.1f}, {o[2]:.1f})" for o in self.offsets))
        return self.offsets is not None

    def local_config(self, i: int) -> AppConfig:
        """Vehicle ``i``'s config in its local frame: the mission about its slot, the common geofence."""
        assert self.offsets is not None
        (on, oe, od), (sn, se, sd) = self.offsets[i], self.slots[i]
        m, f = self.cfg.mission, self.cfg.failsafe
        points = tuple(replace(p, x_m=p.x_m + sn - on, y_m=p.y_m + se - oe, alt_m=p.alt_m - sd + od) for p in m.points)
        c = m.sine_center_m
        mission = replace(m, points=points, sine_center_m=(c[0] + sn - on, c[1] + se - oe, c[2] - sd + od))
        fence = replace(f, fence_north_m=(f.fence_north_m[0] - on, f.fence_north_m[1] - on),
                        fence_east_m=(f.fence_east_m[0] - oe, f.fence_east_m[1] - oe),
                        fence_alt_max_m=f.fence_alt_max_m + od)
        return replace(self.cfg, mission=mission, failsafe=fence)

    def vehicle_failsafe(self, i: int, reason: str) -> None:
        """Vehicle ``i`` failed (``reason``): with ``on_vehicle_failsafe = "land_all"`` every other vehicle lands."""
        if self.scfg.on_vehicle_failsafe != "land_all" or self.landing_all or reason.startswith(("signal:", "swarm:")):
            return
        self.landing_all = f"vehicle {i}: {reason}"
        log.warning("vehicle %d failsafe %s: landing all (swarm.on_vehicle_failsafe = land_all)", i, reason)
        for f in self.flights:
            if f.index != i:
                f.land_for_swarm(f"swarm:{reason}@{i}")

    def request_stop(self, name: str) -> None:
        """Ctrl-C / SIGTERM: every vehicle lands (or holds, as ``failsafe.signal_action`` says)."""
        for f in self.flights:
            f.request_stop(name)


class SwarmFlight(Flight):
    """Vehicle ``index`` of a :class:`Swarm`: the single-vehicle flight with the swarm's frame, guard and policy."""

    def __init__(self, cfg: AppConfig, link: VehicleLink, flight_log: FlightLog, swarm: Swarm, index: int) -> None:
        super().__init__(cfg, link, flight_log)
        self.swarm = swarm
        self.index = index
        self.separation_holds = 0
        self._braking = False
        swarm.flights.append(self)

    async def run(self):  # type: ignore[no-untyped-def]
        """The flight; a flight that ends before the frame is fixed no longer holds the others back."""
        try:
            result = await super().run()
        finally:
            self.swarm.gone[self.index] = True
            self.swarm.flying[self.index] = False
        if result.exit_code != 0:
            self.swarm.vehicle_failsafe(self.index, result.exit_reason)
        result.summary.update(vehicle=self.index, system_id=self.link.target_system,
                              separation_holds=self.separation_holds)
        return result

    async def _wait_for_position(self) -> None:
        await super()._wait_for_position()
        sw = self.swarm
        timeout = sw.scfg.home_timeout_s
        if not await self._wait_until(lambda: self.vehicle.home is not None, timeout):
            raise FlightError(f"no HOME_POSITION within swarm.home_timeout_s = {timeout:g} s")
        sw.homes[self.index] = self.vehicle.home
        if not await self._wait_until(sw.frame_ready, timeout):
            raise FlightError(f"not every vehicle reported its home within swarm.home_timeout_s = {timeout:g} s")
        self.cfg = sw.local_config(self.index)
        p = self.vehicle.position
        assert p is not None
        self.mission = Mission(self.cfg.mission, p.pos_ned_m)

    async def _enter_offboard_and_arm(self) -> None:
        await self._sleep_vehicle(self.index * self.swarm.scfg.stagger_s)
        await super()._enter_offboard_and_arm()

    async def _land(self) -> bool:
        wait = self.index * self.swarm.scfg.stagger_s
        autopilot = self.vehicle.autopilot
        if wait > 0.0 and self.signal is None and autopilot is not None and not self.vehicle.on_ground:
            self.phase = Phase.HOLD
            await self.link.commands.set_mode(autopilot.hold_mode)
            await self._wait_until(lambda: False, wait, interruptible=False)
        return await super()._land()

    def land_for_swarm(self, reason: str) -> None:
        """Another vehicle's failsafe lands this one: a LAND failsafe in flight, as Ctrl-C before it; nothing when it
        is landing already or its own failsafe has it."""
        if self.phase == Phase.CONTROL:
            self._trip(reason, Action.LAND)
        elif self.phase in (Phase.CONNECT, Phase.WAIT_POSITION, Phase.PRESTREAM, Phase.ARMING, Phase.ARMING_QUIET,
                            Phase.TAKEOFF):
            self.request_stop("swarm_land")

    def _trip(self, reason: str, action: str) -> None:
        first = self.failsafe is None
        super()._trip(reason, action)
        if first:
            self.swarm.vehicle_failsafe(self.index, reason)

    def _check_separation(self, step: _Step) -> bool:
        """Separation guard: a predicted distance to another vehicle under ``swarm.min_separation_m`` within
        ``swarm.horizon_s``: zero velocity (brake, then hold) until it clears by ``RELEASE_MARGIN``; each
        hold is logged and counted. Both vehicles of a conflict see it, so both brake."""
        sw = self.swarm
        assert sw.offsets is not None
        o = sw.offsets[self.index]
        p = step.pos.pos_ned_m
        sw.pos[self.index] = (p[0] + o[0], p[1] + o[1], p[2] + o[2])
        sw.vel[self.index] = step.pos.vel_ned_mps
        sw.flying[self.index] = True
        limit = sw.scfg.min_separation_m * (RELEASE_MARGIN if self._braking else 1.0)
        conflict, least = separation(self.index, sw.pos, sw.vel, sw.flying, limit, sw.scfg.horizon_s)
        sw.min_separation_m = min(sw.min_separation_m, least)
        if not conflict:
            if self._braking:
                log.info("vehicle %d: separation clear, resuming", self.index)
                self._braking = False
            return False
        if not self._braking:
            self._braking = True
            self.separation_holds += 1
            sw.separation_holds += 1
            log.warning("vehicle %d: predicted separation under %.2f m (now %.2f m): braking and holding",
                        self.index, sw.scfg.min_separation_m, least)
        self.path.hold(ZERO)
        sent, _ = self.link.send_velocity_ned(ZERO)
        self._record(step.t_m, step.pos, step.u_raw, sent, None, Phase.SEPARATION, step.ref, step.e, step.edot)
        return True

    STEP = (*Flight.STEP[:-1], _check_separation, Flight._send)
