"""Swarm figures for ``esaf2c-study bench``: how many vehicles one app process holds at 100 Hz, and its latency.

The app (``esaf2c_offboard.swarm``: a pymavlink link, a flight and three ESAF2C axes per vehicle)
flies a hover with N vehicles of a swarm SITL running in a child process (``esaf2c-sitl --vehicles
N``, real time, LOCAL_POSITION_NED at 100 Hz), loop on each vehicle's clock at 100 Hz.

- ``swarm_vehicles_100hz``: the largest N of :data:`SIZES` at which every vehicle exits ok with under
  1 % missed deadlines and at least 99 control steps per wall second (so a SITL that fell behind real time
  does not pass for a held loop); the search stops at the first N that fails (target >= 100).
- ``swarm_vehicles_100hz_processes``: the same ladder with ``swarm.processes = 0`` (the app in one process per
  core, :mod:`esaf2c_offboard.swarm.processes`; the SITL child stays one process on the same cores).
- ``swarm_latency_p99_us``: the p99 over all vehicles of LOCAL_POSITION_NED received to setpoint sent, N = 50
  (target <= 3000): the median of :data:`LATENCY_RUNS` flights' p99s. Decision: one 12 s flight's p99 rests on
  its worst 600 steps, and back-to-back flights of the same code here gave 3.5 to 5.6 ms (once 10 ms, a stall
  of the shared machine); the median of three is the figure of the code, not of one stall.
- ``swarm_echo_p50_us`` / ``_p99_us`` and ``swarm_burst_p50_us`` / ``_p99_us``: the floor under the latency at
  N = 50 (:func:`echo_floor_us`): the same links and SITL, each position answered with a zero setpoint at once,
  or once the whole burst of positions has come, with nothing computed.
- ``swarm_step_cpu_us``: CPU time of the app's process per control step of one vehicle while every vehicle
  flies the mission (receive and parse everything the vehicles stream, the checks, the batch step, the guard,
  send, log), at N = 50: 1e4 / this bounds the vehicles one free core holds at 100 Hz, whatever the load of
  the machine. ``swarm_batch_size``: the mean number of vehicles per batch step then.
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import json
import logging
import math
import os
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import replace
from typing import TYPE_CHECKING, Any

from esaf2c_offboard import eventloop

if TYPE_CHECKING:
    from esaf2c_offboard.config import AppConfig

FIGURES = ("swarm_vehicles_100hz", "swarm_vehicles_100hz_processes", "swarm_latency_p99_us", "swarm_step_cpu_us",
           "swarm_batch_size", "swarm_echo_p50_us", "swarm_echo_p99_us", "swarm_burst_p50_us", "swarm_burst_p99_us")
SIZES = (10, 25, 50, 100, 200)
LATENCY_N = 50
#: flights at N = LATENCY_N whose p99 latencies' median is ``swarm_latency_p99_us``
LATENCY_RUNS = 3
log = logging.getLogger(__name__)


@contextmanager
def swarm_sitl(n: int, hold_s: float, overrides: Sequence[str] = ()) -> Iterator[AppConfig]:
    """A swarm SITL of ``n`` vehicles in a child process (real time, LOCAL_POSITION_NED at 100 Hz) while the block
    runs; yields the app config that flies it (``hold_s`` of hover, vehicle clock at 100 Hz, no log; then
    ``overrides``, ``KEY=VALUE`` as ``--set``)."""
    from esaf2c_offboard.cli import free_udp_ports
    from esaf2c_offboard.config import load_config

    base = free_udp_ports(n)
    cfg = load_config(None, [
        f'link.url="udpin://127.0.0.1:{base}"', "loop.rate_hz=100.0", 'loop.clock="vehicle"', 'log.dir=""',
        f"mission.points=[{{x_m=0.3, y_m=0.2, alt_m=1.0, hold_s={hold_s}}}]", "link.connect_timeout_s=30.0",
        "failsafe.position_max_age_s=1.0", "swarm.home_timeout_s=30.0", "failsafe.fence_north_m=[-100.0, 100.0]",
        "failsafe.fence_east_m=[-100.0, 100.0]", *overrides])
    cmd = [sys.executable, "-m", "sim_bridge.sitl", "--vehicles", str(n), "--speed", "1", "--port", str(base),
           "--local-port", "0", "--rate", "local_position_ned=100"]
    child = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        yield cfg
    finally:
        child.terminate()
        try:
            child.wait(10.0)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


def echo_floor_us(n: int, hold_s: float, modes: Sequence[str] = ("echo", "burst")) -> dict[str, float]:
    """The floor under ``swarm_latency_p99_us``: the app's links to ``n`` vehicles of a swarm SITL child, each
    position answered with a zero setpoint and nothing computed, for ``hold_s`` wall s; p50 / p99 of position
    received to setpoint sent (us), answering each at once (``echo_*``) and answering a burst once every vehicle's
    position of it has come (``burst_*``: what a batch step waits for before it computes anything); ``modes``: which
    of the two."""
    from esaf2c_offboard.cli import make_link
    from esaf2c_offboard.metrics import LogHistogram
    from esaf2c_offboard.swarm.run import swarm_urls

    async def measure(cfg: AppConfig, batched: bool) -> LogHistogram:
        links = [make_link(replace(cfg, link=replace(cfg.link, url=u))) for u in swarm_urls(cfg, n)]
        hist, pending = LogHistogram(), dict[int, int]()
        try:
            await asyncio.gather(*(link.connect(cfg.link.connect_timeout_s) for link in links))

            def arrived(i: int) -> None:
                while (pos := links[i].state.pop_position()) is not None:   # the newest (those of the connect
                    pending[i] = pos.rx_ns                                    # were never read)
                if batched and len(pending) < n:
                    return
                for k, rx_ns in pending.items():
                    links[k].send_velocity_ned((0.0, 0.0, 0.0))
                    hist.add((time.perf_counter_ns() - rx_ns) / 1e3)
                pending.clear()

            for i, link in enumerate(links):
                link.state.on_position = functools.partial(arrived, i)
            await asyncio.sleep(hold_s)
        finally:
            await asyncio.gather(*(link.close() for link in links))
        return hist

    out: dict[str, float] = {}
    for name, batched in (("echo", False), ("burst", True)):
        if name not in modes:
            continue
        with swarm_sitl(n, hold_s) as cfg:
            hist = eventloop.run(measure(cfg, batched), eventloop.for_vehicles(cfg.loop.event_loop, n))
        for q in (50, 99):
            value = hist.percentile(q)
            out[f"{name}_p{q}_us"] = math.nan if value is None else value
    return out


def fly_swarm_once(n: int, hold_s: float, overrides: Sequence[str] = ()) -> dict[str, Any]:
    """Fly ``n`` vehicles against a swarm SITL child for ``hold_s`` of hover (config ``overrides`` as
    :func:`swarm_sitl`); the swarm summary plus wall rates. With ``swarm.processes`` other than 1 among the
    overrides, the app's processes fly it (:func:`~esaf2c_offboard.swarm.processes.fly_processes`): no steady CPU
    figures then, and ``sitl_cpu_share`` counts the app's child processes too."""
    from esaf2c_offboard.cli import make_link
    from esaf2c_offboard.swarm.run import fly_swarm, swarm_urls

    steady: dict[str, float] = {}

    async def measure(sw: Any) -> None:
        """CPU time and steps from when every vehicle flies the mission to when the first stops."""
        from esaf2c_offboard.phases import Phase

        while not all(f.flight.phase == Phase.CONTROL for f in sw.flights):
            await asyncio.sleep(0.01)
        t0, v0, b0 = time.process_time(), sw.vehicle_steps, sw.batch_steps
        while all(f.flight.phase == Phase.CONTROL for f in sw.flights):
            await asyncio.sleep(0.01)
        steps = sw.vehicle_steps - v0
        steady.update(cpu_us=1e6 * (time.process_time() - t0) / max(steps, 1),
                      batch=steps / max(sw.batch_steps - b0, 1))

    cpu0, wall0 = time.process_time(), time.monotonic()
    child0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    with swarm_sitl(n, hold_s, overrides) as cfg:
        if cfg.swarm.processes != 1:
            from esaf2c_offboard.swarm.processes import fly_processes

            flight = fly_processes(cfg, swarm_urls(cfg, n), make_link, processes=cfg.swarm.processes)
        else:
            flight = fly_swarm(cfg, swarm_urls(cfg, n), make_link, scenario=measure)
        result = eventloop.run(flight, eventloop.for_vehicles(cfg.loop.event_loop, n))
    s = result.summary
    s["cpu_s"] = time.process_time() - cpu0
    used = resource.getrusage(resource.RUSAGE_CHILDREN)
    s["sitl_cpu_share"] = (used.ru_utime + used.ru_stime - child0.ru_utime - child0.ru_stime) / (
        time.monotonic() - wall0)
    s["steady"] = steady
    s["wall_rate_hz"] = [v["wall_rate_hz"] or 0.0 for v in s["vehicles"]]
    return s


