"""The study's configuration (``configs/study.toml``) and the controller parameters it flies, from TOML.

One dataclass per table, loaded through ``esaf2c_offboard.tomlconfig``: errors name the key path
(``tune.ranges.pid.kp``). Defaults are the paper's values where it gives them; the references are
the app's mission (Case 1's hover points, ``esaf2c_offboard.mission.config.CASE1_POINTS``, and its sine).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from esaf2c_offboard.config import AppConfig, load_config
from esaf2c_offboard.control import AXES, NAMES, controller_config
from esaf2c_offboard.control.path import PathSettings
from esaf2c_offboard.mission.config import CASE1_POINTS, MissionConfig
from esaf2c_offboard.tomlconfig import ConfigError, LowLimits, build, option, read_toml, validate

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "study.toml"

#: how the paper's tables name our controllers, in its column order: the study's order everywhere
PAPER_NAMES = {"pid": "PID", "t1fsmc": "T1-FSMC", "it2fsmc": "IT2-FSMC", "esaf2c": "ESAF2C"}
#: the controllers (``esaf2c_offboard.control.NAMES``) in the paper's order
CONTROLLERS = tuple(sorted(NAMES, key=list(PAPER_NAMES).index))


_POS: LowLimits = {"lo": 0.0, "lo_open": True}
#: the references a case can fly: Case 1's step, its sine, and the tracking case's figure-8
REFERENCE_KINDS = ("step", "sine", "figure8")
_TAKEOFF, _ALT_STEP = CASE1_POINTS
_MISSION = MissionConfig()


@dataclass(frozen=True)
class Timing:
    """Run length, control period and the split of the transient from the learned steady state (s)."""

    duration_s: float = option(30.0, doc="paper Sec. VI-D: simulation time", **_POS)
    dt_s: float = option(0.01, doc="paper Sec. VI-D: sampling time Ts", **_POS)
    split_s: float = option(10.0, doc="ours: transient = [0, split_s)", **_POS)

    def __post_init__(self) -> None:
        validate(self)
        if self.dt_s >= self.duration_s or self.split_s >= self.duration_s:
            raise ValueError("dt_s and split_s must be shorter than duration_s")

    @property
    def n_steps(self) -> int:
        """Control steps in one run."""
        return round(self.duration_s / self.dt_s)


@dataclass(frozen=True)
class StepReference:
    """Case 1 step (paper Sec. VI-A), the app's default hover mission: x, y (m, NED) and altitude (m, up),
    then the altitude step at a time (s)."""

    target_m: tuple[float, float, float] = option((_TAKEOFF.x_m, _TAKEOFF.y_m, _TAKEOFF.alt_m))
    alt_step_m: float = option(_ALT_STEP.alt_m)
    alt_step_time_s: float = option(_TAKEOFF.hold_s, 0.0)


@dataclass(frozen=True)
class SineReference:
    """Sine reference (paper Fig. 8 gives no numbers), the app's default sine mission: amplitudes x, y,
    altitude (m), the altitude it oscillates about (m, up), period (s)."""

    amplitude_m: tuple[float, float, float] = option(_MISSION.sine_amplitude_m)
    alt_offset_m: float = option(_MISSION.sine_center_m[2])
    period_s: float = option(_MISSION.sine_period_s, **_POS)


@dataclass(frozen=True)
class Figure8Reference:
    """The tracking case's figure-8, the app's ``mission.kind = "figure8"`` (``shape_samples``): extent north,
    east (m), one lap (s), laps, the smoothstep ramp from rest and back (s) and the altitude (m, up).

    Decision: 2 laps, not the app's 3, so that laps x period + ramp = 30 s fits the study's one run length
    (every case of a batch shares it) and the RMSE covers the whole trajectory; size, lap and ramp are the app's.
    """

    size_m: tuple[float, float] = option(tuple(_MISSION.shape_size_m), 0.0, lo_open=True)
    period_s: float = option(_MISSION.shape_period_s, **_POS)
    laps: int = option(2, 1)
    ramp_s: float = option(_MISSION.shape_ramp_s, 0.0)
    alt_m: float = option(_MISSION.shape_alt_m, **_POS)

    def __post_init__(self) -> None:
        validate(self)
        if self.ramp_s > self.laps * self.period_s:
            raise ValueError(f"ramp_s {self.ramp_s:g} s is longer than the laps ({self.laps} x {self.period_s:g} s)")

    @property
    def duration_s(self) -> float:
        """The trajectory's length: laps x period + ramp (s)."""
        return self.laps * self.period_s + self.ramp_s


