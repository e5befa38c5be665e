"""The offline study (``esaf2c-study run``): the paper's Section VI cases, Monte Carlo, statistics, report.

One control step (Ts = 0.01 s): measured position (noisy in Case 3) and true velocity ->
``e = p_d - p``, ``edot = v_d - v`` per axis (NED, m and m/s) -> ``u = controller.update(e, edot, Ts)``
-> ``plant.step(u)`` (velocity set-point, NED, m/s). The vehicle starts landed at the origin, as the
paper's take-off; altitude is ``-z``. Every controller learns from zero in every run. The Monte-Carlo
path (:func:`simulate`) flies every case, plant, controller and seed in lockstep in one
:class:`~sim_bridge.autopilot.plant.QuadrotorBatch` (wind switched per vehicle), each controller type is one batched
controller per axis; the scalar path (:func:`simulate_scalar`) is the one the SITL uses, and the two
agree to 1e-9. Tracking metrics use the true position (the noise is a sensor error, not a tracking
error). Every metric is smaller-is-better.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import logging
import math
import sys
import time
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from esaf2c_offboard import metrics
from esaf2c_offboard.control import controller_config, make_batch_controller, make_controller
from sim_bridge.autopilot.plant import Quadrotor, QuadrotorBatch
from sim_bridge.world.environment import EnvironmentConfig, load_environment
from sim_bridge.world.params import load_vehicle_params

log = logging.getLogger(__name__)

AXES = ("x", "y", "z")
CONTROLLERS = ("pid", "t1fsmc", "it2fsmc", "esaf2c")
#: how the paper's tables name our controllers
PAPER_NAMES = {"pid": "PID", "t1fsmc": "T1-FSMC", "it2fsmc": "IT2-FSMC", "esaf2c": "ESAF2C"}
DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "study.toml"


# --------------------------------------------------------------------------- configuration

@dataclass(frozen=True)
class StepReference:
    """Case 1 step (paper Sec. VI-A): x, y in m (NED) and altitude in m (up), altitude step at a time."""

    target_m: tuple[float, float, float] = (0.7, 0.8, 1.0)
    alt_step_m: float = 1.2
    alt_step_time_s: float = 5.0


@dataclass(frozen=True)
class SineReference:
    """Sine reference (paper Fig. 8 gives no numbers; ours): amplitudes x, y, altitude in m, period in s."""

    amplitude_m: tuple[float, float, float] = (0.7, 0.8, 0.2)
    alt_offset_m: float = 1.0
    period_s: float = 10.0


@dataclass(frozen=True)
class CaseSpec:
    """One scenario: which reference, whether wind blows, the position-noise powers (m^2 s) it holds."""

    name: str
    reference: str = "step"
    wind: bool = False
    noise_powers: tuple[float, ...] = ()


@dataclass(frozen=True)
class Perturbation:
    """A change of the plant's ``VehicleParams``: fields to multiply, to add to, and to set."""

    name: str
    scale: Mapping[str, float] = field(default_factory=dict)
    add: Mapping[str, float] = field(default_factory=dict)
    set: Mapping[str, Any] = field(default_factory=dict)

    def apply(self, params: Any) -> Any:
        """Return ``params`` with this perturbation applied (a new frozen dataclass).

        A changed ``mass_kg`` leaves the autopilot's thrust feed-forward (``ff_mass_kg``) at the
        nominal mass, as ``load_vehicle_params`` does: the autopilot is not told about the payload.
        """
        changes: dict[str, Any] = {}
        if "mass_kg" in {*self.scale, *self.add, *self.set} and getattr(params, "ff_mass_kg", 0.0) is None:
            changes["ff_mass_kg"] = params.mass_kg
        for key, factor in self.scale.items():
            changes[key] = _field(params, key, self.name) * factor
        for key, delta in self.add.items():
            changes[key] = _field(params, key, self.name) + delta
        for key, value in self.set.items():
            _field(params, key, self.name)
            changes[key] = tuple(value) if isinstance(value, list) else value
        return dataclasses.replace(params, **changes)


def _field(params: Any, key: str, where: str) -> Any:
    if not hasattr(params, key):
        raise ValueError(f"perturbation {where!r}: VehicleParams has no field {key!r}")
    return getattr(params, key)


@dataclass(frozen=True)
class TuneRange:
    """Search range of one controller parameter; ``log`` searches in log scale."""

    low: float
    high: float
    log: bool = False


def _default_perturbations() -> dict[str, Perturbation]:
    """The plants of the robustness study (paper, Sec. I: "mechanical wear, rotor damage, battery drain")."""
    return {
        "mass": Perturbation("mass", scale={"mass_kg": 1.15}),
        "rotor": Perturbation("rotor", set={"rotor_thrust_scale": (0.9, 1.0, 1.0, 1.0)}),
        "battery": Perturbation("battery", add={"battery_sag_per_s": 0.005}),
        "vel_loop": Perturbation("vel_loop", scale={"vel_loop_speed_scale": 0.5}),
        "latency": Perturbation("latency", add={"cmd_latency_s": 0.05}),
    }


