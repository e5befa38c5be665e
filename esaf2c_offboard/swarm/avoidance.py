"""Reciprocal collision avoidance of the batched swarm step: ORCA in 3-D, vectorised over the swarm (pure).

Each flying vehicle's velocity setpoint becomes the velocity closest to what its controller asked for
that keeps it out of every neighbour's reciprocal velocity obstacle over ``horizon_s`` (ORCA: van den
Berg, Guy, Lin, Manocha, "Reciprocal n-body collision avoidance", 2011; the 3-D half-spaces of RVO2-3D).
Frames: the swarm's common frame, NED (z down); positions m, velocities m/s, times s.

Decisions:

- ORCA, not buffered Voronoi cells: ORCA acts on velocities, which is what our setpoints are, and each
  pair's half-space has a closed form, so the whole swarm is a few (N, K, 3) numpy operations. Buffered
  Voronoi cells constrain positions and need a position planner behind them. No library fits: RVO2 /
  RVO2-3D wrappers step their own agents one by one from Python (no batch, no dead time), and the PyPI
  wrappers of RVO2-3D are single-maintainer wheels; this is ~150 lines of numpy.
- The velocity closest to the preferred one inside the half-spaces of its K nearest neighbours is found
  exactly, every vehicle at once: in 3-D it is the projection onto at most three of the planes, so every
  single, pair and triple is a candidate (42 for K = 6) and the nearest feasible wins (RVO2 solves the
  same program incrementally, one agent at a time). Then the velocity limits (the horizontal norm scaled,
  the vertical clipped). A vehicle whose half-spaces leave no velocity (a crowd), or whose safe velocity
  the limits cut, gets the least violating candidate and is flagged ``unresolved``: the separation guard
  underneath brakes it if it comes to that.
- "Closest" weighs a vertical change ``vertical_weight`` times a horizontal one (the program solved in
  (x, y, w z)): isotropic ORCA pushed vehicles of a 4 x 4 swap flying 1 m up onto the ground. The
  geometry stays 3-D: vehicles at different heights are apart by their 3-D distance.
- Dead time: a setpoint computed now acts ``dead_time_s + age_s`` after the position was measured.
  Over that time the vehicle flies the setpoints already in flight, so each position is first carried
  forward at its measured velocity; those setpoints were slewed at most ``max_accel_mps2`` away from it,
  so the pair's combined radius grows by 1/2 a t^2 per vehicle. ``margin_m`` covers the slew limit's lag
  in reaching the new velocity (the result is slewed from ``last_ned_mps``: Delta v^2 / (2 a), 0.125 m
  for 1 m/s at 4 m/s^2) and the velocity response.
- No deadlock: a pair flying straight at each other sees a half-space normal along its line (both just
  slow down, for ever). So a vehicle whose preferred velocity is constrained prefers it turned a little to
  its right (``right_turn_rad`` clockwise seen from above, NED; its speed kept, so within the limits):
  a head-on pair passes right side to right side, a crossing turns into a roundabout. When the normal
  itself is undefined (relative velocity along the line of centres, or two vehicles at one spot), the
  normal is the horizontal right-hand perpendicular of the line of centres, or for coincident vehicles
  east for the lower index and west for the higher: deterministic and reciprocal (the pair's two normals
  are opposite).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cache
from itertools import combinations

import numpy as np

from esaf2c_offboard.config import SwarmConfig, VehicleConfig
from esaf2c_offboard.control.limits import VelocityLimits, slew_batch

_EPS = 1e-9


@dataclass(frozen=True)
class AvoidanceSettings:
    """What the avoidance needs: the separation to keep (m), its margin (m), the ORCA horizon (s), the K nearest
    neighbours considered, the right-hand turn of a constrained preference (rad), the weight of a vertical change
    against a horizontal one, the vehicle's velocity limits (m/s), slew limit (m/s^2) and the control period (s)."""

    radius_m: float = 1.5
    margin_m: float = 0.2
    horizon_s: float = 2.0
    neighbours: int = 6
    right_turn_rad: float = 0.26
    vertical_weight: float = 3.0
    limits: VelocityLimits = field(default_factory=VelocityLimits)
    max_accel_mps2: float = 4.0
    period_s: float = 0.01

    @classmethod
    def from_config(cls, swarm: SwarmConfig, vehicle: VehicleConfig, period_s: float) -> AvoidanceSettings:
        """The settings of ``[swarm]`` (``min_separation_m``, ``avoid_*``) and ``[vehicle]``'s limits."""
        return cls(swarm.min_separation_m, swarm.avoid_margin_m, swarm.avoid_horizon_s, swarm.avoid_neighbours,
                   math.radians(swarm.avoid_right_turn_deg), swarm.avoid_vertical_weight, vehicle.velocity_limits(),
                   vehicle.max_accel_mps2, period_s)

    @property
    def top_speed_mps(self) -> float:
        """The fastest a vehicle may fly in any direction within the limits (m/s)."""
        return math.hypot(self.limits.xy_mps, max(self.limits.up_mps, self.limits.down_mps))


