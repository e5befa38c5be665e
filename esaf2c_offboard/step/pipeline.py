"""One control step of one vehicle, as one pure object: the checks before the path, the path, the checks after it,
the send and the record.

:meth:`StepPipeline.step` runs, on a :class:`~esaf2c_offboard.step.record.StepRecord`:
:meth:`~StepPipeline.before` (vehicle reboot, position reset, mode taken, stale position, the hold between
positions, the clock's advance, geofence, in that priority), the control path (:meth:`~StepPipeline.path_step`),
then :meth:`~StepPipeline.after` (runaway, a guard the caller hands in, e.g. a swarm's separation guard, then the
send and the record). A swarm runs ``before`` and ``after`` of each vehicle around one batched path step.
Pure: the link's send, the recorder and the failsafe sink are handed in; no clock is read (the step's times come in
the record), no asyncio.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Protocol

from esaf2c_offboard.config import FailsafeConfig
from esaf2c_offboard.control.path import ControlPath, VehiclePath
from esaf2c_offboard.link.vehicle import VehicleState
from esaf2c_offboard.phases import Action, Phase
from esaf2c_offboard.step.checks import missed_deadlines, outside_fence, runaway
from esaf2c_offboard.step.record import ZERO, Failsafe, FailsafeReason, StepRecord, Vec3

log = logging.getLogger(__name__)
#: A mode other than OFFBOARD/GUIDED must last this long (vehicle s) before it counts as taken
#: away; setpoints stop at once. A rebooting vehicle reports its boot mode before its new clock.
MODE_CONFIRM_S = 0.1

#: the link's send: a NED velocity setpoint (m/s) -> (what was sent after the link's last guard, tx time ns)
Send = Callable[[Vec3], tuple[Vec3, int]]
#: the recorder: the step, the setpoint sent (m/s), its latency (us, None: no new position) and the logged phase
Record = Callable[[StepRecord, Vec3, "float | None", Phase], None]
#: a check after the path (a swarm's separation guard): True when it ended the step (it sent and recorded)
Guard = Callable[[StepRecord], bool]


class Track(Protocol):
    """What the pipeline follows: a reference of mission time and its length (a Mission, a take-off's, the API's)."""

    duration_s: float

    def reference(self, t_s: float) -> tuple[Vec3, Vec3]:
        """Position (NED, m) and velocity (NED, m/s) at mission time ``t_s``."""
        ...


class StepPipeline:
    """The control steps of one vehicle following ``track`` (a take-off's reference, then the mission).

    ``on_trip`` receives each failsafe a check trips (the sequencer decides what happens next); ``send`` and
    ``record`` are the link's and the log's. The mission clock: ``t_m`` is the step's time less the time of the
    mission's first step (:meth:`restart_clock`), dt the difference of consecutive steps' times, capped at
    ``failsafe.position_max_age_s`` so a gap never reaches the controllers as one huge step.
    """

    def __init__(self, failsafe: FailsafeConfig, *, period_s: float, vehicle_clock: bool, vehicle: VehicleState,
                 path: ControlPath | VehiclePath, track: Track, send: Send, record: Record,
                 on_trip: Callable[[Failsafe], None]) -> None:
        self.failsafe = failsafe
        self.period_s = period_s
        self.vehicle_clock = vehicle_clock
        self.vehicle = vehicle
        self.path = path
        self.track = track
        self.send = send
        self.record = record
        self.on_trip = on_trip
        #: control periods of the mission that passed with no control step (see :func:`missed_deadlines`)
        self.missed_deadlines = 0
        #: vehicle-clock s at which the position went stale (None while it is fresh)
        self.stale_since_s: float | None = None
        #: the mission's end was reached (phase ``control``)
        self.mission_done = False
        self.t0_s: float | None = None        # the loop's clock at mission time 0
        self.last_s: float | None = None      # the loop's clock at the last step
        #: loop-clock s the mission clock stood still over its steps (:meth:`hold_clock`)
        self.held_s = 0.0
        self._resume_t_s = 0.0                # mission time the next first step starts at (after a reboot)
        self._mode_lost_since: float | None = None
        self._restarts0 = vehicle.restarts
        self._resets_seen = vehicle.counters.position_resets
        #: the vehicle's summed position-reset jumps when the mission was made (NED, m); the reference moves by
        #: what was added since (``failsafe.on_position_reset = "shift"``)
        self._shift0: Vec3 = vehicle.reset_shift_ned_m

    # -- the sequencer's handles -----------------------------------------------------------
    def follow(self, track: Track) -> None:
        """Follow ``track`` from the next step on (the mission after the take-off's reference)."""
        self.track = track
        self.mission_done = False

    def restart_clock(self, t0_s: float | None = None) -> None:
        """The mission clock restarts: at ``t0_s`` (loop clock, s), or at the next step when None."""
        self.t0_s, self.last_s = t0_s, None

    def hold_clock(self, st: StepRecord) -> None:
        """The mission clock stands still over step ``st`` (a reference that waits): its start moves on by the
        step's dt and the step's mission time goes back by it, s; :attr:`held_s` sums it, so the loop's rate is the
        steps over the time they were taken, not over the mission time they covered."""
        assert self.t0_s is not None
        self.t0_s += st.dt
        st.t_m -= st.dt
        self.held_s += st.dt

    def mission_time_s(self) -> float:
        """Mission time of the last step (s; 0 before one)."""
        return self.last_s - self.t0_s if self.last_s is not None and self.t0_s is not None else 0.0

    def vehicle_restarted(self) -> None:
        """A rebooted vehicle was accepted: its new restart count is the reference, the mission resumes where the
        reboot stopped it at the next step."""
        self._restarts0 = self.vehicle.restarts
        self._resume_t_s = self.mission_time_s()
        self.t0_s = None

    def resume(self) -> None:
        """The pilot handed the mode back: fresh stale and mode watches, no dt across the wait, nothing in flight."""
        self.stale_since_s = None
        self._mode_lost_since = None
        self.last_s = None
        self.path.reset()

    def reference_shift(self) -> Vec3:
        """How far the vehicle's local frame moved by position resets since the mission was made (NED, m)."""
        now, at0 = self.vehicle.reset_shift_ned_m, self._shift0
        return (now[0] - at0[0], now[1] - at0[1], now[2] - at0[2])

    def reference(self, t_s: float) -> tuple[Vec3, Vec3]:
        """The track's reference at mission time ``t_s`` moved by the position resets: NED m and m/s."""
        ref, ref_vel = self.track.reference(t_s)
        d = self.reference_shift()
        return (ref[0] + d[0], ref[1] + d[1], ref[2] + d[2]), ref_vel

    # -- one step --------------------------------------------------------------------------
    def step(self, st: StepRecord, guard: Guard | None = None) -> None:
        """One whole control step: :meth:`before`, :meth:`path_step`, :meth:`after`, until a stage ends it."""
        if self.before(st):
            self.path_step(st)
            self.after(st, guard)

    def before(self, st: StepRecord) -> bool:
        """The checks before the control path, in priority; True when the step goes on to the path."""
        return not (self._check_restart(st) or self._check_reset(st) or self._check_mode(st)
                    or self._check_stale(st) or self._hold_between_positions(st) or self._advance_clock(st)
                    or self._check_fence(st))

    def path_step(self, st: StepRecord) -> None:
        """The control path on the step's position against :meth:`reference`: e, edot, ``u_raw`` and ``u`` (a single
        flight's :class:`ControlPath`; a swarm steps its batch path itself)."""
        pos, path = st.pos, self.path
        assert isinstance(path, ControlPath)
        out = path.step(pos.t_s, pos.pos_ned_m, pos.vel_ned_mps, st.t_m, self.reference, st.dt, estimate=False)
        st.ref, st.e, st.edot, st.u_raw, st.u_ff, st.u = out.ref, out.e, out.edot, out.u_raw, out.u_ff, out.u

    def after(self, st: StepRecord, guard: Guard | None = None, *, check_runaway: bool = True) -> None:
        """The checks after the path (runaway unless the caller knows it passes; then ``guard``), the send and the
        record. Decision: ``check_runaway=False`` is for a batch that checked the limits for every vehicle at once
        (the same limits, so the same outcome)."""
        if check_runaway and self._check_runaway(st):
            return
        if guard is not None and guard(st):
            return
        sent, tx_ns = self.send(st.u)
        latency = (tx_ns - st.pos.rx_ns) / 1000.0 if st.fresh and st.pos.rx_ns else None
        self.record(st, sent, latency, st.phase)

    # -- the stages ------------------------------------------------------------------------
    def _trip(self, st: StepRecord, reason: FailsafeReason, action: str, detail: str = "") -> None:
        self.on_trip(Failsafe(reason, Action(action), st.now_v, detail))

    def _check_restart(self, st: StepRecord) -> bool:
        """Failsafe: the vehicle rebooted (its time_boot_ms went back): ``failsafe.on_vehicle_restart``."""
        if self.vehicle.restarts == self._restarts0:
            return False
        self._trip(st, FailsafeReason.VEHICLE_RESTART, self.failsafe.on_vehicle_restart)
        return True

    def _check_reset(self, st: StepRecord) -> bool:
        """The vehicle's local position was reset (it jumped and stayed, see ``PositionValidator``):
        ``failsafe.on_position_reset``. ``shift`` moves the reference (and the geofence) with the local frame, as
        PX4 moves its own setpoints by an estimator reset's delta, so the vehicle does not chase the jump; ``hold``
        and ``land`` trip the failsafe ``position_reset``."""
        resets = self.vehicle.counters.position_resets
        if resets == self._resets_seen:
            return False
        self._resets_seen = resets
        action = self.failsafe.on_position_reset
        if action != Action.SHIFT:
            self._trip(st, FailsafeReason.POSITION_RESET, action)
            return True
        log.warning("position reset: the reference moves with the vehicle's local frame, now NED %.2f %.2f %.2f m "
                    "from where the mission was set", *self.reference_shift())
        return False

    def _check_mode(self, st: StepRecord) -> bool:
        """Failsafe: out of OFFBOARD / GUIDED: no setpoint at once; released once it lasted ``MODE_CONFIRM_S``."""
        autopilot = self.vehicle.autopilot
        assert autopilot is not None
        mode = self.vehicle.mode
        if mode == autopilot.offboard_mode:
            self._mode_lost_since = None
            return False
        if self._mode_lost_since is None:
            self._mode_lost_since = st.now_v
        if st.now_v - self._mode_lost_since >= MODE_CONFIRM_S:
            self._trip(st, FailsafeReason.MODE_TAKEN, Action.RELEASE, mode)
        return True

    def _check_stale(self, st: StepRecord) -> bool:
        """Failsafe: a position older than ``position_max_age_s``: zero velocity (logged as stale), then
        ``stale_action`` once it lasted ``stale_zero_s``."""
        fs = self.failsafe
        pos, now_v = st.pos, st.now_v
        if now_v - pos.t_s <= fs.position_max_age_s:
            if self.stale_since_s is not None:
                log.info("position fresh again after %.2f s", max(now_v - self.stale_since_s, 0.0))
                self.stale_since_s = None
            return False
        if self.stale_since_s is None:
            self.stale_since_s = now_v
            log.warning("position %.2f s old: zero velocity", now_v - pos.t_s)
        self.path.hold(ZERO)
        sent, _ = self.send(ZERO)
        st.t_m = st.tick_s - (self.t0_s if self.t0_s is not None else st.tick_s)
        st.ref, st.u_raw = pos.pos_ned_m, sent
        self.record(st, sent, None, Phase.STALE)
        if now_v - self.stale_since_s >= fs.stale_zero_s:
            self._trip(st, FailsafeReason.STALE_POSITION, fs.stale_action)
        return True

    def _hold_between_positions(self, st: StepRecord) -> bool:
        """Vehicle clock, no new position since the last step: the last setpoint again, nothing to step."""
        if st.fresh or self.last_s is None or not self.vehicle_clock:
            return False
        self.send(self.path.last)
        return True

    def _advance_clock(self, st: StepRecord) -> bool:
        """The step's dt and mission time, and the deadlines missed since the last step; ends the step on a
        time that did not advance, and at the mission's end (phase ``control``; a take-off ends on its altitude)."""
        tick_s, control = st.tick_s, st.phase == Phase.CONTROL
        if self.t0_s is None:
            self.t0_s = tick_s - self._resume_t_s
        dt = self.period_s if self.last_s is None else tick_s - self.last_s
        if dt <= 0.0:
            return True
        st.dt = min(dt, self.failsafe.position_max_age_s)
        if self.last_s is not None and control:
            end_s = self.t0_s + self.track.duration_s
            self.missed_deadlines += missed_deadlines(self.last_s, min(tick_s, end_s), self.period_s)
        self.last_s = tick_s
        st.t_m = tick_s - self.t0_s
        if st.t_m >= self.track.duration_s and control:
            self.mission_done = True
            return True
        return False

    def _check_fence(self, st: StepRecord) -> bool:
        """Failsafe: the position is outside the geofence box (which moves with the reference on a position reset):
        ``failsafe.fence_action``."""
        fs = self.failsafe
        d = self.reference_shift()
        pos = st.pos.pos_ned_m
        if not outside_fence((pos[0] - d[0], pos[1] - d[1], pos[2] - d[2]), fs.fence_north_m, fs.fence_east_m,
                             fs.fence_alt_max_m):
            return False
        self._trip(st, FailsafeReason.GEOFENCE, fs.fence_action)
        return True

    def _check_runaway(self, st: StepRecord) -> bool:
        """Failsafe: a non-finite or runaway output, or a runaway error: zero velocity and land."""
        fs = self.failsafe
        bad = runaway(st.u_raw, st.e, fs.runaway_u_mps, fs.max_error_m)
        if bad is None:
            return False
        self.send(ZERO)
        self._trip(st, bad, Action.LAND)
        return True