def _default_ranges() -> dict[str, dict[str, TuneRange]]:
    """The tuner's search ranges (ours; wide on purpose, see ``configs/study.toml``)."""
    delta, lam, beta = TuneRange(0.1, 30.0, True), TuneRange(0.05, 200.0, True), TuneRange(0.001, 5.0, True)
    plateau = TuneRange(0.0, 4.0)
    smooth = {"delta": delta, "lam": lam, "kappa": TuneRange(0.001, 5.0, True), "iota": TuneRange(0.01, 2.0, True),
              "beta": beta, "deadzone": TuneRange(0.001, 0.5, True), "set_plateau": plateau}
    return {
        "pid": {"kp": TuneRange(0.1, 50.0, True), "ki": TuneRange(1e-5, 10.0, True), "kd": TuneRange(0.001, 5.0, True),
                "i_max": TuneRange(0.01, 1.0, True), "tau_d": TuneRange(0.001, 0.5, True)},
        "esaf2c": dict(smooth),
        "it2fsmc": {"delta": delta, "lam": lam, "beta": beta, "set_plateau": plateau},
        "t1fsmc": dict(smooth),
    }


@dataclass(frozen=True)
class TuneSettings:
    """The tuner's settings (see ``configs/study.toml``)."""

    case: str = "disturbance"
    search_seed: int = 7
    local_fraction: float = 0.5
    local_width: float = 0.15
    bound_margin: float = 0.01
    tv_weight_s: float = 0.001
    ranges: Mapping[str, Mapping[str, TuneRange]] = field(default_factory=_default_ranges)


@dataclass(frozen=True)
class StudyConfig:
    """Everything ``run`` and ``tune`` need; defaults are the paper's values where it gives them."""

    duration_s: float = 30.0
    dt_s: float = 0.01
    split_s: float = 10.0
    step: StepReference = StepReference()
    sine: SineReference = SineReference()
    cases: Mapping[str, CaseSpec] = field(default_factory=lambda: {
        "nominal": CaseSpec("nominal", "step", False, ()),
        "sine": CaseSpec("sine", "sine", False, ()),
        "disturbance": CaseSpec("disturbance", "step", True, ()),
        "noise": CaseSpec("noise", "step", True, (1e-6, 1e-5, 1e-4)),
    })
    eval_first: int = 0
    eval_max: int = 10000
    train_first: int = 100000
    train_count: int = 6
    perturbations: Mapping[str, Perturbation] = field(default_factory=_default_perturbations)
    tune: TuneSettings = TuneSettings()

    @property
    def n_steps(self) -> int:
        """Control steps in one run."""
        return round(self.duration_s / self.dt_s)

    def eval_seeds(self, n: int) -> list[int]:
        """The ``n`` evaluation seeds, kept apart from the training seeds."""
        if not 1 <= n <= self.eval_max:
            raise ValueError(f"seeds must be in 1..{self.eval_max}, got {n}")
        return list(range(self.eval_first, self.eval_first + n))

    def train_seeds(self) -> list[int]:
        """The tuner's training seeds."""
        return list(range(self.train_first, self.train_first + self.train_count))

    def case(self, name: str) -> CaseSpec:
        """The case called ``name``; ValueError listing the known ones otherwise."""
        if name not in self.cases:
            raise ValueError(f"unknown case {name!r}; known: {', '.join(self.cases)}")
        return self.cases[name]


def _positive(value: Any, key: str) -> float:
    v = float(value)
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{key} must be a positive finite number, got {value!r}")
    return v


def _non_negative(value: Any, key: str) -> float:
    v = float(value)
    if not math.isfinite(v) or v < 0.0:
        raise ValueError(f"{key} must be a finite number >= 0, got {value!r}")
    return v


def _triple(value: Any, key: str) -> tuple[float, float, float]:
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise ValueError(f"{key} must be a list of 3 numbers, got {value!r}")
    out = tuple(float(v) for v in value)
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"{key} must be finite, got {value!r}")
    return out  # type: ignore[return-value]


def _check_keys(table: Mapping[str, Any], allowed: Sequence[str], where: str) -> None:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(allowed)}")


