"""What the SITL vehicle sends about itself: one encoder per MAVLink message id, reading the vehicle's state.

Every timestamp is sim time since the autopilot booted; positions come from the plant sample the
autopilot sees (noisy when the environment has noise), attitude from the plant itself.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Protocol

from esaf2c_offboard.link.wire import DIALECT
from sim_bridge.autopilot.plant import Quadrotor
from sim_bridge.autopilot.rules import PlantSample, Vehicle
from sim_bridge.sitl.config import SitlConfig

_EARTH_RADIUS_M = 6378137.0

#: MAV_SYS_STATUS_SENSOR bits reported present, enabled and (when healthy) healthy.
_SENSORS = 0
for _name in ("SENSOR_3D_GYRO", "SENSOR_3D_ACCEL", "SENSOR_3D_MAG", "SENSOR_ABSOLUTE_PRESSURE", "SENSOR_GPS",
              "SENSOR_ANGULAR_RATE_CONTROL", "SENSOR_ATTITUDE_STABILIZATION", "SENSOR_YAW_POSITION",
              "SENSOR_Z_ALTITUDE_CONTROL", "SENSOR_XY_POSITION_CONTROL", "SENSOR_MOTOR_OUTPUTS", "AHRS",
              "SENSOR_BATTERY", "PREARM_CHECK"):
    _SENSORS |= getattr(DIALECT, f"MAV_SYS_STATUS_{_name}")
#: what is not healthy before the pre-arm checks pass (no position estimate)
_UNHEALTHY_BEFORE_PREARM = DIALECT.MAV_SYS_STATUS_SENSOR_GPS | DIALECT.MAV_SYS_STATUS_PREARM_CHECK
#: AUTOPILOT_VERSION's capabilities
_CAPABILITIES = 0
for _name in ("MISSION_FLOAT", "MISSION_INT", "COMMAND_INT", "SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED",
              "SET_POSITION_TARGET_GLOBAL_INT", "MAVLINK2", "MISSION_FENCE"):
    _CAPABILITIES |= getattr(DIALECT, f"MAV_PROTOCOL_CAPABILITY_{_name}")
#: the flight software version each flavour reports (major, minor)
_VERSIONS = {"px4": (1, 15), "ardupilot": (4, 6)}
_FIRMWARE_OFFICIAL = 255
_UID = 0x5E5AF2C000000001


class Telemetry(Protocol):
    """What an encoder reads of the SITL: its config, the autopilot, the plant, sim time and the latest sample."""

    config: SitlConfig
    vehicle: Vehicle
    plant: Quadrotor
    t_s: float
    sample: PlantSample
    position_offset_ned_m: tuple[float, float, float]
    estimator_resets: int


Encoder = Callable[[Telemetry, Any], None]


def boot_ms(s: Telemetry) -> int:
    """time_boot_ms: ms since the autopilot booted, wrapped to 32 bits."""
    return int(s.vehicle.boot_time_s(s.t_s) * 1000.0) & 0xFFFFFFFF


def boot_us(s: Telemetry) -> int:
    """time_usec: us since the autopilot booted."""
    return int(s.vehicle.boot_time_s(s.t_s) * 1e6)


def _latlon(s: Telemetry, north_m: float, east_m: float) -> tuple[int, int]:
    """Latitude and longitude (degE7) of a local NED point about home."""
    home = s.config.home
    lat = home.lat_deg + math.degrees(north_m / _EARTH_RADIUS_M)
    lon = home.lon_deg + math.degrees(east_m / (_EARTH_RADIUS_M * math.cos(math.radians(home.lat_deg))))
    return int(round(lat * 1e7)), int(round(lon * 1e7))


def _alt_amsl_mm(s: Telemetry) -> int:
    return int(round((s.config.home.alt_amsl_m - s.sample.pos_ned_m[2]) * 1000.0))


def _clamp_i16(x: float) -> int:
    return int(max(-32768, min(32767, round(x))))


def _heartbeat(s: Telemetry, mav: Any) -> None:
    v = s.vehicle
    px4 = s.config.autopilot == "px4"
    base = (DIALECT.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | DIALECT.MAV_MODE_FLAG_STABILIZE_ENABLED
            | DIALECT.MAV_MODE_FLAG_GUIDED_ENABLED)
    if px4 and v.mode.behaviour in ("takeoff", "land", "rtl", "hold"):
        base |= DIALECT.MAV_MODE_FLAG_AUTO_ENABLED
    if v.armed:
        base |= DIALECT.MAV_MODE_FLAG_SAFETY_ARMED
    status = DIALECT.MAV_STATE_ACTIVE if v.armed else DIALECT.MAV_STATE_STANDBY
    autopilot = DIALECT.MAV_AUTOPILOT_PX4 if px4 else DIALECT.MAV_AUTOPILOT_ARDUPILOTMEGA
    mav.heartbeat_send(DIALECT.MAV_TYPE_QUADROTOR, autopilot, base, v.mode.custom_mode, status)


def _sys_status(s: Telemetry, mav: Any) -> None:
    healthy = not s.vehicle.prearm_failure(s.t_s)
    health = _SENSORS if healthy else _SENSORS & ~_UNHEALTHY_BEFORE_PREARM
    mav.sys_status_send(_SENSORS, _SENSORS, health, 200, 16200, 500, 90, 0, 0, 0, 0, 0, 0)


def _extended_sys_state(s: Telemetry, mav: Any) -> None:
    mav.extended_sys_state_send(DIALECT.MAV_VTOL_STATE_UNDEFINED, int(s.vehicle.landed_state))


def _estimated_pos_ned_m(s: Telemetry) -> tuple[float, float, float]:
    """The local position the autopilot reports: the sample plus an injected reset's offset (NED, m)."""
    p, o = s.sample.pos_ned_m, s.position_offset_ned_m
    return (p[0] + o[0], p[1] + o[1], p[2] + o[2])


