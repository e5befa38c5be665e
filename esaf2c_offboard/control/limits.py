"""Limits of a velocity setpoint and the slew limit between setpoints, NED, m/s (pure).

One meaning everywhere: the horizontal speed is limited on the norm of (vx, vy), as PX4's
MPC_XY_VEL_MAX, so a diagonal command is not faster than a straight one; the climb (-vz) and the
descent (vz) each have their own limit. The control path shapes every setpoint with these, and the
link's last guard before the wire holds the same ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class VelocityLimits:
    """Limits of a velocity setpoint, NED, m/s (all positive): ``xy_mps`` the norm of (vx, vy), ``up_mps``
    the climb (-vz), ``down_mps`` the descent (vz)."""

    xy_mps: float = 1.0
    up_mps: float = 1.0
    down_mps: float = 0.7

    def clamp(self, v_ned_mps: Vec3) -> Vec3:
        """``v`` within the limits: (vx, vy) scaled down to ``xy_mps`` keeping its direction, vz clamped."""
        vx, vy, vz = v_ned_mps
        speed = math.hypot(vx, vy)
        if speed > self.xy_mps:
            scale = self.xy_mps / speed
            vx, vy = vx * scale, vy * scale
        return vx, vy, min(max(vz, -self.up_mps), self.down_mps)

    def clamp_batch(self, v_ned_mps: np.ndarray) -> np.ndarray:
        """:meth:`clamp` of each row of an (N, 3) array (a new array)."""
        return clamp_rows(v_ned_mps, self.xy_mps, self.up_mps, self.down_mps)

    def within(self, other: VelocityLimits) -> VelocityLimits:
        """The tighter of these limits and ``other``'s, each on its own (an autopilot's capped by a plant's)."""
        return VelocityLimits(min(self.xy_mps, other.xy_mps), min(self.up_mps, other.up_mps),
                              min(self.down_mps, other.down_mps))

    def guard(self, v_ned_mps: Vec3) -> tuple[Vec3, bool]:
        """The last guard before the wire: a non-finite component becomes 0, then :meth:`clamp`.

        Returns (setpoint, changed).
        """
        vx, vy, vz = (float(v) if math.isfinite(v) else 0.0 for v in v_ned_mps)
        out = self.clamp((vx, vy, vz))
        return out, out != tuple(v_ned_mps)


def clamp_rows(v_ned_mps: np.ndarray, xy_mps: float | np.ndarray, up_mps: float | np.ndarray,
               down_mps: float | np.ndarray) -> np.ndarray:
    """:meth:`VelocityLimits.clamp` of each row of an (N, 3) array (a new array), with limits per row or shared.

    NED, m/s; the limits are positive, one for all rows or one per row (N,): a batch of different vehicles.
    """
    out = np.array(v_ned_mps, dtype=float)
    speed = np.hypot(out[:, 0], out[:, 1])
    xy = np.broadcast_to(np.asarray(xy_mps, dtype=float), speed.shape)
    over = speed > xy
    out[over, :2] *= (xy[over] / speed[over])[:, None]
    np.clip(out[:, 2], -np.asarray(up_mps, dtype=float), down_mps, out=out[:, 2])
    return out


def slew(u: Vec3, last: Vec3, dv_mps: float) -> Vec3:
    """``u`` within ``dv_mps`` of ``last``: the horizontal change limited in norm (PX4's MPC_ACC_HOR, direction
    kept), the vertical change on its own."""
    dx, dy = u[0] - last[0], u[1] - last[1]
    step = math.hypot(dx, dy)
    if step > dv_mps:
        k = dv_mps / step
        dx, dy = dx * k, dy * k
    return last[0] + dx, last[1] + dy, min(max(u[2], last[2] - dv_mps), last[2] + dv_mps)


def slew_batch(u: np.ndarray, last: np.ndarray, dv_mps: float | np.ndarray) -> np.ndarray:
    """:func:`slew` of each row of (N, 3) arrays (a new array); ``dv_mps`` one, or one per row (N,)."""
    d = np.array(u, dtype=float) - last
    step = np.hypot(d[:, 0], d[:, 1])
    dv = np.asarray(dv_mps, dtype=float)
    over = step > dv
    d[over, :2] *= ((dv if dv.ndim == 0 else dv[over]) / step[over])[:, None]
    np.clip(d[:, 2], -dv, dv, out=d[:, 2])
    out: np.ndarray = last + d
    return out
