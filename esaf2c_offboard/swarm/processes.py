"""Fly a swarm from several processes (``swarm.processes``, ``--processes K``): past what one core holds at 100 Hz.

The vehicles split into K contiguous groups (:func:`process_groups`); each group is flown by its own OS process
(``multiprocessing``'s spawn context: a fork after an asyncio loop exists copies a running loop) running the swarm
of one process (:func:`~esaf2c_offboard.swarm.run.fly_swarm`: its links, flights and one batched control path over
its own vehicles only), each vehicle keeping its index in the whole swarm. They share a picture of every vehicle
(:class:`~esaf2c_offboard.swarm.board.SwarmBoard`, shared memory): the frame is fixed from every home on it, and the
avoidance and the separation guard see every vehicle of the swarm. The parent only starts, watches and merges:

- a vehicle's failsafe under ``swarm.on_vehicle_failsafe = "land_all"`` lands the vehicles of every process (the
  board's flag, polled by each process's swarm clock);
- Ctrl-C / SIGTERM to the parent is forwarded to every child and written on the board (each lands its vehicles,
  as one process does; the two count once). Decisions: the signal forwarded is the one received, so each
  vehicle's exit names it (``signal:SIGINT``) as in one process; the children run in their own sessions, so a
  terminal's Ctrl-C reaches them once, through the parent;
- a child that ends without a result loses its vehicles: the parent marks them gone on the board and lands the
  others (land-all, ``process_lost``), and the swarm exits 1 naming those vehicles and the process;
- every wait is bounded: a child's start by ``swarm.process_start_s``, the results by the flight's own bounds
  plus ``swarm.process_margin_s`` (:func:`results_bound_s`); past it a child is stopped, then killed.

The children send their results as plain data (:class:`ShardOutcome`); the parent merges them into one
:class:`~esaf2c_offboard.report.SwarmReport` (:func:`~esaf2c_offboard.swarm.run.swarm_report`), the same summary
as one process's.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import logging
import math
import multiprocessing
import os
import signal
import time
from collections.abc import Callable, Coroutine, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

from esaf2c_offboard import eventloop
from esaf2c_offboard.config import AppConfig
from esaf2c_offboard.link import VehicleLink
from esaf2c_offboard.metrics import LogHistogram
from esaf2c_offboard.mission import Mission
from esaf2c_offboard.report import FlightReport, FlightResult, SwarmPlace
from esaf2c_offboard.swarm.board import SwarmBoard
from esaf2c_offboard.swarm.fleet import Swarm
from esaf2c_offboard.swarm.formation import formation_slots
from esaf2c_offboard.swarm.run import SwarmResult, SwarmTally, check_swarm_config, fly_swarm, swarm_report

log = logging.getLogger(__name__)
#: the land-all label of a lost process (the others' exit: ``swarm:process_lost@<its first vehicle>``)
LOST = "process_lost"
#: wall s a child has to end after SIGKILL (and, on top of ``vehicle.land_timeout_s``, after SIGTERM), at the end
STOP_WAIT_S = 10.0


def process_count(processes: int, n: int) -> int:
    """The processes that fly ``n`` vehicles for ``swarm.processes`` (0: one per core, ``os.cpu_count()``), at most
    one per vehicle."""
    k = processes or os.cpu_count() or 1
    return max(1, min(k, n))


def process_groups(n: int, k: int) -> list[range]:
    """``n`` vehicles in ``k`` contiguous groups, in order, their sizes differing by at most one (the first
    ``n % k`` one larger)."""
    size, extra = divmod(n, k)
    groups, first = [], 0
    for j in range(k):
        m = size + (1 if j < extra else 0)
        groups.append(range(first, first + m))
        first += m
    return groups


def results_bound_s(cfg: AppConfig, n: int) -> float:
    """The longest a child's flight may take, wall s (at real time, the slowest a vehicle's clock runs): the sum of
    the flight's own bounds (connect, homes, position, arming, take-off, landing, the stagger of ``n`` vehicles, a
    mode's return or a reboot's wait), the mission, a transit across the geofence's diagonal and its layers, the
    guard's ``swarm.max_hold_s``, and ``swarm.process_margin_s``. Decision: a mission the parent cannot time (one
    downloaded from the vehicle) counts as an hour."""
    v, s, f = cfg.vehicle, cfg.swarm, cfg.failsafe
    waits = (cfg.link.connect_timeout_s + s.home_timeout_s + v.position_timeout_s + v.ready_timeout_s + v.prestream_s
             + v.takeoff_timeout_s + v.land_timeout_s + 2.0 * (n - 1) * s.stagger_s
             + max(f.mode_return_wait_s, f.restart_wait_s))
    try:
        mission_s = Mission(cfg.mission, (0.0, 0.0, 0.0)).duration_s
    except ValueError:
        mission_s = 3600.0
    diagonal = math.hypot(f.fence_north_m[1] - f.fence_north_m[0], f.fence_east_m[1] - f.fence_east_m[0])
    climb = min(s.transit_speed_mps, v.max_vel_up_mps, v.max_vel_down_mps)
    transit = diagonal / s.transit_speed_mps + 2.0 * s.transit_layers * s.transit_layer_m / climb + s.max_hold_s
    return waits + mission_s + transit + s.process_margin_s


@dataclass
class ShardOutcome:
    """What a child process sends the parent at its end (plain data): its vehicles' results (in order), its swarm's
    tally, its vehicles' homes in the common frame (NED m), or the error that ended it."""

    results: list[FlightResult] = field(default_factory=list)
    tally: SwarmTally | None = None
    offsets_ned_m: list[tuple[float, float, float]] = field(default_factory=list)
    error: str | None = None


