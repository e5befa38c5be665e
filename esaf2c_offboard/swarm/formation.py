"""The swarm's geometry: the common frame from the homes, formation slots, the separation prediction (pure).

Frames: each vehicle flies in its own local NED frame (origin its home, as PX4 instances report);
the common frame is NED about the mean of the homes (flat earth over the swarm's extent), so
vehicle i's local point p is ``p + offset_i`` in the common frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np

from esaf2c_offboard.config import SwarmConfig

Vec3 = tuple[float, float, float]
_EARTH_RADIUS_M = 6378137.0


def home_offsets_ned(homes: Sequence[tuple[float, float, float]]) -> list[Vec3]:
    """Each home (lat, lon deg, alt AMSL m) as NED m about the mean home (equirectangular, flat earth).

    Decision: horizontal only (down 0), so every vehicle's altitudes are above its own home, as a single
    vehicle's are. A home's AMSL altitude is the GNSS altitude when the estimator took its origin: three PX4 SIH
    instances on one flat ground reported homes up to 1.0 m apart in altitude (SIH's GPS has 0.5 m of vertical
    noise; real receivers metres), which moved a 1 m hover to 0.46-1.60 m above the ground."""
    lat0 = sum(h[0] for h in homes) / len(homes)
    lon0 = sum(h[1] for h in homes) / len(homes)
    k = math.radians(1.0) * _EARTH_RADIUS_M
    return [((h[0] - lat0) * k, (h[1] - lon0) * k * math.cos(math.radians(lat0)), 0.0) for h in homes]


def formation_slots(cfg: SwarmConfig, n: int) -> list[Vec3]:
    """N slots (NED m about the mission reference): a grid or a line ``spacing_m`` apart, centred on the reference,
    or the explicit ``offsets``. Grid slot i is at row i // columns (north), column i % columns (east), the order
    of the SITL's spawn grid, so with equal spacing every vehicle's slot is straight above its home."""
    if cfg.formation == "offsets":
        if len(cfg.offsets) < n:
            raise ValueError(f"swarm.offsets: {len(cfg.offsets)} slots for {n} vehicles")
        return [(o.north_m, o.east_m, -o.up_m) for o in cfg.offsets[:n]]
    cols = n if cfg.formation == "line" else (cfg.columns or math.ceil(math.sqrt(n)))
    pts = [((i // cols) * cfg.spacing_m, (i % cols) * cfg.spacing_m) for i in range(n)]
    cn = sum(p[0] for p in pts) / n
    ce = sum(p[1] for p in pts) / n
    return [(p[0] - cn, p[1] - ce, 0.0) for p in pts]


def separations(pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray, flying: np.ndarray, min_m: np.ndarray | float,
                horizon_s: float, lead_s: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Every flying vehicle against every other (rows of (N, 3) common-frame arrays), in one pass: whether a
    closest approach within ``horizon_s`` (both moving straight at their velocities) comes under its ``min_m``
    (one, or (N,)), and the least distance now (m; inf with no other vehicle flying). Both (N,). Decision: a pair
    that is not closing (dp.dv >= 0) is never a conflict, however near: braking it only keeps it there, and two
    vehicles braked inside the limit never cleared it and held each other for good.

    ``lead_s`` (one, or (N,)): each position's age plus the dead time before a brake acts, s; a pair's closest
    approach is sought over the horizon plus the larger of its two leads, from the measured positions, so a late
    step does not let a pair creep closer. Decision: the window grows rather than the start moving, as positions
    carried past each other predicted a crossing pair as parting.

    The closest approach of a pair is at t = clip(-dp.dv / dv.dv, 0, horizon), its squared distance
    dp.dp + 2 t dp.dv + t^2 dv.dv. The three pair products come from Gram matrices,
    (pj - pi).(qj - qi) = pj.qj + pi.qi - pi.qj - pj.qi, about the swarm's mean position (so the cancellation
    costs ~1e-12 m^2 at 100 m, against the 1 m^2 that matter): three (N, 3) x (3, N) products, no (N, N, 3)."""
    n = len(flying)
    conflict, least = np.zeros(n, dtype=bool), np.full(n, np.inf)
    idx = np.flatnonzero(flying)
    if len(idx) < 2:
        return conflict, least
    p, v = pos_ned_m[idx], vel_ned_mps[idx]
    now = p - p.mean(axis=0)
    lead = np.broadcast_to(np.asarray(lead_s, dtype=float), (n,))[idx]
    window = horizon_s + np.maximum(lead[:, None], lead[None, :])
    p = now
    gp, gv, gx = p @ p.T, v @ v.T, p @ v.T   # gx[i, j] = pi.vj
    sp, sv, sx = gp.diagonal(), gv.diagonal(), gx.diagonal()
    pp = sp[:, None] + sp[None, :] - 2.0 * gp
    vv = sv[:, None] + sv[None, :] - 2.0 * gv
    pv = sx[:, None] + sx[None, :] - gx - gx.T
    t = np.clip(-pv / np.where(vv > 0.0, vv, 1.0), 0.0, window)
    ahead = np.where(pv < 0.0, pp + t * (2.0 * pv + t * vv), np.inf)
    np.fill_diagonal(ahead, np.inf)
    np.fill_diagonal(pp, np.inf)
    limit = np.broadcast_to(min_m, (n,))[idx]
    conflict[idx] = (ahead < (limit * limit)[:, None]).any(axis=1)
    least[idx] = np.sqrt(np.maximum(pp.min(axis=1), 0.0))
    return conflict, least


