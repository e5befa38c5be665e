"""The app's TOML config: link, loop, vehicle limits, mission, failsafes, controllers, log.

Loaded into frozen dataclasses and validated at load: an unknown key, a wrong type or an
out-of-range value raises ``ConfigError`` naming the key path (``failsafe.position_max_age_s``).
Altitudes in the file are ``alt_m`` (up, m); everything inside the app is NED (z down).
Defaults are the paper's values where it gives one (Case 1 hover points, 100 Hz loop).
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from esaf2c_offboard.control import AXES, NAMES, controller_config
from esaf2c_offboard.control.bias import BiasSettings
from esaf2c_offboard.control.estimator import EstimatorSettings
from esaf2c_offboard.control.limits import VelocityLimits
from esaf2c_offboard.control.path import PathSettings
from esaf2c_offboard.control.response import ResponseModel
from esaf2c_offboard.eventloop import EVENT_LOOPS
from esaf2c_offboard.link import BACKENDS, FLAVOURS
from esaf2c_offboard.link.url import DEFAULT_URL, parse_address, parse_url
from esaf2c_offboard.link.wire import DIALECT
from esaf2c_offboard.mission import Mission, PlanError, TrajectoryError
from esaf2c_offboard.mission.config import MissionConfig
from esaf2c_offboard.mission.trajectory import check_feasible
from esaf2c_offboard.phases import Action
from esaf2c_offboard.tomlconfig import ConfigError, build, merge, option, parse_override, read_toml

__all__ = ["AppConfig", "ConfigError", "config_from_dict", "dump_config", "load_config", "parse_override"]


_opt = option


def _vehicle_address(value: Any) -> str:
    """``link.vehicle_address``: "" or "HOST:PORT" with HOST an IP address."""
    if not isinstance(value, str):
        raise TypeError(f'expected "HOST:PORT" or "", got {value!r}')
    if value:
        parse_address(value)
    return value


@dataclass(frozen=True)
class LinkConfig:
    """How to reach the vehicle (see ``link.url`` for the connection strings)."""

    url: str = _opt(DEFAULT_URL, doc="connection string")
    backend: str = _opt(BACKENDS[0], choices=BACKENDS, doc="link implementation")
    autopilot: str = _opt("auto", choices=("auto", *FLAVOURS), doc="flavour; auto = from HEARTBEAT")
    source_system: int = _opt(1, 1, 255, doc="our MAVLink system id")
    source_component: int = _opt(DIALECT.MAV_COMP_ID_ONBOARD_COMPUTER, 1, 255,
                                 doc="our component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER)")
    target_system: int = _opt(0, 0, 255, doc="vehicle system id; 0 = first autopilot heard")
    signing_key: str = _opt("", doc="MAVLink 2 signing key, 64 hex digits; empty = unsigned")
    accept_unsigned: bool = _opt(False, doc="with a key: still accept unsigned packets")
    heartbeat_hz: float = _opt(1.0, 0.0, 10.0, lo_open=True, doc="our HEARTBEAT rate, Hz (vehicle time)")
    connect_timeout_s: float = _opt(30.0, 0.0, 3600.0, lo_open=True, doc="wait for the vehicle, wall s")
    command_timeout_s: float = _opt(0.5, 0.0, 10.0, lo_open=True, doc="COMMAND_ACK wait per try, wall s")
    command_retries: int = _opt(3, 1, 20, doc="tries per command")
    vehicle_address: str = _opt("", parse=_vehicle_address,
                                doc='"HOST:PORT" (IP): only the vehicle there is heard; "" = the first autopilot heard')
    identity_window_s: float = _opt(1.5, 0.0, 60.0,
                                    doc="wall s at most that connect listens for a second source claiming the vehicle")
    kernel_stamps: bool = _opt(True, doc="UDP: each datagram stamped with its arrival by the kernel where it can "
                               "(Linux), so the latency includes its wait in the socket's queue; false = when read")


def _dead_time(value: Any) -> float | str:
    """``loop.predict_s``: the word "auto" or a dead time in [0, 1] s."""
    if value == "auto":
        return "auto"
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
        raise ValueError(f'expected "auto" or a dead time in s within [0, 1], got {value!r}')
    return float(value)


@dataclass(frozen=True)
class LoopConfig:
    """The control loop: rate, clock and how edot is obtained."""

    rate_hz: float = _opt(100.0, 1.0, 1000.0, doc="control rate, Hz (paper: Ts = 0.01 s)")
    clock: str = _opt("vehicle", choices=("vehicle", "wall"),
                      doc="vehicle: step on each LOCAL_POSITION_NED; wall: absolute deadlines")
    edot: str = _opt("velocity", choices=("velocity", "difference"),
                     doc="edot from the reported velocity or a filtered difference of e")
    edot_filter_hz: float = _opt(20.0, 0.0, 500.0, lo_open=True, doc="low-pass cut-off of the difference, Hz")
    predict_s: float | str = _opt("auto", parse=_dead_time,
                                  doc='delay compensation: "auto" (estimated online), a dead time in s, 0 = off')
    predict_max_s: float = _opt(0.5, 0.0, 1.0, lo_open=True, doc="the longest dead time estimated or compensated, s")
    response_gain: tuple[float, float, float] = _opt((1.0, 1.0, 1.0), 0.0, 10.0, lo_open=True,
                                                     doc="the vehicle's velocity response (prior): gain x, y, z")
    response_tau_s: tuple[float, float, float] = _opt((0.3, 0.3, 0.3), 0.0, 10.0, lo_open=True,
                                                      doc="the velocity response (prior): time constant x, y, z, s")
    response_delay_s: tuple[float, float, float] = _opt((0.0, 0.0, 0.0), 0.0, 1.0,
                                                        doc="the velocity response (prior): dead time x, y, z, s")
    estimate_window_s: float = _opt(4.0, 0.5, 60.0, doc='"auto": the span of setpoints and velocities fitted, s')
    estimate_min_fit_pct: float = _opt(80.0, 0.0, 100.0, doc='"auto": a fit is used when it explains this much, %')
    feedforward: float = _opt(1.0, 0.0, 2.0, doc="gain of the reference's velocity added to every controller's "
                              "output, 0 = off (a hover's reference velocity is 0)")
    feedforward_accel: float = _opt(1.0, 0.0, 5.0, doc="the acceleration term: that velocity read this many "
                                    "velocity-response time constants further ahead (v_ref + k tau a_ref), 0 = off")
    velocity_bias_tau_s: float = _opt(0.0, 0.0, 600.0, doc="time constant of the reported velocity's bias "
                                      "estimate against the position's motion, s; 0 = off (docs/flying.md)")
    velocity_bias_max_mps: float = _opt(0.1, 0.0, 1.0, lo_open=True, doc="the largest bias estimated, m/s")
    event_loop: str = _opt("auto", choices=EVENT_LOOPS,
                           doc="auto: uvloop when installed, else asyncio's (a swarm: asyncio's); uvloop or "
                           "asyncio force one")

    @property
    def reference_lead_s(self) -> float:
        """How far ahead of the vehicle's time the path's (logged) reference runs at most, s: the fixed
        ``predict_s``, or with ``"auto"`` the longest dead time it may estimate."""
        return self.predict_max_s if self.predict_s == "auto" else float(self.predict_s)

    def path_settings(self, limits: VelocityLimits, max_accel_mps2: float) -> PathSettings:
        """What the control path flies with: these fields and the vehicle's setpoint limits."""
        return PathSettings(
            limits=limits, max_accel_mps2=max_accel_mps2, edot=self.edot, edot_filter_hz=self.edot_filter_hz,
            predict_s=None if self.predict_s == "auto" else float(self.predict_s),
            model=ResponseModel(self.response_gain, self.response_tau_s, self.response_delay_s),
            estimator=EstimatorSettings(window_s=self.estimate_window_s, min_fit_pct=self.estimate_min_fit_pct,
                                        max_delay_s=self.predict_max_s),
            period_s=1.0 / self.rate_hz, feedforward=self.feedforward, feedforward_accel=self.feedforward_accel,
            bias=BiasSettings(self.velocity_bias_tau_s, self.velocity_bias_max_mps))


