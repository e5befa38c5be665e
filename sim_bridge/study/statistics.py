"""Per-run metrics of the study and their statistics over seeds: RMSE, rise, settling, effort, winners (pure).

The metrics themselves are ``esaf2c_offboard.metrics`` (the app's summary uses the same); tracking
metrics use the true position (the noise is a sensor error, not a tracking error). Every metric is
smaller-is-better.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from esaf2c_offboard import metrics
from esaf2c_offboard.control import AXES, controller_config
from sim_bridge.study.config import StudyConfig


def command_limits(name: str, axis: str, overrides: Mapping[str, Any], params: Any) -> tuple[float, float, float]:
    """The controller's ``u_max`` and the velocity limits it meets along ``axis`` (m/s): (u_max, up, down).

    "up" bounds motion towards negative values (for z NED: climbing), "down" towards positive ones;
    each is the smaller of ``u_max`` and the vehicle's own limit (``climb_max_mps``, ``descent_max_mps``,
    ``vel_xy_max_mps``).
    """
    u_max = float(controller_config(name, axis, **dict(overrides)).u_max)
    if axis == "z":
        return u_max, min(u_max, float(params.climb_max_mps)), min(u_max, float(params.descent_max_mps))
    lim = min(u_max, float(params.vel_xy_max_mps))
    return u_max, lim, lim


def axis_metrics(cfg: StudyConfig, kind: str, axis: int, t: np.ndarray, ref: np.ndarray, y: np.ndarray,
                 u: np.ndarray, u_raw: np.ndarray, u_max: float) -> dict[str, float | None]:
    """Every per-run metric of one axis: RMSE eq. (35) whole / transient / steady, t_r, t_s, effort ...

    ``ref`` and ``y`` are NED positions (m). For z the step metrics use altitude: rise time (10-90 %) of
    the take-off 0 -> 1.0 m before the altitude step, settling (2 % band) on the final 1.2 m measured
    from t = 0 with the band taken on the whole 1.2 m travel (the paper does not say; this keeps one
    band for the whole manoeuvre). x and y: the step from 0 at t = 0. ``u`` is the setpoint sent (effort,
    variation), ``u_raw`` the controller's output: ``t_at_limit`` is the time it sat at ``u_max`` (m/s).
    ``t_s_censored`` counts a run that never settles as the whole horizon.
    """
    split = round(cfg.timing.split_s / cfg.timing.dt_s)
    out: dict[str, float | None] = {
        "rmse": metrics.rmse(ref, y),
        "rmse_transient": metrics.rmse(ref[:split], y[:split]),
        "rmse_steady": metrics.rmse(ref[split:], y[split:]),
        "max_err": metrics.max_abs_error(ref, y),
        "max_err_steady": metrics.max_abs_error(ref[split:], y[split:]),
        "effort": metrics.control_effort(u, cfg.timing.dt_s),
        "tv": metrics.total_variation(u),
        "t_at_limit": metrics.time_at_limit(u_raw, u_max, cfg.timing.dt_s, tol=1e-6),
    }
    if kind == "step":
        if axis < 2:
            target = cfg.reference.step.target_m[axis]
            out["t_r"] = metrics.rise_time(t, y, 0.0, target)
            out["t_s"] = metrics.settling_time(t, y, 0.0, target, t_step_s=0.0)
        else:
            alt = -y
            before = t < cfg.reference.step.alt_step_time_s - 1e-9
            out["t_r"] = metrics.rise_time(t[before], alt[before], 0.0, cfg.reference.step.target_m[2])
            out["t_s"] = metrics.settling_time(t, alt, 0.0, cfg.reference.step.alt_step_m, t_step_s=0.0)
        out["t_s_censored"] = out["t_s"] if out["t_s"] is not None else float(t[-1] - t[0] + cfg.timing.dt_s)
    return out


def aggregate(values: Sequence[float | None]) -> dict[str, Any]:
    """Mean, standard deviation (ddof 1) and the Student-t 95 % interval of the mean over seeds.

    ``None`` values (a settling that never happened) are left out: ``fraction`` says how many were
    there; all statistics are ``None`` when none was.
    """
    vals = np.array([v for v in values if v is not None], dtype=float)
    n = vals.size
    out: dict[str, Any] = {"n": int(n), "fraction": n / len(values) if len(values) else 0.0}
    if n == 0:
        out.update(mean=None, std=None, ci95=None)
        return out
    from scipy import stats  # here, not at module level: scipy.stats costs ~0.5 s of CLI start-up

    mean = float(vals.mean())
    std = float(vals.std(ddof=1)) if n > 1 else 0.0
    half = float(stats.t.ppf(0.975, n - 1) * std / math.sqrt(n)) if n > 1 else 0.0
    out.update(mean=mean, std=std, ci95=[mean - half, mean + half])
    return out


def pick_winners(results: Mapping[str, Mapping[str, Mapping[str, Mapping[str, Any]]]]
                 ) -> tuple[dict[str, dict[str, str | None]], dict[str, dict[str, bool]]]:
    """Per axis and metric, the controller with the lowest mean, and whether it is significant.

    Significant: the winner's 95 % interval lies below the runner-up's. Settling time is ranked on
    ``t_s_censored`` when the results have it (a run that never settles counts as the whole horizon),
    otherwise the controllers that settled in the most seeds compete first.
    """
    winners: dict[str, dict[str, str | None]] = {}
    signif: dict[str, dict[str, bool]] = {}
    names = list(results)
    for axis in AXES:
        winners[axis], signif[axis] = {}, {}
        mets = sorted({m for c in names for m, s in results[c].get(axis, {}).items() if isinstance(s, dict)})
        for m in mets:
            rank = "t_s_censored" if m == "t_s" and all("t_s_censored" in results[c][axis] for c in names) else m
            cand = [(c, results[c][axis][rank]) for c in names if results[c][axis][rank].get("mean") is not None]
            if not cand:
                winners[axis][m], signif[axis][m] = None, False
                continue
            best_frac = max(s["fraction"] for _, s in cand)
            pool = sorted((s["mean"], c) for c, s in cand if s["fraction"] >= best_frac - 1e-12)
            win = pool[0][1]
            ws = results[win][axis][rank]
            others = sorted((s["mean"], c) for c, s in cand if c != win)
            winners[axis][m] = win
            if not others:
                signif[axis][m] = True
                continue
            rs = results[others[0][1]][axis][rank]
            signif[axis][m] = bool(ws["fraction"] > rs["fraction"] + 1e-12 or ws["ci95"][1] < rs["ci95"][0])
    return winners, signif


def authority(params: Any, duration_s: float) -> dict[str, Any]:
    """Whether the weakest rotor can still carry its share of the weight at the end of a run.

    Hover needs ``m g / 4`` from each rotor to keep attitude; the weakest rotor's thrust limit after
    battery sag (floored as the plant floors it) is compared with it: ratio >= 1 means no
    controller can hover.
    """
    scale = min(params.rotor_thrust_scale)
    sag = max(1.0 - params.battery_sag_per_s * duration_s, params.battery_sag_floor)
    available = params.rotor_thrust_max_n * scale * sag
    ratio = params.mass_kg * params.g_mps2 / 4.0 / available if available > 0 else math.inf
    return {"hover_thrust_fraction_end": ratio, "exceeded": bool(ratio >= 1.0)}
