"""ArduCopter GUIDED's shaping of a velocity setpoint: acceleration and jerk limits, for one vehicle and for N (pure).

In GUIDED velocity control ArduCopter does not fly a received velocity as it is: ``AC_PosControl``'s
``input_vel_accel_xy`` / ``input_vel_accel_z`` move the controller's own desired velocity ``v_s`` towards it
(``AP_Math/control.cpp``: ``shape_vel_accel_xy``, ``shape_vel_accel``, ``shape_accel``, ``sqrt_controller``).
Per step of ``dt``, the horizontal pair as a vector, z on its own:

    a_t = sqrt_controller(v_cmd - v_s, k = J / A, J, dt), limited to A (horizontal: in norm)
    a_s += (a_t - a_s) limited to J dt     (shape_accel: the jerk limit)
    v_s += a_s dt

with A = ``WPNAV_ACCEL`` (2.5 m/s^2 by default) and J = ``PSC_JERK_XY`` (5 m/s^3) horizontally,
A = ``WPNAV_ACCEL_Z`` (1 m/s^2) and J = ``PSC_JERK_Z`` (5 m/s^3) vertically (``ModeGuided::vel_control_start``).
Near the target this is a first-order lag of A / J (0.5 s horizontally); far from it the acceleration is A,
reached at the jerk J. Velocities NED (m/s). Decision: the horizontal acceleration is limited in norm, not
split along and across the track as ``limit_accel_corner_xy`` does (the same bound on the norm); and the
shaper runs once per plant step (the offboard setpoint's period), not at the autopilot's 400 Hz.
A limit of 0 turns the shaping of that axis group off.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def sqrt_controller(error: float, p: float, second_ord_lim: float, dt_s: float) -> float:
    """ArduPilot's ``sqrt_controller``: linear ``p * error`` near zero, ``sqrt(2 lim (|e| - lim / 2 p^2))`` beyond
    ``lim / p^2``, never more than ``|error| / dt_s`` (no overshoot in one step). ``p`` > 0, ``second_ord_lim`` > 0."""
    linear = second_ord_lim / (p * p)
    if error > linear:
        rate = math.sqrt(2.0 * second_ord_lim * (error - 0.5 * linear))
    elif error < -linear:
        rate = -math.sqrt(2.0 * second_ord_lim * (-error - 0.5 * linear))
    else:
        rate = error * p
    bound = abs(error) / dt_s
    return -bound if rate < -bound else (bound if rate > bound else rate)


class SetpointShaper:
    """The shaper of one vehicle on plain floats; state: the shaped velocity ``v_s`` and acceleration ``a_s`` (NED)."""

    def __init__(self, accel_xy_mps2: float, jerk_xy_mps3: float, accel_z_mps2: float, jerk_z_mps3: float) -> None:
        self.limits = (accel_xy_mps2, jerk_xy_mps3, accel_z_mps2, jerk_z_mps3)
        self.vel_ned_mps = (0.0, 0.0, 0.0)
        self.accel_ned_mps2 = (0.0, 0.0, 0.0)

    def reset(self) -> None:
        """At rest (motors stopped)."""
        self.vel_ned_mps = (0.0, 0.0, 0.0)
        self.accel_ned_mps2 = (0.0, 0.0, 0.0)

    def step(self, cmd_ned_mps: Sequence[float], dt_s: float) -> tuple[float, float, float]:
        """The shaped setpoint after ``dt_s`` (s) of steering towards ``cmd_ned_mps`` (m/s)."""
        a_xy, j_xy, a_z, j_z = self.limits
        (vx, vy, vz), (ax, ay, az) = self.vel_ned_mps, self.accel_ned_mps2
        if a_xy > 0.0:
            ex, ey = cmd_ned_mps[0] - vx, cmd_ned_mps[1] - vy
            err = math.hypot(ex, ey)
            tx = ty = 0.0
            if err > 0.0:
                rate = min(sqrt_controller(err, j_xy / a_xy, j_xy, dt_s), a_xy)
                tx, ty = ex * rate / err, ey * rate / err
            dx, dy = tx - ax, ty - ay
            d = math.hypot(dx, dy)
            if d > j_xy * dt_s:
                dx, dy = dx * (j_xy * dt_s / d), dy * (j_xy * dt_s / d)
            ax, ay = ax + dx, ay + dy
            vx, vy = vx + ax * dt_s, vy + ay * dt_s
        else:
            vx, vy, ax, ay = float(cmd_ned_mps[0]), float(cmd_ned_mps[1]), 0.0, 0.0
        if a_z > 0.0:
            t = max(-a_z, min(a_z, sqrt_controller(cmd_ned_mps[2] - vz, j_z / a_z, j_z, dt_s)))
            az += max(-j_z * dt_s, min(j_z * dt_s, t - az))
            vz += az * dt_s
        else:
            vz, az = float(cmd_ned_mps[2]), 0.0
        self.vel_ned_mps, self.accel_ned_mps2 = (vx, vy, vz), (ax, ay, az)
        return vx, vy, vz


class SetpointShaperBatch:
    """:class:`SetpointShaper` of N vehicles on (N, 3) arrays; the limits are one number or one per vehicle (N,)."""

    def __init__(self, n: int, accel_xy_mps2: object, jerk_xy_mps3: object, accel_z_mps2: object,
                 jerk_z_mps3: object) -> None:
        lim = [np.broadcast_to(np.asarray(v, dtype=float), (n,)) for v in
               (accel_xy_mps2, jerk_xy_mps3, accel_z_mps2, jerk_z_mps3)]
        self._on_xy, self._on_z = lim[0] > 0.0, lim[2] > 0.0
        # the off vehicles' limits are 1 (any positive number): their output is the command, whatever the arithmetic
        self._a = np.stack([np.where(self._on_xy, lim[0], 1.0), np.where(self._on_z, lim[2], 1.0)])   # (2, N)
        self._j = np.stack([np.where(self._on_xy, lim[1], 1.0), np.where(self._on_z, lim[3], 1.0)])
        self.vel_ned_mps = np.zeros((n, 3))
        self.accel_ned_mps2 = np.zeros((n, 3))

    def reset(self, which: np.ndarray) -> None:
        """At rest where ``which`` (N,) is True."""
        self.vel_ned_mps[which] = 0.0
        self.accel_ned_mps2[which] = 0.0

    def step(self, cmd_ned_mps: np.ndarray, dt_s: float) -> np.ndarray:
        """The shaped setpoints (N, 3) after ``dt_s`` of steering towards ``cmd_ned_mps`` (N, 3); a new array."""
        v, a = self.vel_ned_mps, self.accel_ned_mps2
        e = cmd_ned_mps - v
        err = np.stack([np.hypot(e[:, 0], e[:, 1]), np.abs(e[:, 2])])        # (2, N)
        p = self._j / self._a
        linear = self._j / (p * p)
        beyond = np.sqrt(2.0 * self._j * np.maximum(err - 0.5 * linear, 0.0))
        rate = np.minimum(np.minimum(np.where(err > linear, beyond, err * p), err / dt_s), self._a)
        scale = np.where(err > 0.0, rate / np.where(err > 0.0, err, 1.0), 0.0)
        target = e * np.stack([scale[0], scale[0], scale[1]], axis=1)
        d = target - a
        dn = np.stack([np.hypot(d[:, 0], d[:, 1]), np.abs(d[:, 2])])
        step = self._j * dt_s
        cut = np.where(dn > step, step / np.where(dn > step, dn, 1.0), 1.0)
        a = a + d * np.stack([cut[0], cut[0], cut[1]], axis=1)
        v = v + a * dt_s
        on = np.stack([self._on_xy, self._on_xy, self._on_z], axis=1)
        self.vel_ned_mps = np.where(on, v, cmd_ned_mps)
        self.accel_ned_mps2 = np.where(on, a, 0.0)
        return self.vel_ned_mps.copy()