def _local_position_ned(s: Telemetry, mav: Any) -> None:
    mav.local_position_ned_send(boot_ms(s), *_estimated_pos_ned_m(s), *s.sample.vel_ned_mps)


def _odometry(s: Telemetry, mav: Any) -> None:
    """ODOMETRY in MAV_FRAME_LOCAL_NED, as PX4 streams it on its onboard link: the reported position, the plant's
    attitude (ZYX Euler angles as a quaternion) and rates, no covariances (NaN), ``reset_counter`` counting the
    estimator resets."""
    cr, cp, cy = (math.cos(float(a) / 2.0) for a in s.plant.euler_rad)
    sr, sp, sy = (math.sin(float(a) / 2.0) for a in s.plant.euler_rad)
    q = [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
         cr * cp * sy - sr * sp * cy]
    w = s.plant.rates_body_radps
    unknown = [math.nan] * 21
    mav.odometry_send(boot_us(s), DIALECT.MAV_FRAME_LOCAL_NED, DIALECT.MAV_FRAME_BODY_FRD, *_estimated_pos_ned_m(s),
                      q, *s.sample.vel_ned_mps, float(w[0]), float(w[1]), float(w[2]), unknown, unknown,
                      s.estimator_resets & 0xFF, DIALECT.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)


def _attitude(s: Telemetry, mav: Any) -> None:
    e = s.plant.euler_rad
    w = s.plant.rates_body_radps
    mav.attitude_send(boot_ms(s), float(e[0]), float(e[1]), float(e[2]), float(w[0]), float(w[1]), float(w[2]))


def _global_position_int(s: Telemetry, mav: Any) -> None:
    p, v = s.sample.pos_ned_m, s.sample.vel_ned_mps
    lat, lon = _latlon(s, p[0], p[1])
    hdg = int(round(math.degrees(s.sample.yaw_rad) % 360.0 * 100.0)) % 36000
    mav.global_position_int_send(boot_ms(s), lat, lon, _alt_amsl_mm(s), int(round(-p[2] * 1000.0)),
                                 *(_clamp_i16(x * 100.0) for x in v), hdg)


def _gps_raw_int(s: Telemetry, mav: Any) -> None:
    p, v = s.sample.pos_ned_m, s.sample.vel_ned_mps
    lat, lon = _latlon(s, p[0], p[1])
    gs = math.hypot(v[0], v[1])
    cog = int(round(math.degrees(math.atan2(v[1], v[0])) % 360.0 * 100.0)) % 36000
    fix = DIALECT.GPS_FIX_TYPE_3D_FIX if not s.vehicle.prearm_failure(s.t_s) else DIALECT.GPS_FIX_TYPE_NO_GPS
    mav.gps_raw_int_send(boot_us(s), fix, lat, lon, _alt_amsl_mm(s), 80, 120, min(int(gs * 100), 65534), cog, 12)


def _home_position(s: Telemetry, mav: Any) -> None:
    lat, lon = _latlon(s, 0.0, 0.0)
    mav.home_position_send(lat, lon, int(round(s.config.home.alt_amsl_m * 1000.0)), 0.0, 0.0, 0.0,
                           [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, boot_us(s))


def _gps_global_origin(s: Telemetry, mav: Any) -> None:
    lat, lon = _latlon(s, 0.0, 0.0)
    mav.gps_global_origin_send(lat, lon, round(s.config.home.alt_amsl_m * 1000.0), boot_us(s))


def _autopilot_version(s: Telemetry, mav: Any) -> None:
    major, minor = _VERSIONS[s.config.autopilot]
    version = major << 24 | minor << 16 | _FIRMWARE_OFFICIAL
    mav.autopilot_version_send(_CAPABILITIES, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, _UID)


#: message id -> its encoder: what a link streams (``config.STREAMS``) or sends once on MAV_CMD_REQUEST_MESSAGE.
ENCODERS: dict[int, Encoder] = {
    DIALECT.MAVLINK_MSG_ID_HEARTBEAT: _heartbeat,
    DIALECT.MAVLINK_MSG_ID_SYS_STATUS: _sys_status,
    DIALECT.MAVLINK_MSG_ID_GPS_RAW_INT: _gps_raw_int,
    DIALECT.MAVLINK_MSG_ID_ATTITUDE: _attitude,
    DIALECT.MAVLINK_MSG_ID_LOCAL_POSITION_NED: _local_position_ned,
    DIALECT.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _global_position_int,
    DIALECT.MAVLINK_MSG_ID_AUTOPILOT_VERSION: _autopilot_version,
    DIALECT.MAVLINK_MSG_ID_HOME_POSITION: _home_position,
    DIALECT.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: _gps_global_origin,
    DIALECT.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: _extended_sys_state,
    DIALECT.MAVLINK_MSG_ID_ODOMETRY: _odometry,
}
