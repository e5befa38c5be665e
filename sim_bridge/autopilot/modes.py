"""Flight modes of the SITL vehicle's autopilot flavours, PX4 and ArduPilot Copter: name, custom_mode, behaviour."""

from __future__ import annotations

from dataclasses import dataclass

from esaf2c_offboard.link.wire import DIALECT

#: behaviours a mode can have; ``None`` marks a mode that exists but cannot be flown here.
BEHAVIOURS = ("hold", "takeoff", "land", "rtl", "offboard", "guided")


@dataclass(frozen=True)
class ModeSpec:
    """One flight mode: its name, its HEARTBEAT custom_mode, what it does here."""

    name: str
    custom_mode: int
    behaviour: str | None
    unavailable_reason: str = ""

    def __post_init__(self) -> None:
        if self.behaviour is not None and self.behaviour not in BEHAVIOURS:
            raise ValueError(f"mode {self.name}: behaviour must be one of {BEHAVIOURS}, got {self.behaviour!r}")


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 custom_mode encoding ``main << 16 | sub << 24`` (px4_custom_mode.h)."""
    return (main << 16) | (sub << 24)


#: PX4 modes. No RC exists here, so the manual modes are refused like PX4 does without
#: RC; POSCTL with centred sticks is a position hold.
PX4_MODES: tuple[ModeSpec, ...] = (
    ModeSpec("MANUAL", px4_custom_mode(1), None, "no manual control input"),
    ModeSpec("ALTCTL", px4_custom_mode(2), None, "no manual control input"),
    ModeSpec("POSCTL", px4_custom_mode(3), "hold"),
    ModeSpec("READY", px4_custom_mode(4, 1), "hold"),
    ModeSpec("TAKEOFF", px4_custom_mode(4, 2), "takeoff"),
    ModeSpec("HOLD", px4_custom_mode(4, 3), "hold"),
    ModeSpec("MISSION", px4_custom_mode(4, 4), None, "no mission"),
    ModeSpec("RTL", px4_custom_mode(4, 5), "rtl"),
    ModeSpec("LAND", px4_custom_mode(4, 6), "land"),
    ModeSpec("ACRO", px4_custom_mode(5), None, "no manual control input"),
    ModeSpec("OFFBOARD", px4_custom_mode(6), "offboard"),
    ModeSpec("STABILIZED", px4_custom_mode(7), None, "no manual control input"),
)

def _copter(name: str, behaviour: str | None, unavailable_reason: str = "") -> ModeSpec:
    """An ArduCopter mode; its number (the custom_mode) is pymavlink's ``COPTER_MODE_<name>``."""
    return ModeSpec(name, getattr(DIALECT, f"COPTER_MODE_{name}"), behaviour, unavailable_reason)


#: ArduCopter modes. With no RC the sticks count as centred, so STABILIZE/ALT_HOLD/LOITER/POSHOLD/BRAKE hold
#: position once airborne.
ARDUPILOT_MODES: tuple[ModeSpec, ...] = (
    _copter("STABILIZE", "hold"),
    _copter("ACRO", None, "no manual control input"),
    _copter("ALT_HOLD", "hold"),
    _copter("AUTO", None, "no mission"),
    _copter("GUIDED", "guided"),
    _copter("LOITER", "hold"),
    _copter("RTL", "rtl"),
    _copter("CIRCLE", None, "no circle centre"),
    _copter("LAND", "land"),
    _copter("POSHOLD", "hold"),
    _copter("BRAKE", "hold"),
)

AUTOPILOTS = ("px4", "ardupilot")


def modes_for(autopilot: str) -> tuple[ModeSpec, ...]:
    """The mode table of an autopilot flavour (one of :data:`AUTOPILOTS`)."""
    if autopilot == "px4":
        return PX4_MODES
    if autopilot == "ardupilot":
        return ARDUPILOT_MODES
    raise ValueError(f"autopilot must be one of {AUTOPILOTS}, got {autopilot!r}")