@dataclass(frozen=True)
class References:
    """The ``[reference]`` tables."""

    step: StepReference = option(default_factory=StepReference)
    sine: SineReference = option(default_factory=SineReference)
    figure8: Figure8Reference = option(default_factory=Figure8Reference)


@dataclass(frozen=True)
class CaseSpec:
    """One scenario: which reference, whether wind blows, the position-noise powers (m^2 s) it holds.

    ``name`` is its key in ``[cases]`` (:class:`StudyConfig` sets it). The step and the sine start landed
    at the origin; the figure-8 in hover at its first point (``sim_bridge.study.references.start_ned_m``).
    """

    name: str = option("")
    reference: str = option("step", choices=REFERENCE_KINDS)
    wind: bool = option(False)
    noise_powers: tuple[float, ...] = option((), **_POS)

    def seed_noise_powers(self, n: int) -> tuple[float, ...]:
        """The noise power (m^2 s) of each of ``n`` seeds, the case's powers round-robin; () without noise."""
        return tuple(self.noise_powers[i % len(self.noise_powers)] for i in range(n)) if self.noise_powers else ()


@dataclass(frozen=True)
class Seeds:
    """Evaluation seeds ``eval_first ..`` (at most ``eval_max``) and the tuner's training seeds, kept apart."""

    eval_first: int = option(0, 0)
    eval_max: int = option(10000, 1)
    train_first: int = option(100000, 0)
    train_count: int = option(6, 1)

    def __post_init__(self) -> None:
        validate(self)
        tf, tc, ef, em = self.train_first, self.train_count, self.eval_first, self.eval_max
        if tf < ef + em and ef < tf + tc:
            raise ValueError(f"training seeds {tf}..{tf + tc - 1} overlap evaluation seeds {ef}..{ef + em - 1}")

    def evaluation(self, n: int) -> list[int]:
        """The ``n`` evaluation seeds."""
        if not 1 <= n <= self.eval_max:
            raise ValueError(f"seeds must be in 1..{self.eval_max}, got {n}")
        return list(range(self.eval_first, self.eval_first + n))

    def training(self) -> list[int]:
        """The tuner's training seeds."""
        return list(range(self.train_first, self.train_first + self.train_count))


@dataclass(frozen=True)
class Perturbation:
    """A change of the plant's ``VehicleParams``: fields to multiply, to add to, and to set; and of its link:
    the share of setpoints lost on the way (each vehicle draws its losses from its own seed).

    ``name`` is its key in ``[perturbations]`` (:class:`StudyConfig` sets it).
    """

    name: str = option("")
    scale: dict[str, float] = option({})
    add: dict[str, float] = option({})
    set: dict[str, Any] = option({})
    setpoint_loss: float = option(0.0, 0.0, 1.0, hi_open=True,
                                  doc="share of the setpoints that never reach the vehicle (it keeps the last one)")

    def __post_init__(self) -> None:
        validate(self)
        object.__setattr__(self, "set", {k: tuple(v) if isinstance(v, list) else v for k, v in self.set.items()})

    def apply(self, params: Any) -> Any:
        """Return ``params`` with this perturbation applied (a new frozen dataclass).

        A changed ``mass_kg`` leaves the autopilot's thrust feed-forward (``ff_mass_kg``) at the
        nominal mass, as ``load_vehicle_params`` does: the autopilot is not told about the payload.
        """
        changes: dict[str, Any] = {}
        if "mass_kg" in {*self.scale, *self.add, *self.set} and getattr(params, "ff_mass_kg", 0.0) is None:
            changes["ff_mass_kg"] = params.mass_kg
        for key, factor in self.scale.items():
            changes[key] = self._field(params, key) * factor
        for key, delta in self.add.items():
            changes[key] = self._field(params, key) + delta
        for key, value in self.set.items():
            self._field(params, key)
            changes[key] = value
        return replace(params, **changes)

    def _field(self, params: Any, key: str) -> Any:
        if not hasattr(params, key):
            raise ValueError(f"perturbation {self.name!r}: VehicleParams has no field {key!r}")
        return getattr(params, key)


