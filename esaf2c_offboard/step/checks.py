"""The failsafe checks as functions of numbers (pure): the geofence box, runaway outputs, missed deadlines."""

from __future__ import annotations

import math

from esaf2c_offboard.step.record import FailsafeReason, Vec3


def outside_fence(pos_ned_m: Vec3, north: tuple[float, float], east: tuple[float, float], alt_max_m: float) -> bool:
    """True when a NED position is outside the geofence box (north, east ranges, ceiling up)."""
    x, y, z = pos_ned_m
    return not (north[0] <= x <= north[1] and east[0] <= y <= east[1] and -z <= alt_max_m)


def missed_deadlines(last_s: float, now_s: float, period_s: float) -> int:
    """How many control periods passed with no control step between steps at ``last_s`` and ``now_s`` (s).

    A deadline is missed when its period passed with no step: the gap less one period, in whole periods,
    rounded to the nearest (a step up to half a period late is on time), so 0 up to 1.5 periods, 1 up to 2.5.
    The flight counts them on the loop's clock (vehicle time_boot_ms, or the wall clock's deadlines) over the
    mission, up to its end; never across a wait for the pilot (no deadlines then).
    """
    return max(math.ceil((now_s - last_s) / period_s - 1.5), 0)


def runaway(u_raw: Vec3, e: Vec3, runaway_u_mps: float, max_error_m: float) -> FailsafeReason | None:
    """Why a control output (m/s) is unusable: non-finite, beyond ``runaway_u_mps`` or error (m) beyond
    ``max_error_m``; None when it is usable."""
    if not all(math.isfinite(v) for v in u_raw):
        return FailsafeReason.NONFINITE_OUTPUT
    if max(abs(v) for v in u_raw) > runaway_u_mps:
        return FailsafeReason.RUNAWAY_OUTPUT
    if max(abs(v) for v in e) > max_error_m:
        return FailsafeReason.RUNAWAY_ERROR
    return None