@dataclass(frozen=True)
class AvoidanceStep:
    """One batch step's avoidance: the safe setpoints (N, 3) NED m/s, which vehicles it changed (N,), and which
    it could not satisfy all their half-spaces for (N,; the separation guard is the last resort there)."""

    u_safe: np.ndarray
    adjusted: np.ndarray
    unresolved: np.ndarray


def avoid(pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray, u_raw_ned_mps: np.ndarray, last_ned_mps: np.ndarray,
          active: np.ndarray, settings: AvoidanceSettings, dead_time_s: np.ndarray | float = 0.0,
          age_s: np.ndarray | float = 0.0, solve: np.ndarray | None = None) -> AvoidanceStep:
    """The setpoints (N, 3) of one batch step: each ``active`` (N,) vehicle's velocity closest to what its controller
    asked for (``u_raw_ned_mps``, within the limits) that keeps clear of its neighbours, slewed from the setpoints
    sent last (``last_ned_mps``) and within the limits; a vehicle not adjusted gets exactly the control path's
    shaping of its ask (a non-finite ask: its last setpoint).

    ``pos_ned_m``/``vel_ned_mps`` (N, 3): measured, ``age_s`` (one, or (N,)) old; ``dead_time_s`` (one, or (N,)):
    from a setpoint computed to its effect (the path's estimate). The preferred velocity is the controller's
    ask, not the path's slewed setpoint: a slewed one stays near the last safe velocity, and a swap of a 4 x 4
    grid jammed on it.

    ``solve`` (N,): the active vehicles whose setpoints are solved (default all); the other active ones are their
    neighbours only, and are never adjusted. Decision: a process of a swarm flown by several solves its own
    vehicles among all (each vehicle's result is the one of all solved, to rounding: its planes depend on the
    positions and velocities alone), so the swarm's work is not done once per process."""
    s = settings
    raw = np.asarray(u_raw_ned_mps, dtype=float)
    ask = np.where(np.isfinite(raw), raw, last_ned_mps)
    dv = s.max_accel_mps2 * s.period_s
    u = s.limits.clamp_batch(slew_batch(ask, last_ned_mps, dv))   # the path's shaping (shape_setpoints)
    pref = s.limits.clamp_batch(ask)
    n = len(u)
    adjusted = np.zeros(n, dtype=bool)
    unresolved = np.zeros(n, dtype=bool)
    idx = np.flatnonzero(active)
    if len(idx) < 2:
        return AvoidanceStep(u, adjusted, unresolved)
    some = None if solve is None else np.flatnonzero(np.asarray(solve)[idx])   # rows of idx solved (None: all)
    if some is not None and not len(some):
        return AvoidanceStep(u, adjusted, unresolved)
    sel: slice | np.ndarray = slice(None) if some is None else some
    tau = (np.broadcast_to(np.asarray(dead_time_s, dtype=float), (n,))
           + np.broadcast_to(np.asarray(age_s, dtype=float), (n,)))[idx]
    v = vel_ned_mps[idx]
    p = pos_ned_m[idx] + v * tau[:, None]
    nb, d2 = _neighbours(p, min(s.neighbours, len(idx) - 1), some)
    grow = 0.5 * s.max_accel_mps2 * tau * tau
    radius = s.radius_m + s.margin_m + grow[sel, None] + grow[nb]
    valid = d2 < (radius + 2.0 * s.horizon_s * s.top_speed_mps) ** 2   # the others cannot meet it within the horizon
    normal, point = _orca_planes(p, v, sel, nb, radius, s, idx)
    bound = np.where(valid, np.einsum("mkc,mkc->mk", normal, point), -np.inf)
    idx = idx[sel]
    pref = pref[idx]
    hit = (np.einsum("mkc,mc->mk", normal, pref) < bound - _EPS).any(axis=1)
    if not hit.any():
        return AvoidanceStep(u, adjusted, unresolved)
    rows = np.flatnonzero(hit)
    want = pref[rows]
    cos, sin = math.cos(s.right_turn_rad), math.sin(s.right_turn_rad)
    want[:, :2] = np.stack((cos * want[:, 0] - sin * want[:, 1], sin * want[:, 0] + cos * want[:, 1]), axis=1)
    w = s.vertical_weight
    nr, br = normal[rows], bound[rows]
    scaled = nr / np.array([1.0, 1.0, w])   # the half-spaces in (x, y, w z), where the distance is Euclidean
    size = np.linalg.norm(scaled, axis=2)
    want[:, 2] *= w
    safe, left = _closest(want, scaled / size[..., None], br / size)
    safe[:, 2] /= w
    safe = s.limits.clamp_batch(safe)
    left |= (np.einsum("mkc,mc->mk", normal[rows], safe) < bound[rows] - 1e-3).any(axis=1)
    out = idx[rows]
    u[out] = s.limits.clamp_batch(slew_batch(safe, last_ned_mps[out], dv))
    adjusted[out] = True
    unresolved[out] = left
    return AvoidanceStep(u, adjusted, unresolved)