def home_conflicts(homes: Sequence[tuple[float, float, float]], min_m: float,
                   ids: Sequence[int] | None = None) -> list[str]:
    """One line per pair of vehicles whose homes (lat, lon deg, alt AMSL m) are under ``min_m`` apart horizontally
    (several instances left at one simulator default home): the swarm refuses them before take-off, as their
    separation is undefined. Empty when every pair is far enough apart. ``ids``: the vehicles' numbers in the
    lines (default 0, 1, ...)."""
    names = list(range(len(homes))) if ids is None else list(ids)
    if len(homes) < 2:
        return []
    ne = np.asarray(home_offsets_ned(homes))[:, :2]
    d = np.hypot(*(ne[:, None, :] - ne[None, :, :]).transpose(2, 0, 1))
    lines = []
    for i, j in zip(*np.nonzero(np.triu(d < min_m, 1))):
        hi, hj = homes[int(i)], homes[int(j)]
        lines.append(f"vehicles {names[int(i)]} and {names[int(j)]} report homes {d[i, j]:.2f} m apart (under "
                     f"swarm.min_separation_m = {min_m:g} m): {hi[0]:.7f}, {hi[1]:.7f} and {hj[0]:.7f}, {hj[1]:.7f}")
    return lines


def _leg(length_m: np.ndarray, speed_mps: float, accel_mps2: float,
         t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A trapezoid along each leg (N,): distance (m) and speed (m/s) ``t_s`` (N,) s after its start, and its
    duration (s); a triangle when the leg is too short to reach ``speed_mps``."""
    cruise = np.minimum(speed_mps, np.sqrt(accel_mps2 * length_m))
    ramp = cruise / accel_mps2
    total = np.where(cruise > 0.0, length_m / np.where(cruise > 0.0, cruise, 1.0) + ramp, 0.0)
    t = np.clip(t_s, 0.0, total)
    up = np.minimum(t, ramp)
    down = np.clip(t - (total - ramp), 0.0, ramp)
    dist = (0.5 * accel_mps2 * up * up + cruise * (np.minimum(t, total - ramp) - up)
            + cruise * down - 0.5 * accel_mps2 * down * down)
    speed = np.where(t < ramp, accel_mps2 * t, np.where(t > total - ramp, accel_mps2 * (total - t), cruise))
    return dist, np.where(t_s < total, speed, 0.0), total


def transit_reference(start_ned_m: np.ndarray, slot_ned_m: np.ndarray, speed_mps: float, accel_mps2: float,
                      t_s: float | np.ndarray, up_m: np.ndarray | float = 0.0,
                      climb_mps: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Each vehicle's reference (N, 3) from its start to its slot, ``t_s`` (one, or (N,)) s after the transit began:
    up ``up_m`` (one, or (N,); its transit layer), a straight line at the cruise ``speed_mps``, down to the slot;
    each leg a trapezoid reached and left at ``accel_mps2`` (the vertical ones at ``climb_mps``, default the
    cruise speed), then the slot. Position m and velocity m/s, NED. A far slot is flown to at a speed the vehicle
    follows, so its error (and its controller's output) stays small and no runaway check trips."""
    start = np.asarray(start_ned_m, dtype=float)
    leg = np.asarray(slot_ned_m, dtype=float) - start
    n = len(start)
    t = np.broadcast_to(np.asarray(t_s, dtype=float), (n,))
    rise = np.broadcast_to(np.asarray(up_m, dtype=float), (n,))
    vz = speed_mps if climb_mps is None else climb_mps
    climb, climb_v, t1 = _leg(rise, vz, accel_mps2, t)
    length = np.linalg.norm(leg, axis=1)
    dist, speed, t2 = _leg(length, speed_mps, accel_mps2, t - t1)
    drop, drop_v, _ = _leg(rise, vz, accel_mps2, t - t1 - t2)
    unit = leg / np.where(length > 0.0, length, 1.0)[:, None]
    pos = start + dist[:, None] * unit
    pos[:, 2] -= climb - drop
    vel = speed[:, None] * unit
    vel[:, 2] += np.where(t < t1, -climb_v, drop_v)
    return pos, vel


def transit_leashed(start_ned_m: np.ndarray, slot_ned_m: np.ndarray, speed_mps: float, accel_mps2: float,
                    t_s: np.ndarray, pos_ned_m: np.ndarray, leash_m: float, up_m: np.ndarray | float = 0.0,
                    climb_mps: float | None = None) -> np.ndarray:
    """Which transits' clocks stand still over this step (N,): those whose :func:`transit_reference` at ``t_s`` (N,)
    s is farther than ``leash_m`` from its vehicle at ``pos_ned_m`` (N, 3) and ahead of it along the transit
    (the reference's velocity points away from the vehicle, or it is at rest). m, s, NED.

    The clock runs again once the vehicle is back within the leash or past the reference, so the reference never
    runs away from a vehicle that the guard braked or the avoidance turned aside (the tracking error stays about
    the leash, plus what the reference looks ahead over the dead time), and never stops pulling it: held, it stays
    about the leash ahead, where the controller's pull is whole. Decisions: the 3-D distance, so the bound holds
    whichever way the vehicle was turned; a held reference keeps its velocity as the feed-forward (it points on
    along the transit, and one that dropped to zero and back at every step of the leash made the ask jump by the
    cruise speed); a vehicle past its reference never holds it (that feed-forward carried a vehicle pushed ahead of
    a held reference on, away from it, into the runaway check)."""
    ref, vel = transit_reference(start_ned_m, slot_ned_m, speed_mps, accel_mps2, t_s, up_m, climb_mps)
    gap = ref - np.asarray(pos_ned_m, dtype=float)
    leashed: np.ndarray = (np.linalg.norm(gap, axis=1) > leash_m) & (np.einsum("ij,ij->i", gap, vel) >= 0.0)
    return leashed


def on_leash(ref_ned_m: np.ndarray, pos_ned_m: np.ndarray, leash_m: float) -> np.ndarray:
    """Each reference point (N, 3) drawn in to within ``leash_m`` of its vehicle at ``pos_ned_m`` (N, 3), along the
    line between them (m, NED): the transit's reference as the path flies it. Decision: the clock's hold
    (:func:`transit_leashed`) keeps the reference from running on, this keeps a vehicle that the avoidance pushed
    away from its held reference within the leash of it (one was pushed 5 m off over 4 s, into the runaway check),
    and its pull, toward the reference, stays whole."""
    gap = ref_ned_m - pos_ned_m
    dist = np.linalg.norm(gap, axis=1)
    drawn: np.ndarray = pos_ned_m + gap * np.minimum(1.0, leash_m / np.maximum(dist, 1e-12))[:, None]
    return drawn


def transit_duration_s(start_ned_m: np.ndarray, slot_ned_m: np.ndarray, speed_mps: float, accel_mps2: float,
                       up_m: np.ndarray | float = 0.0, climb_mps: float | None = None) -> np.ndarray:
    """How long each vehicle's :func:`transit_reference` takes (N,), s."""
    start = np.asarray(start_ned_m, dtype=float)
    length = np.linalg.norm(np.asarray(slot_ned_m, dtype=float) - start, axis=1)
    rise = np.broadcast_to(np.asarray(up_m, dtype=float), length.shape)
    never = np.full(length.shape, np.inf)
    vz = speed_mps if climb_mps is None else climb_mps
    duration_s: np.ndarray = 2.0 * _leg(rise, vz, accel_mps2, never)[2] + _leg(length, speed_mps, accel_mps2, never)[2]
    return duration_s


def transit_layers_m(n: int, layers: int, spacing_m: float) -> np.ndarray:
    """Each vehicle's transit height above its slot's altitude (N,), m: vehicle i flies ``(1 + i % layers) x
    spacing_m`` up. Decision: by index (deterministic, no planning), and never at the slots' own height, so a
    vehicle in transit passes over those already at their slots and meets only a share of the others (a 4 x 4
    grid's reversal, every pair meeting in the middle, jammed in one layer and in two layers counted from the
    slots' height, and reached every slot this way); ``spacing_m`` above the avoidance's radius keeps two layers
    out of each other's way."""
    return (1 + np.arange(n) % layers) * spacing_m


class SlotFailure(Enum):
    """Why a vehicle of a swarm failed its slot (the swarm then exits 1, never ok)."""

    NOT_REACHED = "slot not reached"
    HELD = "braked too long"


@dataclass(frozen=True)
class SlotOutcome:
    """One vehicle's slot at the end of its hold: ``reached`` (within ``swarm.slot_tolerance_m`` at some step of its
    mission), when it first was (s of its mission, None if never), its distance at the end (m), the time the
    separation guard held it braked and the avoidance changed its setpoints (s), those as step counts, and the
    failure if any."""

    vehicle: int
    reached: bool
    time_to_slot_s: float | None
    distance_m: float
    held_s: float
    avoiding_s: float
    guard_steps: int
    avoid_steps: int
    failure: SlotFailure | None

    def line(self, max_hold_s: float) -> str:
        """The failure as a line naming the vehicle ('' when it has none)."""
        if self.failure is SlotFailure.NOT_REACHED:
            return f"vehicle {self.vehicle}: slot not reached ({self.distance_m:.2f} m from it at the end of its hold)"
        if self.failure is SlotFailure.HELD:
            return f"vehicle {self.vehicle}: braked {self.held_s:.1f} s, over swarm.max_hold_s = {max_hold_s:g} s"
        return ""


class SlotTracker:
    """Per vehicle of a swarm, while it flies its mission: when it first reached its slot and since when it is
    there, and how long the guard and the avoidance acted on it (pure; fed once per batch step). Slots and
    positions in the common frame, NED m.

    Decision: a vehicle has reached its slot once it has been within the tolerance during its mission, whatever
    its last sample says (its distance at the end is reported beside it): a position estimate's noise (PX4 SIH's
    GPS, 0.2 m) put a vehicle hovering at its slot 0.32 m from it on the last step."""

    def __init__(self, n: int, tolerance_m: float, max_hold_s: float) -> None:
        self.tolerance_m = tolerance_m
        self.max_hold_s = max_hold_s
        self.first_s = np.full(n, np.nan)   # mission time of the first entry into the tolerance, s
        self.since_s = np.full(n, np.nan)   # mission time of the last entry into the tolerance (NaN outside), s
        self.distance_m = np.full(n, np.inf)
        self.held_s = np.zeros(n)
        self.avoiding_s = np.zeros(n)
        self.guard_steps = np.zeros(n, dtype=int)
        self.avoid_steps = np.zeros(n, dtype=int)

    def update(self, which: np.ndarray, t_s: np.ndarray | float, pos_ned_m: np.ndarray, slot_ned_m: np.ndarray,
               dt_s: np.ndarray | float, braked: np.ndarray, avoiding: np.ndarray) -> None:
        """One step of the vehicles ``which`` (N,): mission times (s), positions and slots (N, 3), the step (s), whether
        the guard braked them and whether the avoidance changed their setpoints (N,)."""
        n = len(which)
        t = np.broadcast_to(np.asarray(t_s, dtype=float), (n,))
        dt = np.broadcast_to(np.asarray(dt_s, dtype=float), (n,))
        dist = np.linalg.norm(pos_ned_m - slot_ned_m, axis=1)
        inside = dist <= self.tolerance_m
        self.first_s = np.where(which & inside & np.isnan(self.first_s), t, self.first_s)
        self.since_s = np.where(which & inside & np.isnan(self.since_s), t, self.since_s)
        self.since_s = np.where(which & ~inside, np.nan, self.since_s)
        self.distance_m = np.where(which, dist, self.distance_m)
        self.held_s += np.where(which & braked, dt, 0.0)
        self.avoiding_s += np.where(which & avoiding, dt, 0.0)
        self.guard_steps += which & braked
        self.avoid_steps += which & avoiding

    def outcomes(self) -> list[SlotOutcome]:
        """Every vehicle's outcome now (call it at the end of the hold)."""
        out = []
        for i in range(len(self.first_s)):
            since = float(self.first_s[i])
            reached = not math.isnan(since)
            failure = (SlotFailure.HELD if self.held_s[i] > self.max_hold_s
                       else None if reached else SlotFailure.NOT_REACHED)
            out.append(SlotOutcome(i, reached, since if reached else None, float(self.distance_m[i]),
                                   float(self.held_s[i]), float(self.avoiding_s[i]), int(self.guard_steps[i]),
                                   int(self.avoid_steps[i]), failure))
        return out


def swarm_exit(outcomes: Sequence[SlotOutcome], max_hold_s: float) -> tuple[int, str]:
    """The swarm's exit code and reason from its vehicles' outcomes: 0 and "ok" when every vehicle reached its
    slot and none was braked longer than ``max_hold_s``; otherwise 1 and one line per failed vehicle."""
    lines = [o.line(max_hold_s) for o in outcomes if o.failure is not None]
    return (1, "; ".join(lines)) if lines else (0, "ok")
