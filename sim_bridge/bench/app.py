"""App figures for ``esaf2c-study bench``: position-to-setpoint latency and the highest held loop rate.

The app (``esaf2c_offboard.flight`` with the pymavlink link and three ESAF2C axes) flies a
hover against a small MAVLink vehicle peer in a child process on 127.0.0.1: the peer
streams HEARTBEAT (PX4, OFFBOARD, armed) and LOCAL_POSITION_NED stamped with its own clock,
integrates the received velocity setpoints (a kinematic point: enough for the controllers to
work, the plant does not matter here), ACKs commands and disarms on LAND.

- ``app_latency_p50_us`` / ``app_latency_p99_us``: from each LOCAL_POSITION_NED datagram
  received to its setpoint sent, vehicle clock, 100 Hz, on the app's default event loop (``loop.event_loop =
  "auto"``: uvloop when installed; targets 300 us and 1000 us); ``app_latency_p50_us_asyncio`` /
  ``_p99_us_asyncio`` and ``_uvloop`` the same flight on each loop forced (the uvloop pair only where it is
  installed). Each datagram's arrival is the kernel's stamp where it gives one (``link.kernel_stamps``, Linux:
  the figure includes the wait in the socket's queue); ``app_latency_p50_us_read`` / ``_p99_us_read`` the same
  flight stamped when the app reads the datagram, as before kernel stamps (and as v0.1 measured).
  ``app_echo_p50_us`` / ``_p99_us``: the floor under them, one vehicle of a swarm SITL child whose every position
  the app's link answers at once with a zero setpoint, nothing computed (``sim_bridge.bench.swarm.echo_floor_us``):
  at real time the machine's wake-up from idle for each datagram is most of it.
  The peer runs as a batch process (:func:`~sim_bridge.sitl.cli.yield_to_app`), as ``esaf2c-sitl``
  does, so its wake-ups do not preempt the app on a shared core.
- ``app_max_rate_hz``: the highest wall-clock loop rate (:data:`RATES_HZ`: 100, 250, 500, 750 Hz, then
  the highest ``loop.rate_hz`` the config accepts) held for 10 s (2 s with ``quick``) with under 1 %
  missed deadlines, flight log on (target 500 Hz).
  A deadline is missed when its step starts after the next deadline (a period lost); the
  peer streams positions at up to 250 Hz, the loop steps on the newest one. This figure
  includes the operating system's wake-up latency, so it drops on a loaded machine.
- ``app_baseline_max_rate_hz`` / ``app_baseline_missed_pct_100hz``: the same rule applied, in the same
  run, to an empty asyncio loop: the baseline the machine itself allows (``app_missed_pct_100hz``
  is the app's share of missed deadlines at 100 Hz, beside it).
- ``app_step_cpu_us``: CPU time of the app's process per control step in the 100 Hz run
  (receive, parse, three ESAF2C, send, log, heartbeat): 1e6 / this bounds the loop rate
  on one free core, whatever the load.
- ``first_flight_missed_pct`` / ``first_flight_loop_rate_hz``: ``esaf2c-offboard --sitl`` as the README's
  first command flies it (the SITL as a child process, PX4, gusts, 5x), median of :data:`FIRST_FLIGHTS`
  flights: missed deadlines in % of the mission's control periods (target 1 %) and the loop's rate.
- ``first_flight_position_rate_hz`` / ``first_flight_position_gap_p99_ms`` / ``first_flight_position_burst_pct``:
  the SITL's LOCAL_POSITION_NED stream as the app's link receives it in those flights: its rate on the
  vehicle clock, the 99th percentile of the wall-time gap between two (nominal 2 ms: 10 ms at 5x), and the
  share of gaps under a quarter of the mean one (positions that came together: the app steps on each).
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import multiprocessing as mp
import os
import select
import socket
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from esaf2c_offboard import eventloop
from esaf2c_offboard.config import LoopConfig
from sim_bridge.bench.swarm import echo_floor_us

FIGURES = ("app_latency_p50_us", "app_latency_p99_us", "app_latency_p50_us_asyncio", "app_latency_p99_us_asyncio",
           "app_latency_p50_us_uvloop", "app_latency_p99_us_uvloop", "app_latency_p50_us_read",
           "app_latency_p99_us_read", "app_echo_p50_us", "app_echo_p99_us", "app_max_rate_hz", "app_missed_pct_100hz",
           "app_baseline_max_rate_hz", "app_baseline_missed_pct_100hz", "app_step_cpu_us",
           "first_flight_missed_pct", "first_flight_loop_rate_hz", "first_flight_position_rate_hz",
           "first_flight_position_gap_p99_ms", "first_flight_position_burst_pct")
#: ``esaf2c-offboard --sitl`` flights of the first-flight figures (their medians); one with ``quick``
FIRST_FLIGHTS = 3
#: the highest loop rate the config accepts (``loop.rate_hz``'s limit): a faster search would only exit on
#: the config error, so the search stops there (the bare-loop baseline too, so the two compare alike)
RATE_LIMIT_HZ = float(next(f for f in dataclasses.fields(LoopConfig) if f.name == "rate_hz").metadata["hi"])
#: the rates the loop searches, slowest first, ending at the config's limit
RATES_HZ = (*(r for r in (100.0, 250.0, 500.0, 750.0) if r < RATE_LIMIT_HZ), RATE_LIMIT_HZ)
PEER_MAX_HZ = 250.0
#: wall s the lockstep peer waits for a setpoint before its clock advances anyway
LOCKSTEP_WAIT_S = 0.002
log = logging.getLogger(__name__)


def _peer_main(app_port: int, rate_hz: float, stop_after_s: float, lockstep: bool = False) -> None:
    """The vehicle peer (child process): blocking UDP, absolute deadlines on its own clock (vehicle s).

    ``lockstep``: its clock advances one period per setpoint received (or per ``LOCKSTEP_WAIT_S`` of wall
    time without one, before the app streams), so a flight runs as fast as the app and the peer can go.
    """
    from pymavlink.dialects.v20 import common as mavlink2

    from esaf2c_offboard.link.wire import parse_datagram
    from sim_bridge.sitl.cli import yield_to_app

    yield_to_app()

    class Sink:
        data = b""

        def write(self, b: bytes) -> None:
            Sink.data = b

    mav = mavlink2.MAVLink(Sink(), srcSystem=1, srcComponent=1)
    rx = mavlink2.MAVLink(None)
    rx.robust_parsing = True
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    target = ("127.0.0.1", app_port)
    offboard, land = 6 << 16, (4 << 16) | (6 << 24)
    mode, armed = offboard, True
    pos, vel = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
    t0 = time.monotonic()
    period = 1.0 / rate_hz
    k, next_hb, landed_at = 0, 0.0, None
    now, sent_w, answered = 0.0, t0, False   # lockstep: when the last position went, and a setpoint since

    def send(msg: Any) -> None:
        mav.send(msg)
        sock.sendto(Sink.data, target)

    while True:
        while True:
            try:
                data = sock.recv(2048)
            except BlockingIOError:
                break
            for m in parse_datagram(rx, data)[0]:
                kind = m.get_type()
                if kind == "SET_POSITION_TARGET_LOCAL_NED":
                    answered = True
                    if mode == offboard:
                        vel = [m.vx, m.vy, m.vz]
                elif kind == "COMMAND_LONG":
                    if m.command == mavlink2.MAV_CMD_DO_SET_MODE and int(m.param2) == 4 and int(m.param3) == 6:
                        mode, vel, landed_at, armed = land, [0.0, 0.0, 0.0], now, False
                    send(mav.command_ack_encode(m.command, mavlink2.MAV_RESULT_ACCEPTED))
        wall = time.monotonic()
        if not lockstep:
            now = wall - t0
        elif answered or wall - sent_w >= LOCKSTEP_WAIT_S:
            now = (k + 1) * period
        if now > stop_after_s or (landed_at is not None and now - landed_at > 0.5):
            break
        if now >= next_hb:
            send(mav.heartbeat_encode(2, 12, 128 * armed | 1, mode, 4))
            next_hb += 0.5
        deadline = (k + 1) * period
        if now >= deadline:
            k += 1
            pos = [p + v * period for p, v in zip(pos, vel)]
            send(mav.local_position_ned_encode(int(deadline * 1000), *pos, *vel))
            sent_w, answered = wall, False
        else:
            select.select([sock], [], [], LOCKSTEP_WAIT_S if lockstep else min(deadline - now, next_hb - now, 0.05))
    sock.close()


def _rss_mb() -> float:
    """This process's resident set size now, MB (Linux /proc; elsewhere its peak so far)."""
    try:
        with open("/proc/self/statm", encoding="ascii") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    except OSError:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3


