"""``esaf2c-study bench``: speed figures of the fuzzy core and the controllers, medians of repeated runs.

The selected suites run ``--runs`` times (3 by default) one after the other; each figure printed is the
median of those runs with its spread (max - min). ``--table FILE`` writes them as a dated Markdown table
with the machine and the commit, so the docs need not carry run-by-run figures.

Each figure is a median over repeats of the mean time per call (microseconds unless the
name says ``_ns_``). pyit2fls 0.9.0 is timed in the same run on the same inputs, alternating
with ours repeat by repeat so that machine load hits both alike; a ratio is the median of the
per-repeat ratios. Other modules add figures in two ways: :func:`register` a suite here,
or be listed in :data:`SUITES` as a module with ``suite(quick: bool) -> dict[str, float]``
and optionally ``FIGURES`` (the names it produces, for ``--only``); a missing module is
skipped with a warning.
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import inspect
import json
import logging
import math
import os
import platform
import random
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from esaf2c_offboard.control import make_batch_controller, make_controller
from esaf2c_offboard.fuzzy import (
    N_PARAMS,
    RuleBase,
    consequents,
    it2_evaluate,
    type_reduce,
)
from esaf2c_offboard.fuzzy.reduce import eiasc

log = logging.getLogger(__name__)

_Case = TypeVar("_Case")
_TheirCase = TypeVar("_TheirCase")

Suite = Callable[[bool], dict[str, float]]

#: modules of other engineers, each with ``suite(quick: bool) -> dict[str, float]``.
SUITES = ["sim_bridge.bench.study", "sim_bridge.bench.app", "sim_bridge.bench.memory", "sim_bridge.bench.swarm",
          "sim_bridge.bench.avoidance", "sim_bridge.bench.tune", "sim_bridge.bench.twins"]

#: figure -> (comparison, bound) it should meet; printed next to the value. The app's, the study's and the swarm's
#: are those of a 2-core machine of the kind the speed work measured on (docs/speed.md); the swarm's latency at
#: N = 50.
TARGETS: dict[str, tuple[str, float]] = {
    "esaf2c_axis_update_us": ("<=", 25.0),
    "batch_axis_update_ns_per_system": ("<=", 1000.0),
    "eiasc_speedup_vs_pyit2fls": (">=", 3.0),
    "eiasc_core_speedup_vs_pyit2fls": (">=", 3.0),
    "it2_eval_speedup_vs_pyit2fls": (">=", 5.0),
    "study_full_s": ("<=", 50.0),
    "tune_robust_s": ("<=", 900.0),
    "sim_realtime_factor": (">=", 40.0),
    "app_latency_p50_us": ("<=", 300.0),
    "app_latency_p99_us": ("<=", 1000.0),
    "app_max_rate_hz": (">=", 500.0),
    "first_flight_missed_pct": ("<=", 1.0),
    "swarm_vehicles_100hz": (">=", 100.0),
    "swarm_latency_p99_us": ("<=", 3000.0),
}

#: ratio figure -> (numerator, denominator); used when a suite did not measure the ratio itself
#: (the core suite does: median of per-repeat ratios of interleaved timings).
RATIOS = {
    "eiasc_speedup_vs_pyit2fls": ("pyit2fls_eiasc_us", "type_reduce_eiasc_us"),
    "it2_eval_speedup_vs_pyit2fls": ("pyit2fls_it2_eval_us", "it2_eval_us"),
}

_REGISTRY: dict[str, Suite] = {}
_FIGURES: dict[str, tuple[str, ...]] = {}
_CASES = 64


def register(name: str, suite: Suite, figures: tuple[str, ...] = ()) -> None:
    """Add a suite under ``name``; ``figures`` (the names it produces, optional) lets ``--only`` skip it cheaply."""
    if name in _REGISTRY:
        raise ValueError(f"bench suite {name!r} is already registered")
    _REGISTRY[name] = suite
    _FIGURES[name] = tuple(figures)


def median_us(fn: Callable[[_Case], object], cases: list[_Case], repeats: int, loops: int) -> float:
    """Median over ``repeats`` of the mean time of ``fn(case)`` over ``loops`` passes of ``cases``, us."""
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for _ in range(loops):
            for case in cases:
                fn(case)
        samples.append((time.perf_counter_ns() - t0) / (loops * len(cases)) / 1e3)
    return statistics.median(samples)


def _repeats(quick: bool) -> tuple[int, int]:
    """(repeats, loops) for quick or full runs."""
    return (3, 1) if quick else (15, 20)


def interleaved_us(ours: Callable[[_Case], object], ours_cases: list[_Case], theirs: Callable[[_TheirCase], object],
                   theirs_cases: list[_TheirCase], repeats: int, loops: int) -> tuple[float, float, float]:
    """Medians of two timings taken alternately (so machine load hits both alike) and the median ratio theirs/ours."""
    a, b, r = [], [], []
    for _ in range(repeats):
        ta = median_us(ours, ours_cases, 1, loops)
        tb = median_us(theirs, theirs_cases, 1, loops)
        a.append(ta)
        b.append(tb)
        r.append(tb / ta)
    return statistics.median(a), statistics.median(b), statistics.median(r)


def _random_params(rng: random.Random) -> list[float]:
    """54 consequent coefficients of a plausible learned controller."""
    return [rng.uniform(-1.0, 1.0) for _ in range(N_PARAMS)]


def _inputs(rng: random.Random) -> list[tuple[float, float]]:
    """Error / rate pairs (m, m/s) spread over the universe, most near the origin as in flight."""
    return [(rng.gauss(0.0, 1.5), rng.gauss(0.0, 1.0)) for _ in range(_CASES)]


def _reducer_cases(seed: int = 1) -> list[tuple[list[float], list[float], list[float], list[float]]]:
    """M = 9 type-reduction inputs (f_lower, f_upper, y_left, y_right) from the rule base at random points."""
    rng = random.Random(seed)
    rb = RuleBase()
    cases = []
    for e, edot in _inputs(rng):
        e = rb.partition.clamp(e)
        edot = rb.partition.clamp(edot)
        fl, fu = rb.firing(e, edot)
        yl, yr = consequents(_random_params(rng), e, edot)
        cases.append((fl, fu, yl, yr))
    return cases


def _pyit2fls_sets(rb: RuleBase) -> list[tuple[list[float], list[float]]]:
    """Our N, Z, P sets as pyit2fls ``trapezoid_mf`` parameters (lower, upper), equal on the universe."""
    u = rb.partition.universe
    b = rb.partition.half_width
    d = rb.partition.plateau
    out = []
    for m in (-u, 0.0, u):
        lower = [m - b, m, m, m + b, 1.0]
        upper = [m - b, m - d, m + d, m + b, 1.0]
        out.append((lower, upper))
    return out


def pyit2fls_it2_evaluate(rb: RuleBase, params: list[float], e: float, edot: float) -> float:
    """The same whole 9-rule evaluation as :func:`it2_evaluate` built from pyit2fls 0.9.0 parts.

    ``trapezoid_mf`` for the memberships, ``product_t_norm`` for the firing, ``EIASC_algorithm``
    for the type reduction, then eq. (11); inputs clamped to the universe as ours are.
    """
    from pyit2fls import EIASC_algorithm, product_t_norm, trapezoid_mf

    e = rb.partition.clamp(e)
    edot = rb.partition.clamp(edot)
    sets = _pyit2fls_sets(rb)
    xe = np.array([e])
    xd = np.array([edot])
    me = [(trapezoid_mf(xe, lo), trapezoid_mf(xe, up)) for lo, up in sets]
    md = [(trapezoid_mf(xd, lo), trapezoid_mf(xd, up)) for lo, up in sets]
    yl, yr = consequents(params, e, edot)
    rows = []
    for i in range(3):
        for j in range(3):
            k = 3 * i + j
            rows.append([yl[k], yr[k], product_t_norm(me[i][0], md[j][0])[0], product_t_norm(me[i][1], md[j][1])[0]])
    y_l, y_r = EIASC_algorithm(np.array(rows))
    return 0.5 * (float(y_l) + float(y_r))


def core_suite(quick: bool) -> dict[str, float]:
    """This module's own figures: axis update, type reduction, whole evaluation, batch, and pyit2fls's.

    ``type_reduce_eiasc_us`` is the checked public entry (conversion, validation, sorting);
    ``eiasc_core_us`` is the unchecked EIASC the controllers call, which does the same work as
    pyit2fls's ``EIASC_algorithm`` (that one validates nothing); both are compared with it.
    """
    repeats, loops = _repeats(quick)
    rng = random.Random(0)
    out: dict[str, float] = {}

    controller = make_controller("esaf2c", "x")
    pairs = _inputs(rng)
    for e, edot in pairs:
        controller.update(e, edot, 0.01)
    out["esaf2c_axis_update_us"] = median_us(lambda p: controller.update(p[0], p[1], 0.01), pairs, repeats, loops)

    cases = _reducer_cases()
    out["type_reduce_km_us"] = median_us(lambda c: type_reduce(*c, method="km"), cases, repeats, loops)
    rb = RuleBase()
    params = _random_params(rng)

    n = 1000
    batch = make_batch_controller("esaf2c", "x", n)
    e_batch = np.array([rng.gauss(0.0, 1.5) for _ in range(n)])
    edot_batch = np.array([rng.gauss(0.0, 1.0) for _ in range(n)])
    batch.update(e_batch, edot_batch, 0.01)
    per_call_us = median_us(lambda _: batch.update(e_batch, edot_batch, 0.01), [None], repeats, max(3, loops))
    out["batch_axis_update_ns_per_system"] = per_call_us * 1e3 / n

    try:
        from pyit2fls import EIASC_algorithm
    except ImportError:
        log.warning("pyit2fls is not installed: its figures and the ratios are skipped")
        out["type_reduce_eiasc_us"] = median_us(lambda c: type_reduce(*c, method="eiasc"), cases, repeats, loops)
        out["it2_eval_us"] = median_us(lambda p: it2_evaluate(rb, params, p[0], p[1]), pairs, repeats, loops)
        return out
    arrays = [np.array([[yl[i], yr[i], fl[i], fu[i]] for i in range(9)]) for fl, fu, yl, yr in cases]
    ours, theirs, ratio = interleaved_us(lambda c: type_reduce(*c, method="eiasc"), cases, EIASC_algorithm, arrays,
                                         repeats, loops)
    out["type_reduce_eiasc_us"] = ours
    out["pyit2fls_eiasc_us"] = theirs
    out["eiasc_speedup_vs_pyit2fls"] = ratio
    ours, theirs, ratio = interleaved_us(lambda c: eiasc(*c), cases, EIASC_algorithm, arrays, repeats, loops)
    out["eiasc_core_us"] = ours
    out["eiasc_core_speedup_vs_pyit2fls"] = ratio
    ours, theirs, ratio = interleaved_us(lambda p: it2_evaluate(rb, params, p[0], p[1]), pairs,
                                         lambda p: pyit2fls_it2_evaluate(rb, params, p[0], p[1]), pairs,
                                         repeats, max(1, loops // 4))
    out["it2_eval_us"] = ours
    out["pyit2fls_it2_eval_us"] = theirs
    out["it2_eval_speedup_vs_pyit2fls"] = ratio
    return out


CORE_FIGURES = ("esaf2c_axis_update_us", "type_reduce_eiasc_us", "type_reduce_km_us", "it2_eval_us",
                "batch_axis_update_ns_per_system", "pyit2fls_eiasc_us", "pyit2fls_it2_eval_us",
                "eiasc_speedup_vs_pyit2fls", "it2_eval_speedup_vs_pyit2fls", "eiasc_core_us",
                "eiasc_core_speedup_vs_pyit2fls")
register("core", core_suite, CORE_FIGURES)


def _external_suites() -> dict[str, tuple[Suite, tuple[str, ...]]]:
    """The importable suites of :data:`SUITES` with their optional ``FIGURES`` names; a missing one is skipped."""
    found = {}
    for module_name in SUITES:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name is not None and module_name.startswith(exc.name):
                log.warning("bench suite %s is not available yet, skipped", module_name)
                continue
            raise
        found[module_name] = (module.suite, tuple(getattr(module, "FIGURES", ())))
    return found


def run(quick: bool = False, only: str | None = None) -> dict[str, float]:
    """All figures, or those whose figure or suite name starts with ``only``; plus the ratios of those present.

    A suite whose name matches runs whole; otherwise it runs only when one of the figure
    names it declares (``register(..., figures)`` or a module's ``FIGURES``) matches, and
    only its matching figures are kept (a suite with an ``only`` keyword is handed the prefix, to skip the
    work of the others). A suite that declares none is selected by name only.
    """
    suites = {name: (suite, _FIGURES.get(name, ())) for name, suite in _REGISTRY.items()}
    for name, (suite, names) in _external_suites().items():
        suites[name] = (suite, names)
    figures: dict[str, float] = {}
    for name, (suite, names) in suites.items():
        if not only or name.startswith(only):
            figures.update(suite(quick))
        elif any(n.startswith(only) for n in names):
            takes_only: Any = suite   # a suite may take ``only`` beyond the ``Suite`` signature
            picked = takes_only(quick, only=only) if "only" in inspect.signature(suite).parameters else suite(quick)
            figures.update({k: v for k, v in picked.items() if k.startswith(only)})
    for ratio, (num, den) in RATIOS.items():
        if ratio not in figures and num in figures and den in figures:
            figures[ratio] = figures[num] / figures[den]
    for key, value in figures.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"bench figure {key} is not a finite number: {value!r}")
    return figures


def run_repeated(runs: int, quick: bool = False, only: str | None = None) -> list[dict[str, float]]:
    """:func:`run` ``runs`` times, one after the other (each run all its suites, so machine load spreads alike)."""
    return [run(quick=quick, only=only) for _ in range(runs)]


def summarise(runs: list[dict[str, float]]) -> dict[str, tuple[float, float]]:
    """Figure -> (median, spread) over the runs; the spread is max - min, 0 for one run.

    Decision: the spread is the range, not a standard deviation: with three runs it is what a reader checks
    (did one run differ?) and needs no distribution assumed.
    """
    values: dict[str, list[float]] = {}
    for figures in runs:
        for key, value in figures.items():
            values.setdefault(key, []).append(float(value))
    return {key: (statistics.median(v), max(v) - min(v)) for key, v in values.items()}


def _target(key: str, value: float) -> tuple[str, str]:
    """(``"<= 25"``, ``"ok"`` or ``"MISSED"``) for a figure with a target, else two empty strings."""
    if key not in TARGETS:
        return "", ""
    op, bound = TARGETS[key]
    ok = value <= bound if op == "<=" else value >= bound
    return f"{op} {bound:g}", "ok" if ok else "MISSED"


def format_table(summary: dict[str, tuple[float, float]]) -> str:
    """The figures (median, spread) as an aligned text table with their targets."""
    width = max((len(k) for k in summary), default=10)
    lines = [f"{'figure':<{width}}  {'median':>12}  {'spread':>10}  target"]
    for key in sorted(summary):
        median, spread = summary[key]
        bound, verdict = _target(key, median)
        lines.append(f"{key:<{width}}  {median:>12.3f}  {spread:>10.3f}  {bound}  {verdict}".rstrip())
    return "\n".join(lines)


def git_commit(where: Path) -> str | None:
    """The commit checked out at ``where`` (with ``+local changes`` when the tree differs), or None outside git."""
    def git(*argv: str) -> str | None:
        try:
            done = subprocess.run(["git", "-C", str(where), *argv], capture_output=True, text=True, timeout=10,
                                  check=False)
        except (OSError, subprocess.SubprocessError):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    if not commit:
        return None
    return commit + (" +local changes" if git("status", "--porcelain", "--untracked-files=no") else "")


def machine() -> dict[str, str]:
    """What the figures were measured on: platform, CPU count, processor, Python."""
    return {"platform": platform.platform(), "cpus": str(os.cpu_count() or "unknown"),
            "processor": platform.processor() or platform.machine(), "python": platform.python_version()}


def format_markdown(summary: dict[str, tuple[float, float]], runs: int, quick: bool, when: datetime.datetime,
                    host: dict[str, str], commit: str | None) -> str:
    """The dated Markdown table ``--table`` writes: when, on what, which code, then median and spread per figure."""
    lines = ["# esaf2c-study bench", "",
             f"- date: {when.strftime('%Y-%m-%d %H:%M %Z').strip()}",
             f"- machine: {host['platform']}, {host['cpus']} CPUs, {host['processor']}, Python {host['python']}",
             f"- commit: {commit or 'unknown (not a git checkout)'}",
             (f"- runs: {runs}{' (quick: few repeats, noisy)' if quick else ''}; median and spread (max - min) "
              "over the runs"), "",
             "| figure | median | spread | target | |",
             "|---|---:|---:|---|---|"]
    for key in sorted(summary):
        median, spread = summary[key]
        bound, verdict = _target(key, median)
        lines.append(f"| `{key}` | {median:.3f} | {spread:.3f} | {bound} | {verdict} |")
    return "\n".join(lines) + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``bench`` subcommand's options."""
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the figures (medians) as a JSON object")
    parser.add_argument("--table", type=Path, metavar="FILE",
                        help="also write a dated Markdown table: date, machine, commit, median and spread per figure")
    parser.add_argument("--runs", type=int, default=3, metavar="N",
                        help="run the selected suites N times, one after the other; each figure is their median "
                             "(default 3)")
    parser.add_argument("--quick", action="store_true", help="few repeats (smoke test, numbers are noisy)")
    parser.add_argument("--only", metavar="PREFIX", help="only the figures or suites whose name starts with PREFIX")


def main(args: argparse.Namespace) -> int:
    """Run the benchmarks, print the table (stdout), write the JSON and the Markdown table.

    Exit 2 when ``--only`` matches nothing or ``--runs`` is below 1.
    """
    if args.runs < 1:
        sys.stderr.write(f"bench: --runs must be at least 1, got {args.runs}\n")
        return 2
    summary = summarise(run_repeated(args.runs, quick=args.quick, only=args.only))
    if not summary:
        sys.stderr.write(f"bench: no figure matches --only {args.only!r}\n")
        return 2
    print(format_table(summary))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        medians = {key: median for key, (median, _) in summary.items()}
        args.json.write_text(json.dumps(medians, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    if args.table is not None:
        args.table.parent.mkdir(parents=True, exist_ok=True)
        text = format_markdown(summary, args.runs, args.quick, datetime.datetime.now(datetime.UTC),
                               machine(), git_commit(Path(__file__).resolve().parent))
        args.table.write_text(text, encoding="utf-8")
    return 0
