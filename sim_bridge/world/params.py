"""The simulated vehicle's parameters: an AR.Drone-class airframe and its autopilot's onboard loops, from TOML."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from esaf2c_offboard.control.limits import VelocityLimits
from esaf2c_offboard.tomlconfig import ConfigError, LowLimits, build, option, validate
from sim_bridge.world.environment import read_tables

_POS: LowLimits = {"lo": 0.0, "lo_open": True}


@dataclass(frozen=True)
class VehicleParams:
    """An AR.Drone-class quadrotor and its onboard loops; SI units in the names, NED frames.

    Defaults equal ``configs/vehicle-ardrone.toml`` (sources there). The first block is the airframe
    the world integrates (``world.body``); the ``vel_``/``att_``/``rate_`` gains, limits and
    ``ff_mass_kg`` are the autopilot's onboard loops (``autopilot.loops``), in one table because a
    vehicle's parameter file holds both, as a PX4 parameter set does. Drag acts per NED axis on
    the air-relative velocity (a small-tilt simplification of body-axis rotor drag):
    F = -(drag_lin v_rel + drag_quad |v_rel| v_rel). Loop gains are in 1/s (P) and 1/s^2 (I).
    Battery sag scales every rotor's thrust by max(battery_sag_floor, 1 - battery_sag_per_s * t)
    with t the time with motors on: the same command gives less thrust (voltage sag lowers the
    rotor speed), so max thrust sags too and the onboard integrators must make up the loss.
    ``ff_mass_kg`` is the mass the onboard loop assumes for its thrust feed-forward (None: the
    true ``mass_kg``); ``load_vehicle_params`` keeps it at the file's mass when only ``mass_kg``
    is overridden, so a heavier vehicle is a disturbance the autopilot was not told about.
    The last block are the robustness-study perturbations, all neutral by default; its ``sp_`` fields are
    ArduCopter GUIDED's acceleration and jerk shaping of the velocity setpoint (``autopilot.shaping``).
    """

    mass_kg: float = option(0.429, **_POS)
    arm_m: float = option(0.1785, **_POS)
    ixx_kgm2: float = option(2.237568e-3, **_POS)
    iyy_kgm2: float = option(2.985236e-3, **_POS)
    izz_kgm2: float = option(4.80374e-3, **_POS)
    kq_over_kt_m: float = option(0.0301, **_POS)
    rotor_radius_m: float = option(0.1, **_POS)
    rotor_height_m: float = option(0.05, 0.0)
    rotor_thrust_max_n: float = option(1.75, **_POS)
    idle_thrust_frac: float = option(0.05, 0.0, 1.0)
    motor_tau_s: float = option(0.03, **_POS)
    drag_lin_nspm: tuple[float, float, float] = option((0.18, 0.18, 0.25), 0.0)
    drag_quad_ns2pm2: tuple[float, float, float] = option((0.02, 0.02, 0.02), 0.0)
    g_mps2: float = option(9.80665, **_POS)
    substep_s: float = option(0.001, hi=0.001, doc="integration step: 1 kHz or faster", **_POS)
    vel_kp_xy_ps: float = option(3.5, **_POS)
    vel_ki_xy_ps2: float = option(1.5, 0.0)
    vel_kp_z_ps: float = option(4.0, **_POS)
    vel_ki_z_ps2: float = option(3.0, 0.0)
    vel_int_max_mps2: float = option(3.0, 0.0)
    tilt_max_rad: float = option(0.5235987755982988, hi=math.pi / 2, hi_open=True, **_POS)
    vel_xy_max_mps: float = option(3.0, **_POS)
    climb_max_mps: float = option(1.0, **_POS)
    descent_max_mps: float = option(0.7, **_POS)
    accel_up_min_mps2: float = option(2.5, **_POS)
    takeoff_climb_mps: float = option(0.1, 0.0)
    att_kp_rp_ps: float = option(6.0, **_POS)
    att_kp_yaw_ps: float = option(3.0, **_POS)
    rate_max_rp_radps: float = option(3.5, **_POS)
    rate_max_yaw_radps: float = option(1.75, **_POS)
    rate_kp_rp_ps: float = option(25.0, **_POS)
    rate_ki_rp_ps2: float = option(10.0, 0.0)
    rate_kp_yaw_ps: float = option(8.0, **_POS)
    rate_ki_yaw_ps2: float = option(2.0, 0.0)
    rate_int_max_radps2: float = option(20.0, 0.0)
    ff_mass_kg: float | None = option(None, **_POS)
    rotor_thrust_scale: tuple[float, float, float, float] = option((1.0, 1.0, 1.0, 1.0), 0.0)
    battery_sag_per_s: float = option(0.0, 0.0)
    battery_sag_floor: float = option(0.5, hi=1.0, **_POS)
    vel_loop_speed_scale: float = option(1.0, **_POS)
    cmd_latency_s: float = option(0.0, 0.0, doc="velocity setpoint latency, s: a multiple of substep_s")
    sp_accel_xy_mps2: float = option(0.0, 0.0, doc="GUIDED shaping: horizontal setpoint acceleration limit, m/s^2 "
                                     "(ArduCopter WPNAV_ACCEL), 0 = no shaping")
    sp_jerk_xy_mps3: float = option(0.0, 0.0, doc="GUIDED shaping: horizontal jerk limit, m/s^3 (PSC_JERK_XY)")
    sp_accel_z_mps2: float = option(0.0, 0.0, doc="GUIDED shaping: vertical setpoint acceleration limit, m/s^2 "
                                    "(WPNAV_ACCEL_Z), 0 = no shaping")
    sp_jerk_z_mps3: float = option(0.0, 0.0, doc="GUIDED shaping: vertical jerk limit, m/s^3 (PSC_JERK_Z)")

    def __post_init__(self) -> None:
        validate(self)
        if self.rotor_thrust_max_n * sum(self.rotor_thrust_scale) <= self.mass_kg * self.g_mps2:
            raise ValueError(f"rotor_thrust_max_n = {self.rotor_thrust_max_n} N x 4 rotors cannot lift "
                             f"mass_kg = {self.mass_kg} kg: the vehicle could never hover")
        for accel, jerk in (("sp_accel_xy_mps2", "sp_jerk_xy_mps3"), ("sp_accel_z_mps2", "sp_jerk_z_mps3")):
            if (getattr(self, accel) > 0.0) != (getattr(self, jerk) > 0.0):
                raise ValueError(f"{accel} = {getattr(self, accel)} and {jerk} = {getattr(self, jerk)}: the "
                                 "setpoint shaping needs both (> 0) or neither (0)")
        n_lat = self.cmd_latency_s / self.substep_s
        if abs(n_lat - round(n_lat)) > 1e-6:
            raise ValueError(f"cmd_latency_s = {self.cmd_latency_s} s must be a multiple of "
                             f"substep_s = {self.substep_s} s")

    def velocity_limits(self) -> VelocityLimits:
        """The onboard velocity loop's setpoint limits (m/s): ``vel_xy_max_mps``, ``climb_max_mps``,
        ``descent_max_mps``."""
        return VelocityLimits(self.vel_xy_max_mps, self.climb_max_mps, self.descent_max_mps)

    @property
    def hover_thrust_frac(self) -> float:
        """Hover thrust as a fraction of the four rotors' maximum thrust (out of ground effect)."""
        return self.mass_kg * self.g_mps2 / (4.0 * self.rotor_thrust_max_n)