@dataclass
class Shard:
    """One child process of the parent: its vehicles (indices in the whole swarm), the process and its pipe."""

    number: int
    vehicles: range
    process: multiprocessing.process.BaseProcess
    conn: Connection
    started: bool = False
    outcome: ShardOutcome | None = None
    lost: str | None = None

    @property
    def pending(self) -> bool:
        return self.outcome is None and self.lost is None


def _shard_main(conn: Connection, cfg: AppConfig, urls: list[str], make_link: Callable[[AppConfig], VehicleLink],
                first: int, total: int, board_name: str, lock: Any, log_dir: str | None, stamp: str,
                keep_samples: bool, level: int) -> None:
    """A child process: fly vehicles ``first`` .. of ``urls`` as the swarm of one process on the board
    ``board_name``; send ("started",) once its links are open, then ("outcome", :class:`ShardOutcome`)."""
    os.setsid()   # a terminal's Ctrl-C reaches the parent alone, which forwards it once
    for sig in (signal.SIGINT, signal.SIGTERM):   # until the swarm's own handlers: its clock reads the board's stop
        signal.signal(sig, signal.SIG_IGN)
    logging.basicConfig(level=level, format=f"%(asctime)s %(levelname)s %(name)s[{first}]: %(message)s",
                        datefmt="%H:%M:%S")
    board = SwarmBoard.attach(board_name, total, lock)

    async def started(swarm: Swarm) -> None:
        conn.send(("started",))
        lost = asyncio.Event()
        loop = asyncio.get_running_loop()
        loop.add_reader(conn.fileno(), lost.set)   # the parent writes nothing: readable = its end closed
        try:
            await lost.wait()
        finally:
            loop.remove_reader(conn.fileno())
        log.error("the parent process is gone: landing")
        swarm.request_stop("parent_lost")

    outcome = ShardOutcome()
    try:
        result = eventloop.run(fly_swarm(cfg, urls, make_link, log_dir, scenario=started, keep_samples=keep_samples,
                                         first=first, total=total, board=board, stamp=stamp),
                               eventloop.for_vehicles(cfg.loop.event_loop, total))
        outcome = ShardOutcome(result.results, result.tally, result.offsets_ned_m)
    except (OSError, ValueError, RuntimeError) as exc:
        outcome = ShardOutcome(error=f"{type(exc).__name__}: {exc}")
    finally:
        board.close()
    conn.send(("outcome", outcome))
    conn.close()


