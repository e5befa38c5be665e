"""The SITL vehicle: the plant and the autopilot rules behind an asyncio MAVLink UDP endpoint.

Like PX4 SITL it binds a local UDP port, sends its streams to 127.0.0.1:14540 (the offboard-API
port) and answers whoever talks to it; ``gcs`` adds a second link to 14550. Every timestamp it
sends (time_boot_ms, time_usec, TIMESYNC) is sim time since its boot, and every timer runs on
sim time. The plant advances in fixed control steps, K times faster than real time (``speed``),
paced by the app's answers too (``pace = "app"``, :meth:`Sitl.run`), or only when told to
(``lockstep``). Link faults (loss, delay, jitter, duplication, reordering) are seeded and counted,
in sim seconds. ``handle.SitlHandle`` runs it in a background thread.
"""

from __future__ import annotations

import asyncio
import errno
import functools
import heapq
import logging
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

from esaf2c_offboard.link.wire import DIALECT, parse_datagram
from sim_bridge.autopilot.plant import Quadrotor
from sim_bridge.autopilot.rules import PlantSample, Vehicle, VehicleRules, rules_within_plant
from sim_bridge.sitl.commands import RECEIVERS
from sim_bridge.sitl.config import SitlConfig
from sim_bridge.sitl.endpoint import Endpoint
from sim_bridge.sitl.faults import FaultInjector
from sim_bridge.sitl.messages import ENCODERS
from sim_bridge.sitl.mission import MissionStore, home_item
from sim_bridge.world.environment import EnvironmentConfig, load_environment
from sim_bridge.world.params import VehicleParams, load_vehicle_params

log = logging.getLogger(__name__)

_LOCAL_POSITION_NED = DIALECT.MAVLINK_MSG_ID_LOCAL_POSITION_NED
_PACED_BEHAVIOURS = ("offboard", "guided")
_SETPOINT_HANDLER = RECEIVERS[DIALECT.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED]

#: sim s the real-time loop steps before it reads its sockets again when it is behind
CATCH_UP_BATCH_S = 0.02
#: sim s behind ``speed`` x wall time beyond which the backlog is dropped, not replayed (an ``overrun``): half
#: PX4's COM_OF_LOSS_T, so a replay never ages a setpoint stream past it; a drop makes the sim's clock pause
MAX_LAG_S = 0.5
#: wall s between looks at the stop event while the sim waits for the app's answer (``pace = "app"``)
STOP_POLL_S = 0.05
#: pace = "app": wall s since the newest answer within which the app counts as pacing the sim
PACE_ACTIVE_S = 0.1
#: pace = "app": wall s over which the pace kept with the app is measured
PACE_WINDOW_S = 0.5


def steps_due(t_s: float, target_s: float, dt_s: float) -> int:
    """How many control steps of ``dt_s`` are due with the sim at ``t_s`` and the scaled wall clock at ``target_s``
    (sim s): those whose end, when their positions are sent, has come.

    Taking a step once half of it had come turned every wake-up half a period late (1 ms of wall time at 5x,
    the granularity of asyncio's epoll timer) into two steps at once, two positions sent together.
    """
    return max(math.floor((target_s - t_s) / dt_s + 1e-9), 0)


@dataclass(frozen=True)
class SitlSnapshot:
    """A snapshot of the SITL vehicle (sim time s, NED m, m/s, rad)."""

    t_s: float
    boot_s: float
    mode: str
    armed: bool
    landed: bool
    landed_state: str
    pos_ned_m: tuple[float, float, float]
    vel_ned_mps: tuple[float, float, float]
    euler_rad: tuple[float, float, float]
    wind_ned_mps: tuple[float, float, float]

    @property
    def alt_m(self) -> float:
        """Altitude above home, m (= -z)."""
        return -self.pos_ned_m[2]