@dataclass(frozen=True)
class VehicleConfig:
    """Limits on what we command and how long we wait for the autopilot."""

    max_vel_xy_mps: float = _opt(1.0, 0.0, 20.0, lo_open=True,
                                 doc="horizontal speed limit, m/s: on the norm of (vx, vy), as MPC_XY_VEL_MAX")
    max_vel_up_mps: float = _opt(1.0, 0.0, 10.0, lo_open=True, doc="climb limit, m/s")
    max_vel_down_mps: float = _opt(0.7, 0.0, 10.0, lo_open=True, doc="descent limit, m/s")
    max_accel_mps2: float = _opt(4.0, 0.0, 100.0, lo_open=True,
                                 doc="slew limit of the setpoint, m/s^2: horizontal in norm (MPC_ACC_HOR), vertical")
    prestream_s: float = _opt(1.0, 0.0, 10.0, doc="setpoints streamed before OFFBOARD, s")
    ready_timeout_s: float = _opt(90.0, 0.0, 3600.0, lo_open=True, doc="bounded wait for mode + arm, s")
    arm_retry_s: float = _opt(2.0, 0.0, 60.0, lo_open=True, doc="time between arming tries, s")
    position_timeout_s: float = _opt(60.0, 0.0, 3600.0, lo_open=True, doc="wait for a valid position, s")
    takeoff_timeout_s: float = _opt(30.0, 0.0, 600.0, lo_open=True, doc="NAV_TAKEOFF climb wait, s")
    takeoff_tolerance_m: float = _opt(0.15, 0.0, 5.0, lo_open=True, doc="takeoff done within this of alt, m")
    land_timeout_s: float = _opt(60.0, 0.0, 600.0, lo_open=True, doc="wait for touchdown + disarm, s")

    def velocity_limits(self) -> VelocityLimits:
        """The setpoint limits these fields declare: the control path and the link's final guard both hold them."""
        return VelocityLimits(self.max_vel_xy_mps, self.max_vel_up_mps, self.max_vel_down_mps)