def study_config_from_mapping(doc: Mapping[str, Any]) -> StudyConfig:
    """Build a :class:`StudyConfig` from a parsed ``study.toml``; ValueError names the bad key path."""
    _check_keys(doc, ("timing", "reference", "cases", "seeds", "perturbations", "tune"), "study config")
    base = StudyConfig()
    timing = doc.get("timing", {})
    _check_keys(timing, ("duration_s", "dt_s", "split_s"), "timing")
    duration = _positive(timing.get("duration_s", base.duration_s), "timing.duration_s")
    dt = _positive(timing.get("dt_s", base.dt_s), "timing.dt_s")
    split = _positive(timing.get("split_s", base.split_s), "timing.split_s")
    if dt >= duration or split >= duration:
        raise ValueError("timing: dt_s and split_s must be shorter than duration_s")
    ref = doc.get("reference", {})
    _check_keys(ref, ("step", "sine"), "reference")
    st = ref.get("step", {})
    _check_keys(st, ("target_m", "alt_step_m", "alt_step_time_s"), "reference.step")
    step = StepReference(
        target_m=_triple(st.get("target_m", base.step.target_m), "reference.step.target_m"),
        alt_step_m=float(st.get("alt_step_m", base.step.alt_step_m)),
        alt_step_time_s=float(st.get("alt_step_time_s", base.step.alt_step_time_s)))
    si = ref.get("sine", {})
    _check_keys(si, ("amplitude_m", "alt_offset_m", "period_s"), "reference.sine")
    sine = SineReference(
        amplitude_m=_triple(si.get("amplitude_m", base.sine.amplitude_m), "reference.sine.amplitude_m"),
        alt_offset_m=float(si.get("alt_offset_m", base.sine.alt_offset_m)),
        period_s=_positive(si.get("period_s", base.sine.period_s), "reference.sine.period_s"))
    cases: dict[str, CaseSpec] = dict(base.cases)
    if "cases" in doc:
        cases = {}
        for name, c in doc["cases"].items():
            _check_keys(c, ("reference", "wind", "noise_powers"), f"cases.{name}")
            kind = c.get("reference", "step")
            if kind not in ("step", "sine"):
                raise ValueError(f"cases.{name}.reference must be 'step' or 'sine', got {kind!r}")
            powers = tuple(_positive(p, f"cases.{name}.noise_powers") for p in c.get("noise_powers", []))
            cases[name] = CaseSpec(name, kind, bool(c.get("wind", False)), powers)
    seeds = doc.get("seeds", {})
    _check_keys(seeds, ("eval_first", "eval_max", "train_first", "train_count"), "seeds")
    ef, em = int(seeds.get("eval_first", base.eval_first)), int(seeds.get("eval_max", base.eval_max))
    tf, tc = int(seeds.get("train_first", base.train_first)), int(seeds.get("train_count", base.train_count))
    if em < 1 or tc < 1 or ef < 0 or tf < 0:
        raise ValueError("seeds: eval_max and train_count must be >= 1, first seeds >= 0")
    if tf < ef + em and ef < tf + tc:
        raise ValueError(f"seeds: training seeds {tf}..{tf + tc - 1} overlap evaluation seeds {ef}..{ef + em - 1}")
    perts = dict(base.perturbations) if "perturbations" not in doc else {}
    for name, p in doc.get("perturbations", {}).items():
        _check_keys(p, ("scale", "add", "set"), f"perturbations.{name}")
        sets = {k: tuple(v) if isinstance(v, list) else v for k, v in p.get("set", {}).items()}
        perts[name] = Perturbation(name, dict(p.get("scale", {})), dict(p.get("add", {})), sets)
    tu = doc.get("tune", {})
    _check_keys(tu, ("case", "search_seed", "local_fraction", "local_width", "bound_margin", "tv_weight_s", "ranges"),
                "tune")
    ranges: dict[str, dict[str, TuneRange]] = dict(base.tune.ranges) if "ranges" not in tu else {}
    for ctrl, table in tu.get("ranges", {}).items():
        ranges[ctrl] = {}
        for pname, r in table.items():
            where = f"tune.ranges.{ctrl}.{pname}"
            _check_keys(r, ("low", "high", "log"), where)
            lo, hi, lg = float(r["low"]), float(r["high"]), bool(r.get("log", False))
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi) or (lg and lo <= 0.0):
                raise ValueError(f"{where}: need finite low < high (low > 0 in log scale), got {lo}, {hi}")
            ranges[ctrl][pname] = TuneRange(lo, hi, lg)
    lf = float(tu.get("local_fraction", base.tune.local_fraction))
    if not 0.0 <= lf < 1.0:
        raise ValueError(f"tune.local_fraction must be in [0, 1), got {lf}")
    tune = TuneSettings(
        case=str(tu.get("case", base.tune.case)), search_seed=int(tu.get("search_seed", base.tune.search_seed)),
        local_fraction=lf, local_width=_positive(tu.get("local_width", base.tune.local_width), "tune.local_width"),
        bound_margin=_positive(tu.get("bound_margin", base.tune.bound_margin), "tune.bound_margin"),
        tv_weight_s=_non_negative(tu.get("tv_weight_s", base.tune.tv_weight_s), "tune.tv_weight_s"),
        ranges=ranges)
    if tune.case not in cases:
        raise ValueError(f"tune.case {tune.case!r} is not one of the cases {', '.join(cases)}")
    return StudyConfig(duration_s=duration, dt_s=dt, split_s=split, step=step, sine=sine, cases=cases,
                       eval_first=ef, eval_max=em, train_first=tf, train_count=tc, perturbations=perts, tune=tune)


