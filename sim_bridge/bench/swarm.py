"""Swarm figures for ``esaf2c-study bench``: how many vehicles one app process holds at 100 Hz, and its latency.

The app (``esaf2c_offboard.swarm``: a pymavlink link, a flight and three ESAF2C axes per vehicle)
flies a hover with N vehicles of a swarm SITL running in a child process (``esaf2c-sitl --vehicles
N``, real time, LOCAL_POSITION_NED at 100 Hz), loop on each vehicle's clock at 100 Hz.

- ``swarm_vehicles_100hz``: the largest N of :data:`SIZES` at which every vehicle exits ok with under
  1 % missed deadlines and at least 99 control steps per wall second (so a SITL that fell behind real time
  does not pass for a held loop); the search stops at the first N that fails (target >= 100).
- ``swarm_latency_p99_us``: the p99 over all vehicles of LOCAL_POSITION_NED received to setpoint sent, N = 50
  (target <= 3000): the median of :data:`LATENCY_RUNS` flights' p99s. Decision: one 12 s flight's p99 rests on
  its worst 600 steps, and back-to-back flights of the same code here gave 3.5 to 5.6 ms (once 10 ms, a stall
  of the shared machine); the median of three is the figure of the code, not of one stall.
- ``swarm_step_cpu_us``: CPU time of the app's process per control step of one vehicle while every vehicle
  flies the mission (receive and parse everything the vehicles stream, the checks, the batch step, the guard,
  send, log), at N = 50: 1e4 / this bounds the vehicles one free core holds at 100 Hz, whatever the load of
  the machine. ``swarm_batch_size``: the mean number of vehicles per batch step then.
"""

from __future__ import annotations

import asyncio
import logging
import os
import resource
import statistics
import subprocess
import sys
import time
from typing import Any

from esaf2c_offboard import eventloop

FIGURES = ("swarm_vehicles_100hz", "swarm_latency_p99_us", "swarm_step_cpu_us", "swarm_batch_size")
SIZES = (10, 25, 50, 100, 200)
LATENCY_N = 50
#: flights at N = LATENCY_N whose p99 latencies' median is ``swarm_latency_p99_us``
LATENCY_RUNS = 3
log = logging.getLogger(__name__)


def fly_swarm_once(n: int, hold_s: float) -> dict[str, Any]:
    """Fly ``n`` vehicles against a swarm SITL child for ``hold_s`` of hover; the swarm summary plus wall rates."""
    from esaf2c_offboard.cli import free_udp_ports, make_link
    from esaf2c_offboard.config import load_config
    from esaf2c_offboard.swarm.run import fly_swarm, swarm_urls

    base = free_udp_ports(n)
    cfg = load_config(None, [
        f'link.url="udpin://127.0.0.1:{base}"', "loop.rate_hz=100.0", 'loop.clock="vehicle"', 'log.dir=""',
        f"mission.points=[{{x_m=0.3, y_m=0.2, alt_m=1.0, hold_s={hold_s}}}]", "link.connect_timeout_s=30.0",
        "failsafe.position_max_age_s=1.0", "swarm.home_timeout_s=30.0", "failsafe.fence_north_m=[-100.0, 100.0]",
        "failsafe.fence_east_m=[-100.0, 100.0]"])
    cmd = [sys.executable, "-m", "sim_bridge.sitl", "--vehicles", str(n), "--speed", "1", "--port", str(base),
           "--local-port", "0", "--rate", "local_position_ned=100"]
    child = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             env={**os.environ, "PYTHONUNBUFFERED": "1"})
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
    try:
        result = eventloop.run(fly_swarm(cfg, swarm_urls(cfg, n), make_link, scenario=measure),
                               eventloop.for_vehicles(cfg.loop.event_loop, n))
    finally:
        child.terminate()
        try:
            child.wait(10.0)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()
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


def suite(quick: bool) -> dict[str, float]:
    """The swarm figures (see the module docstring)."""
    hold_s = 4.0 if quick else 10.0
    out: dict[str, float] = {}
    best = 0
    at_latency_n: list[dict[str, Any]] = []
    for n in SIZES:
        t0 = time.monotonic()
        s = fly_swarm_once(n, hold_s)
        worst = max((v["missed_deadlines"] / max(v["steps"], 1) for v in s["vehicles"]), default=1.0)
        log.info("swarm of %d: exit %s, worst missed %.2f %%, least wall rate %.1f Hz, p99 %s us (%.0f s)", n,
                 s["exit"], 100 * worst, min(s["wall_rate_hz"], default=0.0), s["latency_us"]["p99"],
                 time.monotonic() - t0)
        if n == LATENCY_N:
            at_latency_n.append(s)
        if not held(s):
            break
        best = n
    out["swarm_vehicles_100hz"] = float(best)
    while len(at_latency_n) < LATENCY_RUNS:
        at_latency_n.append(fly_swarm_once(LATENCY_N, hold_s))
    _at_latency_n(at_latency_n, out)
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


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    print(suite(quick=True))
