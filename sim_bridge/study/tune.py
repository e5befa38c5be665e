"""Fair tuning (``esaf2c-study tune``): the same seeded Latin-hypercube budget for every controller.

The budget K is the number of parameter sets tried per axis, each flown on every training seed
(kept apart from the evaluation seeds) of one case; the cost of an axis is its RMSE (eq. 35)
averaged over those seeds. The search runs in two stages because the axes are not independent:
a vehicle whose altitude controller is poor takes off late, and that spoils its x and y errors.
Stage z tunes the altitude controller with x and y on the starting parameters; stage xy then
tunes x and y (flown together, scored separately) with z on the stage-z winner. Each stage spends
``1 - local_fraction`` of K on a hypercube over the whole ranges (log scale where configured) and
the rest on a second hypercube around the best point so far (``local_width`` of each range).
All candidates of a stage fly at once in one plant batch. The random sets of the first
hypercube also give the spread of RMSE over parameter sets: how forgiving a controller is to tune.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import tomli_w

from esaf2c_offboard.control import AXES, controller_config
from sim_bridge.study.closed_loop import ControllerGroup, Segment, simulate
from sim_bridge.study.config import CONTROLLERS, StudyConfig, TuneRange

log = logging.getLogger(__name__)


def to_unit(ranges: Mapping[str, TuneRange], values: Mapping[str, float]) -> np.ndarray:
    """Parameter values as a point of the unit cube (log scale where the range says so)."""
    out = []
    for name, r in ranges.items():
        v = float(values[name])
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


def hypercube(d: int, n: int, seed: int, centre: np.ndarray | None = None, width: float = 1.0) -> np.ndarray:
    """``n`` Latin-hypercube points in [0, 1]^d, or in the box ``centre +- width`` clipped to the cube."""
    from scipy.stats import qmc  # here, not at module level: scipy.stats slows the CLI's start

    pts = qmc.LatinHypercube(d=d, seed=seed).random(n)
    if centre is None:
        return pts
    lo = np.clip(centre - width, 0.0, 1.0)
    hi = np.clip(centre + width, 0.0, 1.0)
    return lo + pts * (hi - lo)


def evaluate(cfg: StudyConfig, case_name: str, name: str, candidates: Sequence[Mapping[str, Mapping[str, Any]]],
             seeds: Sequence[int], params: Any, env: Any, progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Cost and mean RMSE (m) over ``seeds`` per candidate and axis, each (K, 3); all candidates in one batch.

    cost = RMSE + ``tv_weight_s`` x total variation of the command per second (chattering costs;
    the RMSE alone cannot see it). A candidate maps each axis to its parameter overrides; a run
    whose numbers are not finite costs infinity.
    """
    case = cfg.case(case_name)
    seeds = tuple(seeds)
    s = len(seeds)
    powers = case.seed_noise_powers(s)
    segments = [Segment(case, ControllerGroup(name, s, cand), seeds, params, "nominal", powers) for cand in candidates]
    traces = simulate(cfg, segments, env, progress=progress, desc=f"tune {name}/{case_name}")
    costs = np.empty((len(candidates), 3))
    rmses = np.empty((len(candidates), 3))
    for k, tr in enumerate(traces):
        err = tr.ref_ned_m[:, None, :] - tr.pos_ned_m
        rmse = np.sqrt(np.mean(err * err, axis=0)).mean(axis=0)
        tv_rate = np.abs(np.diff(tr.u_ned_mps, axis=0)).sum(axis=0).mean(axis=0) / cfg.timing.duration_s
        cost = rmse + cfg.tune.tv_weight_s * tv_rate
        rmses[k] = np.where(np.isfinite(rmse), rmse, np.inf)
        costs[k] = np.where(np.isfinite(cost), cost, np.inf)
    return costs, rmses


