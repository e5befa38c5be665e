"""The simulated quadrotor: 12-state rigid body (eqs. 12-15), mixer (eq. 14), motor lag, onboard loops (pure).

Frames: NED world (x north, y east, z down; the ground is z = 0, altitude = -z) and FRD body.
Eq. (15) is already written with z down (Z'' = g - cos(theta) cos(phi) T / m) and with the
standard ZYX Euler angles (phi roll, theta pitch, psi yaw); we use it as is. Eq. (14) is a
"+" mixer: rotor 1 front (+x body), 2 left (-y), 3 rear, 4 right (+y), rotors 1 and 3 giving
+K_q/K_T yaw torque per newton; M1 = l (T2 - T4) is the roll, M2 = l (T1 - T3) the pitch torque.

Under the plant sit the vehicle's own loops, as on a PX4-like autopilot (Fig. 5: the
controllers under test command velocity): velocity PI -> acceleration -> tilt-limited
attitude and collective thrust -> attitude P -> body-rate PI -> torques -> mixer with
thrust limits -> first-order motor lag. The loops run every substep (1 kHz) on the true
state. Integration is RK4 with the rotor thrusts following their exact exponential lag
inside the substep; ground effect and wind are held over a substep.

Two implementations of the same equations: ``Quadrotor`` on plain floats and ``math`` (fast
for one vehicle, no numpy in the step) and ``QuadrotorBatch`` on numpy arrays of N vehicles.
We chose two hand-written paths over one generic ``xp`` path because the scalar step must cost
microseconds and its ground-contact branches would become ``where`` calls on every float;
``tests/test_plant_batch.py`` keeps the two equal to 1e-9.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from sim_bridge.environment import EnvironmentConfig, _read_mapping, dataclass_from_mapping, load_environment
from sim_bridge.ground import GroundEffectConfig, ground_effect_ratio_array
from sim_bridge.noise import BLOCK_ROWS, NoiseConfig, NormalStream, _check_seed
from sim_bridge.wind import DrydenDiscrete, GustTrain, WindConfig

__all__ = [
    "VehicleParams", "load_vehicle_params", "EnvironmentConfig", "WindConfig", "GroundEffectConfig",
    "NoiseConfig", "load_environment", "Quadrotor", "QuadrotorBatch", "mix", "rotor_wrench",
]

_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class VehicleParams:
    """An AR.Drone-class quadrotor and its onboard loops; SI units in the names, NED frames.

    Defaults equal ``configs/vehicle-ardrone.toml`` (sources there). Drag acts per NED axis on
    the air-relative velocity (a small-tilt simplification of body-axis rotor drag):
    F = -(drag_lin v_rel + drag_quad |v_rel| v_rel). Loop gains are in 1/s (P) and 1/s^2 (I).
    Battery sag scales every rotor's thrust by max(battery_sag_floor, 1 - battery_sag_per_s * t)
    with t the time with motors on: the same command gives less thrust (voltage sag lowers the
    rotor speed), so max thrust sags too and the onboard integrators must make up the loss.
    ``ff_mass_kg`` is the mass the onboard loop assumes for its thrust feed-forward (None: the
    true ``mass_kg``); ``load_vehicle_params`` keeps it at the file's mass when only ``mass_kg``
    is overridden, so a heavier vehicle is a disturbance the autopilot was not told about.
    The last block are the robustness-study perturbations, all neutral by default.
    """

    mass_kg: float = 0.429
    arm_m: float = 0.1785
    ixx_kgm2: float = 2.237568e-3
    iyy_kgm2: float = 2.985236e-3
    izz_kgm2: float = 4.80374e-3
    kq_over_kt_m: float = 0.0301
    rotor_radius_m: float = 0.1
    rotor_height_m: float = 0.05
    rotor_thrust_max_n: float = 1.75
    idle_thrust_frac: float = 0.05
    motor_tau_s: float = 0.03
    drag_lin_nspm: tuple[float, float, float] = (0.18, 0.18, 0.25)
    drag_quad_ns2pm2: tuple[float, float, float] = (0.02, 0.02, 0.02)
    g_mps2: float = 9.80665
    substep_s: float = 0.001
    vel_kp_xy_ps: float = 3.5
    vel_ki_xy_ps2: float = 1.5
    vel_kp_z_ps: float = 4.0
    vel_ki_z_ps2: float = 3.0
    vel_int_max_mps2: float = 3.0
    tilt_max_rad: float = 0.5235987755982988
    vel_xy_max_mps: float = 3.0
    climb_max_mps: float = 1.0
    descent_max_mps: float = 0.7
    accel_up_min_mps2: float = 2.5
    takeoff_climb_mps: float = 0.1
    att_kp_rp_ps: float = 6.0
    att_kp_yaw_ps: float = 3.0
    rate_max_rp_radps: float = 3.5
    rate_max_yaw_radps: float = 1.75
    rate_kp_rp_ps: float = 25.0
    rate_ki_rp_ps2: float = 10.0
    rate_kp_yaw_ps: float = 8.0
    rate_ki_yaw_ps2: float = 2.0
    rate_int_max_radps2: float = 20.0
    ff_mass_kg: float | None = None
    rotor_thrust_scale: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    battery_sag_per_s: float = 0.0
    battery_sag_floor: float = 0.5
    vel_loop_speed_scale: float = 1.0
    cmd_latency_s: float = 0.0

    def __post_init__(self) -> None:
        positive = ("mass_kg", "arm_m", "ixx_kgm2", "iyy_kgm2", "izz_kgm2", "kq_over_kt_m", "rotor_radius_m",
                    "rotor_thrust_max_n", "motor_tau_s", "g_mps2", "substep_s", "vel_kp_xy_ps", "vel_kp_z_ps",
                    "vel_xy_max_mps", "climb_max_mps", "descent_max_mps", "accel_up_min_mps2", "att_kp_rp_ps",
                    "att_kp_yaw_ps", "rate_max_rp_radps", "rate_max_yaw_radps", "rate_kp_rp_ps", "rate_kp_yaw_ps",
                    "battery_sag_floor", "vel_loop_speed_scale")
        nonneg = ("rotor_height_m", "vel_ki_xy_ps2", "vel_ki_z_ps2", "vel_int_max_mps2", "takeoff_climb_mps",
                  "rate_ki_rp_ps2", "rate_ki_yaw_ps2", "rate_int_max_radps2", "battery_sag_per_s", "cmd_latency_s",
                  "idle_thrust_frac")
        for name in positive:
            _check_number(name, getattr(self, name), lo=0.0, lo_open=True)
        for name in nonneg:
            _check_number(name, getattr(self, name), lo=0.0)
        _check_number("tilt_max_rad", self.tilt_max_rad, lo=0.0, lo_open=True, hi=math.pi / 2, hi_open=True)
        _check_number("idle_thrust_frac", self.idle_thrust_frac, lo=0.0, hi=1.0)
        _check_number("battery_sag_floor", self.battery_sag_floor, lo=0.0, lo_open=True, hi=1.0)
        if self.ff_mass_kg is not None:
            _check_number("ff_mass_kg", self.ff_mass_kg, lo=0.0, lo_open=True)
        for name, n in (("drag_lin_nspm", 3), ("drag_quad_ns2pm2", 3), ("rotor_thrust_scale", 4)):
            value = getattr(self, name)
            if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != n:
                raise ValueError(f"{name} must be {n} numbers, got {value!r}")
            for v in value:
                _check_number(name, v, lo=0.0)
            object.__setattr__(self, name, tuple(float(v) for v in value))
        if self.rotor_thrust_max_n * sum(self.rotor_thrust_scale) <= self.mass_kg * self.g_mps2:
            raise ValueError(f"rotor_thrust_max_n = {self.rotor_thrust_max_n} N x 4 rotors cannot lift "
                             f"mass_kg = {self.mass_kg} kg: the vehicle could never hover")
        if self.substep_s > 0.001 + 1e-15:
            raise ValueError(f"substep_s must be <= 0.001 s (integration at 1 kHz or more), got {self.substep_s}")
        n_lat = self.cmd_latency_s / self.substep_s
        if abs(n_lat - round(n_lat)) > 1e-6:
            raise ValueError(f"cmd_latency_s = {self.cmd_latency_s} s must be a multiple of "
                             f"substep_s = {self.substep_s} s")

    @property
    def hover_thrust_frac(self) -> float:
        """Hover thrust as a fraction of the four rotors' maximum thrust (out of ground effect)."""
        return self.mass_kg * self.g_mps2 / (4.0 * self.rotor_thrust_max_n)