def load_vehicle_params(path: str | Path | Mapping[str, Any] | None = None, **overrides: Any) -> VehicleParams:
    """Vehicle parameters from a TOML file (a flat table or a ``[vehicle]`` table), then ``overrides``.

    None gives the defaults. Unknown keys and bad values raise ConfigError (a ValueError) naming the
    key. If ``mass_kg`` is overridden but ``ff_mass_kg`` is not, the onboard feed-forward keeps the
    file's mass (the autopilot does not know the vehicle got heavier).
    """
    data = read_tables(path, "vehicle")
    if isinstance(data.get("vehicle"), Mapping):
        if len(data) != 1:
            raise ConfigError(f"vehicle config: expected only a [vehicle] table, got {sorted(data)}")
        data = dict(data["vehicle"])
    base = build(VehicleParams, data, "vehicle")
    if not overrides:
        return base
    merged = {**data, **overrides}
    if "mass_kg" in overrides and "ff_mass_kg" not in overrides and merged.get("ff_mass_kg") is None:
        merged["ff_mass_kg"] = base.mass_kg
    return build(VehicleParams, merged, "vehicle")


def param_arrays(plist: Sequence[VehicleParams]) -> dict[str, Any]:
    """Numeric fields of per-vehicle params: a float (scalar) or a (k, 1) array (tuple) where all
    vehicles agree, else (N,) or (k, N) arrays; both broadcast against (N,) state rows.

    ``ff_mass_kg`` None is the vehicle's ``mass_kg``.
    """
    out: dict[str, Any] = {}
    for name in VehicleParams.__dataclass_fields__:
        vals = [getattr(p, name) for p in plist]
        if name == "ff_mass_kg":
            vals = [v if v is not None else p.mass_kg for v, p in zip(vals, plist)]
        if all(v == vals[0] for v in vals):
            out[name] = np.array(vals[0], dtype=float)[:, None] if isinstance(vals[0], tuple) else float(vals[0])
        else:
            out[name] = np.array(vals, dtype=float).T.copy()
    return out


def stack_rows(n: int, *vals: Any) -> np.ndarray:
    """Per-row gains as a (k, 1) array when all are scalars, else a (k, N) array."""
    if all(np.ndim(v) == 0 for v in vals):
        return np.array([float(v) for v in vals])[:, None]
    return np.vstack([np.broadcast_to(v, (n,)) for v in vals])
