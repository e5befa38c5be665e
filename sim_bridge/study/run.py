"""A study run: every case x plant x controller on the evaluation seeds in one lockstep batch, then its reports.

Each (case, plant) gets a report: per controller, axis and metric the seed statistics, the step-RMSE
floor, the winners, the authority check, per noise power in the noise case, and the compute time of
each controller on the scalar path.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from esaf2c_offboard import metrics
from esaf2c_offboard.control import AXES
from sim_bridge.study.closed_loop import ControllerGroup, Trace, VehicleBlock, replay_compute_us, simulate
from sim_bridge.study.config import CONTROLLERS, CaseSpec, StudyConfig
from sim_bridge.study.distribute import chunks, map_tasks, worker_count
from sim_bridge.study.references import rate_limited_floor
from sim_bridge.study.statistics import aggregate, authority, axis_metrics, command_limits, pick_winners
from sim_bridge.world.environment import EnvironmentConfig


@dataclass
class CaseResult:
    """A case flown by several controllers on one plant: the report and the traces behind the figures."""

    report: dict[str, Any]
    traces: dict[str, Trace]
    noise_power: np.ndarray
    adaptation: dict[str, np.ndarray]


def run_study(cfg: StudyConfig, case_names: Sequence[str], controllers: Sequence[str], n_seeds: int,
              plants: Mapping[str, Any], env: EnvironmentConfig,
              overrides: Mapping[str, Mapping[str, Mapping[str, Any]]] | None = None, progress: bool = False,
              timing: bool = True, adaptation: bool = False, client: Any = None) -> list[CaseResult]:
    """Fly every case x plant x controller on ``n_seeds`` evaluation seeds, one lockstep batch per Dask worker.

    ``plants`` maps a plant name to its ``VehicleParams``. One :class:`CaseResult` per (case, plant),
    in that order; each report has per controller, axis and metric the seed statistics
    (:func:`aggregate`), the step-RMSE floor, the winners, the authority check and, in the noise case,
    the same per noise power. ``timing`` replays the first case's nominal (first) plant on the scalar
    path to measure each controller's compute time (here, not on a worker: it is a timing);
    ``adaptation`` records the consequent parameters. ``client``: the Dask client (None: here).
    """
    overrides = overrides or {}
    for c in controllers:
        if c not in CONTROLLERS:
            raise ValueError(f"unknown controller {c!r}; known: {', '.join(CONTROLLERS)}")
    if not plants or not case_names or not controllers:
        raise ValueError("need at least one case, one plant and one controller")
    seeds = tuple(cfg.seeds.evaluation(n_seeds))
    cases = [cfg.case(c) for c in case_names]
    segments = []
    for case in cases:
        powers = case.seed_noise_powers(n_seeds)
        for pname, params in plants.items():
            for c in controllers:
                segments.append(VehicleBlock(case, ControllerGroup(c, n_seeds, overrides.get(c, {})), seeds, params,
                                        pname, powers, _setpoint_loss(cfg, pname)))
    nc = len(controllers)
    per_case = len(segments) // nc   # (case, plant) pairs, each nc segments
    tasks = [(cfg, segments[p.start * nc:p.stop * nc], nc, env, timing or adaptation, overrides)
             for p in chunks(per_case, worker_count(client))]
    flown = [pair for block in map_tasks(client, fly_and_report, tasks, progress,
                                         f"{'+'.join(case_names)} x {len(plants)} plant(s)") for pair in block]
    compute: dict[str, Any] = {}
    results = []
    for j, (trs, report) in zip(range(0, len(segments), nc), flown):
        segs = segments[j:j + nc]
        case, pname = segs[0].case, segs[0].plant
        adapt: dict[str, np.ndarray] = {}
        want_adapt = adaptation and pname == next(iter(plants))
        if (timing and not compute) or want_adapt:
            for s, tr in zip(segs, trs):
                rec = want_adapt and s.group.name != "pid"
                us, out, hist = replay_compute_us(s.group, tr.e[0], tr.edot[0], cfg.timing.dt_s, record_params=rec)
                if timing and s.group.name not in compute:
                    compute[s.group.name] = {
                        "us_per_step_median": float(np.median(us)),
                        "us_per_axis_update_median": float(np.median(us) / 3),
                        "s_per_run_controller_only": float(us.sum() / 1e6),
                        "replay_matches_batch": bool(np.allclose(out, tr.u_raw_ned_mps[:, 0], atol=1e-9, rtol=0.0)),
                        "measured_on": f"{case.name}/{pname}",
                    }
                if hist is not None:
                    adapt[s.group.name] = hist
        results.append(CaseResult(report, dict(zip(controllers, trs)), np.asarray(segs[0].noise_power), adapt))
    if timing:
        for r in results:
            r.report["compute"] = compute
    return results


def fly_and_report(cfg: StudyConfig, segments: Sequence[VehicleBlock], per_case: int, env: EnvironmentConfig,
                   record_first: bool, overrides: Mapping[str, Mapping[str, Mapping[str, Any]]]
                   ) -> list[tuple[list[Trace], dict[str, Any]]]:
    """One task of :func:`run_study`: ``segments`` (whole (case, plant) pairs of ``per_case`` segments each) flown
    as one lockstep batch, then each pair's traces and report.

    Decisions: one task per worker, not one per (case, plant): a batch step's numpy cost hardly grows with its rows
    (one batch of 1600 vehicles took 26 s serially where four of 400 took 43 s, the same numbers bit for bit), and
    the reports are made on the workers, beside each other, not one after another here."""
    traces = simulate(cfg, segments, env, record_first)
    out = []
    for j in range(0, len(segments), per_case):
        segs, trs = segments[j:j + per_case], traces[j:j + per_case]
        out.append((trs, _case_report(cfg, segs[0].case, segs[0].plant, segs, trs, overrides)))
    return out


def _setpoint_loss(cfg: StudyConfig, plant: str) -> float:
    """The share of setpoints plant ``plant``'s link loses (0 for the nominal plant)."""
    p = cfg.perturbations.get(plant)
    return p.setpoint_loss if p is not None else 0.0