def load_vehicle_params(path: str | Path | Mapping[str, Any] | None = None, **overrides: Any) -> VehicleParams:
    """Vehicle parameters from a TOML file (a flat table or a ``[vehicle]`` table), then ``overrides``.

    None gives the defaults. Unknown keys and bad values raise ValueError naming the key. If
    ``mass_kg`` is overridden but ``ff_mass_kg`` is not, the onboard feed-forward keeps the
    file's mass (the autopilot does not know the vehicle got heavier).
    """
    data = dict(_read_mapping(path, "vehicle"))
    if "vehicle" in data and isinstance(data["vehicle"], Mapping):
        if len(data) != 1:
            raise ValueError(f"vehicle config: expected only a [vehicle] table, got {sorted(data)}")
        data = dict(data["vehicle"])
    base = dataclass_from_mapping(VehicleParams, data, "vehicle")
    if not overrides:
        return base
    merged = dict(data)
    merged.update(overrides)
    if "mass_kg" in overrides and "ff_mass_kg" not in overrides and merged.get("ff_mass_kg") is None:
        merged["ff_mass_kg"] = base.mass_kg
    return dataclass_from_mapping(VehicleParams, merged, "vehicle")


def _check_number(name: str, value: Any, lo: float | None = None, hi: float | None = None,
                  lo_open: bool = False, hi_open: bool = False) -> None:
    """ValueError naming ``name`` unless ``value`` is a finite real number in the given range."""
    number = isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool)
    if not number or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if lo is not None and (value < lo or (lo_open and value == lo)):
        raise ValueError(f"{name} must be {'>' if lo_open else '>='} {lo}, got {value!r}")
    if hi is not None and (value > hi or (hi_open and value == hi)):
        raise ValueError(f"{name} must be {'<' if hi_open else '<='} {hi}, got {value!r}")


def _check_vec(name: str, value: Any, n: int = 3) -> tuple[float, ...]:
    """A tuple of ``n`` finite floats, or ValueError naming ``name``."""
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {n} numbers, got {value!r}") from None
    if len(out) != n or not all(math.isfinite(v) for v in out):
        raise ValueError(f"{name} must be {n} finite numbers, got {value!r}")
    return out


def _wrap_pi(a: float) -> float:
    """Angle wrapped to [-pi, pi) (rad); same formula as the batch path."""
    return a - _TWO_PI * math.floor(a * (1.0 / _TWO_PI) + 0.5)


def _rhs(vx: float, vy: float, vz: float, phi: float, th: float, psi: float, p: float, q: float, r: float,
         thrust: float, m1: float, m2: float, m3: float, k: tuple) -> tuple:
    """Derivatives of (v, euler, rates), eq. (15) plus drag on the air-relative velocity; NED, FRD.

    ``k`` = (inv_m, g, wx, wy, wz, (drag_lin / m) xyz, (drag_quad / m) xyz, jx, jy, jz, inv_ixx, inv_iyy, inv_izz).
    """
    inv_m, g, wx, wy, wz, dlx, dly, dlz, dqx, dqy, dqz, jx, jy, jz, iix, iiy, iiz = k
    sphi = math.sin(phi)
    cphi = math.cos(phi)
    sth = math.sin(th)
    cth = math.cos(th)
    spsi = math.sin(psi)
    cpsi = math.cos(psi)
    rx = vx - wx
    ry = vy - wy
    rz = vz - wz
    tm = thrust * inv_m
    sth_cphi_tm = sth * cphi * tm
    sphi_tm = sphi * tm
    ax = -(spsi * sphi_tm + cpsi * sth_cphi_tm) - (dlx + dqx * abs(rx)) * rx
    ay = cpsi * sphi_tm - spsi * sth_cphi_tm - (dly + dqy * abs(ry)) * ry
    az = g - cth * cphi * tm - (dlz + dqz * abs(rz)) * rz
    qs = q * sphi + r * cphi
    phid = p + qs * sth / cth
    thd = q * cphi - r * sphi
    psid = qs / cth
    pd = q * r * jx + m1 * iix
    qd = r * p * jy + m2 * iiy
    rd = p * q * jz + m3 * iiz
    return ax, ay, az, phid, thd, psid, pd, qd, rd