def held(s: dict[str, Any]) -> bool:
    """Every vehicle exited ok, missed under 1 % of its deadlines and stepped at least 99 times per wall second."""
    return all(v["exit"] == "ok" and v["steps"] > 0 and v["missed_deadlines"] / v["steps"] < 0.01 and w >= 99.0
               for v, w in zip(s["vehicles"], s["wall_rate_hz"]))


def vehicles_held(hold_s: float, overrides: Sequence[str] = (),
                  at_latency_n: list[dict[str, Any]] | None = None) -> int:
    """The largest N of :data:`SIZES` whose flight :func:`held` (the ladder stops at the first that fails; 0: none);
    the flight at N = LATENCY_N is appended to ``at_latency_n``."""
    best = 0
    for n in SIZES:
        t0 = time.monotonic()
        s = fly_swarm_once(n, hold_s, overrides)
        worst = max((v["missed_deadlines"] / max(v["steps"], 1) for v in s["vehicles"]), default=1.0)
        log.info("swarm of %d (%s): exit %s, worst missed %.2f %%, least wall rate %.1f Hz, p99 %s us (%.0f s)", n,
                 " ".join(overrides) or "one process", s["exit"], 100 * worst, min(s["wall_rate_hz"], default=0.0),
                 s["latency_us"]["p99"], time.monotonic() - t0)
        if n == LATENCY_N and at_latency_n is not None:
            at_latency_n.append(s)
        if not held(s):
            break
        best = n
    return best


