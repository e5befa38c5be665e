"""``esaf2c-offboard``: fly a mission over MAVLink offboard with ESAF2C (or PID, T1-FSMC, IT2-FSMC).

Exit codes: 0 the mission was flown and the vehicle landed; 1 a failsafe or an error ended
the flight (the summary says which); 2 a bad flag or config key (one line names it).
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import logging
import os
import signal
import socket
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from esaf2c_offboard import eventloop
from esaf2c_offboard.config import AppConfig, ConfigError, dump_config, load_config
from esaf2c_offboard.control import NAMES
from esaf2c_offboard.eventloop import EVENT_LOOPS
from esaf2c_offboard.extras import MissingExtra, require
from esaf2c_offboard.flight import Flight
from esaf2c_offboard.link import BACKENDS, FLAVOURS, PX4, VehicleLink
from esaf2c_offboard.log import (
    FlightLog,
    format_summary,
    plot_flight,
    write_summary_json,
)
from esaf2c_offboard.report import FlightResult

if TYPE_CHECKING:   # the swarm is imported by --vehicles alone: a single vehicle's app never loads it (1.5 MB)
    from esaf2c_offboard.swarm.run import SwarmResult

log = logging.getLogger("esaf2c_offboard")

EPILOG = """exit codes: 0 mission flown and landed; 1 ended by a failsafe or an error
(see the summary's "exit" and "failsafe"); 2 bad flag or config key.

examples:
  esaf2c-offboard --sitl                               simulated PX4 at 5x, gusts on, Case 1 hover
  esaf2c-offboard -c configs/px4-sitl.toml             PX4 SITL on udpin://0.0.0.0:14540
  esaf2c-offboard -c configs/ardupilot-sitl.toml --controller pid
  esaf2c-offboard --print-config --set loop.rate_hz=250"""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors and exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    p = _Parser(prog="esaf2c-offboard", description="Fly a mission over MAVLink offboard with ESAF2C "
                "(or PID, T1-FSMC, IT2-FSMC).", epilog=EPILOG,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-c", "--config", metavar="TOML", help="config file (default: built-in defaults)")
    p.add_argument("--set", dest="overrides", metavar="SECTION.KEY=VALUE", action="append", default=[],
                   help="override one config value (repeatable), e.g. --set failsafe.position_max_age_s=0.5")
    p.add_argument("--print-config", action="store_true", help="print the merged config as TOML and exit")
    p.add_argument("--controller", choices=NAMES, help="controller to fly")
    p.add_argument("--url", help="connection string (link.url), e.g. udpin://0.0.0.0:14540, tcp://127.0.0.1:5760")
    p.add_argument("--backend", choices=BACKENDS, help="link backend (link.backend)")
    p.add_argument("--event-loop", choices=EVENT_LOOPS,
                   help="loop.event_loop: auto (uvloop when installed, else asyncio's), uvloop or asyncio; "
                        "with --sitl the simulator runs on the same")
    p.add_argument("--summary-json", metavar="PATH", help="write the flight summary as JSON")
    p.add_argument("--plot", metavar="PNG", help="write a plot of the flight (keeps every step in memory)")
    p.add_argument("--sitl", action="store_true",
                   help="start the bundled simulator (esaf2c-sitl) as a child process on loopback and fly it")
    p.add_argument("--sitl-autopilot", choices=tuple(FLAVOURS), default=PX4.name,
                   help="flavour of the simulated autopilot (with --sitl)")
    p.add_argument("--speed", type=float, help="--sitl: simulation speed-up factor (default 5; a swarm of N: "
                                                "10/N within [1, 5])")
    p.add_argument("--no-gusts", action="store_true", help="--sitl: no wind gusts")
    p.add_argument("--seed", type=int, default=0, help="--sitl: random seed of the simulated world")
    p.add_argument("--vehicles", type=int, metavar="N",
                   help="fly N vehicles from this process (swarm.vehicles): --url names vehicle 0, the others are on "
                        "the next ports (swarm.port_step); with --sitl a swarm SITL of N (docs/swarm.md)")
    p.add_argument("--processes", type=int, metavar="K",
                   help="fly the N vehicles from K app processes (swarm.processes; 0 = one per core; default 1 = "
                        "this one); with --sitl the SITL stays one process (docs/swarm.md, Processes)")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return p


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def make_link(cfg: AppConfig) -> VehicleLink:
    """The link backend the config names, not yet opened; ConfigError for signing with MAVSDK."""
    key = bytes.fromhex(cfg.link.signing_key) if cfg.link.signing_key else None
    common: dict[str, Any] = {"source_system": cfg.link.source_system, "limits": cfg.vehicle.velocity_limits(),
                              "autopilot": cfg.link.autopilot, "target_system": cfg.link.target_system,
                              "max_jump_m": cfg.failsafe.max_jump_m,
                              "confirm_samples": cfg.failsafe.position_confirm_samples,
                              "vehicle_address": cfg.link.vehicle_address,
                              "identity_window_s": cfg.link.identity_window_s}
    if cfg.link.backend == "mavsdk":
        from esaf2c_offboard.link.mavsdk_link import MavsdkLink

        if key is not None:
            raise ConfigError("link.signing_key: signing is not available with link.backend = mavsdk")
        return MavsdkLink(cfg.link.url, **common)
    from esaf2c_offboard.link.mavlink import MavlinkLink

    return MavlinkLink(cfg.link.url, source_component=cfg.link.source_component, signing_key=key,
                       accept_unsigned=cfg.link.accept_unsigned, heartbeat_hz=cfg.link.heartbeat_hz,
                       command_timeout_s=cfg.link.command_timeout_s, command_retries=cfg.link.command_retries,
                       kernel_stamps=cfg.link.kernel_stamps, **common)


def flight_log_path(cfg: AppConfig) -> Path | None:
    """The flight's CSV in ``log.dir``, named by the UTC time and the controller; None without ``log.dir``."""
    if not cfg.log.dir:
        return None
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%d-%H%M%S")
    return Path(cfg.log.dir) / f"flight-{stamp}-{cfg.controller.name}.csv"


#: ``--sitl``'s speed-up of one vehicle when ``--speed`` is not given
SITL_SPEED = 5.0


def sitl_command(port: int, args: argparse.Namespace, event_loop: str = "auto") -> list[str]:
    """The ``esaf2c-sitl`` child process that sends to our UDP ``port`` (as PX4 SITL sends to 14540), on the event
    loop ``event_loop`` (the app's ``loop.event_loop``)."""
    speed = args.speed if args.speed is not None else SITL_SPEED
    cmd = [sys.executable, "-m", "sim_bridge.sitl", "--autopilot", args.sitl_autopilot,
           "--speed", f"{speed:g}", "--pace", "app", "--port", str(port), "--local-port", "0",
           "--seed", str(args.seed), "--event-loop", event_loop]
    if not args.no_gusts:
        cmd.append("--gusts")
    return cmd


async def fly(cfg: AppConfig, args: argparse.Namespace) -> FlightResult:
    """Open the link (and the SITL child with ``--sitl``), fly, close everything."""
    link = make_link(cfg)
    child: asyncio.subprocess.Process | None = None
    path = flight_log_path(cfg)
    flight = Flight(cfg, link, FlightLog(path, cfg.log.flush_s, keep_samples=bool(args.plot)))
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, flight.request_stop, sig.name)
    try:
        await link.open()
        if args.sitl:
            cmd = sitl_command(link.local_port, args, cfg.loop.event_loop)
            log.info("starting the simulator: %s", " ".join(cmd[1:]))
            child = await asyncio.create_subprocess_exec(*cmd, stdin=asyncio.subprocess.DEVNULL,
                                                         start_new_session=True)
        result = await flight.run()
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        await link.close()
        if child is not None:
            await _stop_child(child)
    result.report = replace(result.report, log=str(path) if path is not None else None)
    if path is not None:
        log.info("flight log: %s", path)
    return result


