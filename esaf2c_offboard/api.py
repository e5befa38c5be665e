"""Fly from your own Python code: connect, take off, follow a reference, hold, land.

    async with Vehicle.connect("udpin://0.0.0.0:14540") as v:
        await v.takeoff(1.5)
        await v.follow(trajectory)          # a mission.trajectory.Trajectory, NED
        await v.follow(my_reference, 20.0)  # or a function of time: t_s -> (pos_ned_m, vel_ned_mps)
        await v.hold(3.0)
        await v.land()
    print(v.result.exit_code)

Each call returns when its part of the flight is done. Underneath is the CLI's :class:`~esaf2c_offboard.flight.Flight`
(one sequencer, the same step pipeline, failsafes, signals and CSV log): ``connect`` connects and waits for a valid
position; ``takeoff`` enters OFFBOARD / GUIDED, arms and climbs; ``follow`` and ``hold`` fly a reference as a mission
is flown; ``land`` lands. Between calls the vehicle holds the last reference. Leaving the ``async with`` block lands
the vehicle if it is still flying (also when the block raised), then closes the link and the log.

A failsafe, an error or a signal ends the flight as it does in the CLI (land, hold or exit, as the config says) and
the call raises :class:`FlightAborted` with the :class:`~esaf2c_offboard.flight.FlightResult`. References are in the
vehicle's local NED frame (m, m/s; z down), not moved to where the vehicle is: start them at
:attr:`Vehicle.position_ned_m`. Decision: a reference function that raises or returns a non-finite value holds its
last good point (velocity zero) and is logged once; the flight goes on under the pipeline's failsafes.
"""

from __future__ import annotations

import asyncio
import logging
import math
import signal
import threading
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import replace
from pathlib import Path
from types import TracebackType

from esaf2c_offboard.config import AppConfig, load_config
from esaf2c_offboard.flight import Flight
from esaf2c_offboard.link import VehicleLink
from esaf2c_offboard.log import FlightLog
from esaf2c_offboard.mission.config import Waypoint
from esaf2c_offboard.mission.trajectory import Trajectory, check_feasible, load_splines
from esaf2c_offboard.report import FlightResult
from esaf2c_offboard.step import Vec3

__all__ = ["FlightAborted", "Reference", "Vehicle"]

log = logging.getLogger(__name__)

#: a reference of time (s, from the start of :meth:`Vehicle.follow`): position (NED, m) and velocity (NED, m/s)
Reference = Callable[[float], tuple[Sequence[float], Sequence[float]]]


class FlightAborted(RuntimeError):
    """The flight ended before the call's part was done (a failsafe, an error, a signal); ``result`` says how."""

    def __init__(self, result: FlightResult) -> None:
        super().__init__(result.exit_reason)
        self.result = result


def _vec(v: Sequence[float]) -> Vec3:
    x, y, z = (float(c) for c in v)
    return (x, y, z)


class _TrajectoryTrack:
    """A :class:`Trajectory` as the pipeline's track: its position, its velocity inside its time, at rest after."""

    def __init__(self, traj: Trajectory) -> None:
        self.traj, self.duration_s = traj, traj.t_end_s

    def reference(self, t_s: float) -> tuple[Vec3, Vec3]:
        tc = min(max(t_s, 0.0), self.duration_s)
        v = self.traj.vel(tc) if 0.0 <= t_s <= self.duration_s else (0.0, 0.0, 0.0)
        return _vec(self.traj.pos(tc)), _vec(v)


class _FunctionTrack:
    """The user's reference function for ``duration_s``; past it, its last point at rest (module docstring)."""

    def __init__(self, fn: Reference, duration_s: float, here_ned_m: Vec3) -> None:
        self.fn, self.duration_s = fn, duration_s
        self.last: Vec3 = here_ned_m
        self.failed = False

    def reference(self, t_s: float) -> tuple[Vec3, Vec3]:
        try:
            pos, vel = self.fn(min(max(t_s, 0.0), self.duration_s))
            p, v = _vec(pos), _vec(vel)
            if not all(math.isfinite(c) for c in (*p, *v)):
                raise ValueError(f"not finite: position {p}, velocity {v}")
        except Exception as exc:  # noqa: BLE001 - the user's code: held, logged once, never the loop's end
            if not self.failed:
                log.error("reference function at t = %.2f s: %s; holding %s", t_s, exc, self.last)
                self.failed = True
            return self.last, (0.0, 0.0, 0.0)
        self.last = p
        return p, (v if t_s <= self.duration_s else (0.0, 0.0, 0.0))


class _Hold:
    def __init__(self, here_ned_m: Vec3, duration_s: float) -> None:
        self.here, self.duration_s = here_ned_m, duration_s

    def reference(self, t_s: float) -> tuple[Vec3, Vec3]:
        return self.here, (0.0, 0.0, 0.0)