def run_case(cfg: StudyConfig, case_name: str, controllers: Sequence[str], n_seeds: int, params: Any,
             env: EnvironmentConfig, overrides: Mapping[str, Mapping[str, Mapping[str, Any]]] | None = None,
             plant_name: str = "nominal", progress: bool = False, timing: bool = True,
             adaptation: bool = False) -> CaseResult:
    """One case on one plant: :func:`run_study` for a single (case, plant)."""
    return run_study(cfg, [case_name], controllers, n_seeds, {plant_name: params}, env, overrides,
                     progress=progress, timing=timing, adaptation=adaptation)[0]


def _case_report(cfg: StudyConfig, case: CaseSpec, plant_name: str, segs: Sequence[VehicleBlock], trs: Sequence[Trace],
                 overrides: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> dict[str, Any]:
    n_seeds = len(segs[0].seeds)
    params = segs[0].params
    limits = {s.group.name: [command_limits(s.group.name, a, overrides.get(s.group.name, {}).get(a, {}), params)
                             for a in AXES] for s in segs}
    per_run = {s.group.name: _per_run_metrics(cfg, case, tr, [lim[0] for lim in limits[s.group.name]])
               for s, tr in zip(segs, trs)}
    report: dict[str, Any] = {
        "case": case.name, "seeds": n_seeds, "plant": plant_name,
        "reference": case.reference, "wind": case.wind, "duration_s": cfg.timing.duration_s, "dt_s": cfg.timing.dt_s,
        "split_s": cfg.timing.split_s, "eval_seeds": [segs[0].seeds[0], segs[0].seeds[-1]],
        "authority": authority(params, cfg.timing.duration_s),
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
                                     trace.pos_ned_m[:, v, i], trace.u_ned_mps[:, v, i], trace.u_raw_ned_mps[:, v, i],
                                     u_max[i])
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