def free_udp_ports(n: int, tries: int = 50) -> int:
    """The first of ``n`` consecutive UDP ports on 127.0.0.1 that nothing is bound to right now."""
    for _ in range(tries):
        base = _free_udp_port()
        socks: list[socket.socket] = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise OSError(f"no {n} consecutive free UDP ports on 127.0.0.1")


def swarm_sitl_speed(n: int) -> float:
    """``--sitl --vehicles N`` without ``--speed``: 5 as one vehicle's up to 2 vehicles, then 10/N, at least 1.

    One process steps every vehicle's loop: N vehicles at 100 Hz and K times real time are 100 N K steps per
    second, so the speed-up falls with N to keep that near what one core does (a 10-vehicle swarm flies in
    real time).
    """
    return max(1.0, min(5.0, 10.0 / n))


def vehicle_count(cfg: AppConfig, vehicles: int | None) -> int:
    """Vehicles to fly: ``--vehicles``, else ``swarm.vehicles``, else as many as ``swarm.urls``."""
    if vehicles is not None:
        return vehicles
    return len(cfg.swarm.urls) if cfg.swarm.urls and cfg.swarm.vehicles == 1 else cfg.swarm.vehicles


async def fly_many(cfg: AppConfig, args: argparse.Namespace, n: int) -> SwarmResult:
    """``--vehicles N``: the swarm (and with ``--sitl`` the swarm SITL child streaming to N consecutive ports)."""
    from esaf2c_offboard.swarm.run import fly_swarm, swarm_urls

    child: asyncio.subprocess.Process | None = None
    if args.sitl:
        base = free_udp_ports(n)
        cfg = replace(cfg, link=replace(cfg.link, url=f"udpin://127.0.0.1:{base}"),
                      swarm=replace(cfg.swarm, urls=(), port_step=1))
        if not args.speed_given:
            args.speed = swarm_sitl_speed(n)
        cmd = [*sitl_command(base, args, cfg.loop.event_loop), "--vehicles", str(n)]
        log.info("starting the swarm simulator: %s", " ".join(cmd[1:]))
        child = await asyncio.create_subprocess_exec(*cmd, stdin=asyncio.subprocess.DEVNULL, start_new_session=True)
    try:
        if cfg.swarm.processes != 1:   # only then the processes' module: one process's swarm never loads it
            from esaf2c_offboard.swarm.processes import fly_processes, process_count

            if process_count(cfg.swarm.processes, n) > 1:
                return await fly_processes(cfg, swarm_urls(cfg, n), make_link, cfg.log.dir or None,
                                           cfg.swarm.processes, keep_samples=bool(args.plot))
        return await fly_swarm(cfg, swarm_urls(cfg, n), make_link, cfg.log.dir or None,
                               keep_samples=bool(args.plot))
    finally:
        if child is not None:
            await _stop_child(child)


