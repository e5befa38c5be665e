"""The typed record of one control step and the failsafe reasons, as data (pure).

A :class:`StepRecord` is what one control step carries through the pipeline's stages: the position
and the times it came with (the loop's clock and the vehicle's, s), then what the stages compute.
A :class:`Failsafe` names its :class:`FailsafeReason` and a detail (the mode that took the vehicle,
the signal's name); its :attr:`Failsafe.label` is the word the summary JSON prints (``"mode_taken:POSCTL"``),
formatted at the edge and never parsed back.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from esaf2c_offboard.link.telemetry import Position
from esaf2c_offboard.phases import Action, Phase

Vec3 = tuple[float, float, float]
ZERO: Vec3 = (0.0, 0.0, 0.0)


class FailsafeReason(StrEnum):
    """Why a flight's mission stopped; the values are the summary's words (a detail follows some after ``:``)."""

    VEHICLE_RESTART = "vehicle_restart"    # its time_boot_ms went back
    POSITION_RESET = "position_reset"      # its local position jumped and stayed (not shifted)
    MODE_TAKEN = "mode_taken"              # out of OFFBOARD / GUIDED; detail: the mode
    STALE_POSITION = "stale_position"      # no fresh position for ``failsafe.stale_zero_s``
    GEOFENCE = "geofence"                  # outside the fence box
    RUNAWAY_OUTPUT = "runaway_output"      # a controller output beyond ``failsafe.runaway_u_mps``
    RUNAWAY_ERROR = "runaway_error"        # a position error beyond ``failsafe.max_error_m``
    NONFINITE_OUTPUT = "nonfinite_output"  # a NaN or infinite controller output
    SIGNAL = "signal"                      # SIGINT / SIGTERM; detail: the signal's name
    SWARM = "swarm"                        # another vehicle's failsafe landed this one; detail: its label@index
    ERROR = "error"                        # a fatal error of the flight (no position, not ready, ...); detail: what


@dataclass(frozen=True, slots=True)
class Failsafe:
    """A failsafe that tripped: its reason and detail, the action taken, when (vehicle clock, s since its boot)."""

    reason: FailsafeReason
    action: Action
    vehicle_t_s: float
    detail: str = ""

    @property
    def label(self) -> str:
        """The summary's word: the reason, then ``:detail`` when there is one (``"signal:SIGTERM"``)."""
        return f"{self.reason}:{self.detail}" if self.detail else str(self.reason)


@dataclass(slots=True)
class StepRecord:
    """One control step as it passes the pipeline's stages.

    In: the position, whether it is new, the step's time ``tick_s`` (loop clock, s: the position's time_boot_ms
    or the wall deadline), the vehicle's clock now ``now_v`` (s), the monotonic wall time ``wall_s`` (s, for the
    log only) and the flight's phase. Out: dt (s), mission time ``t_m`` (s), the reference (NED m), e (m),
    edot (m/s), the controllers' output ``u_raw``, the feed-forward ``u_ff`` (the path's ``PathStep.u_ff``) and
    the shaped setpoint ``u`` (NED m/s).
    """

    pos: Position
    fresh: bool
    tick_s: float
    now_v: float
    wall_s: float
    phase: Phase
    dt: float = 0.0
    t_m: float = 0.0
    ref: Vec3 = ZERO
    e: Vec3 = ZERO
    edot: Vec3 = ZERO
    u_raw: Vec3 = ZERO
    u_ff: Vec3 = ZERO
    u: Vec3 = ZERO
