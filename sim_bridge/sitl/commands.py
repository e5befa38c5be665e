"""What the SITL vehicle does with what it receives: commands, mode changes, setpoints, parameters, time sync,
the mission protocol (``sitl.mission``).

One handler per MAVLink message id (:data:`RECEIVERS`) and one per MAV_CMD (:data:`COMMANDS`); a
command is answered with COMMAND_ACK (UNSUPPORTED for one we do not know), a refused value is
counted in ``rx_bad_values``. The parameters map onto the autopilot rules (:data:`PARAMS`).
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import replace
from typing import Any, Protocol

from esaf2c_offboard.link.wire import DIALECT
from sim_bridge.autopilot.modes import px4_custom_mode
from sim_bridge.autopilot.rules import FORCE_MAGIC, MavResult, Setpoint, Vehicle, VehicleRules
from sim_bridge.sitl import mission
from sim_bridge.sitl.config import MAX_STREAM_HZ, SitlConfig
from sim_bridge.sitl.endpoint import COMPONENT_ID, Endpoint
from sim_bridge.sitl.messages import ENCODERS

log = logging.getLogger(__name__)

_REAL32, _INT8, _INT16, _INT32 = (DIALECT.MAV_PARAM_TYPE_REAL32, DIALECT.MAV_PARAM_TYPE_INT8,
                                  DIALECT.MAV_PARAM_TYPE_INT16, DIALECT.MAV_PARAM_TYPE_INT32)

#: MAVLink parameters mapped onto the rules: name -> (VehicleRules field, parameter units per rule unit,
#: MAV_PARAM_TYPE). ArduPilot's integer parameters travel as floats, as ArduPilot sends them.
PARAMS: dict[str, dict[str, tuple[str, float, int]]] = {
    "px4": {
        "COM_OF_LOSS_T": ("offboard_loss_timeout_s", 1.0, _REAL32),
        "COM_DISARM_PRFLT": ("disarm_preflight_s", 1.0, _REAL32),
        "COM_DISARM_LAND": ("disarm_land_s", 1.0, _REAL32), "MIS_TAKEOFF_ALT": ("takeoff_alt_m", 1.0, _REAL32),
        "MPC_TKO_SPEED": ("takeoff_speed_mps", 1.0, _REAL32), "MPC_LAND_SPEED": ("land_speed_mps", 1.0, _REAL32),
        "MPC_XY_CRUISE": ("cruise_speed_mps", 1.0, _REAL32), "RTL_RETURN_ALT": ("rtl_alt_m", 1.0, _REAL32),
    },
    "ardupilot": {
        "GUID_TIMEOUT": ("guided_timeout_s", 1.0, _REAL32), "DISARM_DELAY": ("disarm_preflight_s", 1.0, _INT8),
        "LAND_SPEED": ("land_speed_mps", 100.0, _INT16), "RTL_ALT": ("rtl_alt_m", 100.0, _INT32),
        "PILOT_TKOFF_ALT": ("takeoff_alt_m", 100.0, _REAL32),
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

#: NAV_TAKEOFF frames whose altitude is above home, not AMSL
_FRAMES_RELATIVE_ALT = frozenset({DIALECT.MAV_FRAME_GLOBAL_RELATIVE_ALT, DIALECT.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                  DIALECT.MAV_FRAME_GLOBAL_TERRAIN_ALT, DIALECT.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT})


class Host(Protocol):
    """What the protocol acts on: the SITL's config, autopilot, rules, sim time and counters; and what it asks."""

    config: SitlConfig
    vehicle: Vehicle
    rules: VehicleRules
    t_s: float
    counters: Counter[str]
    mission: mission.MissionStore

    def set_rules(self, rules: VehicleRules) -> None:
        """Put new autopilot rules in force."""

    def reboot(self) -> None:
        """Restart the autopilot."""

    def send_message(self, ep: Endpoint, mid: int) -> None:
        """Encode and send message ``mid`` on ``ep`` now."""

    def flush_statustext(self) -> None:
        """Send the autopilot's pending STATUSTEXTs."""


#: a received message's handler
Receiver = Callable[[Host, Endpoint, Any], None]
#: a command's handler: its MAV_RESULT, or None when it answered itself (ACK first, then a reply)
Command = Callable[[Host, Endpoint, Any, list[float], bool], MavResult | None]


