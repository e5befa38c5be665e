"""The avoidance's cost and a crossing swarm's least separation for ``esaf2c-study bench``, and the pure closed
loop both it and ``tests/test_swarm_avoidance.py`` fly.

The closed loop is the study's (``sim_bridge/study/closed_loop.py``): the app's batch control path flies the
project's batch plant, here with every vehicle's transit to its slot as the reference and the avoidance
between the path and the plant. Dead time is emulated both ways: the plant's command latency delays each
setpoint, and the path and the avoidance see positions some steps old. Nominal: 20 ms of setpoint latency and
10 ms of position age; "4x" (a loaded machine) 80 ms and 40 ms. Scenarios fly side by side in one batch, 1 km
apart (beyond every neighbour radius), so each is its own swarm.

Figures: ``avoid_step_us_n50`` / ``avoid_step_us_n200``, the median wall time of one :func:`avoid` call (hot)
on a swarm whose every vehicle has neighbours in conflict; ``avoid_n50_least_separation_m``, the least
separation of 50 vehicles given a random permutation of their 8-column grid's slots, 4 m apart (min separation
1.5 m), and ``avoid_n50_reached``, how many reached their slots.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from esaf2c_offboard.control import AXES, make_batch_controller
from esaf2c_offboard.control.limits import VelocityLimits
from esaf2c_offboard.control.path import BatchControlPath, PathSettings
from esaf2c_offboard.swarm.avoidance import AvoidanceSettings, avoid
from esaf2c_offboard.swarm.formation import (
    SlotFailure,
    SlotTracker,
    separations,
    swarm_exit,
    transit_duration_s,
    transit_layers_m,
    transit_reference,
)
from sim_bridge.autopilot.plant import QuadrotorBatch
from sim_bridge.world.environment import EnvironmentConfig
from sim_bridge.world.params import VehicleParams

#: the figures :func:`suite` returns
FIGURES = ("avoid_step_us_n50", "avoid_step_us_n200", "avoid_n50_least_separation_m", "avoid_n50_reached")

DT_S = 0.01
CONTROLLER = "esaf2c"
LATENCY_S, AGE_STEPS = 0.02, 1          # nominal dead time: setpoint latency, position age (steps of DT_S)
MIN_SEP_M = 1.5
LIMITS = VelocityLimits(2.0, 1.0, 0.7)
TRANSIT_MPS, TRANSIT_MPS2, LAYER_M = 1.5, 0.5, 1.8
SETTINGS = AvoidanceSettings(radius_m=MIN_SEP_M, limits=LIMITS, period_s=DT_S)
TOLERANCE_M, MAX_HOLD_S = 0.3, 10.0
LAG_M = 1.0                             # a descent waits while its vehicle is farther than this (swarm.transit_lag_m)
HOLD_S, SETTLE_MAX_S = 2.0, 25.0        # the flight ends once every vehicle held its slot this long, or this late


@dataclass
class Scenario:
    """Spawns and slots (n, 3) NED m, the dead-time factor, vehicles held at rest (a failsafe), the north fence, the
    transit layers (``LAYER_M`` apart)."""

    spawn: np.ndarray
    slots: np.ndarray
    scale: int = 1
    held: tuple[int, ...] = ()
    fence_north_m: float = math.inf
    layers: int = 1


@dataclass
class Result:
    """A scenario's least separation over the flight (m), its largest tracking error (m) and its outcomes."""

    least_m: float
    max_error_m: float
    exit: tuple[int, str]
    reached: list[bool]
    failures: dict[int, SlotFailure]
    miss_m: np.ndarray