async def fly_processes(cfg: AppConfig, urls: Sequence[str], make_link: Callable[[AppConfig], VehicleLink],
                        log_dir: str | None = None, processes: int = 0, keep_samples: bool = False,
                        scenario: Callable[[list[Shard]], Coroutine[Any, Any, None]] | None = None) -> SwarmResult:
    """Fly the vehicles at ``urls`` from ``processes`` child processes (0: one per core; see the module docstring)
    and merge their results into one summary. ``make_link`` must be picklable (a module's function).
    ``scenario(shards)`` runs alongside once every child has opened its links (tests); cancelled at the end."""
    check_swarm_config(cfg)
    n = len(urls)
    formation_slots(cfg.swarm, n)   # a ValueError here, as one process's swarm raises it, not in every child
    groups = process_groups(n, process_count(processes, n))
    ctx = multiprocessing.get_context("spawn")
    lock = ctx.Lock()
    board = SwarmBoard.create(n, lock)
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%d-%H%M%S")
    shards: list[Shard] = []
    loop = asyncio.get_running_loop()

    def forward(sig: signal.Signals) -> None:
        log.warning("%s: every process lands its vehicles", sig.name)
        board.request_stop(sig.name)
        for s in shards:
            if s.process.is_alive() and s.process.pid is not None:
                os.kill(s.process.pid, sig)

    side: asyncio.Task[None] | None = None
    try:
        for k, g in enumerate(groups):
            parent_end, child_end = ctx.Pipe()
            p = ctx.Process(target=_shard_main, name=f"esaf2c-swarm-{k}", daemon=False,
                            args=(child_end, cfg, [urls[i] for i in g], make_link, g.start, n, board.name, lock,
                                  log_dir, stamp, keep_samples, logging.getLogger().getEffectiveLevel()))
            p.start()
            child_end.close()
            shards.append(Shard(k, g, p, parent_end))
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, forward, sig)
        log.info("swarm of %d vehicles in %d processes: %s", n, len(shards),
                 ", ".join(f"{g.start}-{g.stop - 1}" for g in groups))
        await _watch(shards, board, time.monotonic() + cfg.swarm.process_start_s, started_only=True)
        if scenario is not None and all(s.started for s in shards):
            side = asyncio.create_task(scenario(shards))
        await _watch(shards, board, time.monotonic() + results_bound_s(cfg, n), started_only=False)
        if side is not None and side.done() and not side.cancelled() and side.exception() is not None:
            raise side.exception()  # type: ignore[misc]
    finally:
        if side is not None:
            side.cancel()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        await _stop_all(shards, cfg.vehicle.land_timeout_s + STOP_WAIT_S)
        board_land = board.land_all()
        board.close()
    return _merge(cfg, urls, shards, board_land)


async def _watch(shards: list[Shard], board: SwarmBoard, deadline: float, started_only: bool) -> None:
    """Read the children's messages until each has ``started`` (or every pending one has its outcome), or
    ``deadline`` (monotonic s): a child that ends without its outcome, or misses the deadline, is lost."""
    loop = asyncio.get_running_loop()

    def waiting() -> list[Shard]:
        return [s for s in shards if s.pending and not (started_only and s.started)]

    while (left := waiting()) and time.monotonic() < deadline:
        ready = asyncio.Event()
        fds = [fd for s in left for fd in (s.conn.fileno(), s.process.sentinel)]
        for fd in fds:
            loop.add_reader(fd, ready.set)
        try:
            await asyncio.wait_for(ready.wait(), max(deadline - time.monotonic(), 0.0))
        except TimeoutError:
            pass
        finally:
            for fd in fds:
                loop.remove_reader(fd)
        for s in left:
            _read(s, board)
    for s in waiting():
        what = "start" if started_only and not s.started else "end"
        _lose(s, board, f"did not {what} within its bound")