def fly_app(rate_hz: float, clock: str, duration_s: float, log_dir: str, *, lockstep: bool = False,
         rss_every_s: float = 0.0, event_loop: str = "auto", kernel_stamps: bool = True) -> dict[str, Any]:
    """One hover flight of the app against the peer: its summary, with ``cpu_s`` (the app's CPU time) and
    ``rss_mb``: with ``rss_every_s``, the app's RSS (MB) at the first controlled step, every that many wall
    seconds after, and at the end of the flight. ``log_dir`` "": the CSV rows go to the null device.
    ``event_loop``: the app's ``loop.event_loop``; ``kernel_stamps``: its ``link.kernel_stamps``.

    In ``lockstep`` the app extrapolates the vehicle clock over a stall of its own process at the pair's mean
    speed-up, so a 100 ms stall on a loaded machine reads as a position a second old: that flight allows
    positions 10 s old (it measures memory, not the stale-position failsafe)."""
    from esaf2c_offboard.config import load_config
    from esaf2c_offboard.flight import Flight
    from esaf2c_offboard.link.mavlink import MavlinkLink
    from esaf2c_offboard.log import FlightLog
    from esaf2c_offboard.phases import Phase

    stale = ["failsafe.position_max_age_s=10.0", "failsafe.stale_zero_s=10.0"] if lockstep else [
        "failsafe.position_max_age_s=1.0"]
    cfg = load_config(None, [
        'link.url="udpin://127.0.0.1:0"', f"loop.rate_hz={rate_hz}", f'loop.clock="{clock}"',
        f"mission.points=[{{x_m=0.3, y_m=0.2, alt_m=1.0, hold_s={duration_s}}}]", "vehicle.prestream_s=0.2",
        *stale, "link.connect_timeout_s=10.0"])
    csv = Path(log_dir) / f"bench-{clock}-{rate_hz:g}.csv" if log_dir else Path(os.devnull)
    peer_hz = min(rate_hz, PEER_MAX_HZ) if clock == "wall" else rate_hz

    async def main() -> dict[str, Any]:
        link = MavlinkLink(cfg.link.url, kernel_stamps=kernel_stamps)
        await link.open()
        ctx = mp.get_context("spawn")
        peer = ctx.Process(target=_peer_main, args=(link.local_port, peer_hz, duration_s + 15.0, lockstep),
                           daemon=True)
        peer.start()
        rss: list[float] = []

        async def sample_rss() -> None:
            while flight.phase != Phase.CONTROL:
                await asyncio.sleep(0.05)
            while True:
                rss.append(_rss_mb())
                p = flight.vehicle.position
                log.info("RSS %.1f MB at vehicle time %.0f s", rss[-1], p.t_s if p else 0.0)
                await asyncio.sleep(rss_every_s)

        try:
            flight = Flight(cfg, link, FlightLog(csv, keep_samples=False))
            sampler = asyncio.create_task(sample_rss()) if rss_every_s > 0.0 else None
            cpu0 = time.process_time()
            result = await flight.run()
            summary = result.summary
            summary["cpu_s"] = time.process_time() - cpu0
            if sampler is not None:
                sampler.cancel()
                rss.append(_rss_mb())
            summary["rss_mb"] = rss
        finally:
            await link.close()
            peer.join(5.0)
            if peer.is_alive():
                peer.terminate()
                peer.join()
        return summary

    return eventloop.run(main(), event_loop)