class Sitl:
    """The SITL vehicle inside one asyncio loop: plant + :class:`Vehicle` + UDP endpoints.

    What it sends is encoded by ``messages.ENCODERS``, what it receives handled by ``commands.RECEIVERS``.
    ``plant`` is a ready plant (a swarm's view of one vehicle of its batch); None builds a :class:`Quadrotor`.
    """

    def __init__(self, config: SitlConfig, plant: Quadrotor | None = None) -> None:
        self.config = config
        self.counters: Counter[str] = Counter()
        self.params = (config.vehicle if isinstance(config.vehicle, VehicleParams)
                       else load_vehicle_params(config.vehicle or None))
        self.environment = (config.environment if isinstance(config.environment, EnvironmentConfig)
                            else load_environment(config.environment or None))
        self.plant = plant if plant is not None else Quadrotor(self.params, self.environment, seed=config.seed)
        self.t_s = float(self.plant.t_s)
        #: what the autopilot sees of the plant now (the position noisy when the environment says so)
        self.sample = self.read_plant()
        self.rules = rules_within_plant(config.rules, self.params)
        self.vehicle = Vehicle(self.rules, boot_t_s=self.t_s, sample=self.sample)
        #: an injected estimator fault: the reported local position is the true one plus this (NED, m)
        self.position_offset_ned_m = (0.0, 0.0, 0.0)
        #: estimator resets so far (ODOMETRY's reset_counter, 8 bits on the wire)
        self.estimator_resets = 0
        self.rx_faults = FaultInjector(config.faults, config.seed * 2 + 1)
        self.tx_faults = FaultInjector(config.faults, config.seed * 2 + 2)
        home = config.home
        #: the stored mission (``sitl.mission``); ArduPilot's item 0 is the home
        self.mission = MissionStore(home_item(home.lat_deg, home.lon_deg, home.alt_amsl_m)
                                    if config.autopilot == "ardupilot" else None)
        self._queue: list[tuple[float, int, Callable[[], None]]] = []
        self._queue_seq = 0
        self.endpoints: list[Endpoint] = []
        self._speed = float(config.speed)
        self._rebase = True
        self._sent_now = 0   # datagrams sent at once (not dropped or delayed by the outgoing faults)
        #: pace = "app": set when an answer comes (the run loop waits on it); a swarm shares the swarm's
        self.pace_wake = asyncio.Event()
        #: pace = "app": a setpoint came since the last pace timeout, so positions sent are waited on
        self.pace_engaged = False
        #: pace = "app": a LOCAL_POSITION_NED went out (at once, to a peer) and no answer has come since
        self.pace_awaiting = False
        self._pace_last_answer_s = -math.inf
        self._free_speed = self._speed   # the pace kept with the app (sim s per wall s), run at when it is silent

    # ------------------------------------------------------------ lifecycle
    async def open(self) -> None:
        """Bind the UDP sockets of the offboard link (and the GCS link when configured).

        A taken local port falls back to any free port: the vehicle sends first, so clients find it.
        """
        cfg = self.config
        links = [("offboard", cfg.local_port, (cfg.remote_host, cfg.remote_port))]
        if cfg.gcs:
            links.append(("gcs", cfg.gcs_local_port, (cfg.remote_host, cfg.gcs_remote_port)))
        for i, (name, port, remote) in enumerate(links):
            await self._bind(self.add_endpoint(name, remote), port)
            log.info("%s link: bound %s:%d, streaming to %s:%d", name, cfg.bind_host, self.local_ports[i], *remote)

    async def _bind(self, ep: Endpoint, port: int) -> None:
        """Bind ``ep`` on the local ``port``, or on any free port when that one is taken (and not 0)."""
        loop = asyncio.get_running_loop()
        host = self.config.bind_host
        try:
            await loop.create_datagram_endpoint(lambda: ep, local_addr=(host, port))
        except OSError as exc:
            if port == 0 or exc.errno != errno.EADDRINUSE:
                raise
            log.warning("%s link: port %d is taken, binding any free port (clients hear us first)", ep.name, port)
            await loop.create_datagram_endpoint(lambda: ep, local_addr=(host, 0))

    def add_endpoint(self, name: str, remote: tuple[str, int]) -> Endpoint:
        """A new link streaming to ``remote``, not bound yet (:meth:`open` binds the configured ones)."""
        ep = Endpoint(name, len(self.endpoints), remote, self.transmit, self.on_datagram, self.counters)
        ep.reset(self.config, self.t_s)
        self.endpoints.append(ep)
        return ep

    @property
    def local_ports(self) -> list[int]:
        """The bound UDP ports, offboard link first."""
        return [ep.transport.get_extra_info("sockname")[1] for ep in self.endpoints if ep.transport]

    def close(self) -> None:
        """Close the sockets and log the counters."""
        for ep in self.endpoints:
            if ep.transport is not None:
                ep.transport.close()
        log.info("SITL stopped at t=%.2f s; counters: %s", self.t_s, dict(sorted(self.all_counters().items())))

    def all_counters(self) -> dict[str, int]:
        """Every counter: link and parser (rx_*, tx_*, setpoints_*) plus fault counters (faults_rx_*, faults_tx_*)."""
        out = dict(self.counters)
        out.update({f"faults_rx_{k}": v for k, v in self.rx_faults.counters.items()})
        out.update({f"faults_tx_{k}": v for k, v in self.tx_faults.counters.items()})
        return out

    def set_speed(self, speed: float) -> None:
        """Change the real-time factor K (sim seconds per wall second)."""
        if not (math.isfinite(speed) and 0.01 <= speed <= 1000.0):
            raise ValueError(f"speed must be in [0.01, 1000], got {speed!r}")
        self._speed = self._free_speed = float(speed)
        self._rebase = True

    def reboot(self) -> None:
        """Restart the autopilot: new boot time, disarmed, boot mode, default streams; the plant keeps flying."""
        self.vehicle = Vehicle(self.rules, boot_t_s=self.t_s, sample=self.sample)
        for ep in self.endpoints:
            ep.reset(self.config, self.t_s)
        self.counters["reboots"] += 1
        log.info("autopilot rebooted at t=%.2f s", self.t_s)

    def reset_position(self, delta_ned_m: tuple[float, float, float]) -> None:
        """An estimator position reset (EKF2's or EKF3's on a GPS or vision change): from now on the reported local
        position (LOCAL_POSITION_NED, ODOMETRY) is ``delta_ned_m`` (NED, m) further off the truth and stays so, and
        ODOMETRY's reset_counter goes up. The autopilot's own hold keeps flying the truth, as PX4 moves its own
        setpoints by a reset's delta."""
        if not all(math.isfinite(d) for d in delta_ned_m):
            raise ValueError(f"position reset must be finite, got {delta_ned_m!r}")
        o = self.position_offset_ned_m
        self.position_offset_ned_m = (o[0] + delta_ned_m[0], o[1] + delta_ned_m[1], o[2] + delta_ned_m[2])
        self.estimator_resets += 1
        self.counters["position_resets"] += 1
        log.info("estimator position reset by NED %.2f %.2f %.2f m at t=%.2f s", *delta_ned_m, self.t_s)

    def set_rules(self, rules: VehicleRules) -> None:
        """Put new autopilot rules in force (a PARAM_SET), capped by the plant's limits."""
        self.rules = rules_within_plant(rules, self.params)
        self.vehicle.rules = self.rules

    async def run(self, stop: asyncio.Event, until_s: float | None = None) -> None:
        """Advance the sim against the wall clock scaled by ``speed`` until ``stop`` is set or sim time ``until_s``.

        Behind the wall clock (the thread was descheduled, or a step costs too much) it catches up
        in batches of ``CATCH_UP_BATCH_S``, reading its sockets between them, and drops a backlog
        beyond ``MAX_LAG_S`` (counted in ``overruns``): replaying a long stall at once would age
        every peer's stream by it in no wall time at all, and trip the offboard-loss failsafe on
        setpoints that were sent on time.

        ``pace = "app"`` (as PX4's lockstep with its simulator): once the app streams setpoints, in OFFBOARD or
        GUIDED (where it commands the vehicle; a reboot or a mode change ends the pacing at once), a step
        after a LOCAL_POSITION_NED went out waits until the app has answered it, so the app's latency in
        sim time is set by the loop, not by the machine's load. Decisions: an answer is a parsed
        SET_POSITION_TARGET_LOCAL_NED, or any datagram the incoming faults drop or delay (its fate is the
        test's); only positions sent at once count (not those the outgoing faults drop or delay). The wait
        is bounded by ``pace_timeout_s`` of wall time (counted in ``pace_timeouts``): then the sim runs on by
        the wall clock alone until the app's next setpoint, so a silent app (a link cut, a stale test, an
        app that stopped) still sees time pass. Its default, 50 ms, is the app's ``VehicleClock.grace_s``:
        the app's clock stands still for that long without messages, so a wait the app does not answer
        never shows in its clock as vehicle time the sim did not fly. The waited wall time is not caught up.
        While no answer came for ``PACE_ACTIVE_S`` (the app is silent, or the link cut), the sim runs at the
        pace it kept with the app over the last ``PACE_WINDOW_S`` window (at most K), not at K: that is the
        speed the app's clock measured, so a stale-position or link-loss timer in the app runs as fast as the
        sim's, however slow the load made the paced flight.
        Extra answers (two setpoints for one position) let the next step go early; the app sends one per position.
        """
        loop = asyncio.get_running_loop()
        dt = self.config.control_dt_s
        batch = max(1, round(CATCH_UP_BATCH_S / dt))
        wall0 = sim0 = 0.0
        scale = self._speed
        window: tuple[float, float] | None = None   # (wall s, sim s) where the newest paced window began
        while not stop.is_set() and (until_s is None or self.t_s < until_s - 0.5 * dt):
            now = loop.time()
            paced_now = self.config.pace == "app" and now - self.pace_last_answer_s() <= PACE_ACTIVE_S
            if paced_now and window is None:
                window = (now, self.t_s)
            elif paced_now and window is not None and now - window[0] >= PACE_WINDOW_S:
                self._free_speed = min(max((self.t_s - window[1]) / (now - window[0]), 0.01), self._speed)
                window = (now, self.t_s)
            elif not paced_now:
                window = None
            want = self._speed if paced_now else min(self._free_speed, self._speed)
            if want != scale:
                scale, self._rebase = want, True
            if self._rebase:
                wall0, sim0, self._rebase = now, self.t_s, False
            target = sim0 + (now - wall0) * scale
            if until_s is not None:
                target = min(target, until_s + 0.5 * dt)   # to the step nearest until_s
            paced = False
            for _ in range(min(steps_due(self.t_s, target, dt), batch)):
                if self.pace_pending():
                    paced = True
                    break
                self.step()
            if paced:
                await self._await_answer(stop)
                wall0, sim0 = loop.time() - dt / scale, self.t_s   # the next step is due now
                continue
            if target - self.t_s > MAX_LAG_S:
                if not self.counters["overruns"]:
                    log.info("the sim fell %.2f s behind speed x%g: backlog dropped (each time counted in overruns)",
                             target - self.t_s, scale)
                self.counters["overruns"] += 1
                self._rebase = True
            wait = (self.t_s + dt - target) / scale
            if wait <= 0.0:
                await asyncio.sleep(0)          # still behind: read the sockets, then the next batch
                continue
            try:
                await asyncio.wait_for(stop.wait(), timeout=wait)
            except TimeoutError:
                pass

    # ------------------------------------------------------------ pace = "app"
    def pace_pending(self) -> bool:
        """True while the next step waits for the app's answer to the last position (``pace = "app"``): only in
        OFFBOARD or GUIDED, the modes where an app answers positions with setpoints."""
        return self.pace_engaged and self.pace_awaiting and self.vehicle.mode.behaviour in _PACED_BEHAVIOURS

    def pace_last_answer_s(self) -> float:
        """Loop time (wall s) of the newest answer to a position the sim waited for (-inf: none yet)."""
        return self._pace_last_answer_s

    def pace_give_up(self) -> None:
        """The app did not answer within ``pace_timeout_s``: run on by the wall clock until its next setpoint."""
        self.pace_engaged = False

    def pace_answered(self, setpoint: bool) -> None:
        """An answer came (``setpoint``: a SET_POSITION_TARGET_LOCAL_NED, which engages the pacing)."""
        if self.config.pace != "app":
            return
        if self.pace_pending():
            self._pace_last_answer_s = asyncio.get_running_loop().time()
        self.pace_awaiting = False
        self.pace_engaged = self.pace_engaged or setpoint
        self.pace_wake.set()

    async def _await_answer(self, stop: asyncio.Event) -> None:
        """Wait until :meth:`pace_pending` clears, ``stop`` is set or ``pace_timeout_s`` of wall time passed."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.config.pace_timeout_s
        self.counters["pace_waits"] += 1
        while self.pace_pending() and not stop.is_set():
            left = deadline - loop.time()
            if left <= 0.0:
                self.counters["pace_timeouts"] += 1
                self.pace_give_up()
                return
            self.pace_wake.clear()
            try:
                await asyncio.wait_for(self.pace_wake.wait(), timeout=min(left, STOP_POLL_S))
            except TimeoutError:
                pass

    async def advance(self, n: int) -> None:
        """Lockstep: ``n`` control steps, letting received datagrams in between steps."""
        for _ in range(n):
            self.step()
            await asyncio.sleep(0)

    # ------------------------------------------------------------ the control step
    def read_plant(self) -> PlantSample:
        """The plant now as the autopilot sees it: time, measured position (NED m), velocity (NED m/s), yaw, on the
        ground."""
        q = self.plant
        p = tuple(float(v) for v in q.measured_pos_ned_m())
        v = tuple(float(x) for x in q.vel_ned_mps)
        return PlantSample(float(q.t_s), p, v, float(q.euler_rad[2]), bool(q.on_ground))  # type: ignore[arg-type]

    def step(self) -> None:
        """One control step: due datagrams, autopilot, plant, STATUSTEXTs, due streams.

        The autopilot's command is held over the step; the plant is advanced in pieces (whole
        plant substeps) up to each stream's due time, so streams faster than the control rate
        (up to 250 Hz) carry fresh samples.
        """
        self.release_due()
        act = self.vehicle.step(self.t_s, self.sample)
        self.flush_statustext()
        h = self.params.substep_s
        t_end = self.t_s + self.config.control_dt_s
        while self.t_s < t_end - 0.5 * h:
            due = min((t for ep in self.endpoints for mid, t in ep.next_t.items() if ep.intervals[mid] > 0.0),
                      default=t_end)
            piece = max(1, round((min(max(due, self.t_s), t_end) - self.t_s) / h)) * h
            self.plant.step(vel_sp_ned_mps=act.vel_sp_ned_mps, dt_s=piece,
                            yaw_sp_rad=act.yaw_sp_rad, motors_on=act.motors_on)
            self.t_s = float(self.plant.t_s)
            self.sample = self.read_plant()
            self.send_due_streams()

    def send_due_streams(self) -> None:
        """Send every stream due by now on each endpoint, and schedule its next time."""
        for ep in self.endpoints:
            for mid, interval in ep.intervals.items():
                if interval > 0.0 and ep.next_t[mid] <= self.t_s + 1e-9:
                    sent = self._sent_now
                    self.send_message(ep, mid)
                    if mid == _LOCAL_POSITION_NED and self._sent_now > sent and self.config.pace == "app":
                        self.pace_awaiting = True
                    nxt = ep.next_t[mid] + interval
                    ep.next_t[mid] = nxt if nxt > self.t_s + 1e-9 else self.t_s + interval

    def state(self) -> SitlSnapshot:
        """A snapshot of the vehicle now."""
        q = self.plant
        v = self.vehicle
        return SitlSnapshot(
            t_s=self.t_s, boot_s=v.boot_time_s(self.t_s), mode=v.mode.name, armed=v.armed, landed=v.landed,
            landed_state=v.landed_state.name,
            pos_ned_m=tuple(float(x) for x in q.pos_ned_m),  # type: ignore[arg-type]
            vel_ned_mps=tuple(float(x) for x in q.vel_ned_mps),  # type: ignore[arg-type]
            euler_rad=tuple(float(x) for x in q.euler_rad),  # type: ignore[arg-type]
            wind_ned_mps=tuple(float(x) for x in q.wind_ned_mps),  # type: ignore[arg-type]
        )

    def _schedule(self, release_t: float, fn: Callable[[], None]) -> None:
        self._queue_seq += 1
        heapq.heappush(self._queue, (release_t, self._queue_seq, fn))

    def release_due(self) -> None:
        """Hand the autopilot the datagrams (and faults' events) whose release time has come."""
        while self._queue and self._queue[0][0] <= self.t_s + 1e-9:
            heapq.heappop(self._queue)[2]()

    # ------------------------------------------------------------ transmit
    def transmit(self, ep: Endpoint, buf: bytes) -> None:
        """Send one frame to every peer of ``ep`` through the outgoing fault injector."""
        if ep.transport is None:
            return
        self.counters["tx_messages"] += 1
        for peer in ep.peers:
            for release in self.tx_faults.plan(self.t_s):
                if release <= self.t_s:
                    ep.send_to(buf, peer)
                    self._sent_now += 1
                else:
                    self._schedule(release, functools.partial(ep.send_to, buf, peer))

    def send_message(self, ep: Endpoint, mid: int) -> None:
        """Encode and send message ``mid`` (one of ``messages.ENCODERS``) on ``ep`` from the current state."""
        ENCODERS[mid](self, ep.tx)

    def flush_statustext(self) -> None:
        """Send the autopilot's pending STATUSTEXTs on every link."""
        for severity, text in self.vehicle.pop_messages():
            log.info("STATUSTEXT %s", text)
            for ep in self.endpoints:
                ep.tx.statustext_send(int(severity), text.encode()[:50])

    # ------------------------------------------------------------ receive
    def on_datagram(self, ep: Endpoint, data: bytes, addr: tuple[str, int]) -> None:
        """One received datagram: learn the peer, pass it through the incoming faults, then parse it."""
        self.counters["rx_datagrams"] += 1
        ep.learn(addr)
        plan = self.rx_faults.plan(self.t_s)
        if plan != [self.t_s]:
            self.pace_answered(setpoint=False)   # dropped, delayed or doubled: the faults decide, the app answered
        for release in plan:
            if release <= self.t_s:
                self._parse(ep, data)
            else:
                self._schedule(release, lambda: self._parse(ep, data))

    def _parse(self, ep: Endpoint, data: bytes) -> None:
        """Parse one datagram on its own and hand each message to its handler (``commands.RECEIVERS``)."""
        try:
            msgs, truncated = parse_datagram(ep.rx, data)
        except Exception as exc:  # noqa: BLE001 - pymavlink raises assorted errors on hostile input
            self.counters["rx_bad_frame"] += 1
            log.debug("undecodable datagram: %s", exc)
            return
        if truncated:
            self.counters["rx_truncated"] += 1
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                reason = str(getattr(msg, "reason", ""))
                if "signature" in reason:
                    signed = (len(msg.data) > 2 and msg.data[0] == DIALECT.PROTOCOL_MARKER_V2
                              and msg.data[2] & DIALECT.MAVLINK_IFLAG_SIGNED)
                    self.counters["rx_bad_signature" if signed else "rx_unsigned_rejected"] += 1
                elif "CRC" in reason:
                    self.counters["rx_bad_crc"] += 1
                else:
                    self.counters["rx_bad_frame"] += 1
                continue
            if kind == "UNKNOWN" or kind.startswith("UNKNOWN_"):
                self.counters["rx_unknown_id"] += 1
                continue
            self.counters["rx_messages"] += 1
            handler = RECEIVERS.get(msg.get_msgId())
            if handler is None:
                self.counters["rx_ignored"] += 1
                continue
            if handler is _SETPOINT_HANDLER:
                self.pace_answered(setpoint=True)
            try:
                handler(self, ep, msg)
            except (ValueError, OverflowError, TypeError) as exc:
                self.counters["rx_bad_values"] += 1
                log.debug("dropped %s: %s", kind, exc)
        self.flush_statustext()