def tune(cfg: StudyConfig, name: str, budget: int, case_name: str, params: Any, env: Any,
         start: Mapping[str, Mapping[str, Any]] | None = None, progress: bool = False,
         fixed: tuple[str, ...] = ()) -> dict[str, Any]:
    """Tune controller ``name`` per axis with ``budget`` parameter sets per axis; the result dict.

    ``fixed``: parameters left out of the search, kept at their ``start`` (or shipped default) values.

    Result keys: ``best`` (axis -> parameters), ``cost`` and ``rmse`` (axis -> training cost and RMSE, m), ``on_bound``
    (axis -> parameters within ``bound_margin`` of a range end), ``spread`` (axis -> percentiles of
    the RMSE over the random sets), ``ranges``, ``seeds``, ``budget``, ``case``.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; known: {', '.join(CONTROLLERS)}")
    if budget < 2:
        raise ValueError(f"budget must be >= 2 parameter sets, got {budget}")
    cfg.case(case_name)
    ranges = dict(cfg.tune.ranges.get(name, {}))
    if not ranges:
        raise ValueError(f"no search ranges for {name!r} in the study config ([tune.ranges.{name}])")
    unknown = [p for p in fixed if p not in ranges]
    if unknown:
        raise ValueError(f"--fix {','.join(unknown)}: not searched for {name}; searched: {', '.join(ranges)}")
    ranges = {p: r for p, r in ranges.items() if p not in fixed}
    if not ranges:
        raise ValueError(f"--fix leaves nothing to search for {name}")
    for pname, r in ranges.items():
        controller_config(name, "x", **{pname: r.low})
        controller_config(name, "x", **{pname: r.high})
    start = {a: dict((start or {}).get(a, {})) for a in AXES}
    seeds = cfg.seeds.training()
    d = len(ranges)
    n_local = round(budget * cfg.tune.local_fraction)
    n_global = budget - n_local
    best: dict[str, dict[str, float]] = {}
    cost: dict[str, float] = {}
    rmse: dict[str, float] = {}
    random_rmse: dict[str, np.ndarray] = {}
    stage_axes = (("z",), ("x", "y"))
    for stage, axes in enumerate(stage_axes):
        base = {a: ({**start[a], **best[a]} if a in best else start[a]) for a in AXES}
        pts = hypercube(d, n_global, cfg.tune.search_seed + 100 * stage)
        sets = [from_unit(ranges, p) for p in pts]
        costs, rmses = evaluate(cfg, case_name, name, [_candidate(base, axes, {a: v for a in axes}) for v in sets],
                                seeds, params, env, progress)
        local: dict[str, list[dict[str, float]]] = {}
        for a in axes:
            i = AXES.index(a)
            random_rmse[a] = rmses[:, i].copy()
            k = int(np.argmin(costs[:, i]))
            best[a], cost[a], rmse[a] = {**start[a], **sets[k]}, float(costs[k, i]), float(rmses[k, i])
            if n_local:
                centre = to_unit(ranges, sets[k])
                local[a] = [from_unit(ranges, p) for p in
                            hypercube(d, n_local, cfg.tune.search_seed + 100 * stage + 1 + i, centre,
                                      cfg.tune.local_width)]
        if n_local:
            cands = [_candidate(base, axes, {a: local[a][j] for a in axes}) for j in range(n_local)]
            costs2, rmses2 = evaluate(cfg, case_name, name, cands, seeds, params, env, progress)
            for a in axes:
                i = AXES.index(a)
                k = int(np.argmin(costs2[:, i]))
                if costs2[k, i] < cost[a]:
                    best[a], cost[a], rmse[a] = {**start[a], **local[a][k]}, float(costs2[k, i]), float(rmses2[k, i])
    on_bound = {a: _on_bound(ranges, best[a], cfg.tune.bound_margin) for a in AXES}
    for a, names in on_bound.items():
        if names:
            log.warning("%s %s: tuned %s ended on the search bound; widen the range", name, a, ", ".join(names))
    spread = {a: _spread(random_rmse[a], rmse[a]) for a in AXES}
    return {"controller": name, "case": case_name, "budget": budget, "seeds": seeds,
            "search_seed": cfg.tune.search_seed,
            "ranges": {p: {"low": r.low, "high": r.high, "log": r.log} for p, r in ranges.items()},
            "tv_weight_s": cfg.tune.tv_weight_s,
            "best": {a: {p: best[a][p] for p in ranges} for a in AXES}, "cost": cost, "rmse": rmse,
            "on_bound": on_bound, "spread": spread}


def _candidate(base: Mapping[str, Mapping[str, Any]], axes: Sequence[str], values: Mapping[str, Mapping[str, float]]
               ) -> dict[str, dict[str, Any]]:
    return {a: ({**base[a], **values[a]} if a in axes else dict(base[a])) for a in AXES}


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


def tuned_toml(result: Mapping[str, Any], command: str) -> str:
    """The tuned parameters as a ``[name.axis]`` TOML with a header saying where they come from."""
    name = result["controller"]
    seeds = result["seeds"]
    head = (f"# Tuned by `{command}`\n# case {result['case']}, budget {result['budget']} parameter sets per axis, "
            f"training seeds {seeds[0]}..{seeds[-1]}, search seed {result['search_seed']}\n"
            "# training RMSE (m): " + ", ".join(f"{a} {result['rmse'][a]:.4f}" for a in AXES) + "\n")
    body = tomli_w.dumps({name: {a: dict(result["best"][a]) for a in AXES}})
    return head + body
