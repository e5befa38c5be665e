"""Mission references as functions of mission time: hover steps, a sine, waypoints, identification,
trajectories (a CSV, a shape), a QGroundControl plan or the vehicle's own mission (pure but the file readers).

``reference(t_s) -> (pos_ned_m, vel_ned_mps)`` in local NED (z down; config altitudes are
up, ``z = -alt_m``). Mission time 0 is the first control step. ``change_times_s`` are the
moments the reference jumps or arrives somewhere (the summary's settling windows).
"""

from __future__ import annotations

import bisect
import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .config import TRAJECTORY_KINDS, MissionConfig
from .plan import PlanError, Route, mission_from_items, read_plan, route_trajectory
from .trajectory import Trajectory, TrajectoryError, read_trajectory_csv, shape_samples

__all__ = [
    "TRAJECTORY_KINDS",
    "Mission",
    "MissionTable",
    "PlanError",
    "Route",
    "Segment",
    "Trajectory",
    "TrajectoryError",
    "base_trajectory",
    "mission_from_items",
    "plan_route",
]

Vec3 = tuple[float, float, float]
#: the kinds flown as a trajectory about the take-off point: a CSV file or a built-in shape


def _ned(x_m: float, y_m: float, alt_m: float) -> Vec3:
    return (x_m, y_m, -alt_m)


def base_trajectory(cfg: MissionConfig) -> Trajectory:
    """The trajectory of a ``TRAJECTORY_KINDS`` mission about its own origin (NED, m); TrajectoryError if bad.

    Read or built once per process and file version (path, modification time and size), so what the config
    check accepted is what flies and every vehicle of a swarm shares one (``MissionTable`` evaluates it once).
    """
    if cfg.kind == "trajectory":
        path = Path(cfg.trajectory_file)
        try:
            st = path.stat()
        except OSError as exc:
            raise TrajectoryError(f"{path}: cannot read: {exc.strerror}") from None
        return _csv_trajectory(str(path.resolve()), st.st_mtime_ns, st.st_size)
    return _shape_trajectory(cfg.kind, tuple(cfg.shape_size_m), cfg.shape_period_s, cfg.shape_laps, cfg.shape_ramp_s,
                             cfg.shape_alt_m, cfg.helix_climb_m)


@functools.lru_cache(maxsize=8)
def _csv_trajectory(path: str, _mtime_ns: int, _size: int) -> Trajectory:
    return read_trajectory_csv(path)


@functools.lru_cache(maxsize=8)
def _shape_trajectory(shape: str, size_m: tuple[float, ...], period_s: float, laps: int, ramp_s: float,
                      alt_m: float, climb_m: float) -> Trajectory:
    return Trajectory.from_samples(*shape_samples(shape, size_m, period_s, laps, ramp_s, alt_m, climb_m))


def plan_route(cfg: MissionConfig) -> Route:
    """The route of ``mission.plan`` about its planned home; its speed the plan's, at most ``cruise_mps``.

    Decision: the plan's planned home is the local frame's origin (QGC places it where the vehicle stands;
    the vehicle's local frame starts at its home); ``cruise_mps`` caps the plan's speed, since QGC writes a
    ``hoverSpeed`` of 5 m/s by default, too fast for a small vehicle indoors.
    """
    path = Path(cfg.plan)
    try:
        st = path.stat()
    except OSError as exc:
        raise PlanError(f"{path}: cannot read: {exc.strerror}") from None
    return _plan_route(str(path.resolve()), st.st_mtime_ns, st.st_size, cfg.cruise_mps)


@functools.lru_cache(maxsize=8)
def _plan_route(path: str, _mtime_ns: int, _size: int, cruise_mps: float) -> Route:
    plan = read_plan(path)
    speed = min(plan.speed_mps, cruise_mps) if plan.speed_mps is not None else cruise_mps
    try:
        return mission_from_items(plan.items, plan.home_lat_lon_alt, speed)
    except PlanError as exc:
        raise PlanError(f"{path}: {exc}") from None


@dataclass(frozen=True)
class Segment:
    """From ``t0_s`` to ``t1_s`` the reference moves linearly from ``p0`` to ``p1`` (NED, m)."""

    t0_s: float
    t1_s: float
    p0: Vec3
    p1: Vec3


