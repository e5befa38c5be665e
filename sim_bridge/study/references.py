"""The references the study flies: the app's own missions (``esaf2c_offboard.mission``) sampled at the control rate.

Case 1's step is the app's hover mission (the points ``reference.step`` gives, held until the run
ends), the sine its sine mission about ``reference.sine.alt_offset_m``: what the study tracks is
exactly what the app flies. Frames: NED, m and m/s; altitude in the config is up (``z = -alt``).
"""

from __future__ import annotations

import functools

import numpy as np

from esaf2c_offboard.config import MissionConfig, Waypoint
from esaf2c_offboard.mission import Mission
from sim_bridge.study.config import References, StudyConfig, Timing


def mission_config(reference: References, kind: str, duration_s: float) -> MissionConfig:
    """The app's mission for reference ``kind`` ("step" or "sine") over a run of ``duration_s``."""
    if kind == "step":
        st = reference.step
        x, y, alt = st.target_m
        return MissionConfig(kind="hover", points=(Waypoint(x, y, alt, st.alt_step_time_s),
                                                   Waypoint(x, y, st.alt_step_m, duration_s - st.alt_step_time_s)))
    if kind == "sine":
        si = reference.sine
        return MissionConfig(kind="sine", sine_center_m=(0.0, 0.0, si.alt_offset_m), sine_amplitude_m=si.amplitude_m,
                             sine_period_s=si.period_s, sine_duration_s=duration_s)
    raise ValueError(f"unknown reference kind {kind!r} (step or sine)")


def reference_ned(cfg: StudyConfig, kind: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Time (s), reference position and its rate, NED (m, m/s), each sample k at ``t = k Ts`` (read-only arrays).

    The step's rate is zero (a step has no usable derivative; eq. (19) then uses ``edot = -v``).
    """
    return _sampled(cfg.timing, cfg.reference, kind)


@functools.lru_cache(maxsize=16)
def _sampled(timing: Timing, reference: References, kind: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mission sampled once per timing and reference (every run of a study and a tune shares it)."""
    t = np.arange(timing.n_steps) * timing.dt_s
    mission = Mission(mission_config(reference, kind, timing.duration_s), (0.0, 0.0, 0.0))
    samples = [mission.reference(tk) for tk in t.tolist()]
    p = np.array([s[0] for s in samples])
    v = np.array([s[1] for s in samples])
    for a in (t, p, v):
        a.flags.writeable = False
    return t, p, v


def rate_limited_floor(t_s: np.ndarray, ref: np.ndarray, start: float, limit_up_mps: float,
                       limit_down_mps: float | None = None) -> np.ndarray:
    """The ideal bang-bang follower of ``ref`` moving at most at the command limit (m/s) every sample.

    ``limit_up_mps`` bounds motion towards smaller values (up, for z NED), ``limit_down_mps`` towards
    larger ones (default: the same). Its RMSE is the floor no controller with these limits can beat
    (it ignores the vehicle's acceleration limits, so every real response is at or above it).
    """
    up = limit_up_mps
    down = up if limit_down_mps is None else limit_down_mps
    dt = float(t_s[1] - t_s[0]) if t_s.size > 1 else 0.0
    y = np.empty_like(ref)
    pos = start
    for k, r in enumerate(ref.tolist()):
        y[k] = pos
        pos += min(max(r - pos, -up * dt), down * dt)
    return y