class Quadrotor:
    """One simulated quadrotor with its onboard loops and disturbances; pure, seeded, plain floats.

    Starts at rest; on the ground (landed, rotors idle) if ``pos_ned_m`` has z >= 0, otherwise
    in exact hover equilibrium (no wind). ``step`` advances ``dt_s`` in substeps of
    ``params.substep_s``; the velocity setpoint is NED (m/s), limited by the onboard loop to
    ``vel_xy_max_mps`` horizontally and ``climb_max_mps`` / ``descent_max_mps`` vertically.
    """

    def __init__(self, params: VehicleParams = VehicleParams(), env: EnvironmentConfig = EnvironmentConfig(),
                 seed: int = 0, pos_ned_m: Sequence[float] = (0.0, 0.0, 0.0), yaw_rad: float = 0.0) -> None:
        if not isinstance(params, VehicleParams):
            raise ValueError(f"params must be a VehicleParams, got {type(params).__name__}")
        if not isinstance(env, EnvironmentConfig):
            raise ValueError(f"env must be an EnvironmentConfig, got {type(env).__name__}")
        _check_seed("seed", seed)
        pos = _check_vec("pos_ned_m", pos_ned_m)
        _check_number("yaw_rad", yaw_rad)
        self.params = params
        self.env = env
        self.seed = int(seed)
        pr = params
        h = pr.substep_s
        self._h = h
        self._wind_every = _period_in_substeps("wind.sample_time_s", env.wind.sample_time_s, h)
        self._noise_every = _period_in_substeps("noise.sample_time_s", env.noise.sample_time_s, h)
        self._sub = 0
        self._m = pr.mass_kg
        self._g = pr.g_mps2
        ff_m = pr.ff_mass_kg if pr.ff_mass_kg is not None else pr.mass_kg
        self._ff_m = ff_m
        self._k_base = [1.0 / pr.mass_kg, pr.g_mps2, 0.0, 0.0, 0.0, *(d / pr.mass_kg for d in pr.drag_lin_nspm),
                        *(d / pr.mass_kg for d in pr.drag_quad_ns2pm2),
                        (pr.iyy_kgm2 - pr.izz_kgm2) / pr.ixx_kgm2, (pr.izz_kgm2 - pr.ixx_kgm2) / pr.iyy_kgm2,
                        (pr.ixx_kgm2 - pr.iyy_kgm2) / pr.izz_kgm2,
                        1.0 / pr.ixx_kgm2, 1.0 / pr.iyy_kgm2, 1.0 / pr.izz_kgm2]
        self._e_half = math.exp(-0.5 * h / pr.motor_tau_s)
        self._e_full = math.exp(-h / pr.motor_tau_s)
        s = pr.vel_loop_speed_scale
        self._gains = (pr.vel_kp_xy_ps * s, pr.vel_ki_xy_ps2 * s * s * h,
                       pr.vel_kp_z_ps * s, pr.vel_ki_z_ps2 * s * s * h)
        self._tan_tilt = math.tan(pr.tilt_max_rad)
        n_lat = int(round(pr.cmd_latency_s / h))
        self._fifo: deque | None = deque([(0.0, 0.0, 0.0)] * n_lat) if n_lat else None
        self._ge_on = env.ground_effect.enabled
        self._ge_hmin = env.ground_effect.min_height_over_radius * pr.rotor_radius_m
        # state (NED, FRD body), motor lag states (N, before rotor scale and ground effect), loop integrators
        self._x, self._y, self._z = pos
        self._vx = self._vy = self._vz = 0.0
        self._phi = self._th = 0.0
        self._psi = _wrap_pi(float(yaw_rad))
        self._p = self._q = self._r = 0.0
        self._yaw_sp = float(yaw_rad)
        self._ivx = self._ivy = self._ivz = 0.0
        self._ip = self._iq = self._ir = 0.0
        self._t_motor = 0.0
        self.on_ground = self._z >= 0.0
        if self.on_ground:
            self._z = 0.0
            self._mot = [0.0, 0.0, 0.0, 0.0]
        else:
            ge = self._ge_ratio(self._z)
            fz = pr.mass_kg * pr.g_mps2 / (ff_m * ge * sum(pr.rotor_thrust_scale) / 4.0)
            self._ivz = (pr.g_mps2 - fz)
            self._mot = [ff_m * fz / 4.0] * 4
        # disturbances
        self._wind = env.wind.mean_ned_mps
        self._dry = DrydenDiscrete(env.wind) if env.wind.dryden_enabled else None
        if self._dry is not None:
            self._dry_stream = NormalStream(seed, env.wind.dryden_seed, 5)
            self._dry_state = self._dry.initial(self._dry_stream.next_row())
        self._gusts = GustTrain(env.wind, seed) if env.wind.gusts_enabled else None
        self._noise_stream = NormalStream(seed, env.noise.seed, 3) if env.noise.enabled else None
        self._noise_std = math.sqrt(env.noise.variance_m2)
        self._noise = (0.0, 0.0, 0.0)
        self._update_wind()
        self._update_noise()

    # ----------------------------------------------------------------- outputs
    @property
    def t_s(self) -> float:
        """Simulated time since construction (s)."""
        return self._sub * self._h

    @property
    def pos_ned_m(self) -> tuple[float, float, float]:
        """True position NED (m)."""
        return (self._x, self._y, self._z)

    @property
    def vel_ned_mps(self) -> tuple[float, float, float]:
        """True velocity NED (m/s)."""
        return (self._vx, self._vy, self._vz)

    @property
    def euler_rad(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) ZYX Euler angles (rad), yaw wrapped to [-pi, pi)."""
        return (self._phi, self._th, _wrap_pi(self._psi))

    @property
    def rates_body_radps(self) -> tuple[float, float, float]:
        """Body rates (p, q, r), FRD (rad/s)."""
        return (self._p, self._q, self._r)

    @property
    def rotor_thrust_n(self) -> tuple[float, float, float, float]:
        """Actual rotor thrusts T1..T4 (N), after motor lag, rotor scale, battery sag and ground effect."""
        ge = self._ge_ratio(self._z) * self._sag()
        sc = self.params.rotor_thrust_scale
        return tuple(sc[i] * ge * self._mot[i] for i in range(4))

    @property
    def wind_ned_mps(self) -> tuple[float, float, float]:
        """Current wind NED (m/s): mean + Dryden turbulence + gust."""
        return self._wind

    @property
    def state(self) -> tuple[float, ...]:
        """The 12 states of eq. (12) as (x, y, z, vx, vy, vz, roll, pitch, yaw, p, q, r); NED, FRD, SI."""
        return (self._x, self._y, self._z, self._vx, self._vy, self._vz,
                self._phi, self._th, self._psi, self._p, self._q, self._r)

    def measured_pos_ned_m(self) -> tuple[float, float, float]:
        """True position plus the current band-limited noise sample, NED (m)."""
        n = self._noise
        return (self._x + n[0], self._y + n[1], self._z + n[2])

    def set_state(self, pos_ned_m: Sequence[float] | None = None, vel_ned_mps: Sequence[float] | None = None,
                  euler_rad: Sequence[float] | None = None, rates_body_radps: Sequence[float] | None = None) -> None:
        """Overwrite parts of the rigid-body state (for tests and scenarios); z < 0 means airborne."""
        if pos_ned_m is not None:
            self._x, self._y, self._z = _check_vec("pos_ned_m", pos_ned_m)
        if vel_ned_mps is not None:
            self._vx, self._vy, self._vz = _check_vec("vel_ned_mps", vel_ned_mps)
        if euler_rad is not None:
            phi, th, psi = _check_vec("euler_rad", euler_rad)
            if abs(th) >= 0.5 * math.pi:
                raise ValueError(f"euler_rad pitch must be inside (-pi/2, pi/2), got {th}")
            self._phi, self._th, self._psi = phi, th, _wrap_pi(psi)
        if rates_body_radps is not None:
            self._p, self._q, self._r = _check_vec("rates_body_radps", rates_body_radps)
        self.on_ground = self._z >= 0.0 and self._vz >= 0.0
        if self.on_ground:
            self._land()

    # ----------------------------------------------------------------- stepping
    def step(self, vel_sp_ned_mps: Sequence[float], dt_s: float, yaw_sp_rad: float | None = None,
             motors_on: bool = True) -> None:
        """Advance ``dt_s`` (a multiple of ``substep_s``) with velocity setpoint NED (m/s).

        ``yaw_sp_rad`` None keeps the last yaw setpoint; ``motors_on`` False stops the rotors
        (disarmed) and resets the loop integrators.
        """
        cmd = _check_vec("vel_sp_ned_mps", vel_sp_ned_mps)
        n_sub = _substeps(dt_s, self._h)
        if yaw_sp_rad is not None:
            _check_number("yaw_sp_rad", yaw_sp_rad)
            self._yaw_sp = float(yaw_sp_rad)
        pr = self.params
        vxy_max = pr.vel_xy_max_mps
        sp_h = math.hypot(cmd[0], cmd[1])
        cx, cy = cmd[0], cmd[1]
        if sp_h > vxy_max:
            cx, cy = cx * vxy_max / sp_h, cy * vxy_max / sp_h
        cz = min(max(cmd[2], -pr.climb_max_mps), pr.descent_max_mps)
        cmd = (cx, cy, cz)
        for _ in range(n_sub):
            self._substep(cmd, bool(motors_on))
        if not math.isfinite(self._x + self._y + self._z + self._vx + self._vy + self._vz + self._phi + self._th
                             + self._psi + self._p + self._q + self._r):
            raise RuntimeError(f"plant state became non-finite at t = {self.t_s:.3f} s (pitch through +-90 deg, "
                               "the Euler-angle singularity of eq. (15)?)")

    def _ge_ratio(self, z: float) -> float:
        if not self._ge_on:
            return 1.0
        h = -z + self.params.rotor_height_m
        if h < self._ge_hmin:
            h = self._ge_hmin
        k = self.params.rotor_radius_m / (4.0 * h)
        return 1.0 / (1.0 - k * k)

    def _sag(self) -> float:
        """Battery sag factor on rotor thrust: 1 - battery_sag_per_s * (time with motors on), floored."""
        pr = self.params
        if not pr.battery_sag_per_s:
            return 1.0
        return max(pr.battery_sag_floor, 1.0 - pr.battery_sag_per_s * self._t_motor)

    def _land(self) -> None:
        """Ground contact: no penetration, velocities killed, attitude levelled (yaw kept)."""
        self._z = 0.0
        self._vx = self._vy = self._vz = 0.0
        self._phi = self._th = 0.0
        self._p = self._q = self._r = 0.0
        self.on_ground = True

    def _substep(self, cmd: tuple[float, float, float], motors_on: bool) -> None:
        pr = self.params
        h = self._h
        if self._fifo is not None:
            self._fifo.append(cmd)
            cmd = self._fifo.popleft()
        cx, cy, cz = cmd
        vx, vy, vz = self._vx, self._vy, self._vz
        phi, th, psi = self._phi, self._th, self._psi
        p, q, r = self._p, self._q, self._r
        tmax = pr.rotor_thrust_max_n
        if not motors_on:
            t1 = t2 = t3 = t4 = 0.0
            self._ivx = self._ivy = self._ivz = self._ip = self._iq = self._ir = 0.0
        elif self.on_ground and cz > -pr.takeoff_climb_mps:
            t1 = t2 = t3 = t4 = pr.idle_thrust_frac * tmax
            self._ivx = self._ivy = self._ivz = self._ip = self._iq = self._ir = 0.0
        else:
            if self.on_ground:
                self._ivx = self._ivy = self._ivz = self._ip = self._iq = self._ir = 0.0
            kpxy, kixy_h, kpz, kiz_h = self._gains
            imax = pr.vel_int_max_mps2
            ex, ey, ez = cx - vx, cy - vy, cz - vz
            ax = kpxy * ex + self._ivx
            ay = kpxy * ey + self._ivy
            az = kpz * ez + self._ivz
            v = self._ivx + kixy_h * ex
            self._ivx = -imax if v < -imax else (imax if v > imax else v)
            v = self._ivy + kixy_h * ey
            self._ivy = -imax if v < -imax else (imax if v > imax else v)
            v = self._ivz + kiz_h * ez
            self._ivz = -imax if v < -imax else (imax if v > imax else v)
            fz = self._g - az
            if fz < pr.accel_up_min_mps2:
                fz = pr.accel_up_min_mps2
            ah2 = ax * ax + ay * ay
            amax = fz * self._tan_tilt
            if ah2 > amax * amax:
                sc = amax / math.sqrt(ah2)
                ax *= sc
                ay *= sc
            spsi, cpsi = math.sin(psi), math.cos(psi)
            af = cpsi * ax + spsi * ay
            ar = cpsi * ay - spsi * ax
            fn = math.sqrt(af * af + ar * ar + fz * fz)
            phi_sp = math.asin(ar / fn)
            th_sp = math.atan2(-af, fz)
            thrust_sp = self._ff_m * fn
            rmax, rmaxy = pr.rate_max_rp_radps, pr.rate_max_yaw_radps
            p_sp = pr.att_kp_rp_ps * (phi_sp - phi)
            p_sp = -rmax if p_sp < -rmax else (rmax if p_sp > rmax else p_sp)
            q_sp = pr.att_kp_rp_ps * (th_sp - th)
            q_sp = -rmax if q_sp < -rmax else (rmax if q_sp > rmax else q_sp)
            r_sp = pr.att_kp_yaw_ps * _wrap_pi(self._yaw_sp - psi)
            r_sp = -rmaxy if r_sp < -rmaxy else (rmaxy if r_sp > rmaxy else r_sp)
            ep, eq, er = p_sp - p, q_sp - q, r_sp - r
            alp = pr.rate_kp_rp_ps * ep + self._ip
            alq = pr.rate_kp_rp_ps * eq + self._iq
            alr = pr.rate_kp_yaw_ps * er + self._ir
            rimax = pr.rate_int_max_radps2
            kirp_h, kiy_h = pr.rate_ki_rp_ps2 * h, pr.rate_ki_yaw_ps2 * h
            v = self._ip + kirp_h * ep
            self._ip = -rimax if v < -rimax else (rimax if v > rimax else v)
            v = self._iq + kirp_h * eq
            self._iq = -rimax if v < -rimax else (rimax if v > rimax else v)
            v = self._ir + kiy_h * er
            self._ir = -rimax if v < -rimax else (rimax if v > rimax else v)
            t1, t2, t3, t4 = mix(thrust_sp, pr.ixx_kgm2 * alp, pr.iyy_kgm2 * alq, pr.izz_kgm2 * alr,
                                  pr.arm_m, pr.kq_over_kt_m, tmax)
        # dynamics
        sc = pr.rotor_thrust_scale
        ge = self._ge_ratio(self._z) * self._sag()
        m = self._mot
        a1, a2, a3, a4 = sc[0] * ge * m[0], sc[1] * ge * m[1], sc[2] * ge * m[2], sc[3] * ge * m[3]
        c1, c2, c3, c4 = sc[0] * ge * t1, sc[1] * ge * t2, sc[2] * ge * t3, sc[3] * ge * t4
        arm, kq = pr.arm_m, pr.kq_over_kt_m
        u_t = c1 + c2 + c3 + c4
        u_1 = arm * (c2 - c4)
        u_2 = arm * (c1 - c3)
        u_3 = kq * (c1 - c2 + c3 - c4)
        d_t = a1 + a2 + a3 + a4 - u_t
        d_1 = arm * (a2 - a4) - u_1
        d_2 = arm * (a1 - a3) - u_2
        d_3 = kq * (a1 - a2 + a3 - a4) - u_3
        airborne = not self.on_ground
        if self.on_ground and d_t + u_t > self._m * self._g:
            airborne = True
            self.on_ground = False
        if airborne:
            k = self._k_base
            k[2], k[3], k[4] = self._wind
            kk = tuple(k)
            eh = self._e_half
            ef = self._e_full
            x0, y0, z0 = self._x, self._y, self._z
            k1 = _rhs(vx, vy, vz, phi, th, psi, p, q, r, u_t + d_t, u_1 + d_1, u_2 + d_2, u_3 + d_3, kk)
            hh = 0.5 * h
            s1 = (vx + hh * k1[0], vy + hh * k1[1], vz + hh * k1[2], phi + hh * k1[3], th + hh * k1[4],
                  psi + hh * k1[5], p + hh * k1[6], q + hh * k1[7], r + hh * k1[8])
            ut, u1, u2, u3 = u_t + d_t * eh, u_1 + d_1 * eh, u_2 + d_2 * eh, u_3 + d_3 * eh
            k2 = _rhs(*s1, ut, u1, u2, u3, kk)
            s2 = (vx + hh * k2[0], vy + hh * k2[1], vz + hh * k2[2], phi + hh * k2[3], th + hh * k2[4],
                  psi + hh * k2[5], p + hh * k2[6], q + hh * k2[7], r + hh * k2[8])
            k3 = _rhs(*s2, ut, u1, u2, u3, kk)
            s3 = (vx + h * k3[0], vy + h * k3[1], vz + h * k3[2], phi + h * k3[3], th + h * k3[4],
                  psi + h * k3[5], p + h * k3[6], q + h * k3[7], r + h * k3[8])
            k4 = _rhs(*s3, u_t + d_t * ef, u_1 + d_1 * ef, u_2 + d_2 * ef, u_3 + d_3 * ef, kk)
            h6 = h / 6.0
            self._x = x0 + h6 * (vx + 2.0 * (s1[0] + s2[0]) + s3[0])
            self._y = y0 + h6 * (vy + 2.0 * (s1[1] + s2[1]) + s3[1])
            self._z = z0 + h6 * (vz + 2.0 * (s1[2] + s2[2]) + s3[2])
            self._vx = vx + h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0])
            self._vy = vy + h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1])
            self._vz = vz + h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2])
            self._phi = phi + h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3])
            self._th = th + h6 * (k1[4] + 2.0 * (k2[4] + k3[4]) + k4[4])
            self._psi = _wrap_pi(psi + h6 * (k1[5] + 2.0 * (k2[5] + k3[5]) + k4[5]))
            self._p = p + h6 * (k1[6] + 2.0 * (k2[6] + k3[6]) + k4[6])
            self._q = q + h6 * (k1[7] + 2.0 * (k2[7] + k3[7]) + k4[7])
            self._r = r + h6 * (k1[8] + 2.0 * (k2[8] + k3[8]) + k4[8])
            if self._z > 0.0:
                self._land()
        ef = self._e_full
        m[0] = t1 + (m[0] - t1) * ef
        m[1] = t2 + (m[1] - t2) * ef
        m[2] = t3 + (m[2] - t3) * ef
        m[3] = t4 + (m[3] - t4) * ef
        if motors_on:
            self._t_motor += h
        self._sub += 1
        if self._sub % self._wind_every == 0:
            self._update_wind()
        if self._sub % self._noise_every == 0:
            self._update_noise()

    def _update_wind(self) -> None:
        """Draw the wind sample held until the next wind sample time."""
        wx, wy, wz = self.env.wind.mean_ned_mps
        if self._dry is not None:
            if self._sub > 0:
                self._dry_state = self._dry.step(self._dry_state, self._dry_stream.next_row())
            u, v, w = self._dry.output(self._dry_state)
            wx, wy, wz = wx + u, wy + v, wz + w
        if self._gusts is not None:
            gx, gy, gz = self._gusts.at(self._sub * self._h)
            wx, wy, wz = wx + gx, wy + gy, wz + gz
        self._wind = (wx, wy, wz)

    def _update_noise(self) -> None:
        """Draw the position-noise sample held until the next noise sample time."""
        if self._noise_stream is not None:
            n = self._noise_stream.next_row()
            s = self._noise_std
            self._noise = (s * n[0], s * n[1], s * n[2])


def rotor_wrench(t1: float, t2: float, t3: float, t4: float, arm: float,
                 kq: float) -> tuple[float, float, float, float]:
    """Collective thrust (N) and body torques M1, M2, M3 (N m) from rotor thrusts (N), eq. (14)."""
    return t1 + t2 + t3 + t4, arm * (t2 - t4), arm * (t1 - t3), kq * (t1 - t2 + t3 - t4)


def mix(thrust: float, m1: float, m2: float, m3: float, arm: float, kq: float, tmax: float) -> tuple:
    """Rotor thrusts (N) from collective thrust (N) and torques (N m) by inverting eq. (14), with limits.

    If a rotor would exceed ``tmax`` (or go below 0) all four are shifted together first, so the
    torques (attitude) are kept at the expense of collective thrust, then each is clipped.
    """
    t4q = 0.25 * thrust
    a = m2 * (0.5 / arm)
    b = m1 * (0.5 / arm)
    c = m3 * (0.25 / kq)
    r1 = t4q + a + c
    r2 = t4q + b - c
    r3 = t4q - a + c
    r4 = t4q - b - c
    hi = max(r1, r2, r3, r4)
    lo = min(r1, r2, r3, r4)
    if hi > tmax:
        shift = tmax - hi
    elif lo < 0.0:
        shift = -lo
    else:
        shift = 0.0
    if shift:
        r1 += shift
        r2 += shift
        r3 += shift
        r4 += shift
        r1 = 0.0 if r1 < 0.0 else (tmax if r1 > tmax else r1)
        r2 = 0.0 if r2 < 0.0 else (tmax if r2 > tmax else r2)
        r3 = 0.0 if r3 < 0.0 else (tmax if r3 > tmax else r3)
        r4 = 0.0 if r4 < 0.0 else (tmax if r4 > tmax else r4)
    return r1, r2, r3, r4


def _period_in_substeps(name: str, period_s: float, substep_s: float) -> int:
    """A sample period as a whole number of substeps, or ValueError."""
    n = period_s / substep_s
    if n < 1.0 - 1e-9 or abs(n - round(n)) > 1e-6:
        raise ValueError(f"{name} = {period_s} s must be a multiple of the substep {substep_s} s")
    return int(round(n))


def _substeps(dt_s: float, substep_s: float) -> int:
    """Number of substeps in ``dt_s``, or ValueError if it is not a positive multiple."""
    if isinstance(dt_s, bool) or not isinstance(dt_s, (int, float)) or not math.isfinite(dt_s) or dt_s <= 0.0:
        raise ValueError(f"dt_s must be a finite number > 0, got {dt_s!r}")
    n = dt_s / substep_s
    if abs(n - round(n)) > 1e-6 or round(n) < 1:
        raise ValueError(f"dt_s = {dt_s} s must be a multiple of the substep {substep_s} s")
    return int(round(n))


def _param_arrays(plist: Sequence[VehicleParams]) -> dict[str, Any]:
    """Numeric fields of per-vehicle params: a float (scalar) or a (k, 1) array (tuple) where all
    vehicles agree, else (N,) or (k, N) arrays; both broadcast against (N,) state rows."""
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


def _stack(n: int, *vals: Any) -> np.ndarray:
    """Per-row gains as a (k, 1) array when all are scalars, else a (k, N) array."""
    if all(np.ndim(v) == 0 for v in vals):
        return np.array([float(v) for v in vals])[:, None]
    return np.vstack([np.broadcast_to(v, (n,)) for v in vals])


def _sincos(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """sin and cos of angles in [-pi, pi] from the half-angle tangent (numpy's float64 tan is
    vectorised, its sin and cos are not: this is ~3x faster and within 2 ulp)."""
    t = np.tan(0.5 * x)
    t2 = t * t
    inv = 1.0 / (1.0 + t2)
    return 2.0 * t * inv, (1.0 - t2) * inv


_ROT1 = [1, 2, 0]
_ROT2 = [2, 0, 1]


def _rhs_batch(v: np.ndarray, u: np.ndarray, wind: np.ndarray, c: dict, out: np.ndarray,
               trig: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Batched :func:`_rhs`: ``v`` (9, N) = (vx, vy, vz, roll, pitch, yaw, p, q, r), ``u`` (4, N) thrust + torques.

    ``trig`` is (sin, cos) of ``v[3:6]`` when the caller already has it. Written into ``out``
    with the scalar path's operation order, so both round alike.
    """
    sn, cs = _sincos(v[3:6]) if trig is None else trig
    sphi, sth, spsi = sn
    cphi, cth, cpsi = cs
    rel = v[0:3] - wind
    drag = (c["dl_m"] + c["dq_m"] * np.abs(rel)) * rel
    tm = u[0] * c["inv_m"]
    a = sth * cphi
    a *= tm
    b = sphi * tm
    np.multiply(spsi, b, out=out[0])
    out[0] += cpsi * a
    np.multiply(spsi, a, out=out[1])
    out[1] -= cpsi * b
    np.multiply(cth, cphi, out=out[2])
    out[2] *= tm
    acc = out[0:3]
    np.negative(acc, out=acc)
    out[2] += c["g"]
    acc -= drag
    p, q, r = v[6], v[7], v[8]
    qs = q * sphi
    qs += r * cphi
    np.multiply(qs, sth, out=out[3])
    out[3] /= cth
    out[3] += p
    np.multiply(q, cphi, out=out[4])
    out[4] -= r * sphi
    np.divide(qs, cth, out=out[5])
    w = v[6:9]
    np.multiply(w[_ROT1], w[_ROT2], out=out[6:9])
    out[6:9] *= c["j3"]
    out[6:9] += u[1:4] * c["ii3"]
    return out


