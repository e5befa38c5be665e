"""The study's plant made to respond like an identified vehicle (``esaf2c-study tune --vehicle-id``).

The identification (:mod:`.identify`) gives per axis a first order plus dead time from the velocity
setpoint to the velocity. The plant (``sim_bridge.autopilot.plant``) has a cascade, not a first
order; two of its fields move its fitted response the most: ``vel_loop_speed_scale`` (the velocity
loop's P and I scaled, so its time constant goes as about 1 / scale) and ``cmd_latency_s`` (the
dead time, one for one). We fit the plant itself the way the vehicle was fitted (open-loop doublets
of the identification mission from hover, no wind, :func:`fit_fopdt`) over a log-spaced grid of
scales (x only: the plant's x and y loops are alike), pick the scale whose time constant is the
identified horizontal one (mean of x and y; interpolated in log-log), then the command latency that
makes up the rest of the identified horizontal dead time. z follows the same scale: the plant has one scale
for both loops. The gain
is not mapped: the plant's velocity loop integrates its error (gain 1), and so do PX4's and
ArduPilot's. The robust plants are the four corners of (time constant, dead time) at two standard
errors of the horizontal mean (at least 10 % and 10 ms) around the identified values.

The cost adds the nominal plant's steady-window RMSE (``STEADY_WEIGHT`` x, unless the study config
sets ``tune.steady_weight``; :mod:`.tune`): the whole run's RMSE is the step's transient, and a dead
zone or an adaptation that leaves a 3 cm offset in the hold moves it by about 1 %, so the study's cost
could not see whether the vehicle settles. Weight 1 values the hold as much as the transient.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from esaf2c_offboard.control import AXES
from esaf2c_offboard.control.response import fit_fopdt
from esaf2c_offboard.mission import Mission
from esaf2c_offboard.mission.config import MissionConfig, Waypoint
from esaf2c_offboard.tomlconfig import ConfigError, read_toml
from sim_bridge.autopilot.plant import Quadrotor
from sim_bridge.study.config import Perturbation
from sim_bridge.world.environment import EnvironmentConfig
from sim_bridge.world.params import VehicleParams

log = logging.getLogger(__name__)
#: the grid of velocity-loop scales the plant is fitted on
SCALES = np.geomspace(0.2, 4.0, 10)
#: the robust corners: standard errors either side, and their floors (relative tau, absolute dead time s)
SE_FACTOR, TAU_FLOOR, DELAY_FLOOR_S = 2.0, 0.1, 0.01
#: the cost weight of the steady window's RMSE when tuning on an identified vehicle (see the module docstring)
STEADY_WEIGHT = 1.0
_HOVER_NED_M = (0.0, 0.0, -20.0)


def load_vehicle_id(path: str | Path) -> dict[str, dict[str, float]]:
    """The ``[axes.x|y|z]`` tables of an identification TOML (gain, tau_s, delay_s and their ``*_se``)."""
    data = read_toml(path, "vehicle identification")
    axes = data.get("axes")
    if not isinstance(axes, Mapping) or not all(a in axes for a in ("x", "y")):
        raise ConfigError(f"{path}: expected [axes.x] and [axes.y] tables (esaf2c-study identify --out)")
    out = {}
    for a, t in axes.items():
        try:
            out[a] = {k: float(t[k]) for k in ("gain", "tau_s", "delay_s", "tau_s_se", "delay_s_se")}
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"{path}: [axes.{a}] needs numbers gain, tau_s, delay_s, tau_s_se, delay_s_se "
                              f"({exc})") from None
        if not (out[a]["tau_s"] > 0.0 and 0.0 <= out[a]["delay_s"] <= 1.0):
            raise ConfigError(f"{path}: [axes.{a}] tau_s must be > 0 and delay_s in [0, 1] s")
    return out


def identification_flight(params: list[VehicleParams], dt_s: float, loop_latency_s: float,
                          env: EnvironmentConfig = EnvironmentConfig(), axes: tuple[str, ...] = AXES
                          ) -> tuple[np.ndarray, np.ndarray]:
    """The plants flown open loop from hover with the identification mission's velocity (two doublets per
    axis of ``axes``) as the setpoint, the loop's latency added to the command latency: setpoints and
    velocities (N, 3, L), every ``dt_s``."""
    h = params[0].substep_s
    flown = [dataclasses.replace(p, cmd_latency_s=round((p.cmd_latency_s + loop_latency_s) / h) * h) for p in params]
    start = Waypoint(_HOVER_NED_M[0], _HOVER_NED_M[1], -_HOVER_NED_M[2], 1.0)
    mission = Mission(MissionConfig(kind="identify", identify_repeats=2, identify_axes=axes, points=(start,)),
                      _HOVER_NED_M)
    n_steps = int(mission.duration_s / dt_s)
    u = np.array([mission.reference(k * dt_s)[1] for k in range(n_steps)]).T
    v = np.empty((len(flown), 3, n_steps))
    for i, p in enumerate(flown):   # the scalar plant: 20x faster than the batch one for a few vehicles
        plant = Quadrotor(p, env, i, _HOVER_NED_M)
        for k in range(n_steps):
            v[i, :, k] = plant.vel_ned_mps
            plant.step(u[:, k], dt_s)
    return np.broadcast_to(u[None], v.shape), v


def plant_response(params: list[VehicleParams], dt_s: float, loop_latency_s: float,
                   axes: tuple[str, ...] = ("x", "y")) -> dict[str, np.ndarray]:
    """The fitted FOPDT of each plant's :func:`identification_flight` of ``axes`` without wind (arrays (N, 3):
    gain, tau_s, delay_s, fit_pct; an axis not flown is not excited), fitted as ``esaf2c-study identify``
    fits a vehicle (unit gain)."""
    u, v = identification_flight(params, dt_s, loop_latency_s, axes=axes)
    fit = fit_fopdt(u, v, dt_s, max_delay_s=0.5, unit_gain=True)
    return {"gain": fit.gain, "tau_s": fit.tau_s, "delay_s": fit.delay_s, "fit_pct": fit.fit_pct}


class PlantMap:
    """The plant's horizontal time constant and dead time against its velocity-loop scale (from one batch fit)."""

    def __init__(self, base: VehicleParams, dt_s: float, loop_latency_s: float,
                 scales: np.ndarray = SCALES) -> None:
        self.base = dataclasses.replace(base, cmd_latency_s=0.0)
        self.scales = np.asarray(scales, float)
        grid = [dataclasses.replace(self.base, vel_loop_speed_scale=base.vel_loop_speed_scale * s) for s in self.scales]
        r = plant_response(grid, dt_s, loop_latency_s, axes=("x",))
        tau = r["tau_s"][:, 0]
        # the time constant falls as the loop speeds up until the attitude loop limits it, then rises again
        # (the fit trades dead time for it): only the falling branch maps a time constant to one scale
        n = int(np.argmax(np.diff(tau) >= 0.0)) + 1 if np.any(np.diff(tau) >= 0.0) else len(tau)
        self.scales = self.scales[:n]
        self._log_tau = np.log(tau[:n])
        self._delay = r["delay_s"][:n, 0]

    def params(self, tau_s: float, delay_s: float) -> VehicleParams:
        """The plant whose horizontal response has time constant ``tau_s`` and dead time ``delay_s`` (s)."""
        if not self._log_tau[-1] <= np.log(tau_s) <= self._log_tau[0]:
            log.warning("identified time constant %.3f s outside the plant's %.3f..%.3f s: the nearest taken",
                        tau_s, np.exp(self._log_tau[-1]), np.exp(self._log_tau[0]))
        log_s = np.interp(np.log(tau_s), self._log_tau[::-1], np.log(self.scales)[::-1])
        own = float(np.interp(log_s, np.log(self.scales), self._delay))
        h = self.base.substep_s
        latency = round(max(0.0, delay_s - own) / h) * h
        scale = self.base.vel_loop_speed_scale * float(np.exp(log_s))
        return dataclasses.replace(self.base, vel_loop_speed_scale=scale, cmd_latency_s=latency)


