"""The swarm's geometry: the common frame from the homes, formation slots, the separation prediction (pure).

Frames: each vehicle flies in its own local NED frame (origin its home, as PX4 instances report);
the common frame is NED about the mean of the homes (flat earth over the swarm's extent), so
vehicle i's local point p is ``p + offset_i`` in the common frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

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
                horizon_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Every flying vehicle against every other (rows of (N, 3) common-frame arrays), in one pass: whether a
    closest approach within ``horizon_s`` (both moving straight at their velocities) comes under its ``min_m``
    (one, or (N,)), and the least distance now (m; inf with no other vehicle flying). Both (N,).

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
    p = p - p.mean(axis=0)
    gp, gv, gx = p @ p.T, v @ v.T, p @ v.T   # gx[i, j] = pi.vj
    sp, sv, sx = gp.diagonal(), gv.diagonal(), gx.diagonal()
    pp = sp[:, None] + sp[None, :] - 2.0 * gp
    vv = sv[:, None] + sv[None, :] - 2.0 * gv
    pv = sx[:, None] + sx[None, :] - gx - gx.T
    t = np.clip(-pv / np.where(vv > 0.0, vv, 1.0), 0.0, horizon_s)
    ahead = pp + t * (2.0 * pv + t * vv)
    np.fill_diagonal(ahead, np.inf)
    np.fill_diagonal(pp, np.inf)
    limit = np.broadcast_to(min_m, (n,))[idx]
    conflict[idx] = (ahead < (limit * limit)[:, None]).any(axis=1)
    least[idx] = np.sqrt(np.maximum(pp.min(axis=1), 0.0))
    return conflict, least
