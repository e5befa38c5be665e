"""The closed loop of the study: the controllers under test fly the plant through the app's control path (pure).

One control step (Ts = 0.01 s) is the app's (``esaf2c_offboard.control.path``): the measured
position (noisy in Case 3) and velocity, predicted over the loop's dead time when delay
compensation is on, give ``e`` and ``edot`` per axis (NED, m and m/s) against the reference one
dead time ahead; the controllers give ``u_raw``; the slew and velocity limits give the setpoint,
which reaches the plant after the loop's latency (``[loop] latency_s`` on top of the plant's own
command latency) unless the link loses it (a perturbation's ``setpoint_loss``: the vehicle keeps
the last one). The vehicle starts where its reference says (``references.start_ned_m``): landed at
the origin, as the paper's take-off, or in hover at the figure-8's first point; altitude is ``-z``.
Every controller learns from zero in every run. The Monte-Carlo path (:func:`simulate`)
flies every case, plant, controller and seed in lockstep in one
:class:`~sim_bridge.autopilot.plant.QuadrotorBatch` on one
:class:`~esaf2c_offboard.control.path.BatchControlPath` (a fuzzy controller type one stacked batch over its
vehicles' three axes and every parameter set it flies, as a swarm flies it: one update instead of three per set,
the same numbers; PID one per axis and set);
the scalar path (:func:`simulate_scalar`, the app's :class:`ControlPath`) agrees to 1e-9.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from esaf2c_offboard.control import AXES, batch_controller_from_config, controller_config, make_controller
from esaf2c_offboard.control.batch import BatchFuzzySlidingModeController
from esaf2c_offboard.control.esaf2c import FuzzyConfig
from esaf2c_offboard.control.path import BatchControlPath, ControlPath
from sim_bridge.autopilot.plant import Quadrotor, QuadrotorBatch
from sim_bridge.study.config import CaseSpec, StudyConfig
from sim_bridge.study.references import reference_ned, start_ned_m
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
class VehicleBlock:
    """A block of vehicles of one lockstep run: case, controller group, seeds, plant (and noise powers).

    ``noise_power`` (m^2 s) is per vehicle; empty means no position noise. ``setpoint_loss``: the share
    of setpoints the link loses.
    """

    case: CaseSpec
    group: ControllerGroup
    seeds: tuple[int, ...]
    params: Any
    plant: str = "nominal"
    noise_power: tuple[float, ...] = ()
    setpoint_loss: float = 0.0


@dataclass
class Trace:
    """A closed-loop run of n vehicles: time (s), reference and rate (NED, (T, 3)), true position, commands.

    ``pos_ned_m``, ``u_ned_mps`` and ``u_raw_ned_mps`` have shape (T, n, 3): sample k is the state at
    ``t_s[k]``, the setpoint sent from it (shaped) and the controllers' output behind it.
    ``e``/``edot`` (T, 3) are the controller inputs of the recorded vehicles.
    """

    t_s: np.ndarray
    ref_ned_m: np.ndarray
    vref_ned_mps: np.ndarray
    pos_ned_m: np.ndarray
    u_ned_mps: np.ndarray
    u_raw_ned_mps: np.ndarray
    e: dict[int, np.ndarray] = field(default_factory=dict)
    edot: dict[int, np.ndarray] = field(default_factory=dict)


def _index(idx: np.ndarray) -> slice | np.ndarray:
    """A contiguous index array as a slice (cheaper to index with), else the array."""
    if idx.size and np.all(np.diff(idx) == 1):
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


def simulate(cfg: StudyConfig, segments: Sequence[VehicleBlock], env: EnvironmentConfig,
             record_first: bool = False) -> list[Trace]:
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
    with_latency = {id(p): with_loop_latency(cfg, p) for p in plist}
    plist = [with_latency[id(p)] for p in plist]
    same = all(p is plist[0] for p in plist)
    starts = np.array([start_ned_m(cfg.reference, k) for k in kinds])[kind_of]
    quad = QuadrotorBatch(plist[0] if same else plist, penv, seeds, pos_ned_m=starts, noise_power=powers,
                          wind_on=None if all(windy) or not any(windy) else windy)
    plans: list[list[tuple[slice | np.ndarray, Any]]] = [[], [], []]
    joint: list[tuple[slice | np.ndarray, Any]] = []
    owners: dict[Any, list[int]] = {}
    for i, s in enumerate(segments):
        owners.setdefault(tuple(s.group.key(a) for a in AXES), []).append(i)
    stacks: dict[tuple[Any, ...], list[tuple[np.ndarray, list[FuzzyConfig]]]] = {}
    for keys, members in owners.items():
        idx = np.concatenate([np.arange(offsets[i], offsets[i + 1]) for i in members])
        configs = [controller_config(name, a, **dict(ov)) for a, (name, ov) in zip(AXES, keys)]
        fuzzy = [c for c in configs if isinstance(c, FuzzyConfig)]
        if len(fuzzy) == len(AXES) and len({(type(c), c.t_norm) for c in fuzzy}) == 1:
            stacks.setdefault((type(fuzzy[0]), fuzzy[0].t_norm, idx.size), []).append((idx, fuzzy))
            continue
        for plan, config, axis in zip(plans, configs, AXES):
            plan.append((_index(idx), batch_controller_from_config(config, idx.size, axis)))
    for (*_, size), groups in stacks.items():
        # every parameter set of one fuzzy type as one batch, its values per row: the x of every group's
        # vehicles, then their y, then their z (a joint plan's layout), one update for all of a tune's sets
        idx = np.concatenate([i for i, _ in groups])
        stacked = [axes[a] for a in range(len(AXES)) for _, axes in groups]
        joint.append((_index(idx), BatchFuzzySlidingModeController.stacked(stacked, size)))
    dt = cfg.timing.dt_s
    path = BatchControlPath(cfg.loop.path_settings(dt), plans, n, joint=joint)
    steps = t.size
    lost = np.concatenate([_losses(seeds[int(offsets[i]):int(offsets[i + 1])], s.setpoint_loss, steps)
                           for i, s in enumerate(segments)])
    reference = _BatchReference(ref_stack, vref_stack, kind_of, dt)
    pos = np.empty((steps, n, 3))
    u = np.zeros((steps, n, 3))
    u_raw = np.zeros((steps, n, 3))
    applied = np.zeros((n, 3))
    firsts = [int(offsets[i]) for i in range(len(segments))] if record_first else []
    e_rec = np.empty((steps, len(firsts), 3))
    ed_rec = np.empty((steps, len(firsts), 3))
    for k in range(steps):
        pos[k] = quad.pos_ned_m
        out = path.step(quad.measured_pos_ned_m(), quad.vel_ned_mps, k * dt, reference)
        u[k], u_raw[k] = out.u, out.u_raw
        if firsts:
            e_rec[k] = out.e[firsts]
            ed_rec[k] = out.edot[firsts]
        applied = np.where(lost[:, k, None], applied, out.u)
        quad.step(applied, dt)
    traces = []
    for i, s in enumerate(segments):
        kind = kinds.index(s.case.reference)
        sl = slice(int(offsets[i]), int(offsets[i + 1]))
        tr = Trace(t, ref_stack[kind], vref_stack[kind], pos[:, sl], u[:, sl], u_raw[:, sl])
        if record_first:
            tr.e[0], tr.edot[0] = e_rec[:, i], ed_rec[:, i]
        traces.append(tr)
    return traces


def simulate_scalar(cfg: StudyConfig, case: CaseSpec, group: ControllerGroup, seed: int, params: Any, env: Any,
                    noise_power: float | None = None, setpoint_loss: float = 0.0) -> tuple[Trace, np.ndarray]:
    """Fly one vehicle on the scalar path (the app's :class:`ControlPath`): a ``Trace`` with n = 1 and per-step µs.

    The second value is the wall time of each step of the control path, µs (T,). ``noise_power``
    (m^2 s) sets the position noise when the case has noise.
    """
    t, ref, vref = reference_ned(cfg, case.reference)
    quad = Quadrotor(with_loop_latency(cfg, params), environment_for(case, env, noise_power), seed,
                     start_ned_m(cfg.reference, case.reference))
    dt = cfg.timing.dt_s
    path = ControlPath(cfg.loop.path_settings(dt), group.make_scalar())
    reference = _BatchReference(ref[None], vref[None], np.zeros(1, dtype=int), dt).scalar
    lost = _losses([seed], setpoint_loss, t.size)[0].tolist()
    pos: list[tuple[float, float, float]] = []
    u: list[tuple[float, float, float]] = []
    u_raw: list[tuple[float, float, float]] = []
    e_rec: list[tuple[float, float, float]] = []
    ed_rec: list[tuple[float, float, float]] = []
    compute_ns: list[int] = []
    applied = (0.0, 0.0, 0.0)
    clock = time.perf_counter_ns
    for k in range(t.size):
        pos.append(quad.pos_ned_m)
        p, v = quad.measured_pos_ned_m(), quad.vel_ned_mps
        t0 = clock()
        out = path.step(k * dt, p, v, k * dt, reference, dt)
        compute_ns.append(clock() - t0)
        e_rec.append(out.e)
        ed_rec.append(out.edot)
        u.append(out.u)
        u_raw.append(out.u_raw)
        if not lost[k]:
            applied = out.u
        quad.step(applied, dt)
    trace = Trace(t, ref, vref, np.asarray(pos)[:, None, :], np.asarray(u)[:, None, :], np.asarray(u_raw)[:, None, :],
                  {0: np.asarray(e_rec)}, {0: np.asarray(ed_rec)})
    return trace, np.asarray(compute_ns, dtype=float) / 1e3


def with_loop_latency(cfg: StudyConfig, params: Any) -> Any:
    """``params`` with the app loop's latency added to the command latency (rounded to the plant's sub-step)."""
    if cfg.loop.latency_s == 0.0:
        return params
    h = params.substep_s
    return dataclasses.replace(params, cmd_latency_s=round((params.cmd_latency_s + cfg.loop.latency_s) / h) * h)


def _losses(seeds: Sequence[int], share: float, steps: int) -> np.ndarray:
    """Which setpoints the link loses, (len(seeds), steps) bool; each vehicle from its own seed, so a
    vehicle's losses do not depend on the batch it flies in."""
    if share == 0.0:
        return np.zeros((len(seeds), steps), dtype=bool)
    return np.stack([np.random.default_rng([int(sd), 0x5E7]).random(steps) < share for sd in seeds])