_HOLD_OR_LAND = (Action.HOLD, Action.LAND)


@dataclass(frozen=True)
class FailsafeConfig:
    """When the app stops flying the mission and what it does then."""

    position_max_age_s: float = _opt(0.3, 0.0, 10.0, lo_open=True, doc="older position = stale, s")
    stale_zero_s: float = _opt(0.5, 0.0, 10.0, doc="zero-velocity setpoints before the mode switch, s")
    stale_action: str = _opt(Action.HOLD, choices=_HOLD_OR_LAND, doc="after a stale position")
    max_jump_m: float = _opt(1.0, 0.0, 100.0, lo_open=True, doc="reject positions jumping more, m")
    position_confirm_samples: int = _opt(3, 2, 100, doc="consecutive consistent positions before a first "
                                         "position, a jumped one (reset) or a rebooted clock is believed")
    on_position_reset: str = _opt(Action.SHIFT, choices=(Action.SHIFT, Action.HOLD, Action.LAND),
                                  doc="the vehicle's local position jumped and stayed (an estimator reset): "
                                      "shift = move the reference by the jump and fly on")
    runaway_u_mps: float = _opt(10.0, 0.0, 1000.0, lo_open=True, doc="|controller output| above = runaway, m/s")
    max_error_m: float = _opt(5.0, 0.0, 1000.0, lo_open=True, doc="|tracking error| above = runaway, m")
    fence_north_m: tuple[float, float] = _opt((-10.0, 10.0), doc="geofence north min, max (m)")
    fence_east_m: tuple[float, float] = _opt((-10.0, 10.0), doc="geofence east min, max (m)")
    fence_alt_max_m: float = _opt(5.0, 0.0, 1e4, lo_open=True, doc="geofence ceiling, m")
    fence_action: str = _opt(Action.LAND, choices=_HOLD_OR_LAND, doc="outside the geofence")
    signal_action: str = _opt(Action.LAND, choices=_HOLD_OR_LAND, doc="on Ctrl-C / SIGTERM")
    resume_on_mode_return: bool = _opt(False, doc="resume when the pilot hands the mode back")
    mode_return_wait_s: float = _opt(10.0, 0.0, 3600.0, doc="how long to wait for that, s")
    on_vehicle_restart: str = _opt(Action.EXIT, choices=(Action.EXIT, Action.WAIT), doc="vehicle rebooted mid-flight")
    restart_wait_s: float = _opt(30.0, 0.0, 3600.0, doc="with wait: how long for the pilot to hand it back, s")


