"""Autopilot flavours: how PX4 and ArduPilot Copter name, encode and expect things.

Modes are carried as names (``"OFFBOARD"``, ``"GUIDED"``, ``"HOLD"``, ...); each flavour
encodes a name into MAV_CMD_DO_SET_MODE parameters and decodes HEARTBEAT.custom_mode.
Sources: PX4 ``px4_custom_mode.h`` (custom_mode = main << 16 | sub << 24) and ArduCopter's
mode numbers from pymavlink's ``COPTER_MODE`` enum (GUIDED 4, LOITER 5, RTL 6, LAND 9).
"""

from __future__ import annotations

from dataclasses import dataclass

from esaf2c_offboard.link.wire import DIALECT

_CUSTOM_MODE = float(DIALECT.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)  # MAV_CMD_DO_SET_MODE param1: custom_mode follows

_PX4_MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0), "ACRO": (5, 0),
    "OFFBOARD": (6, 0), "STABILIZED": (7, 0),
    "READY": (4, 1), "TAKEOFF": (4, 2), "HOLD": (4, 3), "MISSION": (4, 4),
    "RTL": (4, 5), "LAND": (4, 6),
}
_PX4_BY_NUMBER = {v: k for k, v in _PX4_MODES.items()}

_APM_MODES: dict[str, int] = {e.name.removeprefix("COPTER_MODE_"): number
                              for number, e in DIALECT.enums["COPTER_MODE"].items() if e.name != "COPTER_MODE_ENUM_END"}
_APM_BY_NUMBER = {v: k for k, v in _APM_MODES.items()}


@dataclass(frozen=True)
class Autopilot:
    """One autopilot flavour: its mode names and how it wants to take off.

    ``offboard_mode`` is the mode in which it follows our velocity setpoints,
    ``hold_mode`` the one it hovers in by itself, ``takeoff_command``: a landed vehicle
    climbs only on MAV_CMD_NAV_TAKEOFF (ArduCopter in GUIDED), not on velocity setpoints.
    """

    name: str
    mav_autopilot: int
    offboard_mode: str
    hold_mode: str
    land_mode: str
    takeoff_command: bool

    def mode_params(self, mode: str) -> tuple[float, float, float]:
        """``(param1, param2, param3)`` of MAV_CMD_DO_SET_MODE for ``mode``."""
        if self.name == "px4":
            if mode not in _PX4_MODES:
                raise ValueError(f"px4 has no mode {mode!r}; known: {', '.join(sorted(_PX4_MODES))}")
            main, sub = _PX4_MODES[mode]
            return _CUSTOM_MODE, float(main), float(sub)
        if mode not in _APM_MODES:
            raise ValueError(f"ardupilot has no mode {mode!r}; known: {', '.join(sorted(_APM_MODES))}")
        return _CUSTOM_MODE, float(_APM_MODES[mode]), 0.0

    def custom_mode(self, mode: str) -> int:
        """HEARTBEAT.custom_mode that the vehicle reports while in ``mode``."""
        _, p2, p3 = self.mode_params(mode)
        if self.name == "px4":
            return (int(p2) << 16) | (int(p3) << 24)
        return int(p2)

    def mode_name(self, custom_mode: int) -> str:
        """Name of a HEARTBEAT.custom_mode; ``"UNKNOWN(n)"`` when it has none."""
        if self.name == "px4":
            main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
            name = _PX4_BY_NUMBER.get((main, sub if main == 4 else 0))
        else:
            name = _APM_BY_NUMBER.get(custom_mode)
        return name if name is not None else f"UNKNOWN({custom_mode})"


PX4 = Autopilot("px4", DIALECT.MAV_AUTOPILOT_PX4, offboard_mode="OFFBOARD", hold_mode="HOLD",
                land_mode="LAND", takeoff_command=False)
ARDUPILOT = Autopilot("ardupilot", DIALECT.MAV_AUTOPILOT_ARDUPILOTMEGA, offboard_mode="GUIDED",
                      hold_mode="LOITER", land_mode="LAND", takeoff_command=True)
FLAVOURS = {f.name: f for f in (PX4, ARDUPILOT)}


def autopilot_from_heartbeat(mav_autopilot: int) -> Autopilot | None:
    """The flavour named by HEARTBEAT.autopilot, or None for anything else (GCS, companion, ...)."""
    return next((f for f in FLAVOURS.values() if f.mav_autopilot == mav_autopilot), None)


def forced_flavour(name: str) -> Autopilot | None:
    """The flavour the ``link.autopilot`` setting ``name`` forces: None for ``"auto"`` (from the HEARTBEAT)."""
    if name == "auto":
        return None
    if name not in FLAVOURS:
        raise ValueError(f"autopilot {name!r}: expected auto, {', '.join(FLAVOURS)}")
    return FLAVOURS[name]
