"""The offboard flight: the async sequencer of one vehicle, read top to bottom.

connect -> wait for a valid position -> pre-stream setpoints (PX4) -> OFFBOARD / GUIDED, checked in the HEARTBEAT
-> arm (retried within a bounded wait) -> take off (:class:`~esaf2c_offboard.takeoff.Takeoff`) -> fly the mission on
the step pipeline (:class:`~esaf2c_offboard.step.StepPipeline`: the checks, the control path, the send, the record)
-> land -> disarm. What runs the control steps is a :class:`~esaf2c_offboard.stepper.Stepper`: the flight's own
(``SoloStepper``) or a swarm's batch (``swarm.fleet``), which also stagger, join a common frame and hear of failsafes.

Clock: in ``vehicle`` mode the loop steps on each LOCAL_POSITION_NED and takes dt from its time_boot_ms, so a SITL
running K times faster than real time flies a 30 s mission in 30/K s of wall time with the true dt; in ``wall``
mode it steps on absolute monotonic deadlines (no drift) with the newest position. Timeouts are measured on the
vehicle clock and bounded on the wall clock too (:meth:`Flight.wait_until`).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field, replace
from typing import Any

from esaf2c_offboard.config import AppConfig
from esaf2c_offboard.link import ARDUPILOT, VehicleLink
from esaf2c_offboard.link.home import wait_for_home
from esaf2c_offboard.link.mission_protocol import MissionDownloadError
from esaf2c_offboard.link.telemetry import Position
from esaf2c_offboard.log import FlightLog, FlightSummary, Recorder, Sample
from esaf2c_offboard.metrics import LogHistogram
from esaf2c_offboard.mission import Mission, PlanError, Route, mission_from_items
from esaf2c_offboard.mission.config import MissionConfig
from esaf2c_offboard.phases import Action, Phase
from esaf2c_offboard.recovery import last_seen, recover
from esaf2c_offboard.report import FlightReport
from esaf2c_offboard.step import ZERO, Failsafe, FailsafeReason, StepPipeline, StepRecord, Vec3
from esaf2c_offboard.step.pipeline import Track
from esaf2c_offboard.stepper import SoloStepper, Stepper
from esaf2c_offboard.takeoff import Takeoff, TakeoffState

log = logging.getLogger(__name__)
#: a wait on the vehicle clock ends on the wall clock too, after its timeout (at the clock's speed) and this much
WALL_SLACK_S = 5.0


class FlightError(RuntimeError):
    """The flight could not start or continue (vehicle never ready, link lost, ...)."""


class Interrupted(Exception):
    """A signal (Ctrl-C, SIGTERM) arrived before the controllers took over."""


class Abandoned(Exception):
    """A second signal: exit now, the autopilot's own failsafe (COM_OF_LOSS_T, GUID_TIMEOUT) in charge."""


@dataclass
class FlightResult:
    """How the flight ended: exit code (0 ok, 1 failsafe or error), reason (the summary's ``exit``), what stopped it
    (typed; None: it flew), landed, the report; the steps if its log kept any; its steps' latency histogram (us)."""

    exit_code: int
    exit_reason: str
    failsafe: str | None
    landed: bool
    report: FlightReport
    samples: list[Sample]
    latency_us: LogHistogram = field(default_factory=LogHistogram)
    stop: Failsafe | None = None

    @property
    def summary(self) -> dict[str, Any]:
        """The summary JSON's dict (:meth:`FlightReport.as_dict`), made anew on each read."""
        return self.report.as_dict()


