"""The offboard flight: a state machine read top to bottom, the control loop and the failsafes.

connect -> wait for a valid position -> pre-stream setpoints (PX4) -> OFFBOARD / GUIDED,
checked in the HEARTBEAT -> arm (retried within a bounded wait) -> take off to the mission's
first altitude, a phase of its own (ArduCopter: MAV_CMD_NAV_TAKEOFF; PX4: the controllers
climb straight up) -> fly the mission, its clock started at that altitude -> land -> disarm.
Each step flies the one control path (``control.path.ControlPath``): the state predicted over
the loop's dead time, e = x_d - x and edot = v_d - v into one ESAF2C (or PID, T1-FSMC, IT2-FSMC)
per NED axis, the velocity setpoint (m/s) slew-limited and held to the velocity limits (the
horizontal ones on the norm of (vx, vy)), sent velocity-only with yaw held. Each control step runs
``Flight.PRE``, the control path and ``Flight.POST`` in order: the failsafe checks in their priority
(vehicle reboot, position reset, mode taken, stale position, geofence, runaway) between the stages that
compute what the next ones need.

Clock: in ``vehicle`` mode the loop steps on each LOCAL_POSITION_NED and takes dt from its
time_boot_ms, so a SITL running K times faster than real time flies a 30 s mission in
30/K s of wall time with the true dt; in ``wall`` mode it steps on absolute monotonic
deadlines (no drift) with the newest position. Timeouts are measured on the vehicle clock.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field

from esaf2c_offboard.config import AppConfig, MissionConfig, Waypoint, controller_params
from esaf2c_offboard.control import AXES, AxisController, controller_from_config
from esaf2c_offboard.control.base import ControllerState
from esaf2c_offboard.control.path import ControlPath, VehiclePath
from esaf2c_offboard.link import VehicleLink
from esaf2c_offboard.link.telemetry import Position
from esaf2c_offboard.log import FlightLog, FlightSummary, Sample, link_columns
from esaf2c_offboard.metrics import LogHistogram
from esaf2c_offboard.mission import Mission
from esaf2c_offboard.phases import Action, Phase

log = logging.getLogger(__name__)
Vec3 = tuple[float, float, float]
ZERO: Vec3 = (0.0, 0.0, 0.0)
#: A mode other than OFFBOARD/GUIDED must last this long (vehicle s) before it counts as taken
#: away; setpoints stop at once. A rebooting vehicle reports its boot mode before its new clock.
MODE_CONFIRM_S = 0.1


class FlightError(RuntimeError):
    """The flight could not start or continue (vehicle never ready, link lost, ...)."""


class _Interrupted(Exception):
    """A signal (Ctrl-C, SIGTERM) arrived before the controllers took over."""


@dataclass(frozen=True)
class Failsafe:
    """Why the mission stopped (``stale_position``, ``geofence``, ...) and what to do about it."""

    reason: str
    action: Action
    vehicle_t_s: float  # when it tripped, on the vehicle's clock (s since its boot, extrapolated)


@dataclass
class FlightResult:
    """How the flight ended: exit code (0 ok, 1 failsafe or error), reason, summary; the steps if its log kept any;
    the histogram of its steps' latency (us; the summary's percentiles come from it)."""

    exit_code: int
    exit_reason: str
    failsafe: str | None
    landed: bool
    summary: dict
    samples: list[Sample]
    latency_us: LogHistogram = field(default_factory=LogHistogram)


async def wall_deadlines(period_s: float) -> AsyncIterator[float]:
    """Absolute monotonic deadlines every ``period_s`` (no drift), each yielded once it has come; deadlines
    already a period behind are skipped (logged at debug), not run in a burst."""
    start = time.monotonic()
    k = 0
    while True:
        k += 1
        deadline = start + k * period_s
        delay = deadline - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        elif -delay > period_s:
            behind = int(-delay / period_s)
            log.debug("%d deadlines skipped (%.2f ms late)", behind, -delay * 1e3)
            k += behind
            deadline = start + k * period_s
        yield deadline


def outside_fence(pos_ned_m: Vec3, north: tuple[float, float], east: tuple[float, float], alt_max_m: float) -> bool:
    """True when a NED position is outside the geofence box (north, east ranges, ceiling up)."""
    x, y, z = pos_ned_m
    return not (north[0] <= x <= north[1] and east[0] <= y <= east[1] and -z <= alt_max_m)


def missed_deadlines(last_s: float, now_s: float, period_s: float) -> int:
    """How many control periods passed with no control step between steps at ``last_s`` and ``now_s`` (s).

    A deadline is missed when its period passed with no step: the gap less one period, in whole periods,
    rounded to the nearest (a step up to half a period late is on time), so 0 up to 1.5 periods, 1 up to 2.5.
    The flight counts them on the loop's clock (vehicle time_boot_ms, or the wall clock's deadlines) over the
    mission, up to its end; never across a wait for the pilot (no deadlines then).
    """
    return max(math.ceil((now_s - last_s) / period_s - 1.5), 0)


def runaway(u_raw: Vec3, e: Vec3, runaway_u_mps: float, max_error_m: float) -> str | None:
    """Why a control output is unusable: non-finite, beyond ``runaway_u_mps`` or error beyond ``max_error_m``."""
    if not all(math.isfinite(v) for v in u_raw):
        return "nonfinite_output"
    if max(abs(v) for v in u_raw) > runaway_u_mps:
        return "runaway_output"
    if max(abs(v) for v in e) > max_error_m:
        return "runaway_error"
    return None


@dataclass(slots=True)
class _Step:
    """One control step as it passes through a :class:`Flight`'s stages: its position, its time (the loop's clock,
    s) and the vehicle's clock now (s), then what the stages compute (dt, mission time, reference, errors, output)."""

    pos: Position
    fresh: bool
    tick_s: float
    now_v: float
    dt: float = 0.0
    t_m: float = 0.0
    ref: Vec3 = ZERO
    e: Vec3 = ZERO
    edot: Vec3 = ZERO
    u_raw: Vec3 = ZERO
    u: Vec3 = ZERO


