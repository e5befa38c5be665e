"""Autopilot rules of the SITL vehicle (pure): PX4 and ArduPilot Copter flavours.

Modes, arming and pre-arm checks, landing detection, auto-disarm, setpoint handling,
the offboard-loss and GUIDED-timeout failsafes, and the position controller used in
HOLD/LOITER/TAKEOFF/LAND/RTL that turns position targets into velocity setpoints for
the plant's velocity loop. Everything is given the sim time ``t_s`` (seconds) and the
plant's state; nothing here reads a clock or does I/O. Frames: local NED (z down,
altitude = -z), metres, m/s, radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import IntEnum
from typing import Any

from esaf2c_offboard.control.limits import VelocityLimits
from esaf2c_offboard.link.wire import DIALECT
from esaf2c_offboard.tomlconfig import LowLimits, option, validate
from sim_bridge.autopilot.modes import AUTOPILOTS, ModeSpec, modes_for
from sim_bridge.world.body import wrap_pi
from sim_bridge.world.params import VehicleParams

_POS: LowLimits = {"lo": 0.0, "lo_open": True}

#: ``param2`` of MAV_CMD_COMPONENT_ARM_DISARM that forces arming/disarming (both autopilots; pymavlink names no
#: constant for it).
FORCE_MAGIC = 21196

#: type_mask ignore bits of SET_POSITION_TARGET_LOCAL_NED.
MASK_X, MASK_Y, MASK_Z = (DIALECT.POSITION_TARGET_TYPEMASK_X_IGNORE, DIALECT.POSITION_TARGET_TYPEMASK_Y_IGNORE,
                          DIALECT.POSITION_TARGET_TYPEMASK_Z_IGNORE)
MASK_VX, MASK_VY, MASK_VZ = (DIALECT.POSITION_TARGET_TYPEMASK_VX_IGNORE, DIALECT.POSITION_TARGET_TYPEMASK_VY_IGNORE,
                             DIALECT.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
MASK_YAW, MASK_YAW_RATE = DIALECT.POSITION_TARGET_TYPEMASK_YAW_IGNORE, DIALECT.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE

#: MAV_FRAME values accepted for local setpoints.
FRAME_LOCAL_NED = DIALECT.MAV_FRAME_LOCAL_NED
FRAME_BODY_NED = DIALECT.MAV_FRAME_BODY_NED


class MavResult(IntEnum):
    """MAV_RESULT values used in COMMAND_ACK."""

    ACCEPTED = DIALECT.MAV_RESULT_ACCEPTED
    TEMPORARILY_REJECTED = DIALECT.MAV_RESULT_TEMPORARILY_REJECTED
    DENIED = DIALECT.MAV_RESULT_DENIED
    UNSUPPORTED = DIALECT.MAV_RESULT_UNSUPPORTED
    FAILED = DIALECT.MAV_RESULT_FAILED


class LandedState(IntEnum):
    """MAV_LANDED_STATE values sent in EXTENDED_SYS_STATE."""

    UNDEFINED = DIALECT.MAV_LANDED_STATE_UNDEFINED
    ON_GROUND = DIALECT.MAV_LANDED_STATE_ON_GROUND
    IN_AIR = DIALECT.MAV_LANDED_STATE_IN_AIR
    TAKEOFF = DIALECT.MAV_LANDED_STATE_TAKEOFF
    LANDING = DIALECT.MAV_LANDED_STATE_LANDING


class Severity(IntEnum):
    """MAV_SEVERITY values used in STATUSTEXT."""

    CRITICAL = DIALECT.MAV_SEVERITY_CRITICAL
    ERROR = DIALECT.MAV_SEVERITY_ERROR
    WARNING = DIALECT.MAV_SEVERITY_WARNING
    NOTICE = DIALECT.MAV_SEVERITY_NOTICE
    INFO = DIALECT.MAV_SEVERITY_INFO


@dataclass(frozen=True)
class VehicleRules:
    """Autopilot timings and limits (s, m, m/s); defaults are PX4's parameters.

    Use :meth:`for_autopilot` for the ArduPilot defaults (GUID_TIMEOUT, DISARM_DELAY, ...).
    """

    autopilot: str = option("px4", choices=AUTOPILOTS)
    boot_mode: str = option("HOLD", doc="a flyable mode of the flavour")
    prearm_delay_s: float = option(5.0, 0.0, doc="arming refused this long after boot, s")
    prearm_reason: str = option("Need Position Estimate")
    offboard_min_rate_hz: float = option(2.0, **_POS)
    offboard_loss_timeout_s: float = option(1.0, doc="COM_OF_LOSS_T", **_POS)
    offboard_loss_action: str = option("hold", choices=("hold", "land"), doc="COM_OBL_RC_ACT")
    guided_timeout_s: float = option(3.0, 0.0, doc="GUID_TIMEOUT (ArduPilot only)")
    disarm_preflight_s: float = option(10.0, 0.0, doc="COM_DISARM_PRFLT / DISARM_DELAY")
    disarm_land_s: float = option(2.0, 0.0, doc="COM_DISARM_LAND")
    takeoff_alt_m: float = option(2.5, doc="MIS_TAKEOFF_ALT", **_POS)
    takeoff_speed_mps: float = option(1.5, doc="MPC_TKO_SPEED", **_POS)
    land_speed_mps: float = option(0.7, doc="MPC_LAND_SPEED", **_POS)
    rtl_alt_m: float = option(30.0, 0.0, doc="RTL_RETURN_ALT")
    cruise_speed_mps: float = option(5.0, doc="MPC_XY_CRUISE", **_POS)
    vel_max_xy_mps: float = option(12.0, doc="MPC_XY_VEL_MAX", **_POS)
    vel_max_up_mps: float = option(3.0, doc="MPC_Z_VEL_MAX_UP", **_POS)
    vel_max_down_mps: float = option(1.5, doc="MPC_Z_VEL_MAX_DN", **_POS)
    pos_gain_xy: float = option(0.95, doc="MPC_XY_P, 1/s", **_POS)
    pos_gain_z: float = option(1.0, doc="MPC_Z_P, 1/s", **_POS)
    max_setpoint_distance_m: float = option(1000.0, **_POS)
    max_yaw_rate_radps: float = option(math.radians(200.0), **_POS)
    land_detect_s: float = option(0.5, 0.0)
    land_detect_vz_mps: float = option(0.5, 0.0, doc="LNDMC_Z_VEL_MAX")
    land_detect_vxy_mps: float = option(1.5, 0.0, doc="LNDMC_XY_VEL_MAX")
    target_reached_m: float = option(0.15, **_POS)

    def __post_init__(self) -> None:
        validate(self)
        if self.boot_mode not in {m.name for m in modes_for(self.autopilot) if m.behaviour is not None}:
            raise ValueError(f"boot_mode {self.boot_mode!r} is not a flyable {self.autopilot} mode")

    def velocity_limits(self) -> VelocityLimits:
        """The velocity setpoint limits (m/s): MPC_XY_VEL_MAX on the norm, MPC_Z_VEL_MAX_UP / _DN."""
        return VelocityLimits(self.vel_max_xy_mps, self.vel_max_up_mps, self.vel_max_down_mps)

    @classmethod
    def for_autopilot(cls, autopilot: str, **overrides: Any) -> VehicleRules:
        """Defaults of one flavour: PX4 parameters, or ArduCopter's (GUID_TIMEOUT 3 s, DISARM_DELAY 10 s).

        ArduCopter's LAND disarms at land-complete, so its ``disarm_land_s`` is 0 after a 1 s land detector.
        """
        if autopilot == "ardupilot":
            base = cls(autopilot="ardupilot", boot_mode="STABILIZE", disarm_land_s=0.0, takeoff_alt_m=1.0,
                       land_speed_mps=0.5, takeoff_speed_mps=2.5, rtl_alt_m=15.0, vel_max_xy_mps=10.0,
                       vel_max_up_mps=2.5, vel_max_down_mps=1.5, pos_gain_xy=1.0, land_detect_s=1.0)
        else:
            modes_for(autopilot)
            base = cls()
        return replace(base, **overrides)


def rules_within_plant(rules: VehicleRules, params: VehicleParams) -> VehicleRules:
    """The autopilot's speed limits capped by the plant's onboard loop limits (m/s), so clamping is honest."""
    plant = params.velocity_limits()
    lim = rules.velocity_limits().within(plant)
    return replace(
        rules,
        vel_max_xy_mps=lim.xy_mps,
        vel_max_up_mps=lim.up_mps,
        vel_max_down_mps=lim.down_mps,
        cruise_speed_mps=min(rules.cruise_speed_mps, plant.xy_mps),
        takeoff_speed_mps=min(rules.takeoff_speed_mps, plant.up_mps),
        land_speed_mps=min(rules.land_speed_mps, plant.down_mps),
    )


@dataclass(frozen=True)
class PlantSample:
    """What the autopilot estimates of the plant at sim time ``t_s`` (NED m, m/s, rad)."""

    t_s: float
    pos_ned_m: tuple[float, float, float]
    vel_ned_mps: tuple[float, float, float]
    yaw_rad: float
    on_ground: bool


@dataclass(frozen=True)
class Setpoint:
    """One SET_POSITION_TARGET_LOCAL_NED as received: frame, type_mask and raw fields (m, m/s, rad, rad/s)."""

    frame: int
    type_mask: int
    pos_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vel_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0
    yaw_rate_radps: float = 0.0


@dataclass(frozen=True)
class Actuation:
    """What the autopilot asks of the plant for one step: velocity setpoint (NED m/s), yaw (rad), motors."""

    vel_sp_ned_mps: tuple[float, float, float]
    yaw_sp_rad: float | None
    motors_on: bool


@dataclass(frozen=True)
class Outcome:
    """The answer to a command: the MAV_RESULT and, when refused, the reason text."""

    result: MavResult
    text: str = ""


class SetpointResult(IntEnum):
    """What the vehicle did with a setpoint."""

    ACCEPTED = 0
    CLAMPED = 1
    REJECTED_NONFINITE = 2
    REJECTED_FRAME = 3
    REJECTED_MASK = 4
    IGNORED_MODE = 5


@dataclass
class _Target:
    """The active local target of the position controller (NED); ``None`` per axis = velocity only."""

    pos_m: list[float | None] = field(default_factory=lambda: [None, None, None])
    vel_mps: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    yaw_rad: float | None = None
    yaw_rate_radps: float | None = None


class Vehicle:
    """The autopilot of one SITL vehicle: commands in, velocity setpoints for the plant out.

    Sim time ``t_s`` is passed to every call; the vehicle's own clock is ``t_s - boot_t_s``.
    """

    def __init__(self, rules: VehicleRules, boot_t_s: float = 0.0,
                 sample: PlantSample | None = None) -> None:
        self.rules = rules
        self.boot_t_s = float(boot_t_s)
        self._modes = {m.name: m for m in modes_for(rules.autopilot)}
        self._by_custom = {m.custom_mode: m for m in modes_for(rules.autopilot)}
        self.mode = self._modes[rules.boot_mode]
        self.armed = False
        self._sample = sample or PlantSample(boot_t_s, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, True)
        self.landed = self._sample.on_ground
        self._land_candidate_since: float | None = None
        self._landed_since = self.boot_t_s
        self._armed_t = self.boot_t_s
        self._flew_since_arm = False
        self._t_prev = self.boot_t_s
        self._messages: list[tuple[Severity, str]] = []
        #: the failsafes this autopilot took, as (sim t_s, mode it switched to), oldest first
        self.failsafe_log: list[tuple[float, str]] = []
        self._sp: _Target | None = None
        self._sp_t: float | None = None
        self._sp_is_velocity = False
        self._guided_stopped = False
        self._hold = _Target()
        self._takeoff_z: float | None = None
        self._rtl_phase = "climb"
        self._yaw_sp = self._sample.yaw_rad
        self._set_hold_here()

    # ---------------------------------------------------------------- queries
    def boot_time_s(self, t_s: float) -> float:
        """Seconds since this autopilot booted (the clock of time_boot_ms)."""
        return max(0.0, t_s - self.boot_t_s)

    def prearm_failure(self, t_s: float) -> str:
        """The pre-arm check that fails now, or "" when arming is allowed (s since boot)."""
        if self.boot_time_s(t_s) < self.rules.prearm_delay_s:
            return self.rules.prearm_reason
        return ""

    @property
    def landed_state(self) -> LandedState:
        """MAV_LANDED_STATE: ON_GROUND, TAKEOFF, IN_AIR or LANDING."""
        if self.landed:
            climbing = self.armed and self._takeoff_z is not None
            return LandedState.TAKEOFF if climbing else LandedState.ON_GROUND
        if self.mode.behaviour == "takeoff" or self._takeoff_z is not None:
            return LandedState.TAKEOFF
        if self.mode.behaviour == "land" or (self.mode.behaviour == "rtl" and self._rtl_phase == "land"):
            return LandedState.LANDING
        return LandedState.IN_AIR

    def mode_by_name(self, name: str) -> ModeSpec:
        """The mode called ``name`` in this flavour; ValueError if there is none."""
        try:
            return self._modes[name]
        except KeyError:
            raise ValueError(f"{self.rules.autopilot} has no mode {name!r}; modes: {sorted(self._modes)}") from None

    def mode_by_custom(self, custom_mode: int) -> ModeSpec | None:
        """The mode whose HEARTBEAT custom_mode is ``custom_mode``, or None."""
        return self._by_custom.get(custom_mode)

    def pop_messages(self) -> list[tuple[Severity, str]]:
        """STATUSTEXTs produced since the last call (severity, text)."""
        out, self._messages = self._messages, []
        return out

    def last_setpoint_age_s(self, t_s: float) -> float:
        """Seconds since the newest accepted setpoint (inf when none came)."""
        return math.inf if self._sp_t is None else t_s - self._sp_t

    # ---------------------------------------------------------------- commands
    def arm(self, t_s: float, force: bool = False) -> Outcome:
        """MAV_CMD_COMPONENT_ARM_DISARM param1 = 1 (force = param2 21196 skips the pre-arm checks)."""
        if self.armed:
            return Outcome(MavResult.ACCEPTED)
        if not force:
            reason = self.prearm_failure(t_s)
            if reason:
                return self._refuse(MavResult.TEMPORARILY_REJECTED, self._prearm_text(reason))
            if not self.landed:
                return self._refuse(MavResult.DENIED, self._prearm_text("vehicle not landed"))
            if self.mode.behaviour in ("land", "rtl"):
                return self._refuse(MavResult.DENIED, self._prearm_text(f"mode {self.mode.name} not armable"))
            if self.mode.behaviour == "offboard" and self.last_setpoint_age_s(t_s) > self.rules.offboard_loss_timeout_s:
                return self._refuse(MavResult.DENIED, self._prearm_text("no offboard setpoints"))
        self.armed = True
        self._armed_t = t_s
        self._flew_since_arm = False
        self._set_hold_here()
        if self.mode.behaviour == "takeoff":
            self._start_takeoff(self.rules.takeoff_alt_m)
        self._say(Severity.INFO, "Armed by external command")
        return Outcome(MavResult.ACCEPTED)

    def disarm(self, t_s: float, force: bool = False) -> Outcome:
        """MAV_CMD_COMPONENT_ARM_DISARM param1 = 0; refused in flight unless forced (param2 21196)."""
        if not self.armed:
            return Outcome(MavResult.ACCEPTED)
        if not self.landed and not force:
            result = MavResult.FAILED if self.rules.autopilot == "ardupilot" else MavResult.DENIED
            return self._refuse(result, "Disarming denied: not landed")
        self._disarm("Disarmed by external command")
        return Outcome(MavResult.ACCEPTED)

    def set_mode(self, t_s: float, mode: ModeSpec | None) -> Outcome:
        """DO_SET_MODE / SET_MODE to ``mode`` (None = a custom_mode this flavour does not have)."""
        ap = self.rules.autopilot == "ardupilot"
        refused = MavResult.FAILED if ap else MavResult.TEMPORARILY_REJECTED
        if mode is None:
            return self._refuse(MavResult.DENIED, "Unknown flight mode")
        if mode.name == self.mode.name:
            return Outcome(MavResult.ACCEPTED)
        if mode.behaviour is None:
            return self._refuse(refused, f"Switching to {mode.name} is not possible: {mode.unavailable_reason}")
        if mode.behaviour == "offboard":
            age = self.last_setpoint_age_s(t_s)
            if age > 1.0 / self.rules.offboard_min_rate_hz:
                return self._refuse(refused, "Switching to Offboard is currently not possible: no setpoint stream")
        self._enter(mode)
        if mode.behaviour == "takeoff" and self.armed:
            self._start_takeoff(max(self.rules.takeoff_alt_m, -self._sample.pos_ned_m[2]))
        return Outcome(MavResult.ACCEPTED)

    def takeoff(self, t_s: float, alt_rel_m: float | None) -> Outcome:
        """MAV_CMD_NAV_TAKEOFF to ``alt_rel_m`` above home (None: MIS_TAKEOFF_ALT).

        PX4 switches to TAKEOFF; ArduCopter must be in GUIDED, armed and landed with a target above it.
        """
        if alt_rel_m is not None and not math.isfinite(alt_rel_m):
            return self._refuse(MavResult.DENIED, "Takeoff denied: altitude not finite")
        if self.rules.autopilot == "ardupilot":
            if self.mode.behaviour != "guided":
                return self._refuse(MavResult.FAILED, "Takeoff: mode is not GUIDED")
            if not self.armed:
                return self._refuse(MavResult.FAILED, "Takeoff: not armed")
            if not self.landed:
                return self._refuse(MavResult.FAILED, "Takeoff: already flying")
            alt = self.rules.takeoff_alt_m if alt_rel_m is None else alt_rel_m
            if alt <= -self._sample.pos_ned_m[2]:
                return self._refuse(MavResult.FAILED, "Takeoff: target below vehicle")
            self._start_takeoff(alt)
            return Outcome(MavResult.ACCEPTED)
        if not self.armed:
            return self._refuse(MavResult.DENIED, "Takeoff denied: vehicle not armed")
        alt = self.rules.takeoff_alt_m if alt_rel_m is None else alt_rel_m
        self._enter(self._modes["TAKEOFF"])
        self._start_takeoff(max(alt, 1.0))
        return Outcome(MavResult.ACCEPTED)

    def land(self, t_s: float) -> Outcome:
        """MAV_CMD_NAV_LAND: switch to LAND (descend at the land speed above the current point)."""
        self._enter(self._modes["LAND"])
        return Outcome(MavResult.ACCEPTED)

    def return_to_launch(self, t_s: float) -> Outcome:
        """MAV_CMD_NAV_RETURN_TO_LAUNCH: climb to the RTL altitude, fly home, land."""
        if not self.armed or self.landed:
            return self._refuse(MavResult.DENIED, "RTL denied: not flying")
        self._enter(self._modes["RTL"])
        return Outcome(MavResult.ACCEPTED)

    def setpoint(self, t_s: float, sp: Setpoint) -> SetpointResult:
        """SET_POSITION_TARGET_LOCAL_NED: check, clamp and store it as the offboard/guided target.

        Only the fields the type_mask uses must be finite. ArduCopter ignores setpoints outside GUIDED.

        BODY_NED velocities are rotated by the yaw at reception (as PX4's receiver does); a BODY_NED
        position is refused by PX4 and is an offset from the vehicle for ArduPilot.
        """
        if self.rules.autopilot == "ardupilot" and self.mode.behaviour != "guided":
            return SetpointResult.IGNORED_MODE
        mask = sp.type_mask
        use_pos = [not (mask & b) for b in (MASK_X, MASK_Y, MASK_Z)]
        use_vel = [not (mask & b) for b in (MASK_VX, MASK_VY, MASK_VZ)]
        if not any(use_pos) and not any(use_vel):
            return SetpointResult.REJECTED_MASK
        used = [p for p, u in zip(sp.pos_m, use_pos) if u] + [v for v, u in zip(sp.vel_mps, use_vel) if u]
        used += [] if mask & MASK_YAW else [sp.yaw_rad]
        used += [] if mask & MASK_YAW_RATE else [sp.yaw_rate_radps]
        if not all(math.isfinite(v) for v in used):
            return SetpointResult.REJECTED_NONFINITE
        if sp.frame not in (FRAME_LOCAL_NED, FRAME_BODY_NED):
            return SetpointResult.REJECTED_FRAME
        if sp.frame == FRAME_BODY_NED and any(use_pos) and self.rules.autopilot == "px4":
            return SetpointResult.REJECTED_FRAME
        r = self.rules
        clamped = False
        pos = [float(p) if u else 0.0 for p, u in zip(sp.pos_m, use_pos)]
        vel = [float(v) if u else 0.0 for v, u in zip(sp.vel_mps, use_vel)]
        if sp.frame == FRAME_BODY_NED:
            c, s = math.cos(self._sample.yaw_rad), math.sin(self._sample.yaw_rad)
            vel = [c * vel[0] - s * vel[1], s * vel[0] + c * vel[1], vel[2]]
            off = [c * pos[0] - s * pos[1], s * pos[0] + c * pos[1], pos[2]]
            pos = [p + o for p, o in zip(self._sample.pos_ned_m, off)]
        for i in range(3):
            if use_pos[i] and abs(pos[i]) > r.max_setpoint_distance_m:
                pos[i] = math.copysign(r.max_setpoint_distance_m, pos[i])
                clamped = True
        vel_limited = self._limit_velocity(vel)
        clamped = clamped or vel_limited != vel
        rate = sp.yaw_rate_radps if math.isfinite(sp.yaw_rate_radps) else 0.0
        if abs(rate) > r.max_yaw_rate_radps:
            rate = math.copysign(r.max_yaw_rate_radps, rate)
            clamped = True
        target = _Target(
            pos_m=[p if u else None for p, u in zip(pos, use_pos)],
            vel_mps=vel_limited,
            yaw_rad=None if mask & MASK_YAW else wrap_pi(float(sp.yaw_rad)),
            yaw_rate_radps=None if (mask & MASK_YAW_RATE) or not (mask & MASK_YAW) else rate,
        )
        self._sp = target
        self._sp_t = t_s
        self._sp_is_velocity = any(use_vel) and not all(use_pos)
        self._guided_stopped = False
        return SetpointResult.CLAMPED if clamped else SetpointResult.ACCEPTED

    # ---------------------------------------------------------------- the step
    def step(self, t_s: float, sample: PlantSample) -> Actuation:
        """One control step at sim time ``t_s``: detect landing, run failsafes and timers, command the plant."""
        dt = min(max(0.0, t_s - self._t_prev), 0.1)   # a gap longer than a control step integrates nothing extra
        self._t_prev = t_s
        self._sample = sample
        self._detect_landing(t_s, sample)
        self._failsafes(t_s)
        self._auto_disarm(t_s)
        if not self.armed:
            self._yaw_sp = sample.yaw_rad
            return Actuation((0.0, 0.0, 0.0), None, False)
        vel, climbing = self._velocity_command(dt, sample)
        if self.landed and not climbing:
            vel = [0.0, 0.0, self.rules.land_speed_mps]
        return Actuation((vel[0], vel[1], vel[2]), self._yaw_sp, True)

    # ---------------------------------------------------------------- internals
    def _say(self, severity: Severity, text: str) -> None:
        self._messages.append((severity, text))

    def _refuse(self, result: MavResult, text: str) -> Outcome:
        self._say(Severity.CRITICAL, text)
        return Outcome(result, text)

    def _prearm_text(self, reason: str) -> str:
        return f"PreArm: {reason}" if self.rules.autopilot == "ardupilot" else f"Preflight Fail: {reason}"

    def _disarm(self, text: str) -> None:
        self.armed = False
        self._takeoff_z = None
        self._say(Severity.INFO, text)

    def _enter(self, mode: ModeSpec) -> None:
        self.mode = mode
        self._takeoff_z = None
        self._rtl_phase = "climb"
        self._guided_stopped = False
        self._set_hold_here()
        if mode.behaviour == "guided":
            self._sp = None
            self._sp_t = None
            self._sp_is_velocity = False

    def _set_hold_here(self) -> None:
        p = self._sample.pos_ned_m
        self._hold = _Target(pos_m=[p[0], p[1], p[2]], yaw_rad=self._sample.yaw_rad)
        self._yaw_sp = self._sample.yaw_rad

    def _start_takeoff(self, alt_m: float) -> None:
        self._takeoff_z = -alt_m
        if self.mode.behaviour == "guided":
            self._sp = None
            self._sp_t = None
            self._sp_is_velocity = False
        p = self._sample.pos_ned_m
        self._hold = _Target(pos_m=[p[0], p[1], self._takeoff_z], yaw_rad=self._sample.yaw_rad)

    def _detect_landing(self, t_s: float, s: PlantSample) -> None:
        if self.landed:
            if not s.on_ground:
                self.landed = False
                self._flew_since_arm = self._flew_since_arm or self.armed
                self._land_candidate_since = None
            return
        r = self.rules
        still = (s.on_ground and abs(s.vel_ned_mps[2]) < r.land_detect_vz_mps
                 and math.hypot(s.vel_ned_mps[0], s.vel_ned_mps[1]) < r.land_detect_vxy_mps)
        if not still:
            self._land_candidate_since = None
            return
        if self._land_candidate_since is None:
            self._land_candidate_since = t_s
        if t_s - self._land_candidate_since >= r.land_detect_s:
            self.landed = True
            self._landed_since = t_s
            self._takeoff_z = None
            self._set_hold_here()
            self._say(Severity.INFO, "Landing detected")

    def _failsafes(self, t_s: float) -> None:
        if not self.armed:
            return
        r = self.rules
        if self.mode.behaviour == "offboard" and self.last_setpoint_age_s(t_s) > r.offboard_loss_timeout_s:
            target = "LAND" if r.offboard_loss_action == "land" else "HOLD"
            self._enter(self._modes[target])
            self.failsafe_log.append((t_s, target))
            self._say(Severity.CRITICAL, f"Failsafe activated: no offboard setpoints, switching to {target}")
        if (self.mode.behaviour == "guided" and self._sp_is_velocity and not self._guided_stopped
                and self.last_setpoint_age_s(t_s) > r.guided_timeout_s):
            self._guided_stopped = True
            self._set_hold_here()
            self._say(Severity.WARNING, "GUIDED: velocity setpoint timeout, stopping")

    def _auto_disarm(self, t_s: float) -> None:
        if not self.armed or not self.landed:
            return
        r = self.rules
        if self._takeoff_z is not None:
            return
        if self._flew_since_arm:
            if t_s - self._landed_since >= r.disarm_land_s:
                self._disarm("Disarmed after landing")
        elif t_s - self._armed_t >= r.disarm_preflight_s:
            self._disarm("Disarmed: no takeoff after arming")

    def _limit_velocity(self, v: list[float]) -> list[float]:
        return list(self.rules.velocity_limits().clamp((v[0], v[1], v[2])))

    def _track(self, target: _Target, s: PlantSample, dt: float, max_xy: float | None = None,
               max_up: float | None = None) -> list[float]:
        """Velocity command for a target: feed-forward plus P on the position error, then limits."""
        r = self.rules
        gains = (r.pos_gain_xy, r.pos_gain_xy, r.pos_gain_z)
        vel = list(target.vel_mps)
        for i, p_sp in enumerate(target.pos_m):
            if p_sp is not None:
                vel[i] += gains[i] * (p_sp - s.pos_ned_m[i])
        if max_xy is not None:
            h = math.hypot(vel[0], vel[1])
            if h > max_xy:
                vel[0] *= max_xy / h
                vel[1] *= max_xy / h
        if max_up is not None:
            vel[2] = max(vel[2], -max_up)
        if target.yaw_rad is not None:
            self._yaw_sp = target.yaw_rad
        elif target.yaw_rate_radps is not None:
            self._yaw_sp = wrap_pi(self._yaw_sp + target.yaw_rate_radps * dt)
        return self._limit_velocity(vel)

    def _velocity_command(self, dt: float, s: PlantSample) -> tuple[list[float], bool]:
        """(velocity NED m/s, whether it asks to leave the ground) for the current mode."""
        r = self.rules
        b = self.mode.behaviour
        if self._takeoff_z is not None:
            vel = self._track(self._hold, s, dt, max_xy=r.cruise_speed_mps, max_up=r.takeoff_speed_mps)
            if abs(s.pos_ned_m[2] - self._takeoff_z) < r.target_reached_m:
                self._takeoff_z = None
                if b == "takeoff":
                    self._enter(self._modes["HOLD"])
                    self._say(Severity.INFO, "Takeoff complete, holding")
            elif b == "guided" and self._sp is not None and not self.landed:
                self._takeoff_z = None
            return vel, True
        if b == "land":
            vel = self._track(_Target(pos_m=[self._hold.pos_m[0], self._hold.pos_m[1], None],
                                      vel_mps=[0.0, 0.0, r.land_speed_mps]), s, dt, max_xy=r.cruise_speed_mps)
            return vel, False
        if b == "rtl":
            return self._rtl(s, dt), False
        if b == "offboard" and self._sp is not None:
            vel = self._track(self._sp, s, dt)
            return vel, vel[2] < -0.05
        if b == "guided":
            if self.landed or self._sp is None or self._guided_stopped:
                return self._track(self._hold, s, dt), False
            vel = self._track(self._sp, s, dt)
            return vel, False
        return self._track(self._hold, s, dt, max_xy=r.cruise_speed_mps), False

    def _rtl(self, s: PlantSample, dt: float) -> list[float]:
        r = self.rules
        alt = -s.pos_ned_m[2]
        if self._rtl_phase == "climb":
            z = -max(r.rtl_alt_m, alt)
            self._hold = _Target(pos_m=[s.pos_ned_m[0], s.pos_ned_m[1], z], yaw_rad=self._hold.yaw_rad)
            self._rtl_phase = "climbing"
        hold_z = self._hold.pos_m[2]
        near = hold_z is not None and abs(s.pos_ned_m[2] - hold_z) < r.target_reached_m * 2
        if self._rtl_phase == "climbing" and near:
            self._hold = _Target(pos_m=[0.0, 0.0, hold_z], yaw_rad=self._hold.yaw_rad)
            self._rtl_phase = "return"
        if self._rtl_phase == "return" and math.hypot(s.pos_ned_m[0], s.pos_ned_m[1]) < r.target_reached_m * 3:
            self._rtl_phase = "land"
        if self._rtl_phase == "land":
            return self._track(_Target(pos_m=[0.0, 0.0, None], vel_mps=[0.0, 0.0, r.land_speed_mps]), s, dt,
                               max_xy=r.cruise_speed_mps)
        return self._track(self._hold, s, dt, max_xy=r.cruise_speed_mps)