@dataclass(frozen=True)
class ControllerConfig:
    """Which controller flies and the per-axis parameter overrides (the shipped defaults otherwise).

    ``x``, ``y``, ``z`` override whichever controller flies; ``esaf2c.z`` (the table ``[controller.esaf2c.z]``)
    and its kin only the one named, on top of those. Decision: a vehicle's config can then hold one
    controller's setting that another controller does not have (ESAF2C's ``iota`` on ArduCopter's slow z loop)
    and still fly ``--controller pid``; the named table is the more specific, so it wins.
    """

    name: str = _opt("esaf2c", choices=NAMES, doc="controller")
    x: dict[str, Any] = _opt({}, doc="overrides of the x (north) controller")  # noqa: RUF009 - a field()
    y: dict[str, Any] = _opt({}, doc="overrides of the y (east) controller")  # noqa: RUF009 - a field()
    z: dict[str, Any] = _opt({}, doc="overrides of the z (down) controller")  # noqa: RUF009 - a field()
    esaf2c: dict[str, dict[str, Any]] = _opt({}, doc="per axis: overrides when esaf2c flies")  # noqa: RUF009
    it2fsmc: dict[str, dict[str, Any]] = _opt({}, doc="per axis: overrides when it2fsmc flies")  # noqa: RUF009
    t1fsmc: dict[str, dict[str, Any]] = _opt({}, doc="per axis: overrides when t1fsmc flies")  # noqa: RUF009
    pid: dict[str, dict[str, Any]] = _opt({}, doc="per axis: overrides when pid flies")  # noqa: RUF009

    def overrides(self, axis: str) -> dict[str, Any]:
        """The overrides of ``axis`` for the controller that flies: ``x|y|z``, then its own table's."""
        return {**getattr(self, axis), **getattr(self, self.name).get(axis, {})}


@dataclass(frozen=True)
class LogConfig:
    """The per-flight CSV log and the summary."""

    dir: str = _opt("logs", doc="directory of the flight CSVs; empty = no CSV")
    flush_s: float = _opt(0.1, 0.0, 0.2, lo_open=True, doc="flush the CSV at least this often, wall s")
    settle_s: float = _opt(3.0, 0.0, 1e4, doc="summary rmse_settled_m skips this long after each step, s")


@dataclass(frozen=True)
class SlotOffset:
    """One explicit formation slot about the mission reference: north, east, up (m)."""

    north_m: float = _opt(0.0, -1e4, 1e4)
    east_m: float = _opt(0.0, -1e4, 1e4)
    up_m: float = _opt(0.0, -1e4, 1e4)


#: streams a swarm may stop on its links: none of them is read by the app (it reads HEARTBEAT, LOCAL_POSITION_NED,
#: EXTENDED_SYS_STATE, HOME_POSITION, ODOMETRY, STATUSTEXT, COMMAND_ACK and time stamps)
STOPPABLE_STREAMS = ("ATTITUDE", "ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT", "GPS_RAW_INT", "SYS_STATUS", "VFR_HUD",
                     "HIGHRES_IMU", "ALTITUDE", "SERVO_OUTPUT_RAW", "BATTERY_STATUS")


