"""Wind: Dryden turbulence (MIL-F-8785C, low altitude) plus a train of discrete 1-cos gusts (pure).

Everything is NED (m/s) and sampled every ``sample_time_s``; the plant holds the sample over
its substeps. The Dryden axes are aligned with NED (u north, v east, w down): the vehicle
hovers, so there is no flight path to align them with, and ``dryden_airspeed_mps`` is the
speed at which the frozen turbulence field is carried past it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.linalg import cholesky, expm, solve_continuous_lyapunov

from esaf2c_offboard.tomlconfig import option, validate
from sim_bridge.world.noise import STREAM_DRYDEN, STREAM_GUSTS, UniformStream, check_nonneg

FT_M = 0.3048
"""One foot in metres (MIL-F-8785C is written in feet)."""


@dataclass(frozen=True)
class WindConfig:
    """Wind switches and parameters; SI units (m, s, m/s), NED.

    Paper: gust velocity 2 m/s and "gust amplitude 5 m" on the xyz axes. We read the 5 m as
    Simulink's gust length d_m (the distance over which the gust rises): swept at the gust's
    own 2 m/s it rises in 2.5 s, so one 1-cos gust lasts ``gust_duration_s`` = 2 d_m / V_m = 5 s
    (2.5 s up, 2.5 s back). Horizontal gusts have a random direction and magnitude
    ``gust_velocity_mps``; the vertical part is ``gust_velocity_z_mps`` with a random sign.
    ``w20_mps`` (wind speed at 20 ft, MIL-F-8785C's intensity) is our choice; the paper gives none.
    """

    dryden_enabled: bool = option(False, doc="Dryden turbulence on")
    w20_mps: float = option(2.0, 0.0, doc="wind speed at 20 ft, m/s (the turbulence intensity)")
    dryden_airspeed_mps: float = option(2.0, 0.0, lo_open=True, doc="speed the frozen field passes at, m/s")
    dryden_height_m: float = option(1.0, 0.0, doc="height of the Dryden scales, m")
    gusts_enabled: bool = option(False, doc="1-cos gusts on")
    gust_velocity_mps: float = option(2.0, 0.0, doc="horizontal gust peak, m/s")
    gust_velocity_z_mps: float = option(2.0, 0.0, doc="vertical gust peak, m/s")
    gust_duration_s: float = option(5.0, 0.0, lo_open=True, doc="one gust, rise and fall, s")
    gust_mean_interval_s: float = option(10.0, 0.0, lo_open=True, doc="mean gap between gusts, s")
    mean_ned_mps: tuple[float, float, float] = option((0.0, 0.0, 0.0), doc="steady wind NED, m/s")
    sample_time_s: float = option(0.01, 0.0, lo_open=True, doc="a wind sample is held this long, s")
    dryden_seed: int = option(STREAM_DRYDEN, 0, doc="turbulence stream seed")
    gust_seed: int = option(STREAM_GUSTS, 0, doc="gust stream seed")

    def __post_init__(self) -> None:
        validate(self)


@dataclass(frozen=True)
class DrydenScales:
    """MIL-F-8785C low-altitude scale lengths (m) and intensities (m/s) at one height."""

    length_u_m: float
    length_v_m: float
    length_w_m: float
    sigma_u_mps: float
    sigma_v_mps: float
    sigma_w_mps: float


def dryden_scales(height_m: float, w20_mps: float) -> DrydenScales:
    """Low-altitude Dryden scales: L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2 (h in ft).

    sigma_w = 0.1 W20 and sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4. The height is
    clamped to >= 10 ft as Simulink's Dryden block does; inputs and outputs are SI.
    """
    check_nonneg("height_m", height_m)
    check_nonneg("w20_mps", w20_mps)
    h_ft = max(height_m / FT_M, 10.0)
    base = 0.177 + 0.000823 * h_ft
    length_uv_m = h_ft / base ** 1.2 * FT_M
    sigma_w = 0.1 * w20_mps
    sigma_uv = sigma_w / base ** 0.4
    return DrydenScales(length_uv_m, length_uv_m, h_ft * FT_M, sigma_uv, sigma_uv, sigma_w)


class DrydenDiscrete:
    """Exact sampled Dryden filters: u first order, v and w the (1 + sqrt(3) T s) / (1 + T s)^2 form.

    T = L / V. Each filter is discretised exactly (the white noise is integrated over the sample
    by Van Loan's method, no hold), and the output is scaled so its stationary std is sigma; the
    initial state is drawn from the stationary distribution, so the statistics hold from t = 0.
    The update uses only + and *, so it runs on floats (scalar plant) and arrays (batch) alike.
    Each sample consumes one row of five standard normals: (u, v1, v2, w1, w2).
    """

    def __init__(self, cfg: WindConfig) -> None:
        sc = dryden_scales(cfg.dryden_height_m, cfg.w20_mps)
        self.scales = sc
        v, ts = cfg.dryden_airspeed_mps, cfg.sample_time_s
        self.a_u = math.exp(-v * ts / sc.length_u_m)
        self.b_u = sc.sigma_u_mps * math.sqrt(1.0 - self.a_u ** 2)
        self.sigma_u = sc.sigma_u_mps
        self.v_coef = _second_order(sc.length_v_m / v, sc.sigma_v_mps, ts)
        self.w_coef = _second_order(sc.length_w_m / v, sc.sigma_w_mps, ts)

    def initial(self, n):
        """Stationary initial state (u, v1, v2, w1, w2) from one row of normals ``n`` (5 items)."""
        pv, pw = self.v_coef["p_chol"], self.w_coef["p_chol"]
        return (self.sigma_u * n[0],
                pv[0][0] * n[1], pv[1][0] * n[1] + pv[1][1] * n[2],
                pw[0][0] * n[3], pw[1][0] * n[3] + pw[1][1] * n[4])

    def step(self, s, n):
        """Next state from state ``s`` and one row of normals ``n``."""
        av, lv = self.v_coef["ad"], self.v_coef["q_chol"]
        aw, lw = self.w_coef["ad"], self.w_coef["q_chol"]
        return (self.a_u * s[0] + self.b_u * n[0],
                av[0][0] * s[1] + av[0][1] * s[2] + lv[0][0] * n[1],
                av[1][0] * s[1] + av[1][1] * s[2] + lv[1][0] * n[1] + lv[1][1] * n[2],
                aw[0][0] * s[3] + aw[0][1] * s[4] + lw[0][0] * n[3],
                aw[1][0] * s[3] + aw[1][1] * s[4] + lw[1][0] * n[3] + lw[1][1] * n[4])

    def output(self, s):
        """Turbulence (u, v, w) = (north, east, down) in m/s from state ``s``."""
        cv, cw = self.v_coef["c"], self.w_coef["c"]
        return (s[0], cv[0] * s[1] + cv[1] * s[2], cw[0] * s[3] + cw[1] * s[4])


def _second_order(t_s: float, sigma: float, ts: float) -> dict:
    """Exact discretisation of sigma-normalised (1 + sqrt(3) T s) / (1 + T s)^2 at sample time ts."""
    a = np.array([[0.0, 1.0], [-1.0 / t_s ** 2, -2.0 / t_s]])
    bbt = np.array([[0.0, 0.0], [0.0, 1.0]])
    c_raw = np.array([1.0 / t_s ** 2, math.sqrt(3.0) / t_s])
    p = solve_continuous_lyapunov(a, -bbt)
    c = c_raw * (sigma / math.sqrt(float(c_raw @ p @ c_raw))) if sigma > 0.0 else np.zeros(2)
    vl = np.zeros((4, 4))
    vl[:2, :2] = -a
    vl[:2, 2:] = bbt
    vl[2:, 2:] = a.T
    e = expm(vl * ts)
    ad = e[2:, 2:].T
    qd = ad @ e[:2, 2:]
    qd = 0.5 * (qd + qd.T)
    return {"ad": ad.tolist(), "q_chol": cholesky(qd, lower=True).tolist(),
            "p_chol": cholesky(p, lower=True).tolist(), "c": c.tolist()}


def gust_shape(tau_s: float, duration_s: float) -> float:
    """The 1-cos gust profile in [0, 1] at ``tau_s`` seconds after the gust starts (0 outside)."""
    if tau_s < 0.0 or tau_s >= duration_s:
        return 0.0
    return 0.5 * (1.0 - math.cos(2.0 * math.pi * tau_s / duration_s))


class Gusts(Protocol):
    """What a body flies through: the current (or next) gust's start, end (s) and peak (NED m/s), the next one, and
    the gust velocity at a time (NED m/s): a :class:`GustTrain`, or a swarm's train as seen at one vehicle."""

    start_s: float
    end_s: float
    peak_ned_mps: tuple[float, float, float]

    def advance(self) -> None: ...
    def at(self, t_s: float) -> tuple[float, float, float]: ...


class GustTrain:
    """A seeded train of 1-cos gusts, one at a time, separated by exponential gaps (Poisson).

    Draws per gust, from ``UniformStream(seed, cfg.gust_seed)``: the gap before it (mean
    ``gust_mean_interval_s``), its horizontal azimuth, and the sign of its vertical part.
    ``start_s``, ``end_s`` and ``peak_ned_mps`` describe the current (or next) gust.
    """

    def __init__(self, cfg: WindConfig, seed: int) -> None:
        self._cfg = cfg
        self._u = UniformStream(seed, cfg.gust_seed)
        #: each gust's length (s)
        self.duration_s = cfg.gust_duration_s
        self.end_s = 0.0
        self.start_s = 0.0
        self.peak_ned_mps = (0.0, 0.0, 0.0)
        self.advance()

    def advance(self) -> None:
        """Schedule the next gust after the current one ends."""
        cfg = self._cfg
        gap = -cfg.gust_mean_interval_s * math.log(1.0 - self._u.next())
        azimuth = 2.0 * math.pi * self._u.next()
        sign_z = 1.0 if self._u.next() < 0.5 else -1.0
        self.start_s = self.end_s + gap
        self.end_s = self.start_s + cfg.gust_duration_s
        self.peak_ned_mps = (cfg.gust_velocity_mps * math.cos(azimuth),
                             cfg.gust_velocity_mps * math.sin(azimuth),
                             cfg.gust_velocity_z_mps * sign_z)

    def at(self, t_s: float) -> tuple[float, float, float]:
        """Gust velocity NED (m/s) at time ``t_s``; call with non-decreasing times."""
        while t_s >= self.end_s:
            self.advance()
        s = gust_shape(t_s - self.start_s, self._cfg.gust_duration_s)
        p = self.peak_ned_mps
        return (s * p[0], s * p[1], s * p[2])
