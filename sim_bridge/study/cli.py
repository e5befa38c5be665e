"""``esaf2c-study run`` and ``esaf2c-study tune``: their options and what they do (``sim_bridge.cli`` dispatches)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path
from typing import Any

from esaf2c_offboard.control import AXES, shipped_defaults
from sim_bridge.study import identify as ident
from sim_bridge.study.config import CONTROLLERS, StudyConfig, load_controller_params, load_study_config
from sim_bridge.study.distribute import cluster
from sim_bridge.study.report import format_robustness, format_table, robustness_summary, to_json, write_csv
from sim_bridge.study.run import run_study
from sim_bridge.study.tune import tune, tuned_toml, tuning_plants
from sim_bridge.study.vehicle_id import (
    STEADY_WEIGHT,
    identified_app_toml,
    identified_plants,
    load_vehicle_id,
    response_settings,
)
from sim_bridge.world.environment import load_environment
from sim_bridge.world.params import load_vehicle_params

log = logging.getLogger(__name__)


def add_loop_arguments(parser: argparse.ArgumentParser) -> None:
    """The app loop the study flies (its ``[loop]`` table): options of ``run`` and ``tune``."""
    parser.add_argument("--app-config", default=None,
                        help="app config TOML whose [loop] and [vehicle] limits every step flies (default: the "
                             "study config's loop.app_config, else the app's defaults)")
    parser.add_argument("--app-set", action="append", default=[], metavar="KEY=VALUE",
                        help="override of that app config, as esaf2c-offboard --set (e.g. loop.predict_s=auto)")


def with_loop(cfg: StudyConfig, args: argparse.Namespace) -> StudyConfig:
    """``cfg`` with the loop options applied; ConfigError (a ValueError) on a bad app config or key."""
    loop = dataclasses.replace(cfg.loop, app_config=args.app_config or cfg.loop.app_config,
                               app_set=(*cfg.loop.app_set, *args.app_set))
    loop.path_settings(cfg.timing.dt_s)
    return dataclasses.replace(cfg, loop=loop)


def add_dask_arguments(parser: argparse.ArgumentParser) -> None:
    """Where the evaluations run (``sim_bridge.study.distribute``): options of ``run`` and ``tune``."""
    parser.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                        help="a Dask scheduler to run on (dask scheduler / dask worker); default: a local cluster")
    parser.add_argument("--workers", type=int, default=None,
                        help="local cluster: worker processes (default: one per core; 0: no cluster, all here)")


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``esaf2c-study run``."""
    add_loop_arguments(parser)
    add_dask_arguments(parser)
    parser.add_argument("--case", default="disturbance",
                        help="nominal, sine, disturbance, noise or tracking (or 'all')")
    parser.add_argument("--seeds", type=int, default=10, help="evaluation seeds per controller")
    parser.add_argument("--controllers", default=",".join(CONTROLLERS), help="comma list of controllers")
    parser.add_argument("--plant", default="nominal",
                        help="comma list: nominal and/or perturbations from the config, or 'all'")
    parser.add_argument("--config", default=None, help="study TOML (default configs/study.toml)")
    parser.add_argument("--params", default=None,
                        help="controller parameters TOML ([name.axis] tables); default: the shipped defaults, the "
                             "robust tune's output (esaf2c_offboard/control/defaults.toml), what the app flies")
    parser.add_argument("--vehicle", default=None, help="vehicle parameters TOML (default: the plant's)")
    parser.add_argument("--environment", default=None, help="environment TOML (default: the plant's)")
    parser.add_argument("--json", default=None, help="write the report JSON here")
    parser.add_argument("--csv", default=None, help="write the long-form table CSV here")
    parser.add_argument("--plots", default=None, help="write PNG figures into this directory")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_main(args: argparse.Namespace) -> int:
    """Run ``esaf2c-study run``; exit code 2 on bad input."""
    try:
        cfg = with_loop(load_study_config(args.config), args)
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
        cfg.seeds.evaluation(args.seeds)
        overrides = load_controller_params(args.params)
        base = load_vehicle_params(args.vehicle)
        env = load_environment(args.environment)
        plant_params = {p: base if p == "nominal" else cfg.perturbations[p].apply(base) for p in plants}
    except ValueError as exc:
        print(f"esaf2c-study run: {exc}", file=sys.stderr)
        return 2
    try:
        with cluster(args.scheduler, args.workers) as client:
            results = run_study(cfg, cases, controllers, args.seeds, plant_params, env, overrides,
                                progress=not args.no_progress, adaptation=args.plots is not None, client=client)
    except ValueError as exc:
        print(f"esaf2c-study run: {exc}", file=sys.stderr)
        return 2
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
            from sim_bridge.study import figures  # here: matplotlib costs CLI start-up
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