def ack(host: Host, ep: Endpoint, msg: Any, command: int, result: MavResult) -> None:
    """COMMAND_ACK ``result`` for ``command`` to the sender of ``msg`` (the STATUSTEXTs it caused go first)."""
    host.flush_statustext()
    host.counters[f"ack_{result.name.lower()}"] += 1
    ep.tx.command_ack_send(command, int(result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent())


def _for_us(host: Host, msg: Any) -> bool:
    ok = msg.target_system in (0, host.config.system_id) and getattr(msg, "target_component", 0) in (0, COMPONENT_ID)
    if not ok:
        host.counters["rx_wrong_target"] += 1
    return ok


def _bad_value(host: Host) -> MavResult:
    host.counters["rx_bad_values"] += 1
    return MavResult.DENIED


def _set_mode(host: Host, base_mode: int, custom_a: int, custom_b: int | None) -> MavResult:
    """Mode change; PX4 gives (main, sub) in DO_SET_MODE, a packed custom_mode in SET_MODE (custom_b None)."""
    if not base_mode & DIALECT.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return MavResult.DENIED
    packed = custom_b is None or host.config.autopilot == "ardupilot"
    custom = custom_a if packed else px4_custom_mode(custom_a, custom_b or 0)
    return host.vehicle.set_mode(host.t_s, host.vehicle.mode_by_custom(custom)).result


# ------------------------------------------------------------------------- commands
def _arm_disarm(host: Host, ep: Endpoint, msg: Any, p: list[float], is_int: bool) -> MavResult:
    if p[0] not in (0.0, 1.0):
        return _bad_value(host)
    force = math.isfinite(p[1]) and int(p[1]) == FORCE_MAGIC
    v = host.vehicle
    return (v.arm(host.t_s, force) if p[0] == 1.0 else v.disarm(host.t_s, force)).result


def _do_set_mode(host: Host, ep: Endpoint, msg: Any, p: list[float], is_int: bool) -> MavResult:
    sub = p[2] if math.isfinite(p[2]) else 0.0
    if not all(math.isfinite(x) and 0 <= x < 256 for x in (p[0], p[1], sub)):
        return _bad_value(host)
    return _set_mode(host, int(p[0]), int(p[1]), int(sub))


def _nav_takeoff(host: Host, ep: Endpoint, msg: Any, p: list[float], is_int: bool) -> MavResult:
    """NAV_TAKEOFF: ArduPilot's param7 is above home; PX4's is AMSL (NaN = MIS_TAKEOFF_ALT).

    PX4 raises a target less than 1 m above home to 1 m rather than refusing it.
    """
    param7 = p[6]
    if math.isfinite(param7) and abs(param7) > 1e5:
        return _bad_value(host)
    alt: float | None
    if not math.isfinite(param7):
        alt = None
    elif host.config.autopilot == "ardupilot" or (is_int and int(msg.frame) in _FRAMES_RELATIVE_ALT):
        alt = float(param7)
    else:
        alt = float(param7) - host.config.home.alt_amsl_m
    return host.vehicle.takeoff(host.t_s, alt).result


def _nav_land(host: Host, ep: Endpoint, msg: Any, p: list[float], is_int: bool) -> MavResult:
    return host.vehicle.land(host.t_s).result


def _nav_return_to_launch(host: Host, ep: Endpoint, msg: Any, p: list[float], is_int: bool) -> MavResult:
    return host.vehicle.return_to_launch(host.t_s).result


def _request_message(host: Host, ep: Endpoint, msg: Any, p: list[float], is_int: bool) -> None:
    """REQUEST_MESSAGE (param1 the id) and REQUEST_AUTOPILOT_CAPABILITIES: ACK, then the message."""
    if msg.command == DIALECT.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
        mid = DIALECT.MAVLINK_MSG_ID_AUTOPILOT_VERSION
    else:
        mid = int(p[0]) if math.isfinite(p[0]) else -1
    result = MavResult.ACCEPTED if mid in ENCODERS else MavResult.UNSUPPORTED
    ack(host, ep, msg, msg.command, result)
    if result == MavResult.ACCEPTED:
        host.send_message(ep, mid)


def _set_message_interval(host: Host, ep: Endpoint, msg: Any, p: list[float], is_int: bool) -> MavResult:
    """SET_MESSAGE_INTERVAL: -1 off, 0 default, else the interval in us (capped at 250 Hz)."""
    if not (math.isfinite(p[0]) and math.isfinite(p[1])):
        return _bad_value(host)
    mid = int(p[0])
    if mid not in ep.intervals:
        return MavResult.UNSUPPORTED
    us = int(p[1])
    if us == -1:
        ep.intervals[mid] = 0.0
    elif us == 0:
        ep.intervals[mid] = ep.default_interval_s(host.config, mid)
    elif us > 0:
        ep.intervals[mid] = max(us * 1e-6, 1.0 / MAX_STREAM_HZ)
    else:
        return _bad_value(host)
    ep.next_t[mid] = host.t_s
    return MavResult.ACCEPTED


def _get_message_interval(host: Host, ep: Endpoint, msg: Any, p: list[float], is_int: bool) -> None:
    """GET_MESSAGE_INTERVAL: ACK, then MESSAGE_INTERVAL (us; -1 = off)."""
    mid = int(p[0]) if math.isfinite(p[0]) else -1
    result = MavResult.ACCEPTED if mid in ep.intervals else MavResult.UNSUPPORTED
    ack(host, ep, msg, msg.command, result)
    if result == MavResult.ACCEPTED:
        iv = ep.intervals[mid]
        ep.tx.message_interval_send(mid, int(iv * 1e6) if iv > 0 else -1)


def _reboot(host: Host, ep: Endpoint, msg: Any, p: list[float], is_int: bool) -> MavResult | None:
    """PREFLIGHT_REBOOT_SHUTDOWN param1 = 1 reboots the autopilot (refused when armed): ACK, then reboot."""
    if p[0] != 1.0:
        return MavResult.UNSUPPORTED
    if host.vehicle.armed:
        return MavResult.DENIED
    ack(host, ep, msg, msg.command, MavResult.ACCEPTED)
    host.reboot()
    return None


#: MAV_CMD -> its handler.
COMMANDS: dict[int, Command] = {
    DIALECT.MAV_CMD_COMPONENT_ARM_DISARM: _arm_disarm,
    DIALECT.MAV_CMD_DO_SET_MODE: _do_set_mode,
    DIALECT.MAV_CMD_NAV_TAKEOFF: _nav_takeoff,
    DIALECT.MAV_CMD_NAV_LAND: _nav_land,
    DIALECT.MAV_CMD_NAV_RETURN_TO_LAUNCH: _nav_return_to_launch,
    DIALECT.MAV_CMD_REQUEST_MESSAGE: _request_message,
    DIALECT.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _request_message,
    DIALECT.MAV_CMD_SET_MESSAGE_INTERVAL: _set_message_interval,
    DIALECT.MAV_CMD_GET_MESSAGE_INTERVAL: _get_message_interval,
    DIALECT.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: _reboot,
}


def _command(host: Host, ep: Endpoint, msg: Any) -> None:
    """COMMAND_LONG / COMMAND_INT: act and answer with COMMAND_ACK (UNSUPPORTED for what we do not know)."""
    if not _for_us(host, msg):
        return
    is_int = msg.get_msgId() == DIALECT.MAVLINK_MSG_ID_COMMAND_INT
    p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x if is_int else msg.param5,
         msg.y if is_int else msg.param6, msg.z if is_int else msg.param7]
    handler = COMMANDS.get(int(msg.command))
    result = MavResult.UNSUPPORTED if handler is None else handler(host, ep, msg, p, is_int)
    if result is not None:
        ack(host, ep, msg, int(msg.command), result)