class Mission:
    """A reference built from the config; hover and waypoints are piecewise linear, sine is analytic.

    Hover (paper Case 1): the reference steps to each point and stays for its ``hold_s``.
    Waypoints: it travels from the start position to each point at ``cruise_mps``, then holds.
    Sine: centre + amplitude * sin(2 pi t / period) per axis for ``sine_duration_s``.
    Identify: see :meth:`_identify`.
    Trajectory, circle, figure8, helix: :func:`base_trajectory` moved so that its first point is over the
    start (``start_ned_m``, where the take-off ends); its altitudes are the file's or ``shape_alt_m`` (local
    frame, up), its x and y relative to its first point. Decision: about the take-off point, not the home,
    so a shape or a planner's path flies from wherever the vehicle stands, without a jump at mission start.
    Plan (``mission.plan``) and the vehicle's mission (``mission.source = "vehicle"``, the downloaded items
    made a ``route`` by :func:`mission_from_items`): the route's points in the local frame about the home,
    from the start at the take-off altitude (:func:`route_trajectory`). Each ends holding its last point for
    ``hold_end_s``.
    """

    def __init__(self, cfg: MissionConfig, start_ned_m: Vec3, route: Route | None = None) -> None:
        self.kind = cfg.flown_kind()
        self.cfg = cfg
        self.segments: list[Segment] = []
        self.change_times_s: list[float] = [0.0]
        #: trajectory kinds: what is flown, and the shift of its positions (NED, m)
        self.trajectory: Trajectory | None = None
        self.offset_ned_m = np.zeros(3)
        #: plan and vehicle missions: the route's points (NED, m) and the mission times the reference is there
        self.waypoints_ned_m: list[Vec3] = []
        if self.kind in (*TRAJECTORY_KINDS, "plan", "vehicle"):
            self._fly_trajectory(cfg, start_ned_m, route)
            return
        t = 0.0
        here = start_ned_m
        if cfg.kind == "identify":
            t = self._identify(cfg)
        for p in cfg.points if cfg.kind != "identify" else ():
            target = _ned(p.x_m, p.y_m, p.alt_m)
            if cfg.kind == "waypoints":
                travel = math.dist(here, target) / cfg.cruise_mps
                if travel > 0.0:
                    self.segments.append(Segment(t, t + travel, here, target))
                    t += travel
                    self.change_times_s.append(t)
            elif t > 0.0:
                self.change_times_s.append(t)
            if p.hold_s > 0.0:
                self.segments.append(Segment(t, t + p.hold_s, target, target))
                t += p.hold_s
            here = target
        if not self.segments:
            self.segments.append(Segment(0.0, 0.0, here, here))
        self._ends_s = [seg.t1_s for seg in self.segments]
        self.duration_s = cfg.sine_duration_s if cfg.kind == "sine" else t
        self.first_target_ned_m = (self.reference(0.0)[0] if cfg.kind == "sine"
                                   else _ned(cfg.points[0].x_m, cfg.points[0].y_m, cfg.points[0].alt_m))

    def _fly_trajectory(self, cfg: MissionConfig, start_ned_m: Vec3, route: Route | None) -> None:
        """A trajectory kind, a plan or the vehicle's mission (``route``, required then); see the class docstring."""
        if self.kind in TRAJECTORY_KINDS:
            traj = base_trajectory(cfg)
            first = traj.start_ned_m()
            self.offset_ned_m = np.array([start_ned_m[0] - first[0], start_ned_m[1] - first[1], 0.0])
        else:
            if route is None and self.kind == "vehicle":
                raise ValueError('mission.source = "vehicle": the mission downloaded from the vehicle is needed '
                                 "(Mission(cfg, start, route=mission_from_items(...)))")
            route = route if route is not None else plan_route(cfg)
            traj = route_trajectory(route, (start_ned_m[0], start_ned_m[1], -route.takeoff_alt_m),
                                    cfg.route_accel_mps2)
            self.waypoints_ned_m = [p.ned_m for p in route.points]
            knots = traj.pos.x
            self.change_times_s += [float(t) for t in knots[1:]]
        self.trajectory = traj
        self.duration_s = traj.t_end_s + cfg.hold_end_s
        p = traj.start_ned_m() + self.offset_ned_m
        self.first_target_ned_m = (float(p[0]), float(p[1]), float(p[2]))
        self.segments.append(Segment(0.0, 0.0, self.first_target_ned_m, self.first_target_ned_m))
        self._ends_s = [0.0]

    def _identify(self, cfg: MissionConfig) -> float:
        """The identification flight's segments; returns its duration (s).

        Hover at ``points[0]`` for its ``hold_s`` (the take-off), then per axis of ``identify_axes``
        ``identify_repeats`` doublets: the reference moves away from ``points[0]`` at
        ``identify_amplitude_mps`` and back at the same speed, alternating in sign and between
        ``identify_step_s`` and half of it per half (two time scales for the fit), each followed by
        ``identify_rest_s`` at ``points[0]``. We chose a reference whose velocity is the excitation
        over a feed-forward added to the setpoint: the control path is the one every mission flies
        (e and edot = v_ref - v drive the controller, so the setpoint steps with the reference's
        velocity), the position hold stays on throughout, and the excursion (amplitude x step) is
        bounded and checked against the geofence at load.
        """
        p0 = cfg.points[0]
        home = _ned(p0.x_m, p0.y_m, p0.alt_m)
        t = p0.hold_s
        self.segments.append(Segment(0.0, t, home, home))
        for axis in cfg.identify_axes:
            i = "xyz".index(axis)
            for k in range(cfg.identify_repeats):
                half = cfg.identify_step_s * (1.0 if k % 2 == 0 else 0.5)
                sign = 1.0 if k % 2 == 0 else -1.0
                away = list(home)
                away[i] += sign * cfg.identify_amplitude_mps * half
                far = (away[0], away[1], away[2])
                for a, b, dur in ((home, far, half), (far, home, half), (home, home, cfg.identify_rest_s)):
                    if dur > 0.0:
                        self.change_times_s.append(t)
                        self.segments.append(Segment(t, t + dur, a, b))
                        t += dur
        return t

    def reference(self, t_s: float) -> tuple[Vec3, Vec3]:
        """Reference position (NED, m) and velocity (NED, m/s) at mission time ``t_s``."""
        if self.trajectory is not None:
            tr = self.trajectory
            inside = 0.0 <= t_s <= tr.t_end_s
            tc = min(max(t_s, 0.0), tr.t_end_s)
            p = tr.pos(tc) + self.offset_ned_m
            v = tr.vel(tc) if inside else (0.0, 0.0, 0.0)
            return (float(p[0]), float(p[1]), float(p[2])), (float(v[0]), float(v[1]), float(v[2]))
        if self.kind == "sine":
            c, a, w = self.cfg.sine_center_m, self.cfg.sine_amplitude_m, 2.0 * math.pi / self.cfg.sine_period_s
            s, co = math.sin(w * t_s), math.cos(w * t_s)
            pos = (c[0] + a[0] * s, c[1] + a[1] * s, -(c[2] + a[2] * s))
            vel = (a[0] * w * co, a[1] * w * co, -a[2] * w * co)
            return pos, vel
        segs = self.segments
        k = bisect.bisect_right(self._ends_s, t_s)   # the first segment not over at t_s, else the last
        seg = segs[k] if k < len(segs) else segs[-1]
        span = seg.t1_s - seg.t0_s
        frac = min(max((t_s - seg.t0_s) / span, 0.0), 1.0) if span > 0.0 else 1.0
        (a0, a1, a2), (b0, b1, b2) = seg.p0, seg.p1
        pos = (a0 + (b0 - a0) * frac, a1 + (b1 - a1) * frac, a2 + (b2 - a2) * frac)
        if seg.p0 != seg.p1 and 0.0 <= frac < 1.0:
            return pos, ((b0 - a0) / span, (b1 - a1) / span, (b2 - a2) / span)
        return pos, (0.0, 0.0, 0.0)