def add_tune_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``esaf2c-study tune``."""
    add_loop_arguments(parser)
    add_dask_arguments(parser)
    parser.add_argument("--plants", default=None,
                        help="comma list of the plants every set is scored on (default: the config's tune.plants)")
    parser.add_argument("--controller", required=True,
                        help=f"one of {', '.join(CONTROLLERS)}, a comma list, or all (one file for all of them)")
    parser.add_argument("--budget", type=int, default=None,
                        help="parameter sets tried per axis (default: the config's tune.budget)")
    parser.add_argument("--population", type=int, default=None,
                        help="parameter sets per CMA-ES generation (default: the config's tune.population)")
    parser.add_argument("--case", default=None, help="case to tune on (default: the config's tune.case)")
    parser.add_argument("--config", default=None, help="study TOML (default configs/study.toml)")
    parser.add_argument("--params", default=None,
                        help="starting parameters TOML: where the search starts (default: the built-in values; "
                             "with --vehicle-id the shipped defaults)")
    parser.add_argument("--vehicle", default=None, help="vehicle parameters TOML (default: the plant's)")
    parser.add_argument("--environment", default=None, help="environment TOML (default: the plant's)")
    parser.add_argument("--vehicle-id", default=None, metavar="TOML",
                        help="tune on the vehicle identified by esaf2c-study identify (its plant and the robust "
                             "corners around it); --out is then an app config: esaf2c-offboard -c OUT flies it")
    parser.add_argument("--out", default=None, help="tuned TOML to write (default tuned-NAME.toml)")
    parser.add_argument("--json", default=None, help="write the search result (best, spread, bounds) as JSON")
    parser.add_argument("--fix", default="", help="comma-separated parameters kept at their starting values, "
                                                  "e.g. delta (the paper's)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def tune_main(args: argparse.Namespace) -> int:
    """Run ``esaf2c-study tune``; exit code 2 on bad input.

    Decision: with ``--vehicle-id`` (and no ``--params``) the search starts at the shipped defaults and flies them
    as its first set, since a vehicle's own tune must not hand back a set its own model scores worse than the
    defaults it replaces; the robust tune starts at the built-in values, so it does not depend on the file it rewrites.
    """
    names = list(CONTROLLERS) if args.controller == "all" else [c.strip() for c in args.controller.split(",")]
    try:
        cfg = load_study_config(args.config)
        params = load_vehicle_params(args.vehicle)
        identified = None
        if args.vehicle_id:
            if len(names) != 1:
                raise ValueError("--vehicle-id writes an app config: tune one controller (--controller NAME)")
            cfg, params, identified = _identified(cfg, params, args.vehicle_id)
        cfg = with_loop(cfg, args)
        if args.population is not None:
            if args.population < 4:
                raise ValueError(f"--population {args.population}: at least 4 (CMA-ES recombines the best half)")
            cfg = dataclasses.replace(cfg, tune=dataclasses.replace(cfg.tune, population=args.population))
        case = args.case or cfg.tune.case
        budget = args.budget if args.budget is not None else cfg.tune.budget
        given = load_controller_params(args.params)
        if identified is not None and args.params is None:
            given = shipped_defaults()
        env = load_environment(args.environment)
        fixed = tuple(p.strip() for p in args.fix.split(",") if p.strip())
        plants = tuning_plants(cfg, params, [p.strip() for p in args.plants.split(",")] if args.plants else None)
        results = []
        with cluster(args.scheduler, args.workers) as client:
            for name in names:
                results.append(tune(cfg, name, budget, case, params, env, given.get(name, {}),
                                    progress=not args.no_progress, fixed=fixed, client=client, plants=plants,
                                    fly_start=identified is not None))
    except ValueError as exc:
        print(f"esaf2c-study tune: {exc}", file=sys.stderr)
        return 2
    command = f"esaf2c-study tune --controller {args.controller} --budget {budget}"
    if args.population is not None:
        command += f" --population {args.population}"
    command += f" --case {case}"
    for flag, value in (("--config", args.config), ("--params", args.params), ("--vehicle", args.vehicle),
                        ("--vehicle-id", args.vehicle_id), ("--environment", args.environment),
                        ("--fix", ",".join(fixed)), ("--plants", args.plants), ("--app-config", args.app_config)):
        if value:
            command += f" {flag} {value}"
    for kv in args.app_set:
        command += f" --app-set {kv}"
    out = Path(args.out or f"tuned-{args.controller.replace(',', '-')}.toml")
    if identified is not None:
        results[0]["vehicle_id"] = identified
        text = identified_app_toml(results[0], identified, command)
    else:
        text = tuned_toml(results, command)
    try:
        out.write_text(text)
        if args.json:
            Path(args.json).write_text(json.dumps(results[0] if len(results) == 1 else results, indent=1))
    except OSError as exc:
        print(f"esaf2c-study tune: cannot write the output: {exc}", file=sys.stderr)
        return 2
    for result in results:
        _print_result(result, budget)
    print(f"wrote {out}")
    return 0


def _identified(cfg: StudyConfig, base: Any, path: str) -> tuple[StudyConfig, Any, dict[str, Any]]:
    """The study config and nominal plant of an identified vehicle: the robust corners as the tuning plants,
    the steady window's RMSE in the cost (``sim_bridge.study.vehicle_id``), and the loop's response prior
    set to the identified one (as the app config written will fly it)."""
    ident = load_vehicle_id(path)
    nominal, corners, check = identified_plants(ident, base, cfg.timing.dt_s, cfg.loop.latency_s)
    resp = response_settings(ident)
    loop = dataclasses.replace(cfg.loop, app_set=(*cfg.loop.app_set, *(f"loop.{k}={v}" for k, v in resp.items())))
    cfg = dataclasses.replace(cfg, loop=loop, perturbations={**cfg.perturbations, **corners},
                              tune=dataclasses.replace(cfg.tune, plants=("nominal", *corners),
                                                       steady_weight=cfg.tune.steady_weight or STEADY_WEIGHT))
    log.info("identified plant: vel_loop_speed_scale %.3f, cmd_latency_s %.3f; its own fit x tau %.3f s, "
             "delay %.3f s", check["plant"]["vel_loop_speed_scale"], check["plant"]["cmd_latency_s"],
             check["plant"]["x"]["tau_s"], check["plant"]["x"]["delay_s"])
    return cfg, nominal, {"path": path, **check, "loop": resp}


def _print_result(result: dict[str, Any], budget: int) -> None:
    print(f"{result['controller']} tuned on {result['case']} x {', '.join(result['plants'])} ({budget} sets per "
          f"axis, seeds {result['seeds'][0]}..{result['seeds'][-1]})")
    for a in AXES:
        sp = result["spread"][a]
        vals = ", ".join(f"{p}={v:.4g}" for p, v in result["best"][a].items())
        print(f"  {a}: RMSE {result['rmse'][a]:.4f} m (cost {result['cost'][a]:.4f})  {vals}")
        if sp["median"] is not None:
            print(f"     random sets: RMSE p10 {sp['p10']:.4f}, median {sp['median']:.4f}, p90 {sp['p90']:.4f} m; "
                  f"{100 * sp['within_10pct_of_best']:.0f}% within 10% of the best")
        c = result["curve"][a]
        half = c[len(c) // 2 - 1]
        print(f"     tuning curve: best cost {c[0]:.4f} after 1 set, {half:.4f} after {len(c) // 2}, "
              f"{c[-1]:.4f} after {len(c)} ({100 * (half - c[-1]) / c[-1]:.1f}% gained in the second half)")
        if result["on_bound"][a]:
            print(f"     ON BOUND: {', '.join(result['on_bound'][a])} (widen the range)")


def add_identify_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``esaf2c-study identify``."""
    parser.add_argument("logs", nargs="+", metavar="LOG",
                        help="flight logs: the app's CSV, a PX4 ULog (.ulg) or an ArduPilot DataFlash log (.BIN)")
    parser.add_argument("--out", default="vehicle-id.toml", help="identified model TOML (tune --vehicle-id)")
    parser.add_argument("--json", default=None, help="write the identification as JSON here")
    parser.add_argument("--axes", default=",".join(AXES), help="comma list of the NED axes to identify")
    parser.add_argument("--blocks", type=int, default=ident.Settings.blocks,
                        help="blocks held out in turn (score and jackknife uncertainty)")
    parser.add_argument("--max-delay-s", type=float, default=ident.Settings.max_delay_s,
                        help="longest dead time tried, s")
    parser.add_argument("--period-s", type=float, default=0.0, help="grid period, s (0: the logs' own)")
    parser.add_argument("--free-gain", action="store_true",
                        help="fit the gain too (default: held at 1, as an integrating velocity loop has)")