def load_study_config(path: str | Path | None = None) -> StudyConfig:
    """Load ``study.toml`` (default: the repository's ``configs/study.toml``, else the built-in defaults)."""
    p = Path(path) if path is not None else DEFAULT_CONFIG
    if path is None and not p.exists():
        return StudyConfig()
    try:
        doc = tomllib.loads(p.read_text())
    except OSError as exc:
        raise ValueError(f"cannot read study config {p}: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"study config {p} is not valid TOML: {exc}") from exc
    return study_config_from_mapping(doc)


#: the tuner's output (``esaf2c-study tune``, same budget for every controller): what ``run`` flies by default.
#: It is not the app's ``make_controller`` default: tuned on this zero-latency loop for step RMSE, its x axis
#: falls into a limit cycle behind the app's extra control step of latency and setpoint slew limit (settled
#: RMSE 0.05-0.12 m in the SITL against 0.01-0.03 m with the hand-picked defaults).
TUNED_PARAMS = Path(__file__).with_name("data") / "tuned.toml"


def load_controller_params(path: str | Path | None) -> dict[str, dict[str, dict[str, Any]]]:
    """Per-controller, per-axis parameter overrides from a TOML file (``[name.axis]`` tables), or ``{}``.

    This is the shape ``esaf2c-study tune`` writes; unknown controllers or axes raise ValueError.
    """
    if path is None:
        return {}
    try:
        doc = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"cannot load controller parameters {path}: {exc}") from exc
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for name, per_axis in doc.items():
        if name not in CONTROLLERS:
            raise ValueError(f"{path}: unknown controller table [{name}]; known: {', '.join(CONTROLLERS)}")
        if not isinstance(per_axis, dict):
            raise ValueError(f"{path}: [{name}] must hold [{name}.x], [{name}.y], [{name}.z] tables")
        out[name] = {}
        for axis, table in per_axis.items():
            if axis not in AXES or not isinstance(table, dict):
                raise ValueError(f"{path}: [{name}.{axis}] is not an axis table (x, y or z)")
            controller_config(name, axis, **table)  # validates names and values now, not mid-run
            out[name][axis] = dict(table)
    return out


# --------------------------------------------------------------------------- references