# ------------------------------------------------------------------------- other messages
def _mode(host: Host, ep: Endpoint, msg: Any) -> None:
    """SET_MODE (no target component), answered with a COMMAND_ACK for command id SET_MODE."""
    if msg.target_system in (0, host.config.system_id):
        ack(host, ep, msg, DIALECT.MAVLINK_MSG_ID_SET_MODE, _set_mode(host, int(msg.base_mode), int(msg.custom_mode),
                                                                      None))
    else:
        host.counters["rx_wrong_target"] += 1


def _setpoint(host: Host, ep: Endpoint, msg: Any) -> None:
    if _for_us(host, msg):
        sp = Setpoint(int(msg.coordinate_frame), int(msg.type_mask), (msg.x, msg.y, msg.z),
                      (msg.vx, msg.vy, msg.vz), msg.yaw, msg.yaw_rate)
        res = host.vehicle.setpoint(host.t_s, sp)
        host.counters[f"setpoints_{res.name.lower()}"] += 1


def _timesync(host: Host, ep: Endpoint, msg: Any) -> None:
    """A TIMESYNC request (tc1 = 0) is answered with the autopilot's boot time in ns."""
    if msg.tc1 == 0:
        ep.tx.timesync_send(int(host.vehicle.boot_time_s(host.t_s) * 1e9), msg.ts1)


