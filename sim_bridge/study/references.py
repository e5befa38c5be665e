"""The references the study flies: the app's own missions (``esaf2c_offboard.mission``) sampled at the control rate.

Case 1's step is the app's hover mission (the points ``reference.step`` gives, held until the run
ends), the sine its sine mission about ``reference.sine.alt_offset_m``, the tracking case's figure-8
its ``figure8`` mission (``reference.figure8``) from the hover at its first point: what the study
tracks is exactly what the app flies. Each is sampled in one vectorised call of the app's
``MissionTable`` (the swarm's batch reference), equal to ``Mission.reference`` per sample.
Frames: NED, m and m/s; altitude in the config is up (``z = -alt``).
"""

from __future__ import annotations

import functools

import numpy as np

from esaf2c_offboard.mission import Mission, MissionTable
from esaf2c_offboard.mission.config import MissionConfig, Waypoint
from esaf2c_offboard.tomlconfig import ConfigError
from sim_bridge.study.config import REFERENCE_KINDS, References, StudyConfig, Timing


def mission_config(reference: References, kind: str, duration_s: float) -> MissionConfig:
    """The app's mission for reference ``kind`` ("step", "sine" or "figure8") over a run of ``duration_s``.

    The figure-8 holds its last point to the run's end (``hold_end_s``), as the app's mission does; one longer
    than the run is refused (ConfigError), so the tracking RMSE always covers the whole trajectory.
    """
    if kind == "step":
        st = reference.step
        x, y, alt = st.target_m
        return MissionConfig(kind="hover", points=(Waypoint(x, y, alt, st.alt_step_time_s),
                                                   Waypoint(x, y, st.alt_step_m, duration_s - st.alt_step_time_s)))
    if kind == "sine":
        si = reference.sine
        return MissionConfig(kind="sine", sine_center_m=(0.0, 0.0, si.alt_offset_m), sine_amplitude_m=si.amplitude_m,
                             sine_period_s=si.period_s, sine_duration_s=duration_s)
    if kind == "figure8":
        f8 = reference.figure8
        if f8.duration_s > duration_s:
            raise ConfigError(f"reference.figure8.laps: {f8.laps} laps of {f8.period_s:g} s and the {f8.ramp_s:g} s "
                              f"ramp ({f8.duration_s:g} s) outlast the run's {duration_s:g} s (timing.duration_s)")
        return MissionConfig(kind="figure8", shape_size_m=f8.size_m, shape_period_s=f8.period_s, shape_laps=f8.laps,
                             shape_ramp_s=f8.ramp_s, shape_alt_m=f8.alt_m,
                             hold_end_s=max(duration_s - f8.duration_s, 0.0))
    raise ValueError(f"unknown reference kind {kind!r} (step, sine or figure8)")


def start_ned_m(reference: References, kind: str) -> tuple[float, float, float]:
    """Where the vehicle of a ``kind`` run starts (NED, m): landed at the origin (z = 0), or the figure-8's first point.

    Decision: the step and the sine take off from the ground as the paper's Case 1 does; the figure-8 starts in
    hover at its first point, as the app's mission starts after its take-off, so its RMSE is the tracking alone.
    """
    if kind not in REFERENCE_KINDS:
        raise ValueError(f"unknown reference kind {kind!r} ({', '.join(REFERENCE_KINDS)})")
    return (0.0, 0.0, -reference.figure8.alt_m) if kind == "figure8" else (0.0, 0.0, 0.0)


def mission_table(reference: References, kind: str, timing: Timing) -> MissionTable:
    """The app's batch reference of the ``kind`` mission, one row per control step of a run (row k read at k Ts)."""
    mission = Mission(mission_config(reference, kind, timing.duration_s), start_ned_m(reference, kind))
    return MissionTable([mission] * timing.n_steps, [(0.0, 0.0, 0.0)] * timing.n_steps)


def reference_ned(cfg: StudyConfig, kind: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Time (s), reference position and its rate, NED (m, m/s), each sample k at ``t = k Ts`` (read-only arrays).

    The step's rate is zero (a step has no usable derivative; eq. (19) then uses ``edot = -v``).
    """
    return _sampled(cfg.timing, cfg.reference, kind)


@functools.lru_cache(maxsize=16)
def _sampled(timing: Timing, reference: References, kind: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mission sampled once per timing and reference (every run of a study and a tune shares it)."""
    t = np.arange(timing.n_steps) * timing.dt_s
    p, v = mission_table(reference, kind, timing).reference(np.repeat(t[:, None], 3, axis=1))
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