def grid(n: int, spacing_m: float = 4.0) -> np.ndarray:
    """n points of a grid ceil(sqrt(n)) columns wide, ``spacing_m`` apart, at 1 m altitude (NED m)."""
    cols = math.ceil(math.sqrt(n))
    return np.array([[(i // cols) * spacing_m, (i % cols) * spacing_m, -1.0] for i in range(n)])


def fly(scenarios: list[Scenario]) -> list[Result]:
    """Fly every scenario in one lockstep batch, until every vehicle not held has ended its transit and been at its
    slot for ``HOLD_S`` (at most ``SETTLE_MAX_S`` after the longest transit would end unhindered)."""
    sizes = [len(s.spawn) for s in scenarios]
    owner = np.repeat(np.arange(len(scenarios)), sizes)
    shift = np.zeros((len(owner), 3))
    shift[:, 0] = owner * 1000.0
    spawn = np.concatenate([s.spawn for s in scenarios]) + shift
    slots = np.concatenate([s.slots for s in scenarios]) + shift
    fence = np.concatenate([np.full(len(s.spawn), s.fence_north_m) for s in scenarios]) + shift[:, 0]
    n = len(owner)
    up = np.concatenate([transit_layers_m(len(s.spawn), s.layers, LAYER_M) for s in scenarios])
    scale = np.repeat([s.scale for s in scenarios], sizes)
    held = np.zeros(n, dtype=bool)
    held[[int(np.sum(sizes[:k])) + i for k, s in enumerate(scenarios) for i in s.held]] = True
    latency_s, age = LATENCY_S * scale, AGE_STEPS * scale
    params = [dataclasses.replace(VehicleParams(), cmd_latency_s=round(lat, 3)) for lat in latency_s]
    quad = QuadrotorBatch(params, EnvironmentConfig(), list(range(n)), pos_ned_m=spawn)
    settings = PathSettings(limits=LIMITS, max_accel_mps2=SETTINGS.max_accel_mps2, predict_s=0.0, period_s=DT_S)
    plans = [[(slice(0, n), make_batch_controller(CONTROLLER, a, n))] for a in AXES]
    path = BatchControlPath(settings, plans, n)
    dead = np.repeat((latency_s + age * DT_S)[:, None], 3, axis=1)
    path.predictor.set_model(np.ones((n, 3)), np.full((n, 3), 0.3), dead)

    def reference(t_s: float | np.ndarray, lead_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ref, vel = transit_reference(spawn, slots, TRANSIT_MPS, TRANSIT_MPS2, np.asarray(t_s) + lead_s[:, 0], up,
                                     LIMITS.up_mps)
        beyond = ref[:, 0] > fence
        ref[:, 0] = np.minimum(ref[:, 0], fence)
        vel[beyond] = 0.0
        return ref, vel

    durations = transit_duration_s(spawn, slots, TRANSIT_MPS, TRANSIT_MPS2, up, LIMITS.up_mps)
    drop_at = durations - transit_duration_s(slots, slots, TRANSIT_MPS, TRANSIT_MPS2, up, LIMITS.up_mps) / 2.0
    steps = int((float(durations.max()) + SETTLE_MAX_S) / DT_S)
    lag = int(age.max()) + 1
    pos_hist = np.repeat(quad.pos_ned_m[None], lag, axis=0)
    vel_hist = np.zeros((lag, n, 3))
    rows = np.arange(n)
    tracker = SlotTracker(n, TOLERANCE_M, MAX_HOLD_S)
    least = np.full(len(scenarios), np.inf)
    max_err = np.zeros(len(scenarios))
    flying = np.ones(n, dtype=bool)
    tau = np.zeros(n)   # each vehicle's transit time (s): its descent waits until it is over its slot, as the fleet's
    for k in range(steps):
        t = k * DT_S
        pos_hist[k % lag], vel_hist[k % lag] = quad.pos_ned_m, quad.vel_ned_mps
        seen = (k - np.minimum(age, k)) % lag
        pos, vel = pos_hist[seen, rows], vel_hist[seen, rows]
        away = np.hypot(*(pos[:, :2] - slots[:, :2]).T)
        late = (tau >= drop_at) & (tau < durations) & (away > LAG_M) & (slots[:, 0] <= fence)
        sent = path.last.copy()
        out = path.step(pos, vel, tau, reference)
        step = avoid(pos, vel, out.u_raw, sent, flying, SETTINGS, latency_s, age * DT_S)
        u = np.where(held[:, None], 0.0, step.u_safe)
        path.last[:] = u
        path.predictor.newest[:] = u   # the setpoints in flight are the ones sent, not the path's
        quad.step(u, DT_S)
        true = quad.pos_ned_m
        _, near = separations(true, quad.vel_ned_mps, flying, MIN_SEP_M, 0.0)
        np.minimum.at(least, owner, near)
        np.maximum.at(max_err, owner, np.linalg.norm(out.e, axis=1))
        tracker.update(flying, t, true, slots, DT_S, held, step.adjusted)
        tau = np.where(late, tau, tau + DT_S)
        if np.all(held | ((tau >= durations) & (tracker.since_s <= t - HOLD_S))):
            break
    outcomes = tracker.outcomes()
    results = []
    for k in range(len(scenarios)):
        mine = [o for o in outcomes if owner[o.vehicle] == k]
        first = mine[0].vehicle
        mine = [dataclasses.replace(o, vehicle=o.vehicle - first) for o in mine]
        results.append(Result(float(least[k]), float(max_err[k]), swarm_exit(mine, MAX_HOLD_S),
                              [o.reached for o in mine], {o.vehicle: o.failure for o in mine if o.failure},
                              quad.pos_ned_m[owner == k] - slots[owner == k]))
    return results


def step_us(n: int, repeats: int) -> float:
    """Median wall time (us) of one :func:`avoid` call on n vehicles on a grid 2.5 m apart, each flying at 1 m/s
    in a seeded random direction (most in conflict), after a warm-up."""
    rng = np.random.default_rng(n)
    pos = grid(n, 2.5)
    vel = np.zeros((n, 3))
    vel[:, :2] = rng.normal(size=(n, 2))
    vel /= np.linalg.norm(vel, axis=1)[:, None]
    active = np.ones(n, dtype=bool)
    for _ in range(5):
        avoid(pos, vel, vel, vel, active, SETTINGS, LATENCY_S, AGE_STEPS * DT_S)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        avoid(pos, vel, vel, vel, active, SETTINGS, LATENCY_S, AGE_STEPS * DT_S)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e6)


def crossing(n: int, seed: int) -> Scenario:
    """n vehicles given a seeded random permutation of their grid's slots (4 m apart), nominal dead time, two
    transit layers."""
    g = grid(n)
    return Scenario(g, g[np.random.default_rng(seed).permutation(n)], 1, layers=2)


def suite(quick: bool) -> dict[str, float]:
    """The figures of :data:`FIGURES` (``quick``: fewer repeats, a crossing of 16 instead of 50)."""
    r = fly([crossing(16 if quick else 50, 50)])[0]
    return {"avoid_step_us_n50": step_us(50, 20 if quick else 200),
            "avoid_step_us_n200": step_us(200, 20 if quick else 200),
            "avoid_n50_least_separation_m": r.least_m, "avoid_n50_reached": float(sum(r.reached))}