def _se_of_mean(ses: list[float]) -> float:
    """The standard error of the mean of independent estimates with standard errors ``ses``.

    x and y are fitted on different doublets of the flight, so their errors are independent: the error of
    their mean is sqrt(sum se^2) / n, not the mean of the errors (which overstates it up to sqrt(2) times
    and widened the robust corners on the slow SITL vehicle to tau 0.28-1.10 s, delay 0.06-0.42 s)."""
    return float(np.sqrt(np.sum(np.square(ses)))) / len(ses)


def identified_plants(ident: Mapping[str, Mapping[str, float]], base: VehicleParams, dt_s: float,
                      loop_latency_s: float, scales: np.ndarray = SCALES
                      ) -> tuple[VehicleParams, dict[str, Perturbation], dict[str, Any]]:
    """The nominal plant for an identification, the robust corners around it as perturbations, and a
    check: the nominal plant's own fitted response (x and y) next to the identified one."""
    pm = PlantMap(base, dt_s, loop_latency_s, scales)
    tau = float(np.mean([ident[a]["tau_s"] for a in ("x", "y")]))
    delay = float(np.mean([ident[a]["delay_s"] for a in ("x", "y")]))
    tau_se = max(SE_FACTOR * _se_of_mean([ident[a]["tau_s_se"] for a in ("x", "y")]), TAU_FLOOR * tau)
    delay_se = max(SE_FACTOR * _se_of_mean([ident[a]["delay_s_se"] for a in ("x", "y")]), DELAY_FLOOR_S)
    nominal = pm.params(tau, delay)
    corners = {}
    for tname, t in (("slow", tau + tau_se), ("fast", max(tau - tau_se, 0.2 * tau))):
        for dname, d in (("late", delay + delay_se), ("early", max(delay - delay_se, 0.0))):
            p = pm.params(t, d)
            name = f"id_{tname}_{dname}"
            corners[name] = Perturbation(name, set={"vel_loop_speed_scale": p.vel_loop_speed_scale,
                                                    "cmd_latency_s": p.cmd_latency_s})
    got = plant_response([nominal], dt_s, loop_latency_s)
    check = {"identified": {"tau_s": tau, "delay_s": delay, "tau_s_2se": tau_se, "delay_s_2se": delay_se},
             "plant": {"vel_loop_speed_scale": nominal.vel_loop_speed_scale, "cmd_latency_s": nominal.cmd_latency_s,
                       **{a: {k: float(got[k][0, i]) for k in ("gain", "tau_s", "delay_s", "fit_pct")}
                          for i, a in enumerate(("x", "y"))}}}
    return nominal, corners, check