def identify_main(args: argparse.Namespace) -> int:
    """Run ``esaf2c-study identify``; exit code 2 when the logs cannot identify the vehicle (it says why)."""
    axes = [a.strip() for a in args.axes.split(",") if a.strip()]
    try:
        if not axes or any(a not in AXES for a in axes):
            raise ident.IdentifyError(f"--axes: expected a comma list of {', '.join(AXES)}, got {args.axes!r}")
        if args.blocks < 3 or not 0.0 < args.max_delay_s <= 2.0 or args.period_s < 0.0:
            raise ident.IdentifyError("--blocks must be >= 3, --max-delay-s in (0, 2] s, --period-s >= 0")
        settings = ident.Settings(period_s=args.period_s, blocks=args.blocks, max_delay_s=args.max_delay_s,
                                  unit_gain=not args.free_gain)
        result = ident.identify(args.logs, axes, settings)
    except ident.IdentifyError as exc:
        print(f"esaf2c-study identify: {exc}", file=sys.stderr)
        return 2
    command = "esaf2c-study identify " + " ".join(args.logs) + f" --axes {','.join(axes)}" + (
        " --free-gain" if args.free_gain else "")
    try:
        Path(args.out).write_text(ident.vehicle_id_toml(result, command))
        if args.json:
            Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    except OSError as exc:
        print(f"esaf2c-study identify: cannot write the output: {exc}", file=sys.stderr)
        return 2
    for a, r in result["axes"].items():
        print(f"{a}: gain {r['gain']:.3f} +- {r['gain_se']:.3f}, tau {r['tau_s']:.3f} +- {r['tau_s_se']:.3f} s, "
              f"delay {1e3 * r['delay_s']:.0f} +- {1e3 * r['delay_s_se']:.0f} ms, fit {r['fit_pct']:.1f} % held out "
              f"({r['duration_s']:.0f} s)")
    poor = [f"{a} {r['fit_pct']:.0f} %" for a, r in result["axes"].items() if not r["fit_pct"] >= ident.GOOD_FIT_PCT]
    if poor:
        print(f"esaf2c-study identify: warning: held-out fit under {ident.GOOD_FIT_PCT:.0f} % on {', '.join(poor)}: "
              "the first order plus dead time does not describe the response there (more wind than excitation, "
              "a saturating or underdamped velocity loop). A tune on it may fly worse than the shipped defaults: "
              "fly the identification again (calmer air, a larger mission.identify_amplitude_mps) or fly the "
              "defaults.", file=sys.stderr)
    print(f"wrote {args.out}")
    return 0


