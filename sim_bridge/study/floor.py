"""The step's dynamic RMSE floor: the best velocity-setpoint sequence found for the study's own plant (pure).

The report's ``rmse_floor`` (:func:`~sim_bridge.study.references.rate_limited_floor`) ignores the vehicle: it
moves each axis at its command limit the instant the step comes. This floor flies the plant the study flies
(the nominal case: no wind, no noise; the app loop's latency added as in the study) through the control
path's own shaping (the slew limit, then the norm clamp of :mod:`esaf2c_offboard.control.limits`), with an
open-loop command, linear between knots ``knot_s`` apart over the step's first ``window_s``, chosen by L-BFGS-B
to minimise ``J = sum over x, y, z of the integral of e^2 dt`` over the window (eq. 35's sum of squares), plus
a terminal penalty that makes it end at rest on the target. After the window the floor counts no error.

Decision: the optimiser is local, so what it finds is a feasible command's cost, an estimate of the floor from
above: a controller below it on the same plant shows the optimiser stopped short, not a controller beating
physics. It starts from the per-axis bang-bang command, and the gradient is forward differences over one
batch of plants (every knot perturbed at once, one :class:`QuadrotorBatch` step per sample).
Only x and y are reported: the step's z also holds the take-off from the ground and an altitude step
after the window.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from esaf2c_offboard.control.limits import slew_batch
from sim_bridge.autopilot.plant import QuadrotorBatch
from sim_bridge.study.closed_loop import environment_for, with_loop_latency
from sim_bridge.study.config import StudyConfig
from sim_bridge.study.references import reference_ned
from sim_bridge.world.environment import EnvironmentConfig
from sim_bridge.world.params import VehicleParams

#: weight of the terminal |e|^2 + |v|^2 (m^2, m^2/s^2) against J (m^2 s): ends the window at rest on the target
TERMINAL_WEIGHT_S = 20.0
#: the forward-difference step of the gradient, m/s
GRADIENT_STEP_MPS = 1e-4


@dataclass(frozen=True)
class Floor:
    """The floor found: per-axis RMSE over the whole run (m), the window's integral of e^2 (m^2 s), the command
    (NED m/s, one row per control step of the window), how far the optimiser went, where the plant started."""

    rmse_m: dict[str, float]
    window_j_m2s: dict[str, float]
    command_ned_mps: np.ndarray
    terminal_error_m: float
    iterations: int
    converged: bool
    message: str
    from_hover: bool
    #: the kinematic bound's x^2 + y^2 (:func:`kinematic_floor_j` over the run), m^2
    kinematic_xy_sum_of_squares_m2: float
    #: what it flew: the plant's command latency (the loop's included) and velocity-loop gains, the limits
    plant: dict[str, float]
    limits: dict[str, float]


def kinematic_floor_j(target_ne_m: tuple[float, float], xy_limit_mps: float) -> float:
    """The integral of |e_xy|^2 dt (m^2 s) of the ideal follower moving straight at the norm limit from t = 0:
    D^3 / (3 v), a true lower bound of any command's (no vehicle, no slew)."""
    d = math.hypot(*target_ne_m)
    return d ** 3 / (3.0 * xy_limit_mps)


