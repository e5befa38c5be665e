"""The autopilot's onboard loops, as on a PX4-like vehicle, for one vehicle and for N (pure).

Fig. 5: the controllers under test command velocity; under them the vehicle's own cascade runs
every substep (1 kHz) on the true state: velocity PI -> acceleration -> tilt-limited attitude and
collective thrust -> attitude P -> body-rate PI -> torques -> mixer (eq. 14 inverted) with thrust
limits -> rotor thrust commands for ``sim_bridge.world``'s body. Armed on the ground and not
climbing, the rotors idle; disarmed, they stop; either way the integrators are reset.
Gains and limits are ``VehicleParams``' ``vel_``/``att_``/``rate_`` fields.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sim_bridge.world.body import wrap_pi
from sim_bridge.world.params import VehicleParams, stack_rows

_TWO_PI = 2.0 * math.pi


class OnboardLoops:
    """The cascade of one vehicle on plain floats; state: the velocity and body-rate integrators.

    ``yaw_sp_rad`` is the yaw the attitude loop holds (rad).
    """

    def __init__(self, params: VehicleParams, yaw_rad: float = 0.0) -> None:
        pr = params
        h = pr.substep_s
        self.params = pr
        self._h = h
        self._g = pr.g_mps2
        self._ff_m = pr.ff_mass_kg if pr.ff_mass_kg is not None else pr.mass_kg
        s = pr.vel_loop_speed_scale
        self._gains = (pr.vel_kp_xy_ps * s, pr.vel_ki_xy_ps2 * s * s * h,
                       pr.vel_kp_z_ps * s, pr.vel_ki_z_ps2 * s * s * h)
        self._tan_tilt = math.tan(pr.tilt_max_rad)
        self.yaw_sp_rad = float(yaw_rad)
        self._ivx = self._ivy = self._ivz = 0.0
        self._ip = self._iq = self._ir = 0.0

    def trim(self, ground_effect_ratio: float) -> float:
        """Start in hover: the z integrator holds what the thrust feed-forward misses; the rotor thrust (N) for it."""
        pr = self.params
        fz = pr.mass_kg * pr.g_mps2 / (self._ff_m * ground_effect_ratio * sum(pr.rotor_thrust_scale) / 4.0)
        self._ivz = (pr.g_mps2 - fz)
        return self._ff_m * fz / 4.0

    def rotor_commands(self, cx: float, cy: float, cz: float, motors_on: bool, on_ground: bool,
                       vx: float, vy: float, vz: float, phi: float, th: float, psi: float,
                       p: float, q: float, r: float) -> tuple[float, float, float, float]:
        """Rotor thrusts T1..T4 (N) for velocity setpoint (cx, cy, cz) NED (m/s) from the true state; one substep.

        The state: velocity NED (m/s), roll, pitch, yaw (rad), body rates FRD (rad/s), on the ground or not.
        """
        pr = self.params
        h = self._h
        tmax = pr.rotor_thrust_max_n
        if not motors_on:
            self._ivx = self._ivy = self._ivz = self._ip = self._iq = self._ir = 0.0
            return 0.0, 0.0, 0.0, 0.0
        if on_ground and cz > -pr.takeoff_climb_mps:
            self._ivx = self._ivy = self._ivz = self._ip = self._iq = self._ir = 0.0
            idle = pr.idle_thrust_frac * tmax
            return idle, idle, idle, idle
        if on_ground:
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
        r_sp = pr.att_kp_yaw_ps * wrap_pi(self.yaw_sp_rad - psi)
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
        return mix(thrust_sp, pr.ixx_kgm2 * alp, pr.iyy_kgm2 * alq, pr.izz_kgm2 * alr,
                   pr.arm_m, pr.kq_over_kt_m, tmax)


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


class OnboardLoopsBatch:
    """The cascade of N vehicles on numpy arrays, the same arithmetic as :class:`OnboardLoops`.

    ``a`` are the vehicles' ``param_arrays``; ``yaw_sp_rad`` (N,) the yaws held (rad).
    """

    def __init__(self, a: dict[str, Any], n: int, h: float, yaw_rad: np.ndarray) -> None:
        self.n = n
        self._a = a
        sc = a["vel_loop_speed_scale"]
        kpxy, kixy_h = a["vel_kp_xy_ps"] * sc, a["vel_ki_xy_ps2"] * sc * sc * h
        kpz, kiz_h = a["vel_kp_z_ps"] * sc, a["vel_ki_z_ps2"] * sc * sc * h
        self._kp_v = stack_rows(n, kpxy, kpxy, kpz)
        ki_v_h = stack_rows(n, kixy_h, kixy_h, kiz_h)
        imax_v = stack_rows(n, *[a["vel_int_max_mps2"]] * 3)
        self._kp_att = stack_rows(n, a["att_kp_rp_ps"], a["att_kp_rp_ps"], a["att_kp_yaw_ps"])
        self._rate_max = stack_rows(n, a["rate_max_rp_radps"], a["rate_max_rp_radps"], a["rate_max_yaw_radps"])
        self._kp_rate = stack_rows(n, a["rate_kp_rp_ps"], a["rate_kp_rp_ps"], a["rate_kp_yaw_ps"])
        ki_rate_h = stack_rows(n, a["rate_ki_rp_ps2"] * h, a["rate_ki_rp_ps2"] * h, a["rate_ki_yaw_ps2"] * h)
        imax_r = stack_rows(n, *[a["rate_int_max_radps2"]] * 3)
        self._ki_h = np.vstack(np.broadcast_arrays(ki_v_h, ki_rate_h))
        self._imax = np.vstack(np.broadcast_arrays(imax_v, imax_r))
        self._inertia = stack_rows(n, a["ixx_kgm2"], a["iyy_kgm2"], a["izz_kgm2"])
        arm, kq = a["arm_m"], a["kq_over_kt_m"]
        self._mix_m = (np.array([[0.25, 0.0, 0.5 / arm, 0.25 / kq], [0.25, 0.5 / arm, 0.0, -0.25 / kq],
                                 [0.25, 0.0, -0.5 / arm, 0.25 / kq], [0.25, -0.5 / arm, 0.0, -0.25 / kq]])
                       if np.ndim(arm) == 0 and np.ndim(kq) == 0 else None)
        self._tan_tilt = np.tan(a["tilt_max_rad"])
        self.yaw_sp_rad = yaw_rad.copy()
        self._i = np.zeros((6, n))

    def trim(self, weight_n: np.ndarray | float, ground_effect_ratio: np.ndarray | float,
             air: np.ndarray) -> np.ndarray:
        """As :meth:`OnboardLoops.trim` for the vehicles in the ``air``; the rotor thrusts (N,), 0 on the ground."""
        a = self._a
        fz = weight_n / (a["ff_mass_kg"] * ground_effect_ratio * a["rotor_thrust_scale"].sum(axis=0) / 4.0)
        self._i[2] = np.where(air, a["g_mps2"] - fz, 0.0)
        return np.where(air, a["ff_mass_kg"] * fz / 4.0, 0.0)

    def rotor_commands(self, cmd: np.ndarray, on: np.ndarray, ground: np.ndarray, s: np.ndarray,
                       trig: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """Rotor thrusts (4, N) in newtons for velocity setpoints ``cmd`` (3, N) NED (m/s); one substep.

        ``s`` is the bodies' state (12, N), ``trig`` (sin, cos) of its Euler angles, ``ground`` and ``on`` (N,).
        """
        a = self._a
        spsi, cpsi = trig[0][2], trig[1][2]
        tmax = a["rotor_thrust_max_n"]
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
        eyaw = self.yaw_sp_rad - s[8]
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
        tc = mix_batch(wrench, self._mix_m, a["arm_m"], a["kq_over_kt_m"], tmax)
        if any_ground or not all_on:
            zero_int = ~on if idle is None else ~on | idle
            inew = np.where(zero_int, 0.0, inew)
            tc = np.where(~on, 0.0, tc)
            if idle is not None:
                tc = np.where(idle, a["idle_thrust_frac"] * tmax, tc)
        self._i = inew
        return tc


def mix_batch(wrench: np.ndarray, mix_matrix: np.ndarray | None, arm: Any, kq: Any, tmax: Any) -> np.ndarray:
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
