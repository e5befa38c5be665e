"""The closed loop of the study: the controllers under test fly the plant, one control step at a time (pure).

One control step (Ts = 0.01 s): measured position (noisy in Case 3) and true velocity ->
``e = p_d - p``, ``edot = v_d - v`` per axis (NED, m and m/s) -> ``u = controller.update(e, edot, Ts)``
-> ``plant.step(u)`` (velocity set-point, NED, m/s). The vehicle starts landed at the origin, as the
paper's take-off; altitude is ``-z``. Every controller learns from zero in every run. The Monte-Carlo
path (:func:`simulate`) flies every case, plant, controller and seed in lockstep in one
:class:`~sim_bridge.autopilot.plant.QuadrotorBatch` (wind switched per vehicle), each controller type
is one batched controller per axis; the scalar path (:func:`simulate_scalar`) is the one the SITL
uses, and the two agree to 1e-9.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from esaf2c_offboard.control import AXES, make_batch_controller, make_controller
from sim_bridge.autopilot.plant import Quadrotor, QuadrotorBatch
from sim_bridge.study.config import CaseSpec, StudyConfig
from sim_bridge.study.references import reference_ned
from sim_bridge.world.environment import EnvironmentConfig


def environment_for(case: CaseSpec, env: EnvironmentConfig, noise_power: float | None = None) -> EnvironmentConfig:
    """The plant environment of ``case``: ``env`` with wind (Dryden and gusts) and noise switched as the case says.

    ``noise_power`` (m^2 s) replaces the configured power; the batch path passes it per vehicle instead.
    """
    wind = dataclasses.replace(env.wind, dryden_enabled=case.wind, gusts_enabled=case.wind)
    noise = dataclasses.replace(env.noise, enabled=bool(case.noise_powers),
                                power_m2s=env.noise.power_m2s if noise_power is None else float(noise_power))
    return dataclasses.replace(env, wind=wind, noise=noise)


@dataclass(frozen=True)
class ControllerGroup:
    """One controller type and its per-axis overrides, flown on ``n`` vehicles."""

    name: str
    n: int
    overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def key(self, axis: str) -> tuple[str, tuple[tuple[str, Any], ...]]:
        """What makes two groups share a batched controller on ``axis``: the name and the overrides."""
        return self.name, tuple(sorted(dict(self.overrides.get(axis, {})).items()))

    def make_scalar(self) -> list[Any]:
        """Fresh scalar controllers for x, y, z (every run learns from zero)."""
        return [make_controller(self.name, a, **dict(self.overrides.get(a, {}))) for a in AXES]


@dataclass(frozen=True)
class Segment:
    """A block of vehicles of one lockstep run: case, controller group, seeds, plant (and noise powers).

    ``noise_power`` (m^2 s) is per vehicle; empty means no position noise.
    """

    case: CaseSpec
    group: ControllerGroup
    seeds: tuple[int, ...]
    params: Any
    plant: str = "nominal"
    noise_power: tuple[float, ...] = ()


@dataclass
class Trace:
    """A closed-loop run of n vehicles: time (s), reference and rate (NED, (T, 3)), true position, commands.

    ``pos_ned_m`` and ``u_ned_mps`` have shape (T, n, 3): sample k is the state at ``t_s[k]`` and the
    command applied from it. ``e``/``edot`` (T, 3) are the controller inputs of the recorded vehicles.
    """

    t_s: np.ndarray
    ref_ned_m: np.ndarray
    vref_ned_mps: np.ndarray
    pos_ned_m: np.ndarray
    u_ned_mps: np.ndarray
    e: dict[int, np.ndarray] = field(default_factory=dict)
    edot: dict[int, np.ndarray] = field(default_factory=dict)


def _index(idx: np.ndarray) -> slice | np.ndarray:
    """A contiguous index array as a slice (cheaper to index with), else the array."""
    if idx.size and np.all(np.diff(idx) == 1):
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


def simulate(cfg: StudyConfig, segments: Sequence[Segment], env: EnvironmentConfig, record_first: bool = False,
             progress: bool = False, desc: str = "") -> list[Trace]:
    """Fly every segment in lockstep; one :class:`Trace` per segment (views into shared arrays).

    All segments share one :class:`~sim_bridge.autopilot.plant.QuadrotorBatch` (plant parameters, noise power
    and the wind switch per vehicle; zero noise power is exactly no noise), and every axis
    controller type with the same overrides is one batched controller across all segments: this is
    what makes the 4-case, 4-controller, 100-seed study fast. ``record_first`` keeps the controller
    inputs of each segment's first vehicle (for the compute-time replay and the adaptation figure).
    """
    sizes = [len(s.seeds) for s in segments]
    for s in segments:
        if len(s.seeds) != s.group.n or s.group.n < 1:
            raise ValueError(f"segment {s.case.name}/{s.group.name}: {len(s.seeds)} seeds for {s.group.n} vehicles")
        if s.noise_power and len(s.noise_power) != len(s.seeds):
            raise ValueError(f"segment {s.case.name}/{s.group.name}: need one noise power per seed")
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
    n = int(offsets[-1])
    kinds = sorted({s.case.reference for s in segments})
    refs = [reference_ned(cfg, k) for k in kinds]
    t = refs[0][0]
    ref_stack = np.stack([r[1] for r in refs])
    vref_stack = np.stack([r[2] for r in refs])
    kind_of = np.concatenate([np.full(sz, kinds.index(s.case.reference)) for s, sz in zip(segments, sizes)])
    seeds = [sd for s in segments for sd in s.seeds]
    plist = [s.params for s in segments for _ in s.seeds]
    noisy = any(s.noise_power for s in segments)
    powers = [p for s, sz in zip(segments, sizes) for p in (s.noise_power or (0.0,) * sz)] if noisy else None
    windy = [s.case.wind for s in segments for _ in s.seeds]
    penv = environment_for(CaseSpec("", "step", any(windy), ()), env)
    same = all(p is plist[0] for p in plist)
    quad = QuadrotorBatch(plist[0] if same else plist, penv, seeds, noise_power=powers,
                                    wind_on=None if all(windy) or not any(windy) else windy)
    plants = [(slice(0, n), quad)]
    plans: list[list[tuple[slice | np.ndarray, Any]]] = []
    for axis in AXES:
        owners: dict[Any, list[int]] = {}
        for i, s in enumerate(segments):
            owners.setdefault(s.group.key(axis), []).append(i)
        plan = []
        for (name, ov), members in owners.items():
            idx = np.concatenate([np.arange(offsets[i], offsets[i + 1]) for i in members])
            plan.append((_index(idx), make_batch_controller(name, axis, idx.size, **dict(ov))))
        plans.append(plan)
    steps = t.size
    pos = np.empty((steps, n, 3))
    u = np.zeros((steps, n, 3))
    meas = np.empty((n, 3))
    vel = np.empty((n, 3))
    firsts = [int(offsets[i]) for i in range(len(segments))] if record_first else []
    e_rec = np.empty((steps, len(firsts), 3))
    ed_rec = np.empty((steps, len(firsts), 3))
    single = len(kinds) == 1
    dt = cfg.timing.dt_s
    bar = _progress(steps, desc) if progress else None
    for k in range(steps):
        for idx, quad in plants:
            pos[k, idx] = quad.pos_ned_m
            meas[idx] = quad.measured_pos_ned_m()
            vel[idx] = quad.vel_ned_mps
        if single:
            e = ref_stack[0, k] - meas
            edot = vref_stack[0, k] - vel
        else:
            e = ref_stack[kind_of, k] - meas
            edot = vref_stack[kind_of, k] - vel
        uk = u[k]
        for a, plan in enumerate(plans):
            ea, eda = e[:, a], edot[:, a]
            for idx, ctrl in plan:
                uk[idx, a] = ctrl.update(ea[idx], eda[idx], dt)
        if firsts:
            e_rec[k] = e[firsts]
            ed_rec[k] = edot[firsts]
        for idx, quad in plants:
            quad.step(uk[idx], dt)
        if bar is not None:
            bar.update()
    if bar is not None:
        bar.close()
    traces = []
    for i, s in enumerate(segments):
        kind = kinds.index(s.case.reference)
        sl = slice(int(offsets[i]), int(offsets[i + 1]))
        tr = Trace(t, ref_stack[kind], vref_stack[kind], pos[:, sl], u[:, sl])
        if record_first:
            tr.e[0], tr.edot[0] = e_rec[:, i], ed_rec[:, i]
        traces.append(tr)
    return traces


def simulate_scalar(cfg: StudyConfig, case: CaseSpec, group: ControllerGroup, seed: int, params: Any, env: Any,
                    noise_power: float | None = None) -> tuple[Trace, np.ndarray]:
    """Fly one vehicle on the scalar path (the SITL's): a ``Trace`` with n = 1 and per-step compute µs.

    The second value is the wall time of the three controller updates of each step, µs (T,).
    ``noise_power`` (m^2 s) sets the position noise when the case has noise.
    """
    t, ref, vref = reference_ned(cfg, case.reference)
    quad = Quadrotor(params, environment_for(case, env, noise_power), seed)
    cx, cy, cz = group.make_scalar()
    ref_l, vref_l = ref.tolist(), vref.tolist()
    pos: list[tuple[float, float, float]] = []
    u: list[tuple[float, float, float]] = []
    e_rec: list[tuple[float, float, float]] = []
    ed_rec: list[tuple[float, float, float]] = []
    compute_ns: list[int] = []
    dt = cfg.timing.dt_s
    clock = time.perf_counter_ns
    for k in range(t.size):
        pos.append(quad.pos_ned_m)
        px, py, pz = quad.measured_pos_ned_m()
        vx, vy, vz = quad.vel_ned_mps
        (rx, ry, rz), (wx, wy, wz) = ref_l[k], vref_l[k]
        ex, ey, ez = rx - px, ry - py, rz - pz
        dx, dy, dz = wx - vx, wy - vy, wz - vz
        t0 = clock()
        cmd = (cx.update(ex, dx, dt), cy.update(ey, dy, dt), cz.update(ez, dz, dt))
        compute_ns.append(clock() - t0)
        e_rec.append((ex, ey, ez))
        ed_rec.append((dx, dy, dz))
        u.append(cmd)
        quad.step(cmd, dt)
    trace = Trace(t, ref, vref, np.asarray(pos)[:, None, :], np.asarray(u)[:, None, :],
                  {0: np.asarray(e_rec)}, {0: np.asarray(ed_rec)})
    return trace, np.asarray(compute_ns, dtype=float) / 1e3


def replay_compute_us(group: ControllerGroup, e: np.ndarray, edot: np.ndarray, dt_s: float,
                      record_params: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Feed recorded inputs (T, 3) through fresh scalar controllers, timing each step's three updates.

    Returns (µs per step (T,), outputs (T, 3), consequent parameters (T, 3, 54) or None). The outputs
    equal the closed loop's, since a controller's output depends on its inputs only.
    """
    axes = group.make_scalar()
    steps = e.shape[0]
    us = np.empty(steps)
    out = np.empty((steps, 3))
    hist = []
    clock = time.perf_counter_ns
    el, edl = e.tolist(), edot.tolist()
    for k in range(steps):
        ek, edk = el[k], edl[k]
        t0 = clock()
        u0 = axes[0].update(ek[0], edk[0], dt_s)
        u1 = axes[1].update(ek[1], edk[1], dt_s)
        u2 = axes[2].update(ek[2], edk[2], dt_s)
        us[k] = (clock() - t0) / 1e3
        out[k] = (u0, u1, u2)
        if record_params:
            hist.append([tuple(c.state.params) for c in axes])
    params = np.asarray(hist, dtype=float) if record_params and hist and len(hist[0][0]) else None
    return us, out, params


def _progress(total: int, desc: str) -> Any:
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, file=sys.stderr, unit="step", leave=False, mininterval=0.5)