def step_floor(cfg: StudyConfig, params: VehicleParams, env: EnvironmentConfig, *, knot_s: float = 0.1,
               window_s: float = 4.0, max_iter: int = 200, from_hover: bool = False) -> Floor:
    """The dynamic floor of the study's step on ``params`` (see the module docstring).

    ``from_hover``: the plant starts hovering at the step's first altitude above the origin, as the app's
    mission starts after its take-off, so the step is the horizontal one only.
    """
    dt = cfg.timing.dt_s
    steps = round(window_s / dt)
    t, ref, _ = reference_ned(cfg, "step")
    if not 0 < steps < t.size or not dt <= knot_s <= window_s:
        raise ValueError(f"floor: need dt <= knot_s <= window_s < the run ({t.size * dt:g} s), got knot_s "
                         f"{knot_s:g}, window_s {window_s:g}")
    settings = cfg.loop.path_settings(dt)
    limits, dv = settings.limits, settings.max_accel_mps2 * dt
    plant = with_loop_latency(cfg, params)
    penv = environment_for(cfg.case("nominal"), env)
    knots = np.arange(0.0, window_s + 0.5 * knot_s, knot_s)
    nk = knots.size
    tk = np.arange(steps) * dt
    basis = np.stack([np.interp(tk, knots, np.eye(nk)[j]) for j in range(nk)])   # (knots, steps)
    end = ref[steps]
    start = np.array([0.0, 0.0, ref[0][2] if from_hover else 0.0])

    def rollout(x: np.ndarray, keep: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Candidates x (M, 3 nk) -> J per axis (M, 3), terminal |e|^2 + |v|^2 (M,), the first one's command."""
        m = x.shape[0]
        u_all = np.einsum("maj,jk->kma", x.reshape(m, 3, nk), basis)
        quad = QuadrotorBatch(plant, penv, list(range(m)), pos_ned_m=np.tile(start, (m, 1)), noise_power=[0.0] * m)
        last = np.zeros((m, 3))
        j = np.zeros((m, 3))
        sent = np.empty((steps, 3)) if keep else np.empty((0, 3))
        for k in range(steps):
            e = quad.pos_ned_m - ref[k]
            j += e * e * dt
            last = limits.clamp_batch(slew_batch(u_all[k], last, dv))
            if keep:
                sent[k] = last[0]
            quad.step(last, dt)
        terminal = ((quad.pos_ned_m - end) ** 2).sum(axis=1) + (quad.vel_ned_mps ** 2).sum(axis=1)
        return j, terminal, sent

    def cost(x: np.ndarray) -> tuple[float, np.ndarray]:
        cand = np.vstack([x, x + GRADIENT_STEP_MPS * np.eye(x.size)])
        j, terminal, _ = rollout(cand)
        c = j.sum(axis=1) + TERMINAL_WEIGHT_S * terminal
        return float(c[0]), (c[1:] - c[0]) / GRADIENT_STEP_MPS

    x0 = np.zeros((3, nk))
    for a in range(3):   # bang-bang per axis: at the limit for the time the distance takes at it
        d = float(end[a] - start[a])
        speed = limits.xy_mps if a < 2 else (limits.up_mps if d < 0.0 else limits.down_mps)
        x0[a, knots < abs(d) / speed] = math.copysign(speed, d)
    bound = 1.5 * max(limits.xy_mps, limits.up_mps, limits.down_mps)
    res = minimize(cost, x0.ravel(), jac=True, method="L-BFGS-B", bounds=[(-bound, bound)] * x0.size,
                   options={"maxiter": max_iter})
    j, terminal, sent = rollout(res.x[None], keep=True)
    run_s = t.size * dt
    return Floor(rmse_m={a: math.sqrt(float(j[0, i]) / run_s) for i, a in enumerate("xy")},
                 window_j_m2s={a: float(j[0, i]) for i, a in enumerate("xy")}, command_ned_mps=sent,
                 terminal_error_m=math.sqrt(float(terminal[0])), iterations=int(res.nit), converged=bool(res.success),
                 message=str(res.message), from_hover=from_hover,
                 kinematic_xy_sum_of_squares_m2=kinematic_floor_j((float(end[0]), float(end[1])),
                                                                  limits.xy_mps) / run_s,
                 plant={"cmd_latency_s": plant.cmd_latency_s, "vel_kp_xy_ps": params.vel_kp_xy_ps,
                        "vel_ki_xy_ps2": params.vel_ki_xy_ps2},
                 limits={**dataclasses.asdict(limits), "max_accel_mps2": settings.max_accel_mps2})


def floor_report(floor: Floor) -> dict[str, object]:
    """The JSON of ``esaf2c-study floor``: the floor, the kinematic bound, the plant and limits it flew."""
    doc = {f.name: getattr(floor, f.name) for f in dataclasses.fields(floor) if f.name != "command_ned_mps"}
    doc["rmse_floor_m"] = doc.pop("rmse_m")
    doc["xy_sum_of_squares_m2"] = sum(r * r for r in floor.rmse_m.values())
    return doc