async def _stop_child(child: asyncio.subprocess.Process) -> None:
    if child.returncode is None:
        child.terminate()
        try:
            await asyncio.wait_for(child.wait(), 5.0)
        except TimeoutError:
            child.kill()
            await child.wait()


def resolve_config(args: argparse.Namespace) -> AppConfig:
    """The config file plus the flags and ``--set`` overrides (flags last)."""
    overrides = list(args.overrides)
    if args.controller:
        overrides.append(f'controller.name="{args.controller}"')
    if args.url:
        overrides.append(f'link.url="{args.url}"')
    if args.backend:
        overrides.append(f'link.backend="{args.backend}"')
    if args.event_loop:
        overrides.append(f'loop.event_loop="{args.event_loop}"')
    if args.processes is not None:
        overrides.append(f"swarm.processes={args.processes}")
    if args.sitl:
        overrides.append('link.url="udpin://127.0.0.1:0"' if args.backend != "mavsdk"
                         else f'link.url="udpin://127.0.0.1:{_free_udp_port()}"')
        overrides.append('link.connect_timeout_s=30.0')
    return load_config(args.config, overrides)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``esaf2c-offboard``; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    args.speed_given = args.speed is not None
    if args.speed is None:
        args.speed = SITL_SPEED
    if args.speed <= 0:
        parser.error(f"argument --speed: expected a positive number, got {args.speed:g}")
    if args.plot:
        try:
            require("matplotlib", "study")
        except MissingExtra as exc:
            print(f"esaf2c-offboard: --plot: {exc}", file=sys.stderr)
            return 2
    try:
        cfg = resolve_config(args)
    except ConfigError as exc:
        print(f"esaf2c-offboard: config error: {exc}", file=sys.stderr)
        return 2
    if args.print_config:
        sys.stdout.write(dump_config(cfg))
        return 0
    os.environ.setdefault("MAVLINK20", "1")
    try:
        n = vehicle_count(cfg, args.vehicles)
        if not 1 <= n <= 500:
            raise ConfigError(f"--vehicles / swarm.vehicles: expected 1 to 500, got {n}")
        choice = eventloop.for_vehicles(cfg.loop.event_loop, n)
        log.debug("event loop: %s", eventloop.resolved(choice))
        if n > 1:
            return _report_swarm(eventloop.run(fly_many(cfg, args, n), choice), args)
        result = eventloop.run(fly(cfg, args), choice)
    except ConfigError as exc:
        print(f"esaf2c-offboard: config error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"esaf2c-offboard: cannot open {cfg.link.url}: {exc}", file=sys.stderr)
        return 1
    print(format_summary(result.summary))
    if args.summary_json:
        write_summary_json(result.summary, args.summary_json)
    if args.plot:
        plot_flight(result.samples, args.plot)
    return result.exit_code


def _report_swarm(result: SwarmResult, args: argparse.Namespace) -> int:
    from esaf2c_offboard.swarm.run import format_swarm_summary, plot_top_view

    print(format_swarm_summary(result.summary))
    if args.summary_json:
        write_summary_json(result.summary, args.summary_json)
    if args.plot:
        plot_top_view(result, args.plot)
    return result.exit_code
