"""``esaf2c-study run`` and ``esaf2c-study tune``: their options and what they do (``sim_bridge.cli`` dispatches)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

from esaf2c_offboard.control import AXES
from sim_bridge.study.config import CONTROLLERS, TUNED_PARAMS, load_controller_params, load_study_config
from sim_bridge.study.report import format_robustness, format_table, robustness_summary, to_json, write_csv
from sim_bridge.study.run import run_study
from sim_bridge.study.tune import tune, tuned_toml
from sim_bridge.world.environment import load_environment
from sim_bridge.world.params import load_vehicle_params

log = logging.getLogger(__name__)


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``esaf2c-study run``."""
    parser.add_argument("--case", default="disturbance", help="nominal, sine, disturbance or noise (or 'all')")
    parser.add_argument("--seeds", type=int, default=10, help="evaluation seeds per controller")
    parser.add_argument("--controllers", default=",".join(CONTROLLERS), help="comma list of controllers")
    parser.add_argument("--plant", default="nominal",
                        help="comma list: nominal and/or perturbations from the config, or 'all'")
    parser.add_argument("--config", default=None, help="study TOML (default configs/study.toml)")
    parser.add_argument("--params", default=str(TUNED_PARAMS),
                        help="controller parameters TOML ([name.axis] tables); default: the tuner's output "
                             "shipped as sim_bridge/study/data/tuned.toml")
    parser.add_argument("--vehicle", default=None, help="vehicle parameters TOML (default: the plant's)")
    parser.add_argument("--environment", default=None, help="environment TOML (default: the plant's)")
    parser.add_argument("--json", default=None, help="write the report JSON here")
    parser.add_argument("--csv", default=None, help="write the long-form table CSV here")
    parser.add_argument("--plots", default=None, help="write PNG figures into this directory")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_main(args: argparse.Namespace) -> int:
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
        cfg.seeds.evaluation(args.seeds)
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
    parser.add_argument("--controller", required=True, help=f"one of {', '.join(CONTROLLERS)}")
    parser.add_argument("--budget", type=int, required=True, help="parameter sets tried per axis")
    parser.add_argument("--case", default=None, help="case to tune on (default: the config's tune.case)")
    parser.add_argument("--config", default=None, help="study TOML (default configs/study.toml)")
    parser.add_argument("--params", default=None, help="starting parameters TOML for the axes not being tuned")
    parser.add_argument("--vehicle", default=None, help="vehicle parameters TOML (default: the plant's)")
    parser.add_argument("--environment", default=None, help="environment TOML (default: the plant's)")
    parser.add_argument("--out", default=None, help="tuned TOML to write (default tuned-NAME.toml)")
    parser.add_argument("--json", default=None, help="write the search result (best, spread, bounds) as JSON")
    parser.add_argument("--fix", default="", help="comma-separated parameters kept at their starting values, "
                                                  "e.g. delta (the paper's)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def tune_main(args: argparse.Namespace) -> int:
    """Run ``esaf2c-study tune``; exit code 2 on bad input."""
    try:
        cfg = load_study_config(args.config)
        case = args.case or cfg.tune.case
        start = load_controller_params(args.params).get(args.controller, {})
        params = load_vehicle_params(args.vehicle)
        env = load_environment(args.environment)
        fixed = tuple(p.strip() for p in args.fix.split(",") if p.strip())
        result = tune(cfg, args.controller, args.budget, case, params, env, start, progress=not args.no_progress,
                      fixed=fixed)
    except ValueError as exc:
        print(f"esaf2c-study tune: {exc}", file=sys.stderr)
        return 2
    command = f"esaf2c-study tune --controller {args.controller} --budget {args.budget} --case {case}"
    if args.vehicle:
        command += f" --vehicle {args.vehicle}"
    if fixed:
        command += f" --fix {','.join(fixed)}"
    out = Path(args.out or f"tuned-{args.controller}.toml")
    try:
        out.write_text(tuned_toml(result, command))
        if args.json:
            Path(args.json).write_text(json.dumps(result, indent=1))
    except OSError as exc:
        print(f"esaf2c-study tune: cannot write the output: {exc}", file=sys.stderr)
        return 2
    print(f"{args.controller} tuned on {case} ({args.budget} sets per axis, seeds {result['seeds'][0]}.."
          f"{result['seeds'][-1]}): wrote {out}")
    for a in AXES:
        sp = result["spread"][a]
        vals = ", ".join(f"{p}={v:.4g}" for p, v in result["best"][a].items())
        print(f"  {a}: RMSE {result['rmse'][a]:.4f} m (cost {result['cost'][a]:.4f})  {vals}")
        if sp["median"] is not None:
            print(f"     random sets: RMSE p10 {sp['p10']:.4f}, median {sp['median']:.4f}, p90 {sp['p90']:.4f} m; "
                  f"{100 * sp['within_10pct_of_best']:.0f}% within 10% of the best")
        if result["on_bound"][a]:
            print(f"     ON BOUND: {', '.join(result['on_bound'][a])} (widen the range)")
    return 0
