"""The swarm's flights: a :class:`~esaf2c_offboard.flight.Flight` per vehicle on a :class:`SwarmVehicle` stepper,
one batched control path for all.

Each vehicle keeps the single-vehicle sequencer and its step pipeline's failsafes (its own link, its own clock),
flying the mission about its formation slot in the common frame (``formation``). Its control steps
are batched: the swarm steps once every vehicle has a new position, or ``swarm.gather_s`` after the
first new one (:meth:`Swarm.position_arrived`). A step runs each vehicle's pipeline checks before the control
path (``StepPipeline.before``), then one :class:`BatchControlPath` step over the vehicles that passed (a fuzzy
controller's three axes as one stacked batch, PID one batch per axis; each vehicle with its own dt and
mission time, the others untouched), then the avoidance hook (:meth:`Swarm.avoid`), then each vehicle's checks
after it, the separation guard and the send (``StepPipeline.after``); the slot tracker, the online estimate and the
logs follow once every setpoint is out. Between positions a swarm clock ticks the vehicles whose
positions stopped, so their stale failsafe runs as in a single flight.
What the swarm adds: every vehicle waits for all homes before it flies (the frame is fixed
once); the separation guard; a vehicle's failsafe lands the others when
``swarm.on_vehicle_failsafe = "land_all"``; take-off and landing are staggered by ``swarm.stagger_s``.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import math
import time
from dataclasses import replace
from typing import TYPE_CHECKING, cast

import numpy as np

from esaf2c_offboard.config import AppConfig, SwarmConfig, controller_params
from esaf2c_offboard.control import AXES
from esaf2c_offboard.control.base import BatchAxisController, ControllerState
from esaf2c_offboard.control.batch import BatchFuzzySlidingModeController
from esaf2c_offboard.control.esaf2c import FuzzyConfig
from esaf2c_offboard.control.factory import batch_controller_from_config
from esaf2c_offboard.control.path import BatchControlPath, VehiclePath
from esaf2c_offboard.flight import Flight
from esaf2c_offboard.link import VehicleLink
from esaf2c_offboard.link.home import wait_for_home
from esaf2c_offboard.link.telemetry import Position
from esaf2c_offboard.log import FlightLog
from esaf2c_offboard.mission import Mission, MissionTable
from esaf2c_offboard.phases import Action, Phase
from esaf2c_offboard.report import FlightResult, SwarmPlace
from esaf2c_offboard.step import ZERO, Failsafe, FailsafeReason, StepRecord
from esaf2c_offboard.stepper import Flying, wall_deadlines
from esaf2c_offboard.swarm.avoidance import AvoidanceSettings, avoid
from esaf2c_offboard.swarm.formation import (
    SlotTracker,
    Vec3,
    formation_slots,
    home_conflicts,
    home_offsets_ned,
    on_leash,
    separations,
    transit_duration_s,
    transit_layers_m,
    transit_leashed,
    transit_reference,
)
from esaf2c_offboard.waits import FlightError

if TYPE_CHECKING:   # a swarm of one process never loads the board
    from esaf2c_offboard.swarm.board import BoardPicture, SwarmBoard

log = logging.getLogger(__name__)
#: a transit's top stays this far under the geofence's ceiling (its layer lowered if need be), m
TRANSIT_CEILING_M = 0.5
#: the flight phases whose ticks are control steps of the batch
_STEPPED = (Phase.CONTROL, Phase.TAKEOFF)
#: one tick of a vehicle: its flight, its position (None before one), fresh, the tick's time (s, the loop's clock)
Tick = tuple["SwarmVehicle", Position | None, bool, float]


#: vehicles whose online response estimates are refitted in the same step (a fit of 8 vehicles' 3 axes over
#: the 4 s window costs about 3 ms here, of 50 vehicles 13 ms: one such step a second was the swarm's p99 latency)
FIT_GROUP = 8


def fit_phases(n: int, refit_s: float, period_s: float) -> np.ndarray:
    """Each vehicle's refit offset (samples): groups of :data:`FIT_GROUP` vehicles spread evenly over the refit
    period. Decision: a vehicle's first estimate and each later one come up to a refit period later than alone;
    its numbers depend on its index in the swarm, never on what the others fly."""
    groups = -(-n // FIT_GROUP)
    every = max(round(refit_s / period_s), 1)
    return (np.arange(n) // FIT_GROUP) * every // groups


class Swarm:
    """What the vehicles share: the common frame, the batched control path and its clock, the guard's counts.

    ``n`` vehicles, rows 0 .. n - 1 of its arrays; in a swarm flown by several processes (``swarm.processes``,
    :mod:`~esaf2c_offboard.swarm.processes`) they are vehicles ``first`` .. ``first + n - 1`` of ``total``, and the
    ``board`` holds the others: the frame is fixed from every home on it, and the avoidance and the guard see every
    vehicle of it (:meth:`_widen`). Everything a user sees or that depends on a vehicle's index (slots, transit
    layers, stagger, refit phases, logs, the summary) uses the vehicle's index in the whole swarm
    (:meth:`vehicle`)."""

    def __init__(self, cfg: AppConfig, n: int, first: int = 0, total: int | None = None,
                 board: SwarmBoard | None = None) -> None:
        self.cfg = cfg
        self.scfg: SwarmConfig = cfg.swarm
        self.n = n
        self.first = first
        self.total = n if total is None else total
        self.board = board
        self._own = slice(first, first + n)   # this process's rows of the whole swarm's
        self.slots = formation_slots(cfg.swarm, self.total)[self._own]
        self.homes: list[tuple[float, float, float] | None] = [None] * n
        self.gone = [False] * n                 # flights that ended before the frame was fixed
        self.offsets: list[Vec3] | None = None  # home i in the common frame, NED m
        self.pos = np.zeros((n, 3))
        self.vel = np.zeros((n, 3))
        self.flying = np.zeros(n, dtype=bool)
        self.min_separation_m = math.inf
        self.separation_holds = 0
        #: the homes' conflicts (:func:`home_conflicts`) found when the frame was fixed: the swarm refuses to fly
        self.refused: list[str] = []
        self.avoidance = AvoidanceSettings.from_config(cfg.swarm, cfg.vehicle, 1.0 / cfg.loop.rate_hz)
        self.avoid_steps = 0        # vehicle steps whose setpoint the avoidance changed, and of those it could
        self.avoid_unresolved = 0   # not keep clear of every neighbour (the guard underneath then)
        self.guard_steps = 0        # vehicle steps the separation guard braked or held
        #: per vehicle, its slot (where its mission ends, common frame, NED m; NaN until its mission starts)
        self.slot_ned_m = np.full((n, 3), np.nan)
        self.tracker = SlotTracker(n, cfg.swarm.slot_tolerance_m, cfg.swarm.max_hold_s)
        #: per vehicle, its transit (:meth:`begin_transit`): local NED m from ``transit_from`` to ``transit_to``
        #: (the mission's first reference), ``transit_up_m`` above, ``transit_s`` long (0: none, or not begun)
        self.transit_s = np.zeros(n)
        self.transit_from = np.zeros((n, 3))
        self.transit_to = np.zeros((n, 3))
        self.transit_up_m = np.zeros(n)
        self.transit_drop_s = np.zeros(n)   # the length of each transit's descent (s)
        self.transit_wait_s = np.zeros(n)   # how long each transit waited for its vehicle (s)
        self._waiting = np.zeros(n, dtype=bool)   # the transits waiting in this batch step, at these mission times
        self._wait_t_m = np.zeros(n)
        self._here = np.zeros((n, 3))   # the batch step's positions (local NED m), the transits' leash
        self._transit_decided = np.zeros(n, dtype=bool)
        limits = cfg.vehicle.velocity_limits()
        self._climb_mps = min(cfg.swarm.transit_speed_mps, limits.up_mps, limits.down_mps)
        self.flights: list[SwarmVehicle] = []
        self.landing_all: str | None = None
        #: the batch controllers across the vehicles (one for the three axes of a fuzzy controller, else one per
        #: axis), and the batch form of the control path
        configs = [controller_params(cfg, a) for a in AXES]
        settings = cfg.loop.path_settings(cfg.vehicle.velocity_limits(), cfg.vehicle.max_accel_mps2)
        phases = fit_phases(self.total, settings.estimator.refit_s, settings.period_s)[self._own]
        self.axis_controllers: list[BatchAxisController]
        if all(isinstance(c, FuzzyConfig) for c in configs) and len({(type(c), c.t_norm) for c in configs}) == 1:
            self.axis_controllers = [BatchFuzzySlidingModeController.stacked(configs, n)]
            self.path = BatchControlPath(settings, [[], [], []], n, fit_phase=phases,
                                         joint=[(slice(None), self.axis_controllers[0])])
        else:
            self.axis_controllers = [batch_controller_from_config(c, n, a) for c, a in zip(configs, AXES)]
            self.path = BatchControlPath(settings, [[(slice(None), c)] for c in self.axis_controllers], n,
                                         fit_phase=phases)
        self.batch_steps = 0    # batch steps of the control path, and the vehicle steps they held
        self.vehicle_steps = 0
        self._pending: list[tuple[SwarmVehicle, StepRecord]] = []
        self._unlogged: list[tuple[SwarmVehicle, StepRecord, Vec3, float | None, Phase]] = []
        self._states: list[list[ControllerState]] | None = None
        self._conflict = np.zeros(n, dtype=bool)
        self._braking = np.zeros(n, dtype=bool)   # braking for the separation guard, until it clears
        self._suspect = np.zeros(n, dtype=bool)
        self._adjusted = np.zeros(n, dtype=bool)   # the avoidance changed its setpoint in the last batch step
        self._rx_ns = np.zeros(n, dtype=np.int64)  # each vehicle's newest stepped position's arrival (perf ns)
        self._speed = np.ones(n)                   # and its clock's speed (vehicle s per wall s)
        self._table: MissionTable | None = None
        self._least = np.full(n, math.inf)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._scheduled = False
        self._timer: asyncio.TimerHandle | None = None
        self._arrived: set[int] = set()   # vehicles with a position not stepped yet (vehicle clock)
        self._first_arrival_s = self._last_arrival_s = 0.0   # monotonic s, of the gather under way
        self.ticking = 0                  # vehicles the clock ticks now
        self._signals = 0                 # stop signals this process got, and stops acted on (with the board's)
        self._stops_acted = 0
        self._dead_s = np.zeros(n)        # each vehicle's path's dead time at its last batch step, s
        self._picture: BoardPicture | None = None   # the board as read for this batch step, and the others'
        self._foreign_age_s = np.zeros(self.total)   # positions' ages then (s of their clocks)

    def vehicle(self, i: int) -> int:
        """Row ``i``'s index in the whole swarm."""
        return self.first + i

    # -- the frame and the policy ----------------------------------------------------------
    def set_home(self, i: int, home: tuple[float, float, float] | None, gone: bool = False) -> None:
        """Vehicle ``i``'s home (lat, lon deg, alt AMSL m), or its flight ended (``gone``): here and on the board."""
        if home is not None:
            self.homes[i] = home
        self.gone[i] = self.gone[i] or gone
        if self.board is not None:
            self.board.write_home(self.vehicle(i), home, gone)

    def frame_ready(self) -> bool:
        """Fix the common frame once every vehicle still flying has reported its home; True once fixed. With a
        board, from every vehicle of the whole swarm: each process fixes the same frame from the same homes (a
        home, once known, stays; a vehicle gone before its home never reports one) and refuses the same conflicts."""
        if self.offsets is not None:
            return True
        homes, gone = self.homes, self.gone
        if self.board is not None:
            picture = self.board.read()
            homes = [(float(h[0]), float(h[1]), float(h[2])) if k else None
                     for h, k in zip(picture.home, picture.home_known)]
            homes[self._own] = self.homes
            gone = picture.gone.tolist()
            gone[self._own] = self.gone
        if all(h is not None or g for h, g in zip(homes, gone)):
            known = [h for h in homes if h is not None]
            if known:
                mean = home_offsets_ned(known)
                it = iter(mean)
                offsets = [next(it) if h is not None else (0.0, 0.0, 0.0) for h in homes]
                self.offsets = offsets[self._own]
                log.info("swarm frame fixed: homes at %s m", ", ".join(
                    f"({o[0]:.1f}, {o[1]:.1f}, {o[2]:.1f})" for o in self.offsets))
                self.refused = home_conflicts(known, self.scfg.min_separation_m,
                                              [i for i, h in enumerate(homes) if h is not None])
                for line in self.refused:
                    log.error("swarm refused: %s", line)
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

    def begin_transit(self, i: int, flight: Flight, st: StepRecord) -> None:
        """Vehicle ``i``'s first mission step ``st``: when the mission's first reference is farther than
        ``swarm.transit_min_m`` from where the vehicle is, it first flies there along
        :func:`~.formation.transit_reference` (its transit layer up, straight across at ``swarm.transit_speed_mps``,
        down; the reference's velocity is the path's feed-forward), and the mission's clock starts once the transit
        is over: the transit's steps have negative mission times, so the mission and its summary's windows are the
        mission's own. Local NED m, s.

        Decisions: the layer is lowered where it would put the transit's top within ``TRANSIT_CEILING_M`` of the
        geofence's ceiling; a take-off in the case (the paper's Case 1 from the ground) has no transit."""
        self._transit_decided[i] = True
        pipeline, mission, s = flight.pipeline, flight.mission, self.scfg
        if pipeline is None or mission is None or flight.cfg.mission.takeoff_in_case:
            return
        start = np.asarray(st.pos.pos_ned_m) - np.asarray(pipeline.reference_shift())
        end = np.asarray(mission.reference(0.0)[0])
        if not np.isfinite(start).all() or float(np.linalg.norm(end - start)) <= s.transit_min_m:
            return
        room = flight.cfg.failsafe.fence_alt_max_m - TRANSIT_CEILING_M - max(-start[2], -end[2])
        layer = float(transit_layers_m(self.total, s.transit_layers, s.transit_layer_m)[self.vehicle(i)])
        up = min(max(layer, 0.0), max(room, 0.0))
        duration = float(transit_duration_s(start[None], end[None], s.transit_speed_mps, s.transit_accel_mps2, up,
                                            self._climb_mps)[0])
        self.transit_from[i], self.transit_to[i], self.transit_up_m[i], self.transit_s[i] = start, end, up, duration
        self.transit_drop_s[i] = float(transit_duration_s(end[None], end[None], s.transit_speed_mps,
                                                          s.transit_accel_mps2, up, self._climb_mps)[0]) / 2.0
        pipeline.restart_clock(st.tick_s + duration)
        pipeline.last_s = st.tick_s
        st.t_m = -duration
        log.info("vehicle %d: transit of %.1f m to its slot, %.1f m up, %.1f s", self.vehicle(i),
                 np.linalg.norm(end - start), up, duration)

    def _hold_transits(self, steps: list[tuple[SwarmVehicle, StepRecord]], table: MissionTable, pos: np.ndarray,
                       t_m: np.ndarray, dt: np.ndarray) -> None:
        """The transits' clocks: a transit's mission clock is held for this step (``StepPipeline.hold_clock``;
        ``t_m`` (N,) set back by its dt; ``pos`` (N, 3) local NED m) while its reference leads its vehicle by more
        than ``swarm.transit_leash_m`` (:func:`~.formation.transit_leashed`), and at the top of its descent while
        the vehicle is farther than ``swarm.transit_lag_m`` horizontally from its slot (its reference then stands
        still with no velocity).

        Decisions: the leash, because a vehicle the guard braked (up to 4 s in a 50-vehicle crossing) saw its
        reference fly on past ``failsafe.max_error_m`` (runaway), while a reference held at a braked vehicle asked
        it for nothing and eleven vehicles stayed there. The descent waits because an avoidance that turned a
        vehicle aside otherwise saw its reference come down to the slot before it was over it, among vehicles
        already at theirs, and it was boxed in there (four of a 50-vehicle crossing)."""
        self._waiting[:] = False
        rows = np.flatnonzero((self.transit_s > 0.0) & (t_m < 0.0) & (dt > 0.0))
        if not len(rows):
            return
        s = self.scfg
        local = pos[rows] - table.shift[rows]
        hold = transit_leashed(self.transit_from[rows], self.transit_to[rows], s.transit_speed_mps,
                               s.transit_accel_mps2, t_m[rows] + self.transit_s[rows], local, s.transit_leash_m,
                               self.transit_up_m[rows], self._climb_mps)
        gap = self.transit_to[rows, :2] - local[:, :2]
        wait = (t_m[rows] >= -self.transit_drop_s[rows]) & (np.hypot(gap[:, 0], gap[:, 1]) > s.transit_lag_m)
        held = rows[hold | wait]
        if not len(held):
            return
        by_index = {f.index: (f, st) for f, st in steps}
        for i in held.tolist():
            f, st = by_index[i]
            pipeline = f.flight.pipeline
            assert pipeline is not None
            pipeline.hold_clock(st)
            t_m[i] = st.t_m
            self.transit_wait_s[i] += st.dt
        waiting = rows[wait]
        self._waiting[waiting] = True
        self._wait_t_m[waiting] = t_m[waiting]

    def _transit_reference(self, table: MissionTable, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The batch step's reference (N, 3; each axis at its own mission time ``t_s`` (N, 3), s): the mission's,
        but the transit's (:meth:`begin_transit`) at negative times; a transit that waits for its vehicle stands
        still (its point now, no velocity); a transit's point is drawn in to within ``swarm.transit_leash_m`` of its
        vehicle (:func:`~.formation.on_leash`). NED m and m/s, local frames."""
        ref, vel = table.reference(t_s)
        rows = np.flatnonzero((self.transit_s > 0.0) & (t_s < 0.0).any(axis=1))
        if not len(rows):
            return ref, vel
        s, t = self.scfg, t_s[rows]
        waiting = self._waiting[rows]
        t[waiting] = self._wait_t_m[rows[waiting], None]
        each = np.repeat(rows, 3)   # one transit row per vehicle and axis, each at that axis's time
        p, v = transit_reference(self.transit_from[each], self.transit_to[each], s.transit_speed_mps,
                                 s.transit_accel_mps2, t.reshape(-1) + self.transit_s[each], self.transit_up_m[each],
                                 self._climb_mps)
        axis = np.tile(np.arange(3), len(rows))
        p, v = p[np.arange(len(each)), axis].reshape(t.shape), v[np.arange(len(each)), axis].reshape(t.shape)
        now = t < 0.0
        r, a = np.nonzero(now)
        ref[rows[r], a] = p[now] + table.shift[rows[r], a]
        vel[rows[r], a] = np.where(waiting[r], 0.0, v[now])
        ref[rows] = on_leash(ref[rows], self._here[rows], s.transit_leash_m)
        return ref, vel

    def vehicle_failsafe(self, i: int, fs: Failsafe) -> None:
        """Vehicle ``i`` failed (``fs``): with ``on_vehicle_failsafe = "land_all"`` every other vehicle lands (not for
        a signal, which lands them all already, nor for a landing the swarm asked for)."""
        if (self.scfg.on_vehicle_failsafe != "land_all" or self.landing_all
                or fs.reason in (FailsafeReason.SIGNAL, FailsafeReason.SWARM)):
            return
        g = self.vehicle(i)
        if self.board is not None and not self.board.claim_land_all(g, fs.label):
            self.poll_board()   # another process's vehicle asked first: its land-all is the swarm's
            return
        self.land_all(g, fs.label)

    def land_all(self, vehicle: int, label: str) -> None:
        """Vehicle ``vehicle`` (index in the whole swarm) failed (``label``): every other vehicle lands."""
        self.landing_all = f"vehicle {vehicle}: {label}"
        log.warning("vehicle %d failsafe %s: landing all (swarm.on_vehicle_failsafe = land_all)", vehicle, label)
        for f in self.flights:
            if f.vehicle != vehicle:
                f.land_for_swarm(f"{label}@{vehicle}")

    def request_stop(self, name: str) -> None:
        """Ctrl-C / SIGTERM: every vehicle lands (or holds, as ``failsafe.signal_action`` says); a second one exits
        at once. Decision: with a board a stop counts once whether it comes as the parent's forwarded signal or
        as its stop request on the board (each process acts on the larger count of the two)."""
        self._signals += 1
        self._sync_stops(name)

    def _sync_stops(self, name: str) -> None:
        want = self._signals
        if self.board is not None:
            count, board_name = self.board.stops()
            if count > want:
                want, name = count, board_name
        while self._stops_acted < want:
            self._stops_acted += 1
            for f in self.flights:
                f.flight.request_stop(name)

    def poll_board(self) -> None:
        """The swarm-wide flags of the other processes (each clock period): their land-all lands ours, the
        parent's stop request stops ours."""
        board = self.board
        if board is None:
            return
        if self.landing_all is None and (land := board.land_all()) is not None:
            self.land_all(*land)
        if board.stops()[0] > self._stops_acted:
            self._sync_stops("")

    def publish(self) -> None:
        """This process's vehicles' rows on the board (after each tick): positions and velocities in the common
        frame, flying, arrivals, clock speeds and dead times."""
        if self.board is not None:
            self.board.write_state(self.first, self.pos, self.vel, self.flying, self._rx_ns, self._speed,
                                   self._dead_s)

    def controller_states(self) -> list[list[ControllerState]]:
        """Per axis, every vehicle's controller state after its last step (read once per batch step, for the logs)."""
        if self._states is None:
            states = [s for c in self.axis_controllers for s in c.states()]   # x of every vehicle, then y, then z
            n = self.n
            self._states = [states[a * n:(a + 1) * n] for a in range(3)]
        return self._states

    # -- the batched control steps ---------------------------------------------------------
    async def run_clock(self) -> None:
        """The swarm's clock, until cancelled. ``loop.clock = "vehicle"``: the steps follow the positions
        (:meth:`position_arrived`); every period, a tick of the vehicles whose positions stopped for two
        periods (so their stale failsafe runs). ``"wall"``: every vehicle
        ticks on each monotonic deadline with its newest position."""
        self._loop = asyncio.get_running_loop()
        period = 1.0 / self.cfg.loop.rate_hz
        if self.cfg.loop.clock == "wall":
            last: dict[int, Position | None] = {}
            async for deadline in wall_deadlines(period):
                self.poll_board()
                ticks: list[Tick] = []
                for f in self.flights:
                    if f.ticking:
                        pos = f.flight.vehicle.position
                        ticks.append((f, pos, pos is not None and pos is not last.get(f.index), deadline))
                        last[f.index] = pos
                self.tick(ticks)
            return
        while True:
            speed = max((f.flight.vehicle.clock.speed for f in self.flights), default=1.0)
            await asyncio.sleep(period / speed)
            self.poll_board()
            now = time.monotonic()
            quiet: list[Tick] = []
            for f in self.flights:
                if f.ticking and now - f.tick_wall_s > 2.0 * period / f.flight.vehicle.clock.speed:
                    pos = f.flight.vehicle.position
                    quiet.append((f, pos, False, pos.t_s if pos is not None else 0.0))
            if quiet:
                self.tick(quiet)

    def position_arrived(self, i: int) -> None:
        """Vehicle ``i``'s link accepted a position (vehicle clock). The swarm steps once every vehicle the clock
        ticks has a new one, or once no other arrived for ``swarm.gather_quiet_s``, or ``swarm.gather_s`` after
        the first (wall s at real time; divided by the vehicle clock's speed), whichever comes first. So a burst
        of positions (vehicles in step, as one SITL streams them) makes one batch step, while positions that come
        at their own times (separate autopilots) wait about the quiet time, not the whole window."""
        loop = self._loop
        if loop is None or self.cfg.loop.clock != "vehicle":
            return
        now = time.monotonic()
        if not self._arrived:
            self._first_arrival_s = now
        self._arrived.add(i)
        self._last_arrival_s = now
        if len(self._arrived) >= self.ticking:
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None
            if not self._scheduled:
                self._scheduled = True
                loop.call_soon(self._step_arrived)
        elif self._timer is None and not self._scheduled:
            speed = self.flights[i].flight.vehicle.clock.speed
            self._timer = loop.call_later(self._gather_wait(now, speed), self._gathered, speed)

    def _gather_wait(self, now: float, speed: float) -> float:
        """Wall s until the gather ends if no other position arrives (see :meth:`position_arrived`)."""
        return max(min(self._last_arrival_s + self.scfg.gather_quiet_s / speed,
                       self._first_arrival_s + self.scfg.gather_s / speed) - now, 0.0)

    def _gathered(self, speed: float) -> None:
        """The gather timer: step now, unless positions kept arriving (then wait again, within the window)."""
        assert self._loop is not None
        wait = self._gather_wait(time.monotonic(), speed)
        if wait > 0.0:
            self._timer = self._loop.call_later(wait, self._gathered, speed)
            return
        self._step_arrived()

    def _step_arrived(self) -> None:
        """Step every vehicle on its positions not stepped yet, one position each per batch, oldest first."""
        self._scheduled = False
        self._timer = None
        self._arrived.clear()
        while True:
            ticks: list[Tick] = []
            for f in self.flights:
                pos = f.flight.vehicle.pop_position() if f.ticking else None
                if pos is not None:
                    ticks.append((f, pos, True, pos.t_s))
            if not ticks:
                return
            self.tick(ticks)

    def tick(self, ticks: list[Tick]) -> None:
        """One tick of these vehicles: each as its phase wants (its control steps gathered), then one batch step
        of the gathered ones, then their logs."""
        now = time.monotonic()
        for f, pos, fresh, tick_s in ticks:
            f.tick_wall_s = now
            if fresh and pos is not None and self.flying[f.index] and f.flight.phase not in _STEPPED:
                self._neighbour_moved(f.index, pos)
            f.flight.tick(pos, fresh, tick_s)   # a control step that passed its checks waits in :attr:`_pending`
        if self._pending:
            self._step_batch(self._pending)
            if self.path.estimate():   # after the sends: a refit is not in their latency
                for f, _ in self._pending:
                    f.flight.log_model()
            self._pending = []
        self.publish()
        for f, st, sent, latency, phase in self._unlogged:
            recorder = f.flight.recorder
            assert recorder is not None
            recorder(st, sent, latency, phase)
        self._unlogged = []

    def _neighbour_moved(self, i: int, pos: Position) -> None:
        """Vehicle ``i`` flew and no longer steps (landing, holding for a failsafe): the avoidance and the guard
        still see it where it is, its position's age that of its newest (an age that grew from its last control
        step inflated its radius and pushed its neighbours off their slots)."""
        assert self.offsets is not None
        self.pos[i] = np.add(pos.pos_ned_m, self.offsets[i])
        self.vel[i] = pos.vel_ned_mps
        self._rx_ns[i] = pos.rx_ns

    def _mission_table(self) -> MissionTable:
        """Every vehicle's reference as one table (what each flight's ``_reference`` gives), made again when a
        vehicle's track (take-off, mission) or its local frame's shift changed."""
        pipelines = [f.flight.pipeline for f in self.flights]
        tracks = [p.track if p is not None else None for p in pipelines]
        shifts = [p.reference_shift() if p is not None else ZERO for p in pipelines]
        table = self._table
        if table is None or shifts != table.shifts or any(a is not b for a, b in zip(tracks, table.missions)):
            table = self._table = MissionTable(cast(list[Mission | None], tracks), shifts)   # a swarm flies Missions
        return table

    def avoid(self, pos: np.ndarray, vel: np.ndarray, u: np.ndarray, ask: np.ndarray, last: np.ndarray,
              active: np.ndarray, age_s: np.ndarray, dead_time_s: np.ndarray) -> np.ndarray:
        """The collision-avoidance stage of a batch step, between the batched control path and the separation guard:
        the vehicles' positions ``pos[N,3]`` in the common frame (NED m), velocities ``vel[N,3]`` (m/s), the path's
        shaped setpoints ``u[N,3]`` and the controllers' ask they were shaped from ``ask[N,3]`` (m/s, the output
        plus the feed-forward) and the setpoints sent before ``last[N,3]`` (m/s), which of them step now
        ``active[N]``, each position's age ``age_s[N]`` and the dead time before a new setpoint acts
        ``dead_time_s[N]`` (s); returns the setpoints to send, ``u_safe[N,3]`` (a new array
        when it changes any; rows of vehicles not active are ignored), within the same velocity limits.
        ``swarm.avoidance``: ORCA (:func:`~.avoidance.avoid`) among every flying vehicle (one not stepping now is a
        neighbour at its last position, carried over its age), preferring the ask (a slewed setpoint stays near
        the last safe one, and a 4 x 4 swap jammed on it); off: ``u``."""
        if not self.scfg.avoidance:
            return u
        pic = self._picture
        if pic is None:
            step = avoid(pos, vel, ask, last, self.flying, self.avoidance, dead_time_s, age_s)
            adjusted, unresolved, u_safe = step.adjusted, step.unresolved, step.u_safe
        else:   # every vehicle of the swarm, the others' from the board (never active: flying neighbours)
            w = self._widen
            step = avoid(w(pos, pic.pos_ned_m), w(vel, pic.vel_ned_mps), w(ask), w(last), w(self.flying, pic.flying),
                         self.avoidance, w(dead_time_s, pic.dead_time_s), w(age_s, self._foreign_age_s),
                         solve=w(active & self.flying))
            own = self._own
            adjusted, unresolved, u_safe = step.adjusted[own], step.unresolved[own], step.u_safe[own]
        changed = adjusted & active
        self._adjusted = changed
        if not changed.any():
            return u
        self.avoid_steps += int(changed.sum())
        self.avoid_unresolved += int((unresolved & active).sum())
        out = u.copy()
        out[changed] = u_safe[changed]
        return out

    def _widen(self, own: np.ndarray, others: np.ndarray | None = None) -> np.ndarray:
        """This process's rows ``own`` (n, ...) in the whole swarm's array (total, ...), the other rows from
        ``others`` (the board's; zeros when None)."""
        full = np.zeros((self.total, *own.shape[1:]), own.dtype) if others is None else others.astype(own.dtype)
        full[self._own] = own
        return full

    def _read_board(self) -> None:
        """The board's picture for this batch step and the others' positions' ages now (s of their clocks; a
        vehicle of another process counts as one of ours that does not step now, carried over its age)."""
        if self.board is None:
            return
        pic = self._picture = self.board.read()
        self._foreign_age_s = np.maximum(time.perf_counter_ns() - pic.rx_ns, 0) * 1e-9 * pic.speed

    def _ages_s(self) -> np.ndarray:
        """Each vehicle's newest position's age now (N,), s of its vehicle clock (wall age x the clock's speed)."""
        return np.maximum(time.perf_counter_ns() - self._rx_ns, 0) * 1e-9 * self._speed

    def _track_slots(self, steps: list[tuple[SwarmVehicle, StepRecord]], which: np.ndarray,
                     braked: np.ndarray) -> None:
        """Feed the slot tracker the vehicles of this batch step that fly their mission. Decision: a vehicle's slot
        is where its mission's reference ends (common frame), fixed when its mission starts, so "reached" means
        the mission flown to its last point, whatever the mission. Called after the sends (bookkeeping, not in
        their latency), it goes by each step's phase at its tick, so a runaway check tripped in this step does not
        drop that vehicle from it."""
        flying = np.zeros(self.n, dtype=bool)
        t_m = np.zeros(self.n)
        assert self.offsets is not None
        for f, st in steps:
            pipeline, mission = f.flight.pipeline, f.flight.mission
            if st.phase != Phase.CONTROL or pipeline is None or mission is None or pipeline.track is not mission:
                continue
            i = f.index
            if np.isnan(self.slot_ned_m[i, 0]):
                end = np.add(mission.reference(mission.duration_s)[0], pipeline.reference_shift())
                self.slot_ned_m[i] = end + np.asarray(self.offsets[i])
            flying[i] = True
            t_m[i] = st.t_m + self.transit_s[i] + self.transit_wait_s[i]
        if flying.any():
            dt = np.array([st.dt for _, st in steps])
            dts = np.zeros(self.n)
            dts[[f.index for f, _ in steps]] = dt
            self.tracker.update(flying & which, t_m, self.pos, np.nan_to_num(self.slot_ned_m), dts, braked,
                                self._adjusted)

    def _step_batch(self, steps: list[tuple[SwarmVehicle, StepRecord]]) -> None:
        """One batch step of the control path for the vehicles of ``steps`` (their checks before it passed), the
        avoidance hook (:meth:`avoid`), then each vehicle's checks after it, the separation guard and the send; then
        the slot tracker."""
        n = self.n
        idx = [f.index for f, _ in steps]
        which = np.zeros(n, dtype=bool)
        which[idx] = True
        pos, vel, t_m, dt = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n), np.zeros(n)
        pos[idx] = [st.pos.pos_ned_m for _, st in steps]
        vel[idx] = [st.pos.vel_ned_mps for _, st in steps]
        t_m[idx] = [st.t_m for _, st in steps]
        dt[idx] = [st.dt for _, st in steps]

        table = self._mission_table()
        self._hold_transits(steps, table, pos, t_m, dt)
        self._here = pos

        def reference(t_s: float | np.ndarray, ahead_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return self._transit_reference(table, np.asarray(t_s)[:, None] + ahead_s)

        self._rx_ns[idx] = [st.pos.rx_ns for _, st in steps]
        self._speed[idx] = [f.flight.vehicle.clock.speed for f, _ in steps]
        last = self.path.last
        out = self.path.step(pos, vel, t_m, reference, dt, which, estimate=False)
        self._states = None
        self.batch_steps += 1
        self.vehicle_steps += len(steps)
        assert self.offsets is not None
        self.pos[which] = pos[which] + np.asarray(self.offsets)[which]
        self.vel[which] = vel[which]
        self.flying[which] = True
        age_s, dead_s = self._ages_s(), self.path.predictor.delay_s.max(axis=1)
        self._dead_s = dead_s
        self._read_board()
        u_safe = self.avoid(self.pos, self.vel, out.u, out.u_raw + out.u_ff, last, which, age_s, dead_s)
        if u_safe is not out.u:   # what is sent is what the path's predictor holds as in flight
            self.path.replace_sent(u_safe, which)
        # a braking vehicle is predicted on the velocity it would be sent, so it resumes onto a velocity that keeps
        # its neighbours clear (on its measured one, at rest, two vehicles braked under the old release margin of
        # 1.25 x min_separation_m held each other for good: eleven of a 50-vehicle crossing)
        resuming = self._braking & which
        guard_vel = np.where(resuming[:, None], u_safe, self.vel)
        if self._picture is None:
            self._conflict, self._least = separations(self.pos, guard_vel, self.flying, self.scfg.min_separation_m,
                                                      self.scfg.horizon_s, lead_s=age_s + dead_s)
        else:
            pic, w = self._picture, self._widen
            conflict, least = separations(w(self.pos, pic.pos_ned_m), w(guard_vel, pic.vel_ned_mps),
                                          w(self.flying, pic.flying), self.scfg.min_separation_m, self.scfg.horizon_s,
                                          lead_s=w(age_s + dead_s, self._foreign_age_s + pic.dead_time_s))
            self._conflict, self._least = conflict[self._own], least[self._own]
        self.min_separation_m = min(self.min_separation_m, float(self._least[idx].min()))
        guarded_now = self._conflict & which
        self.guard_steps += int(guarded_now.sum())
        fs_cfg = self.cfg.failsafe   # the vehicles whose runaway check can trip, in one pass (the rest pass it)
        with np.errstate(invalid="ignore"):
            self._suspect = ~((np.abs(out.u_raw) <= fs_cfg.runaway_u_mps).all(axis=1)
                              & (np.abs(out.e) <= fs_cfg.max_error_m).all(axis=1))
        # the common step (not suspect, no conflict, not braking) passes the checks: the send only
        suspect, guarded = self._suspect[idx].tolist(), (self._conflict | self._braking)[idx].tolist()
        rows = [map(tuple, a[idx].tolist()) for a in (out.ref, out.e, out.edot, out.u_raw, out.u_ff, u_safe)]
        for (f, st), sus, grd, ref, e, edot, u_raw, u_ff, u in zip(steps, suspect, guarded, *rows):
            st.ref, st.e, st.edot, st.u_raw, st.u_ff, st.u = ref, e, edot, u_raw, u_ff, u
            pipeline = f.flight.pipeline
            assert pipeline is not None
            pipeline.after(st, f.check_separation if grd else None, check_runaway=sus)
        self._track_slots(steps, which, guarded_now)


class SwarmVehicle:
    """Vehicle ``index`` of a :class:`Swarm`: the :class:`~esaf2c_offboard.stepper.Stepper` its :attr:`flight` runs on
    (the swarm's frame, clock, batch step, guard and policy); its control steps are rows of the swarm's batch step."""

    def __init__(self, cfg: AppConfig, link: VehicleLink, flight_log: FlightLog, swarm: Swarm, index: int) -> None:
        self.swarm = swarm
        self.index = index
        #: its index in the whole swarm (what the user sees; ``index`` is its row in this process's arrays)
        self.vehicle = swarm.vehicle(index)
        self.arm_delay_s = self.land_delay_s = self.vehicle * swarm.scfg.stagger_s
        self.stop_streams = swarm.scfg.stop_streams
        self.separation_holds = 0
        #: True while the swarm's clock ticks this vehicle (its flight's ticker runs)
        self.ticking = False
        self.tick_wall_s = 0.0
        self.flight = Flight(cfg, link, flight_log, stepper=self)
        link.state.on_position = functools.partial(swarm.position_arrived, index)
        swarm.flights.append(self)

    # -- the Stepper -------------------------------------------------------------------------
    def control_path(self) -> VehiclePath:
        return self.swarm.path.vehicle(self.index)

    def controller_states(self) -> list[ControllerState]:
        i = self.index
        return [axis[i] for axis in self.swarm.controller_states()]

    async def run_ticks(self, flight: Flying) -> None:
        """The swarm's clock ticks this vehicle (:meth:`Swarm.tick`) until the flight ends."""
        self.ticking = True
        self.swarm.ticking += 1
        self.tick_wall_s = time.monotonic()
        try:
            await asyncio.Event().wait()
        finally:
            self.ticking = False
            self.swarm.ticking -= 1

    def step(self, flight: Flying, st: StepRecord) -> None:
        """A step that passed its checks waits for the swarm's batch step; the mission's first one may begin a
        transit (:meth:`Swarm.begin_transit`)."""
        sw, f = self.swarm, self.flight
        if (not sw._transit_decided[self.index] and f.phase == Phase.CONTROL and f.pipeline is not None
                and f.pipeline.track is f.mission):
            sw.begin_transit(self.index, f, st)
        sw._pending.append((self, st))

    def record(self, flight: Flying, st: StepRecord, sent: Vec3, latency_us: float | None, phase: Phase) -> None:
        """Logged once every vehicle of the batch step has its setpoint sent (the log is not in the latency)."""
        self.swarm._unlogged.append((self, st, sent, latency_us, phase))

    async def join(self, flight: Flying) -> None:
        """Ask for this vehicle's home (:func:`~esaf2c_offboard.link.home.wait_for_home`: HOME_POSITION, else
        GPS_GLOBAL_ORIGIN, else the first GLOBAL_POSITION_INT), wait for every other's, then fly in the common frame
        (``Swarm.local_config``); a FlightError when the homes of two vehicles are under ``swarm.min_separation_m``
        apart (every vehicle refused, none takes off). ``swarm.home_timeout_s`` is vehicle s (wall s x the
        clock's speed)."""
        sw = self.swarm
        timeout = sw.scfg.home_timeout_s
        try:
            home = await wait_for_home(self.flight.link, timeout / flight.vehicle.clock.speed)
        except TimeoutError as exc:
            raise FlightError(f"{exc} (swarm.home_timeout_s = {timeout:g} s)") from None
        sw.set_home(self.index, home)
        if not await flight.waits.wait_until(sw.frame_ready, timeout):
            raise FlightError(f"not every vehicle reported its home within swarm.home_timeout_s = {timeout:g} s")
        if sw.refused:
            raise FlightError("refused: " + "; ".join(sw.refused))
        flight.cfg = sw.local_config(self.index)

    def tripped(self, flight: Flying, fs: Failsafe) -> None:
        self.swarm.vehicle_failsafe(self.index, fs)

    # -- the swarm's own -------------------------------------------------------------------
    async def run(self) -> FlightResult:
        """The flight; a flight that ends before the frame is fixed no longer holds the others back."""
        try:
            result = await self.flight.run()
        finally:
            self.swarm.flying[self.index] = False
            self.swarm.set_home(self.index, None, gone=True)
            self.swarm.publish()
        if result.exit_code != 0 and result.stop is not None:
            self.swarm.vehicle_failsafe(self.index, result.stop)
        result.report = replace(result.report, swarm=SwarmPlace(self.vehicle, self.flight.link.target_system,
                                                                self.separation_holds,
                                                                home_source=self.flight.vehicle.home_source))
        return result

    def land_for_swarm(self, detail: str) -> None:
        """Another vehicle's failsafe (``detail``: its label@index) lands this one: a LAND failsafe in flight, as
        Ctrl-C before it; nothing when it is landing already or its own failsafe has it."""
        flight = self.flight
        if flight.phase == Phase.CONTROL:
            flight.trip(Failsafe(FailsafeReason.SWARM, Action.LAND, flight.vehicle.now_s(), detail))
        elif flight.phase in (Phase.CONNECT, Phase.WAIT_POSITION, Phase.PRESTREAM, Phase.ARMING, Phase.ARMING_QUIET,
                              Phase.TAKEOFF):
            flight.request_stop("swarm_land")

    def check_separation(self, st: StepRecord) -> bool:
        """Separation guard: a predicted distance to another vehicle under ``swarm.min_separation_m`` within
        ``swarm.horizon_s`` (every pair checked once per batch step, :func:`separations`): zero velocity (brake,
        then hold) until the velocity it would be sent is predicted to keep it clear; each hold is logged and
        counted. Both vehicles of a conflict see it, so both brake."""
        sw, i, flight = self.swarm, self.index, self.flight
        if not sw._conflict[i]:
            if sw._braking[i]:
                log.info("vehicle %d: separation clear, resuming", self.vehicle)
                sw._braking[i] = False
            return False
        if not sw._braking[i]:
            sw._braking[i] = True
            self.separation_holds += 1
            sw.separation_holds += 1
            log.warning("vehicle %d: predicted separation under %.2f m (now %.2f m): braking and holding",
                        self.vehicle, sw.scfg.min_separation_m, sw._least[i])
        flight.path.hold(ZERO)
        sent, _ = flight.link.send_velocity_ned(ZERO)
        sw._unlogged.append((self, st, sent, None, Phase.SEPARATION))
        return True