#: ``slow_loop``: ArduCopter's GUIDED velocity path (V4.7.0-dev SITL, 2 m/s wind). ``esaf2c-study identify`` on the
#: app's log of the default mission there gave tau 0.65 / 0.68 / 0.90 s and dead time 0.30 / 0.33 / 0.26 s
#: (x / y / z); ``tune --vehicle-id`` maps the horizontal mean (tau 0.665 s, dead time 0.315 s) onto this plant as
#: the velocity-loop scale 0.439 and a command latency of 0.177 s (``sim_bridge.study.vehicle_id``; the plant's
#: own fit is then tau 0.672 s, dead time 0.314 s). Rounded to 0.44 and 0.18 s: a plant like that vehicle, not
#: a fit of one flight. z takes the same scale (the plant has one for both loops).
SLOW_LOOP = {"vel_loop_speed_scale": 0.44, "cmd_latency_s": 0.18}

#: ``no_integral``: a velocity loop without integral action against linear drag, a = -k_v (v - v_cmd) - c_d v / m,
#: as RotorPy's ``cmd_vel`` (and guided modes that fly a velocity P loop). RotorPy's Crazyflie holds 0.976 / 0.982
#: (x, y / z) of a velocity step: k_v = 10 1/s against rotor drag of 0.244 / 0.180 1/s at hover (c_d / m = 4 omega
#: k_d / m). The plant keeps its own velocity P gains (3.5 / 4.0 1/s), drops the integrators and the quadratic drag,
#: and takes the linear drag (N s/m, on its 0.429 kg) that gives the same ratio c_d / (m k_v), so the same share of a
#: step (0.976: 0.4881 m/s of 0.5, as RotorPy's) and of the wind is left to the position controller.
NO_INTEGRAL = {"vel_ki_xy_ps2": 0.0, "vel_ki_z_ps2": 0.0, "drag_lin_nspm": (0.0367, 0.0367, 0.0309),
               "drag_quad_ns2pm2": (0.0, 0.0, 0.0)}

#: ``fast_loop``: a Crazyflie-like fast velocity loop with a small dead time. RotorPy's Crazyflie in ``cmd_vel``
#: fits (``fit_fopdt``, random velocity steps) tau 0.18 / 0.15 s, dead time 0.09 / 0.03 s (x, y / z), with 26 %
#: overshoot on x and y; this plant's loops twice as fast (velocity loop, attitude P 12 1/s, rate P 50 1/s, 15 ms
#: motors) fit tau 0.16 / 0.17 s, dead time 0.07 / 0.02 s, 13 % overshoot. The integrators stay (a PX4-like PI).
FAST_LOOP = {"vel_loop_speed_scale": 2.0, "att_kp_rp_ps": 12.0, "rate_kp_rp_ps": 50.0, "motor_tau_s": 0.015}

#: ``guided``: ArduCopter GUIDED's shaping of a velocity setpoint (``sim_bridge.autopilot.shaping``) at ArduPilot's
#: defaults: WPNAV_ACCEL 2.5 m/s^2 and PSC_JERK_XY 5 m/s^3 horizontally, WPNAV_ACCEL_Z 1 m/s^2 and PSC_JERK_Z 5 m/s^3
#: vertically, in front of the nominal loop. Decision: no slower loop and no extra latency behind it: the shaping
#: alone makes the response ArduCopter's (fit tau 0.73 / 0.69 s, dead time 0.38 s on x / y against the SITL's
#: 0.65 / 0.68 s and 0.30 / 0.33 s, ``SLOW_LOOP``), while the shaping in front of ``slow_loop`` fits tau 2 s.
GUIDED = {"sp_accel_xy_mps2": 2.5, "sp_jerk_xy_mps3": 5.0, "sp_accel_z_mps2": 1.0, "sp_jerk_z_mps3": 5.0}


def _default_perturbations() -> dict[str, Perturbation]:
    """The plants of the robustness study (paper, Sec. I: "mechanical wear, rotor damage, battery drain")."""
    return {
        "mass": Perturbation("mass", scale={"mass_kg": 1.15}),
        "rotor": Perturbation("rotor", set={"rotor_thrust_scale": (0.9, 1.0, 1.0, 1.0)}),
        "battery": Perturbation("battery", add={"battery_sag_per_s": 0.005}),
        "vel_loop": Perturbation("vel_loop", scale={"vel_loop_speed_scale": 0.5}),
        "latency": Perturbation("latency", add={"cmd_latency_s": 0.05}),
        "latency100": Perturbation("latency100", add={"cmd_latency_s": 0.1}),
        "lossy": Perturbation("lossy", setpoint_loss=0.2),
        "slow_loop": Perturbation("slow_loop", set=dict(SLOW_LOOP)),
        "no_integral": Perturbation("no_integral", set=dict(NO_INTEGRAL)),
        "fast_loop": Perturbation("fast_loop", set=dict(FAST_LOOP)),
        "guided": Perturbation("guided", set=dict(GUIDED)),
    }


