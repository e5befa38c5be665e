"""The tuner's CMA-ES search: it minimises, it keeps to its budget and its seed, and it flies the real cost."""

from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from esaf2c_offboard.control import AXES, ESAF2CConfig
from sim_bridge.study import tune
from sim_bridge.study.config import StudyConfig, load_study_config
from sim_bridge.world.environment import load_environment
from sim_bridge.world.params import load_vehicle_params

TINY_TOML = """
[timing]
duration_s = 1.0
dt_s = 0.01
split_s = 0.5
[seeds]
train_first = 50000
train_count = 1
[tune]
case = "disturbance"
budget = 6
population = 4
sigma0 = 0.3
[tune.ranges.esaf2c]
lam = { low = 0.5, high = 20.0, log = true }
beta = { low = 0.01, high = 0.5, log = true }
set_plateau = { low = 0.0, high = 3.0 }
"""


def _quadratic(targets: dict[str, np.ndarray], calls: list[int]) -> Any:
    """A cost of each key's squared distance to its target, recording each generation's size."""
    def cost(batch: list[dict[str, np.ndarray]]) -> np.ndarray:
        calls.append(len(batch))
        return np.array([[float(np.sum((p[k] - t) ** 2)) for k, t in targets.items()] for p in batch])
    return cost


def test_cma_search_finds_each_keys_minimum_of_a_quadratic_also_near_a_bound():
    targets = {"x": np.array([0.2, 0.7, 0.5, 0.9]), "y": np.array([0.8, 0.1, 0.97, 0.3])}
    starts = {k: np.full(4, 0.5) for k in targets}
    found = tune.cma_search(starts, 160, 8, 0.2, 3, _quadratic(targets, []))
    for k, t in targets.items():
        points, costs = found[k]
        best = points[int(np.argmin(costs))]
        assert np.max(np.abs(best - t)) < 0.03
        assert costs.min() < 1e-3
        assert np.all(points >= 0.0) and np.all(points <= 1.0)


def test_cma_search_beats_its_own_first_generation_by_far_on_a_quadratic():
    targets = {"z": np.array([0.3, 0.6, 0.4, 0.75, 0.2, 0.55])}
    _, costs = tune.cma_search({"z": np.full(6, 0.5)}, 64, 8, 0.2, 11, _quadratic(targets, []))["z"]
    assert costs.min() < 0.1 * costs[:8].min()


@pytest.mark.parametrize("budget, generations", [(5, [4, 1]), (8, [4, 4]), (13, [4, 4, 4, 1]), (3, [3])])
def test_cma_search_flies_exactly_the_budget_in_generations_of_the_population(budget, generations):
    calls: list[int] = []
    found = tune.cma_search({"x": np.full(3, 0.5)}, budget, 4, 0.2, 1, _quadratic({"x": np.zeros(3)}, calls))
    assert calls == generations
    assert found["x"][0].shape == (budget, 3) and found["x"][1].shape == (budget,)


def test_cma_search_is_deterministic_for_a_seed_and_not_across_seeds():
    targets = {"x": np.array([0.2, 0.4]), "y": np.array([0.6, 0.6])}
    starts = {k: np.array([0.5, 0.5]) for k in targets}

    def run(seed: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        return tune.cma_search(starts, 20, 4, 0.2, seed, _quadratic(targets, []))

    a, b, c = run(7), run(7), run(8)
    for k in targets:
        np.testing.assert_array_equal(a[k][0], b[k][0])
        np.testing.assert_array_equal(a[k][1], b[k][1])
        assert not np.array_equal(a[k][0], c[k][0])
    assert not np.array_equal(a["x"][0], a["y"][0])   # each key its own stream: x and y do not fly the same sets


def test_cma_search_starts_at_the_start_with_the_given_step():
    start = np.array([0.1, 0.5, 0.8])
    points, _ = tune.cma_search({"x": start}, 8, 8, 1e-3, 5, _quadratic({"x": np.zeros(3)}, []))["x"]
    assert np.max(np.abs(points - start)) < 0.01


def test_a_nan_cost_loses_and_the_search_goes_on():
    def cost(batch: list[dict[str, np.ndarray]]) -> np.ndarray:
        return np.array([[np.nan if p["x"][0] > 0.5 else float(np.sum(p["x"] ** 2))] for p in batch])

    points, costs = tune.cma_search({"x": np.full(2, 0.5)}, 24, 4, 0.2, 2, cost)["x"]
    assert np.isinf(costs[points[:, 0] > 0.5]).all()
    assert np.isfinite(costs.min()) and points[int(np.argmin(costs)), 0] <= 0.5


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[StudyConfig, Any, Any, dict[str, Any]]:
    path: Path = tmp_path_factory.mktemp("tune") / "study.toml"
    path.write_text(TINY_TOML)
    cfg = load_study_config(path)
    params = load_vehicle_params()
    return cfg, params, load_environment(), tune.tuning_plants(cfg, params, ["nominal"])


@pytest.fixture(scope="module")
def tiny_result(tiny: tuple[StudyConfig, Any, Any, dict[str, Any]]) -> dict[str, Any]:
    cfg, params, env, plants = tiny
    return tune.tune(cfg, "esaf2c", 6, "disturbance", params, env, plants=plants)


def test_a_tiny_tune_returns_values_inside_the_ranges_at_the_cost_the_evaluation_gives(tiny, tiny_result):
    cfg, _, env, plants = tiny
    r = tiny_result
    ranges = cfg.tune.ranges["esaf2c"]
    for a in AXES:
        for p, rng in ranges.items():
            assert rng.low <= r["best"][a][p] <= rng.high
        c = r["curve"][a]
        assert len(c) == 6 and all(b <= a_ for a_, b in itertools.pairwise(c)) and c[-1] == r["cost"][a]
        assert r["spread"][a]["p10"] <= r["spread"][a]["p90"]   # over the first generation's 4 sets
    # stage z's winner flown again as it was scored (x and y on the built-in start): the current cost function's
    z_won = {a: (r["params"]["z"] if a == "z" else dataclasses.asdict(ESAF2CConfig())) for a in AXES}
    costs, rmses = tune.evaluate(cfg, "disturbance", "esaf2c", [z_won], cfg.seeds.training(), plants, env)
    assert costs[0, 2] == pytest.approx(r["cost"]["z"], rel=1e-9)
    assert rmses[0, 2] == pytest.approx(r["rmse"]["z"], rel=1e-9)
    assert r["population"] == 4 and r["sigma0"] == 0.3


def test_a_tiny_tune_through_a_dask_scheduler_flies_the_same_sets_as_here(tiny, tiny_result):
    """Two generations per stage (6 = 4 + 2), so the CMA-ES update between them is crossed too."""
    from dask.distributed import Client, LocalCluster

    cfg, params, env, plants = tiny
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as lc, \
            Client(lc.scheduler_address) as client:
        there = tune.tune(cfg, "esaf2c", 6, "disturbance", params, env, plants=plants, client=client)
    assert there["best"] == tiny_result["best"]
    assert there["curve"] == tiny_result["curve"] and there["spread"] == tiny_result["spread"]