def _read(s: Shard, board: SwarmBoard) -> None:
    """Take a child's messages; a child that exited without its outcome is lost."""
    try:
        while s.pending and s.conn.poll():
            msg = s.conn.recv()
            if msg[0] == "started":
                s.started = True
            elif msg[0] == "outcome":
                s.outcome = msg[1]
                if s.outcome is not None and s.outcome.error is not None:
                    _lose(s, board, s.outcome.error)
    except (EOFError, OSError):
        pass
    if s.pending and s.process.exitcode is not None:
        _lose(s, board, f"exited with code {s.process.exitcode} without a result")


def _lose(s: Shard, board: SwarmBoard, why: str) -> None:
    """Child ``s`` is lost: the others land and, once it is no longer running (its rows have no other writer), its
    vehicles are gone on the board (the frame no longer waits for them)."""
    s.lost = f"process {s.number} (vehicles {s.vehicles.start}-{s.vehicles.stop - 1}) lost: {why}"
    log.error("%s: landing the others", s.lost)
    board.claim_land_all(s.vehicles.start, LOST)
    if s.process.is_alive():   # one that missed its bound: it lands its own vehicles, if it still can
        s.process.terminate()
        return
    for i in s.vehicles:
        board.write_home(i, None, gone=True)


async def _stop_all(shards: list[Shard], land_wait_s: float) -> None:
    """Every child ended: those still running get SIGTERM (they land; ``land_wait_s`` wall s for it), then SIGKILL,
    each wait bounded."""
    for s in shards:
        if s.process.is_alive():
            s.process.terminate()
    for sig_wait in (land_wait_s, STOP_WAIT_S):
        end = time.monotonic() + sig_wait
        while any(s.process.is_alive() for s in shards) and time.monotonic() < end:
            await asyncio.sleep(0.05)
        for s in shards:
            if s.process.is_alive():
                s.process.kill()
    for s in shards:
        s.process.join(STOP_WAIT_S)
        s.conn.close()


def _lost_result(cfg: AppConfig, vehicle: int, url: str, why: str) -> FlightResult:
    """The result of a vehicle whose process was lost: exit 1, not known to have landed, no figures."""
    axes: dict[str, float | None] = {"x": None, "y": None, "z": None}
    report = FlightReport(controller=cfg.controller.name, autopilot="unknown", rmse_m=axes, rmse_settled_m=axes,
                          t_r_s=axes, t_s_s=axes, loop_rate_hz=None, loop_rate_target_hz=cfg.loop.rate_hz,
                          wall_rate_hz=None, missed_deadlines=0, steps=0, latency_us={"p50": None, "p99": None},
                          counters={}, failsafe=None, landed=False, exit=why, mission_time_s=0.0, takeoff={},
                          swarm=SwarmPlace(vehicle, 0, 0, url=url))
    return FlightResult(1, why, None, False, report, [], LogHistogram())


def _merge(cfg: AppConfig, urls: Sequence[str], shards: list[Shard], board_land: tuple[int, str] | None) -> SwarmResult:
    """One :class:`SwarmResult` of every child's: each vehicle's result in the swarm's order (a lost process's
    vehicles failed, named with it), the tallies merged (:func:`~esaf2c_offboard.swarm.run.swarm_report`)."""
    results: list[FlightResult] = []
    tallies: list[SwarmTally] = []
    offsets: list[tuple[float, float, float]] = []
    for s in shards:
        out = s.outcome
        if s.lost is None and out is not None and out.tally is not None and len(out.results) == len(s.vehicles):
            results += out.results
            tallies.append(out.tally)
            offsets += out.offsets_ned_m
        else:
            why = s.lost or f"process {s.number}: no result"
            results += [_lost_result(cfg, i, urls[i], why) for i in s.vehicles]
            offsets += [(0.0, 0.0, 0.0)] * len(s.vehicles)
    landing_all = f"vehicle {board_land[0]}: {board_land[1]}" if board_land is not None else None
    report = swarm_report(tallies, results, cfg.swarm, landing_all)
    return SwarmResult(0 if report.exit == "ok" else 1, report, results, offsets, None)

