"""Fair, robust tuning (``esaf2c-study tune``): the same seeded CMA-ES budget for every controller.

The budget K is the number of parameter sets tried per axis and stage. Each set flies the app's control path on
every training seed (kept apart from the evaluation seeds) of one case on every plant of ``tune.plants``
(default: nominal, +50 ms and +100 ms latency, a velocity loop half as fast, +15 % mass, a fifth of the
setpoints lost, ArduCopter's slow loop, a velocity loop without integral action against drag, a fast Crazyflie-
like loop, ArduCopter GUIDED's acceleration and jerk shaping; ``study.config``), and its cost on an axis is,
each term's mean over the seeds on the worst plant for that term,

    max RMSE (eq. 35, m) + ``tv_weight_s`` x max command variation per second in the steady window
                         + ``limit_weight_m`` x max share of the run the controller sits at u_max,

so a set that limit-cycles on any plant (a bang-bang command in steady state) never wins on its
RMSE elsewhere: robust is the worst case here, not the mean (a mean over the plants would dilute a
cycle on one of them by their number). Decision: the worst of each term, not the worst plant's sum,
because the plant with the largest RMSE (the slowest) is seldom the one that cycles, and a cycle on
another plant then cost nothing (T1-FSMC's y at budget 32 sat 2.7 s of 20 at the limit on the nominal
plant and won). And the share at the limit is the whole run's, not the steady window's: the take-off
and the step's approach at the limit count too, so a near bang-bang approach (ESAF2C's z at budget 32,
2.7 s at the limit for 3 mm of RMSE) pays for the margin it gives away (0.15 m per run: 5 mm a second).
To that it adds ``steady_weight`` (0 in the study) x the RMSE of the steady window on the first
plant (the nominal), averaged over the seeds: a demand on the vehicle as identified, not on the worst plant.
It serves ``tune --vehicle-id``, whose worst plant is the slow
and late corner of the identification's uncertainty, where no set holds within a few centimetres in
gusts (the slow SITL vehicle: 0.055-0.067 m for a tuned set with its own dead zone, 0.14 / 0.30 m/s
in x / y, or at 0.05 or 0.01 m/s, against 0.021-0.041 m on the nominal plant), so a steady term
inside the worst case could not tell the sets apart. And it adds ``calm_weight`` x the same three terms
flown in calm air (``calm_case``, the step without wind) on the first plant, with the steady window's RMSE
for the whole run's: the worst case flies gusts on perturbed plants, so without it a set that holds off
the target in calm air (a dead zone), swings in hover or chatters there is never seen (budget 32 found such
sets for ESAF2C's z, 3.9 cm off, and IT2-FSMC's y, 0.14 m swings). Decision: the calm step's steady RMSE,
not its whole run's, because a dead zone's offset is a few centimetres under the take-off's 0.2 m.
The search runs in two stages because the axes are not independent: a vehicle whose
altitude controller is poor takes off late, and that spoils its x and y errors. Stage z tunes the
altitude controller with x and y on the starting parameters; stage xy then tunes x and y (flown
together, scored separately) with z on the stage-z winner. Each stage searches every axis it tunes
with its own CMA-ES (:func:`cma_search`) in the unit cube of the ranges (log scale where configured),
started at the search's starting values with step ``sigma0``: K sets are ``ceil(K / population)``
generations of ``population`` sets (``tune.population``), the last one cut to what the budget leaves.
Each generation flies as Dask tasks (:mod:`.distribute`), each a batch of candidates x plants x seeds;
in stage xy the j-th set of x and of y fly together. The first generation's sets give the spread of RMSE
over parameter sets (how forgiving a controller is to tune, around its start: CMA-ES's first generation
is its start's Gaussian, not the whole ranges), and the best cost after each set in search order is the
tuning curve. Decision: CMA-ES from ``cmaes`` (CyberAgent's; numpy only, box bounds, ask / tell), not
pycma or Optuna: the smallest well-kept library that takes a batch per generation and a seed, so the
search is one loop over generations and gives the same sets given the seed whatever the scheduler.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import tomli_w

from esaf2c_offboard.control import AXES, CONFIGS, PIDConfig, controller_config
from sim_bridge.study.closed_loop import ControllerGroup, VehicleBlock, simulate
from sim_bridge.study.config import CONTROLLERS, StudyConfig, TuneRange
from sim_bridge.study.distribute import chunks, map_tasks, worker_count

log = logging.getLogger(__name__)


def to_unit(ranges: Mapping[str, TuneRange], values: Mapping[str, float]) -> np.ndarray:
    """Parameter values as a point of the unit cube (log scale where the range says so). Decision: a value outside
    its range counts as its nearest bound (the search's start from the built-in values has PID's ``tau_d`` = 0,
    unfiltered, below its log range's 1 ms, whose logarithm does not exist)."""
    out = []
    for name, r in ranges.items():
        v = min(max(float(values[name]), r.low), r.high)
        if r.log:
            out.append((math.log(v) - math.log(r.low)) / (math.log(r.high) - math.log(r.low)))
        else:
            out.append((v - r.low) / (r.high - r.low))
    return np.clip(np.array(out), 0.0, 1.0)


def from_unit(ranges: Mapping[str, TuneRange], point: np.ndarray) -> dict[str, float]:
    """A unit-cube point as parameter values inside the ranges."""
    out = {}
    for (name, r), x in zip(ranges.items(), np.clip(point, 0.0, 1.0)):
        if r.log:
            out[name] = float(math.exp(math.log(r.low) + x * (math.log(r.high) - math.log(r.low))))
        else:
            out[name] = float(r.low + x * (r.high - r.low))
    return out


def cma_search(starts: Mapping[str, np.ndarray], budget: int, population: int, sigma0: float, seed: int,
               cost: Callable[[list[dict[str, np.ndarray]]], np.ndarray], fly_start: bool = False
               ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Minimise ``cost`` over the unit cube with one CMA-ES per key of ``starts``, ``budget`` points each.

    ``starts`` maps a key (an axis) to its start in [0, 1]^d; ``sigma0`` is the initial step (cube units).
    The budget is ``ceil(budget / population)`` generations of ``population`` points, the last one cut to
    the budget's remainder and, nothing being asked after it, not told back. ``fly_start``: the first
    generation's first point is the start itself (told back like the sampled ones: CMA-ES takes injected
    points), so the search never returns a point that costs more than where it started.
    ``cost`` is called once a generation with its points (each maps every key to its point) and returns
    their costs, shape (points, keys) in the keys' order; a NaN counts as infinity. Key i's optimizer is
    seeded ``seed + i``. Returns key -> (points (budget, d), costs (budget,)) in the order flown.
    """
    from cmaes import CMA  # here, with the other search-only imports: the CLI's start stays light

    keys = list(starts)
    opts = {k: CMA(mean=np.clip(np.asarray(x0, float), 0.0, 1.0), sigma=sigma0,
                   bounds=np.tile([0.0, 1.0], (len(x0), 1)), seed=seed + i, population_size=population)
            for i, (k, x0) in enumerate(starts.items())}
    points: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    costs: list[np.ndarray] = []
    for g in range(-(-budget // population)):
        n = min(population, budget - g * population)
        asked = {k: [opts[k].ask() for _ in range(n)] for k in keys}
        if fly_start and g == 0:
            for k in keys:
                asked[k][0] = np.clip(np.asarray(starts[k], float), 0.0, 1.0)
        c = np.asarray(cost([{k: asked[k][j] for k in keys} for j in range(n)]), float).reshape(n, len(keys))
        c = np.where(np.isnan(c), np.inf, c)
        costs.append(c)
        for i, k in enumerate(keys):
            points[k] += asked[k]
            if n == population:
                opts[k].tell(list(zip(asked[k], c[:, i].tolist())))
    all_costs = np.concatenate(costs)
    return {k: (np.array(points[k]), all_costs[:, i]) for i, k in enumerate(keys)}


def evaluate(cfg: StudyConfig, case_name: str, name: str, candidates: Sequence[Mapping[str, Mapping[str, Any]]],
             seeds: Sequence[int], plants: Mapping[str, Any], env: Any) -> tuple[np.ndarray, np.ndarray]:
    """Robust cost (each term's worst plant, of its mean over the seeds; module docstring) and mean RMSE (m) per
    candidate and axis, each (K, 3), over ``seeds`` x ``plants`` (and the calm-air flight).

    ``plants`` maps a plant name (nominal or a perturbation) to its ``VehicleParams``; the steady term
    (``steady_weight``) is the first plant's (the nominal), outside the worst case (module docstring).
    A candidate maps each axis to its parameter overrides; a run whose numbers are not finite costs infinity.
    All candidates fly in one batch (a Dask task calls this on its share of them).
    """
    case = cfg.case(case_name)
    seeds = tuple(seeds)
    s = len(seeds)
    t = cfg.tune
    first, first_params = next(iter(plants.items()))
    calm = [cfg.case(t.calm_case)] if t.calm_weight > 0.0 else []
    flights = [(case, p, v) for p, v in plants.items()] + [(c, first, first_params) for c in calm]
    segments = [VehicleBlock(c, ControllerGroup(name, s, cand), seeds, v, p, c.seed_noise_powers(s), _loss(cfg, p))
                for cand in candidates for c, p, v in flights]
    traces = simulate(cfg, segments, env)
    split = round(cfg.timing.split_s / cfg.timing.dt_s)
    steady_s = cfg.timing.duration_s - cfg.timing.split_s
    costs = np.empty((len(candidates), 3))
    rmses = np.empty((len(candidates), 3))
    for k, cand in enumerate(candidates):
        u_max = np.array([controller_config(name, a, **dict(cand.get(a, {}))).u_max for a in AXES])
        runs = [_terms(tr, split, steady_s, u_max) for tr in traces[k * len(flights):(k + 1) * len(flights)]]
        windy = runs[:len(plants)]
        rmse = np.concatenate([r for r, *_ in windy]).mean(axis=0)
        # each term's worst plant, of the means over the seeds
        worst = [np.max([term.mean(axis=0) for term in terms], axis=0) for terms in zip(*windy)]
        cost = worst[0] + t.tv_weight_s * worst[2] + t.limit_weight_m * worst[3]
        if t.steady_weight > 0.0:
            cost = cost + t.steady_weight * windy[0][1].mean(axis=0)
        for _, steady, tv, lim in runs[len(plants):]:
            cost = cost + t.calm_weight * (steady + t.tv_weight_s * tv + t.limit_weight_m * lim).mean(axis=0)
        rmses[k] = np.where(np.isfinite(rmse), rmse, np.inf)
        costs[k] = np.where(np.isfinite(cost), cost, np.inf)
    return costs, rmses


def _terms(tr: Any, split: int, steady_s: float, u_max: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A run's cost terms per seed and axis, each (seeds, 3): the whole run's RMSE (m), the steady window's RMSE
    (m), its command variation per second (m/s per s) and the whole run's share at the command limit."""
    err = tr.ref_ned_m[:, None, :] - tr.pos_ned_m
    rmse = np.sqrt(np.mean(err * err, axis=0))
    steady = np.sqrt(np.mean(err[split:] * err[split:], axis=0))
    tv_rate = np.abs(np.diff(tr.u_ned_mps[split:], axis=0)).sum(axis=0) / steady_s
    at_limit = np.mean(np.abs(tr.u_raw_ned_mps) >= u_max - 1e-6, axis=0)
    return rmse, steady, tv_rate, at_limit


def _loss(cfg: StudyConfig, plant: str) -> float:
    p = cfg.perturbations.get(plant)
    return p.setpoint_loss if p is not None else 0.0


def tuning_plants(cfg: StudyConfig, params: Any, names: Sequence[str] | None = None) -> dict[str, Any]:
    """The plants a set is scored on (``tune.plants``, or ``names``) as VehicleParams around ``params``."""
    out = {}
    for p in (names if names is not None else cfg.tune.plants):
        if p != "nominal" and p not in cfg.perturbations:
            raise ValueError(f"unknown tuning plant {p!r}; known: nominal, {', '.join(cfg.perturbations)}")
        out[p] = params if p == "nominal" else cfg.perturbations[p].apply(params)
    return out


def _evaluate_all(cfg: StudyConfig, case_name: str, name: str, candidates: Sequence[Mapping[str, Any]],
                  seeds: Sequence[int], plants: Mapping[str, Any], env: Any, client: Any,
                  progress: bool, desc: str) -> tuple[np.ndarray, np.ndarray]:
    """:func:`evaluate` of ``candidates`` cut into Dask tasks, one per worker, in order. Decision: one, not a few:
    each task flies its candidates as one batched block whose cost per step hardly depends on its rows, and a
    CMA-ES generation of 8 cut into 4 tasks of 2 made a budget-16 PID tune over three plants 52 s against 30 s."""
    parts = chunks(len(candidates), worker_count(client))
    tasks = [(cfg, case_name, name, [candidates[i] for i in part], seeds, plants, env) for part in parts]
    out = map_tasks(client, evaluate, tasks, progress, desc)
    return np.concatenate([c for c, _ in out]), np.concatenate([r for _, r in out])


def tune(cfg: StudyConfig, name: str, budget: int, case_name: str, params: Any, env: Any,
         start: Mapping[str, Mapping[str, Any]] | None = None, progress: bool = False,
         fixed: tuple[str, ...] = (), client: Any = None, plants: Mapping[str, Any] | None = None,
         fly_start: bool = False) -> dict[str, Any]:
    """Tune controller ``name`` per axis with ``budget`` parameter sets per axis; the result dict.

    The search starts from the controller's built-in values with ``start`` (axis -> overrides) on top, not
    from the shipped file (which a robust tune rewrites, so it does not start from what it replaces).
    ``fixed``: parameters left out of the search, kept at those starting values.
    ``client``: a Dask client the evaluations run on (None: here). ``plants``: the plants scored on
    (default :func:`tuning_plants` around ``params``). ``fly_start``: the starting values are the first set
    flown on each axis (:func:`cma_search`), so the tuned set costs no more than the start.

    Result keys: ``best`` (axis -> parameters), ``cost`` and ``rmse`` (axis -> training cost and RMSE, m), ``start``
    (axis -> the searched parameters' starting values) and ``start_cost`` (axis -> their cost, flown with
    ``fly_start``, else None), ``on_bound``
    (axis -> parameters within ``bound_margin`` of a range end), ``params`` (axis -> every parameter flown),
    ``spread`` (axis -> percentiles of
    the RMSE over the random sets), ``curve`` (axis -> the best cost after each set, in search order),
    ``ranges``, ``seeds``, ``plants``, ``budget``, ``case``.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; known: {', '.join(CONTROLLERS)}")
    if budget < 2:
        raise ValueError(f"budget must be >= 2 parameter sets, got {budget}")
    cfg.case(case_name)
    if cfg.tune.calm_weight > 0.0 and cfg.tune.calm_case not in cfg.cases:
        raise ValueError(f"tune.calm_case: {cfg.tune.calm_case!r} is not one of the cases {', '.join(cfg.cases)} "
                         "(or set tune.calm_weight = 0)")
    ranges = dict(cfg.tune.ranges.get(name, {}))
    if not ranges:
        raise ValueError(f"no search ranges for {name!r} in the study config ([tune.ranges.{name}])")
    unknown = [p for p in fixed if p not in ranges]
    if unknown:
        raise ValueError(f"--fix {','.join(unknown)}: not searched for {name}; searched: {', '.join(ranges)}")
    ranges = {p: r for p, r in ranges.items() if p not in fixed}
    if not ranges:
        raise ValueError(f"--fix leaves nothing to search for {name}")
    built_in = dataclasses.asdict(CONFIGS[name]())
    start = {a: {**built_in, **dict((start or {}).get(a, {}))} for a in AXES}
    for pname, r in ranges.items():
        for bound in (r.low, r.high):   # the lower plateau is checked with an upper one it may sit under
            probe = {pname: bound, "set_plateau": bound} if pname == "set_lower_plateau" else {pname: bound}
            controller_config(name, "x", **{**built_in, **probe})
    seeds = cfg.seeds.training()
    plants = dict(plants) if plants is not None else tuning_plants(cfg, params)
    t = cfg.tune
    best: dict[str, dict[str, float]] = {}
    cost: dict[str, float] = {}
    rmse: dict[str, float] = {}
    first_rmse: dict[str, np.ndarray] = {}
    curve: dict[str, list[float]] = {}
    start_cost: dict[str, float | None] = {}
    for stage, axes in enumerate((("z",), ("x", "y"))):
        base = {a: ({**start[a], **best[a]} if a in best else start[a]) for a in AXES}
        flown: list[dict[str, dict[str, Any]]] = []
        rmses: list[np.ndarray] = []
        fly = functools.partial(_fly, cfg, case_name, name, ranges, base, axes, seeds, plants, env, client, progress,
                                flown, rmses)
        starts = {a: to_unit(ranges, {p: base[a][p] for p in ranges}) for a in axes}
        found = cma_search(starts, budget, t.population, t.sigma0, t.search_seed + 100 * stage, fly, fly_start)
        all_rmse = np.concatenate(rmses)
        for a in axes:
            i = AXES.index(a)
            costs = found[a][1]
            k = int(np.argmin(costs))
            best[a], cost[a], rmse[a] = flown[k][a], float(costs[k]), float(all_rmse[k, i])
            first_rmse[a] = rmses[0][:, i]
            curve[a] = costs.tolist()
            start_cost[a] = float(costs[0]) if fly_start else None
    on_bound = {a: _on_bound(ranges, best[a], cfg.tune.bound_margin) for a in AXES}
    for a, names in on_bound.items():
        if names:
            log.warning("%s %s: tuned %s ended on the search bound; widen the range", name, a, ", ".join(names))
    spread = {a: _spread(first_rmse[a], rmse[a]) for a in AXES}
    return {"controller": name, "case": case_name, "budget": budget, "seeds": seeds,
            "search_seed": t.search_seed, "population": t.population, "sigma0": t.sigma0,
            "ranges": {p: {"low": r.low, "high": r.high, "log": r.log} for p, r in ranges.items()},
            "plants": list(plants), "tv_weight_s": cfg.tune.tv_weight_s, "limit_weight_m": cfg.tune.limit_weight_m,
            "steady_weight": cfg.tune.steady_weight, "calm_weight": cfg.tune.calm_weight,
            "calm_case": cfg.tune.calm_case,
            "best": {a: {p: best[a][p] for p in ranges} for a in AXES}, "params": {a: dict(best[a]) for a in AXES},
            "cost": cost, "rmse": rmse, "start": {a: {p: start[a][p] for p in ranges} for a in AXES},
            "start_cost": start_cost, "on_bound": on_bound, "spread": spread,
            "curve": {a: np.minimum.accumulate(np.asarray(curve[a])).tolist() for a in AXES}}


def _fly(cfg: StudyConfig, case_name: str, name: str, ranges: Mapping[str, TuneRange],
         base: Mapping[str, Mapping[str, Any]], axes: Sequence[str], seeds: Sequence[int], plants: Mapping[str, Any],
         env: Any, client: Any, progress: bool, flown: list[dict[str, dict[str, Any]]], rmses: list[np.ndarray],
         batch: list[dict[str, np.ndarray]]) -> np.ndarray:
    """One generation of unit-cube points on ``axes`` flown as one batch of Dask tasks: its costs, (points, axes).

    Appends the candidates flown to ``flown`` and their RMSEs (points, 3) to ``rmses``.
    """
    cands = [_candidate(name, base, axes, {a: from_unit(ranges, p[a]) for a in axes}) for p in batch]
    c, r = _evaluate_all(cfg, case_name, name, cands, seeds, plants, env, client, progress,
                         f"tune {name} {'+'.join(axes)} generation {len(rmses) + 1}")
    flown.extend(cands)
    rmses.append(r)
    return c[:, [AXES.index(a) for a in axes]]


def _candidate(name: str, base: Mapping[str, Mapping[str, Any]], axes: Sequence[str],
               values: Mapping[str, Mapping[str, float]]) -> dict[str, dict[str, Any]]:
    """The per-axis overrides of one set: ``values`` on ``axes``, ``base`` elsewhere.

    The lower plateau of the IT2 sets is searched over the same range as the upper one and held
    at or below it (a point above it is the type-1 set c = d), so the search space stays a box.
    """
    out = {a: ({**base[a], **values[a]} if a in axes else dict(base[a])) for a in AXES}
    for a in axes:
        o = out[a]
        config = controller_config(name, a)
        if "set_lower_plateau" in o and not isinstance(config, PIDConfig):
            d = o.get("set_plateau", config.set_plateau)
            o["set_lower_plateau"] = min(o["set_lower_plateau"], d)
    return out


def _on_bound(ranges: Mapping[str, TuneRange], values: Mapping[str, float], margin: float) -> list[str]:
    u = to_unit(ranges, values)
    return [p for p, x in zip(ranges, u) if x <= margin or x >= 1.0 - margin]


def _spread(costs: np.ndarray, best: float) -> dict[str, float | None]:
    """Percentiles of the RMSE over random parameter sets (m) and the share within 10 % of the best's RMSE."""
    finite = costs[np.isfinite(costs)]
    if finite.size == 0:
        return {"p10": None, "median": None, "p90": None, "within_10pct_of_best": 0.0, "diverged": 1.0}
    p10, p50, p90 = np.percentile(finite, [10, 50, 90])
    return {"p10": float(p10), "median": float(p50), "p90": float(p90),
            "within_10pct_of_best": float(np.mean(costs <= 1.1 * best)),
            "diverged": float(1.0 - finite.size / costs.size)}


def tuned_toml(results: Sequence[Mapping[str, Any]], command: str) -> str:
    """The tuned parameters of one or more controllers as ``[name.axis]`` TOML (4 significant digits), with a
    header saying where they come from (the command that makes this file again, the plants, seeds, budget and
    training figures)."""
    head = [f"# Tuned by `{command}`"]
    r0 = results[0]
    seeds = r0["seeds"]
    head.append(f"# case {r0['case']} on the plants {', '.join(r0['plants'])}, budget {r0['budget']} parameter sets "
                f"per axis, training seeds {seeds[0]}..{seeds[-1]}, search seed {r0['search_seed']};")
    head.append("# every parameter of each controller as it was flown (4 significant digits), "
                "so the file flies as it is.")
    head.append(f"# cost = each term's worst plant, of the mean over the seeds: RMSE + {r0['tv_weight_s']:g} s x "
                f"steady command variation per second + {r0['limit_weight_m']:g} m x share of the run at the command "
                "limit,")
    head.append(f"# + {r0['calm_weight']:g} x those terms in calm air ({r0['calm_case']}, the steady RMSE) on the "
                "first plant (docs/study.md).")
    body = {}
    for r in results:
        head.append(f"# {r['controller']}: training RMSE (m) " + ", ".join(f"{a} {r['rmse'][a]:.4f}" for a in AXES))
        body[r["controller"]] = {a: {k: _rounded(v) for k, v in r["params"][a].items()} for a in AXES}
    return "\n".join(head) + "\n\n" + tomli_w.dumps(body)


def _rounded(value: Any) -> Any:
    """A float to 4 significant digits (finer is noise of the search), anything else as it is."""
    return float(f"{value:.4g}") if isinstance(value, float) else value