class _BatchReference:
    """The sampled references (K kinds, T, 3) read at mission time plus a look-ahead, linearly between samples."""

    def __init__(self, ref: np.ndarray, vref: np.ndarray, kind_of: np.ndarray, dt_s: float) -> None:
        self.ref, self.vref, self.dt = ref, vref, dt_s
        self.kind = np.asarray(kind_of)[:, None]
        self.axes = np.arange(3)[None, :]
        self.last = ref.shape[1] - 1
        self._rows: tuple[list, list] | None = None   # the first vehicle's reference as lists, for :meth:`scalar`

    def __call__(self, t_s: float | np.ndarray, lead_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions and velocities (N, 3) at mission time ``t_s`` plus ``lead_s`` (N, 3).

        The study steps its vehicles together: ``t_s`` is one time for all (an array must hold one value).
        """
        f = np.clip(round(float(t_s) / self.dt, 9) + np.broadcast_to(lead_s, (self.kind.shape[0], 3)) / self.dt,
                    0.0, self.last)
        k0 = np.floor(f).astype(int)
        k1 = np.minimum(k0 + 1, self.last)
        w = f - k0
        out = []
        for arr in (self.ref, self.vref):
            a0 = arr[self.kind, k0, self.axes]
            out.append(a0 + w * (arr[self.kind, k1, self.axes] - a0))
        return out[0], out[1]

    def scalar(self, t_s: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """The first vehicle's reference at ``t_s`` (the scalar path asks per look-ahead): :meth:`__call__`'s
        arithmetic on plain floats, as a numpy call per step costs more than the step's controllers."""
        if self._rows is None:
            kind = int(self.kind[0, 0])
            self._rows = (self.ref[kind].tolist(), self.vref[kind].tolist())
        f = min(max(round(t_s / self.dt, 9), 0.0), float(self.last))
        k0 = math.floor(f)
        k1 = min(k0 + 1, self.last)
        w = f - k0
        ref, vref = self._rows
        r0, r1, v0, v1 = ref[k0], ref[k1], vref[k0], vref[k1]
        return ((r0[0] + w * (r1[0] - r0[0]), r0[1] + w * (r1[1] - r0[1]), r0[2] + w * (r1[2] - r0[2])),
                (v0[0] + w * (v1[0] - v0[0]), v0[1] + w * (v1[1] - v0[1]), v0[2] + w * (v1[2] - v0[2])))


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