def reference_ned(cfg: StudyConfig, kind: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Time (s), reference position and its rate, NED (m, m/s), each sample k at ``t = k Ts``.

    The step's rate is zero (a step has no usable derivative; eq. (19) then uses ``edot = -v``).
    """
    t = np.arange(cfg.n_steps) * cfg.dt_s
    p = np.zeros((t.size, 3))
    v = np.zeros((t.size, 3))
    if kind == "step":
        x, y, alt = cfg.step.target_m
        p[:, 0], p[:, 1] = x, y
        p[:, 2] = np.where(t < cfg.step.alt_step_time_s - 1e-9, -alt, -cfg.step.alt_step_m)
    elif kind == "sine":
        w = 2.0 * math.pi / cfg.sine.period_s
        ax, ay, az = cfg.sine.amplitude_m
        s, c = np.sin(w * t), np.cos(w * t)
        p[:, 0], p[:, 1], p[:, 2] = ax * s, ay * s, -(cfg.sine.alt_offset_m + az * s)
        v[:, 0], v[:, 1], v[:, 2] = ax * w * c, ay * w * c, -az * w * c
    else:
        raise ValueError(f"unknown reference kind {kind!r} (step or sine)")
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


# --------------------------------------------------------------------------- plant and closed loop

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
    dt = cfg.dt_s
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
    dt = cfg.dt_s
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


# --------------------------------------------------------------------------- metrics and statistics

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
                 u: np.ndarray, u_max: float) -> dict[str, float | None]:
    """Every per-run metric of one axis: RMSE eq. (35) whole / transient / steady, t_r, t_s, effort ...

    ``ref`` and ``y`` are NED positions (m). For z the step metrics use altitude: rise time (10-90 %) of
    the take-off 0 -> 1.0 m before the altitude step, settling (2 % band) on the final 1.2 m measured
    from t = 0 with the band taken on the whole 1.2 m travel (the paper does not say; this keeps one
    band for the whole manoeuvre). x and y: the step from 0 at t = 0. ``t_at_limit``: time with the
    command at ``u_max`` (m/s). ``t_s_censored`` counts a run that never settles as the whole horizon.
    """
    split = round(cfg.split_s / cfg.dt_s)
    out: dict[str, float | None] = {
        "rmse": metrics.rmse(ref, y),
        "rmse_transient": metrics.rmse(ref[:split], y[:split]),
        "rmse_steady": metrics.rmse(ref[split:], y[split:]),
        "max_err": metrics.max_abs_error(ref, y),
        "max_err_steady": metrics.max_abs_error(ref[split:], y[split:]),
        "effort": metrics.control_effort(u, cfg.dt_s),
        "tv": metrics.total_variation(u),
        "t_at_limit": metrics.time_at_limit(u, u_max, cfg.dt_s, tol=1e-6),
    }
    if kind == "step":
        if axis < 2:
            target = cfg.step.target_m[axis]
            out["t_r"] = metrics.rise_time(t, y, 0.0, target)
            out["t_s"] = metrics.settling_time(t, y, 0.0, target, t_step_s=0.0)
        else:
            alt = -y
            before = t < cfg.step.alt_step_time_s - 1e-9
            out["t_r"] = metrics.rise_time(t[before], alt[before], 0.0, cfg.step.target_m[2])
            out["t_s"] = metrics.settling_time(t, alt, 0.0, cfg.step.alt_step_m, t_step_s=0.0)
        out["t_s_censored"] = out["t_s"] if out["t_s"] is not None else float(t[-1] - t[0] + cfg.dt_s)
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


# --------------------------------------------------------------------------- cases, all controllers

@dataclass
class CaseResult:
    """A case flown by several controllers on one plant: the report and the traces behind the figures."""

    report: dict[str, Any]
    traces: dict[str, Trace]
    noise_power: np.ndarray
    adaptation: dict[str, np.ndarray]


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


def run_study(cfg: StudyConfig, case_names: Sequence[str], controllers: Sequence[str], n_seeds: int,
              plants: Mapping[str, Any], env: EnvironmentConfig,
              overrides: Mapping[str, Mapping[str, Mapping[str, Any]]] | None = None, progress: bool = False,
              timing: bool = True, adaptation: bool = False) -> list[CaseResult]:
    """Fly every case x plant x controller on ``n_seeds`` evaluation seeds in one lockstep run.

    ``plants`` maps a plant name to its ``VehicleParams``. One :class:`CaseResult` per (case, plant),
    in that order; each report has per controller, axis and metric the seed statistics
    (:func:`aggregate`), the step-RMSE floor, the winners, the authority check and, in the noise case,
    the same per noise power. ``timing`` replays the first case's nominal (first) plant on the scalar
    path to measure each controller's compute time; ``adaptation`` records the consequent parameters.
    """
    overrides = overrides or {}
    for c in controllers:
        if c not in CONTROLLERS:
            raise ValueError(f"unknown controller {c!r}; known: {', '.join(CONTROLLERS)}")
    if not plants or not case_names or not controllers:
        raise ValueError("need at least one case, one plant and one controller")
    seeds = tuple(cfg.eval_seeds(n_seeds))
    cases = [cfg.case(c) for c in case_names]
    segments = []
    for case in cases:
        powers = tuple(case.noise_powers[i % len(case.noise_powers)] for i in range(n_seeds)) if case.noise_powers else ()
        for pname, params in plants.items():
            for c in controllers:
                segments.append(Segment(case, ControllerGroup(c, n_seeds, overrides.get(c, {})), seeds, params,
                                        pname, powers))
    traces = simulate(cfg, segments, env, record_first=timing or adaptation, progress=progress,
                      desc=f"{'+'.join(case_names)} x {len(plants)} plant(s)")
    compute: dict[str, Any] = {}
    results = []
    nc = len(controllers)
    for j in range(0, len(segments), nc):
        segs, trs = segments[j:j + nc], traces[j:j + nc]
        case, pname = segs[0].case, segs[0].plant
        report = _case_report(cfg, case, pname, segs, trs, overrides)
        adapt: dict[str, np.ndarray] = {}
        want_adapt = adaptation and pname == next(iter(plants))
        if (timing and not compute) or want_adapt:
            for s, tr in zip(segs, trs):
                rec = want_adapt and s.group.name != "pid"
                us, out, hist = replay_compute_us(s.group, tr.e[0], tr.edot[0], cfg.dt_s, record_params=rec)
                if timing and s.group.name not in compute:
                    compute[s.group.name] = {
                        "us_per_step_median": float(np.median(us)),
                        "us_per_axis_update_median": float(np.median(us) / 3),
                        "s_per_run_controller_only": float(us.sum() / 1e6),
                        "replay_matches_batch": bool(np.allclose(out, tr.u_ned_mps[:, 0], atol=1e-9, rtol=0.0)),
                        "measured_on": f"{case.name}/{pname}",
                    }
                if hist is not None:
                    adapt[s.group.name] = hist
        results.append(CaseResult(report, dict(zip(controllers, trs)), np.asarray(segs[0].noise_power), adapt))
    if timing:
        for r in results:
            r.report["compute"] = compute
    return results


def run_case(cfg: StudyConfig, case_name: str, controllers: Sequence[str], n_seeds: int, params: Any,
             env: EnvironmentConfig, overrides: Mapping[str, Mapping[str, Mapping[str, Any]]] | None = None,
             plant_name: str = "nominal", progress: bool = False, timing: bool = True,
             adaptation: bool = False) -> CaseResult:
    """One case on one plant: :func:`run_study` for a single (case, plant)."""
    return run_study(cfg, [case_name], controllers, n_seeds, {plant_name: params}, env, overrides,
                     progress=progress, timing=timing, adaptation=adaptation)[0]


def _case_report(cfg: StudyConfig, case: CaseSpec, plant_name: str, segs: Sequence[Segment], trs: Sequence[Trace],
                 overrides: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> dict[str, Any]:
    n_seeds = len(segs[0].seeds)
    params = segs[0].params
    limits = {s.group.name: [command_limits(s.group.name, a, overrides.get(s.group.name, {}).get(a, {}), params)
                             for a in AXES] for s in segs}
    per_run = {s.group.name: _per_run_metrics(cfg, case, tr, [lim[0] for lim in limits[s.group.name]])
               for s, tr in zip(segs, trs)}
    report: dict[str, Any] = {
        "case": case.name, "seeds": n_seeds, "plant": plant_name,
        "reference": case.reference, "wind": case.wind, "duration_s": cfg.duration_s, "dt_s": cfg.dt_s,
        "split_s": cfg.split_s, "eval_seeds": [segs[0].seeds[0], segs[0].seeds[-1]],
        "authority": authority(params, cfg.duration_s),
    }
    report["results"], report["winner"], report["winner_significant"] = _summarise(per_run, range(n_seeds))
    if case.reference == "step":
        floors = {}
        tr0 = trs[0]
        for i, a in enumerate(AXES):
            up = min(limits[c][i][1] for c in limits)
            down = min(limits[c][i][2] for c in limits)
            y = rate_limited_floor(tr0.t_s, tr0.ref_ned_m[:, i], 0.0, up, down)
            floors[a] = {"rmse_floor": metrics.rmse(tr0.ref_ned_m[:, i], y), "limit_up_mps": up, "limit_down_mps": down}
        report["rmse_floor"] = floors
        for c in report["results"]:
            for a in AXES:
                m = report["results"][c][a]["rmse"]["mean"]
                report["results"][c][a]["rmse_over_floor"] = m / floors[a]["rmse_floor"]
    if case.noise_powers:
        powers = np.asarray(segs[0].noise_power)
        report["noise_powers"] = list(case.noise_powers)
        report["by_noise_power"] = {}
        for p in case.noise_powers:
            idx = [i for i in range(n_seeds) if powers[i] == p]
            res, win, sig = _summarise(per_run, idx)
            report["by_noise_power"][f"{p:g}"] = {"seeds": len(idx), "results": res, "winner": win,
                                                  "winner_significant": sig}
    report["all_hover_failed"] = _all_failed(trs)
    return report


def _per_run_metrics(cfg: StudyConfig, case: CaseSpec, trace: Trace, u_max: Sequence[float]
                     ) -> list[dict[str, dict[str, float | None]]]:
    runs = []
    for v in range(trace.pos_ned_m.shape[1]):
        runs.append({a: axis_metrics(cfg, case.reference, i, trace.t_s, trace.ref_ned_m[:, i],
                                     trace.pos_ned_m[:, v, i], trace.u_ned_mps[:, v, i], u_max[i])
                     for i, a in enumerate(AXES)})
    return runs


def _summarise(per_run: Mapping[str, list[dict[str, dict[str, float | None]]]], idx: Sequence[int]
               ) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    idx = list(idx)
    results: dict[str, Any] = {}
    for c, runs in per_run.items():
        results[c] = {}
        for a in AXES:
            names = list(runs[0][a])
            results[c][a] = {m: aggregate([runs[i][a][m] for i in idx]) for m in names}
    winners, signif = pick_winners(results)
    return results, winners, signif


def _all_failed(traces: Sequence[Trace]) -> bool:
    """True when no controller holds the median vehicle within 0.3 m of the altitude reference over the last 5 s."""
    ok = []
    for tr in traces:
        tail = tr.t_s >= tr.t_s[-1] - 5.0
        err = np.abs(tr.ref_ned_m[tail, None, 2] - tr.pos_ned_m[tail, :, 2]).mean(axis=0)
        ok.append(bool(np.median(err) < 0.3))
    return not any(ok)


# --------------------------------------------------------------------------- paper tables and report

def paper_table2() -> dict[str, dict[str, dict[str, float]]]:
    """The paper's Table 2 (disturbance, step): axis -> metric (t_r, t_s, rmse) -> controller -> value."""
    text = resources.files("sim_bridge.data").joinpath("paper_table2_disturbance.csv").read_text()
    rows = [r for r in csv.reader(line for line in text.splitlines() if line and not line.startswith("#"))]
    cols = ["pid", "t1fsmc", "it2fsmc", "esaf2c"]
    out: dict[str, dict[str, dict[str, float]]] = {}
    for axis, metric, *vals, _unit in rows:
        out.setdefault(axis, {})[metric.lower()] = {c: float(v) for c, v in zip(cols, vals)}
    return out


def paper_table3() -> dict[str, float]:
    """The paper's Table 3: MATLAB seconds for one 30 s run, per controller."""
    text = resources.files("sim_bridge.data").joinpath("paper_table3_compute.csv").read_text()
    inv = {v: k for k, v in PAPER_NAMES.items()}
    out = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            name, sec = line.split(",")
            out[inv[name]] = float(sec)
    return out


def _fmt(stat: Mapping[str, Any], digits: int = 3) -> str:
    if stat.get("mean") is None:
        return "not settled"
    lo, hi = stat["ci95"]
    s = f"{stat['mean']:.{digits}f} [{lo:.{digits}f},{hi:.{digits}f}]"
    if stat.get("fraction", 1.0) < 1.0:
        s += f" ({100 * stat['fraction']:.0f}%)"
    return s


def format_table(report: Mapping[str, Any]) -> str:
    """The report as the paper's Table 2: rows axis x (t_r, t_s, RMSE), a column per controller.

    Each cell: our mean [95 % interval] (settled share when not all did); in the disturbance case
    the paper's value follows in braces. Then the extra metrics, the RMSE floor and the compute time.
    """
    res = report["results"]
    ctrls = list(res)
    paper = paper_table2() if report["case"] == "disturbance" and report.get("plant") == "nominal" else {}
    head = f"{'axis':<4} {'metric':<14}" + "".join(f" {PAPER_NAMES[c]:>38}" for c in ctrls)
    lines = [f"case {report['case']} (plant {report['plant']}, {report['seeds']} seeds): mean [95% CI]"
             + (" {paper Table 2}" if paper else ""), head, "-" * len(head)]
    rows = ["t_r", "t_s", "rmse"] if report["reference"] == "step" else ["rmse"]
    extra = ["rmse_transient", "rmse_steady", "max_err_steady", "effort", "tv", "t_at_limit"]
    for axis in AXES:
        for m in rows + extra:
            cells = []
            for c in ctrls:
                cell = _fmt(res[c][axis][m])
                if paper and m in paper.get(axis, {}):
                    cell += f" {{{paper[axis][m][c]:g}}}"
                cells.append(f" {cell:>38}")
            lines.append(f"{axis:<4} {m:<14}" + "".join(cells))
        if "rmse_floor" in report:
            fl = report["rmse_floor"][axis]
            ratios = "".join(f" {res[c][axis]['rmse_over_floor']:>38.3f}" for c in ctrls)
            lines.append(f"{axis:<4} {'rmse/floor':<14}{ratios}   (floor {fl['rmse_floor']:.4f} m at "
                         f"{fl['limit_up_mps']:g}/{fl['limit_down_mps']:g} m/s)")
        win = report["winner"][axis]
        lines.append(f"{axis:<4} winner: rmse {win.get('rmse')}"
                     + (f", t_r {win.get('t_r')}, t_s {win.get('t_s')}" if "t_r" in win else ""))
    if "compute" in report:
        t3 = paper_table3()
        lines.append("compute (scalar path, median): " + "; ".join(
            f"{PAPER_NAMES[c]} {v['us_per_axis_update_median']:.1f} us/axis, {v['s_per_run_controller_only']:.3f} s"
            f"/run {{paper {t3[c]:g} s MATLAB}}" for c, v in report["compute"].items()))
    au = report["authority"]
    if au["exceeded"]:
        lines.append(f"authority EXCEEDED: hover needs {100 * au['hover_thrust_fraction_end']:.0f}% of the weakest "
                     "rotor's thrust at the end: no controller can hover")
    if report.get("all_hover_failed"):
        lines.append("no controller held altitude within 0.3 m over the last 5 s")
    for p, sub in report.get("by_noise_power", {}).items():
        lines.append(f"noise power {p} m^2 s ({sub['seeds']} seeds): RMSE mean " + "; ".join(
            f"{axis} " + ", ".join(f"{PAPER_NAMES[c]} {_mean(sub['results'][c][axis]['rmse'])}" for c in ctrls)
            + f" -> {sub['winner'][axis]['rmse']}" for axis in AXES))
    return "\n".join(lines)


def robustness_summary(reports: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Per case, plant, controller and axis: mean RMSE (m), its ratio to the nominal plant's, command
    variation (m/s) and time at the command limit (s); plus the authority check per plant."""
    out: dict[str, Any] = {}
    nominal = {r["case"]: r for r in reports if r["plant"] == "nominal"}
    for r in reports:
        block = out.setdefault(r["case"], {}).setdefault(r["plant"], {})
        block["authority"] = r["authority"]
        block["all_hover_failed"] = r["all_hover_failed"]
        for c, per_axis in r["results"].items():
            block[c] = {}
            for a in AXES:
                m = per_axis[a]
                rm = m["rmse"]["mean"]
                ref = nominal.get(r["case"])
                base = ref["results"][c][a]["rmse"]["mean"] if ref is not None else None
                block[c][a] = {"rmse": rm, "rmse_vs_nominal": rm / base if base else None,
                               "tv": m["tv"]["mean"], "t_at_limit": m["t_at_limit"]["mean"]}
        block["winner"] = {a: r["winner"][a]["rmse"] for a in AXES}
    return out


def format_robustness(summary: Mapping[str, Any]) -> str:
    """The robustness summary as text: RMSE (m) per plant and controller, x / y / z, and the winners."""
    lines = []
    for case, plants in summary.items():
        ctrls = [c for c in next(iter(plants.values())) if c not in ("authority", "all_hover_failed", "winner")]
        lines.append(f"robustness, case {case}: mean RMSE x / y / z (m) [mean ratio to the nominal plant]; "
                     "winner x / y / z")
        lines.append(f"{'plant':<10}" + "".join(f" {PAPER_NAMES[c]:>28}" for c in ctrls) + "  winner")
        for pname, block in plants.items():
            cells = []
            for c in ctrls:
                v = block[c]
                ratios = [v[a]["rmse_vs_nominal"] for a in AXES if v[a]["rmse_vs_nominal"] is not None]
                tag = f"[{sum(ratios) / len(ratios):.2f}]" if ratios else "[n/a]"
                cells.append(f"{v['x']['rmse']:.3f}/{v['y']['rmse']:.3f}/{v['z']['rmse']:.3f} {tag}")
            flag = " AUTHORITY EXCEEDED" if block["authority"]["exceeded"] else ""
            flag += " (no controller holds altitude)" if block["all_hover_failed"] else ""
            w = block["winner"]
            lines.append(f"{pname:<10}" + "".join(f"{c:>29}" for c in cells) + f"  {w['x']}/{w['y']}/{w['z']}{flag}")
    return "\n".join(lines)


def _mean(stat: Mapping[str, Any]) -> str:
    return "n/a" if stat.get("mean") is None else f"{stat['mean']:.4f}"


def csv_rows(report: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The report as long-form rows: case, plant, noise power, axis, metric, controller, stats, paper value."""
    paper = paper_table2() if report["case"] == "disturbance" and report.get("plant") == "nominal" else {}
    rows = []
    blocks = [("", report["results"])] + [(p, s["results"]) for p, s in report.get("by_noise_power", {}).items()]
    for power, res in blocks:
        for c, per_axis in res.items():
            for axis, mets in per_axis.items():
                for m, s in mets.items():
                    if not isinstance(s, dict):
                        continue
                    ci = s["ci95"] or [None, None]
                    rows.append({"case": report["case"], "plant": report["plant"], "noise_power": power,
                                 "axis": axis, "metric": m, "controller": c, "n": s["n"],
                                 "fraction": s["fraction"], "mean": s["mean"], "std": s["std"],
                                 "ci95_low": ci[0], "ci95_high": ci[1],
                                 "paper": paper.get(axis, {}).get(m, {}).get(c, "")})
    return rows


def write_csv(reports: Sequence[Mapping[str, Any]], path: str | Path) -> None:
    """Write the long-form rows of every report to ``path``."""
    rows = [r for rep in reports for r in csv_rows(rep)]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]) if rows else ["case"])
    w.writeheader()
    w.writerows(rows)
    Path(path).write_text(buf.getvalue())


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _finite_or_none(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite_or_none(v) for v in obj]
    return obj