def _neighbours(p: np.ndarray, k: int, sel: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Each row's k nearest other rows (M, k) and their squared distances (M, k; m^2), from the Gram matrix
    about the mean (as :func:`~.formation.separations`); with ``sel`` (S,) those of the rows ``sel`` only (S, k)."""
    q = p - p.mean(axis=0)
    if sel is None:
        g = q @ q.T
        sq = g.diagonal()
        d2 = sq[:, None] + sq[None, :] - 2.0 * g
        np.fill_diagonal(d2, np.inf)
    else:
        g = q[sel] @ q.T
        sq = np.einsum("ij,ij->i", q, q)
        d2 = sq[sel, None] + sq[None, :] - 2.0 * g
        d2[np.arange(len(sel)), sel] = np.inf
    nb = np.argpartition(d2, k - 1, axis=1)[:, :k] if k < len(p) - 1 else np.argsort(d2, axis=1)[:, :k]
    return nb, np.take_along_axis(d2, nb, axis=1)


def _orca_planes(p: np.ndarray, v: np.ndarray, sel: slice | np.ndarray, nb: np.ndarray, radius: np.ndarray,
                 s: AvoidanceSettings, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ORCA half-space of each vehicle and neighbour, {x: (x - point) . normal >= 0}: unit normals and points
    (M, K, 3). RVO2-3D's three cases (inside the cut-off sphere's cap, on the cone, already closer than the
    radius: resolve within one period), each vehicle taking half the change (the module docstring's normals
    where the geometry leaves them undefined). Of the rows ``sel`` of ``p``, ``v`` (M, 3), against their neighbours
    ``nb`` (rows of ``p``). ``ids``: the vehicles' indices (M,), for the coincident rule."""
    rel_p = p[nb] - p[sel][:, None, :]
    rel_v = v[sel][:, None, :] - v[nb]
    r2 = radius * radius
    d2 = np.einsum("mkc,mkc->mk", rel_p, rel_p)
    inv_h = 1.0 / s.horizon_s
    inv_dt = 1.0 / s.period_s
    w_cut = rel_v - inv_h * rel_p
    w_cut2 = np.einsum("mkc,mkc->mk", w_cut, w_cut)
    dot = np.einsum("mkc,mkc->mk", w_cut, rel_p)
    inside = d2 <= r2
    cap = ~inside & (dot < 0.0) & (dot * dot > r2 * w_cut2)
    b = np.einsum("mkc,mkc->mk", rel_p, rel_v)
    cross = _cross(rel_p, rel_v)
    c = np.einsum("mkc,mkc->mk", rel_v, rel_v) - np.einsum("mkc,mkc->mk", cross, cross) / np.where(
        inside, 1.0, d2 - r2)
    t_leg = (b + np.sqrt(np.maximum(b * b - d2 * c, 0.0))) / np.maximum(d2, _EPS)
    scale = np.where(inside, inv_dt, np.where(cap, inv_h, t_leg))   # 1/s: the boundary's distance = radius x scale
    w = np.where(inside[..., None], rel_v - inv_dt * rel_p,
                 np.where(cap[..., None], w_cut, rel_v - t_leg[..., None] * rel_p))
    w_len = np.sqrt(np.einsum("mkc,mkc->mk", w, w))
    normal = w / np.maximum(w_len, _EPS)[..., None]
    undefined = w_len < 1e-6
    if undefined.any():
        normal[undefined] = _fallback_normal(rel_p, ids[sel][:, None] < ids[nb])[undefined]
        w_len = np.where(undefined, 0.0, w_len)
    change = (radius * scale - w_len)[..., None] * normal
    return normal, v[sel][:, None, :] + 0.5 * change


def _fallback_normal(rel_p: np.ndarray, lower: np.ndarray) -> np.ndarray:
    """Unit horizontal right-hand perpendicular of each line of centres (NED: (-e, n, 0)); for coincident
    vehicles east if this one has the lower index, else west."""
    out = np.zeros(rel_p.shape)
    out[..., 0] = -rel_p[..., 1]
    out[..., 1] = rel_p[..., 0]
    length = np.hypot(out[..., 0], out[..., 1])
    flat = length < 1e-9
    out[..., 1] = np.where(flat, np.where(lower, 1.0, -1.0), out[..., 1])
    return out / np.where(flat, 1.0, length)[..., None]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of (..., 3) arrays (np.cross costs five times as much on small arrays)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), axis=-1)