def _mission(handler: Callable[[mission.MissionStore, Any, Any], Any]) -> Receiver:
    """A mission protocol message for us, to its handler in ``sitl.mission`` (counted in ``rx_mission``)."""
    def receive(host: Host, ep: Endpoint, msg: Any) -> None:
        if _for_us(host, msg):
            host.counters["rx_mission"] += 1
            handler(host.mission, ep.tx, msg)
    return receive


def _param_request_list(host: Host, ep: Endpoint, msg: Any) -> None:
    if _for_us(host, msg):
        for name in PARAMS[host.config.autopilot]:
            _send_param(host, ep, name)


def _param_request_read(host: Host, ep: Endpoint, msg: Any) -> None:
    if _for_us(host, msg):
        names = list(PARAMS[host.config.autopilot])
        name = names[msg.param_index] if 0 <= msg.param_index < len(names) else str(msg.param_id)
        if name in names:
            _send_param(host, ep, name)


def _param_set(host: Host, ep: Endpoint, msg: Any) -> None:
    """PARAM_SET on the rules (:data:`PARAMS`); a refused value is counted and the old value echoed."""
    if not _for_us(host, msg):
        return
    name = str(msg.param_id)
    table = PARAMS[host.config.autopilot]
    if name not in table:
        host.counters["rx_unknown_param"] += 1
        return
    field_name, scale, _ = table[name]
    try:
        lo, hi = PARAM_RANGES[name]
        if not (math.isfinite(msg.param_value) and lo <= msg.param_value <= hi):
            raise ValueError(f"{name} must be in [{lo:g}, {hi:g}], got {msg.param_value!r}")
        change: dict[str, Any] = {field_name: float(msg.param_value) / scale}   # one field, named by the table
        new = replace(host.rules, **change)
    except ValueError as exc:
        host.counters["rx_bad_values"] += 1
        log.info("PARAM_SET refused: %s", exc)
    else:
        host.set_rules(new)
    _send_param(host, ep, name)


def _send_param(host: Host, ep: Endpoint, name: str) -> None:
    table = PARAMS[host.config.autopilot]
    field_name, scale, mav_type = table[name]
    value = getattr(host.rules, field_name) * scale
    ep.tx.param_value_send(name.encode(), float(round(value) if mav_type != _REAL32 else value), mav_type,
                           len(table), list(table).index(name))


#: message id -> its handler; HEARTBEAT is heard and needs nothing, anything else is counted in ``rx_ignored``.
RECEIVERS: dict[int, Receiver] = {
    DIALECT.MAVLINK_MSG_ID_HEARTBEAT: lambda host, ep, msg: None,
    DIALECT.MAVLINK_MSG_ID_COMMAND_LONG: _command,
    DIALECT.MAVLINK_MSG_ID_COMMAND_INT: _command,
    DIALECT.MAVLINK_MSG_ID_SET_MODE: _mode,
    DIALECT.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: _setpoint,
    DIALECT.MAVLINK_MSG_ID_TIMESYNC: _timesync,
    DIALECT.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: _param_request_list,
    DIALECT.MAVLINK_MSG_ID_PARAM_REQUEST_READ: _param_request_read,
    DIALECT.MAVLINK_MSG_ID_PARAM_SET: _param_set,
    DIALECT.MAVLINK_MSG_ID_MISSION_COUNT: _mission(mission.on_count),
    DIALECT.MAVLINK_MSG_ID_MISSION_ITEM_INT: _mission(mission.on_item),
    DIALECT.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: _mission(mission.on_request_list),
    DIALECT.MAVLINK_MSG_ID_MISSION_REQUEST_INT: _mission(mission.on_request),
    DIALECT.MAVLINK_MSG_ID_MISSION_REQUEST: _mission(mission.on_request),
    DIALECT.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: _mission(mission.on_clear_all),
    DIALECT.MAVLINK_MSG_ID_MISSION_ACK: _mission(lambda store, tx, msg: None),
}