def add_floor_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``esaf2c-study floor``."""
    add_loop_arguments(parser)
    parser.add_argument("--config", default=None, help="study TOML (default configs/study.toml)")
    parser.add_argument("--vehicle", default=None, help="vehicle parameters TOML (default: the plant's)")
    parser.add_argument("--environment", default=None, help="environment TOML (default: the plant's; wind is off)")
    parser.add_argument("--plant", default="nominal", help="nominal or a perturbation from the config")
    parser.add_argument("--knot-s", type=float, default=0.1, help="time between the command's knots, s")
    parser.add_argument("--window-s", type=float, default=4.0, help="the optimised stretch of the step, s")
    parser.add_argument("--max-iter", type=int, default=200, help="L-BFGS-B iterations at most")
    parser.add_argument("--from-hover", action="store_true",
                        help="start hovering at the step's altitude (the app's mission after its take-off)")
    parser.add_argument("--json", default=None, help="write the floor as JSON here")


def floor_main(args: argparse.Namespace) -> int:
    """Run ``esaf2c-study floor``; exit code 2 on bad input."""
    from sim_bridge.study.floor import floor_report, step_floor

    try:
        cfg = with_loop(load_study_config(args.config), args)
        base = load_vehicle_params(args.vehicle)
        if args.plant != "nominal" and args.plant not in cfg.perturbations:
            raise ValueError(f"unknown plant {args.plant!r}; known: nominal, {', '.join(cfg.perturbations)}")
        if args.max_iter < 1:
            raise ValueError(f"--max-iter must be >= 1, got {args.max_iter}")
        if args.plant != "nominal" and cfg.perturbations[args.plant].setpoint_loss > 0.0:
            raise ValueError(f"plant {args.plant!r} loses setpoints on the link; the floor's command has no link")
        params = base if args.plant == "nominal" else cfg.perturbations[args.plant].apply(base)
        floor = step_floor(cfg, params, load_environment(args.environment), knot_s=args.knot_s,
                           window_s=args.window_s, max_iter=args.max_iter, from_hover=args.from_hover)
    except ValueError as exc:
        print(f"esaf2c-study floor: {exc}", file=sys.stderr)
        return 2
    doc = floor_report(floor)
    r = floor.rmse_m
    start = " from hover" if args.from_hover else ""
    print(f"step floor on plant {args.plant}{start}: RMSE x {r['x']:.4f} m, y {r['y']:.4f} m (sum of squares "
          f"{doc['xy_sum_of_squares_m2']:.5f} m^2; straight at the norm limit, no vehicle: "
          f"{doc['kinematic_xy_sum_of_squares_m2']:.5f}); {floor.iterations} iterations, {floor.message}")
    if args.json:
        try:
            Path(args.json).write_text(json.dumps(doc, indent=1) + "\n")
        except OSError as exc:
            print(f"esaf2c-study floor: cannot write the output: {exc}", file=sys.stderr)
            return 2
    return 0