@cache
def _subsets(k: int) -> tuple[np.ndarray, np.ndarray]:
    """The pairs (P, 2) and triples (T, 3) of k half-spaces."""
    pairs = np.array(list(combinations(range(k), 2)), dtype=int).reshape(-1, 2)
    return pairs, np.array(list(combinations(range(k), 3)), dtype=int).reshape(-1, 3)


def _closest(want: np.ndarray, normal: np.ndarray, bound: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The point of {x: normal_k . x >= bound_k for every finite bound_k} closest to each row of ``want`` (M, 3),
    exactly: in 3-D the optimum is the projection of ``want`` onto the planes of at most three of the half-spaces,
    so every single, pair and triple is a candidate and the nearest feasible one wins (a constant number of
    (M, C, K) operations, no loop over vehicles). Where none is feasible (the half-spaces leave no velocity),
    the candidate whose worst violation is least, flagged (M,)."""
    k = bound.shape[1]
    real = np.isfinite(bound)
    b = np.where(real, bound, -1e6)
    r = b - np.einsum("mkc,mc->mk", normal, want)
    cands = [want[:, None, :] + r[..., None] * normal]
    usable = [real]
    pairs, triples = _subsets(k)
    if len(pairs):
        ni, nj = normal[:, pairs[:, 0]], normal[:, pairs[:, 1]]
        c = np.einsum("mpc,mpc->mp", ni, nj)
        det = 1.0 - c * c
        ok = (det > 1e-6) & real[:, pairs].all(axis=2)
        det = np.where(ok, det, 1.0)
        ri, rj = r[:, pairs[:, 0]], r[:, pairs[:, 1]]
        cands.append(want[:, None, :] + ((ri - c * rj) / det)[..., None] * ni + ((rj - c * ri) / det)[..., None] * nj)
        usable.append(ok)
    if len(triples):
        n1, n2, n3 = (normal[:, triples[:, i]] for i in range(3))
        x23, x31, x12 = _cross(n2, n3), _cross(n3, n1), _cross(n1, n2)
        det = np.einsum("mtc,mtc->mt", n1, x23)
        ok = (np.abs(det) > 1e-6) & real[:, triples].all(axis=2)
        det = np.where(ok, det, 1.0)
        b1, b2, b3 = (b[:, triples[:, i], None] for i in range(3))
        cands.append((b1 * x23 + b2 * x31 + b3 * x12) / det[..., None])
        usable.append(ok)
    cand = np.concatenate(cands, axis=1)
    ok = np.concatenate(usable, axis=1)
    worst = (b[:, None, :] - cand @ normal.transpose(0, 2, 1)).max(axis=2)
    gap = cand - want[:, None, :]
    dist = np.where(ok & (worst <= 1e-9), np.einsum("mcd,mcd->mc", gap, gap), np.inf)
    left = ~np.isfinite(dist.min(axis=1))
    pick = np.where(left, np.where(ok, worst, np.inf).argmin(axis=1), dist.argmin(axis=1))
    return cand[np.arange(len(want)), pick], left
