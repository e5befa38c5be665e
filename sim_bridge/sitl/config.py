"""The SITL's configuration, ``configs/sitl.toml``: endpoint, home, stream rates, link faults, each flavour's rules.

Loaded through ``esaf2c_offboard.tomlconfig``: errors name the file and the key path (``streams.attitude``).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from esaf2c_offboard.eventloop import EVENT_LOOPS
from esaf2c_offboard.link.wire import DIALECT
from esaf2c_offboard.tomlconfig import ConfigError, Limits, build, option, read_toml, validate
from sim_bridge.autopilot.modes import AUTOPILOTS
from sim_bridge.autopilot.rules import VehicleRules
from sim_bridge.sitl.faults import LinkFaults
from sim_bridge.world.environment import EnvironmentConfig
from sim_bridge.world.params import VehicleParams

#: default config shipped with the repository (``configs/sitl.toml``); the built-in defaults equal it.
DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "sitl.toml"

MAX_STREAM_HZ = 250.0
#: what paces the plant (``SitlConfig.pace``)
PACES = ("wall", "app")
_HZ: Limits = {"lo": 0.0, "hi": MAX_STREAM_HZ}


@dataclass(frozen=True)
class HomeConfig:
    """The fixed home of GLOBAL_POSITION_INT, GPS_RAW_INT and HOME_POSITION: degrees and metres AMSL."""

    lat_deg: float = option(47.397742, -90.0, 90.0)
    lon_deg: float = option(8.545594, -180.0, 180.0)
    alt_amsl_m: float = option(488.0, -1e4, 1e5)

    def __post_init__(self) -> None:
        validate(self)


@dataclass(frozen=True)
class StreamRates:
    """Stream rates per link in Hz, one field per streamed message (named as the message); 0 = off until
    SET_MESSAGE_INTERVAL asks. In message-id order, the order a link sends what is due at once."""

    heartbeat: float = option(1.0, **_HZ)
    sys_status: float = option(1.0, **_HZ)
    gps_raw_int: float = option(5.0, **_HZ)
    attitude: float = option(50.0, **_HZ)
    local_position_ned: float = option(50.0, **_HZ)
    global_position_int: float = option(10.0, **_HZ)
    home_position: float = option(0.5, **_HZ)
    extended_sys_state: float = option(5.0, **_HZ)
    odometry: float = option(0.0, doc="PX4 streams it at 30 Hz on its onboard link", **_HZ)

    def __post_init__(self) -> None:
        validate(self)


#: streamed messages: config key -> MAVLink message id.
STREAMS: dict[str, int] = {f.name: getattr(DIALECT, f"MAVLINK_MSG_ID_{f.name.upper()}") for f in fields(StreamRates)}


def parse_signing_key(text: str) -> bytes:
    """A MAVLink 2 signing key from 64 hex digits; ValueError otherwise."""
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise ValueError("signing key must be 64 hex digits (32 bytes)") from None
    if len(key) != 32:
        raise ValueError(f"signing key must be 32 bytes (64 hex digits), got {len(key)} bytes")
    return key


def _signing_key(text: str) -> bytes | None:
    """The TOML's ``signing_key``: "" is off."""
    return parse_signing_key(text) if text else None


@dataclass(frozen=True)
class SwarmSpawn:
    """The ``[swarm]`` table: how ``esaf2c-sitl --vehicles N`` places its vehicles and shares its wind.

    Vehicle i spawns at row ``i // columns``, column ``i % columns`` of a grid ``spacing_m`` apart
    (north along the rows' index, east along the columns'); its home is that spawn point.
    """

    vehicles: int = option(1, 1, 500, doc="vehicles of one SITL process")
    spacing_m: float = option(4.0, 0.5, 1000.0, doc="grid spacing of the spawn points, m")
    columns: int = option(0, 0, 500, doc="spawn grid columns; 0 = ceil(sqrt(vehicles))")
    gust_front_mps: float = option(5.0, 0.1, 100.0, doc="speed a gust front crosses the swarm at, m/s")
    batch_from: int = option(20, 1, 501, doc="swarms this large step one numpy batch plant (501 = never); the measured "
                             "crossover: a step of 10 vehicles costs 0.6 ms scalar, 1.4 ms batched; "
                             "of 50, 2.6 ms and 0.9 ms")

    def __post_init__(self) -> None:
        validate(self)


_sitl = functools.partial(option, table="sitl")