@dataclass(frozen=True)
class SwarmConfig:
    """Several vehicles from one process (``--vehicles N``; docs/swarm.md). Frames: the common frame is NED
    about the mean of the vehicles' homes; every slot and the geofence are in it."""

    vehicles: int = _opt(1, 1, 500, doc="vehicles; 1 = the single-vehicle app (with urls: len(urls))")
    urls: tuple[str, ...] = _opt((), doc="explicit link URL per vehicle; empty = link.url and the next ports")
    port_step: int = _opt(1, 1, 100, doc="port step between instances (PX4 1, ArduPilot 10)")
    formation: str = _opt("grid", choices=("grid", "line", "offsets"), doc="slots about the mission reference")
    spacing_m: float = _opt(4.0, 0.5, 1000.0, doc="grid / line: slot spacing, m")
    columns: int = _opt(0, 0, 500, doc="grid: columns; 0 = ceil(sqrt(vehicles))")
    offsets: tuple[SlotOffset, ...] = _opt((), doc="offsets: one slot per vehicle")
    min_separation_m: float = _opt(1.5, 0.1, 100.0, doc="predicted distance below which both brake and hold, m")
    horizon_s: float = _opt(1.0, 0.0, 10.0, doc="separation guard: prediction horizon, s")
    avoidance: bool = _opt(True, doc="reciprocal collision avoidance (ORCA) of the setpoints, the guard under it "
                            "(docs/swarm.md, Avoidance)")
    avoid_horizon_s: float = _opt(2.0, 0.1, 30.0, doc="avoidance: the time ahead a velocity must keep clear, s")
    avoid_margin_m: float = _opt(0.2, 0.0, 10.0, doc="avoidance: kept on top of min_separation_m (slew lag), m")
    avoid_neighbours: int = _opt(6, 1, 12, doc="avoidance: the nearest vehicles each one avoids")
    avoid_right_turn_deg: float = _opt(15.0, 0.0, 60.0, doc="avoidance: a constrained vehicle's preferred velocity "
                                       "turned this far to its right, deg (breaks symmetric conflicts)")
    avoid_vertical_weight: float = _opt(3.0, 1.0, 100.0, doc="avoidance: a vertical change of velocity costs this many "
                                        "times a horizontal one (1 = isotropic)")
    transit_min_m: float = _opt(1.0, 0.0, 1000.0, doc="a mission's first reference farther than this from the vehicle "
                                "is flown to by a transit first (docs/swarm.md), m")
    transit_lag_m: float = _opt(1.0, 0.05, 100.0, doc="a transit's descent waits while its vehicle is farther "
                                "than this from its slot horizontally, m")
    transit_leash_m: float = _opt(1.0, 0.05, 100.0, doc="a transit's reference stands still while it leads its "
                                  "vehicle by more than this, so the error stays near it (under "
                                  "failsafe.max_error_m), m")
    transit_speed_mps: float = _opt(0.8, 0.05, 20.0, doc="cruise speed of the transit to a slot, m/s")
    transit_accel_mps2: float = _opt(0.5, 0.05, 20.0, doc="acceleration of the transit's reference, m/s^2")
    transit_layers: int = _opt(2, 1, 10, doc="transit: vehicle i flies (1 + i % layers) x transit_layer_m above its "
                               "slot (keep the top under failsafe.fence_alt_max_m)")
    transit_layer_m: float = _opt(1.8, 0.0, 100.0, doc="transit: height between layers, m (over the avoidance radius)")
    slot_tolerance_m: float = _opt(0.3, 0.01, 100.0, doc="a vehicle within this of its slot has reached it, m")
    max_hold_s: float = _opt(10.0, 0.0, 3600.0, lo_open=True, doc="braked longer than this in all = failed, s")
    on_vehicle_failsafe: str = _opt("own", choices=("own", "land_all"), doc="a vehicle's failsafe: itself or all")
    stagger_s: float = _opt(0.0, 0.0, 60.0, doc="take-off and landing of vehicle i delayed i x this, s")
    home_timeout_s: float = _opt(10.0, 0.1, 600.0, doc="wait for every vehicle's HOME_POSITION, vehicle s")
    stop_streams: tuple[str, ...] = _opt(("ATTITUDE", "GLOBAL_POSITION_INT", "GPS_RAW_INT", "SYS_STATUS"),
                                         choices=STOPPABLE_STREAMS,
                                         doc="telemetry the app never reads, stopped on each vehicle's link to it "
                                             "(SET_MESSAGE_INTERVAL -1), so parsing N streams stays affordable")
    gather_s: float = _opt(0.003, 0.0, 0.1, doc="a batch step waits at most this long (wall s at real time) after the "
                           "first new position for the others'")
    gather_quiet_s: float = _opt(0.0005, 0.0, 0.1, doc="and no longer than this after the last one (wall s at real "
                                 "time): a burst is one step, positions at their own times barely wait")
    processes: int = _opt(1, 0, 256, doc="app processes flying the swarm (docs/swarm.md, Processes): 1 = this one; "
                          "K = K contiguous groups of vehicles, one process each, sharing one picture of all; "
                          "0 = one per core (os.cpu_count()); never more than the vehicles")
    process_start_s: float = _opt(30.0, 1.0, 600.0, doc="processes > 1: a child process's start (spawn, imports, "
                                  "links open) is waited for this long, wall s")
    process_margin_s: float = _opt(60.0, 1.0, 3600.0, doc="processes > 1: the children's results are waited for the "
                                   "flight's own bounds plus this, wall s")