def to_json(report: Mapping[str, Any]) -> str:
    """The report as JSON (non-finite numbers become null)."""
    return json.dumps(_finite_or_none(report), indent=1, default=_json_default)


# --------------------------------------------------------------------------- CLI

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``esaf2c-study run``."""
    parser.add_argument("--case", default="disturbance", help="nominal, sine, disturbance or noise (or 'all')")
    parser.add_argument("--seeds", type=int, default=10, help="evaluation seeds per controller")
    parser.add_argument("--controllers", default=",".join(CONTROLLERS), help="comma list of controllers")
    parser.add_argument("--plant", default="nominal",
                        help="comma list: nominal and/or perturbations from the config, or 'all'")
    parser.add_argument("--config", default=None, help="study TOML (default configs/study.toml)")
    parser.add_argument("--params", default=str(TUNED_PARAMS),
                        help="controller parameters TOML ([name.axis] tables); default: the tuner's output "
                             "shipped as sim_bridge/data/tuned.toml")
    parser.add_argument("--vehicle", default=None, help="vehicle parameters TOML (default: the plant's)")
    parser.add_argument("--environment", default=None, help="environment TOML (default: the plant's)")
    parser.add_argument("--json", default=None, help="write the report JSON here")
    parser.add_argument("--csv", default=None, help="write the long-form table CSV here")
    parser.add_argument("--plots", default=None, help="write PNG figures into this directory")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    """Run ``esaf2c-study run``; exit code 2 on bad input."""
    try:
        cfg = load_study_config(args.config)
        cases = list(cfg.cases) if args.case == "all" else [c.strip() for c in args.case.split(",")]
        for c in cases:
            cfg.case(c)
        controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
        bad = [c for c in controllers if c not in CONTROLLERS]
        if bad or not controllers:
            raise ValueError(f"unknown controller(s) {', '.join(bad) or '(none)'}; known: {', '.join(CONTROLLERS)}")
        plants = ["nominal", *cfg.perturbations] if args.plant == "all" else [p.strip() for p in args.plant.split(",")]
        for p in plants:
            if p != "nominal" and p not in cfg.perturbations:
                raise ValueError(f"unknown plant {p!r}; known: nominal, {', '.join(cfg.perturbations)}")
        cfg.eval_seeds(args.seeds)
        overrides = load_controller_params(args.params)
        base = load_vehicle_params(args.vehicle)
        env = load_environment(args.environment)
        plant_params = {p: base if p == "nominal" else cfg.perturbations[p].apply(base) for p in plants}
    except ValueError as exc:
        print(f"esaf2c-study run: {exc}", file=sys.stderr)
        return 2
    results = run_study(cfg, cases, controllers, args.seeds, plant_params, env, overrides,
                        progress=not args.no_progress, adaptation=args.plots is not None)
    reports = [r.report for r in results]
    for rep in reports:
        print(format_table(rep))
        print()
    doc: dict[str, Any] = dict(reports[0])
    if len(reports) > 1:
        doc["runs"] = reports[1:]
    if len(plants) > 1:
        doc["robustness"] = robustness_summary(reports)
        print(format_robustness(doc["robustness"]))
    try:
        if args.json:
            Path(args.json).write_text(to_json(doc))
        if args.csv:
            write_csv(reports, args.csv)
        if args.plots:
            from sim_bridge import figures
            out = Path(args.plots)
            out.mkdir(parents=True, exist_ok=True)
            paths = [p for r in results for p in figures.case_figures(r, out)]
            if "robustness" in doc:
                paths += [figures.robustness_figure(doc["robustness"], c, out / f"{c}_robustness.png") for c in cases]
            for path in paths:
                log.info("wrote %s", path)
    except OSError as exc:
        print(f"esaf2c-study run: cannot write the output: {exc}", file=sys.stderr)
        return 2
    return 0