@dataclass(frozen=True)
class LoopSpec:
    """The app's loop, which the study flies between a position and the setpoint (``[loop]``): one loop.

    Every control step goes through the app's own control path (``esaf2c_offboard.control.path``:
    delay compensation, e and edot, the controller, slew and velocity limits) with the settings of
    an app config (``app_config``, empty = the app's defaults, ``app_set`` its ``--set`` overrides).
    ``latency_s`` is the loop's own latency that the plant's command latency does not hold: the
    position travelling to the app and its setpoint back, one control period on the SITL. The app
    steps on every position (its vehicle clock), so positions come at the control rate here too.
    """

    app_config: str = option("", doc="an app config TOML whose [loop] and [vehicle] limits are flown; empty = defaults")
    app_set: tuple[str, ...] = option((), doc="overrides of that config, as esaf2c-offboard --set KEY=VALUE")
    latency_s: float = option(0.01, 0.0, 1.0, doc="the app loop's latency on top of the plant's command latency, s")

    def app(self) -> AppConfig:
        """The app config the study flies."""
        return load_config(self.app_config or None, self.app_set)

    def path_settings(self, dt_s: float) -> PathSettings:
        """The control path's settings at the study's control period ``dt_s`` (the app's rate must match it)."""
        app = self.app()
        if abs(app.loop.rate_hz * dt_s - 1.0) > 1e-9:
            raise ConfigError(f"loop.app_config: loop.rate_hz = {app.loop.rate_hz:g} Hz is not the study's "
                              f"1 / timing.dt_s = {1.0 / dt_s:g} Hz")
        return app.loop.path_settings(app.vehicle.velocity_limits(), app.vehicle.max_accel_mps2)


@dataclass(frozen=True)
class TuneRange:
    """Search range of one controller parameter; ``log`` searches in log scale."""

    low: float = option()
    high: float = option()
    log: bool = option(False)

    def __post_init__(self) -> None:
        validate(self)
        if not self.low < self.high or (self.log and self.low <= 0.0):
            raise ValueError(f"need low < high (low > 0 in log scale), got {self.low}, {self.high}")


def _default_ranges() -> dict[str, dict[str, TuneRange]]:
    """The tuner's search ranges (ours; wide on purpose, see ``configs/study.toml``)."""
    delta, lam, beta = TuneRange(0.1, 30.0, True), TuneRange(0.05, 200.0, True), TuneRange(0.001, 5.0, True)
    plateau = TuneRange(0.0, 4.0)
    smooth = {"delta": delta, "lam": lam, "kappa": TuneRange(0.001, 5.0, True), "iota": TuneRange(0.01, 2.0, True),
              "beta": beta, "deadzone": TuneRange(0.001, 0.5, True), "set_plateau": plateau}
    return {
        "pid": {"kp": TuneRange(0.1, 50.0, True), "ki": TuneRange(1e-5, 10.0, True), "kd": TuneRange(0.001, 5.0, True),
                "i_max": TuneRange(0.01, 1.0, True), "tau_d": TuneRange(0.001, 0.5, True)},
        "esaf2c": {**smooth, "set_lower_plateau": plateau},
        "it2fsmc": {"delta": delta, "lam": lam, "beta": beta, "set_plateau": plateau, "set_lower_plateau": plateau},
        "t1fsmc": dict(smooth),
    }


