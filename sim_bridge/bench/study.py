"""Study speed figures for ``esaf2c-study bench``: the whole Monte Carlo and the scalar real-time factor.

``study_full_s``: wall time (s) of ``run`` over all four cases, four controllers, 100 seeds each,
as ``esaf2c-study run --case all --seeds 100`` flies it: its Dask tasks on a local cluster of one
worker per core, the cluster's start included (target <= 50 s on 2 cores; the paper's MATLAB needed
53.68 s for one 30 s ESAF2C run, Table 3). ``study_full_serial_s``: the same tasks one after another
in this process (``--workers 0``): one core's figure, no target.
``sim_realtime_factor``: simulated seconds per wall second of one vehicle with three ESAF2C axis
controllers on the scalar path the SITL uses, disturbance case, median of 5 seeds (target >= 40). ``quick`` uses a
2 s horizon and 4 seeds.
"""

from __future__ import annotations

import dataclasses
import statistics
import time

from sim_bridge.study.closed_loop import ControllerGroup, simulate_scalar
from sim_bridge.study.config import CONTROLLERS, load_study_config
from sim_bridge.study.distribute import cluster
from sim_bridge.study.run import run_study
from sim_bridge.world.environment import load_environment
from sim_bridge.world.params import load_vehicle_params

#: the figures :func:`suite` returns (``esaf2c-study bench --only`` matches their names)
FIGURES = ("study_full_s", "study_full_serial_s", "sim_realtime_factor")


def suite(quick: bool, only: str | None = None) -> dict[str, float]:
    """The study figures: ``study_full_s``, ``study_full_serial_s`` (s) and ``sim_realtime_factor`` (sim s / wall s);
    with ``only``, those whose name starts with it."""
    def wanted(name: str) -> bool:
        return only is None or name.startswith(only)

    cfg = load_study_config()
    seeds = 100
    if quick:
        cfg = dataclasses.replace(cfg, timing=dataclasses.replace(cfg.timing, duration_s=2.0, split_s=1.0))
        seeds = 4
    params = load_vehicle_params()
    env = load_environment()
    cases = ["nominal", "sine", "disturbance", "noise"]
    out: dict[str, float] = {}
    if wanted("study_full_s"):
        t0 = time.perf_counter()
        with cluster() as client:
            run_study(cfg, cases, CONTROLLERS, seeds, {"nominal": params}, env, client=client)
        out["study_full_s"] = time.perf_counter() - t0
    if wanted("study_full_serial_s"):
        t0 = time.perf_counter()
        run_study(cfg, cases, CONTROLLERS, seeds, {"nominal": params}, env)
        out["study_full_serial_s"] = time.perf_counter() - t0
    if wanted("sim_realtime_factor"):
        walls = []
        for seed in range(5):
            t0 = time.perf_counter()
            simulate_scalar(cfg, cfg.case("disturbance"), ControllerGroup("esaf2c", 1), seed, params, env)
            walls.append(time.perf_counter() - t0)
        out["sim_realtime_factor"] = cfg.timing.duration_s / statistics.median(walls)
    return out
