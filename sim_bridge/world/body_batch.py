"""N quadrotors' rigid bodies at once on numpy arrays: the equations of ``body.QuadrotorBody`` (pure).

The same random streams per seed as the scalar body; ``tests/test_plant_batch.py`` keeps the two
equal to 1e-9. State is held as arrays ``(n_states, N)``; outputs are ``(N, 3)`` etc.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from sim_bridge.world.body import period_in_substeps
from sim_bridge.world.environment import EnvironmentConfig
from sim_bridge.world.ground import ground_effect_ratio_array
from sim_bridge.world.noise import BLOCK_ROWS, NormalStream, check_seed
from sim_bridge.world.params import VehicleParams, param_arrays, stack_rows
from sim_bridge.world.wind import DrydenDiscrete, Gusts, GustTrain

_TWO_PI = 2.0 * np.pi


def sincos(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
    """Batched ``body._rhs``: ``v`` (9, N) = (vx, vy, vz, roll, pitch, yaw, p, q, r), ``u`` (4, N) thrust + torques.

    ``trig`` is (sin, cos) of ``v[3:6]`` when the caller already has it. Written into ``out``
    with the scalar path's operation order, so both round alike.
    """
    sn, cs = sincos(v[3:6]) if trig is None else trig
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


class QuadrotorBodyBatch:
    """N rigid bodies in lockstep; vehicle i equals ``QuadrotorBody(params[i], env_i, seeds[i])``.

    ``params`` is one ``VehicleParams`` for all or a sequence of N (per-vehicle perturbations;
    ``substep_s`` must agree). ``noise_power`` (N,) in m^2 s turns position noise on with a
    per-vehicle power (Case 3: several powers in one batch); None uses ``env.noise``.
    ``wind_on`` (N,) switches Dryden turbulence and gusts per vehicle (the mean wind stays), so
    calm and windy cases share one batch; None keeps ``env.wind``'s switches for all. env_i has
    noise power ``noise_power[i]`` and Dryden / gusts on only where ``wind_on[i]``. Each
    :meth:`substep` advances ``substep_s`` with rotor thrust commands (4, N).
    """

    def __init__(self, params: VehicleParams | Sequence[VehicleParams], env: EnvironmentConfig, seeds: Sequence[int],
                 pos_ned_m: np.ndarray | Sequence[float] | None = None, noise_power: Sequence[float] | None = None,
                 yaw_rad: float | Sequence[float] = 0.0, wind_on: Sequence[bool] | None = None) -> None:
        seeds = [int(s) for s in seeds]
        n = len(seeds)
        if n < 1:
            raise ValueError("seeds must hold at least one seed")
        for s in seeds:
            check_seed("seeds[i]", s)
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
        self.substep_s = h
        self._wind_every = period_in_substeps("wind.sample_time_s", env.wind.sample_time_s, h)
        self._noise_every = period_in_substeps("noise.sample_time_s", env.noise.sample_time_s, h)
        self.substep_count = 0
        a = param_arrays(plist)
        self.arrays = a
        arm, kq = a["arm_m"], a["kq_over_kt_m"]
        self._e14 = (np.array([[1.0, 1.0, 1.0, 1.0], [0.0, arm, 0.0, -arm], [arm, 0.0, -arm, 0.0], [kq, -kq, kq, -kq]])
                     if np.ndim(arm) == 0 and np.ndim(kq) == 0 else None)
        self._e_half = np.exp(-0.5 * h / a["motor_tau_s"])
        self._e_full = np.exp(-h / a["motor_tau_s"])
        inv_m = 1.0 / a["mass_kg"]
        self._c = {"inv_m": inv_m, "g": a["g_mps2"],
                   "dl_m": a["drag_lin_nspm"] * inv_m, "dq_m": a["drag_quad_ns2pm2"] * inv_m,
                   "j3": stack_rows(n, (a["iyy_kgm2"] - a["izz_kgm2"]) / a["ixx_kgm2"],
                                    (a["izz_kgm2"] - a["ixx_kgm2"]) / a["iyy_kgm2"],
                                    (a["ixx_kgm2"] - a["iyy_kgm2"]) / a["izz_kgm2"]),
                   "ii3": stack_rows(n, 1.0 / a["ixx_kgm2"], 1.0 / a["iyy_kgm2"], 1.0 / a["izz_kgm2"])}
        self.weight_n = a["mass_kg"] * a["g_mps2"]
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
        self.state_rows = np.zeros((12, n))
        self.state_rows[0:3] = pos.T
        self.state_rows[8] = yaw - _TWO_PI * np.floor(yaw * (1.0 / _TWO_PI) + 0.5)
        self._t_motor = np.zeros(n)
        self.on_ground = self.state_rows[2] >= 0.0
        self.state_rows[2][self.on_ground] = 0.0
        self._mot = np.zeros((4, n))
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
        if self._dry is not None:
            self._dry_streams = [NormalStream(s, w.dryden_seed, 5) for s in seeds]
            self._dry_block = np.stack([st.next_block() for st in self._dry_streams], axis=-1)
            self._dry_row = 1
            self._dry_state = self._dry.initial(self._dry_block[0])
        self._gusts: list[Gusts] | None = None
        if w.gusts_enabled:
            self._hold_gusts([GustTrain(w, s) for s in seeds])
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
        return self.substep_count * self.substep_s

    @property
    def pos_ned_m(self) -> np.ndarray:
        """True positions NED (m), (N, 3)."""
        return self.state_rows[0:3].T.copy()

    @property
    def vel_ned_mps(self) -> np.ndarray:
        """True velocities NED (m/s), (N, 3)."""
        return self.state_rows[3:6].T.copy()

    @property
    def euler_rad(self) -> np.ndarray:
        """(roll, pitch, yaw) ZYX Euler angles (rad), yaw wrapped to [-pi, pi); (N, 3)."""
        e = self.state_rows[6:9].T.copy()
        e[:, 2] = e[:, 2] - _TWO_PI * np.floor(e[:, 2] / _TWO_PI + 0.5)
        return e

    @property
    def rates_body_radps(self) -> np.ndarray:
        """Body rates (p, q, r), FRD (rad/s); (N, 3)."""
        return self.state_rows[9:12].T.copy()

    @property
    def rotor_thrust_n(self) -> np.ndarray:
        """Actual rotor thrusts T1..T4 (N) after lag, rotor scale and ground effect; (N, 4)."""
        scale = self.arrays["rotor_thrust_scale"]
        return (scale * (self._ge_ratio(self.state_rows[2]) * self._sag()) * self._mot).T.copy()

    @property
    def wind_ned_mps(self) -> np.ndarray:
        """Current wind NED (m/s), (N, 3)."""
        return self._wind.T.copy()

    @property
    def state(self) -> np.ndarray:
        """The 12 states of eq. (12) per vehicle, (N, 12), ordered as ``QuadrotorBody.state``."""
        return self.state_rows.T.copy()

    def measured_pos_ned_m(self) -> np.ndarray:
        """True positions plus the current noise samples, NED (m); (N, 3)."""
        return (self.state_rows[0:3] + self._noise).T.copy()

    def set_rotor_thrusts(self, thrust_n: np.ndarray) -> None:
        """Set the rotors' lagged thrusts (4, N) in newtons (before rotor scale and ground effect), e.g. to hover."""
        self._mot = np.array(thrust_n, dtype=float) * np.ones((4, 1))

    def ground_effect_ratio(self) -> np.ndarray | float:
        """Thrust in ground effect over thrust out of it at each vehicle's height (1 when ground effect is off)."""
        return self._ge_ratio(self.state_rows[2])

    def check_finite(self) -> None:
        """RuntimeError naming the vehicles whose state is no longer finite."""
        if not np.isfinite(self.state_rows).all():
            bad = np.nonzero(~np.isfinite(self.state_rows).all(axis=0))[0].tolist()
            raise RuntimeError(f"plant state of vehicles {bad} became non-finite at t = {self.t_s:.3f} s "
                               "(pitch through +-90 deg, the Euler-angle singularity of eq. (15)?)")

    def _sag(self) -> np.ndarray | float:
        """Battery sag factor per vehicle, as ``QuadrotorBody._sag``."""
        a = self.arrays
        if not np.any(a["battery_sag_per_s"]):
            return 1.0
        return np.maximum(a["battery_sag_floor"], 1.0 - a["battery_sag_per_s"] * self._t_motor)

    def _ge_ratio(self, z: np.ndarray) -> np.ndarray | float:
        if not self._ge_on:
            return 1.0
        a = self.arrays
        return ground_effect_ratio_array(-z + a["rotor_height_m"], a["rotor_radius_m"], self._ge_min)

    def substep(self, tc: np.ndarray, on: np.ndarray, trig: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Advance one substep with rotor thrust commands ``tc`` (4, N) in newtons; ``on`` (N,) counts battery time.

        ``trig`` is (sin, cos) of the Euler angles now (:func:`sincos` of ``state[6:9]``) when the caller has it.
        """
        a = self.arrays
        h = self.substep_s
        s = self.state_rows
        if trig is None:
            trig = sincos(s[6:9])
        ground = self.on_ground
        any_ground = bool(ground.any())
        all_on = bool(on.all())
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
        pinned = ground & ~(du[0] + uc[0] > self.weight_n) if any_ground else None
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
        self.state_rows = new
        self.on_ground = touch if pinned is None else pinned | touch
        self._mot = tc + (self._mot - tc) * self._e_full
        if all_on:
            self._t_motor += h
        else:
            self._t_motor = self._t_motor + np.where(on, h, 0.0)
        self.substep_count += 1
        if self.substep_count % self._wind_every == 0:
            self._update_wind()
        if self.substep_count % self._noise_every == 0:
            self._update_noise()

    def _hold_gusts(self, gusts: list[Gusts]) -> None:
        self._gusts = gusts
        self._g_start = np.array([g.start_s for g in gusts])
        self._g_end = np.array([g.end_s for g in gusts])
        self._g_peak = np.array([g.peak_ned_mps for g in gusts]).T.copy()

    def set_gusts(self, gusts: Sequence[Gusts]) -> None:
        """Fly each vehicle through its own gust train from now (a swarm's gust front: one per vehicle, in order)."""
        if len(gusts) != self.n:
            raise ValueError(f"set_gusts: {self.n} gust trains needed, got {len(gusts)}")
        self._hold_gusts(list(gusts))
        self._update_wind()

    def _update_wind(self) -> None:
        """Draw the wind samples held until the next wind sample time."""
        w = self.env.wind
        wind = np.tile(np.array(w.mean_ned_mps)[:, None], (1, self.n))
        if self._dry is not None:
            if self.substep_count > 0:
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
            t = self.substep_count * self.substep_s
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
    """Batched ``body.rotor_wrench`` for per-vehicle arm and K_q/K_T: (4, N) thrust and torques, eq. (14)."""
    w = np.empty_like(t)
    w[0] = t[0] + t[1] + t[2] + t[3]
    w[1] = arm * (t[1] - t[3])
    w[2] = arm * (t[0] - t[2])
    w[3] = kq * (t[0] - t[1] + t[2] - t[3])
    return w