def _first_flight(log_dir: str) -> dict[str, float]:
    """``esaf2c-offboard --sitl`` as the README's first command flies it (the SITL child process, PX4, gusts, the
    default speed-up, the CSV log), with the wall time each LOCAL_POSITION_NED reaches the app's link recorded
    while the controllers fly; the first-flight figures (see the module docstring)."""
    import numpy as np

    from esaf2c_offboard import cli
    from esaf2c_offboard.flight import Flight
    from esaf2c_offboard.log import FlightLog
    from esaf2c_offboard.phases import Phase

    args = cli.build_parser().parse_args(["--sitl"])
    cfg = cli.resolve_config(args)

    async def main() -> tuple[dict[str, Any], list[tuple[int, float]]]:
        link = cli.make_link(cfg)
        flight = Flight(cfg, link, FlightLog(Path(log_dir) / "first-flight.csv", keep_samples=False))
        arrivals: list[tuple[int, float]] = []   # (perf_counter_ns at receipt, vehicle time s)
        accept = link.state.accept_position

        def record(pos: Any) -> None:
            if flight.phase == Phase.CONTROL:
                arrivals.append((pos.rx_ns, pos.t_s))
            accept(pos)

        link.state.accept_position = record  # type: ignore[method-assign]  # the bench's tap on the link
        await link.open()
        child = await asyncio.create_subprocess_exec(*cli.sitl_command(link.local_port, args, cfg.loop.event_loop),
                                                     stdin=asyncio.subprocess.DEVNULL,
                                                     stdout=asyncio.subprocess.DEVNULL, start_new_session=True)
        try:
            result = await flight.run()
        finally:
            await link.close()
            child.terminate()
            await child.wait()
        return result.summary, arrivals

    summary, arrivals = eventloop.run(main(), cfg.loop.event_loop)
    if summary["exit"] != "ok" or len(arrivals) < 2:
        log.warning("esaf2c-offboard --sitl did not fly its mission (exit %s): no first-flight figures",
                    summary["exit"])
        return {}
    rx = np.array(arrivals, float)
    gaps_ms = np.diff(rx[:, 0]) / 1e6
    span_s = rx[-1, 1] - rx[0, 1]
    periods = summary["steps"] + summary["missed_deadlines"]
    return {"first_flight_missed_pct": 100.0 * summary["missed_deadlines"] / max(periods, 1),
            "first_flight_loop_rate_hz": float(summary["loop_rate_hz"] or 0.0),
            "first_flight_position_rate_hz": float((len(rx) - 1) / span_s),
            "first_flight_position_gap_p99_ms": float(np.percentile(gaps_ms, 99)),
            "first_flight_position_burst_pct": 100.0 * float(np.mean(gaps_ms < 0.25 * np.mean(gaps_ms)))}


