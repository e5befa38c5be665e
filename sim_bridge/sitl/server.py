"""The SITL vehicle: the plant and the autopilot rules behind an asyncio MAVLink UDP endpoint.

Like PX4 SITL it binds a local UDP port, sends its streams to 127.0.0.1:14540 (the offboard-API
port) and answers whoever talks to it; ``gcs`` adds a second link to 14550. Every timestamp it
sends (time_boot_ms, time_usec, TIMESYNC) is sim time since its boot, and every timer runs on
sim time. The plant advances in fixed control steps, K times faster than real time (``speed``),
or only when told to (``lockstep``). Link faults (loss, delay, jitter, duplication, reordering)
are seeded and counted, in sim seconds. :class:`SitlHandle` runs it in a background thread with
its own event loop; its methods are thread-safe.
"""

from __future__ import annotations

import asyncio
import errno
import heapq
import logging
import math
import random
import threading
import time
import tomllib
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega, common

from sim_bridge.autopilot.modes import px4_custom_mode
from sim_bridge.autopilot.plant import Quadrotor
from sim_bridge.autopilot.rules import (
    FORCE_MAGIC,
    MavResult,
    PlantSample,
    Setpoint,
    Vehicle,
    VehicleRules,
    rules_within_plant,
)
from sim_bridge.world.environment import EnvironmentConfig, load_environment
from sim_bridge.world.params import VehicleParams, load_vehicle_params

log = logging.getLogger(__name__)

#: sim s the real-time loop steps before it reads its sockets again when it is behind
CATCH_UP_BATCH_S = 0.02
#: sim s behind ``speed`` x wall time beyond which the backlog is dropped, not replayed (an ``overrun``): half
#: PX4's COM_OF_LOSS_T, so a replay never ages a setpoint stream past it; a drop makes the sim's clock pause
MAX_LAG_S = 0.5

#: default config shipped with the repository (``configs/sitl.toml``); the built-in defaults equal it.
DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "sitl.toml"

SYSTEM_ID = 1
COMPONENT_ID = 1
#: MAVLink 2 signing epoch (2015-01-01 UTC) in Unix seconds; signing timestamps count 10 us from it.
_SIGNING_EPOCH_S = 1420070400

#: streamed messages: config key -> MAVLink message id.
STREAMS: dict[str, int] = {
    "heartbeat": 0,
    "sys_status": 1,
    "gps_raw_int": 24,
    "attitude": 30,
    "local_position_ned": 32,
    "global_position_int": 33,
    "home_position": 242,
    "extended_sys_state": 245,
}
#: messages a client may ask for once with MAV_CMD_REQUEST_MESSAGE (streams plus AUTOPILOT_VERSION).
REQUESTABLE: frozenset[int] = frozenset({*STREAMS.values(), 148})
MAX_STREAM_HZ = 250.0

# MAV_SYS_STATUS_SENSOR bits reported present, enabled and (when healthy) healthy.
_SENSOR_GYRO, _SENSOR_ACCEL, _SENSOR_MAG, _SENSOR_BARO, _SENSOR_GPS = 1, 2, 4, 8, 32
_SENSOR_CONTROL = 1024 | 2048 | 4096 | 8192 | 16384 | 32768      # rate, attitude, yaw, z, xy, motors
_SENSOR_AHRS, _SENSOR_BATTERY, _SENSOR_PREARM = 0x200000, 0x2000000, 0x10000000
_SENSORS = (_SENSOR_GYRO | _SENSOR_ACCEL | _SENSOR_MAG | _SENSOR_BARO | _SENSOR_GPS | _SENSOR_CONTROL
            | _SENSOR_AHRS | _SENSOR_BATTERY | _SENSOR_PREARM)

#: MAVLink parameters mapped onto the rules: name -> (VehicleRules field, parameter units per rule unit,
#: MAV_PARAM_TYPE). ArduPilot's integer parameters travel as floats, as ArduPilot sends them.
PARAMS: dict[str, dict[str, tuple[str, float, int]]] = {
    "px4": {
        "COM_OF_LOSS_T": ("offboard_loss_timeout_s", 1.0, 9), "COM_DISARM_PRFLT": ("disarm_preflight_s", 1.0, 9),
        "COM_DISARM_LAND": ("disarm_land_s", 1.0, 9), "MIS_TAKEOFF_ALT": ("takeoff_alt_m", 1.0, 9),
        "MPC_TKO_SPEED": ("takeoff_speed_mps", 1.0, 9), "MPC_LAND_SPEED": ("land_speed_mps", 1.0, 9),
        "MPC_XY_CRUISE": ("cruise_speed_mps", 1.0, 9), "RTL_RETURN_ALT": ("rtl_alt_m", 1.0, 9),
    },
    "ardupilot": {
        "GUID_TIMEOUT": ("guided_timeout_s", 1.0, 9), "DISARM_DELAY": ("disarm_preflight_s", 1.0, 2),
        "LAND_SPEED": ("land_speed_mps", 100.0, 4), "RTL_ALT": ("rtl_alt_m", 100.0, 6),
        "PILOT_TKOFF_ALT": ("takeoff_alt_m", 100.0, 9),
    },
}

#: accepted PARAM_SET range of each parameter (parameter units), close to the PX4 and ArduCopter parameter
#: references (lower bounds 0 where the rules refuse 0 themselves); a value outside is refused, as the
#: autopilots refuse it (COM_OF_LOSS_T = 1e38 would switch the offboard-loss failsafe off). PX4's -1
#: ("disabled") for the disarm timers is not modelled.
PARAM_RANGES: dict[str, tuple[float, float]] = {
    "COM_OF_LOSS_T": (0.0, 60.0), "COM_DISARM_PRFLT": (0.0, 20.0), "COM_DISARM_LAND": (0.0, 20.0),
    "MIS_TAKEOFF_ALT": (0.0, 80.0), "MPC_TKO_SPEED": (0.0, 5.0), "MPC_LAND_SPEED": (0.0, 4.0),
    "MPC_XY_CRUISE": (0.0, 20.0), "RTL_RETURN_ALT": (0.0, 150.0),
    "GUID_TIMEOUT": (0.1, 5.0), "DISARM_DELAY": (0.0, 127.0), "LAND_SPEED": (30.0, 200.0),
    "RTL_ALT": (200.0, 300000.0), "PILOT_TKOFF_ALT": (0.0, 1000.0),
}

_EARTH_RADIUS_M = 6378137.0
_CMD_ARM_DISARM, _CMD_DO_SET_MODE, _CMD_NAV_TAKEOFF, _CMD_NAV_LAND, _CMD_NAV_RTL = 400, 176, 22, 21, 20
_CMD_REQUEST_MESSAGE, _CMD_SET_MESSAGE_INTERVAL, _CMD_GET_MESSAGE_INTERVAL = 512, 511, 510
_CMD_REQUEST_AUTOPILOT_CAPABILITIES, _CMD_REBOOT = 520, 246
_MSG_SET_MODE = 11
_FRAMES_RELATIVE_ALT = frozenset({3, 6, 10, 11})   # GLOBAL_RELATIVE_ALT(_INT), GLOBAL_TERRAIN_ALT(_INT)