class QuadrotorBatch:
    """N quadrotors at once on numpy arrays: the equations of :class:`Quadrotor`, the same random streams per seed.

    ``params`` is one ``VehicleParams`` for all or a sequence of N (per-vehicle perturbations;
    ``substep_s`` must agree). ``noise_power`` (N,) in m^2 s turns position noise on with a
    per-vehicle power (Case 3: several powers in one batch); None uses ``env.noise``.
    ``wind_on`` (N,) switches Dryden turbulence and gusts per vehicle (the mean wind stays), so
    calm and windy cases share one batch; None keeps ``env.wind``'s switches for all.
    State is held as arrays ``(n_states, N)``; outputs are ``(N, 3)`` etc. Vehicle i equals
    ``Quadrotor(params[i], env_i, seeds[i])`` where env_i has noise power ``noise_power[i]`` and
    Dryden / gusts on only where ``wind_on[i]``.
    """

    def __init__(self, params: VehicleParams | Sequence[VehicleParams], env: EnvironmentConfig, seeds: Sequence[int],
                 pos_ned_m: np.ndarray | Sequence[float] | None = None, noise_power: Sequence[float] | None = None,
                 yaw_rad: float | Sequence[float] = 0.0, wind_on: Sequence[bool] | None = None) -> None:
        seeds = [int(s) for s in seeds]
        n = len(seeds)
        if n < 1:
            raise ValueError("seeds must hold at least one seed")
        for s in seeds:
            _check_seed("seeds[i]", s)
        if not isinstance(env, EnvironmentConfig):
            raise ValueError(f"env must be an EnvironmentConfig, got {type(env).__name__}")
        plist = [params] * n if isinstance(params, VehicleParams) else list(params)
        if len(plist) != n or not all(isinstance(p, VehicleParams) for p in plist):
            raise ValueError(f"params must be one VehicleParams or {n} of them (one per seed)")
        if len({p.substep_s for p in plist}) != 1:
            raise ValueError("all vehicles of a batch must share substep_s")
        self.n = n
        self.seeds = seeds
        self.env = env
        self.params = plist
        h = plist[0].substep_s
        self._h = h
        self._wind_every = _period_in_substeps("wind.sample_time_s", env.wind.sample_time_s, h)
        self._noise_every = _period_in_substeps("noise.sample_time_s", env.noise.sample_time_s, h)
        self._sub = 0
        a = _param_arrays(plist)
        self._a = a
        sc = a["vel_loop_speed_scale"]
        self._kpxy, self._kixy_h = a["vel_kp_xy_ps"] * sc, a["vel_ki_xy_ps2"] * sc * sc * h
        self._kpz, self._kiz_h = a["vel_kp_z_ps"] * sc, a["vel_ki_z_ps2"] * sc * sc * h
        self._kp_v = _stack(n, self._kpxy, self._kpxy, self._kpz)
        self._ki_v_h = _stack(n, self._kixy_h, self._kixy_h, self._kiz_h)
        self._imax_v = _stack(n, *[a["vel_int_max_mps2"]] * 3)
        self._kp_att = _stack(n, a["att_kp_rp_ps"], a["att_kp_rp_ps"], a["att_kp_yaw_ps"])
        self._rate_max = _stack(n, a["rate_max_rp_radps"], a["rate_max_rp_radps"], a["rate_max_yaw_radps"])
        self._kp_rate = _stack(n, a["rate_kp_rp_ps"], a["rate_kp_rp_ps"], a["rate_kp_yaw_ps"])
        self._ki_rate_h = _stack(n, a["rate_ki_rp_ps2"] * h, a["rate_ki_rp_ps2"] * h, a["rate_ki_yaw_ps2"] * h)
        self._imax_r = _stack(n, *[a["rate_int_max_radps2"]] * 3)
        self._ki_h = np.vstack(np.broadcast_arrays(self._ki_v_h, self._ki_rate_h))
        self._imax = np.vstack(np.broadcast_arrays(self._imax_v, self._imax_r))
        self._inertia = _stack(n, a["ixx_kgm2"], a["iyy_kgm2"], a["izz_kgm2"])
        arm, kq = a["arm_m"], a["kq_over_kt_m"]
        self._e14 = (np.array([[1.0, 1.0, 1.0, 1.0], [0.0, arm, 0.0, -arm], [arm, 0.0, -arm, 0.0], [kq, -kq, kq, -kq]])
                     if np.ndim(arm) == 0 and np.ndim(kq) == 0 else None)
        self._mix_m = (np.array([[0.25, 0.0, 0.5 / arm, 0.25 / kq], [0.25, 0.5 / arm, 0.0, -0.25 / kq],
                                 [0.25, 0.0, -0.5 / arm, 0.25 / kq], [0.25, -0.5 / arm, 0.0, -0.25 / kq]])
                       if self._e14 is not None else None)
        self._tan_tilt = np.tan(a["tilt_max_rad"])
        self._e_half = np.exp(-0.5 * h / a["motor_tau_s"])
        self._e_full = np.exp(-h / a["motor_tau_s"])
        inv_m = 1.0 / a["mass_kg"]
        self._c = {"inv_m": inv_m, "g": a["g_mps2"],
                   "dl_m": a["drag_lin_nspm"] * inv_m, "dq_m": a["drag_quad_ns2pm2"] * inv_m,
                   "j3": _stack(n, (a["iyy_kgm2"] - a["izz_kgm2"]) / a["ixx_kgm2"],
                                (a["izz_kgm2"] - a["ixx_kgm2"]) / a["iyy_kgm2"],
                                (a["ixx_kgm2"] - a["iyy_kgm2"]) / a["izz_kgm2"]),
                   "ii3": _stack(n, 1.0 / a["ixx_kgm2"], 1.0 / a["iyy_kgm2"], 1.0 / a["izz_kgm2"])}
        self._weight = a["mass_kg"] * a["g_mps2"]
        self._lat = np.broadcast_to(np.rint(np.asarray(a["cmd_latency_s"]) / h).astype(int), (n,)).copy()
        self._lat_len = int(self._lat.max()) + 1
        self._lat_buf = np.zeros((self._lat_len, 3, n)) if self._lat_len > 1 else None
        self._cols = np.arange(n)
        self._ge_on = env.ground_effect.enabled
        self._ge_min = env.ground_effect.min_height_over_radius
        # state
        pos = np.zeros((n, 3)) if pos_ned_m is None else np.array(pos_ned_m, dtype=float)
        if pos.shape == (3,):
            pos = np.tile(pos, (n, 1))
        if pos.shape != (n, 3) or not np.all(np.isfinite(pos)):
            raise ValueError(f"pos_ned_m must be 3 finite numbers or an ({n}, 3) array, got shape {pos.shape}")
        yaw = np.broadcast_to(np.asarray(yaw_rad, dtype=float), (n,)).copy()
        if not np.all(np.isfinite(yaw)):
            raise ValueError("yaw_rad must be finite")
        self._s = np.zeros((12, n))
        self._s[0:3] = pos.T
        self._s[8] = yaw - _TWO_PI * np.floor(yaw * (1.0 / _TWO_PI) + 0.5)
        self._yaw_sp = yaw.copy()
        self._i = np.zeros((6, n))
        self._t_motor = np.zeros(n)
        self.on_ground = self._s[2] >= 0.0
        self._s[2][self.on_ground] = 0.0
        ge = self._ge_ratio(self._s[2])
        fz = self._weight / (a["ff_mass_kg"] * ge * a["rotor_thrust_scale"].sum(axis=0) / 4.0)
        air = ~self.on_ground
        self._i[2] = np.where(air, a["g_mps2"] - fz, 0.0)
        self._mot = np.where(air, a["ff_mass_kg"] * fz / 4.0, 0.0) * np.ones((4, 1))
        self._k1 = np.empty((9, n))
        self._k2 = np.empty((9, n))
        self._k3 = np.empty((9, n))
        self._k4 = np.empty((9, n))
        # disturbances
        w = env.wind
        if wind_on is None:
            self._wind_mask = None
        else:
            mask = np.asarray(wind_on)
            if mask.shape != (n,) or mask.dtype != bool:
                raise ValueError(f"wind_on must be {n} booleans, got {wind_on!r}")
            self._wind_mask = mask.astype(float)
        self._wind = np.tile(np.array(w.mean_ned_mps)[:, None], (1, n))
        self._dry = DrydenDiscrete(w) if w.dryden_enabled else None
        self._row = 0
        if self._dry is not None:
            self._dry_streams = [NormalStream(s, w.dryden_seed, 5) for s in seeds]
            self._dry_block = np.stack([st.next_block() for st in self._dry_streams], axis=-1)
            self._dry_row = 1
            self._dry_state = self._dry.initial(self._dry_block[0])
        self._gusts = [GustTrain(w, s) for s in seeds] if w.gusts_enabled else None
        if self._gusts is not None:
            self._g_start = np.array([g.start_s for g in self._gusts])
            self._g_end = np.array([g.end_s for g in self._gusts])
            self._g_peak = np.array([g.peak_ned_mps for g in self._gusts]).T.copy()
        if noise_power is not None:
            powers = np.asarray(noise_power, dtype=float)
            if powers.shape != (n,) or not np.all(np.isfinite(powers)) or np.any(powers < 0.0):
                raise ValueError(f"noise_power must be {n} finite numbers >= 0 (m^2 s)")
            self._noise_on = True
        else:
            powers = np.full(n, env.noise.power_m2s)
            self._noise_on = env.noise.enabled
        self._noise_std = np.sqrt(powers / env.noise.sample_time_s)
        self._noise = np.zeros((3, n))
        if self._noise_on:
            self._noise_streams = [NormalStream(s, env.noise.seed, 3) for s in seeds]
            self._noise_block = np.stack([st.next_block() for st in self._noise_streams], axis=-1)
            self._noise_row = 0
        self._update_wind()
        self._update_noise()

    # ----------------------------------------------------------------- outputs
    @property
    def t_s(self) -> float:
        """Simulated time since construction (s)."""
        return self._sub * self._h

    @property
    def pos_ned_m(self) -> np.ndarray:
        """True positions NED (m), (N, 3)."""
        return self._s[0:3].T.copy()

    @property
    def vel_ned_mps(self) -> np.ndarray:
        """True velocities NED (m/s), (N, 3)."""
        return self._s[3:6].T.copy()

    @property
    def euler_rad(self) -> np.ndarray:
        """(roll, pitch, yaw) ZYX Euler angles (rad), yaw wrapped to [-pi, pi); (N, 3)."""
        e = self._s[6:9].T.copy()
        e[:, 2] = e[:, 2] - _TWO_PI * np.floor(e[:, 2] / _TWO_PI + 0.5)
        return e

    @property
    def rates_body_radps(self) -> np.ndarray:
        """Body rates (p, q, r), FRD (rad/s); (N, 3)."""
        return self._s[9:12].T.copy()

    @property
    def rotor_thrust_n(self) -> np.ndarray:
        """Actual rotor thrusts T1..T4 (N) after lag, rotor scale and ground effect; (N, 4)."""
        return (self._a["rotor_thrust_scale"] * (self._ge_ratio(self._s[2]) * self._sag()) * self._mot).T.copy()

    @property
    def wind_ned_mps(self) -> np.ndarray:
        """Current wind NED (m/s), (N, 3)."""
        return self._wind.T.copy()

    @property
    def state(self) -> np.ndarray:
        """The 12 states of eq. (12) per vehicle, (N, 12), ordered as :attr:`Quadrotor.state`."""
        return self._s.T.copy()

    def measured_pos_ned_m(self) -> np.ndarray:
        """True positions plus the current noise samples, NED (m); (N, 3)."""
        return (self._s[0:3] + self._noise).T.copy()

    # ----------------------------------------------------------------- stepping
    def step(self, vel_sp_ned_mps: np.ndarray, dt_s: float, yaw_sp_rad: np.ndarray | float | None = None,
             motors_on: np.ndarray | bool = True) -> None:
        """Advance ``dt_s`` with velocity setpoints (N, 3) NED (m/s); see :meth:`Quadrotor.step`."""
        n = self.n
        cmd = np.array(vel_sp_ned_mps, dtype=float)
        if cmd.shape == (3,):
            cmd = np.tile(cmd, (n, 1))
        if cmd.shape != (n, 3):
            raise ValueError(f"vel_sp_ned_mps must have shape ({n}, 3), got {cmd.shape}")
        if not np.all(np.isfinite(cmd)):
            raise ValueError("vel_sp_ned_mps must be finite")
        n_sub = _substeps(dt_s, self._h)
        if yaw_sp_rad is not None:
            ysp = np.broadcast_to(np.asarray(yaw_sp_rad, dtype=float), (n,))
            if not np.all(np.isfinite(ysp)):
                raise ValueError("yaw_sp_rad must be finite")
            self._yaw_sp = ysp.copy()
        on = np.broadcast_to(np.asarray(motors_on, dtype=bool), (n,)).copy()
        a = self._a
        cmd = cmd.T.copy()
        sp_h = np.hypot(cmd[0], cmd[1])
        lim = np.where(sp_h > a["vel_xy_max_mps"], a["vel_xy_max_mps"] / np.where(sp_h > 0.0, sp_h, 1.0), 1.0)
        cmd[0] *= lim
        cmd[1] *= lim
        cmd[2] = np.minimum(np.maximum(cmd[2], -a["climb_max_mps"]), a["descent_max_mps"])
        for _ in range(n_sub):
            self._substep(cmd, on)
        if not np.isfinite(self._s).all():
            bad = np.nonzero(~np.isfinite(self._s).all(axis=0))[0].tolist()
            raise RuntimeError(f"plant state of vehicles {bad} became non-finite at t = {self.t_s:.3f} s "
                               "(pitch through +-90 deg, the Euler-angle singularity of eq. (15)?)")

    def _sag(self) -> np.ndarray | float:
        """Battery sag factor per vehicle, as :meth:`Quadrotor._sag`."""
        a = self._a
        if not np.any(a["battery_sag_per_s"]):
            return 1.0
        return np.maximum(a["battery_sag_floor"], 1.0 - a["battery_sag_per_s"] * self._t_motor)

    def _ge_ratio(self, z: np.ndarray) -> np.ndarray | float:
        if not self._ge_on:
            return 1.0
        return ground_effect_ratio_array(-z + self._a["rotor_height_m"], self._a["rotor_radius_m"], self._ge_min)

    def _substep(self, cmd: np.ndarray, on: np.ndarray) -> None:
        a = self._a
        h = self._h
        s = self._s
        if self._lat_buf is not None:
            self._lat_buf[self._sub % self._lat_len] = cmd
            cmd = self._lat_buf[(self._sub - self._lat) % self._lat_len, :, self._cols].T
        trig = _sincos(s[6:9])
        spsi, cpsi = trig[0][2], trig[1][2]
        tmax = a["rotor_thrust_max_n"]
        ground = self.on_ground
        any_ground = bool(ground.any())
        all_on = bool(on.all())
        idle = on & ground & (cmd[2] > -a["takeoff_climb_mps"]) if any_ground else None
        ii = np.where(ground, 0.0, self._i) if any_ground else self._i
        errs = np.empty_like(ii)
        # velocity loop (PI) -> acceleration setpoint, NED
        ev = np.subtract(cmd, s[3:6], out=errs[0:3])
        acc = self._kp_v * ev + ii[0:3]
        ax, ay = acc[0], acc[1]
        fz = np.maximum(a["g_mps2"] - acc[2], a["accel_up_min_mps2"])
        ah2 = ax * ax + ay * ay
        amax = fz * self._tan_tilt
        over = ah2 > amax * amax
        if over.any():
            scl = np.where(over, amax / np.sqrt(np.where(over, ah2, 1.0)), 1.0)
            ax = ax * scl
            ay = ay * scl
        # acceleration -> tilt and collective thrust, in the heading frame
        af = cpsi * ax + spsi * ay
        ar = cpsi * ay - spsi * ax
        fn = np.sqrt(af * af + ar * ar + fz * fz)
        err = np.empty((3, self.n))
        err[0] = np.arcsin(ar / fn) - s[6]
        err[1] = np.arctan2(-af, fz) - s[7]
        eyaw = self._yaw_sp - s[8]
        err[2] = eyaw - _TWO_PI * np.floor(eyaw * (1.0 / _TWO_PI) + 0.5)
        thrust_sp = a["ff_mass_kg"] * fn
        # attitude P -> body-rate setpoint; body-rate PI -> angular acceleration
        rate_sp = np.minimum(np.maximum(self._kp_att * err, -self._rate_max), self._rate_max)
        er = np.subtract(rate_sp, s[9:12], out=errs[3:6])
        alpha = self._kp_rate * er + ii[3:6]
        inew = ii + self._ki_h * errs
        np.minimum(np.maximum(inew, -self._imax), self._imax, out=inew)
        wrench = np.empty((4, self.n))
        wrench[0] = thrust_sp
        np.multiply(self._inertia, alpha, out=wrench[1:4])
        tc = _mix_batch(wrench, self._mix_m, a["arm_m"], a["kq_over_kt_m"], tmax)
        if any_ground or not all_on:
            zero_int = ~on if idle is None else ~on | idle
            inew = np.where(zero_int, 0.0, inew)
            tc = np.where(~on, 0.0, tc)
            if idle is not None:
                tc = np.where(idle, a["idle_thrust_frac"] * tmax, tc)
        self._i = inew
        # dynamics
        sg = a["rotor_thrust_scale"] * (self._ge_ratio(s[2]) * self._sag())
        act = sg * self._mot
        com = sg * tc
        if self._e14 is not None:
            uc = self._e14 @ com
            du = self._e14 @ act
            du -= uc
        else:
            uc, du = _wrench_rows(com, a["arm_m"], a["kq_over_kt_m"]), _wrench_rows(act, a["arm_m"], a["kq_over_kt_m"])
            du -= uc
        pinned = ground & ~(du[0] + uc[0] > self._weight) if any_ground else None
        c = self._c
        wind = self._wind
        v0 = s[3:12]
        hh = 0.5 * h
        k1 = _rhs_batch(v0, uc + du, wind, c, self._k1, trig)
        s1 = v0 + hh * k1
        umid = uc + du * self._e_half
        k2 = _rhs_batch(s1, umid, wind, c, self._k2)
        s2 = v0 + hh * k2
        k3 = _rhs_batch(s2, umid, wind, c, self._k3)
        s3 = v0 + h * k3
        k4 = _rhs_batch(s3, uc + du * self._e_full, wind, c, self._k4)
        h6 = h / 6.0
        new = np.empty_like(s)
        new[0:3] = s[0:3] + h6 * (v0[0:3] + 2.0 * (s1[0:3] + s2[0:3]) + s3[0:3])
        new[3:12] = v0 + h6 * (k1 + 2.0 * (k2 + k3) + k4)
        psi = new[8]
        psi -= _TWO_PI * np.floor(psi * (1.0 / _TWO_PI) + 0.5)
        if pinned is not None and pinned.any():
            new = np.where(pinned, s, new)
            touch = ~pinned & (new[2] > 0.0)
        else:
            touch = new[2] > 0.0
        if touch.any():
            new[2:8, touch] = 0.0
            new[9:12, touch] = 0.0
        self._s = new
        self.on_ground = touch if pinned is None else pinned | touch
        self._mot = tc + (self._mot - tc) * self._e_full
        if all_on:
            self._t_motor += h
        else:
            self._t_motor = self._t_motor + np.where(on, h, 0.0)
        self._sub += 1
        if self._sub % self._wind_every == 0:
            self._update_wind()
        if self._sub % self._noise_every == 0:
            self._update_noise()

    def _update_wind(self) -> None:
        """Draw the wind samples held until the next wind sample time."""
        w = self.env.wind
        wind = np.tile(np.array(w.mean_ned_mps)[:, None], (1, self.n))
        if self._dry is not None:
            if self._sub > 0:
                if self._dry_row >= BLOCK_ROWS:
                    self._dry_block = np.stack([st.next_block() for st in self._dry_streams], axis=-1)
                    self._dry_row = 0
                self._dry_state = self._dry.step(self._dry_state, self._dry_block[self._dry_row])
                self._dry_row += 1
            u, v, ww = self._dry.output(self._dry_state)
            mask = self._wind_mask
            wind[0] += u if mask is None else mask * u
            wind[1] += v if mask is None else mask * v
            wind[2] += ww if mask is None else mask * ww
        if self._gusts is not None:
            t = self._sub * self._h
            for i in np.nonzero(t >= self._g_end)[0]:
                g = self._gusts[i]
                while t >= g.end_s:
                    g.advance()
                self._g_start[i], self._g_end[i] = g.start_s, g.end_s
                self._g_peak[:, i] = g.peak_ned_mps
            tau = t - self._g_start
            d = w.gust_duration_s
            shape = np.where((tau >= 0.0) & (tau < d), 0.5 * (1.0 - np.cos(_TWO_PI * tau / d)), 0.0)
            if self._wind_mask is not None:
                shape = shape * self._wind_mask
            wind += shape * self._g_peak
        self._wind = wind

    def _update_noise(self) -> None:
        """Draw the position-noise samples held until the next noise sample time."""
        if self._noise_on:
            if self._noise_row >= BLOCK_ROWS:
                self._noise_block = np.stack([st.next_block() for st in self._noise_streams], axis=-1)
                self._noise_row = 0
            self._noise = self._noise_std * self._noise_block[self._noise_row]
            self._noise_row += 1