def suite(quick: bool) -> dict[str, float]:
    """The swarm figures (see the module docstring)."""
    hold_s = 4.0 if quick else 10.0
    out: dict[str, float] = {}
    at_latency_n: list[dict[str, Any]] = []
    out["swarm_vehicles_100hz"] = float(vehicles_held(hold_s, at_latency_n=at_latency_n))
    out["swarm_vehicles_100hz_processes"] = float(vehicles_held(hold_s, ["swarm.processes=0"]))
    while len(at_latency_n) < LATENCY_RUNS:
        at_latency_n.append(fly_swarm_once(LATENCY_N, hold_s))
    _at_latency_n(at_latency_n, out)
    out.update({f"swarm_{k}": v for k, v in echo_floor_us(LATENCY_N, hold_s).items()})
    return out


def _at_latency_n(runs: list[dict[str, Any]], out: dict[str, float]) -> None:
    """The figures of the flights at N = LATENCY_N: the median of their p99 latencies, the first one's CPU."""
    p99s = [s["latency_us"]["p99"] for s in runs if s["latency_us"]["p99"] is not None]
    log.info("swarm of %d: p99 latencies %s us", LATENCY_N, ", ".join(f"{p:.0f}" for p in p99s))
    if p99s:
        out["swarm_latency_p99_us"] = float(statistics.median(p99s))
    if runs[0]["steady"]:
        out["swarm_step_cpu_us"] = runs[0]["steady"]["cpu_us"]
        out["swarm_batch_size"] = runs[0]["steady"]["batch"]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m sim_bridge.bench.swarm [--vehicles N] [--hold S] [--set KEY=VALUE ...]``: one flight of the
    bench's hover (an A / B of one setting, e.g. ``--set loop.event_loop='"uvloop"'``); prints its figures."""
    parser = argparse.ArgumentParser(prog="python -m sim_bridge.bench.swarm", description=main.__doc__)
    parser.add_argument("--vehicles", type=int, default=LATENCY_N)
    parser.add_argument("--hold", type=float, default=8.0, help="hover, s")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="an app config override")
    parser.add_argument("--ladder", action="store_true",
                        help="the ladder of swarm_vehicles_100hz instead (with the --set overrides, e.g. "
                             "swarm.processes=0): prints the largest N held")
    args = parser.parse_args(argv)
    if args.ladder:
        print(json.dumps({"vehicles_100hz": vehicles_held(args.hold, args.set), "overrides": args.set}))
        return 0
    s = fly_swarm_once(args.vehicles, args.hold, args.set)
    vehicles = s["vehicles"]
    print(json.dumps({"exit": s["exit"], "latency_us": s["latency_us"], "step_cpu_us": s["steady"].get("cpu_us"),
                      "missed_deadlines_max": max(v["missed_deadlines"] for v in vehicles),
                      "least_wall_rate_hz": min(s["wall_rate_hz"]), "sitl_cpu_share": s["sitl_cpu_share"]}))
    return 0


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    sys.exit(main())