# ------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class LinkFaults:
    """Link faults for one direction: probabilities in [0, 1], delays in sim seconds."""

    loss: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_delay_s: float = 0.03

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "reorder"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ValueError(f"faults.{name} must be a probability in [0, 1], got {v!r}")
        for name in ("delay_s", "jitter_s", "reorder_delay_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= 60.0):
                raise ValueError(f"faults.{name} must be in [0, 60] s, got {v!r}")


@dataclass(frozen=True)
class SitlConfig:
    """Everything the SITL endpoint needs; defaults are those of ``configs/sitl.toml``.

    Ports: ``local_port`` is bound (0 = any free port), streams go to ``remote_host:remote_port``
    and to every address that sent us a datagram. ``stream_hz`` maps :data:`STREAMS` keys to Hz
    (0 = off until SET_MESSAGE_INTERVAL asks). ``environment``/``vehicle`` are TOML paths ("" = the
    plant's defaults) or ready ``EnvironmentConfig``/``VehicleParams`` objects.
    """

    autopilot: str = "px4"
    bind_host: str = "127.0.0.1"
    local_port: int = 14580
    remote_host: str = "127.0.0.1"
    remote_port: int = 14540
    gcs: bool = False
    gcs_local_port: int = 18570
    gcs_remote_port: int = 14550
    speed: float = 1.0
    lockstep: bool = False
    control_dt_s: float = 0.01
    seed: int = 0
    environment: str | EnvironmentConfig = ""
    vehicle: str | VehicleParams = ""
    signing_key: bytes | None = None
    home_lat_deg: float = 47.397742
    home_lon_deg: float = 8.545594
    home_alt_amsl_m: float = 488.0
    stream_hz: Mapping[str, float] = field(default_factory=lambda: dict(_DEFAULT_STREAM_HZ))
    faults: LinkFaults = LinkFaults()
    rules: VehicleRules | None = None

    def __post_init__(self) -> None:
        if self.autopilot not in ("px4", "ardupilot"):
            raise ValueError(f"autopilot must be 'px4' or 'ardupilot', got {self.autopilot!r}")
        for name in ("local_port", "gcs_local_port"):
            if not (isinstance(getattr(self, name), int) and 0 <= getattr(self, name) <= 65535):
                raise ValueError(f"{name} must be a UDP port in [0, 65535], got {getattr(self, name)!r}")
        for name in ("remote_port", "gcs_remote_port"):
            if not (isinstance(getattr(self, name), int) and 1 <= getattr(self, name) <= 65535):
                raise ValueError(f"{name} must be a UDP port in [1, 65535], got {getattr(self, name)!r}")
        if not (isinstance(self.speed, (int, float)) and math.isfinite(self.speed) and 0.01 <= self.speed <= 1000):
            raise ValueError(f"speed must be in [0.01, 1000], got {self.speed!r}")
        if not (isinstance(self.control_dt_s, (int, float)) and 0.001 <= self.control_dt_s <= 0.05):
            raise ValueError(f"control_dt_s must be in [0.001, 0.05] s, got {self.control_dt_s!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise ValueError(f"seed must be an integer, got {self.seed!r}")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ValueError(f"signing_key must be 32 bytes, got {len(self.signing_key)}")
        for name, lo, hi in (("lat_deg", -90.0, 90.0), ("lon_deg", -180.0, 180.0), ("alt_amsl_m", -1e4, 1e5)):
            value = getattr(self, f"home_{name}")
            if not (isinstance(value, (int, float)) and math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"home.{name} must be in [{lo:g}, {hi:g}], got {value!r}")
        for key, hz in self.stream_hz.items():
            if key not in STREAMS:
                raise ValueError(f"streams.{key}: unknown stream; known: {', '.join(STREAMS)}")
            if not (isinstance(hz, (int, float)) and 0.0 <= hz <= MAX_STREAM_HZ):
                raise ValueError(f"streams.{key} must be in [0, {MAX_STREAM_HZ:g}] Hz, got {hz!r}")
        if self.rules is not None and self.rules.autopilot != self.autopilot:
            raise ValueError(f"rules are for {self.rules.autopilot}, the SITL is {self.autopilot}")

    @property
    def vehicle_rules(self) -> VehicleRules:
        """The autopilot rules in force (the flavour's defaults unless given)."""
        return self.rules or VehicleRules.for_autopilot(self.autopilot)


_DEFAULT_STREAM_HZ: dict[str, float] = {
    "heartbeat": 1.0, "sys_status": 1.0, "extended_sys_state": 5.0, "local_position_ned": 50.0,
    "attitude": 50.0, "global_position_int": 10.0, "gps_raw_int": 5.0, "home_position": 0.5,
}

_SITL_KEYS = {"autopilot": str, "bind_host": str, "local_port": int, "remote_host": str, "remote_port": int,
              "gcs": bool, "gcs_local_port": int, "gcs_remote_port": int, "speed": float, "lockstep": bool,
              "control_dt_s": float, "seed": int, "environment": str, "vehicle": str, "signing_key": str}
_HOME_KEYS = {"lat_deg": float, "lon_deg": float, "alt_amsl_m": float}


def parse_signing_key(text: str) -> bytes:
    """A MAVLink 2 signing key from 64 hex digits; ValueError otherwise."""
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise ValueError("signing key must be 64 hex digits (32 bytes)") from None
    if len(key) != 32:
        raise ValueError(f"signing key must be 32 bytes (64 hex digits), got {len(key)} bytes")
    return key


def _typed(where: str, value: Any, kind: type) -> Any:
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if (kind is int and isinstance(value, bool)) or not isinstance(value, kind):
        raise ValueError(f"{where} must be {kind.__name__}, got {value!r}")
    return value


def _section(doc: Mapping[str, Any], name: str, where: str) -> Mapping[str, Any]:
    sec = doc.get(name, {})
    if not isinstance(sec, Mapping):
        raise ValueError(f"{where}: [{name}] must be a table")
    return sec


def config_from_mapping(doc: Mapping[str, Any], where: str = "sitl config",
                        autopilot: str | None = None) -> SitlConfig:
    """A :class:`SitlConfig` from a parsed TOML document; ValueError naming the bad key path.

    ``autopilot`` overrides ``sitl.autopilot`` (its ``[px4]`` or ``[ardupilot]`` rules are used).
    """
    unknown = set(doc) - {"sitl", "home", "streams", "faults", "px4", "ardupilot"}
    if unknown:
        raise ValueError(f"{where}: unknown table(s) {', '.join(sorted(unknown))}")
    kw: dict[str, Any] = {}
    for key, value in _section(doc, "sitl", where).items():
        if key not in _SITL_KEYS:
            raise ValueError(f"{where}: unknown key sitl.{key}")
        kw[key] = _typed(f"{where}: sitl.{key}", value, _SITL_KEYS[key])
    if autopilot is not None:
        kw["autopilot"] = autopilot
    if "signing_key" in kw:
        try:
            kw["signing_key"] = parse_signing_key(kw["signing_key"]) if kw["signing_key"] else None
        except ValueError as exc:
            raise ValueError(f"{where}: sitl.signing_key: {exc}") from None
    for key, value in _section(doc, "home", where).items():
        if key not in _HOME_KEYS:
            raise ValueError(f"{where}: unknown key home.{key}")
        kw[f"home_{key}"] = _typed(f"{where}: home.{key}", value, float)
    streams = dict(_DEFAULT_STREAM_HZ)
    for key, value in _section(doc, "streams", where).items():
        if key not in STREAMS:
            raise ValueError(f"{where}: unknown key streams.{key}")
        streams[key] = _typed(f"{where}: streams.{key}", value, float)
    kw["stream_hz"] = streams
    fault_names = {f.name for f in fields(LinkFaults)}
    fkw = {}
    for key, value in _section(doc, "faults", where).items():
        if key not in fault_names:
            raise ValueError(f"{where}: unknown key faults.{key}")
        fkw[key] = _typed(f"{where}: faults.{key}", value, float)
    try:
        kw["faults"] = LinkFaults(**fkw)
        flavour = kw.get("autopilot", "px4")
        rule_names = {f.name for f in fields(VehicleRules)} - {"autopilot"}
        for name in ("px4", "ardupilot"):
            rkw: dict[str, Any] = {}
            for key, value in _section(doc, name, where).items():
                if key not in rule_names:
                    raise ValueError(f"unknown key {name}.{key}")
                kind = str if key in ("boot_mode", "prearm_reason", "offboard_loss_action") else float
                rkw[key] = _typed(f"{name}.{key}", value, kind)
            try:
                rules = VehicleRules.for_autopilot(name, **rkw)
            except ValueError as exc:
                raise ValueError(f"[{name}] {exc}") from None
            if name == flavour:
                kw["rules"] = rules
        return SitlConfig(**kw)
    except ValueError as exc:
        msg = str(exc)
        raise ValueError(msg if msg.startswith(where) else f"{where}: {msg}") from None


def load_sitl_config(path: str | Path | None = None, autopilot: str | None = None) -> SitlConfig:
    """Load ``configs/sitl.toml`` (or ``path``), optionally for another autopilot; ValueError naming the bad key."""
    p = Path(path) if path else DEFAULT_CONFIG
    if not path and not p.exists():
        return SitlConfig(autopilot=autopilot or "px4")
    try:
        with open(p, "rb") as fh:
            doc = tomllib.load(fh)
    except OSError as exc:
        raise ValueError(f"{p}: cannot read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{p}: not valid TOML ({exc})") from None
    return config_from_mapping(doc, str(p), autopilot)


# ------------------------------------------------------------------------- link faults
class FaultInjector:
    """Seeded loss, delay + jitter, duplication and reordering of datagrams in one direction (sim s)."""

    def __init__(self, faults: LinkFaults, seed: int) -> None:
        self.faults = faults
        self._rng = random.Random(seed)
        self.cut_until_s = -math.inf
        self.counters: Counter[str] = Counter()

    def cut(self, now_s: float, duration_s: float) -> None:
        """Drop everything for ``duration_s`` sim seconds from ``now_s`` (a 100 % loss)."""
        if not (math.isfinite(duration_s) and duration_s >= 0.0):
            raise ValueError(f"cut duration must be finite and >= 0 s, got {duration_s!r}")
        self.cut_until_s = now_s + duration_s

    def plan(self, now_s: float) -> list[float]:
        """Release times (sim s) of the copies of one datagram; empty when it is dropped."""
        f = self.faults
        if now_s < self.cut_until_s:
            self.counters["cut"] += 1
            return []
        rng = self._rng
        if f.loss and rng.random() < f.loss:
            self.counters["dropped"] += 1
            return []
        copies = 2 if f.duplicate and rng.random() < f.duplicate else 1
        if copies == 2:
            self.counters["duplicated"] += 1
        out = []
        for _ in range(copies):
            d = f.delay_s + (rng.uniform(0.0, f.jitter_s) if f.jitter_s else 0.0)
            if f.reorder and rng.random() < f.reorder:
                d += f.reorder_delay_s
                self.counters["reordered"] += 1
            if d > 0.0:
                self.counters["delayed"] += 1
            out.append(now_s + d)
        self.counters["passed"] += 1
        return out


# ------------------------------------------------------------------------- state snapshot
@dataclass(frozen=True)
class VehicleState:
    """A snapshot of the SITL vehicle (sim time s, NED m, m/s, rad)."""

    t_s: float
    boot_s: float
    mode: str
    armed: bool
    landed: bool
    landed_state: str
    pos_ned_m: tuple[float, float, float]
    vel_ned_mps: tuple[float, float, float]
    euler_rad: tuple[float, float, float]
    wind_ned_mps: tuple[float, float, float]

    @property
    def alt_m(self) -> float:
        """Altitude above home, m (= -z)."""
        return -self.pos_ned_m[2]


# ------------------------------------------------------------------------- the endpoint
class _Writer:
    """File-like sink for pymavlink's encoder: hands each packed frame to the endpoint."""

    def __init__(self, ep: _Endpoint) -> None:
        self._ep = ep

    def write(self, buf: bytes) -> None:
        self._ep.sitl.transmit(self._ep, bytes(buf))


class _Endpoint(asyncio.DatagramProtocol):
    """One UDP link (offboard or GCS): its socket, peers, encoder, parser and stream schedule."""

    def __init__(self, sitl: Sitl, name: str, link_id: int, remote: tuple[str, int]) -> None:
        self.sitl = sitl
        self.name = name
        self.link_id = link_id
        self.peers: list[tuple[str, int]] = [remote]
        self.transport: asyncio.DatagramTransport | None = None
        self.tx: Any = None
        self.rx: Any = None
        self.intervals: dict[int, float] = {}
        self.next_t: dict[int, float] = {}
        self.reset()

    def reset(self) -> None:
        """New encoder/parser and default stream schedule (at start and after a reboot)."""
        cfg = self.sitl.config
        dialect = self.sitl.dialect
        self.tx = dialect.MAVLink(_Writer(self), srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        self.rx = dialect.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        self.rx.robust_parsing = True
        if cfg.signing_key is not None:
            self.tx.signing.secret_key = cfg.signing_key
            self.tx.signing.link_id = self.link_id
            self.tx.signing.sign_outgoing = True
            self.tx.signing.timestamp = int((time.time() - _SIGNING_EPOCH_S) * 1e5)
            self.rx.signing.secret_key = cfg.signing_key
            self.rx.signing.allow_unsigned_callback = _allow_unsigned
        now = self.sitl.t_s
        self.intervals = {mid: (1.0 / cfg.stream_hz[k] if cfg.stream_hz.get(k, 0.0) > 0 else 0.0)
                          for k, mid in STREAMS.items()}
        self.next_t = {mid: now for mid in STREAMS.values()}

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.sitl.on_datagram(self, data, addr)

    def error_received(self, exc: Exception) -> None:
        self.sitl.counters["tx_errors"] += 1
        log.debug("%s link: %s", self.name, exc)

    def send_to(self, buf: bytes, peer: tuple[str, int]) -> None:
        """Send one datagram now (a delayed one may find the socket closed at shutdown)."""
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(buf, peer)

    def learn(self, addr: tuple[str, int]) -> None:
        """Answer whoever talks to us: add the sender to the peers (at most 8, oldest learned dropped)."""
        if addr in self.peers:
            return
        self.peers.append(addr)
        if len(self.peers) > 8:
            del self.peers[1]


def _allow_unsigned(mav: Any, msg_id: int) -> bool:
    """With signing on, only HEARTBEAT may arrive unsigned (a GCS's heartbeats)."""
    return msg_id == 0


class Sitl:
    """The SITL vehicle inside one asyncio loop: plant + :class:`Vehicle` + UDP endpoints."""

    def __init__(self, config: SitlConfig) -> None:
        self.config = config
        self.dialect = ardupilotmega if config.autopilot == "ardupilot" else common
        self.counters: Counter[str] = Counter()
        self.params = (config.vehicle if isinstance(config.vehicle, VehicleParams)
                       else load_vehicle_params(config.vehicle or None))
        self.environment = (config.environment if isinstance(config.environment, EnvironmentConfig)
                            else load_environment(config.environment or None))
        self.plant = Quadrotor(self.params, self.environment, seed=config.seed)
        self.t_s = float(self.plant.t_s)
        self._sample = self._read_plant()
        self.rules = rules_within_plant(config.vehicle_rules, self.params)
        self.vehicle = Vehicle(self.rules, boot_t_s=self.t_s, sample=self._sample)
        self.rx_faults = FaultInjector(config.faults, config.seed * 2 + 1)
        self.tx_faults = FaultInjector(config.faults, config.seed * 2 + 2)
        self._queue: list[tuple[float, int, Callable[[], None]]] = []
        self._queue_seq = 0
        self.endpoints: list[_Endpoint] = []
        self._speed = float(config.speed)
        self._rebase = True

    # ------------------------------------------------------------ lifecycle
    async def open(self) -> None:
        """Bind the UDP sockets of the offboard link (and the GCS link when configured).

        A taken local port falls back to any free port: the vehicle sends first, so clients find it.
        """
        cfg = self.config
        loop = asyncio.get_running_loop()
        links = [("offboard", cfg.local_port, (cfg.remote_host, cfg.remote_port))]
        if cfg.gcs:
            links.append(("gcs", cfg.gcs_local_port, (cfg.remote_host, cfg.gcs_remote_port)))
        for i, (name, port, remote) in enumerate(links):
            ep = _Endpoint(self, name, i, remote)
            try:
                await loop.create_datagram_endpoint(lambda ep=ep: ep, local_addr=(cfg.bind_host, port))
            except OSError as exc:
                if port == 0 or exc.errno != errno.EADDRINUSE:
                    raise
                log.warning("%s link: port %d is taken, binding any free port (clients hear us first)", name, port)
                await loop.create_datagram_endpoint(lambda ep=ep: ep, local_addr=(cfg.bind_host, 0))
            self.endpoints.append(ep)
            log.info("%s link: bound %s:%d, streaming to %s:%d", name, cfg.bind_host, self.local_ports[i], *remote)

    @property
    def local_ports(self) -> list[int]:
        """The bound UDP ports, offboard link first."""
        return [ep.transport.get_extra_info("sockname")[1] for ep in self.endpoints if ep.transport]

    def close(self) -> None:
        """Close the sockets and log the counters."""
        for ep in self.endpoints:
            if ep.transport is not None:
                ep.transport.close()
        log.info("SITL stopped at t=%.2f s; counters: %s", self.t_s, dict(sorted(self.all_counters().items())))

    def all_counters(self) -> dict[str, int]:
        """Every counter: link and parser (rx_*, tx_*, setpoints_*) plus fault counters (faults_rx_*, faults_tx_*)."""
        out = dict(self.counters)
        out.update({f"faults_rx_{k}": v for k, v in self.rx_faults.counters.items()})
        out.update({f"faults_tx_{k}": v for k, v in self.tx_faults.counters.items()})
        return out

    def set_speed(self, speed: float) -> None:
        """Change the real-time factor K (sim seconds per wall second)."""
        if not (math.isfinite(speed) and 0.01 <= speed <= 1000.0):
            raise ValueError(f"speed must be in [0.01, 1000], got {speed!r}")
        self._speed = float(speed)
        self._rebase = True

    def reboot(self) -> None:
        """Restart the autopilot: new boot time, disarmed, boot mode, default streams; the plant keeps flying."""
        self.vehicle = Vehicle(self.rules, boot_t_s=self.t_s, sample=self._sample)
        for ep in self.endpoints:
            ep.reset()
        self.counters["reboots"] += 1
        log.info("autopilot rebooted at t=%.2f s", self.t_s)

    async def run(self, stop: asyncio.Event, until_s: float | None = None) -> None:
        """Advance the sim against the wall clock scaled by ``speed`` until ``stop`` is set or sim time ``until_s``.

        Behind the wall clock (the thread was descheduled, or a step costs too much) it catches up
        in batches of ``CATCH_UP_BATCH_S``, reading its sockets between them, and drops a backlog
        beyond ``MAX_LAG_S`` (counted in ``overruns``): replaying a long stall at once would age
        every peer's stream by it in no wall time at all, and trip the offboard-loss failsafe on
        setpoints that were sent on time.
        """
        loop = asyncio.get_running_loop()
        dt = self.config.control_dt_s
        batch = max(1, round(CATCH_UP_BATCH_S / dt))
        wall0 = sim0 = 0.0
        while not stop.is_set() and (until_s is None or self.t_s < until_s - 0.5 * dt):
            if self._rebase:
                wall0, sim0, self._rebase = loop.time(), self.t_s, False
            target = sim0 + (loop.time() - wall0) * self._speed
            if until_s is not None:
                target = min(target, until_s)
            n = 0
            while self.t_s + 0.5 * dt <= target and n < batch:
                self.step()
                n += 1
            if target - self.t_s > MAX_LAG_S:
                if not self.counters["overruns"]:
                    log.info("the sim fell %.2f s behind speed x%g: backlog dropped (each time counted in overruns)",
                             target - self.t_s, self._speed)
                self.counters["overruns"] += 1
                self._rebase = True
            wait = (self.t_s + dt - target) / self._speed
            if wait <= 0.0:
                await asyncio.sleep(0)          # still behind: read the sockets, then the next batch
                continue
            try:
                await asyncio.wait_for(stop.wait(), timeout=wait)
            except TimeoutError:
                pass

    async def advance(self, n: int) -> None:
        """Lockstep: ``n`` control steps, letting received datagrams in between steps."""
        for _ in range(n):
            self.step()
            await asyncio.sleep(0)

    # ------------------------------------------------------------ the control step
    def _read_plant(self) -> PlantSample:
        q = self.plant
        p = tuple(float(v) for v in q.measured_pos_ned_m())
        v = tuple(float(x) for x in q.vel_ned_mps)
        return PlantSample(float(q.t_s), p, v, float(q.euler_rad[2]), bool(q.on_ground))  # type: ignore[arg-type]

    def step(self) -> None:
        """One control step: due datagrams, autopilot, plant, STATUSTEXTs, due streams.

        The autopilot's command is held over the step; the plant is advanced in pieces (whole
        plant substeps) up to each stream's due time, so streams faster than the control rate
        (up to 250 Hz) carry fresh samples.
        """
        self._release_due()
        act = self.vehicle.step(self.t_s, self._sample)
        self._flush_statustext()
        h = self.params.substep_s
        t_end = self.t_s + self.config.control_dt_s
        while self.t_s < t_end - 0.5 * h:
            due = min((t for ep in self.endpoints for mid, t in ep.next_t.items() if ep.intervals[mid] > 0.0),
                      default=t_end)
            piece = max(1, round((min(max(due, self.t_s), t_end) - self.t_s) / h)) * h
            self.plant.step(vel_sp_ned_mps=act.vel_sp_ned_mps, dt_s=piece,
                            yaw_sp_rad=act.yaw_sp_rad, motors_on=act.motors_on)
            self.t_s = float(self.plant.t_s)
            self._sample = self._read_plant()
            self._send_due_streams()

    def _send_due_streams(self) -> None:
        for ep in self.endpoints:
            for mid, interval in ep.intervals.items():
                if interval > 0.0 and ep.next_t[mid] <= self.t_s + 1e-9:
                    self._send_message(ep, mid)
                    nxt = ep.next_t[mid] + interval
                    ep.next_t[mid] = nxt if nxt > self.t_s + 1e-9 else self.t_s + interval

    def state(self) -> VehicleState:
        """A snapshot of the vehicle now."""
        q = self.plant
        v = self.vehicle
        return VehicleState(
            t_s=self.t_s, boot_s=v.boot_time_s(self.t_s), mode=v.mode.name, armed=v.armed, landed=v.landed,
            landed_state=v.landed_state.name,
            pos_ned_m=tuple(float(x) for x in q.pos_ned_m),  # type: ignore[arg-type]
            vel_ned_mps=tuple(float(x) for x in q.vel_ned_mps),  # type: ignore[arg-type]
            euler_rad=tuple(float(x) for x in q.euler_rad),  # type: ignore[arg-type]
            wind_ned_mps=tuple(float(x) for x in q.wind_ned_mps),  # type: ignore[arg-type]
        )

    def _schedule(self, release_t: float, fn: Callable[[], None]) -> None:
        self._queue_seq += 1
        heapq.heappush(self._queue, (release_t, self._queue_seq, fn))

    def _release_due(self) -> None:
        while self._queue and self._queue[0][0] <= self.t_s + 1e-9:
            heapq.heappop(self._queue)[2]()

    # ------------------------------------------------------------ transmit
    def transmit(self, ep: _Endpoint, buf: bytes) -> None:
        """Send one frame to every peer of ``ep`` through the outgoing fault injector."""
        if ep.transport is None:
            return
        self.counters["tx_messages"] += 1
        for peer in ep.peers:
            for release in self.tx_faults.plan(self.t_s):
                if release <= self.t_s:
                    ep.send_to(buf, peer)
                else:
                    self._schedule(release, lambda ep=ep, peer=peer: ep.send_to(buf, peer))

    def _boot_ms(self) -> int:
        return int(self.vehicle.boot_time_s(self.t_s) * 1000.0) & 0xFFFFFFFF

    def _boot_us(self) -> int:
        return int(self.vehicle.boot_time_s(self.t_s) * 1e6)

    def _latlon(self, north_m: float, east_m: float) -> tuple[int, int]:
        cfg = self.config
        lat = cfg.home_lat_deg + math.degrees(north_m / _EARTH_RADIUS_M)
        lon = cfg.home_lon_deg + math.degrees(east_m / (_EARTH_RADIUS_M * math.cos(math.radians(cfg.home_lat_deg))))
        return int(round(lat * 1e7)), int(round(lon * 1e7))

    def _heartbeat_fields(self) -> tuple[int, int, int, int]:
        """(autopilot, base_mode, custom_mode, system_status) for HEARTBEAT."""
        v = self.vehicle
        base = 1 | 16 | 8  # custom mode enabled, stabilised, guided
        if v.mode.behaviour in ("takeoff", "land", "rtl", "hold") and self.config.autopilot == "px4":
            base |= 4
        if v.armed:
            base |= 128
        status = 4 if v.armed else 3  # MAV_STATE_ACTIVE / STANDBY
        autopilot = 3 if self.config.autopilot == "ardupilot" else 12
        return autopilot, base, v.mode.custom_mode, status

    def _send_message(self, ep: _Endpoint, mid: int) -> None:
        """Encode and send message ``mid`` on ``ep`` from the current state."""
        m = ep.tx
        s = self._sample
        t_ms = self._boot_ms()
        if mid == 0:
            autopilot, base, custom, status = self._heartbeat_fields()
            m.heartbeat_send(2, autopilot, base, custom, status)  # MAV_TYPE_QUADROTOR
        elif mid == 1:
            healthy = not self.vehicle.prearm_failure(self.t_s)
            health = _SENSORS if healthy else _SENSORS & ~(_SENSOR_GPS | _SENSOR_PREARM)
            m.sys_status_send(_SENSORS, _SENSORS, health, 200, 16200, 500, 90, 0, 0, 0, 0, 0, 0)
        elif mid == 245:
            m.extended_sys_state_send(0, int(self.vehicle.landed_state))
        elif mid == 32:
            m.local_position_ned_send(t_ms, *s.pos_ned_m, *s.vel_ned_mps)
        elif mid == 30:
            e = self.plant.euler_rad
            w = self.plant.rates_body_radps
            m.attitude_send(t_ms, float(e[0]), float(e[1]), float(e[2]), float(w[0]), float(w[1]), float(w[2]))
        elif mid == 33:
            lat, lon = self._latlon(s.pos_ned_m[0], s.pos_ned_m[1])
            alt_mm = int(round((self.config.home_alt_amsl_m - s.pos_ned_m[2]) * 1000.0))
            hdg = int(round(math.degrees(s.yaw_rad) % 360.0 * 100.0)) % 36000
            m.global_position_int_send(t_ms, lat, lon, alt_mm, int(round(-s.pos_ned_m[2] * 1000.0)),
                                       *(_clamp_i16(v * 100.0) for v in s.vel_ned_mps), hdg)
        elif mid == 24:
            lat, lon = self._latlon(s.pos_ned_m[0], s.pos_ned_m[1])
            alt_mm = int(round((self.config.home_alt_amsl_m - s.pos_ned_m[2]) * 1000.0))
            gs = math.hypot(s.vel_ned_mps[0], s.vel_ned_mps[1])
            cog = int(round(math.degrees(math.atan2(s.vel_ned_mps[1], s.vel_ned_mps[0])) % 360.0 * 100.0)) % 36000
            fix = 3 if not self.vehicle.prearm_failure(self.t_s) else 0
            m.gps_raw_int_send(self._boot_us(), fix, lat, lon, alt_mm, 80, 120, min(int(gs * 100), 65534), cog, 12)
        elif mid == 242:
            lat, lon = self._latlon(0.0, 0.0)
            m.home_position_send(lat, lon, int(round(self.config.home_alt_amsl_m * 1000.0)), 0.0, 0.0, 0.0,
                                 [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self._boot_us())
        elif mid == 148:
            # MAV_PROTOCOL_CAPABILITY: mission float, param float, mission int, command int,
            # set position target local NED, set position target global int, MAVLink 2, ...
            caps = 0x1 | 0x4 | 0x8 | 0x40 | 0x80 | 0x100 | 0x2000 | 0x4000
            major, minor = (1, 15) if self.config.autopilot == "px4" else (4, 6)
            version = major << 24 | minor << 16 | 255             # release type 255 = official
            m.autopilot_version_send(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x5E5AF2C000000001)

    def _flush_statustext(self) -> None:
        for severity, text in self.vehicle.pop_messages():
            log.info("STATUSTEXT %s", text)
            for ep in self.endpoints:
                ep.tx.statustext_send(int(severity), text.encode()[:50])

    # ------------------------------------------------------------ receive
    def on_datagram(self, ep: _Endpoint, data: bytes, addr: tuple[str, int]) -> None:
        """One received datagram: learn the peer, pass it through the incoming faults, then parse it."""
        self.counters["rx_datagrams"] += 1
        ep.learn(addr)
        for release in self.rx_faults.plan(self.t_s):
            if release <= self.t_s:
                self._parse(ep, data)
            else:
                self._schedule(release, lambda: self._parse(ep, data))

    def _parse(self, ep: _Endpoint, data: bytes) -> None:
        """Parse one datagram on its own (a parser left mid-frame never swallows the next) and dispatch it."""
        rx = ep.rx
        rx.buf = bytearray()
        rx.buf_index = 0
        rx.expected_length = 8
        rx.have_prefix_error = False
        try:
            msgs = rx.parse_buffer(data) or []
        except Exception as exc:  # noqa: BLE001 - pymavlink raises assorted errors on hostile input
            self.counters["rx_bad_frame"] += 1
            log.debug("undecodable datagram: %s", exc)
            return
        if rx.buf_len() > 0:
            self.counters["rx_truncated"] += 1
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                reason = str(getattr(msg, "reason", ""))
                if "signature" in reason:
                    signed = len(msg.data) > 2 and msg.data[0] == 253 and (msg.data[2] & 1)
                    self.counters["rx_bad_signature" if signed else "rx_unsigned_rejected"] += 1
                elif "CRC" in reason:
                    self.counters["rx_bad_crc"] += 1
                else:
                    self.counters["rx_bad_frame"] += 1
                continue
            if kind == "UNKNOWN" or kind.startswith("UNKNOWN_"):
                self.counters["rx_unknown_id"] += 1
                continue
            self.counters["rx_messages"] += 1
            try:
                self._dispatch(ep, msg, kind)
            except (ValueError, OverflowError, TypeError) as exc:
                self.counters["rx_bad_values"] += 1
                log.debug("dropped %s: %s", kind, exc)
        self._flush_statustext()

    def _for_us(self, msg: Any) -> bool:
        ok = msg.target_system in (0, SYSTEM_ID) and getattr(msg, "target_component", 0) in (0, COMPONENT_ID)
        if not ok:
            self.counters["rx_wrong_target"] += 1
        return ok

    def _dispatch(self, ep: _Endpoint, msg: Any, kind: str) -> None:
        if kind == "HEARTBEAT":
            return
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            if self._for_us(msg):
                self._command(ep, msg, kind == "COMMAND_INT")
        elif kind == "SET_MODE":
            if msg.target_system in (0, SYSTEM_ID):
                result = self._set_mode(int(msg.base_mode), int(msg.custom_mode), None)
                self._ack(ep, msg, _MSG_SET_MODE, result)
            else:
                self.counters["rx_wrong_target"] += 1
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_us(msg):
                sp = Setpoint(int(msg.coordinate_frame), int(msg.type_mask), (msg.x, msg.y, msg.z),
                              (msg.vx, msg.vy, msg.vz), msg.yaw, msg.yaw_rate)
                res = self.vehicle.setpoint(self.t_s, sp)
                self.counters[f"setpoints_{res.name.lower()}"] += 1
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:
                ep.tx.timesync_send(int(self.vehicle.boot_time_s(self.t_s) * 1e9), msg.ts1)
        elif kind in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            if self._for_us(msg):
                self._param(ep, msg, kind)
        elif kind == "MISSION_REQUEST_LIST":
            if self._for_us(msg):
                ep.tx.mission_count_send(msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type)
        else:
            self.counters["rx_ignored"] += 1

    def _param(self, ep: _Endpoint, msg: Any, kind: str) -> None:
        """PARAM_REQUEST_LIST / _READ / _SET on the rules (:data:`PARAMS`); a refused set echoes the old value."""
        table = PARAMS[self.config.autopilot]
        names = list(table)
        if kind == "PARAM_REQUEST_LIST":
            for name in names:
                self._send_param(ep, name)
            return
        if kind == "PARAM_REQUEST_READ":
            name = names[msg.param_index] if 0 <= msg.param_index < len(names) else str(msg.param_id)
            if name in table:
                self._send_param(ep, name)
            return
        name = str(msg.param_id)
        if name not in table:
            self.counters["rx_unknown_param"] += 1
            return
        field_name, scale, _ = table[name]
        try:
            lo, hi = PARAM_RANGES[name]
            if not (math.isfinite(msg.param_value) and lo <= msg.param_value <= hi):
                raise ValueError(f"{name} must be in [{lo:g}, {hi:g}], got {msg.param_value!r}")
            new = replace(self.rules, **{field_name: float(msg.param_value) / scale})
        except ValueError as exc:
            self.counters["rx_bad_values"] += 1
            log.info("PARAM_SET refused: %s", exc)
        else:
            self.rules = rules_within_plant(new, self.params)
            self.vehicle.rules = self.rules
        self._send_param(ep, name)

    def _send_param(self, ep: _Endpoint, name: str) -> None:
        table = PARAMS[self.config.autopilot]
        field_name, scale, mav_type = table[name]
        value = getattr(self.rules, field_name) * scale
        ep.tx.param_value_send(name.encode(), float(round(value) if mav_type != 9 else value), mav_type,
                               len(table), list(table).index(name))

    def _ack(self, ep: _Endpoint, msg: Any, command: int, result: MavResult) -> None:
        self._flush_statustext()
        self.counters[f"ack_{result.name.lower()}"] += 1
        ep.tx.command_ack_send(command, int(result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _set_mode(self, base_mode: int, custom_a: int, custom_b: int | None) -> MavResult:
        """Mode change; PX4 gives (main, sub) in DO_SET_MODE, a packed custom_mode in SET_MODE (custom_b None)."""
        if not base_mode & 1:
            return MavResult.DENIED
        packed = custom_b is None or self.config.autopilot == "ardupilot"
        custom = custom_a if packed else px4_custom_mode(custom_a, custom_b or 0)
        return self.vehicle.set_mode(self.t_s, self.vehicle.mode_by_custom(custom)).result

    def _command(self, ep: _Endpoint, msg: Any, is_int: bool) -> None:
        """COMMAND_LONG / COMMAND_INT: act and answer with COMMAND_ACK (UNSUPPORTED for what we do not know)."""
        cmd = int(msg.command)
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x if is_int else msg.param5,
             msg.y if is_int else msg.param6, msg.z if is_int else msg.param7]
        v = self.vehicle
        t = self.t_s
        result = MavResult.UNSUPPORTED
        if cmd == _CMD_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                result = MavResult.DENIED
                self.counters["rx_bad_values"] += 1
            else:
                force = math.isfinite(p[1]) and int(p[1]) == FORCE_MAGIC
                result = (v.arm(t, force) if p[0] == 1.0 else v.disarm(t, force)).result
        elif cmd == _CMD_DO_SET_MODE:
            if not all(math.isfinite(x) and 0 <= x < 256 for x in (p[0], p[1], p[2] if math.isfinite(p[2]) else 0.0)):
                result = MavResult.DENIED
                self.counters["rx_bad_values"] += 1
            else:
                result = self._set_mode(int(p[0]), int(p[1]), int(p[2]) if math.isfinite(p[2]) else 0)
        elif cmd == _CMD_NAV_TAKEOFF:
            result = self._takeoff(p[6], is_int and int(msg.frame) in _FRAMES_RELATIVE_ALT)
        elif cmd == _CMD_NAV_LAND:
            result = v.land(t).result
        elif cmd == _CMD_NAV_RTL:
            result = v.return_to_launch(t).result
        elif cmd in (_CMD_REQUEST_MESSAGE, _CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            mid = 148 if cmd == _CMD_REQUEST_AUTOPILOT_CAPABILITIES else (int(p[0]) if math.isfinite(p[0]) else -1)
            result = MavResult.ACCEPTED if mid in REQUESTABLE else MavResult.UNSUPPORTED
            self._ack(ep, msg, cmd, result)
            if result == MavResult.ACCEPTED:
                self._send_message(ep, mid)
            return
        elif cmd == _CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(ep, p[0], p[1])
        elif cmd == _CMD_GET_MESSAGE_INTERVAL:
            mid = int(p[0]) if math.isfinite(p[0]) else -1
            result = MavResult.ACCEPTED if mid in ep.intervals else MavResult.UNSUPPORTED
            self._ack(ep, msg, cmd, result)
            if result == MavResult.ACCEPTED:
                iv = ep.intervals[mid]
                ep.tx.message_interval_send(mid, int(iv * 1e6) if iv > 0 else -1)
            return
        elif cmd == _CMD_REBOOT:
            if p[0] != 1.0:
                result = MavResult.UNSUPPORTED
            elif v.armed:
                result = MavResult.DENIED
            else:
                self._ack(ep, msg, cmd, MavResult.ACCEPTED)
                self.reboot()
                return
        self._ack(ep, msg, cmd, result)

    def _takeoff(self, param7: float, relative: bool) -> MavResult:
        """NAV_TAKEOFF: ArduPilot's param7 is above home; PX4's is AMSL (NaN = MIS_TAKEOFF_ALT).

        PX4 raises a target less than 1 m above home to 1 m rather than refusing it.
        """
        if math.isfinite(param7) and abs(param7) > 1e5:
            self.counters["rx_bad_values"] += 1
            return MavResult.DENIED
        alt: float | None
        if not math.isfinite(param7):
            alt = None
        elif self.config.autopilot == "ardupilot" or relative:
            alt = float(param7)
        else:
            alt = float(param7) - self.config.home_alt_amsl_m
        return self.vehicle.takeoff(self.t_s, alt).result

    def _set_interval(self, ep: _Endpoint, p_id: float, p_us: float) -> MavResult:
        """SET_MESSAGE_INTERVAL: -1 off, 0 default, else the interval in us (capped at 250 Hz)."""
        if not (math.isfinite(p_id) and math.isfinite(p_us)):
            self.counters["rx_bad_values"] += 1
            return MavResult.DENIED
        mid = int(p_id)
        if mid not in ep.intervals:
            return MavResult.UNSUPPORTED
        us = int(p_us)
        if us == -1:
            ep.intervals[mid] = 0.0
        elif us == 0:
            key = next(k for k, m in STREAMS.items() if m == mid)
            hz = self.config.stream_hz.get(key, 0.0)
            ep.intervals[mid] = 1.0 / hz if hz > 0 else 0.0
        elif us > 0:
            ep.intervals[mid] = max(us * 1e-6, 1.0 / MAX_STREAM_HZ)
        else:
            self.counters["rx_bad_values"] += 1
            return MavResult.DENIED
        ep.next_t[mid] = self.t_s
        return MavResult.ACCEPTED


def _clamp_i16(x: float) -> int:
    return int(max(-32768, min(32767, round(x))))


# ------------------------------------------------------------------------- the threaded handle
class FaultControl:
    """Run-time control of the link faults of a running SITL (thread-safe)."""

    def __init__(self, handle: SitlHandle) -> None:
        self._h = handle

    def set(self, direction: str = "both", **changes: float) -> LinkFaults:
        """Change fault fields (loss, delay_s, jitter_s, duplicate, reorder, reorder_delay_s).

        ``direction`` is "rx" (towards the vehicle), "tx" (from it) or "both".
        """
        if direction not in ("rx", "tx", "both"):
            raise ValueError(f"direction must be 'rx', 'tx' or 'both', got {direction!r}")
        unknown = set(changes) - {f.name for f in fields(LinkFaults)}
        if unknown:
            raise ValueError(f"unknown fault field(s): {', '.join(sorted(unknown))}")

        def apply(s: Sitl) -> LinkFaults:
            injectors = {"rx": [s.rx_faults], "tx": [s.tx_faults], "both": [s.rx_faults, s.tx_faults]}[direction]
            new = replace(injectors[0].faults, **changes)
            for inj in injectors:
                inj.faults = replace(inj.faults, **changes)
            return new
        return self._h.call(apply)

    def get(self, direction: str = "rx") -> LinkFaults:
        """The faults in force in one direction ("rx" = towards the vehicle, "tx" = from it)."""
        if direction not in ("rx", "tx"):
            raise ValueError(f"direction must be 'rx' or 'tx', got {direction!r}")
        return self._h.call(lambda s: (s.rx_faults if direction == "rx" else s.tx_faults).faults)

    def clear(self) -> None:
        """No faults in either direction."""
        self._h.call(lambda s: [setattr(i, "faults", LinkFaults()) for i in (s.rx_faults, s.tx_faults)])


class SitlHandle:
    """A SITL vehicle in a background thread with its own asyncio loop; every method is thread-safe."""

    def __init__(self, config: SitlConfig) -> None:
        self.config = config
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sitl: Sitl | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.ports: list[int] = []
        self.final_counters: dict[str, int] = {}
        self.faults = FaultControl(self)

    # ------------------------------------------------------------ lifecycle
    def start(self, timeout_s: float = 10.0) -> SitlHandle:
        """Start the thread, bind the sockets, and return once the vehicle is up."""
        self._thread = threading.Thread(target=self._main, name="esaf2c-sitl", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise TimeoutError("SITL did not start in time")
        if self._error is not None:
            raise self._error
        return self

    def _main(self) -> None:
        asyncio.run(self._amain())

    async def _amain(self) -> None:
        try:
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            self._sitl = Sitl(self.config)
            await self._sitl.open()
            self.ports = self._sitl.local_ports
        except Exception as exc:  # noqa: BLE001 - reported to the starting thread
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        try:
            if self.config.lockstep:
                await self._stop.wait()
            else:
                await self._sitl.run(self._stop)
        finally:
            self.final_counters = self._sitl.all_counters()
            self._sitl.close()

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop the loop, close the sockets, join the thread (idempotent)."""
        if self._loop is not None and self._stop is not None and self._thread and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
            self._thread.join(timeout_s)

    def __enter__(self) -> SitlHandle:
        return self.start() if self._thread is None else self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------ calls into the loop
    def call(self, fn: Callable[[Sitl], Any], timeout_s: float = 10.0) -> Any:
        """Run ``fn(sitl)`` in the SITL's thread and return its result."""
        if self._loop is None or self._sitl is None or not (self._thread and self._thread.is_alive()):
            raise RuntimeError("SITL is not running")
        sitl = self._sitl

        async def run() -> Any:
            return fn(sitl)
        return asyncio.run_coroutine_threadsafe(run(), self._loop).result(timeout_s)

    @property
    def url(self) -> str:
        """What a client passes (MAVSDK/pymavlink): it listens where the SITL sends, like PX4 SITL's 14540."""
        return f"udpin://{self.config.remote_host}:{self.config.remote_port}"

    @property
    def vehicle_address(self) -> tuple[str, int]:
        """(host, port) the SITL's offboard link is bound to."""
        return (self.config.bind_host, self.ports[0])

    @property
    def environment(self) -> EnvironmentConfig:
        """The disturbances the plant flies in (wind, ground effect, noise)."""
        return self.call(lambda s: s.environment)

    def state(self) -> VehicleState:
        """Snapshot: mode name, armed, landed, pos_ned_m, vel_ned_mps, wind_ned_mps, t_s (sim), ..."""
        return self.call(lambda s: s.state())

    @property
    def counters(self) -> dict[str, int]:
        """Link, parser, setpoint, ACK and fault counters (a copy)."""
        if self._sitl is not None and self._thread is not None and not self._thread.is_alive():
            return dict(self.final_counters)
        return self.call(lambda s: s.all_counters())

    def cut_link(self, duration_s: float, direction: str = "both") -> None:
        """Drop every datagram for ``duration_s`` sim seconds ("rx", "tx" or "both")."""
        if direction not in ("rx", "tx", "both"):
            raise ValueError(f"direction must be 'rx', 'tx' or 'both', got {direction!r}")

        def apply(s: Sitl) -> None:
            for inj, d in ((s.rx_faults, "rx"), (s.tx_faults, "tx")):
                if direction in (d, "both"):
                    inj.cut(s.t_s, duration_s)
        self.call(apply)

    def restart(self) -> None:
        """Reboot the autopilot mid-flight: new boot time, state reset (the plant keeps its motion)."""
        self.call(lambda s: s.reboot())

    def set_speed(self, speed: float) -> None:
        """Change the real-time factor K."""
        self.call(lambda s: s.set_speed(speed))

    def step(self, n: int = 1) -> VehicleState:
        """Lockstep only: advance ``n`` control steps and return the state after them."""
        if not self.config.lockstep:
            raise ValueError("step() needs a lockstep SITL (lockstep=True)")
        if not (isinstance(n, int) and n >= 0):
            raise ValueError(f"n must be an integer >= 0, got {n!r}")
        if self._loop is None or self._sitl is None:
            raise RuntimeError("SITL is not running")
        sitl = self._sitl

        async def run() -> VehicleState:
            await sitl.advance(n)
            return sitl.state()
        return asyncio.run_coroutine_threadsafe(run(), self._loop).result(max(10.0, n * 0.01))

    def advance(self, sim_s: float) -> VehicleState:
        """Lockstep only: advance ``sim_s`` seconds of sim time."""
        return self.step(max(0, int(round(sim_s / self.config.control_dt_s))))

    def wait_until(self, pred: Callable[[VehicleState], bool], timeout_s: float,
                   poll_s: float = 0.02) -> VehicleState:
        """Wait (bounded) until ``pred(state)`` holds; ``timeout_s`` is sim seconds. TimeoutError otherwise.

        In lockstep the wait steps the sim itself; otherwise it polls, with a wall-clock bound of
        ``timeout_s / speed`` plus 5 s in case the sim stalls.
        """
        st = self.state()
        t_end = st.t_s + timeout_s
        if self.config.lockstep:
            chunk = max(1, int(round(poll_s / self.config.control_dt_s)))
            while not pred(st):
                if st.t_s >= t_end:
                    raise TimeoutError(f"condition not met within {timeout_s} s sim; last state {st}")
                st = self.step(chunk)
            return st
        wall_end = time.monotonic() + timeout_s / self.config.speed + 5.0
        while not pred(st):
            if st.t_s >= t_end or time.monotonic() > wall_end:
                raise TimeoutError(f"condition not met within {timeout_s} s sim; last state {st}")
            time.sleep(poll_s)
            st = self.state()
        return st