class Vehicle:
    """One vehicle flown from the user's code (module docstring); make it with :meth:`connect`.

    Decision: scipy's splines are loaded when it is made, before the loop flies
    (:func:`~.mission.trajectory.load_splines`): a program builds its trajectories between the calls, with the
    vehicle in the air, and the import then held the loop for a third of a second or more on a loaded machine (a
    PX4 SITL at 3x took the vehicle back on offboard loss); 45 MB and half a second before the flight are its price.
    """

    def __init__(self, cfg: AppConfig, link: VehicleLink, flight_log: FlightLog) -> None:
        load_splines()
        self.cfg = cfg
        self.link = link
        self.flight = Flight(cfg, link, flight_log)
        self._here: Vec3 | None = None
        self._signals = False

    @classmethod
    def connect(cls, url: str, config: AppConfig | str | Path | None = None, *, overrides: Sequence[str] = (),
                log_path: str | Path | None = None) -> Vehicle:
        """A vehicle at ``url`` (``udpin://HOST:PORT``, ``udpout://``, ``tcp://``, ``serial://``), to open with
        ``async with``. ``config``: an AppConfig, or a TOML path or None (the defaults) with ``overrides``
        (``"section.key=value"``, as ``--set``); ConfigError names a bad key. ``log_path``: the CSV, else one in
        ``log.dir`` as the CLI names it. The config's mission is not flown: the calls are the mission."""
        from esaf2c_offboard.cli import flight_log_path, make_link

        if isinstance(config, AppConfig) and overrides:
            raise ValueError("connect: overrides go with a TOML path or None, not with an AppConfig")
        cfg = config if isinstance(config, AppConfig) else load_config(config, list(overrides))
        cfg = replace(cfg, link=replace(cfg.link, url=url),
                      mission=replace(cfg.mission, kind="hover", plan="", source="config", takeoff_in_case=False,
                                      points=(Waypoint(0.0, 0.0, 1.0, 0.0),)))
        path = Path(log_path) if log_path is not None else flight_log_path(cfg)
        return cls(cfg, make_link(cfg), FlightLog(path, cfg.log.flush_s))

    @property
    def position_ned_m(self) -> Vec3 | None:
        """The newest valid position (local NED, m), None before one."""
        p = self.link.state.position
        return p.pos_ned_m if p is not None else None

    @property
    def result(self) -> FlightResult:
        """How the flight went so far (after the block: how it ended), with its report."""
        return self.flight.result()

    async def __aenter__(self) -> Vehicle:
        loop = asyncio.get_running_loop()
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, self.flight.request_stop, sig.name)
            self._signals = True
        try:
            await self.link.open()
            await self._stage(self.flight.start)
        except BaseException:
            await self._close()
            raise
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                        tb: TracebackType | None) -> None:
        try:
            if self._here is not None and not self.flight.ended:
                await self.flight.stage(self.flight.end)
        finally:
            await self._close()

    async def _close(self) -> None:
        if self._signals:
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
            self._signals = False
        await self.flight.close()
        await self.link.close()

    async def _stage(self, step: Callable[[], Awaitable[None]]) -> None:
        if not await self.flight.stage(step):
            raise FlightAborted(self.flight.result())

    async def takeoff(self, alt_m: float) -> None:
        """Arm and climb to ``alt_m`` (m above the local origin, up) over where the vehicle stands; it holds there.
        ValueError for an altitude outside (0, ``failsafe.fence_alt_max_m``]."""
        if not 0.0 < alt_m <= self.cfg.failsafe.fence_alt_max_m:
            raise ValueError(f"takeoff: altitude {alt_m!r} m outside (0, failsafe.fence_alt_max_m = "
                             f"{self.cfg.failsafe.fence_alt_max_m:g}] m")
        here = self.position_ned_m
        assert here is not None
        self.flight.set_mission(replace(self.flight.cfg.mission, points=(Waypoint(here[0], here[1], alt_m, 0.0),)))
        self._here = (here[0], here[1], -alt_m)
        await self._stage(self.flight.take_off)

    async def follow(self, reference: Trajectory | Reference, duration_s: float | None = None) -> None:
        """Fly ``reference`` to its end: a :class:`Trajectory` (its own length; refused with TrajectoryError when it
        asks more than the vehicle's limits, naming the time and the limit) or a function of time for
        ``duration_s`` s (required then). Returns when its time is up; the vehicle holds its last point."""
        self._airborne()
        if isinstance(reference, Trajectory):
            v = self.cfg.vehicle
            check_feasible(reference, v.max_vel_xy_mps, v.max_vel_up_mps, v.max_vel_down_mps, v.max_accel_mps2)
            track: _TrajectoryTrack | _FunctionTrack = _TrajectoryTrack(reference)
        else:
            if duration_s is None or not duration_s > 0.0:
                raise ValueError(f"follow: a reference function needs a positive duration_s, got {duration_s!r}")
            assert self._here is not None
            track = _FunctionTrack(reference, duration_s, self._here)
        await self._stage(lambda: self.flight.fly(track))
        self._here = track.reference(track.duration_s)[0]

    async def hold(self, duration_s: float) -> None:
        """Hold the last reference's point for ``duration_s`` s (mission time)."""
        self._airborne()
        if not duration_s >= 0.0:
            raise ValueError(f"hold: duration_s must be >= 0, got {duration_s!r}")
        assert self._here is not None
        hold = _Hold(self._here, duration_s)
        await self._stage(lambda: self.flight.fly(hold))

    async def land(self) -> None:
        """Land and wait (bounded, ``vehicle.land_timeout_s``) for touchdown and disarm; FlightAborted if not."""
        self._airborne()
        await self.flight.stage(self.flight.end)
        if not self.flight.landed:
            raise FlightAborted(self.flight.result())

    def _airborne(self) -> None:
        if self._here is None:
            raise RuntimeError("takeoff() first")
        if self.flight.ended:
            raise FlightAborted(self.flight.result())