@dataclass(frozen=True)
class TuneSettings:
    """The tuner's settings (see ``configs/study.toml``)."""

    case: str = option("disturbance", doc="the case the tuner flies by default")
    budget: int = option(96, 2, doc="parameter sets tried per axis and stage by default (tune --budget)")
    search_seed: int = option(7, doc="seed of the CMA-ES search (stage z's; + 100 for stage xy, + the axis's index)")
    population: int = option(16, 4, doc="sets per CMA-ES generation (at least 4: it recombines the best half)")
    sigma0: float = option(0.2, 0.0, 1.0, lo_open=True, doc="CMA-ES's initial step, in unit-cube units of the ranges")
    bound_margin: float = option(0.01, **_POS)
    tv_weight_s: float = option(0.01, 0.0, doc="cost weight of the steady command variation per second, s")
    limit_weight_m: float = option(0.15, 0.0, doc="cost weight of the run's share at the command limit, m")
    steady_weight: float = option(0.0, 0.0, doc="cost weight of the steady window's RMSE (0: the study's cost; "
                                               "tune --vehicle-id uses 1 when 0)")
    calm_weight: float = option(1.0, 0.0, doc="cost weight of the calm-air terms on the first plant "
                                            "(its steady RMSE, command variation and share at the limit)")
    calm_case: str = option("nominal", doc="the calm-air case those terms fly (a step without wind)")
    plants: tuple[str, ...] = option(("nominal", "latency", "latency100", "vel_loop", "mass", "lossy", "slow_loop",
                                      "no_integral", "fast_loop", "guided"), min_len=1,
                                     doc="the plants every parameter set is scored on")
    ranges: dict[str, dict[str, TuneRange]] = option(default_factory=_default_ranges)


@dataclass(frozen=True)
class StudyConfig:
    """Everything ``run`` and ``tune`` need, one field per table of ``study.toml``."""

    timing: Timing = option(default_factory=Timing)
    reference: References = option(default_factory=References)
    cases: dict[str, CaseSpec] = option(default_factory=lambda: {
        "nominal": CaseSpec("nominal", "step", False, ()),
        "sine": CaseSpec("sine", "sine", False, ()),
        "disturbance": CaseSpec("disturbance", "step", True, ()),
        "noise": CaseSpec("noise", "step", True, (1e-6, 1e-5, 1e-4)),
        "tracking": CaseSpec("tracking", "figure8", True, ()),
    })
    seeds: Seeds = option(default_factory=Seeds)
    loop: LoopSpec = option(default_factory=LoopSpec)
    perturbations: dict[str, Perturbation] = option(default_factory=_default_perturbations)
    tune: TuneSettings = option(default_factory=TuneSettings)

    def __post_init__(self) -> None:
        validate(self)
        object.__setattr__(self, "cases", {k: replace(c, name=k) for k, c in self.cases.items()})
        object.__setattr__(self, "perturbations", {k: replace(p, name=k) for k, p in self.perturbations.items()})
        if self.tune.case not in self.cases:
            raise ConfigError(f"tune.case: {self.tune.case!r} is not one of the cases {', '.join(self.cases)}")
        for i, p in enumerate(self.tune.plants):
            if p != "nominal" and p not in self.perturbations:
                raise ConfigError(f"tune.plants[{i}]: {p!r} is neither nominal nor one of the perturbations "
                                  f"{', '.join(self.perturbations)}")

    def case(self, name: str) -> CaseSpec:
        """The case called ``name``; ValueError listing the known ones otherwise."""
        if name not in self.cases:
            raise ValueError(f"unknown case {name!r}; known: {', '.join(self.cases)}")
        return self.cases[name]


def load_study_config(path: str | Path | None = None) -> StudyConfig:
    """Load ``study.toml`` (default: the repository's ``configs/study.toml``, else the built-in defaults)."""
    p = Path(path) if path is not None else DEFAULT_CONFIG
    if path is None and not p.exists():
        return StudyConfig()
    return build(StudyConfig, read_toml(p, "study config"))


def load_controller_params(path: str | Path | None) -> dict[str, dict[str, dict[str, Any]]]:
    """Per-controller, per-axis parameter overrides from a TOML file (``[name.axis]`` tables), or ``{}``.

    This is the shape ``esaf2c-study tune`` writes; unknown controllers, axes or parameters raise ValueError.
    """
    if path is None:
        return {}
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for name, per_axis in read_toml(path, "controller parameters").items():
        if name not in CONTROLLERS:
            raise ConfigError(f"{path}: unknown controller table [{name}]; known: {', '.join(CONTROLLERS)}")
        if not isinstance(per_axis, Mapping):
            raise ConfigError(f"{path}: [{name}] must hold [{name}.x], [{name}.y], [{name}.z] tables")
        out[name] = {}
        for axis, table in per_axis.items():
            if axis not in AXES or not isinstance(table, Mapping):
                raise ConfigError(f"{path}: [{name}.{axis}] is not an axis table ({', '.join(AXES)})")
            try:
                controller_config(name, axis, **table)  # validates names and values now, not mid-run
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"{path}: [{name}.{axis}] {exc}") from None
            out[name][axis] = dict(table)
    return out
