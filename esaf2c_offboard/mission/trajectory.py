"""Trajectories: a reference of time from a CSV file or a built-in shape, through scipy splines (pure but the reader).

A :class:`Trajectory` holds position, velocity and acceleration as piecewise polynomials of time
(scipy's ``PPoly``) in local NED (z down, m, m/s, m/s^2), from 0 to ``t_end_s``; before 0 it is its
first point, after ``t_end_s`` its last, at rest. Every source goes through
:meth:`Trajectory.from_samples`: a CSV (:func:`read_trajectory_csv`), a shape (:func:`shape_samples`:
circle, figure-8, helix) and a plan's route (``mission.plan``).

CSV: header ``t_s,x_m,y_m,alt_m``, optionally ``vx_mps,vy_mps,vz_mps`` (NED, vz down) and
``ax_mps2,ay_mps2,az_mps2``; ``alt_m`` is up, ``z = -alt_m``. Decision: with velocities the position is
scipy's ``CubicHermiteSpline`` through them, without a ``CubicSpline`` (not-a-knot); the velocity is the
position spline's derivative (the file's own velocity at its rows), the acceleration a ``CubicSpline`` of
the file's columns where given, else the velocity's derivative.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from scipy.interpolate import PPoly

REQUIRED = ("t_s", "x_m", "y_m", "alt_m")
VELOCITY = ("vx_mps", "vy_mps", "vz_mps")
ACCELERATION = ("ax_mps2", "ay_mps2", "az_mps2")
SHAPES = ("circle", "figure8", "helix")
#: the feasibility check's sampling step, s (and every row of the source)
CHECK_STEP_S = 0.01
#: a limit counts as exceeded above this share over it (rounding of a file written at the limit)
CHECK_TOLERANCE = 1e-6


def load_splines() -> None:
    """Import scipy's splines now (once per process). Decision: scipy is not imported with this module (a hover or
    waypoint flight never needs it: 45 MB of the app's resident size and half a second of its start), but a flight
    that will build a spline loads it before it flies, here: imported mid-flight, when a mission or a user's
    program builds its trajectory after the take-off, it held the event loop for 0.6 s or more (no setpoint sent:
    a SITL at 3x took the vehicle back on offboard loss)."""
    import scipy.interpolate  # noqa: F401


class TrajectoryError(ValueError):
    """A trajectory that cannot be flown: a malformed file (its line named) or one beyond the limits."""


@dataclass(frozen=True)
class Trajectory:
    """Position, velocity and acceleration (NED) as piecewise polynomials of time from 0 to ``t_end_s``."""

    pos: PPoly
    vel: PPoly
    acc: PPoly
    t_end_s: float

    @classmethod
    def from_samples(cls, t_s: np.ndarray, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray | None = None,
                     acc_ned_mps2: np.ndarray | None = None) -> Trajectory:
        """The splines through samples (T,) and (T, 3): see the module docstring; ``t_s`` from 0, increasing.
        scipy is imported here, not with the module (:func:`load_splines`)."""
        from scipy.interpolate import CubicHermiteSpline, CubicSpline

        pos: PPoly = (CubicSpline(t_s, pos_ned_m, axis=0) if vel_ned_mps is None
                      else CubicHermiteSpline(t_s, pos_ned_m, vel_ned_mps, axis=0))
        vel = pos.derivative()
        acc = vel.derivative() if acc_ned_mps2 is None else CubicSpline(t_s, acc_ned_mps2, axis=0)
        return cls(pos, vel, acc, float(t_s[-1]))

    def state(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity, acceleration at times ``t_s`` (any shape S): each (S..., 3); at rest outside."""
        t = np.asarray(t_s, dtype=float)
        inside = ((t >= 0.0) & (t <= self.t_end_s))[..., None]
        tc = np.clip(t, 0.0, self.t_end_s)
        return self.pos(tc), np.where(inside, self.vel(tc), 0.0), np.where(inside, self.acc(tc), 0.0)

    def start_ned_m(self) -> np.ndarray:
        """The first point (NED, m)."""
        return np.asarray(self.pos(0.0))

    def end_ned_m(self) -> np.ndarray:
        """The last point (NED, m)."""
        return np.asarray(self.pos(self.t_end_s))


