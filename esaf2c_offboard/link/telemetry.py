"""What the link learns from the vehicle, checked before anyone uses it (pure).

Positions are MAVLink LOCAL_POSITION_NED: x north, y east, z down (m), velocities m/s;
times are the vehicle's ``time_boot_ms`` in seconds. Every rejection is counted.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Position:
    """One accepted LOCAL_POSITION_NED: vehicle time (s), NED position (m), NED velocity (m/s).

    ``rx_ns`` is ``time.perf_counter_ns()`` when its datagram arrived (for the latency figure).
    """

    t_s: float
    pos_ned_m: tuple[float, float, float]
    vel_ned_mps: tuple[float, float, float]
    rx_ns: int = 0


@dataclass
class LinkCounters:
    """Counts of what arrived and what was thrown away; reported in the log and summary.

    ``foreign_address``: everything from another address than the locked vehicle's, dropped; ``foreign_source``:
    those of them that claim the vehicle (its system id, and its component id or an autopilot's HEARTBEAT);
    ``foreign_system``: other system ids from the vehicle's address. ``sends_dropped``: datagrams not sent
    because the socket's send buffer was full (UDP, :mod:`~esaf2c_offboard.link.udp`).
    """

    datagrams: int = 0
    messages: int = 0
    bad_crc: int = 0
    bad_data: int = 0
    bad_signature: int = 0
    foreign_system: int = 0
    foreign_address: int = 0
    foreign_source: int = 0
    unknown_msgid: int = 0
    lost: int = 0
    reordered: int = 0
    duplicates: int = 0
    rejected_nonfinite: int = 0
    rejected_jump: int = 0
    rejected_backwards: int = 0
    vehicle_restarts: int = 0
    position_resets: int = 0
    setpoints_sent: int = 0
    setpoints_guarded: int = 0
    sends_dropped: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counters by name."""
        return dict(vars(self))


@dataclass
class SequenceTracker:
    """Gaps, duplicates and late packets in one sender's 8-bit MAVLink sequence numbers."""

    last: int | None = None

    def observe(self, seq: int, counters: LinkCounters) -> None:
        """Account for sequence number ``seq`` (0-255) of the next packet from the sender."""
        if self.last is None:
            self.last = seq
            return
        delta = (seq - self.last) % 256
        if delta == 0:
            counters.duplicates += 1
        elif delta > 128:
            counters.reordered += 1
            counters.lost = max(counters.lost - 1, 0)  # it was counted lost at the gap it left
        else:
            counters.lost += delta - 1
            self.last = seq


@dataclass
class PositionValidator:
    """Accepts a LOCAL_POSITION_NED only if finite and consistent with the track in force (forward in time, no
    jump beyond ``max_jump_m`` from the last accepted sample).

    A track is only believed once ``confirm_samples`` consecutive samples agree (each forward in time and within
    ``max_jump_m`` of the one before): the first position, and any sample that does not fit the track in force.
    Such a candidate track replaces the old one when it is confirmed: as the first position (``"ok"``), as a
    vehicle restart when its ``time_boot_ms`` is more than ``restart_backstep_s`` behind the old track
    (``"restart"``: the vehicle rebooted, its clock started again near 0) or as a position reset when it jumped
    (``"reset"``: the estimator moved its local frame, as EKF2 and EKF3 do on a GPS or vision reset;
    :attr:`reset_delta_ned_m` is the jump, the candidate's first sample less where the old track's last sample
    and velocity put the vehicle at that time). A candidate that is not confirmed (one bad sample, a forgery)
    is dropped: its samples were counted as rejected jumps or backward times, and the old track goes on.
    A jump after more than ``reset_gap_s`` without a sample is taken as it is, not as a reset: after such a gap
    (a link cut) the vehicle may really have moved that far, and shifting the reference would hide it.
    :meth:`announce_reset` (ODOMETRY's ``reset_counter`` went up) lets the next jump be a reset at once.
    """

    max_jump_m: float = 1.0
    confirm_samples: int = 3
    restart_backstep_s: float = 1.0
    reset_gap_s: float = 1.0
    last: Position | None = None
    reset_delta_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    _candidate: list[Position] = field(default_factory=list, repr=False)
    _announced: int = field(default=0, repr=False)  # track samples an announced reset stays armed for

    def announce_reset(self) -> None:
        """The vehicle says its estimator reset (ODOMETRY.reset_counter went up): the next jump, if one comes within
        ``confirm_samples`` samples, is a position reset without waiting for confirmation."""
        self._announced = self.confirm_samples

    def _fits(self, pos: Position, ref: Position) -> bool:
        return pos.t_s > ref.t_s and math.dist(pos.pos_ned_m, ref.pos_ned_m) <= self.max_jump_m

    def check(self, pos: Position, counters: LinkCounters) -> str:
        """``"ok"``, ``"restart"``, ``"reset"`` (accepted, see the class) or why it was not: ``"nonfinite"``,
        ``"backwards"``, ``"jump"`` (each counted), ``"pending"`` (the first track, not yet confirmed)."""
        if not all(map(math.isfinite, pos.pos_ned_m + pos.vel_ned_mps + (pos.t_s,))):
            counters.rejected_nonfinite += 1
            return "nonfinite"
        last, cand = self.last, self._candidate
        if last is not None and self._fits(pos, last):
            cand.clear()
            self._announced = max(self._announced - 1, 0)
            self.last = pos
            return "ok"
        if last is not None and last.t_s - self.restart_backstep_s <= pos.t_s <= last.t_s:
            counters.rejected_backwards += 1
            return "backwards"
        if cand and self._fits(pos, cand[-1]):
            cand.append(pos)
        elif cand and last is None:
            cand[:] = [pos]          # the unconfirmed first track broke: it starts again from here
            counters.rejected_jump += 1
            return "jump"
        else:
            cand[:] = [pos]
        restart = last is not None and pos.t_s < last.t_s
        jump_now = last is not None and not restart and self._announced > 0
        if len(cand) < self.confirm_samples and not jump_now:
            if last is None:
                return "pending"
            if restart:
                counters.rejected_backwards += 1
                return "backwards"
            counters.rejected_jump += 1
            return "jump"
        first = cand[0]
        cand.clear()
        self._announced = 0
        self.last = pos
        if last is None:
            return "ok"
        if restart:
            counters.vehicle_restarts += 1
            return "restart"
        dt = first.t_s - last.t_s
        if dt > self.reset_gap_s:
            return "ok"
        self.reset_delta_ned_m = tuple(f - (p + v * dt) for f, p, v in  # type: ignore[assignment]
                                       zip(first.pos_ned_m, last.pos_ned_m, last.vel_ned_mps))
        counters.position_resets += 1
        return "reset"


@dataclass
class VehicleClock:
    """The vehicle's time (s) between its timestamps, extrapolated with the measured speed.

    A SITL running K times faster than real time advances its ``time_boot_ms`` K times
    faster than the wall clock; ``speed`` estimates K so that timeouts measured on this clock
    mean vehicle seconds even when no message arrives. Each window of at least ``window_s``
    of wall time gives one ratio of vehicle time to wall time (clamped to [0.1, 1000]); ``speed``
    is the median of the last ``windows`` of them. Decision: a median, not the newest window, so
    a pause of the simulator (it waited for a slow app, or was descheduled), which gives one low
    window however long it was, and the catch-up after it, one high window, do not move the speed:
    up to ``windows // 2`` such windows in the history are outvoted, and a link cut that follows
    them is still timed at the simulator's real pace. A lasting change of pace is followed after
    ``windows // 2 + 1`` windows (1 s of wall time by default). While messages flow the clock reads the newest
    timestamp; it extrapolates only after ``grace_s`` of wall-time silence, so scheduling jitter
    of a sped-up simulator is not mistaken for lost time; past the grace it extrapolates from
    the newest message's arrival, so the age of that message (and the stale-position failsafe)
    is never underestimated.
    """

    window_s: float = 0.2
    windows: int = 9
    grace_s: float = 0.05
    speed: float = 1.0
    _vehicle_s: float | None = None
    _wall_s: float = 0.0
    _anchor: tuple[float, float] | None = field(default=None, repr=False)
    _ratios: deque[float] = field(default_factory=deque, repr=False)

    def observe(self, vehicle_s: float, wall_s: float) -> None:
        """Record that the vehicle's clock read ``vehicle_s`` at wall time ``wall_s``.

        A step back of more than 1 s (the vehicle restarted) starts a new window, the history kept.
        """
        if self._vehicle_s is not None and vehicle_s < self._vehicle_s - 1.0:
            self._anchor = None
        self._vehicle_s, self._wall_s = vehicle_s, wall_s
        if self._anchor is None:
            self._anchor = (vehicle_s, wall_s)
            return
        dv, dw = vehicle_s - self._anchor[0], wall_s - self._anchor[1]
        if dw >= self.window_s and dv >= 0.0:
            self._ratios.append(min(max(dv / dw, 0.1), 1000.0))
            while len(self._ratios) > self.windows:
                self._ratios.popleft()
            self.speed = statistics.median(self._ratios)
            self._anchor = (vehicle_s, wall_s)

    @property
    def started(self) -> bool:
        """True once the vehicle has sent a timestamp."""
        return self._vehicle_s is not None

    def now(self, wall_s: float) -> float:
        """The vehicle's time at wall time ``wall_s``, s (0 before it sent anything)."""
        if self._vehicle_s is None:
            return 0.0
        gap_s = wall_s - self._wall_s
        return self._vehicle_s if gap_s <= self.grace_s else self._vehicle_s + gap_s * self.speed