def _wrench_rows(t: np.ndarray, arm: Any, kq: Any) -> np.ndarray:
    """Batched :func:`rotor_wrench` for per-vehicle arm and K_q/K_T: (4, N) thrust and torques, eq. (14)."""
    w = np.empty_like(t)
    w[0] = t[0] + t[1] + t[2] + t[3]
    w[1] = arm * (t[1] - t[3])
    w[2] = arm * (t[0] - t[2])
    w[3] = kq * (t[0] - t[1] + t[2] - t[3])
    return w


def _mix_batch(wrench: np.ndarray, mix_matrix: np.ndarray | None, arm: Any, kq: Any, tmax: Any) -> np.ndarray:
    """Batched :func:`mix`: rotor thrusts (4, N) in newtons from (thrust, M1, M2, M3) rows (4, N).

    ``mix_matrix`` is the inverse of eq. (14) when all vehicles share arm and K_q/K_T, else None.
    """
    if mix_matrix is not None:
        r = mix_matrix @ wrench
    else:
        t4q = 0.25 * wrench[0]
        a = wrench[2] * (0.5 / arm)
        b = wrench[1] * (0.5 / arm)
        c = wrench[3] * (0.25 / kq)
        r = np.empty_like(wrench)
        r[0] = t4q + a + c
        r[1] = t4q + b - c
        r[2] = t4q - a + c
        r[3] = t4q - b - c
    hi = np.maximum(np.maximum(r[0], r[1]), np.maximum(r[2], r[3]))
    lo = np.minimum(np.minimum(r[0], r[1]), np.minimum(r[2], r[3]))
    down = np.minimum(tmax - hi, 0.0)
    r += down + (down == 0.0) * np.maximum(-lo, 0.0)
    return np.minimum(np.maximum(r, 0.0), tmax, out=r)