def check_feasible(traj: Trajectory, max_xy_mps: float, max_up_mps: float, max_down_mps: float,
                   max_accel_mps2: float) -> None:
    """TrajectoryError naming the first time the trajectory asks more than the vehicle's limits.

    Horizontal speed in norm against ``vehicle.max_vel_xy_mps``, climb and descent against
    ``max_vel_up_mps`` / ``max_vel_down_mps``, the horizontal acceleration in norm and the vertical one
    against ``vehicle.max_accel_mps2`` (the setpoint's slew limit), on a grid of ``CHECK_STEP_S`` and every
    breakpoint of the splines.
    """
    t = np.union1d(np.arange(0.0, traj.t_end_s, CHECK_STEP_S), traj.pos.x)
    _, v, a = traj.state(t)
    tol = 1.0 + CHECK_TOLERANCE
    checks = (
        (np.hypot(v[:, 0], v[:, 1]), max_xy_mps, "horizontal speed", "m/s", "vehicle.max_vel_xy_mps"),
        (-v[:, 2], max_up_mps, "climb speed", "m/s", "vehicle.max_vel_up_mps"),
        (v[:, 2], max_down_mps, "descent speed", "m/s", "vehicle.max_vel_down_mps"),
        (np.hypot(a[:, 0], a[:, 1]), max_accel_mps2, "horizontal acceleration", "m/s^2", "vehicle.max_accel_mps2"),
        (np.abs(a[:, 2]), max_accel_mps2, "vertical acceleration", "m/s^2", "vehicle.max_accel_mps2"),
    )
    for value, limit, what, unit, key in checks:
        over = np.flatnonzero(~(value <= limit * tol))
        if over.size:
            k = int(over[0])
            raise TrajectoryError(f"at t = {t[k]:.2f} s the trajectory asks a {what} of {value[k]:.3g} {unit}, "
                                  f"above {key} = {limit:g} {unit}")


def read_trajectory_csv(path: str | Path) -> Trajectory:
    """The trajectory of a CSV file (see the module docstring); TrajectoryError naming the line otherwise.

    Refused: no file, a header without ``t_s,x_m,y_m,alt_m``, an unknown column or half a velocity or
    acceleration group, a row of the wrong length, a value that is not a finite number, a first time other
    than 0, times not strictly increasing, fewer than 2 rows.
    """
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise TrajectoryError(f"{path}: cannot read: {exc}") from None
    rows = [(n, r) for n, r in enumerate(csv.reader(text.splitlines()), start=1) if r and any(c.strip() for c in r)]
    if not rows:
        raise TrajectoryError(f"{path}: empty file, expected a header {','.join(REQUIRED)}")
    line, header = rows[0]
    names = [h.strip() for h in header]
    allowed = (*REQUIRED, *VELOCITY, *ACCELERATION)
    for name in names:
        if name not in allowed:
            raise TrajectoryError(f"{path} line {line}: unknown column {name!r}; columns: {', '.join(allowed)}")
    if len(set(names)) != len(names):
        raise TrajectoryError(f"{path} line {line}: a column twice in the header")
    for group in (REQUIRED, VELOCITY, ACCELERATION):
        have = [g for g in group if g in names]
        if (group is REQUIRED or have) and len(have) != len(group):
            missing = [g for g in group if g not in names]
            raise TrajectoryError(f"{path} line {line}: missing column(s) {', '.join(missing)}")
    data = np.empty((len(rows) - 1, len(names)))
    for i, (n, row) in enumerate(rows[1:]):
        if len(row) != len(names):
            raise TrajectoryError(f"{path} line {n}: {len(row)} values, the header has {len(names)}")
        for j, cell in enumerate(row):
            try:
                value = float(cell)
            except ValueError:
                raise TrajectoryError(f"{path} line {n}: {names[j]} = {cell.strip()!r} is not a number") from None
            if not math.isfinite(value):
                raise TrajectoryError(f"{path} line {n}: {names[j]} = {cell.strip()!r} is not finite")
            data[i, j] = value
    if data.shape[0] < 2:
        raise TrajectoryError(f"{path}: {data.shape[0]} data row(s), a trajectory needs at least 2")
    col = {name: data[:, j] for j, name in enumerate(names)}
    t = col["t_s"]
    if t[0] != 0.0:
        raise TrajectoryError(f"{path} line {rows[1][0]}: the first t_s is {t[0]:g}, expected 0")
    back = np.flatnonzero(np.diff(t) <= 0.0)
    if back.size:
        k = int(back[0]) + 1
        raise TrajectoryError(f"{path} line {rows[k + 1][0]}: t_s = {t[k]:g} s is not after the previous "
                              f"{t[k - 1]:g} s (times must increase strictly)")
    pos = np.column_stack((col["x_m"], col["y_m"], -col["alt_m"]))
    vel = np.column_stack([col[c] for c in VELOCITY]) if VELOCITY[0] in col else None
    acc = np.column_stack([col[c] for c in ACCELERATION]) if ACCELERATION[0] in col else None
    return Trajectory.from_samples(t, pos, vel, acc)


