"""What to fly, as the app's config says it (``[mission]``): hover points, waypoints, a sine, an identification
flight, a trajectory or shape, a QGroundControl plan or the vehicle's own mission.

It lives with the mission code, so the missions read their config without importing the app's whole config
(``esaf2c_offboard.config`` holds it as ``AppConfig.mission``).
"""

from __future__ import annotations

from dataclasses import dataclass

from esaf2c_offboard.control import AXES
from esaf2c_offboard.tomlconfig import option as _opt

#: the mission kinds flown as a trajectory (a CSV file or a built-in shape)
TRAJECTORY_KINDS = ("trajectory", "circle", "figure8", "helix")


@dataclass(frozen=True)
class Waypoint:
    """A point to hover at (hover) or pass through (waypoints): north, east, altitude up (m), hold (s)."""

    x_m: float = _opt(0.0, -1e4, 1e4)
    y_m: float = _opt(0.0, -1e4, 1e4)
    alt_m: float = _opt(1.0, 0.0, 1e4)
    hold_s: float = _opt(5.0, 0.0, 1e5)


CASE1_POINTS = (Waypoint(0.7, 0.8, 1.0, 5.0), Waypoint(0.7, 0.8, 1.2, 25.0))


@dataclass(frozen=True)
class MissionConfig:
    """What to fly: hover steps (default: the paper's Case 1), a sine, waypoints, or an identification flight.

    ``identify`` (for ``esaf2c-study identify``): hover at ``points[0]`` for its ``hold_s``, then per axis
    of ``identify_axes`` in turn ``identify_repeats`` velocity doublets of ``identify_amplitude_mps``,
    each ``identify_rest_s`` apart, back at ``points[0]``, then land (see ``esaf2c_offboard.mission``).
    """

    kind: str = _opt("hover", choices=("hover", "sine", "waypoints", "identify", *TRAJECTORY_KINDS),
                     doc="reference type (trajectory: trajectory_file; circle, figure8, helix: the shape_* keys)")
    points: tuple[Waypoint, ...] = _opt(CASE1_POINTS, min_len=1, doc="hover points / waypoints")
    cruise_mps: float = _opt(0.5, 0.0, 20.0, lo_open=True, doc="waypoints: reference speed between points, m/s")
    sine_center_m: tuple[float, float, float] = _opt((0.0, 0.0, 1.0), doc="sine: centre x, y, alt (m)")
    sine_amplitude_m: tuple[float, float, float] = _opt((0.7, 0.8, 0.2), doc="sine: amplitude x, y, alt (m)")
    sine_period_s: float = _opt(10.0, 0.0, 1e4, lo_open=True, doc="sine: period, s")
    sine_duration_s: float = _opt(30.0, 0.0, 1e5, lo_open=True, doc="sine: duration, s")
    takeoff_in_case: bool = _opt(False, doc="the paper's way: the mission clock starts on the ground and the climb "
                                 "counts in the figures; false: take-off to the first altitude, then the clock starts")
    identify_axes: tuple[str, ...] = _opt(AXES, min_len=1, choices=AXES,
                                          doc="identify: the NED axes excited, in turn (x, y, z)")
    identify_amplitude_mps: float = _opt(0.5, 0.0, 2.0, lo_open=True, doc="identify: doublet velocity, m/s")
    identify_step_s: float = _opt(1.2, 0.0, 10.0, lo_open=True,
                                  doc="identify: each half of the first doublet, s (the next ones alternate with "
                                      "half of it)")
    identify_repeats: int = _opt(3, 1, 20, doc="identify: doublets per axis, alternating in sign")
    identify_rest_s: float = _opt(2.0, 0.0, 60.0, doc="identify: hold at the start point after each doublet, s")
    trajectory_file: str = _opt("", doc="trajectory: CSV t_s,x_m,y_m,alt_m[,vx_mps,vy_mps,vz_mps][,ax_mps2,ay_mps2,"
                                "az_mps2] (NED velocities, vz down); x, y relative to its first point, placed at "
                                "the take-off point; alt_m up in the local frame")
    shape_size_m: tuple[float, float] = _opt((2.4, 1.2), 0.0, 1e3, lo_open=True,
                                             doc="circle, figure8, helix: extent north, east (m); circle: diameters")
    shape_period_s: float = _opt(14.0, 0.0, 1e4, lo_open=True, doc="circle, figure8, helix: one lap, s")
    shape_laps: int = _opt(3, 1, 1000, doc="circle, figure8, helix: laps")
    shape_ramp_s: float = _opt(2.0, 0.0, 600.0, doc="circle, figure8, helix: from rest to the lap's pace and back, s")
    shape_alt_m: float = _opt(1.0, 0.0, 1e4, lo_open=True, doc="circle, figure8, helix: altitude of the start, m")
    helix_climb_m: float = _opt(0.6, -1e4, 1e4, doc="helix: altitude gained over all laps (negative: down), m")
    hold_end_s: float = _opt(2.0, 0.0, 1e5, doc="trajectory, shapes, plan, vehicle: hold the last point, s")
    plan: str = _opt("", doc="a QGroundControl .plan file to fly instead of kind (its home = the local origin)")
    source: str = _opt("config", choices=("config", "vehicle"),
                       doc="vehicle: fly the mission uploaded to the autopilot (downloaded before take-off)")
    download_timeout_s: float = _opt(15.0, 0.0, 600.0, lo_open=True,
                                     doc="source = vehicle: wait for the mission's download and the home, wall s")
    route_accel_mps2: float = _opt(1.0, 0.0, 100.0, lo_open=True,
                                   doc="plan, vehicle: the largest acceleration of the route's corners and stops, "
                                       "m/s^2")

    def flown_kind(self) -> str:
        """What flies: "vehicle" (``source``), "plan" (a ``plan`` file), else ``kind``."""
        if self.source == "vehicle":
            return "vehicle"
        return "plan" if self.plan else self.kind

    def uses_points(self) -> bool:
        """True when ``points`` are flown (hover, waypoints, identify)."""
        return self.flown_kind() in ("hover", "waypoints", "identify")

    def builds_spline(self) -> bool:
        """True when the mission flies a spline (a trajectory kind, a plan, the vehicle's mission), not ``points``
        or the analytic sine."""
        return not self.uses_points() and self.flown_kind() != "sine"

    def identify_excursion_m(self) -> float:
        """identify: how far the reference goes from ``points[0]`` along an axis, m."""
        return self.identify_amplitude_mps * self.identify_step_s
