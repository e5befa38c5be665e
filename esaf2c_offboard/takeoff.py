"""The take-off: a small state machine of its own (pure), as PX4's ``Takeoff``.

Climb to the mission's first altitude above where the vehicle stands, then the mission clock starts there, so a
mission means the same on PX4 and ArduPilot. ArduCopter climbs on MAV_CMD_NAV_TAKEOFF (it takes no velocity
setpoints on the ground): state ``COMMANDED``; on PX4 the controllers climb on a reference straight above the
start (:attr:`Takeoff.track`): state ``CLIMBING``. ``mission.takeoff_in_case`` (the paper's cases start on the
ground): the mission clock starts with the climb and the climb counts in the mission's figures; PX4's controllers
then fly the mission's own reference from the ground (state ``IN_CASE``: the climb is only watched), ArduCopter
still climbs on NAV_TAKEOFF. The sequencer sends the command and waits; this class says what to fly and when the
altitude is reached. Times are the loop's clock (s); positions NED (m, z down).
"""

from __future__ import annotations

from enum import StrEnum
from typing import Any

from esaf2c_offboard.mission import Mission
from esaf2c_offboard.mission.config import MissionConfig, Waypoint

Vec3 = tuple[float, float, float]


class TakeoffState(StrEnum):
    """Where a take-off is."""

    IDLE = "idle"              # not begun
    COMMANDED = "commanded"    # the autopilot climbs on MAV_CMD_NAV_TAKEOFF (ArduCopter)
    CLIMBING = "climbing"      # the controllers climb straight up on :attr:`Takeoff.track` (PX4)
    IN_CASE = "in_case"        # the controllers fly the mission from the ground; the climb is watched
    REACHED = "reached"        # the altitude less ``vehicle.takeoff_tolerance_m`` was reached
    FAILED = "failed"          # not reached within ``vehicle.takeoff_timeout_s``


class Takeoff:
    """One take-off to ``alt_m`` (up, m) above ``start_ned_m``; ``by_command``: the autopilot climbs on
    NAV_TAKEOFF. ``tolerance_m`` below the altitude counts as reached; ``timeout_s`` is the climb's bound."""

    def __init__(self, *, in_case: bool, tolerance_m: float, timeout_s: float) -> None:
        self.in_case = in_case
        self.tolerance_m = tolerance_m
        self.timeout_s = timeout_s
        self.state = TakeoffState.IDLE
        self.alt_m: float | None = None
        self.start_ned_m: Vec3 = (0.0, 0.0, 0.0)
        self.start_s = 0.0
        self.duration_s: float | None = None
        #: what the controllers follow while climbing (CLIMBING), else None
        self.track: Mission | None = None

    def begin(self, alt_m: float, start_ned_m: Vec3, *, by_command: bool, now_s: float) -> TakeoffState:
        """Begin the climb at ``now_s``; the state says who climbs (see the module's docstring)."""
        self.alt_m, self.start_ned_m, self.start_s = alt_m, start_ned_m, now_s
        if by_command:
            self.state = TakeoffState.COMMANDED
        elif self.in_case:
            self.state = TakeoffState.IN_CASE
        else:
            self.state = TakeoffState.CLIMBING
            x0, y0, _ = start_ned_m
            self.track = Mission(MissionConfig(points=(Waypoint(x0, y0, alt_m, self.timeout_s),)), start_ned_m)
        return self.state

    def high_enough(self, pos_ned_m: Vec3 | None) -> bool:
        """True when ``pos_ned_m`` is at the altitude less the tolerance."""
        return self.alt_m is not None and pos_ned_m is not None and -pos_ned_m[2] >= self.alt_m - self.tolerance_m

    def update(self, pos_ned_m: Vec3 | None, now_s: float) -> TakeoffState:
        """The climb at ``now_s`` with the vehicle at ``pos_ned_m`` (None: no position): REACHED at the altitude,
        FAILED past the timeout; once either, it stays."""
        if self.state in (TakeoffState.IDLE, TakeoffState.REACHED, TakeoffState.FAILED):
            return self.state
        if self.high_enough(pos_ned_m):
            self.state, self.duration_s, self.track = TakeoffState.REACHED, now_s - self.start_s, None
        elif now_s - self.start_s > self.timeout_s:
            self.state = TakeoffState.FAILED
        return self.state

    def mission_start_ned_m(self) -> Vec3:
        """Where the mission starts when the take-off is not in the case: above the start, at the altitude."""
        assert self.alt_m is not None
        return (self.start_ned_m[0], self.start_ned_m[1], -self.alt_m)

    def climb_reference(self, pos_ned_m: Vec3, t_s: float, mission: Mission) -> Vec3:
        """The logged reference of the autopilot's own climb at ``t_s`` since the take-off began: the mission's in
        the case, else straight above the vehicle at the altitude (NED m)."""
        if self.in_case:
            return mission.reference(t_s)[0]
        return (pos_ned_m[0], pos_ned_m[1], mission.first_target_ned_m[2])

    def report(self) -> dict[str, Any]:
        """The summary's ``takeoff``: altitude (m, up; None before it began), in the case, reached, duration (s)."""
        return {"alt_m": self.alt_m, "in_case": self.in_case, "reached": self.state == TakeoffState.REACHED,
                "duration_s": self.duration_s}