def shape_samples(shape: str, size_m: Sequence[float], period_s: float, laps: float, ramp_s: float,
                  alt_m: float, climb_m: float, step_s: float = CHECK_STEP_S
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A built-in shape sampled every ``step_s``: time (T,), position, velocity, acceleration (T, 3), NED.

    The shape starts at (0, 0, -``alt_m``) and runs ``laps`` laps of ``period_s`` along a phase theta:
    circle x = a sin(theta), y = b (1 - cos(theta)) (an ellipse of diameters ``size_m`` = (2a, 2b), its
    centre east of the start); figure-8 x = a sin(theta), y = b sin(2 theta) (``size_m`` = (2a, 2b), its
    crossing at the start); helix the circle climbing ``climb_m`` over the laps. Decision: the phase rate
    ramps from rest to 2 pi / ``period_s`` over ``ramp_s`` (a smoothstep) and back to rest at the end, so the
    shape starts and ends at rest (no velocity step after the take-off) and lasts laps x period + ramp.
    """
    if shape not in SHAPES:
        raise TrajectoryError(f"unknown shape {shape!r}; shapes: {', '.join(SHAPES)}")
    omega = 2.0 * math.pi / period_s
    total = laps * period_s + ramp_s
    t = np.arange(0.0, total + 0.5 * step_s, step_s)
    t[-1] = total
    theta, rate, rate_dot = _phase(t, omega, ramp_s, total)
    a, b = 0.5 * size_m[0], 0.5 * size_m[1]
    s, c = np.sin(theta), np.cos(theta)
    k = 2.0 if shape == "figure8" else 1.0
    sk, ck = np.sin(k * theta), np.cos(k * theta)
    x, vx, ax = a * s, a * c * rate, a * (c * rate_dot - s * rate ** 2)
    if shape == "figure8":
        y, vy, ay = b * sk, b * k * ck * rate, b * k * (ck * rate_dot - k * sk * rate ** 2)
    else:
        y, vy, ay = b * (1.0 - c), b * s * rate, b * (s * rate_dot + c * rate ** 2)
    lift = climb_m / (2.0 * math.pi * laps) if shape == "helix" else 0.0
    z, vz, az = -(alt_m + lift * theta), -lift * rate, -lift * rate_dot
    return t, np.column_stack((x, y, z)), np.column_stack((vx, vy, vz)), np.column_stack((ax, ay, az))


def _phase(t: np.ndarray, omega: float, ramp_s: float, total_s: float) -> tuple[np.ndarray, ...]:
    """The phase (rad), its rate (rad/s) and the rate's rate (rad/s^2): smoothstep ramps at both ends."""
    if ramp_s <= 0.0:
        return omega * t, np.full_like(t, omega), np.zeros_like(t)
    up = np.clip(t / ramp_s, 0.0, 1.0)
    down = np.clip((total_s - t) / ramp_s, 0.0, 1.0)
    # theta of a ramp: omega * ramp * (u^3 - u^4 / 2), the integral of the smoothstep 3u^2 - 2u^3
    ramp_theta = omega * ramp_s * (up ** 3 - 0.5 * up ** 4)
    theta = np.where(t < ramp_s, ramp_theta, omega * (t - 0.5 * ramp_s))
    end = omega * (total_s - ramp_s)
    theta = np.where(t > total_s - ramp_s, end - omega * ramp_s * (down ** 3 - 0.5 * down ** 4), theta)
    scale = np.minimum(3 * up ** 2 - 2 * up ** 3, 3 * down ** 2 - 2 * down ** 3)
    slope = np.where(t < ramp_s, (6 * up - 6 * up ** 2) / ramp_s,
                     np.where(t > total_s - ramp_s, -(6 * down - 6 * down ** 2) / ramp_s, 0.0))
    return theta, omega * scale, omega * slope