class Flight:
    """One flight of the mission over ``link``; ``await run()`` returns the FlightResult."""

    def __init__(self, cfg: AppConfig, link: VehicleLink, flight_log: FlightLog | None = None,
                 stepper: Stepper | None = None) -> None:
        self.cfg = cfg
        self.link = link
        self.vehicle = link.state
        self.log = flight_log if flight_log is not None else FlightLog()
        self.stepper: Stepper = stepper if stepper is not None else SoloStepper(cfg)
        self.path = self.stepper.control_path()
        self.period_s = 1.0 / cfg.loop.rate_hz
        self.phase = Phase.CONNECT
        self.mission: Mission | None = None
        #: ``mission.source = "vehicle"``: the route downloaded from the vehicle (:meth:`download_route`)
        self.route: Route | None = None
        self.pipeline: StepPipeline | None = None
        self.recorder: Recorder | None = None
        self.takeoff = Takeoff(in_case=cfg.mission.takeoff_in_case, tolerance_m=cfg.vehicle.takeoff_tolerance_m,
                               timeout_s=cfg.vehicle.takeoff_timeout_s)
        self.failsafe: Failsafe | None = None
        self.failsafe_history: list[str] = []
        self.signal: str | None = None
        #: why the landing was not confirmed (None: landed, or no landing was asked for)
        self.land_failure: str | None = None
        #: how the flight ended (set once it has: :attr:`ended`): what stopped it (None: flown), landed
        self.stop: Failsafe | None = None
        self.landed = False
        self.ended = False
        self._ticker: asyncio.Task[None] | None = None
        self._armed_by_us = False
        self._abandon = False
        self._stopped = asyncio.Event()
        self._event = asyncio.Event()
        self._tick = asyncio.Event()
        self._estimates_logged = 0

    # -- the sequence, top to bottom -------------------------------------------------------
    async def run(self) -> FlightResult:
        """Fly the whole flight; never raises for flight problems (they end in the result)."""
        try:
            if await self.stage(self.start) and await self.stage(self.take_off):
                await self.stage(self._fly_and_finish)
        finally:
            await self.close()
        return self.result()

    async def _fly_and_finish(self) -> None:
        await self._fly_mission()
        await self.end()

    # -- the stages, for run() and the API (esaf2c_offboard.api) -----------------------------
    async def stage(self, step: Callable[[], Awaitable[None]]) -> bool:
        """Run one stage of the flight; True when it went on. An error or a signal ends the flight there (as the
        failsafe actions say: nothing before arming, else land or hold; a second signal exits at once) and False
        is returned; so it is after the flight has ended (:attr:`ended`)."""
        if self.ended:
            return False
        try:
            try:
                await step()
                return not self.ended
            except Interrupted:
                self.stop = Failsafe(FailsafeReason.SIGNAL, Action(self.cfg.failsafe.signal_action),
                                     self.vehicle.now_s(), self.signal or "")
                self.landed = await self._abort_on_ground_or_land()
            except FlightError as exc:
                self.stop = Failsafe(FailsafeReason.ERROR, Action.EXIT, self.vehicle.now_s(), str(exc))
                log.error("%s", exc)
                self.landed = await self._abort_on_ground_or_land()
        except Abandoned:
            self.stop = Failsafe(FailsafeReason.SIGNAL, Action.EXIT, self.vehicle.now_s(), self.signal or "")
            self.landed = self.vehicle.on_ground
            log.error("exiting at once, the autopilot's own failsafe in charge; last seen: %s", self.last_seen())
        self.ended = True
        return False

    async def start(self) -> None:
        """Connect, wait for a valid position, start the ticks, pre-stream (PX4): ready to arm."""
        await self._connect()
        await self._wait_for_position()
        self._ticker = asyncio.create_task(self.stepper.run_ticks(self))
        await self._prestream()

    async def take_off(self) -> None:
        """Enter OFFBOARD / GUIDED, arm, take off to the mission's first altitude and start the mission."""
        await self._enter_offboard_and_arm()
        await self._take_off()

    def set_mission(self, mission: MissionConfig) -> None:
        """Before the take-off: fly ``mission`` instead of the config's, from where the vehicle is (the API's
        take-off altitude)."""
        p = self.vehicle.position
        assert p is not None and not self._armed_by_us
        self.cfg = replace(self.cfg, mission=mission)
        self.prepare(p.pos_ned_m)

    async def fly(self, track: Track) -> None:
        """Fly ``track`` (NED, from its time 0 at the next step) to its end, as the mission is flown (the API).

        A failsafe during it acts (:meth:`end`) and ends the flight (:attr:`ended`); after its end the
        vehicle holds the track's last reference until the next stage.
        """
        assert self.pipeline is not None
        self.pipeline.follow(track)
        self.pipeline.restart_clock()
        self.phase = Phase.CONTROL
        await self._fly_mission()
        if self.failsafe is not None:
            await self.end()

    async def end(self) -> None:
        """Land (or, after a failsafe, its action); the flight has ended."""
        self.landed = await self._finish()
        self.ended = True

    async def close(self) -> None:
        """Stop the ticks and close the log (the link is the caller's)."""
        if self._ticker is not None:
            self._ticker.cancel()
            await asyncio.wait([self._ticker], timeout=1.0)
            self._ticker = None
        self.log.close()

    async def _connect(self) -> None:
        self.phase = Phase.CONNECT
        connect = asyncio.ensure_future(self.link.connect(self.cfg.link.connect_timeout_s))
        stopped = asyncio.ensure_future(self._stopped.wait())
        await asyncio.wait((connect, stopped), return_when=asyncio.FIRST_COMPLETED)
        stopped.cancel()
        if not connect.done():
            connect.cancel()
            await asyncio.wait((connect,))
            raise Interrupted()
        try:
            autopilot = connect.result()
        except TimeoutError as exc:
            raise FlightError(str(exc)) from None
        log.info("connected to %s, mode %s", autopilot.name, self.vehicle.mode or "?")
        self._refuse_second_source()
        await self.request_rates()

    def _refuse_second_source(self) -> None:
        """Before arming, two sources claiming the vehicle end the flight with the link's one line naming both
        and the setting that picks one; after arming the link keeps the locked source and counts the other."""
        if self.vehicle.source_conflict:
            raise FlightError(self.vehicle.source_conflict)

    async def request_rates(self) -> None:
        """The streams the loop needs, at its rate (again after a reboot, which resets them)."""
        await self.link.commands.request_rates(self.cfg.loop.rate_hz, self.stepper.stop_streams)

    async def _wait_for_position(self) -> None:
        self.phase = Phase.WAIT_POSITION
        timeout = self.cfg.vehicle.position_timeout_s
        v = self.vehicle
        if not await self.wait_until(lambda: v.position is not None or v.source_conflict is not None, timeout,
                                     wall_fallback=True):
            raise FlightError(f"no valid LOCAL_POSITION_NED within {timeout:g} s")
        self._refuse_second_source()     # a second source heard after the connect (the forger's never sends one)
        await self.stepper.join(self)
        if self.cfg.mission.flown_kind() == "vehicle":
            self.route = await self.download_route()
        p = self.vehicle.position
        assert p is not None
        self.prepare(p.pos_ned_m)
        log.info("position valid: NED %.2f %.2f %.2f m", *p.pos_ned_m)

    async def download_route(self) -> Route:
        """``mission.source = "vehicle"``: the mission stored on the vehicle as a route about its home.

        ArduPilot's item 0 is its home, not a place to fly: it is dropped. The route's local frame is the
        vehicle's, whose origin is taken to be its home (as the plan's is its planned home). Decision: a download
        that fails or an item the app cannot fly is a FlightError (exit 1, before take-off): it is what the
        vehicle holds, not a config key that is wrong.
        """
        timeout = self.cfg.mission.download_timeout_s
        try:
            items = await self.link.download_mission(timeout)
            home = await wait_for_home(self.link, timeout)
        except (MissionDownloadError, TimeoutError) as exc:
            raise FlightError(f"mission.source = \"vehicle\": {exc}") from None
        if self.vehicle.autopilot == ARDUPILOT and items and items[0].seq == 0:
            items = items[1:]
        try:
            route = mission_from_items(items, home, self.cfg.mission.cruise_mps)
        except PlanError as exc:
            raise FlightError(f"mission.source = \"vehicle\": {exc}") from None
        log.info("the vehicle's mission: %d items, %d points to fly, home %.7f %.7f %.1f m (%s)", len(items),
                 len(route.points), *home, self.vehicle.home_source)
        return route

    def prepare(self, start_ned_m: Vec3) -> None:
        """The mission from ``start_ned_m`` (NED m), its recorder and the step pipeline that will fly it."""
        self.mission = m = Mission(self.cfg.mission, start_ned_m, route=self.route)
        first_end = m.change_times_s[1] if len(m.change_times_s) > 1 else m.duration_s
        self.recorder = Recorder(self.log, FlightSummary(
            change_times_s=m.change_times_s, first_target_ned_m=m.first_target_ned_m, first_segment_end_s=first_end,
            settle_s=self.cfg.log.settle_s, takeoff_in_case=self.cfg.mission.takeoff_in_case),
            self.stepper.controller_states, self.vehicle.counters.as_dict)
        self.pipeline = StepPipeline(
            self.cfg.failsafe, period_s=self.period_s, vehicle_clock=self.cfg.loop.clock == "vehicle",
            vehicle=self.vehicle, path=self.path, track=m, send=self.link.send_velocity_ned,
            record=lambda st, sent, lat, phase: self.stepper.record(self, st, sent, lat, phase), on_trip=self.trip)

    async def _prestream(self) -> None:
        assert self.vehicle.autopilot is not None
        if not self.vehicle.autopilot.takeoff_command:
            self.phase = Phase.PRESTREAM
            await self.wait_until(lambda: False, self.cfg.vehicle.prestream_s)

    async def _enter_offboard_and_arm(self) -> None:
        await self.wait_until(lambda: False, self.stepper.arm_delay_s)
        autopilot = self.vehicle.autopilot
        assert autopilot is not None
        want, timeout = autopilot.offboard_mode, self.cfg.vehicle.ready_timeout_s
        self.phase = Phase.ARMING_QUIET if autopilot.takeoff_command else Phase.ARMING
        deadline, wall_deadline = self.vehicle.now_s() + timeout, time.monotonic() + self._wall_bound(timeout)
        while True:
            self._refuse_second_source()
            if self.vehicle.mode != want:
                await self.link.commands.set_mode(want)
                await self.wait_until(lambda: self.vehicle.mode == want, 1.0)
            if self.vehicle.mode == want and not self.vehicle.armed:
                await self.link.commands.arm()
                await self.wait_until(lambda: self.vehicle.armed, 1.0)
            if self.vehicle.mode == want and self.vehicle.armed:
                log.info("%s and armed", want)
                self._armed_by_us = True
                return
            if self.vehicle.now_s() > deadline or time.monotonic() > wall_deadline:
                last = self.vehicle.statustexts[-1] if self.vehicle.statustexts else "none"
                raise FlightError(f"vehicle not ready within vehicle.ready_timeout_s = {timeout:g} s "
                                  f"(mode {self.vehicle.mode or '?'}, armed {self.vehicle.armed}; "
                                  f"last autopilot message: {last})")
            await self.wait_until(lambda: False, self.cfg.vehicle.arm_retry_s)

    async def _take_off(self) -> None:
        """The take-off to the mission's first altitude, a phase of its own (see :mod:`esaf2c_offboard.takeoff`);
        a failsafe acts during it as in the mission."""
        autopilot, mission, pipeline, start = self.vehicle.autopilot, self.mission, self.pipeline, self.vehicle.position
        assert autopilot is not None and mission is not None and pipeline is not None and start is not None
        alt, to = -mission.first_target_ned_m[2], self.takeoff
        state = to.begin(alt, start.pos_ned_m, by_command=autopilot.takeoff_command, now_s=self._loop_now())
        if state == TakeoffState.IN_CASE:
            self._start_mission()        # the controllers fly the mission from the ground; the climb is watched
        else:
            self.phase = Phase.TAKEOFF
            if to.track is not None:
                pipeline.follow(to.track)
                log.info("taking off to %.2f m: the controllers climb straight up", alt)
            else:
                if to.in_case:
                    pipeline.restart_clock(to.start_s)
                log.info("taking off to %.2f m with MAV_CMD_NAV_TAKEOFF", alt)
                if not await self.link.commands.takeoff(alt):
                    raise FlightError(f"MAV_CMD_NAV_TAKEOFF to {alt:.2f} m refused")

        def over() -> bool:
            p = self.vehicle.position
            done = to.update(p.pos_ned_m if p is not None else None, self._loop_now()) == TakeoffState.REACHED
            return done or self.failsafe is not None or pipeline.mission_done

        await self.wait_until(over, to.timeout_s)
        if to.state != TakeoffState.REACHED:
            if self.failsafe is not None or pipeline.mission_done:
                return  # the mission loop acts on it
            raise FlightError(f"take-off to {alt:.2f} m not reached within {to.timeout_s:g} s")
        log.info("take-off: %.2f m reached after %.2f s", alt, to.duration_s)
        if self.phase == Phase.TAKEOFF:
            if not to.in_case:
                self.mission = Mission(self.cfg.mission, to.mission_start_ned_m(), route=self.route)
            self._start_mission()

    def _start_mission(self) -> None:
        """The controllers fly the mission; its clock starts at the next step unless it runs already (in case)."""
        assert self.pipeline is not None and self.mission is not None
        self.pipeline.follow(self.mission)
        if not self.cfg.mission.takeoff_in_case:
            self.pipeline.restart_clock()
        self.phase = Phase.CONTROL

    async def _fly_mission(self) -> None:
        assert self.pipeline is not None
        while True:
            await self._event.wait()
            self._event.clear()
            if self.pipeline.mission_done:
                log.info("mission complete")
                return
            if self.signal is not None and self.failsafe is None:
                self.failsafe = Failsafe(FailsafeReason.SIGNAL, Action(self.cfg.failsafe.signal_action),
                                         self.vehicle.now_s(), self.signal)
                self.failsafe_history.append(self.failsafe.label)
            fs = self.failsafe
            if fs is None:
                continue
            log.warning("failsafe: %s -> %s", fs.label, fs.action)
            if await recover(self, fs):
                self.failsafe = None
                continue
            return

    async def _finish(self) -> bool:
        fs = self.failsafe
        if fs is None or fs.action == Action.LAND:
            return await self._land()
        if fs.action != Action.HOLD:
            self.phase = Phase.RELEASED
        return self.vehicle.on_ground

    # -- the landing -----------------------------------------------------------------------
    async def _land(self) -> bool:
        autopilot = self.vehicle.autopilot
        assert autopilot is not None
        delay = self.stepper.land_delay_s
        if delay > 0.0 and self.signal is None and not self.vehicle.on_ground:
            self.phase = Phase.HOLD
            await self.link.commands.set_mode(autopilot.hold_mode)
            await self.wait_until(lambda: False, delay, interruptible=False)
        self.phase = Phase.LAND
        timeout = self.cfg.vehicle.land_timeout_s
        deadline, wall_deadline = self.vehicle.now_s() + timeout, time.monotonic() + self._wall_bound(timeout)
        while self.vehicle.mode != autopilot.land_mode and not self.vehicle.on_ground:
            await self.link.commands.set_mode(autopilot.land_mode)
            if await self.wait_until(lambda: self.vehicle.mode == autopilot.land_mode or self.vehicle.on_ground, 1.0,
                                     interruptible=False):
                break
            if self.vehicle.now_s() > deadline or time.monotonic() > wall_deadline:
                return self._not_landed(f"vehicle did not accept {autopilot.land_mode} within "
                                        f"vehicle.land_timeout_s = {timeout:g} s")
        log.info("landing")
        remaining = max(deadline - self.vehicle.now_s(), 0.0)
        if not await self.wait_until(lambda: self.vehicle.on_ground, remaining, interruptible=False):
            return self._not_landed(f"not landed within vehicle.land_timeout_s = {timeout:g} s")
        if self.vehicle.armed and not await self.wait_until(lambda: not self.vehicle.armed, 3.0, interruptible=False):
            await self.link.commands.disarm()
            await self.wait_until(lambda: not self.vehicle.armed, 2.0, interruptible=False)
        log.info("landed%s", "" if not self.vehicle.armed else " (still armed)")
        return True

    def _not_landed(self, why: str) -> bool:
        """The landing was not confirmed: say what was last seen; the autopilot's own failsafe is in charge."""
        self.land_failure = f"{why} (last seen: {self.last_seen()})"
        log.error("%s; exiting, the autopilot's own failsafe in charge", self.land_failure)
        return False

    def last_seen(self) -> str:
        """What was last seen of the vehicle (:func:`~esaf2c_offboard.recovery.last_seen`)."""
        return last_seen(self.vehicle)

    async def _abort_on_ground_or_land(self) -> bool:
        """After an error or a signal: nothing to do before the app armed the vehicle (it exits at once); else land
        (or hold, as ``failsafe.signal_action`` says)."""
        if not self._armed_by_us or not self.vehicle.armed or self.vehicle.autopilot is None:
            self.phase = Phase.RELEASED
            return self.vehicle.on_ground
        if self.signal is not None and self.cfg.failsafe.signal_action == Action.HOLD:
            self.phase = Phase.HOLD
            await self.link.commands.set_mode(self.vehicle.autopilot.hold_mode)
            return self.vehicle.on_ground
        return await self._land()

    # -- entry points for the stepper, the CLI and the swarm -------------------------------
    def request_stop(self, name: str) -> None:
        """Ctrl-C / SIGTERM: before arming exit at once; in flight land (or hold), bounded; a second one exits at once
        (exit 1), leaving the autopilot's own failsafe in charge."""
        if self.signal is not None:
            log.warning("%s again: exiting now", name)
            self._abandon = True
            self._event.set()
            self._tick.set()
            return
        log.warning("%s: %s", name, "landing" if self.cfg.failsafe.signal_action == Action.LAND else "holding")
        self.signal = name
        self._stopped.set()
        if self.phase == Phase.CONTROL:
            self.trip(Failsafe(FailsafeReason.SIGNAL, Action(self.cfg.failsafe.signal_action), self.vehicle.now_s(),
                               name))
        self._event.set()
        self._tick.set()

    def trip(self, fs: Failsafe) -> None:
        """A failsafe tripped: the mission stops (phase ``failsafe``) and its action follows, unless one has."""
        if self.failsafe is None:
            self.failsafe = fs
            self.failsafe_history.append(fs.label)
            self.phase = Phase.FAILSAFE
            self._event.set()
            self.stepper.tripped(self, fs)

    def tick(self, pos: Position | None, fresh: bool, tick_s: float) -> None:
        """One tick of the loop at ``tick_s`` (loop clock, s) with the newest position: what the phase wants."""
        phase, pipeline = self.phase, self.pipeline
        if phase in (Phase.PRESTREAM, Phase.ARMING, Phase.WAIT_MODE):
            self.link.send_velocity_ned(ZERO)
        elif pos is not None and pipeline is not None and phase in (Phase.CONTROL, Phase.TAKEOFF):
            now_v = self.vehicle.now_s() if not fresh else max(pos.t_s, self.vehicle.now_s())
            st = StepRecord(pos, fresh, tick_s, now_v, time.monotonic(), phase)
            if phase == Phase.CONTROL or self.takeoff.state == TakeoffState.CLIMBING:
                if pipeline.before(st):
                    self.stepper.step(self, st)
                if pipeline.mission_done:
                    self._event.set()
            elif fresh:   # the autopilot's own climb (ArduCopter's NAV_TAKEOFF): logged, nothing sent
                assert self.mission is not None
                st.t_m = tick_s - self.takeoff.start_s
                st.ref = self.takeoff.climb_reference(pos.pos_ned_m, st.t_m, self.mission)
                self.stepper.record(self, st, ZERO, None, Phase.TAKEOFF)
        self._tick.set()

    def log_model(self) -> None:
        """Log the velocity response each time an online estimate changes it."""
        if self.path.estimates != self._estimates_logged:
            self._estimates_logged = self.path.estimates
            m = self.path.model
            log.info("velocity response: dead time x/y/z %s ms, tau %s s, gain %s",
                     "/".join(f"{d * 1e3:.0f}" for d in m.delay_s), "/".join(f"{t:.2f}" for t in m.tau_s),
                     "/".join(f"{g:.2f}" for g in m.gain))

    def _wall_bound(self, timeout_s: float) -> float:
        """Wall s a wait of ``timeout_s`` vehicle s may take at most: at the clock's speed, plus a slack."""
        return timeout_s / max(self.vehicle.clock.speed, 1.0) + WALL_SLACK_S

    async def wait_until(self, pred: Callable[[], bool], timeout_s: float, *, interruptible: bool = True,
                         wall_fallback: bool = False) -> bool:
        """Wait until ``pred()`` or ``timeout_s`` of vehicle time; :class:`Interrupted` on a signal if interruptible.

        Bounded on the wall clock too (:meth:`_wall_bound`), so a vehicle clock that stops advancing (forged
        traffic) never holds it. ``wall_fallback``: before the vehicle has sent a timestamp, the timeout runs on
        the wall clock. Decision: the wall bound divides by the clock's speed-up, at least 1.
        """
        start_v, start_w = self.vehicle.now_s(), time.monotonic()
        while True:
            if pred():
                return True
            if self._abandon:
                raise Abandoned()
            if interruptible and self.signal is not None:
                raise Interrupted()
            elapsed = self.vehicle.now_s() - start_v
            wall = time.monotonic() - start_w
            if wall_fallback and not self.vehicle.clock.started:
                elapsed = wall
            if elapsed >= timeout_s or wall >= self._wall_bound(timeout_s):
                return False
            self._tick.clear()
            try:
                await asyncio.wait_for(self._tick.wait(), 0.02)
            except TimeoutError:
                pass

    def _loop_now(self) -> float:
        """The loop's clock now (s): the vehicle's, or the monotonic wall clock (``loop.clock``)."""
        return self.vehicle.now_s() if self.cfg.loop.clock == "vehicle" else time.monotonic()

    def result(self) -> FlightResult:
        """How the flight went (its end, if it has ended), its report and its steps."""
        stop, landed = self.stop, self.landed
        fs = self.failsafe.label if self.failsafe else None
        reason = stop.label if stop is not None and stop.reason == FailsafeReason.SIGNAL else (
            stop.detail if stop is not None else (fs or self.land_failure or "ok"))
        stop = stop or self.failsafe
        recorder = self.recorder or Recorder(self.log, FlightSummary(
            change_times_s=[0.0], first_target_ned_m=ZERO, first_segment_end_s=0.0, settle_s=self.cfg.log.settle_s,
            takeoff_in_case=self.cfg.mission.takeoff_in_case), self.stepper.controller_states,
            self.vehicle.counters.as_dict)
        summary = recorder.summary.result(
            rate_hz=self.cfg.loop.rate_hz, counters=self.vehicle.counters.as_dict(), failsafe=fs, landed=landed,
            exit_reason=reason, missed_deadlines=self.pipeline.missed_deadlines if self.pipeline else 0,
            controller=self.cfg.controller.name,
            autopilot=self.vehicle.autopilot.name if self.vehicle.autopilot else "none", takeoff=self.takeoff.report(),
            held_s=self.pipeline.held_s if self.pipeline else 0.0)
        m = self.path.model
        report = FlightReport(**summary, failsafes=list(self.failsafe_history), response={
            "gain": list(m.gain), "tau_s": list(m.tau_s), "delay_s": list(m.delay_s), "estimates": self.path.estimates})
        return FlightResult(0 if reason == "ok" else 1, reason, fs, landed, report, self.log.samples,
                            recorder.summary.latency, stop)