@dataclass(frozen=True)
class AppConfig:
    """The whole app config."""

    link: LinkConfig = field(default_factory=LinkConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    mission: MissionConfig = field(default_factory=MissionConfig)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    log: LogConfig = field(default_factory=LogConfig)
    swarm: SwarmConfig = field(default_factory=SwarmConfig)


def _check(cfg: AppConfig) -> None:
    try:
        parse_url(cfg.link.url)
    except ValueError as exc:
        raise ConfigError(f"link.url: {exc}") from None
    if cfg.link.signing_key:
        try:
            key = bytes.fromhex(cfg.link.signing_key)
        except ValueError:
            key = b""
        if len(key) != 32:
            raise ConfigError("link.signing_key: expected 64 hex digits (32 bytes)")
    for name, (lo, hi) in (("fence_north_m", cfg.failsafe.fence_north_m), ("fence_east_m", cfg.failsafe.fence_east_m)):
        if not lo < hi:
            raise ConfigError(f"failsafe.{name}: expected [min, max] with min < max, got [{lo:g}, {hi:g}]")
    for i, p in enumerate(cfg.mission.points):
        f = cfg.failsafe
        inside = (f.fence_north_m[0] < p.x_m < f.fence_north_m[1] and f.fence_east_m[0] < p.y_m < f.fence_east_m[1]
                  and p.alt_m < f.fence_alt_max_m)
        if not inside and cfg.mission.uses_points():
            raise ConfigError(f"mission.points[{i}]: outside the geofence (failsafe.fence_*)")
    if cfg.mission.kind == "identify":
        _check_identify(cfg)
    _check_trajectory(cfg)
    for name in NAMES:
        for axis, table in getattr(cfg.controller, name).items():
            if axis not in AXES:
                raise ConfigError(f"controller.{name}.{axis}: expected an axis table, one of {', '.join(AXES)}")
            if name != cfg.controller.name:   # the flown one is checked below, with x|y|z under it
                try:
                    controller_config(name, axis, **table)
                except (TypeError, ValueError) as exc:
                    raise ConfigError(f"controller.{name}.{axis}: {exc}") from None
    for axis in AXES:
        controller_params(cfg, axis)


#: identify: the lowest altitude the excitation may take the reference to, m
IDENTIFY_MIN_ALT_M = 0.3


def _check_identify(cfg: AppConfig) -> None:
    """The identification flight's axes are x, y, z and its excursions stay inside the geofence and above ground."""
    m, f = cfg.mission, cfg.failsafe
    bad = [a for a in m.identify_axes if a not in AXES]
    if bad or len(set(m.identify_axes)) != len(m.identify_axes):
        raise ConfigError(f"mission.identify_axes: expected distinct axes of {', '.join(AXES)}, "
                          f"got {list(m.identify_axes)}")
    p, r = m.points[0], m.identify_excursion_m()
    span = {"x": (p.x_m, f.fence_north_m), "y": (p.y_m, f.fence_east_m),
            "z": (p.alt_m, (IDENTIFY_MIN_ALT_M, f.fence_alt_max_m))}
    for a in m.identify_axes:
        c, (lo, hi) = span[a]
        if not (lo < c - r and c + r < hi):
            raise ConfigError(f"mission.identify_amplitude_mps x identify_step_s: the {a} excursion of {r:g} m from "
                              f"points[0] ({c:g} m) leaves [{lo:g}, {hi:g}] m (failsafe.fence_*, or "
                              f"{IDENTIFY_MIN_ALT_M:g} m above ground)")


def _check_trajectory(cfg: AppConfig) -> None:
    """A trajectory, shape or plan mission: readable, inside the vehicle's limits and the geofence, at load.

    The key named is the one to change: the file's, or ``mission.shape_*`` for a shape. Decision: the fence
    is checked as if the take-off were at the home (a trajectory is flown about the take-off point).
    """
    m, v = cfg.mission, cfg.vehicle
    kind = m.flown_kind()
    if m.source == "vehicle" and m.plan:
        raise ConfigError('mission.plan: a plan file and mission.source = "vehicle" exclude each other')
    if kind in ("hover", "sine", "waypoints", "identify", "vehicle"):
        return
    key = {"trajectory": "mission.trajectory_file", "plan": "mission.plan"}.get(kind, "mission.shape_*")
    if kind == "trajectory" and not m.trajectory_file:
        raise ConfigError('mission.trajectory_file: mission.kind = "trajectory" needs a CSV file')
    if kind in ("circle", "figure8", "helix") and m.shape_ramp_s > m.shape_laps * m.shape_period_s:
        raise ConfigError(f"mission.shape_ramp_s: {m.shape_ramp_s:g} s is longer than the laps "
                          f"({m.shape_laps} x {m.shape_period_s:g} s)")
    try:
        mission = Mission(m, (0.0, 0.0, 0.0))
        assert mission.trajectory is not None
        check_feasible(mission.trajectory, v.max_vel_xy_mps, v.max_vel_up_mps, v.max_vel_down_mps, v.max_accel_mps2)
    except (TrajectoryError, PlanError) as exc:
        raise ConfigError(f"{key}: {exc}") from None
    f = cfg.failsafe
    t = np.union1d(np.arange(0.0, mission.trajectory.t_end_s, 0.01), mission.trajectory.pos.x)
    p = mission.trajectory.state(t)[0] + mission.offset_ned_m
    out = np.flatnonzero((p[:, 0] <= f.fence_north_m[0]) | (p[:, 0] >= f.fence_north_m[1])
                         | (p[:, 1] <= f.fence_east_m[0]) | (p[:, 1] >= f.fence_east_m[1])
                         | (-p[:, 2] >= f.fence_alt_max_m) | (-p[:, 2] <= 0.0))
    if out.size:
        k = int(out[0])
        raise ConfigError(f"{key}: at t = {t[k]:.2f} s the trajectory is at NED {p[k, 0]:.2f} {p[k, 1]:.2f} "
                          f"{p[k, 2]:.2f} m, outside the geofence (failsafe.fence_*) or not above the ground")


def controller_params(cfg: AppConfig, axis: str) -> Any:
    """The controller's frozen config for ``axis`` (defaults + overrides); ConfigError names the key."""
    name = cfg.controller.name
    try:
        return controller_config(name, axis, **cfg.controller.overrides(axis))
    except (TypeError, ValueError) as exc:
        try:    # which table holds the bad key: x|y|z alone, or its own on top
            controller_config(name, axis, **getattr(cfg.controller, axis))
            where = f"controller.{name}.{axis}"
        except (TypeError, ValueError):
            where = f"controller.{axis}"
        raise ConfigError(f"{where}: {exc}") from None


def config_from_dict(data: dict[str, Any]) -> AppConfig:
    """Build and validate an AppConfig from a parsed TOML table."""
    cfg = build(AppConfig, data)
    _check(cfg)
    return cfg


def load_config(path: str | Path | None = None, overrides: typing.Sequence[str] = ()) -> AppConfig:
    """Read ``path`` (None: the built-in defaults), apply ``--set`` overrides, validate."""
    data: dict[str, Any] = read_toml(path) if path is not None else {}
    for text in overrides:
        key_path, value = parse_override(text)
        merge(data, key_path, value)
    return config_from_dict(data)


def config_to_dict(cfg: AppConfig, with_controller_defaults: bool = True) -> dict[str, Any]:
    """The config as plain TOML-ready data; with the controllers' full parameter sets if asked."""
    out = dataclasses.asdict(cfg)
    for section in out.values():
        for key, value in list(section.items()):
            if isinstance(value, tuple):
                section[key] = list(value)
    if with_controller_defaults:
        for axis in AXES:
            out["controller"][axis] = dataclasses.asdict(controller_params(cfg, axis))
    return out


def dump_config(cfg: AppConfig) -> str:
    """The merged config as TOML text (``--print-config``)."""
    return tomli_w.dumps(config_to_dict(cfg))