class MissionTable:
    """The references of N vehicles' missions at once, each axis at its own time (a swarm's batch step).

    :meth:`Mission.reference` vectorised: every mission's segments padded (with its last one) into (N, S)
    arrays, a sine mission's constants per row, the rows of a trajectory they share in one spline call. The same
    arithmetic on the same numbers, so the same references, up to the last bit of numpy's sine and cosine against
    the math module's. ``shift_ned_m`` (N, 3) is added to each row's position (the local frame's resets, see
    ``Flight._reference``).
    """

    def __init__(self, missions: list[Mission | None], shift_ned_m: list[Vec3]) -> None:
        self.missions, self.shifts = missions, shift_ned_m   # what it was made of
        n = len(missions)
        width = max((len(m.segments) for m in missions if m is not None), default=1)
        rest = Segment(0.0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        segs = [(m.segments if m is not None else [rest]) for m in missions]
        segs = [s + [s[-1]] * (width - len(s)) for s in segs]
        self.t0 = np.array([[g.t0_s for g in s] for s in segs])
        self.t1 = np.array([[g.t1_s for g in s] for s in segs])
        self.p0 = np.array([[g.p0 for g in s] for s in segs])   # (N, S, 3)
        self.p1 = np.array([[g.p1 for g in s] for s in segs])
        self.moving = (self.p0 != self.p1).any(axis=2)
        self.sine = np.array([m is not None and m.kind == "sine" for m in missions])
        cfgs = [m.cfg if m is not None and m.kind == "sine" else None for m in missions]
        self.centre = np.array([c.sine_center_m if c else (0.0, 0.0, 0.0) for c in cfgs])
        self.amplitude = np.array([c.sine_amplitude_m if c else (0.0, 0.0, 0.0) for c in cfgs])
        self.omega = np.array([2.0 * math.pi / c.sine_period_s if c else 0.0 for c in cfgs])[:, None]
        self.shift = np.array(shift_ned_m, dtype=float).reshape(n, 3)
        #: trajectory missions, by the trajectory they share: (rows, the trajectory, their offsets (m, 3))
        groups: dict[int, tuple[Trajectory, list[int], list[np.ndarray]]] = {}
        for i, m in enumerate(missions):
            if m is not None and m.trajectory is not None:
                group = groups.setdefault(id(m.trajectory), (m.trajectory, [], []))
                group[1].append(i)
                group[2].append(m.offset_ned_m)
        self.trajectories = [(np.array(rows), tr, np.array(offsets)) for tr, rows, offsets in groups.values()]
        self._rows = np.arange(n)[:, None]
        self._axes = np.arange(3)[None, :]

    def reference(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position (NED, m) and velocity (m/s), (N, 3): row i's axis a at its mission time ``t_s[i, a]``."""
        k = np.minimum((t_s[:, :, None] >= self.t1[:, None, :]).sum(axis=2), self.t1.shape[1] - 1)
        rows, axes = self._rows, self._axes
        t0, t1 = self.t0[rows, k], self.t1[rows, k]
        a, b = self.p0[rows, k, axes], self.p1[rows, k, axes]
        span = t1 - t0
        with np.errstate(invalid="ignore", divide="ignore"):
            frac = np.where(span > 0.0, np.clip((t_s - t0) / span, 0.0, 1.0), 1.0)
            vel = np.where(self.moving[rows, k] & (frac >= 0.0) & (frac < 1.0), (b - a) / span, 0.0)
        pos = a + (b - a) * frac
        if self.sine.any():
            wt = self.omega * t_s
            s, co = np.sin(wt), np.cos(wt)
            sp = self.centre + self.amplitude * s
            sp[:, 2] = -sp[:, 2]
            sv = self.amplitude * self.omega * co
            sv[:, 2] = -sv[:, 2]
            pos = np.where(self.sine[:, None], sp, pos)
            vel = np.where(self.sine[:, None], sv, vel)
        for rows, tr, offset in self.trajectories:
            t = t_s[rows]                                  # (m, 3): each row's axis at its own time
            tp, tv, _ = tr.state(t)                         # (m, 3, 3): every axis at each of those times
            pos[rows] = np.einsum("maa->ma", tp) + offset
            vel[rows] = np.einsum("maa->ma", tv)
        return pos + self.shift, vel