def _latency(quick: bool, tmp: str) -> dict[str, float]:
    """The latency figures: a 100 Hz hover on each event loop installed (see the module docstring)."""
    out: dict[str, float] = {}
    default = eventloop.resolved("auto")
    for loop in ("asyncio", "uvloop") if default == "uvloop" else ("asyncio",):
        s = fly_app(100.0, "vehicle", 3.0 if quick else 10.0, tmp, event_loop=loop)
        out[f"app_latency_p50_us_{loop}"] = float(s["latency_us"]["p50"])
        out[f"app_latency_p99_us_{loop}"] = float(s["latency_us"]["p99"])
        if loop == default:
            out["app_latency_p50_us"] = out[f"app_latency_p50_us_{loop}"]
            out["app_latency_p99_us"] = out[f"app_latency_p99_us_{loop}"]
            out["app_step_cpu_us"] = 1e6 * float(s["cpu_s"]) / max(int(s["steps"]), 1)
    s = fly_app(100.0, "vehicle", 3.0 if quick else 10.0, tmp, kernel_stamps=False)
    out["app_latency_p50_us_read"] = float(s["latency_us"]["p50"])
    out["app_latency_p99_us_read"] = float(s["latency_us"]["p99"])
    floor = echo_floor_us(1, 3.0 if quick else 10.0, modes=("echo",))
    out["app_echo_p50_us"], out["app_echo_p99_us"] = floor["echo_p50_us"], floor["echo_p99_us"]
    return out


def suite(quick: bool, only: str | None = None) -> dict[str, float]:
    """The app figures (see the module docstring); with ``only``, the flights of the figures it names, not all."""
    def wanted(*names: str) -> bool:
        return only is None or any(n.startswith(only) for n in names)

    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        if wanted(*(f for f in FIGURES if f.startswith("first_flight"))):
            flights = [f for f in (_first_flight(tmp) for _ in range(1 if quick else FIRST_FLIGHTS)) if f]
            out.update({k: statistics.median(f[k] for f in flights) for k in (flights[0] if flights else ())})
        if wanted(*(f for f in FIGURES if f.startswith("app_latency")), "app_step_cpu_us"):
            out.update(_latency(quick, tmp))
        if not wanted("app_max_rate_hz", "app_missed_pct_100hz", "app_baseline_max_rate_hz",
                      "app_baseline_missed_pct_100hz"):
            return out
        hold_s = 2.0 if quick else 10.0
        best = 0.0
        for rate in RATES_HZ:
            s = fly_app(rate, "wall", hold_s, tmp)
            steps = max(int(s["steps"]), 1)
            missed = int(s["missed_deadlines"])
            log.info("wall loop at %g Hz: %d steps, %d missed (%.2f %%)", rate, steps, missed, 100 * missed / steps)
            if rate == RATES_HZ[0]:
                out["app_missed_pct_100hz"] = 100.0 * missed / steps
            if missed / steps >= 0.01 or s["exit"] != "ok":
                break
            best = rate
        out["app_max_rate_hz"] = best
        best = 0.0
        for rate in RATES_HZ:
            pct = asyncio.run(_bare_loop_missed_pct(rate, hold_s))
            if rate == RATES_HZ[0]:
                out["app_baseline_missed_pct_100hz"] = pct
            if pct >= 1.0:
                break
            best = rate
        out["app_baseline_max_rate_hz"] = best
    return out


async def _bare_loop_missed_pct(rate_hz: float, duration_s: float) -> float:
    """The baseline for ``app_max_rate_hz``: an empty asyncio loop on the same absolute deadlines, % missed.

    What the machine itself allows (its wake-up latency and the time it is descheduled), measured
    in the same run by the same rule as the app's loop: a deadline is missed when its step starts
    after the next deadline.
    """
    period = 1.0 / rate_hz
    n = int(rate_hz * duration_s)
    start = time.monotonic()
    missed = 0
    k = 0
    while k < n:
        k += 1
        delay = start + k * period - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        elif -delay > period:
            behind = int(-delay / period)
            missed += behind
            k += behind
    return 100.0 * missed / n


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    print(suite(quick=True))