@dataclass(frozen=True)
class SitlConfig:
    """Everything the SITL endpoint needs; defaults are those of ``configs/sitl.toml``.

    The keys of its ``[sitl]`` table are the top-level fields; ``[home]``, ``[streams]`` and ``[faults]``
    fill the fields of those names, ``[px4]`` and ``[ardupilot]`` each flavour's rules over that flavour's
    defaults (:attr:`rules` are those of ``autopilot``). Ports: ``local_port`` is bound (0 = any free port),
    streams go to ``remote_host:remote_port`` and to every address that sent us a datagram.
    ``environment``/``vehicle`` are TOML paths ("" = the plant's defaults) or ready objects.
    """

    autopilot: str = _sitl("px4", choices=AUTOPILOTS, doc="modes, rules, HEARTBEAT autopilot field")
    bind_host: str = _sitl("127.0.0.1", doc="address the sockets bind to")
    local_port: int = _sitl(14580, 0, 65535, doc="offboard link binds it; 0, or taken, = any free port")
    remote_host: str = _sitl("127.0.0.1", doc="where the streams go")
    remote_port: int = _sitl(14540, 1, 65535, doc="the offboard-API port clients listen on")
    gcs: bool = _sitl(False, doc="a second link for a ground station")
    gcs_local_port: int = _sitl(18570, 0, 65535)
    gcs_remote_port: int = _sitl(14550, 1, 65535)
    speed: float = _sitl(1.0, 0.01, 1000.0, doc="sim seconds per wall second")
    lockstep: bool = _sitl(False, doc="advance only when told (SitlHandle.step)")
    pace: str = _sitl("wall", choices=PACES, doc="'wall': the plant follows speed x wall time; 'app': it also waits "
                      "for the app's setpoint after each position it sent (docs/sitl.md, Time)")
    pace_timeout_s: float = _sitl(0.05, 0.001, 10.0, doc="pace = 'app': wall s to wait for the app's answer before "
                                  "the sim runs on by the wall clock until the app's next setpoint")
    control_dt_s: float = _sitl(0.01, 0.001, 0.05, doc="control step of autopilot and plant, s")
    seed: int = _sitl(0, 0, doc="disturbances and link faults")
    environment: str | EnvironmentConfig = _sitl("", doc="environment TOML; '' = the plant's defaults")
    vehicle: str | VehicleParams = _sitl("", doc="vehicle parameters TOML; '' = the plant's defaults")
    signing_key: bytes | None = _sitl(None, parse=_signing_key, doc="64 hex digits: MAVLink 2 signing; '' = off")
    system_id: int = _sitl(1, 1, 255, doc="our MAVLink system id (a swarm's instance i is 1 + i)")
    event_loop: str = _sitl("auto", choices=EVENT_LOOPS,
                            doc="auto: uvloop when installed, else asyncio's; uvloop or asyncio force one")
    sched_batch: bool = _sitl(True, doc="esaf2c-sitl runs as a batch process (Linux SCHED_BATCH): its wake-ups "
                              "do not preempt the app on a shared core (docs/speed.md)")
    home: HomeConfig = option(default_factory=HomeConfig)
    streams: StreamRates = option(default_factory=StreamRates)
    faults: LinkFaults = option(default_factory=LinkFaults, doc="the same in both directions")
    swarm: SwarmSpawn = option(default_factory=SwarmSpawn)
    px4: VehicleRules = option(default_factory=lambda: VehicleRules.for_autopilot("px4"))
    ardupilot: VehicleRules = option(default_factory=lambda: VehicleRules.for_autopilot("ardupilot"))

    def __post_init__(self) -> None:
        validate(self)
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ValueError(f"signing_key must be 32 bytes, got {len(self.signing_key)}")
        for name in AUTOPILOTS:
            if getattr(self, name).autopilot != name:
                raise ConfigError(f"{name}.autopilot: the [{name}] rules are {name}'s, got "
                                  f"{getattr(self, name).autopilot!r}")

    @property
    def rules(self) -> VehicleRules:
        """The autopilot rules in force: those of the flavour flown."""
        rules: VehicleRules = getattr(self, self.autopilot)
        return rules


def sitl_document(path: str | Path | None = None) -> dict[str, Any]:
    """The TOML tables of ``path`` (default ``configs/sitl.toml``; {} when that file is not there)."""
    if not path and not DEFAULT_CONFIG.exists():
        return {}
    return read_toml(path or DEFAULT_CONFIG, "sitl config")


def config_from_mapping(doc: Mapping[str, Any], autopilot: str | None = None) -> SitlConfig:
    """A :class:`SitlConfig` from a parsed TOML document; ConfigError naming the bad key path.

    ``autopilot`` overrides ``sitl.autopilot`` (its ``[px4]`` or ``[ardupilot]`` rules are used).
    """
    if autopilot is not None:
        doc = {**doc, "sitl": {**_table(doc, "sitl"), "autopilot": autopilot}}
    return build(SitlConfig, doc)


def _table(doc: Mapping[str, Any], name: str) -> Mapping[str, Any]:
    table = doc.get(name, {})
    if not isinstance(table, Mapping):
        raise ConfigError(f"{name}: expected a table, got {table!r}")
    return table


def load_sitl_config(path: str | Path | None = None, autopilot: str | None = None) -> SitlConfig:
    """Load ``configs/sitl.toml`` (or ``path``), optionally for another autopilot; ConfigError naming file and key."""
    doc = sitl_document(path)
    try:
        return config_from_mapping(doc, autopilot)
    except ConfigError as exc:
        raise ConfigError(f"{path or DEFAULT_CONFIG}: {exc}") from None