class Flight:
    """One flight of the mission over ``link``; ``await run()`` returns the FlightResult."""

    def __init__(self, cfg: AppConfig, link: VehicleLink, flight_log: FlightLog | None = None) -> None:
        self.cfg = cfg
        self.link = link
        self.vehicle = link.state
        self.log = flight_log if flight_log is not None else FlightLog()
        self.controllers: list[AxisController] = []
        self.path: ControlPath | VehiclePath = self._control_path()
        self._estimates_logged = 0
        self.period_s = 1.0 / cfg.loop.rate_hz
        self.phase = Phase.CONNECT
        self.mission: Mission | None = None
        #: what the control steps follow: the take-off's reference straight above the start, then the mission
        self.track: Mission | None = None
        self._takeoff_start_s = 0.0  # the loop's clock when the take-off began
        #: the take-off apart, for the summary: altitude (m, up), in the case, reached, duration (s, loop clock)
        self.takeoff: dict = {"alt_m": None, "in_case": cfg.mission.takeoff_in_case, "reached": False,
                              "duration_s": None}
        self.failsafe: Failsafe | None = None
        self.failsafe_history: list[str] = []
        self.signal: str | None = None
        self._event = asyncio.Event()
        self._tick = asyncio.Event()
        self._ticker: asyncio.Task[None] | None = None
        self._t0: float | None = None
        self._last_t: float | None = None
        self._resume_mission_t_s = 0.0   # mission time the next first step starts at (after a reboot)
        #: control periods of the mission that passed with no control step (see :func:`missed_deadlines`)
        self.missed_deadlines = 0
        #: vehicle-clock s at which the position went stale (None while it is fresh)
        self.stale_since_s: float | None = None
        self._mode_lost_since: float | None = None
        self._restarts0 = 0
        self._resets_seen = 0
        #: the vehicle's summed position-reset jumps when the mission was made (NED, m); the reference moves by
        #: what was added since (``failsafe.on_position_reset = "shift"``)
        self._shift0: Vec3 = ZERO
        self._mission_done = False
        self._running = True
        self._stats: FlightSummary | None = None

    def _control_path(self) -> ControlPath | VehiclePath:
        """The control path this flight steps: its own, with one controller per axis (:attr:`controllers`)."""
        cfg = self.cfg
        self.controllers = [controller_from_config(controller_params(cfg, a), a) for a in AXES]
        return ControlPath(cfg.loop.path_settings(cfg.vehicle.velocity_limits(), cfg.vehicle.max_accel_mps2),
                           self.controllers)

    def _controller_states(self) -> list[ControllerState]:
        """The axis controllers' states after the last step (x, y, z), for the log."""
        return [c.state for c in self.controllers]

    # -- the state machine, top to bottom ------------------------------------------------
    async def run(self) -> FlightResult:
        """Fly the whole flight; never raises for flight problems (they end in the result)."""
        error: str | None = None
        landed = False
        try:
            await self._connect()
            await self._wait_for_position()
            self._ticker = asyncio.create_task(self._tick_loop())
            await self._prestream()
            await self._enter_offboard_and_arm()
            await self._take_off()
            await self._fly_mission()
            landed = await self._finish()
        except _Interrupted:
            error = f"signal:{self.signal}"
            landed = await self._abort_on_ground_or_land()
        except FlightError as exc:
            error = str(exc)
            log.error("%s", exc)
            landed = await self._abort_on_ground_or_land()
        finally:
            if self._ticker is not None:
                self._running = False
                self._ticker.cancel()
                await asyncio.wait([self._ticker], timeout=1.0)
            self.log.close()
        fs = self.failsafe.reason if self.failsafe else None
        reason = error or (fs or "ok")
        code = 0 if reason == "ok" else 1
        summary = self._summary(fs, landed, reason)
        summary["failsafes"] = list(self.failsafe_history)
        m = self.path.model
        summary["response"] = {"gain": list(m.gain), "tau_s": list(m.tau_s), "delay_s": list(m.delay_s),
                               "estimates": self.path.estimates}
        return FlightResult(code, reason, fs, landed, summary, self.log.samples, self._summary_stats().latency)

    async def _connect(self) -> None:
        self.phase = Phase.CONNECT
        try:
            autopilot = await self.link.connect(self.cfg.link.connect_timeout_s)
        except TimeoutError as exc:
            raise FlightError(str(exc)) from None
        log.info("connected to %s, mode %s", autopilot.name, self.vehicle.mode or "?")
        await self._request_rates()
        self._restarts0 = self.vehicle.restarts

    async def _request_rates(self) -> None:
        """The streams the loop needs, at its rate (again after a reboot, which resets them)."""
        await self.link.commands.request_rates(self.cfg.loop.rate_hz)

    async def _wait_for_position(self) -> None:
        self.phase = Phase.WAIT_POSITION
        ok = await self._wait_until(lambda: self.vehicle.position is not None, self.cfg.vehicle.position_timeout_s,
                                    wall_fallback=True)
        if not ok:
            raise FlightError(f"no valid LOCAL_POSITION_NED within {self.cfg.vehicle.position_timeout_s:g} s")
        p = self.vehicle.position
        assert p is not None
        self.mission = self.track = Mission(self.cfg.mission, p.pos_ned_m)
        self._shift0, self._resets_seen = self.vehicle.reset_shift_ned_m, self.vehicle.counters.position_resets
        log.info("position valid: NED %.2f %.2f %.2f m", *p.pos_ned_m)

    async def _prestream(self) -> None:
        assert self.vehicle.autopilot is not None
        if self.vehicle.autopilot.takeoff_command:
            return
        self.phase = Phase.PRESTREAM
        await self._sleep_vehicle(self.cfg.vehicle.prestream_s)

    async def _enter_offboard_and_arm(self) -> None:
        autopilot = self.vehicle.autopilot
        assert autopilot is not None
        want = autopilot.offboard_mode
        self.phase = Phase.ARMING_QUIET if autopilot.takeoff_command else Phase.ARMING
        timeout = self.cfg.vehicle.ready_timeout_s
        deadline = self.vehicle.now_s() + timeout
        while True:
            if self.vehicle.mode != want:
                await self.link.commands.set_mode(want)
                await self._wait_until(lambda: self.vehicle.mode == want, 1.0)
            if self.vehicle.mode == want and not self.vehicle.armed:
                await self.link.commands.arm()
                await self._wait_until(lambda: self.vehicle.armed, 1.0)
            if self.vehicle.mode == want and self.vehicle.armed:
                log.info("%s and armed", want)
                return
            if self.vehicle.now_s() > deadline:
                last = self.vehicle.statustexts[-1] if self.vehicle.statustexts else "none"
                raise FlightError(f"vehicle not ready within vehicle.ready_timeout_s = {timeout:g} s "
                                  f"(mode {self.vehicle.mode or '?'}, armed {self.vehicle.armed}; "
                                  f"last autopilot message: {last})")
            await self._sleep_vehicle(self.cfg.vehicle.arm_retry_s)

    async def _take_off(self) -> None:
        """The take-off, a phase of its own on every autopilot: climb to the mission's first altitude above where
        the vehicle stands, then the mission clock starts there, so a mission means the same on PX4 and ArduPilot.

        ArduCopter climbs on MAV_CMD_NAV_TAKEOFF (it takes no velocity setpoints on the ground); on PX4 the
        controllers climb on a reference straight above the start (no other mode is asked for). The climb is
        logged as phase ``takeoff``; a failsafe acts during it as in the mission. ``mission.takeoff_in_case``
        (the paper's cases start on the ground): the mission clock starts with the climb and the climb counts in
        the mission's figures; PX4's controllers then fly the mission's own reference from the ground, ArduCopter
        still climbs on NAV_TAKEOFF (the controllers take over at the altitude, the clock already running).
        """
        autopilot, mission = self.vehicle.autopilot, self.mission
        assert autopilot is not None and mission is not None
        start = self.vehicle.position
        assert start is not None
        in_case = self.cfg.mission.takeoff_in_case
        alt = -mission.first_target_ned_m[2]
        self.takeoff["alt_m"] = alt
        self._takeoff_start_s = self._loop_now()
        timeout = self.cfg.vehicle.takeoff_timeout_s
        if in_case and not autopilot.takeoff_command:
            self._start_mission()        # the controllers fly the mission from the ground; the climb is watched
        elif autopilot.takeoff_command:
            self.phase = Phase.TAKEOFF
            if in_case:
                self._t0 = self._takeoff_start_s
            log.info("taking off to %.2f m with MAV_CMD_NAV_TAKEOFF", alt)
            if not await self.link.commands.takeoff(alt):
                raise FlightError(f"MAV_CMD_NAV_TAKEOFF to {alt:.2f} m refused")
        else:
            self.phase = Phase.TAKEOFF
            x0, y0, _ = start.pos_ned_m
            self.track = Mission(MissionConfig(points=(Waypoint(x0, y0, alt, timeout),)), start.pos_ned_m)
            log.info("taking off to %.2f m: the controllers climb straight up", alt)
        tol = self.cfg.vehicle.takeoff_tolerance_m

        def high_enough() -> bool:
            p = self.vehicle.position
            return p is not None and -p.pos_ned_m[2] >= alt - tol

        await self._wait_until(lambda: high_enough() or self.failsafe is not None or self._mission_done, timeout)
        if not high_enough():
            if self.failsafe is not None or self._mission_done:
                return  # the mission loop acts on it
            raise FlightError(f"take-off to {alt:.2f} m not reached within {timeout:g} s")
        self.takeoff.update(reached=True, duration_s=self._loop_now() - self._takeoff_start_s)
        log.info("take-off: %.2f m reached after %.2f s", alt, self.takeoff["duration_s"])
        if self.phase == Phase.TAKEOFF:
            if not in_case:
                self.mission = Mission(self.cfg.mission, (start.pos_ned_m[0], start.pos_ned_m[1], -alt))
            self._start_mission()

    def _start_mission(self) -> None:
        """The controllers fly the mission; its clock starts at the next step unless it runs already (in case)."""
        self.track = self.mission
        if not self.cfg.mission.takeoff_in_case:
            self._t0 = self._last_t = None
        self._mission_done = False
        self.phase = Phase.CONTROL

    def _loop_now(self) -> float:
        """The loop's clock now (s): the vehicle's, or the monotonic wall clock (``loop.clock``)."""
        return self.vehicle.now_s() if self.cfg.loop.clock == "vehicle" else time.monotonic()

    async def _fly_mission(self) -> None:
        while True:
            await self._event.wait()
            self._event.clear()
            if self._mission_done:
                log.info("mission complete")
                return
            if self.signal is not None and self.failsafe is None:
                self.failsafe = Failsafe(f"signal:{self.signal}", Action(self.cfg.failsafe.signal_action),
                                         self.vehicle.now_s())
                self.failsafe_history.append(self.failsafe.reason)
            fs = self.failsafe
            if fs is None:
                continue
            log.warning("failsafe: %s -> %s", fs.reason, fs.action)
            if await self._recover(fs):
                self.failsafe = None
                continue
            return

    async def _finish(self) -> bool:
        fs = self.failsafe
        if fs is None or fs.action == Action.LAND:
            return await self._land()
        if fs.action == Action.HOLD:
            return self.vehicle.on_ground
        self.phase = Phase.RELEASED
        return self.vehicle.on_ground

    # -- the pieces ----------------------------------------------------------------------
    async def _recover(self, fs: Failsafe) -> bool:
        """Act on a failsafe; True when control resumes (the pilot handed the mode back)."""
        autopilot = self.vehicle.autopilot
        assert autopilot is not None
        if fs.action in (Action.LAND, Action.EXIT):
            return False
        if fs.action == Action.WAIT:
            return await self._wait_for_restarted_vehicle()
        if fs.action == Action.HOLD:
            self.phase = Phase.HOLD
            await self.link.commands.set_mode(autopilot.hold_mode)
        else:
            log.warning("pilot took the vehicle (mode %s): no more setpoints", self.vehicle.mode)
            self.phase = Phase.RELEASED
        if not self.cfg.failsafe.resume_on_mode_return or self.signal is not None:
            return False
        return await self._wait_for_hand_back(self.cfg.failsafe.mode_return_wait_s)

    async def _wait_for_restarted_vehicle(self) -> bool:
        """``on_vehicle_restart = "wait"``: command nothing until the pilot hands the rebooted vehicle back.

        The reboot reset the autopilot's message intervals, so they are asked for again. Control
        resumes only when the pilot has armed it and handed OFFBOARD / GUIDED back; the app never
        arms a vehicle that rebooted. Mission time resumes where the reboot stopped it, in the local
        frame the autopilot reports now (an EKF that reset its origin moves the points with it).
        """
        autopilot = self.vehicle.autopilot
        assert autopilot is not None
        self.phase = Phase.RELEASED
        self._restarts0 = self.vehicle.restarts
        mission_t_s = self._last_t - self._t0 if self._last_t is not None and self._t0 is not None else 0.0
        log.warning("vehicle rebooted: commanding nothing until it is armed and %s is handed back",
                    autopilot.offboard_mode)
        await self._request_rates()
        if self.signal is not None or not await self._wait_for_hand_back(self.cfg.failsafe.restart_wait_s):
            return False
        self._t0, self._resume_mission_t_s = None, mission_t_s
        return True

    async def _wait_for_hand_back(self, timeout_s: float) -> bool:
        """Stream zero velocity (phase ``wait_mode``) until OFFBOARD / GUIDED is handed back, armed, with a fresh
        position, in a HEARTBEAT newer than the wait's start; True then (phase ``control``), False after
        ``timeout_s`` of vehicle time. PX4 accepts OFFBOARD only while setpoints stream; zero ones move nothing
        in any other mode."""
        autopilot = self.vehicle.autopilot
        assert autopilot is not None
        self.phase = Phase.WAIT_MODE
        log.info("waiting up to %g s for %s to be handed back", timeout_s, autopilot.offboard_mode)
        mark = self.vehicle.heartbeat_wall_s
        away = [self.vehicle.mode != autopilot.offboard_mode]  # already out of it (our HOLD, the pilot's mode)

        def handed_back() -> bool:
            if self.vehicle.heartbeat_wall_s <= mark:
                return False
            if self.vehicle.mode != autopilot.offboard_mode:
                away[0] = True
                return False
            return away[0] and self.vehicle.armed and self._position_fresh()

        back = await self._wait_until(handed_back, timeout_s)
        if back:
            log.info("%s handed back: resuming control", autopilot.offboard_mode)
            self.stale_since_s = None
            self._mode_lost_since = None
            self._last_t = None
            self.path.reset()   # it hovered under the autopilot: nothing in flight, no derivative kick
            self.phase = Phase.CONTROL
        return back

    async def _land(self) -> bool:
        autopilot = self.vehicle.autopilot
        assert autopilot is not None
        self.phase = Phase.LAND
        deadline = self.vehicle.now_s() + self.cfg.vehicle.land_timeout_s
        while self.vehicle.mode != autopilot.land_mode and not self.vehicle.on_ground:
            await self.link.commands.set_mode(autopilot.land_mode)
            if await self._wait_until(lambda: self.vehicle.mode == autopilot.land_mode or self.vehicle.on_ground, 1.0,
                                      interruptible=False):
                break
            if self.vehicle.now_s() > deadline:
                log.error("vehicle did not accept %s", autopilot.land_mode)
                return False
        log.info("landing")
        remaining = max(deadline - self.vehicle.now_s(), 0.0)
        if not await self._wait_until(lambda: self.vehicle.on_ground, remaining, interruptible=False):
            log.error("not landed within vehicle.land_timeout_s = %g s", self.cfg.vehicle.land_timeout_s)
            return False
        if self.vehicle.armed and not await self._wait_until(lambda: not self.vehicle.armed, 3.0, interruptible=False):
            await self.link.commands.disarm()
            await self._wait_until(lambda: not self.vehicle.armed, 2.0, interruptible=False)
        log.info("landed%s", "" if not self.vehicle.armed else " (still armed)")
        return True

    async def _abort_on_ground_or_land(self) -> bool:
        if not self.vehicle.armed or self.vehicle.autopilot is None:
            self.phase = Phase.RELEASED
            return self.vehicle.on_ground
        if self.signal is not None and self.cfg.failsafe.signal_action == Action.HOLD:
            self.phase = Phase.HOLD
            await self.link.commands.set_mode(self.vehicle.autopilot.hold_mode)
            return self.vehicle.on_ground
        return await self._land()

    def request_stop(self, name: str) -> None:
        """Ctrl-C / SIGTERM: land and wait until landed (or hold); a second request is ignored."""
        if self.signal is not None:
            log.warning("%s again: still landing, please wait", name)
            return
        log.warning("%s: %s", name, "landing" if self.cfg.failsafe.signal_action == Action.LAND else "holding")
        self.signal = name
        if self.phase == Phase.CONTROL:
            self._trip(f"signal:{name}", self.cfg.failsafe.signal_action)
        self._event.set()
        self._tick.set()

    def _position_fresh(self) -> bool:
        p = self.vehicle.position
        return p is not None and self.vehicle.now_s() - p.t_s <= self.cfg.failsafe.position_max_age_s

    async def _wait_until(self, pred: Callable[[], bool], timeout_s: float, *, interruptible: bool = True,
                          wall_fallback: bool = False) -> bool:
        """Wait until ``pred()`` or ``timeout_s`` of vehicle time; _Interrupted on a signal if interruptible.

        ``wall_fallback``: before the vehicle has sent a timestamp, the timeout runs on the wall clock.
        """
        start_v, start_w = self.vehicle.now_s(), time.monotonic()
        while True:
            if pred():
                return True
            if interruptible and self.signal is not None:
                raise _Interrupted()
            elapsed = self.vehicle.now_s() - start_v
            if wall_fallback and not self.vehicle.clock.started:
                elapsed = time.monotonic() - start_w
            if elapsed >= timeout_s:
                return False
            self._tick.clear()
            try:
                await asyncio.wait_for(self._tick.wait(), 0.02)
            except TimeoutError:
                pass

    async def _sleep_vehicle(self, duration_s: float) -> None:
        await self._wait_until(lambda: False, duration_s)

    # -- the control loop ----------------------------------------------------------------
    async def _tick_loop(self) -> None:
        if self.cfg.loop.clock == "vehicle":
            while self._running:
                timeout = 2.0 * self.period_s / self.vehicle.clock.speed
                pos = await self.vehicle.next_position(timeout)
                latest = pos if pos is not None else self.vehicle.position
                self._on_tick(latest, pos is not None, latest.t_s if latest is not None else 0.0)
                self._tick.set()
        else:
            last_seen: Position | None = None
            async for deadline in wall_deadlines(self.period_s):
                if not self._running:
                    return
                pos = self.vehicle.position
                self._on_tick(pos, pos is not None and pos is not last_seen, deadline)
                last_seen = pos
                self._tick.set()

    def _on_tick(self, pos: Position | None, fresh: bool, tick_s: float) -> None:
        phase = self.phase
        if phase in (Phase.PRESTREAM, Phase.ARMING, Phase.WAIT_MODE):
            self.link.send_velocity_ned(ZERO)
        elif pos is None:
            return
        elif phase == Phase.CONTROL or (phase == Phase.TAKEOFF and self.track is not self.mission):
            self._control_step(pos, fresh, tick_s)
        elif phase == Phase.TAKEOFF and fresh:
            self._record_climb(pos, tick_s)

    def _record_climb(self, pos: Position, tick_s: float) -> None:
        """Log a step of the autopilot's own climb (ArduCopter's NAV_TAKEOFF; nothing is sent): its time from the
        take-off's start, its reference the mission's with ``takeoff_in_case``, else the take-off altitude."""
        assert self.mission is not None
        t_s = tick_s - self._takeoff_start_s
        if self.cfg.mission.takeoff_in_case:
            ref = self.mission.reference(t_s)[0]
        else:
            ref = (pos.pos_ned_m[0], pos.pos_ned_m[1], self.mission.first_target_ned_m[2])
        self._record(t_s, pos, ZERO, ZERO, None, Phase.TAKEOFF, ref)

    def _trip(self, reason: str, action: str) -> None:
        """Trip the failsafe ``reason`` with ``action`` (an Action or the config's word for one), unless one has."""
        if self.failsafe is None:
            self.failsafe = Failsafe(reason, Action(action), self.vehicle.now_s())
            self.failsafe_history.append(reason)
            self.phase = Phase.FAILSAFE
            self._event.set()

    def _control_step(self, pos: Position, fresh: bool, tick_s: float) -> None:
        """One step on a position: the stages of :attr:`PRE`, the control path, the stages of :attr:`POST`, until
        one ends the step.

        ``tick_s`` is the step's time: the position's time_boot_ms (vehicle clock) or the
        monotonic deadline (wall clock); dt is the difference of consecutive ones, capped at
        ``failsafe.position_max_age_s`` so a gap never reaches the controllers as one huge step.
        The steps follow :attr:`track`: the take-off's reference (phase ``takeoff``), then the mission.
        """
        step = self._begin_step(pos, fresh, tick_s)
        if step is not None:
            self._control_output(step)
            for stage in self.POST:
                if stage(self, step):
                    break
            if self.path.estimate():   # once the setpoint is out: the online estimate is not in its latency
                self._log_model()

    def _begin_step(self, pos: Position, fresh: bool, tick_s: float) -> _Step | None:
        """The stages of :attr:`PRE` on a position: the step for the control path, or None when one ended it."""
        now_v = self.vehicle.now_s() if not fresh else max(pos.t_s, self.vehicle.now_s())
        step = _Step(pos, fresh, tick_s, now_v)
        for stage in self.PRE:
            if stage(self, step):
                return None
        return step

    def _check_restart(self, step: _Step) -> bool:
        """Failsafe: the vehicle rebooted (its time_boot_ms went back): ``failsafe.on_vehicle_restart``."""
        if self.vehicle.restarts == self._restarts0:
            return False
        self._trip("vehicle_restart", self.cfg.failsafe.on_vehicle_restart)
        return True

    def _check_reset(self, step: _Step) -> bool:
        """The vehicle's local position was reset (it jumped and stayed, see ``PositionValidator``):
        ``failsafe.on_position_reset``. ``shift`` moves the reference (and the geofence) with the local frame, as
        PX4 moves its own setpoints by an estimator reset's delta, so the vehicle does not chase the jump; ``hold``
        and ``land`` trip the failsafe ``position_reset``."""
        resets = self.vehicle.counters.position_resets
        if resets == self._resets_seen:
            return False
        self._resets_seen = resets
        action = self.cfg.failsafe.on_position_reset
        if action != Action.SHIFT:
            self._trip("position_reset", action)
            return True
        log.warning("position reset: the reference moves with the vehicle's local frame, now NED %.2f %.2f %.2f m "
                    "from where the mission was set", *self._reference_shift())
        return False

    def _reference_shift(self) -> Vec3:
        """How far the vehicle's local frame moved by position resets since the mission was made (NED, m)."""
        now, at0 = self.vehicle.reset_shift_ned_m, self._shift0
        return (now[0] - at0[0], now[1] - at0[1], now[2] - at0[2])

    def _check_mode(self, step: _Step) -> bool:
        """Failsafe: out of OFFBOARD / GUIDED: no setpoint at once; release once it lasted ``MODE_CONFIRM_S``."""
        autopilot = self.vehicle.autopilot
        assert autopilot is not None
        if self.vehicle.mode == autopilot.offboard_mode:
            self._mode_lost_since = None
            return False
        if self._mode_lost_since is None:
            self._mode_lost_since = step.now_v
        if step.now_v - self._mode_lost_since >= MODE_CONFIRM_S:
            self._trip(f"mode_taken:{self.vehicle.mode}", Action.RELEASE)
        return True

    def _check_stale(self, step: _Step) -> bool:
        """Failsafe: a position older than ``position_max_age_s``: zero velocity (logged as stale), then
        ``stale_action`` once it lasted ``stale_zero_s``."""
        fs_cfg = self.cfg.failsafe
        pos, now_v = step.pos, step.now_v
        if now_v - pos.t_s <= fs_cfg.position_max_age_s:
            if self.stale_since_s is not None:
                log.info("position fresh again after %.2f s", max(now_v - self.stale_since_s, 0.0))
                self.stale_since_s = None
            return False
        if self.stale_since_s is None:
            self.stale_since_s = now_v
            log.warning("position %.2f s old: zero velocity", now_v - pos.t_s)
        self.path.hold(ZERO)
        sent, _ = self.link.send_velocity_ned(ZERO)
        self._record(step.tick_s - (self._t0 if self._t0 is not None else step.tick_s), pos, sent, sent, None,
                     Phase.STALE)
        if now_v - self.stale_since_s >= fs_cfg.stale_zero_s:
            self._trip("stale_position", fs_cfg.stale_action)
        return True

    def _hold_between_positions(self, step: _Step) -> bool:
        """Vehicle clock, no new position since the last step: the last setpoint again, nothing to step."""
        if step.fresh or self._last_t is None or self.cfg.loop.clock != "vehicle":
            return False
        self.link.send_velocity_ned(self.path.last)
        return True

    def _advance_clock(self, step: _Step) -> bool:
        """The step's dt and mission time, and the deadlines missed since the last step; ends the step on a
        time that did not advance, and at the mission's end (the mission is done; a take-off ends on its altitude)."""
        track = self.track
        assert track is not None
        tick_s = step.tick_s
        if self._t0 is None:
            self._t0 = tick_s - self._resume_mission_t_s
        dt = self.period_s if self._last_t is None else tick_s - self._last_t
        if dt <= 0.0:
            return True
        step.dt = min(dt, self.cfg.failsafe.position_max_age_s)
        if self._last_t is not None and self.phase == Phase.CONTROL:
            end_s = self._t0 + track.duration_s
            self.missed_deadlines += missed_deadlines(self._last_t, min(tick_s, end_s), self.period_s)
        self._last_t = tick_s
        step.t_m = tick_s - self._t0
        if step.t_m >= track.duration_s and self.phase == Phase.CONTROL:
            self._mission_done = True
            self._event.set()
            return True
        return False

    def _check_fence(self, step: _Step) -> bool:
        """Failsafe: the position is outside the geofence box (which moves with the reference on a position reset):
        ``failsafe.fence_action``."""
        fs_cfg = self.cfg.failsafe
        d = self._reference_shift()
        pos = step.pos.pos_ned_m
        if not outside_fence((pos[0] - d[0], pos[1] - d[1], pos[2] - d[2]), fs_cfg.fence_north_m, fs_cfg.fence_east_m,
                             fs_cfg.fence_alt_max_m):
            return False
        self._trip("geofence", fs_cfg.fence_action)
        return True

    def _reference(self, t_s: float) -> tuple[Vec3, Vec3]:
        """The reference at mission time ``t_s`` of what the steps follow (:attr:`track`), moved by the position
        resets (see :meth:`_check_reset`): position (NED, m) and velocity (m/s)."""
        assert self.track is not None
        ref, ref_vel = self.track.reference(t_s)
        d = self._reference_shift()
        return (ref[0] + d[0], ref[1] + d[1], ref[2] + d[2]), ref_vel

    def _control_output(self, step: _Step) -> None:
        """The control path on the step's position: e and edot on the state predicted over the loop's dead time
        against :meth:`_reference`, the three controllers' output ``u_raw`` and the shaped setpoint ``u``."""
        pos = step.pos
        out = self.path.step(pos.t_s, pos.pos_ned_m, pos.vel_ned_mps, step.t_m, self._reference, step.dt,
                             estimate=False)
        step.ref, step.e, step.edot, step.u_raw, step.u = out.ref, out.e, out.edot, out.u_raw, out.u

    def _log_model(self) -> None:
        """Log the velocity response each time an online estimate changes it."""
        if self.path.estimates != self._estimates_logged:
            self._estimates_logged = self.path.estimates
            m = self.path.model
            log.info("velocity response: dead time x/y/z %s ms, tau %s s, gain %s",
                     "/".join(f"{d * 1e3:.0f}" for d in m.delay_s), "/".join(f"{t:.2f}" for t in m.tau_s),
                     "/".join(f"{g:.2f}" for g in m.gain))

    def _check_runaway(self, step: _Step) -> bool:
        """Failsafe: a non-finite or runaway output, or a runaway error: zero velocity and land."""
        fs_cfg = self.cfg.failsafe
        bad = runaway(step.u_raw, step.e, fs_cfg.runaway_u_mps, fs_cfg.max_error_m)
        if bad is None:
            return False
        self.link.send_velocity_ned(ZERO)
        self._trip(bad, Action.LAND)
        return True

    def _send(self, step: _Step) -> bool:
        """The shaped setpoint sent, and the step logged."""
        sent, tx_ns = self.link.send_velocity_ned(step.u)
        latency = (tx_ns - step.pos.rx_ns) / 1000.0 if step.fresh and step.pos.rx_ns else None
        self._log_step(step, sent, latency)
        return True

    def _log_step(self, step: _Step, sent: Vec3, latency_us: float | None) -> None:
        """Log a sent control step."""
        self._record(step.t_m, step.pos, step.u_raw, sent, latency_us, self.phase, step.ref, step.e, step.edot)

    #: One control step, in order: the stages before the control path (``PRE``), :meth:`_control_output`, the
    #: stages after it (``POST``); the failsafe checks (``_check_*``, in their priority) sit between the stages
    #: that compute what the next ones need. Each returns True when the step ends there. A swarm runs ``PRE``
    #: and ``POST`` of each vehicle around one batch step of the control path.
    PRE = (_check_restart, _check_reset, _check_mode, _check_stale, _hold_between_positions, _advance_clock,
           _check_fence)
    POST = (_check_runaway, _send)

    def _record(self, t_s: float, pos: Position, u_raw: Vec3, sent: Vec3, latency_us: float | None, phase: Phase,
                ref: Vec3 | None = None, e: Vec3 = ZERO, edot: Vec3 = ZERO) -> None:
        """Log one step and add it to the summary: ``phase`` CONTROL or TAKEOFF, or STALE (its failsafe column
        says ``stale`` too)."""
        states = self._controller_states()
        sample = Sample(
            t_s=t_s, wall_s=time.monotonic(), phase=phase, pos=pos.pos_ned_m, vel=pos.vel_ned_mps,
            ref=ref if ref is not None else pos.pos_ned_m, e=e, edot=edot,
            s=(states[0].s, states[1].s, states[2].s), u_raw=u_raw, u=sent,
            params=(states[0].params, states[1].params, states[2].params),
            failsafe="stale" if phase == Phase.STALE else "", latency_us=latency_us,
            link=link_columns(self.vehicle.counters.as_dict()))
        self.log.add(sample)
        self._summary_stats().add(sample)

    def _summary_stats(self) -> FlightSummary:
        """The summary of the mission's steps so far (made at the first step, when the mission is known)."""
        if self._stats is None:
            m = self.mission
            first_end = m.change_times_s[1] if m is not None and len(m.change_times_s) > 1 else (
                m.duration_s if m is not None else 0.0)
            self._stats = FlightSummary(change_times_s=m.change_times_s if m else [0.0],
                                        first_target_ned_m=m.first_target_ned_m if m else ZERO,
                                        first_segment_end_s=first_end, settle_s=self.cfg.log.settle_s,
                                        takeoff_in_case=self.cfg.mission.takeoff_in_case)
        return self._stats

    def _summary(self, failsafe: str | None, landed: bool, reason: str) -> dict:
        return self._summary_stats().result(
            rate_hz=self.cfg.loop.rate_hz, counters=self.vehicle.counters.as_dict(), failsafe=failsafe, landed=landed,
            exit_reason=reason, missed_deadlines=self.missed_deadlines, controller=self.cfg.controller.name,
            autopilot=self.vehicle.autopilot.name if self.vehicle.autopilot else "none", takeoff=self.takeoff)
