"""The offboard flight: the async sequencer of one vehicle, read top to bottom.

connect -> wait for a valid position -> pre-stream setpoints (PX4) -> OFFBOARD / GUIDED, checked in the HEARTBEAT
-> arm (retried within a bounded wait) -> take off (:class:`~esaf2c_offboard.takeoff.Takeoff`) -> fly the mission on
the step pipeline (:class:`~esaf2c_offboard.step.StepPipeline`: the checks, the control path, the send, the record)
-> land -> disarm. What runs the control steps is a :class:`~esaf2c_offboard.stepper.Stepper`: the flight's own
(``SoloStepper``) or a swarm's batch (``swarm.fleet``), which also stagger, join a common frame and hear of failsafes.

Clock: in ``vehicle`` mode the loop steps on each LOCAL_POSITION_NED and takes dt from its time_boot_ms, so a SITL
running K times faster than real time flies a 30 s mission in 30/K s of wall time with the true dt; in ``wall``
mode it steps on absolute monotonic deadlines (no drift) with the newest position. Timeouts are measured on the
vehicle clock and bounded on the wall clock too (:class:`~esaf2c_offboard.waits.VehicleWaits`). The stages' bodies
are units of their own: ``arming``, ``climb`` (over ``takeoff``), ``recovery`` (the mission loop), ``landing``.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Awaitable, Callable
from dataclasses import replace

from esaf2c_offboard.arming import connect, enter_offboard_and_arm, wait_for_position
from esaf2c_offboard.climb import reach_altitude, start_climb
from esaf2c_offboard.config import AppConfig
from esaf2c_offboard.landing import abort, finish
from esaf2c_offboard.link import VehicleLink
from esaf2c_offboard.link.mission_protocol import MissionDownloadError
from esaf2c_offboard.link.telemetry import Position
from esaf2c_offboard.log import FlightLog, FlightSummary, Recorder
from esaf2c_offboard.mission import Mission, Route
from esaf2c_offboard.mission.config import MissionConfig
from esaf2c_offboard.mission.download import download_route
from esaf2c_offboard.mission.trajectory import load_splines
from esaf2c_offboard.phases import Action, Phase
from esaf2c_offboard.recovery import fly_mission, last_seen
from esaf2c_offboard.report import FlightReport, FlightResult, exit_reason, response_report
from esaf2c_offboard.step import ZERO, Failsafe, FailsafeReason, StepPipeline, StepRecord, Vec3
from esaf2c_offboard.step.pipeline import Track
from esaf2c_offboard.stepper import SoloStepper, Stepper
from esaf2c_offboard.takeoff import Takeoff, TakeoffState
from esaf2c_offboard.waits import Abandoned, FlightError, Interrupted, VehicleWaits

log = logging.getLogger(__name__)


class Flight:
    """One flight of the mission over ``link``; ``await run()`` returns the FlightResult."""

    def __init__(self, cfg: AppConfig, link: VehicleLink, flight_log: FlightLog | None = None,
                 stepper: Stepper | None = None) -> None:
        self.cfg = cfg
        if cfg.mission.builds_spline():
            load_splines()   # now: the mission's spline is built after the take-off, with the loop running
        self.link = link
        self.vehicle = link.state
        self.log = flight_log if flight_log is not None else FlightLog()
        self.stepper: Stepper = stepper if stepper is not None else SoloStepper(cfg)
        self.path = self.stepper.control_path()
        self.period_s = 1.0 / cfg.loop.rate_hz
        self.waits = VehicleWaits(self.vehicle, vehicle_clock=cfg.loop.clock == "vehicle")
        self.phase = Phase.CONNECT
        self.mission: Mission | None = None
        #: ``mission.source = "vehicle"``: the route downloaded from the vehicle
        self.route: Route | None = None
        self.pipeline: StepPipeline | None = None
        self.recorder: Recorder | None = None
        self.takeoff = Takeoff(in_case=cfg.mission.takeoff_in_case, tolerance_m=cfg.vehicle.takeoff_tolerance_m,
                               timeout_s=cfg.vehicle.takeoff_timeout_s)
        self.failsafe: Failsafe | None = None
        self.failsafe_history: list[str] = []
        #: why the landing was not confirmed (None: landed, or no landing was asked for)
        self.land_failure: str | None = None
        #: how the flight ended (set once it has: :attr:`ended`): what stopped it (None: flown), landed
        self.stop: Failsafe | None = None
        self.landed = False
        self.ended = False
        self._ticker: asyncio.Task[None] | None = None
        self._armed_by_us = False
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
        await fly_mission(self)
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
                                     self.vehicle.now_s(), self.waits.signal or "")
                self.landed = await abort(self, self._armed_by_us)
            except FlightError as exc:
                self.stop = Failsafe(FailsafeReason.ERROR, Action.EXIT, self.vehicle.now_s(), str(exc))
                log.error("%s", exc)
                self.landed = await abort(self, self._armed_by_us)
        except Abandoned:
            self.stop = Failsafe(FailsafeReason.SIGNAL, Action.EXIT, self.vehicle.now_s(), self.waits.signal or "")
            self.landed = self.vehicle.on_ground
            log.error("exiting at once, the autopilot's own failsafe in charge; last seen: %s", last_seen(self.vehicle))
        self.ended = True
        return False

    async def start(self) -> None:
        """Connect, wait for a valid position, start the ticks, pre-stream (PX4): ready to arm."""
        self.phase = Phase.CONNECT
        await connect(self.link, self.waits, self.cfg.link.connect_timeout_s)
        await self.request_rates()
        await self._wait_for_position()
        self._ticker = asyncio.create_task(self.stepper.run_ticks(self))
        assert self.vehicle.autopilot is not None
        if not self.vehicle.autopilot.takeoff_command:
            self.phase = Phase.PRESTREAM
            await self.waits.pause(self.cfg.vehicle.prestream_s)

    async def take_off(self) -> None:
        """Enter OFFBOARD / GUIDED, arm, take off to the mission's first altitude and start the mission."""
        await self.waits.pause(self.stepper.arm_delay_s)
        assert self.vehicle.autopilot is not None
        self.phase = Phase.ARMING_QUIET if self.vehicle.autopilot.takeoff_command else Phase.ARMING
        await enter_offboard_and_arm(self.link, self.waits, self.cfg.vehicle)
        self._armed_by_us = True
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
        await fly_mission(self)
        if self.failsafe is not None:
            await self.end()

    async def end(self) -> None:
        """Land (or, after a failsafe, its action: :func:`~esaf2c_offboard.landing.finish`); the flight has ended."""
        self.landed = await finish(self, self.failsafe)
        self.ended = True

    async def close(self) -> None:
        """Stop the ticks and close the log (the link is the caller's)."""
        if self._ticker is not None:
            self._ticker.cancel()
            await asyncio.wait([self._ticker], timeout=1.0)
            self._ticker = None
        self.log.close()

    async def request_rates(self) -> None:
        """The streams the loop needs, at its rate (again after a reboot, which resets them)."""
        await self.link.commands.request_rates(self.cfg.loop.rate_hz, self.stepper.stop_streams)

    async def _wait_for_position(self) -> None:
        self.phase = Phase.WAIT_POSITION
        await wait_for_position(self.waits, self.cfg.vehicle.position_timeout_s)
        await self.stepper.join(self)
        if self.cfg.mission.flown_kind() == "vehicle":
            try:
                self.route = await download_route(self.link, self.cfg.mission.download_timeout_s,
                                                  self.cfg.mission.cruise_mps)
            except MissionDownloadError as exc:   # what the vehicle holds, not a config key: exit 1, before take-off
                raise FlightError(str(exc)) from None
        p = self.vehicle.position
        assert p is not None
        self.prepare(p.pos_ned_m)
        log.info("position valid: NED %.2f %.2f %.2f m", *p.pos_ned_m)

    def prepare(self, start_ned_m: Vec3) -> None:
        """The mission from ``start_ned_m`` (NED m), its recorder and the step pipeline that will fly it."""
        self.mission = m = Mission(self.cfg.mission, start_ned_m, route=self.route)
        self.recorder = Recorder(self.log, self._summary(m), self.stepper.controller_states,
                                 self.vehicle.counters.as_dict)
        self.pipeline = StepPipeline(
            self.cfg.failsafe, period_s=self.period_s, vehicle_clock=self.cfg.loop.clock == "vehicle",
            vehicle=self.vehicle, path=self.path, track=m, send=self.link.send_velocity_ned,
            record=lambda st, sent, lat, phase: self.stepper.record(self, st, sent, lat, phase), on_trip=self.trip)

    async def _take_off(self) -> None:
        """The take-off to the mission's first altitude, a phase of its own (:mod:`esaf2c_offboard.takeoff`, flown
        by :mod:`esaf2c_offboard.climb`); a failsafe acts during it as in the mission."""
        autopilot, mission, pipeline, start = self.vehicle.autopilot, self.mission, self.pipeline, self.vehicle.position
        assert autopilot is not None and mission is not None and pipeline is not None and start is not None
        to = self.takeoff
        if to.begin(-mission.first_target_ned_m[2], start.pos_ned_m, by_command=autopilot.takeoff_command,
                    now_s=self.waits.loop_now()) == TakeoffState.IN_CASE:
            self._start_mission()        # the controllers fly the mission from the ground; the climb is watched
        else:
            self.phase = Phase.TAKEOFF
            await start_climb(to, self.link, pipeline)
        if not await reach_altitude(to, self.waits, lambda: self.failsafe is not None or pipeline.mission_done):
            return  # the mission loop acts on it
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

    # -- entry points for the stepper, the CLI and the swarm -------------------------------
    def request_stop(self, name: str) -> None:
        """Ctrl-C / SIGTERM: before arming exit at once; once armed land (or hold), bounded, tripped as a failsafe in
        the take-off as in the mission (decision: one summary either way); a second one exits at once (exit 1)."""
        if self.waits.signal is not None:
            log.warning("%s again: exiting now", name)
            self.waits.abandon()
            return
        log.warning("%s: %s", name, "landing" if self.cfg.failsafe.signal_action == Action.LAND else "holding")
        self.waits.interrupt(name)
        if self.phase in (Phase.CONTROL, Phase.TAKEOFF):
            self.trip(Failsafe(FailsafeReason.SIGNAL, Action(self.cfg.failsafe.signal_action), self.vehicle.now_s(),
                               name))

    def trip(self, fs: Failsafe) -> None:
        """A failsafe tripped: the mission stops (phase ``failsafe``) and its action follows, unless one has."""
        if self.failsafe is None:
            self.failsafe = fs
            self.failsafe_history.append(fs.label)
            self.phase = Phase.FAILSAFE
            self.waits.wake()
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
                    self.waits.wake()
            elif fresh:   # the autopilot's own climb (ArduCopter's NAV_TAKEOFF): logged, nothing sent
                assert self.mission is not None
                st.t_m = tick_s - self.takeoff.start_s
                st.ref = self.takeoff.climb_reference(pos.pos_ned_m, st.t_m, self.mission)
                self.stepper.record(self, st, ZERO, None, Phase.TAKEOFF)
        self.waits.ticked()

    def log_model(self) -> None:
        """Log the velocity response each time an online estimate changes it."""
        if self.path.estimates != self._estimates_logged:
            self._estimates_logged = self.path.estimates
            m = self.path.model
            log.info("velocity response: dead time x/y/z %s ms, tau %s s, gain %s",
                     "/".join(f"{d * 1e3:.0f}" for d in m.delay_s), "/".join(f"{t:.2f}" for t in m.tau_s),
                     "/".join(f"{g:.2f}" for g in m.gain))

    def _summary(self, mission: Mission | None) -> FlightSummary:
        return FlightSummary.of_mission(mission, settle_s=self.cfg.log.settle_s, lead_s=self.cfg.loop.reference_lead_s,
                                        takeoff_in_case=self.cfg.mission.takeoff_in_case)

    def result(self) -> FlightResult:
        """How the flight went (its end, if it has ended), its report and its steps."""
        fs = self.failsafe.label if self.failsafe else None
        reason = exit_reason(self.stop, fs, self.land_failure)
        summary = self.recorder.summary if self.recorder is not None else self._summary(None)
        report = FlightReport(**summary.result(
            rate_hz=self.cfg.loop.rate_hz, counters=self.vehicle.counters.as_dict(), failsafe=fs, landed=self.landed,
            exit_reason=reason, missed_deadlines=self.pipeline.missed_deadlines if self.pipeline else 0,
            controller=self.cfg.controller.name, autopilot=self.vehicle.autopilot.name if self.vehicle.autopilot
            else "none", takeoff=self.takeoff.report(), held_s=self.pipeline.held_s if self.pipeline else 0.0),
            failsafes=list(self.failsafe_history), response=response_report(self.path.model, self.path.estimates))
        return FlightResult(0 if reason == "ok" else 1, reason, fs, self.landed, report, self.log.samples,
                            summary.latency, self.stop or self.failsafe)
