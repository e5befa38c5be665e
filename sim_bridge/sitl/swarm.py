"""The swarm SITL: N vehicles in one process on one batched plant, in the autopilots' multi-vehicle conventions.

PX4 (``sitl_multiple_run.sh``, ``px4 -i i``): instance i has system id 1 + i, binds 14580 + i and
streams to 14540 + i. ArduPilot (``sim_vehicle.py -I i --auto-sysid``): system id 1 + i and every
port 10 higher per instance. Vehicle i spawns at its point of the ``[swarm]`` grid; its local NED
origin is that point and its home (HOME_POSITION, GLOBAL_POSITION_INT) is there too, so a client
aligns the frames from the homes, as with real instances. Each vehicle keeps its own autopilot
(rules, modes, failsafes, reboots), link endpoints and link faults; the plant is one
:class:`QuadrotorBatch`, stepped for all at once. One wind: every vehicle sees the same gust train,
each gust reaching a vehicle when its front, travelling along the gust's horizontal direction at
``swarm.gust_front_mps``, passes the vehicle's spawn point.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Sequence
from dataclasses import replace
from typing import cast

import numpy as np

from sim_bridge.autopilot.plant import Quadrotor, QuadrotorBatch
from sim_bridge.sitl.config import HomeConfig, SitlConfig
from sim_bridge.sitl.server import Sitl, SitlSnapshot
from sim_bridge.world.environment import EnvironmentConfig, load_environment
from sim_bridge.world.params import VehicleParams, load_vehicle_params
from sim_bridge.world.wind import GustTrain, gust_shape

_EARTH_RADIUS_M = 6378137.0
#: port step per instance: PX4 +1, ArduPilot +10
PORT_STEP = {"px4": 1, "ardupilot": 10}
#: one output of every vehicle, a row each: the batch plant's (N, 3) array or the scalar plants' tuples
Rows = np.ndarray | list[tuple[float, float, float]]


def spawn_points(n: int, spacing_m: float, columns: int = 0) -> list[tuple[float, float]]:
    """(north, east) m of the N spawn points: a grid ``spacing_m`` apart, ``columns`` wide (0 = ceil(sqrt(n)))."""
    cols = columns or math.ceil(math.sqrt(n))
    return [((i // cols) * spacing_m, (i % cols) * spacing_m) for i in range(n)]


def home_at(home: HomeConfig, north_m: float, east_m: float) -> HomeConfig:
    """The home ``north_m``, ``east_m`` from ``home`` (spherical earth, as GLOBAL_POSITION_INT's)."""
    lat = home.lat_deg + math.degrees(north_m / _EARTH_RADIUS_M)
    lon = home.lon_deg + math.degrees(east_m / (_EARTH_RADIUS_M * math.cos(math.radians(home.lat_deg))))
    return replace(home, lat_deg=lat, lon_deg=lon)


def instance_config(base: SitlConfig, i: int, spawn_ne_m: tuple[float, float]) -> SitlConfig:
    """Instance ``i`` of ``base`` in its autopilot's multi-vehicle convention (ports, system id, home, seed).

    A ``local_port`` of 0 (any free port) stays 0 for every instance.
    """
    step = PORT_STEP[base.autopilot] * i
    return replace(base, system_id=1 + i, local_port=base.local_port and base.local_port + step,
                   remote_port=base.remote_port + step,
                   gcs_local_port=base.gcs_local_port and base.gcs_local_port + step,
                   gcs_remote_port=base.gcs_remote_port + step, seed=base.seed + i,
                   home=home_at(base.home, *spawn_ne_m), swarm=replace(base.swarm, vehicles=1))


class _FrontGust:
    """A gust train as seen at one point: the shared train's gusts, each delayed by when its front arrives.

    The front moves along the gust's horizontal direction at ``front_mps``; the delay is measured from the
    moment it crosses the circle of radius ``radius_m`` around the first spawn point, so it is never negative.
    """

    def __init__(self, train: GustTrain, north_m: float, east_m: float, front_mps: float, radius_m: float) -> None:
        self._train = train
        self._ne = (north_m, east_m)
        self._front_mps = front_mps
        self._radius_m = radius_m
        self._shift()

    def _shift(self) -> None:
        g = self._train
        h = math.hypot(g.peak_ned_mps[0], g.peak_ned_mps[1])
        along = (self._ne[0] * g.peak_ned_mps[0] + self._ne[1] * g.peak_ned_mps[1]) / h if h > 0.0 else 0.0
        delay = (along + self._radius_m) / self._front_mps
        self.start_s, self.end_s, self.peak_ned_mps = g.start_s + delay, g.end_s + delay, g.peak_ned_mps

    def advance(self) -> None:
        """The next gust of the train, delayed at this point."""
        self._train.advance()
        self._shift()


    def at(self, t_s: float) -> tuple[float, float, float]:
        """Gust velocity NED (m/s) at this point at ``t_s`` (non-decreasing times), as :meth:`GustTrain.at`."""
        while t_s >= self.end_s:
            self.advance()
        k = gust_shape(t_s - self.start_s, self._train.duration_s)
        return (k * self.peak_ned_mps[0], k * self.peak_ned_mps[1], k * self.peak_ned_mps[2])


def _front_gusts(env: EnvironmentConfig, seed: int, spawn_ne_m: Sequence[tuple[float, float]],
                 front_mps: float) -> list[_FrontGust]:
    radius = max(math.hypot(*p) for p in spawn_ne_m)
    return [_FrontGust(GustTrain(env.wind, seed), n, e, front_mps, radius) for n, e in spawn_ne_m]


class SwarmPlant:
    """The swarm's plant: N vehicles on the ground at their own origins, in one shared wind, stepped at once.

    ``batch`` steps one :class:`QuadrotorBatch` (numpy over the vehicles), otherwise N scalar
    :class:`Quadrotor`; both are the same equations. Which is faster depends on N: numpy's per-call
    cost makes the batch slower for small swarms (``swarm.batch_from`` picks the crossover).
    """

    def __init__(self, params: VehicleParams, env: EnvironmentConfig, seeds: Sequence[int],
                 spawn_ne_m: Sequence[tuple[float, float]], gust_front_mps: float, batch: bool) -> None:
        self.n = len(seeds)
        self.substep_s = params.substep_s
        gusts = _front_gusts(env, seeds[0], spawn_ne_m, gust_front_mps) if env.wind.gusts_enabled else None
        self.batch: QuadrotorBatch | None = None
        self.scalars: list[Quadrotor] = []
        if batch:
            b = self.batch = QuadrotorBatch(params, env, seeds)
            if gusts is not None:
                b.set_gusts(gusts)
        else:
            self.scalars = [Quadrotor(params, env, seed=s) for s in seeds]
            for q, g in zip(self.scalars, gusts or []):
                q.set_gusts(g)
        self.snapshot()

    @property
    def t_s(self) -> float:
        """Sim time, s."""
        return float(self.batch.t_s if self.batch is not None else self.scalars[0].t_s)

    def step(self, vel_sp_ned_mps: np.ndarray, dt_s: float, yaw_sp_rad: np.ndarray, motors_on: np.ndarray) -> None:
        """Advance every vehicle ``dt_s`` with its setpoint row (N, 3) NED m/s, yaw (N,) rad, motors (N,)."""
        if self.batch is not None:
            self.batch.step(vel_sp_ned_mps, dt_s, yaw_sp_rad, motors_on)
        else:
            for i, q in enumerate(self.scalars):
                q.step(vel_sp_ned_mps[i], dt_s, float(yaw_sp_rad[i]), bool(motors_on[i]))
        self.snapshot()

    def snapshot(self) -> None:
        """Read the outputs once per step for every vehicle's view (rows of (N, 3) arrays, or of tuples)."""
        b = self.batch
        if b is not None:
            self.on_ground = b.on_ground.copy()
            self.snap: dict[str, Rows] = {"pos": b.pos_ned_m, "meas": b.measured_pos_ned_m(), "vel": b.vel_ned_mps,
                                          "euler": b.euler_rad, "rates": b.rates_body_radps, "wind": b.wind_ned_mps}
            return
        qs = self.scalars
        self.on_ground = np.array([q.on_ground for q in qs])
        self.snap = {"pos": [q.pos_ned_m for q in qs], "meas": [q.measured_pos_ned_m() for q in qs],
                     "vel": [q.vel_ned_mps for q in qs], "euler": [q.euler_rad for q in qs],
                     "rates": [q.rates_body_radps for q in qs], "wind": [q.wind_ned_mps for q in qs]}


class PlantView:
    """Vehicle ``i`` of a :class:`SwarmPlant`, read as a scalar plant (what a :class:`Sitl` reads)."""

    def __init__(self, batch: SwarmPlant, i: int) -> None:
        self.batch = batch
        self.i = i

    @property
    def t_s(self) -> float:
        """Sim time, s."""
        return self.batch.t_s

    @property
    def on_ground(self) -> bool:
        """Resting on the ground."""
        return bool(self.batch.on_ground[self.i])

    def measured_pos_ned_m(self) -> np.ndarray | tuple[float, float, float]:
        """Position with the measurement noise, NED m."""
        return self.batch.snap["meas"][self.i]

    def __getattr__(self, name: str) -> np.ndarray | tuple[float, float, float]:
        keys = {"pos_ned_m": "pos", "vel_ned_mps": "vel", "euler_rad": "euler", "rates_body_radps": "rates",
                "wind_ned_mps": "wind"}
        if name not in keys:
            raise AttributeError(name)
        return self.batch.snap[keys[name]][self.i]


class SwarmSitl(Sitl):
    """N SITL vehicles (one :class:`Sitl` each: autopilot, endpoints, faults) over one :class:`SwarmPlant`.

    ``run``, ``advance`` and ``set_speed`` are the single vehicle's: one sim clock for all. ``config`` is
    the base; ``vehicles[i].config`` is instance i's (:func:`instance_config`).
    """

    def __init__(self, config: SitlConfig, configs: Sequence[SitlConfig] | None = None) -> None:
        n = config.swarm.vehicles
        self.spawn_ne_m = spawn_points(n, config.swarm.spacing_m, config.swarm.columns)
        configs = list(configs) if configs is not None else [
            instance_config(config, i, p) for i, p in enumerate(self.spawn_ne_m)]
        if len(configs) != n:
            raise ValueError(f"{len(configs)} vehicle configs for swarm.vehicles = {n}")
        params = (config.vehicle if isinstance(config.vehicle, VehicleParams)
                  else load_vehicle_params(config.vehicle or None))
        env = (config.environment if isinstance(config.environment, EnvironmentConfig)
               else load_environment(config.environment or None))
        self.batch = SwarmPlant(params, env, [c.seed for c in configs], self.spawn_ne_m, config.swarm.gust_front_mps,
                                batch=n >= config.swarm.batch_from)
        # a view reads as the Quadrotor a Sitl reads (it is never stepped: this class steps the batch)
        self.vehicles = [Sitl(replace(c, vehicle=params, environment=env), cast(Quadrotor, PlantView(self.batch, i)))
                         for i, c in enumerate(configs)]
        self.config = config
        self.counters = self.vehicles[0].counters
        self.t_s = self.batch.t_s
        self._speed = self._free_speed = float(config.speed)
        self._rebase = True
        self._yaw_sp = np.zeros(n)
        self.pace_wake = asyncio.Event()
        for v in self.vehicles:
            v.pace_wake = self.pace_wake

    async def open(self) -> None:
        """Bind every vehicle's sockets."""
        for v in self.vehicles:
            await v.open()

    @property
    def local_ports(self) -> list[int]:
        """Each vehicle's offboard port, vehicle 0 first."""
        return [v.local_ports[0] for v in self.vehicles]

    def close(self) -> None:
        """Close every vehicle's sockets."""
        for v in self.vehicles:
            v.close()

    def all_counters(self) -> dict[str, int]:
        """The counters summed over the vehicles."""
        total: dict[str, int] = {}
        for v in self.vehicles:
            for k, c in v.all_counters().items():
                total[k] = total.get(k, 0) + c
        return total

    def pace_pending(self) -> bool:
        """True while any vehicle's app has not answered its last position (``pace = "app"``)."""
        return any(v.pace_pending() for v in self.vehicles)

    def pace_last_answer_s(self) -> float:
        """Loop time (wall s) of the newest answer on any vehicle to a position the sim waited for."""
        return max(v.pace_last_answer_s() for v in self.vehicles)

    def pace_give_up(self) -> None:
        """The apps that did not answer in time: their vehicles run on by the wall clock until their next setpoint."""
        for v in self.vehicles:
            if v.pace_pending():
                v.pace_give_up()

    def state(self, i: int = 0) -> SitlSnapshot:
        """Vehicle ``i`` now (its local NED frame)."""
        return self.vehicles[i].state()

    def step(self) -> None:
        """One control step of every vehicle: due datagrams and autopilot each, the batch plant in pieces up to
        the next stream due on any vehicle, then each vehicle's due streams (see :meth:`Sitl.step`)."""
        cmd = np.zeros((len(self.vehicles), 3))
        on = np.zeros(len(self.vehicles), dtype=bool)
        for i, v in enumerate(self.vehicles):
            v.release_due()
            act = v.vehicle.step(v.t_s, v.sample)
            v.flush_statustext()
            cmd[i] = act.vel_sp_ned_mps
            on[i] = act.motors_on
            if act.yaw_sp_rad is not None:
                self._yaw_sp[i] = act.yaw_sp_rad
        b = self.batch
        h = b.substep_s
        t_end = self.t_s + self.config.control_dt_s
        while self.t_s < t_end - 0.5 * h:
            due = min((t for v in self.vehicles for ep in v.endpoints for mid, t in ep.next_t.items()
                       if ep.intervals[mid] > 0.0), default=t_end)
            piece = max(1, round((min(max(due, self.t_s), t_end) - self.t_s) / h)) * h
            b.step(cmd, piece, self._yaw_sp, on)
            self.t_s = b.t_s
            for v in self.vehicles:
                v.t_s = self.t_s
                v.sample = v.read_plant()
                v.send_due_streams()
