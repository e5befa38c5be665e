"""``esaf2c-sitl``: fly the simulated quadrotor as a MAVLink vehicle on UDP, like PX4 SITL."""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import signal
import sys
from dataclasses import fields, replace
from typing import NoReturn

from esaf2c_offboard import eventloop
from esaf2c_offboard.eventloop import EVENT_LOOPS
from esaf2c_offboard.tomlconfig import merge
from sim_bridge.sitl.config import PACES, STREAMS, SitlConfig, config_from_mapping, load_sitl_config, sitl_document
from sim_bridge.sitl.faults import LinkFaults
from sim_bridge.sitl.server import Sitl
from sim_bridge.sitl.swarm import SwarmSitl
from sim_bridge.world.environment import EnvironmentConfig, load_environment

PROG = "esaf2c-sitl"


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error message and exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The command line; every flag overrides the config file."""
    p = _Parser(prog=PROG, description="Fly the simulated quadrotor as a MAVLink vehicle on UDP, like PX4 SITL. "
                                       "Flags override the config file (configs/sitl.toml).")
    p.add_argument("--config", default=None, metavar="PATH",
                   help="SITL config TOML (default: configs/sitl.toml of the repository)")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), help="autopilot flavour: modes, rules, HEARTBEAT")
    p.add_argument("--bind", dest="bind_host", metavar="HOST",
                   help="address the UDP sockets bind to (default 127.0.0.1)")
    p.add_argument("--port", dest="remote_port", type=int, metavar="N",
                   help="offboard port: the streams go there, clients listen on it (default 14540)")
    p.add_argument("--local-port", dest="local_port", type=int, metavar="N",
                   help="UDP port the offboard link binds (default 14580; 0 or taken = any free port)")
    p.add_argument("--remote", dest="remote_host", metavar="HOST", help="host the streams go to (default 127.0.0.1)")
    p.add_argument("--gcs", action="store_true", default=None, help="add a second link streaming to the GCS port")
    p.add_argument("--gcs-port", dest="gcs_remote_port", type=int, metavar="N",
                   help="port the GCS streams go to (default 14550)")
    p.add_argument("--gcs-local-port", dest="gcs_local_port", type=int, metavar="N",
                   help="UDP port the GCS link binds (default 18570; 0 or taken = any free port)")
    p.add_argument("--speed", type=float, metavar="K",
                   help="real-time factor K: sim runs K times faster than real time (default 1)")
    p.add_argument("--pace", choices=PACES,
                   help="wall: the plant follows K x wall time (default); app: it also waits, up to pace_timeout_s, "
                        "for the app's setpoint after each position it sent (as PX4's lockstep)")
    p.add_argument("--seed", type=int, metavar="N", help="seed of the disturbances and of the link faults (default 0)")
    p.add_argument("--environment", metavar="PATH",
                   help="environment TOML (wind, ground effect, noise), as the study's")
    p.add_argument("--gusts", action="store_true", help="turn on the environment's 1-cos gusts (wind.gusts_enabled)")
    p.add_argument("--turbulence", action="store_true",
                   help="turn on the environment's Dryden turbulence (wind.dryden_enabled)")
    p.add_argument("--noise", action="store_true", help="turn on the position measurement noise (noise.enabled)")
    p.add_argument("--vehicle", metavar="PATH", help="vehicle parameters TOML for the plant")
    p.add_argument("--signing-key", metavar="HEX",
                   help="MAVLink 2 signing key, 64 hex digits: sign all, refuse unsigned commands")
    p.add_argument("--home", metavar="LAT,LON,ALT", help="home latitude, longitude (deg) and altitude AMSL (m)")
    p.add_argument("--rate", action="append", default=[], metavar="STREAM=HZ",
                   help=f"stream rate in Hz (0 = off), repeatable; streams: {', '.join(STREAMS)}")
    p.add_argument("--loss", type=float, metavar="P",
                   help="link fault: probability a datagram is dropped (both directions)")
    p.add_argument("--delay", dest="delay_s", type=float, metavar="S", help="link fault: fixed delay, sim seconds")
    p.add_argument("--jitter", dest="jitter_s", type=float, metavar="S",
                   help="link fault: extra uniform random delay up to S sim seconds")
    p.add_argument("--duplicate", type=float, metavar="P", help="link fault: probability a datagram is sent twice")
    p.add_argument("--reorder", type=float, metavar="P",
                   help="link fault: probability a datagram is held back behind later ones")
    p.add_argument("--prearm-delay", dest="prearm_delay_s", type=float, metavar="S",
                   help="seconds after boot during which arming is refused (Need Position Estimate)")
    p.add_argument("--offboard-loss-timeout", dest="offboard_loss_timeout_s", type=float, metavar="S",
                   help="PX4 COM_OF_LOSS_T: seconds without setpoints before the failsafe (default 1)")
    p.add_argument("--offboard-loss-action", dest="offboard_loss_action", choices=("hold", "land"),
                   help="PX4 offboard-loss failsafe (default hold)")
    p.add_argument("--guided-timeout", dest="guided_timeout_s", type=float, metavar="S",
                   help="ArduPilot GUID_TIMEOUT: seconds before a velocity setpoint stops (default 3)")
    p.add_argument("--system-id", dest="system_id", type=int, metavar="N",
                   help="our MAVLink system id (default 1; PX4 instance i: 1+i)")
    p.add_argument("--vehicles", type=int, metavar="N",
                   help="N vehicles on one plant (swarm.vehicles), instance i: system id 1+i, ports +i (PX4) "
                        "or +10 i (ArduPilot), spawned swarm.spacing_m apart (default 1)")
    p.add_argument("--event-loop", dest="event_loop", choices=EVENT_LOOPS,
                   help="event loop: auto (uvloop when installed, else asyncio's; default), uvloop or asyncio")
    p.add_argument("--duration", type=float, default=0.0, metavar="S",
                   help="stop after this many sim seconds (default 0 = run until interrupted)")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return p


#: flags that set a key of the [sitl] table
_SITL_FLAGS = ("autopilot", "bind_host", "local_port", "remote_host", "remote_port", "gcs", "gcs_local_port",
               "gcs_remote_port", "speed", "pace", "seed", "environment", "vehicle", "signing_key", "system_id",
               "event_loop")
#: flags that set a key of the flown flavour's rules table
_RULE_FLAGS = ("prearm_delay_s", "offboard_loss_timeout_s", "offboard_loss_action", "guided_timeout_s")


def config_from_args(args: argparse.Namespace) -> SitlConfig:
    """The config file with the flags applied on top as its keys; ValueError naming the bad file key or flag.

    The file is checked on its own first, so an error of the merged config is a flag's (named by its key path).
    """
    flown = load_sitl_config(args.config, args.autopilot).autopilot
    doc = sitl_document(args.config)
    for name in _SITL_FLAGS:
        if getattr(args, name) is not None:
            merge(doc, ["sitl", name], getattr(args, name))
    if args.home is not None:
        try:
            lat, lon, alt = (float(x) for x in args.home.split(","))
        except ValueError:
            raise ValueError(f"--home must be LAT,LON,ALT, got {args.home!r}") from None
        for key, value in (("lat_deg", lat), ("lon_deg", lon), ("alt_amsl_m", alt)):
            merge(doc, ["home", key], value)
    for item in args.rate:
        name, sep, hz = item.partition("=")
        if not sep or name not in STREAMS:
            raise ValueError(f"--rate {item!r}: expected STREAM=HZ with STREAM one of {', '.join(STREAMS)}")
        try:
            merge(doc, ["streams", name], float(hz))
        except ValueError:
            raise ValueError(f"--rate {item!r}: {hz!r} is not a number") from None
    for f in fields(LinkFaults):
        if getattr(args, f.name, None) is not None:
            merge(doc, ["faults", f.name], getattr(args, f.name))
    if args.vehicles is not None:
        merge(doc, ["swarm", "vehicles"], args.vehicles)
    for name in _RULE_FLAGS:
        if getattr(args, name) is not None:
            merge(doc, [flown, name], getattr(args, name))
    cfg = config_from_mapping(doc)
    if args.gusts or args.turbulence or args.noise:
        env = cfg.environment if isinstance(cfg.environment, EnvironmentConfig) else load_environment(
            cfg.environment or None)
        cfg = replace(cfg, environment=replace(
            env, wind=replace(env.wind, gusts_enabled=env.wind.gusts_enabled or args.gusts,
                              dryden_enabled=env.wind.dryden_enabled or args.turbulence),
            noise=replace(env.noise, enabled=env.noise.enabled or args.noise)))
    if not (args.duration >= 0.0):
        raise ValueError(f"--duration must be >= 0 s, got {args.duration!r}")
    return cfg


def yield_to_app() -> bool:
    """Run this process as a batch one (Linux ``SCHED_BATCH``), where the platform has it; True when it does.

    A normal process woken by a datagram preempts whatever runs on its core: on a machine the app shares with the
    simulator, the app's own ``sendto`` of a setpoint then returns only after the simulator has stepped, and that
    time is counted in the app's latency. A batch process is never woken into a preemption, so the app keeps its
    core until it blocks; the simulator still gets its full share of the CPU. Decision: on by default
    (``sitl.sched_batch``), since a vehicle is another machine and its steps are not the app's latency.
    """
    if not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except OSError:
        return False
    return True


async def _serve(sitl: Sitl, duration_s: float) -> None:
    await sitl.open()
    vehicles = sitl.vehicles if isinstance(sitl, SwarmSitl) else [sitl]
    for i, v in enumerate(vehicles):
        cfg = v.config
        print(f"{PROG}: {cfg.autopilot} vehicle {i + 1}/{len(vehicles)} (system {cfg.system_id}) on "
              f"{cfg.bind_host}:{v.local_ports[0]}, streaming to {cfg.remote_host}:{cfg.remote_port} "
              f"(clients: udpin://0.0.0.0:{cfg.remote_port}), speed x{cfg.speed:g}", flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        await sitl.run(stop, until_s=duration_s if duration_s > 0 else None)
    finally:
        sitl.close()


def main(argv: list[str] | None = None) -> int:
    """Run ``esaf2c-sitl``; exit status 2 on bad flags or config values."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        cfg = config_from_args(args)
        sitl = SwarmSitl(cfg) if cfg.swarm.vehicles > 1 else Sitl(cfg)
        eventloop.loop_factory(cfg.event_loop)   # uvloop asked for and not installed: exit 2 here
    except ValueError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    if cfg.sched_batch:
        yield_to_app()
    try:
        eventloop.run(_serve(sitl, args.duration), cfg.event_loop)
    except OSError as exc:
        print(f"{PROG}: error: cannot open the UDP link: {exc.strerror or exc}", file=sys.stderr)
        return 2
    return 0
