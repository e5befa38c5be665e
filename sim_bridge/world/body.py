"""One quadrotor's rigid body: 12 states (eqs. 12-15), rotor lag, ground contact, wind and noise (pure).

Frames: NED world (x north, y east, z down; the ground is z = 0, altitude = -z) and FRD body.
Eq. (15) is already written with z down (Z'' = g - cos(theta) cos(phi) T / m) and with the
standard ZYX Euler angles (phi roll, theta pitch, psi yaw); we use it as is. Eq. (14) is a
"+" layout: rotor 1 front (+x body), 2 left (-y), 3 rear, 4 right (+y), rotors 1 and 3 giving
+K_q/K_T yaw torque per newton; M1 = l (T2 - T4) is the roll, M2 = l (T1 - T3) the pitch torque.

The body is driven one substep (``params.substep_s``, 1 kHz) at a time with rotor thrust
commands, as an autopilot's mixer drives it (``sim_bridge.autopilot`` runs the onboard loops
that compute them). Integration is RK4 with the rotor thrusts following their exact exponential
first-order lag inside the substep; ground effect and wind are held over a substep.

Two implementations of the same equations: :class:`QuadrotorBody` on plain floats and ``math``
(fast for one vehicle, no numpy in the step) and ``body_batch.QuadrotorBodyBatch`` on numpy
arrays of N vehicles. We chose two hand-written paths over one generic ``xp`` path because the
scalar step must cost microseconds and its ground-contact branches would become ``where`` calls
on every float; ``tests/test_plant_batch.py`` keeps the two equal to 1e-9.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from sim_bridge.world.environment import EnvironmentConfig
from sim_bridge.world.noise import NormalStream, check_seed
from sim_bridge.world.params import VehicleParams
from sim_bridge.world.wind import DrydenDiscrete, Gusts, GustTrain

_TWO_PI = 2.0 * math.pi


def check_number(name: str, value: Any) -> None:
    """ValueError naming ``name`` unless ``value`` is a finite real number."""
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not number or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")


def check_vec(name: str, value: Any, n: int = 3) -> tuple[float, ...]:
    """A tuple of ``n`` finite floats, or ValueError naming ``name``."""
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {n} numbers, got {value!r}") from None
    if len(out) != n or not all(math.isfinite(v) for v in out):
        raise ValueError(f"{name} must be {n} finite numbers, got {value!r}")
    return out


def wrap_pi(a: float) -> float:
    """Angle wrapped to [-pi, pi) (rad); same formula as the batch path."""
    return a - _TWO_PI * math.floor(a * (1.0 / _TWO_PI) + 0.5)


def _rhs(state: tuple, thrust: float, m1: float, m2: float, m3: float, k: tuple) -> tuple:
    """Derivatives of ``state`` = (v, euler, rates), eq. (15) plus drag on the air-relative velocity; NED, FRD.

    ``k`` = (inv_m, g, wx, wy, wz, (drag_lin / m) xyz, (drag_quad / m) xyz, jx, jy, jz, inv_ixx, inv_iyy, inv_izz).
    The state comes as one tuple: a call with ``*state`` would not be inlined by the interpreter.
    """
    vx, vy, vz, phi, th, psi, p, q, r = state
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


class QuadrotorBody:
    """One quadrotor's rigid body with rotor lag, ground contact and disturbances; pure, seeded, plain floats.

    Starts at rest with the rotors stopped; on the ground (landed) if ``pos_ned_m`` has z >= 0,
    otherwise in the air (:meth:`set_rotor_thrusts` spins the rotors up, e.g. to hover). Each
    :meth:`substep` advances ``params.substep_s`` with four rotor thrust commands (N).
    """

    def __init__(self, params: VehicleParams = VehicleParams(), env: EnvironmentConfig = EnvironmentConfig(),
                 seed: int = 0, pos_ned_m: Sequence[float] = (0.0, 0.0, 0.0), yaw_rad: float = 0.0) -> None:
        if not isinstance(params, VehicleParams):
            raise ValueError(f"params must be a VehicleParams, got {type(params).__name__}")
        if not isinstance(env, EnvironmentConfig):
            raise ValueError(f"env must be an EnvironmentConfig, got {type(env).__name__}")
        check_seed("seed", seed)
        pos = check_vec("pos_ned_m", pos_ned_m)
        check_number("yaw_rad", yaw_rad)
        self.params = params
        self.env = env
        self.seed = int(seed)
        pr = params
        h = pr.substep_s
        self.substep_s = h
        self._wind_every = period_in_substeps("wind.sample_time_s", env.wind.sample_time_s, h)
        self._noise_every = period_in_substeps("noise.sample_time_s", env.noise.sample_time_s, h)
        self.substep_count = 0
        self._m = pr.mass_kg
        self._g = pr.g_mps2
        self._k_base = [1.0 / pr.mass_kg, pr.g_mps2, 0.0, 0.0, 0.0, *(d / pr.mass_kg for d in pr.drag_lin_nspm),
                        *(d / pr.mass_kg for d in pr.drag_quad_ns2pm2),
                        (pr.iyy_kgm2 - pr.izz_kgm2) / pr.ixx_kgm2, (pr.izz_kgm2 - pr.ixx_kgm2) / pr.iyy_kgm2,
                        (pr.ixx_kgm2 - pr.iyy_kgm2) / pr.izz_kgm2,
                        1.0 / pr.ixx_kgm2, 1.0 / pr.iyy_kgm2, 1.0 / pr.izz_kgm2]
        self._k: tuple = ()   # _rhs's constants with the wind held now (set by _update_wind)
        self._sag_on = bool(pr.battery_sag_per_s)
        self._e_half = math.exp(-0.5 * h / pr.motor_tau_s)
        self._e_full = math.exp(-h / pr.motor_tau_s)
        self._ge_on = env.ground_effect.enabled
        self._ge_hmin = env.ground_effect.min_height_over_radius * pr.rotor_radius_m
        # state (NED, FRD body), rotor lag states (N, before rotor scale and ground effect)
        self._x, self._y, self._z = pos
        self.vx_mps = self.vy_mps = self.vz_mps = 0.0
        self.phi_rad = self.theta_rad = 0.0
        self.psi_rad = wrap_pi(float(yaw_rad))
        self.p_radps = self.q_radps = self.r_radps = 0.0
        self._t_motor = 0.0
        self.on_ground = self._z >= 0.0
        if self.on_ground:
            self._z = 0.0
        self._mot = [0.0, 0.0, 0.0, 0.0]
        # disturbances
        self._wind = env.wind.mean_ned_mps
        self._dry = DrydenDiscrete(env.wind) if env.wind.dryden_enabled else None
        if self._dry is not None:
            self._dry_stream = NormalStream(seed, env.wind.dryden_seed, 5)
            self._dry_state = self._dry.initial(self._dry_stream.next_row())
        self._gusts: Gusts | None = GustTrain(env.wind, seed) if env.wind.gusts_enabled else None
        self._noise_stream = NormalStream(seed, env.noise.seed, 3) if env.noise.enabled else None
        self._noise_std = math.sqrt(env.noise.variance_m2)
        self._noise = (0.0, 0.0, 0.0)
        self._update_wind()
        self._update_noise()

    # ----------------------------------------------------------------- outputs
    @property
    def t_s(self) -> float:
        """Simulated time since construction (s)."""
        return self.substep_count * self.substep_s

    @property
    def pos_ned_m(self) -> tuple[float, float, float]:
        """True position NED (m)."""
        return (self._x, self._y, self._z)

    @property
    def vel_ned_mps(self) -> tuple[float, float, float]:
        """True velocity NED (m/s)."""
        return (self.vx_mps, self.vy_mps, self.vz_mps)

    @property
    def euler_rad(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) ZYX Euler angles (rad), yaw wrapped to [-pi, pi)."""
        return (self.phi_rad, self.theta_rad, wrap_pi(self.psi_rad))

    @property
    def rates_body_radps(self) -> tuple[float, float, float]:
        """Body rates (p, q, r), FRD (rad/s)."""
        return (self.p_radps, self.q_radps, self.r_radps)

    @property
    def rotor_thrust_n(self) -> tuple[float, float, float, float]:
        """Actual rotor thrusts T1..T4 (N), after motor lag, rotor scale, battery sag and ground effect."""
        ge = self._ge_ratio(self._z) * self._sag()
        sc = self.params.rotor_thrust_scale
        m = self._mot
        return (sc[0] * ge * m[0], sc[1] * ge * m[1], sc[2] * ge * m[2], sc[3] * ge * m[3])

    @property
    def wind_ned_mps(self) -> tuple[float, float, float]:
        """Current wind NED (m/s): mean + Dryden turbulence + gust."""
        return self._wind

    @property
    def state(self) -> tuple[float, ...]:
        """The 12 states of eq. (12) as (x, y, z, vx, vy, vz, roll, pitch, yaw, p, q, r); NED, FRD, SI."""
        return (self._x, self._y, self._z, self.vx_mps, self.vy_mps, self.vz_mps,
                self.phi_rad, self.theta_rad, self.psi_rad, self.p_radps, self.q_radps, self.r_radps)

    def measured_pos_ned_m(self) -> tuple[float, float, float]:
        """True position plus the current band-limited noise sample, NED (m)."""
        n = self._noise
        return (self._x + n[0], self._y + n[1], self._z + n[2])

    def set_state(self, pos_ned_m: Sequence[float] | None = None, vel_ned_mps: Sequence[float] | None = None,
                  euler_rad: Sequence[float] | None = None, rates_body_radps: Sequence[float] | None = None) -> None:
        """Overwrite parts of the rigid-body state (for tests and scenarios); z < 0 means airborne."""
        if pos_ned_m is not None:
            self._x, self._y, self._z = check_vec("pos_ned_m", pos_ned_m)
        if vel_ned_mps is not None:
            self.vx_mps, self.vy_mps, self.vz_mps = check_vec("vel_ned_mps", vel_ned_mps)
        if euler_rad is not None:
            phi, th, psi = check_vec("euler_rad", euler_rad)
            if abs(th) >= 0.5 * math.pi:
                raise ValueError(f"euler_rad pitch must be inside (-pi/2, pi/2), got {th}")
            self.phi_rad, self.theta_rad, self.psi_rad = phi, th, wrap_pi(psi)
        if rates_body_radps is not None:
            self.p_radps, self.q_radps, self.r_radps = check_vec("rates_body_radps", rates_body_radps)
        self.on_ground = self._z >= 0.0 and self.vz_mps >= 0.0
        if self.on_ground:
            self._land()

    def set_rotor_thrusts(self, thrust_n: Sequence[float]) -> None:
        """Set the four rotors' lagged thrusts (N, before rotor scale and ground effect), e.g. to start in hover."""
        self._mot = [float(v) for v in check_vec("thrust_n", thrust_n, 4)]

    def ground_effect_ratio(self) -> float:
        """Thrust in ground effect over thrust out of it at the current height (1 when ground effect is off)."""
        return self._ge_ratio(self._z)

    def check_finite(self) -> None:
        """RuntimeError when the state is no longer finite (pitch through +-90 deg: eq. (15)'s singularity)."""
        if not math.isfinite(self._x + self._y + self._z + self.vx_mps + self.vy_mps + self.vz_mps + self.phi_rad
                             + self.theta_rad + self.psi_rad + self.p_radps + self.q_radps + self.r_radps):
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
        self.vx_mps = self.vy_mps = self.vz_mps = 0.0
        self.phi_rad = self.theta_rad = 0.0
        self.p_radps = self.q_radps = self.r_radps = 0.0
        self.on_ground = True

    def substep(self, t1: float, t2: float, t3: float, t4: float, motors_on: bool) -> None:
        """Advance one substep with rotor thrust commands T1..T4 (N); ``motors_on`` counts battery time.

        The rotors lag towards the commands; the body lifts off when the thrust exceeds its weight.
        """
        pr = self.params
        h = self.substep_s
        vx, vy, vz = self.vx_mps, self.vy_mps, self.vz_mps
        phi, th, psi = self.phi_rad, self.theta_rad, self.psi_rad
        p, q, r = self.p_radps, self.q_radps, self.r_radps
        sc = pr.rotor_thrust_scale
        ge = self._ge_ratio(self._z)
        if self._sag_on:
            ge *= self._sag()
        g1, g2, g3, g4 = sc[0] * ge, sc[1] * ge, sc[2] * ge, sc[3] * ge
        m = self._mot
        a1, a2, a3, a4 = g1 * m[0], g2 * m[1], g3 * m[2], g4 * m[3]
        c1, c2, c3, c4 = g1 * t1, g2 * t2, g3 * t3, g4 * t4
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
            kk = self._k
            eh = self._e_half
            ef = self._e_full
            x0, y0, z0 = self._x, self._y, self._z
            k1 = _rhs((vx, vy, vz, phi, th, psi, p, q, r), u_t + d_t, u_1 + d_1, u_2 + d_2, u_3 + d_3, kk)
            hh = 0.5 * h
            s1 = (vx + hh * k1[0], vy + hh * k1[1], vz + hh * k1[2], phi + hh * k1[3], th + hh * k1[4],
                  psi + hh * k1[5], p + hh * k1[6], q + hh * k1[7], r + hh * k1[8])
            ut, u1, u2, u3 = u_t + d_t * eh, u_1 + d_1 * eh, u_2 + d_2 * eh, u_3 + d_3 * eh
            k2 = _rhs(s1, ut, u1, u2, u3, kk)
            s2 = (vx + hh * k2[0], vy + hh * k2[1], vz + hh * k2[2], phi + hh * k2[3], th + hh * k2[4],
                  psi + hh * k2[5], p + hh * k2[6], q + hh * k2[7], r + hh * k2[8])
            k3 = _rhs(s2, ut, u1, u2, u3, kk)
            s3 = (vx + h * k3[0], vy + h * k3[1], vz + h * k3[2], phi + h * k3[3], th + h * k3[4],
                  psi + h * k3[5], p + h * k3[6], q + h * k3[7], r + h * k3[8])
            k4 = _rhs(s3, u_t + d_t * ef, u_1 + d_1 * ef, u_2 + d_2 * ef, u_3 + d_3 * ef, kk)
            h6 = h / 6.0
            self._x = x0 + h6 * (vx + 2.0 * (s1[0] + s2[0]) + s3[0])
            self._y = y0 + h6 * (vy + 2.0 * (s1[1] + s2[1]) + s3[1])
            self._z = z0 + h6 * (vz + 2.0 * (s1[2] + s2[2]) + s3[2])
            self.vx_mps = vx + h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0])
            self.vy_mps = vy + h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1])
            self.vz_mps = vz + h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2])
            self.phi_rad = phi + h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3])
            self.theta_rad = th + h6 * (k1[4] + 2.0 * (k2[4] + k3[4]) + k4[4])
            self.psi_rad = wrap_pi(psi + h6 * (k1[5] + 2.0 * (k2[5] + k3[5]) + k4[5]))
            self.p_radps = p + h6 * (k1[6] + 2.0 * (k2[6] + k3[6]) + k4[6])
            self.q_radps = q + h6 * (k1[7] + 2.0 * (k2[7] + k3[7]) + k4[7])
            self.r_radps = r + h6 * (k1[8] + 2.0 * (k2[8] + k3[8]) + k4[8])
            if self._z > 0.0:
                self._land()
        ef = self._e_full
        m[0] = t1 + (m[0] - t1) * ef
        m[1] = t2 + (m[1] - t2) * ef
        m[2] = t3 + (m[2] - t3) * ef
        m[3] = t4 + (m[3] - t4) * ef
        if motors_on:
            self._t_motor += h
        self.substep_count += 1
        if self.substep_count % self._wind_every == 0:
            self._update_wind()
        if self.substep_count % self._noise_every == 0:
            self._update_noise()

    def set_gusts(self, gusts: Gusts) -> None:
        """Fly through ``gusts`` from the next wind sample on (a swarm's gust front gives each vehicle its own)."""
        self._gusts = gusts

    def _update_wind(self) -> None:
        """Draw the wind sample held until the next wind sample time."""
        wx, wy, wz = self.env.wind.mean_ned_mps
        if self._dry is not None:
            if self.substep_count > 0:
                self._dry_state = self._dry.step(self._dry_state, self._dry_stream.next_row())
            u, v, w = self._dry.output(self._dry_state)
            wx, wy, wz = wx + u, wy + v, wz + w
        if self._gusts is not None:
            gx, gy, gz = self._gusts.at(self.substep_count * self.substep_s)
            wx, wy, wz = wx + gx, wy + gy, wz + gz
        self._wind = (wx, wy, wz)
        k = self._k_base
        k[2], k[3], k[4] = self._wind
        self._k = tuple(k)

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


def period_in_substeps(name: str, period_s: float, substep_s: float) -> int:
    """A sample period as a whole number of substeps, or ValueError."""
    n = period_s / substep_s
    if n < 1.0 - 1e-9 or abs(n - round(n)) > 1e-6:
        raise ValueError(f"{name} = {period_s} s must be a multiple of the substep {substep_s} s")
    return int(round(n))


def substeps(dt_s: float, substep_s: float) -> int:
    """Number of substeps in ``dt_s``, or ValueError if it is not a positive multiple."""
    if isinstance(dt_s, bool) or not isinstance(dt_s, (int, float)) or not math.isfinite(dt_s) or dt_s <= 0.0:
        raise ValueError(f"dt_s must be a finite number > 0, got {dt_s!r}")
    n = dt_s / substep_s
    if abs(n - round(n)) > 1e-6 or round(n) < 1:
        raise ValueError(f"dt_s = {dt_s} s must be a multiple of the substep {substep_s} s")
    return int(round(n))