def response_settings(ident: Mapping[str, Mapping[str, float]]) -> dict[str, list[float]]:
    """The app's ``[loop]`` response prior (``response_gain``, ``response_tau_s``, ``response_delay_s``, x, y, z)
    from an identification; an axis not identified takes the mean of x and y."""
    out = {}
    for key, lo, hi in (("gain", 0.05, 10.0), ("tau_s", 0.01, 10.0), ("delay_s", 0.0, 1.0)):
        xy = float(np.mean([ident[a][key] for a in ("x", "y")]))
        out[f"response_{key}"] = [round(min(max(ident.get(a, {}).get(key, xy), lo), hi), 4) for a in AXES]
    return out


def identified_app_toml(result: Mapping[str, Any], identified: Mapping[str, Any], command: str) -> str:
    """An app config (``esaf2c-offboard -c``) flying the controller tuned on an identified vehicle.

    We write an app config rather than ``[name.axis]`` tables: the identified response belongs in ``[loop]`` too.
    The tuned sets go in the controller's own tables (``[controller.NAME.x|y|z]``), which the app reads only when
    that controller flies, so the file flies ``--controller`` another one on its defaults, and merged into a vehicle
    config that already has a table of the same controller it is not valid TOML (a table defined twice) instead
    of one silently winning. The tables hold every parameter as the tuner flew it (``result["params"]``), not only
    the tuned ones, so the app flies what was tuned whatever its shipped defaults are.
    """
    import tomli_w

    name = result["controller"]
    p = identified["plant"]
    head = [f"# Tuned by `{command}`",
            f"# on the identified vehicle ({identified['path']}): plant vel_loop_speed_scale "
            f"{p['vel_loop_speed_scale']:.3f}, cmd_latency_s {p['cmd_latency_s']:.3f} (its own fit: x tau "
            f"{p['x']['tau_s']:.3f} s, delay {p['x']['delay_s']:.3f} s), plants {', '.join(result['plants'])};",
            f"# cost: the study's + {result['steady_weight']:g} x the steady window's RMSE; training RMSE (m) "
            + ", ".join(f"{a} {result['rmse'][a]:.4f}" for a in AXES),
            "# Fly it: esaf2c-offboard -c THIS_FILE (other sections: the app's defaults, or add them here)."]
    body = {"loop": dict(identified["loop"]),
            "controller": {"name": name, name: {a: dict(result["params"][a]) for a in AXES}}}
    return "\n".join(head) + "\n\n" + tomli_w.dumps(body)
