"""The tuner: unit-cube mapping, a tiny-budget search, the TOML it writes."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from esaf2c_offboard.control import AXES, CONFIGS, ESAF2CConfig, make_controller
from sim_bridge.study import cli, distribute, tune
from sim_bridge.study.config import TuneRange, load_controller_params, load_study_config
from sim_bridge.world.environment import load_environment
from sim_bridge.world.params import load_vehicle_params

TINY_TOML = """
[timing]
duration_s = 1.0
dt_s = 0.01
split_s = 0.5
[seeds]
train_first = 50000
train_count = 2
[tune]
case = "disturbance"
budget = 4
population = 4
[tune.ranges.esaf2c]
lam = { low = 0.5, high = 20.0, log = true }
beta = { low = 0.01, high = 0.5, log = true }
set_plateau = { low = 0.0, high = 3.0 }
[tune.ranges.pid]
kp = { low = 0.5, high = 5.0, log = true }
kd = { low = 0.01, high = 1.0 }
"""


@settings(max_examples=80, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=3, max_size=3))
def test_unit_cube_round_trip_stays_inside_the_ranges(point):
    ranges = {"a": TuneRange(0.01, 100.0, True), "b": TuneRange(-1.0, 2.0, False), "c": TuneRange(1e-3, 1e-1, True)}
    values = tune.from_unit(ranges, np.array(point))
    for name, r in ranges.items():
        assert r.low - 1e-12 <= values[name] <= r.high + 1e-12
    np.testing.assert_allclose(tune.to_unit(ranges, values), point, atol=1e-9)


def test_a_start_outside_its_range_counts_as_its_nearest_bound():
    ranges = {"tau_d": TuneRange(0.001, 0.5, True), "kd": TuneRange(0.01, 1.0, False)}
    np.testing.assert_array_equal(tune.to_unit(ranges, {"tau_d": 0.0, "kd": 3.0}), [0.0, 1.0])


def test_every_controller_starts_inside_the_shipped_ranges_from_its_built_in_values():
    """``esaf2c-study tune`` without ``--params`` starts at the built-in values (PID's tau_d = 0 failed: log 0)."""
    cfg = load_study_config()
    for name, ranges in cfg.tune.ranges.items():
        point = tune.to_unit(ranges, dataclasses.asdict(CONFIGS[name]()))
        assert point.shape == (len(ranges),) and ((point >= 0.0) & (point <= 1.0)).all(), name


def test_log_range_midpoint_is_the_geometric_mean():
    values = tune.from_unit({"k": TuneRange(0.1, 10.0, True)}, np.array([0.5]))
    assert values["k"] == pytest.approx(1.0)


def test_a_search_that_flies_its_start_never_returns_a_point_costlier_than_the_start():
    # a bowl whose start sits near its bottom: the Gaussian around it seldom lands nearer, the start flown first does
    start = np.array([0.52, 0.47])

    def cost(points):
        return np.array([[float(np.sum((p["x"] - 0.5) ** 2))] for p in points])

    plain = tune.cma_search({"x": start}, 8, 4, 0.3, 1, cost)
    flown = tune.cma_search({"x": start}, 8, 4, 0.3, 1, cost, fly_start=True)
    at_start = float(np.sum((start - 0.5) ** 2))
    assert np.array_equal(flown["x"][0][0], start)
    assert flown["x"][1][0] == pytest.approx(at_start)
    assert flown["x"][1].min() <= at_start
    assert plain["x"][1].min() > at_start   # without it the search lost its start: what fly_start is for


def _tune_cli(tmp_path: Path, *extra: str) -> tuple[int, Path]:
    """``esaf2c-study tune`` on the tiny study config for esaf2c, at its ``tune.budget`` (4, no ``--budget``):
    (exit code, output TOML)."""
    cfg_path = tmp_path / "study.toml"
    cfg_path.write_text(TINY_TOML)
    out = tmp_path / "tuned.toml"
    parser = argparse.ArgumentParser()
    cli.add_tune_arguments(parser)
    args = ["--controller", "esaf2c", "--config", str(cfg_path), "--out", str(out),
            "--json", str(tmp_path / "t.json"), "--no-progress", "--workers", "0", *extra]
    return cli.tune_main(parser.parse_args(args)), out


def test_tiny_budget_tune_returns_parameters_in_range_and_a_toml_that_loads(tmp_path: Path):
    rc, out = _tune_cli(tmp_path)
    assert rc == 0
    result = json.loads((tmp_path / "t.json").read_text())
    ranges = load_study_config(tmp_path / "study.toml").tune.ranges["esaf2c"]
    assert result["seeds"] == [50000, 50001]
    for axis in AXES:
        for name, r in ranges.items():
            assert r.low <= result["best"][axis][name] <= r.high
        assert 0.0 < result["cost"][axis] < 2.0
        assert result["spread"][axis]["p10"] <= result["spread"][axis]["p90"]
    text = out.read_text()
    assert text.startswith("# Tuned by `esaf2c-study tune --controller esaf2c --budget 4 --case disturbance --config ")
    loaded = load_controller_params(out)
    assert loaded["esaf2c"]["z"]["lam"] == pytest.approx(result["best"]["z"]["lam"], rel=1e-3)   # 4 digits
    assert set(loaded["esaf2c"]["x"]) == set(result["params"]["x"])   # every parameter: it flies as it is
    c = make_controller("esaf2c", "x", **loaded["esaf2c"]["x"])
    assert math.isfinite(c.update(0.5, 0.0, 0.01))


def test_without_the_chattering_weight_the_best_rmse_beats_every_random_set(tmp_path: Path):
    cfg_path = tmp_path / "study.toml"
    weights = "tv_weight_s = 0.0\nlimit_weight_m = 0.0\ncalm_weight = 0.0"
    cfg_path.write_text(TINY_TOML.replace("population = 4", "population = 4\n" + weights))
    cfg = load_study_config(cfg_path)
    params = load_vehicle_params()
    result = tune.tune(cfg, "pid", 4, "disturbance", params, load_environment(),
                       plants=tune.tuning_plants(cfg, params, ["nominal"]))   # one plant: the worst is the mean
    for axis in AXES:
        assert result["cost"][axis] == result["rmse"][axis]
        assert result["rmse"][axis] <= result["spread"][axis]["p10"] + 1e-12
    assert set(result["on_bound"]) == set(AXES)


def test_the_calm_term_costs_a_dead_zone_that_holds_the_vehicle_off_its_target_in_calm_air(tmp_path: Path):
    (tmp_path / "study.toml").write_text("[timing]\nduration_s = 10.0\ndt_s = 0.01\nsplit_s = 7.0\n")
    cfg = load_study_config(tmp_path / "study.toml")
    without = dataclasses.replace(cfg, tune=dataclasses.replace(cfg.tune, calm_weight=0.0))
    args = ("disturbance", "esaf2c", [{a: {"deadzone": dz} for a in AXES} for dz in (0.01, 0.3)], [50000],
            {"nominal": load_vehicle_params()}, load_environment())
    calm = tune.evaluate(cfg, *args)[0] - tune.evaluate(without, *args)[0]   # (sets, axes), m
    assert np.all(calm > 0.0)
    # x and y settle inside 7 s; a 0.3 m/s dead zone holds them centimetres off (the calm term 0.09 against 0.015 m
    # at 0.01 m/s, most of which is the approach's share at the limit)
    assert np.all(calm[1, :2] > calm[0, :2] + 0.03)


def test_a_calm_case_the_config_lacks_is_named_before_any_flight():
    cfg = load_study_config(None)
    cfg = dataclasses.replace(cfg, cases={"disturbance": cfg.cases["disturbance"]})
    with pytest.raises(ValueError, match=r"tune.calm_case: 'nominal' is not one of the cases disturbance"):
        tune.tune(cfg, "pid", 4, "disturbance", load_vehicle_params(), load_environment())


@pytest.mark.parametrize("argv, needle", [
    (["--controller", "lqr", "--budget", "4"], "lqr"),
    (["--controller", "pid", "--budget", "1"], "budget"),
    (["--controller", "pid", "--budget", "4", "--case", "storm"], "storm"),
    (["--controller", "pid", "--budget", "4", "--population", "3"], "--population 3: at least 4"),
])
def test_tune_rejects_bad_input_with_exit_2(argv, needle, capsys):
    parser = argparse.ArgumentParser()
    cli.add_tune_arguments(parser)
    assert cli.tune_main(parser.parse_args(argv + ["--no-progress", "--workers", "0"])) == 2
    assert needle in capsys.readouterr().err


def test_fixed_parameters_stay_at_their_start_and_the_command_line_says_so(tmp_path: Path):
    rc, out = _tune_cli(tmp_path, "--fix", "beta")
    assert rc == 0
    result = json.loads((tmp_path / "t.json").read_text())
    assert set(result["ranges"]) == {"lam", "set_plateau"}
    loaded = load_controller_params(out)["esaf2c"]
    assert all(loaded[a]["beta"] == ESAF2CConfig().beta for a in AXES)   # beta: its built-in start
    assert re.match(r"# Tuned by `esaf2c-study tune --controller esaf2c --budget 4 --case disturbance --config \S+ "
                    r"--fix beta`", out.read_text())


def test_the_population_flag_sets_the_generation_size_and_the_header_says_so(tmp_path: Path):
    rc, out = _tune_cli(tmp_path, "--population", "5", "--budget", "10")
    assert rc == 0
    result = json.loads((tmp_path / "t.json").read_text())
    assert result["population"] == 5 and len(result["curve"]["x"]) == 10   # the config says 4
    assert out.read_text().startswith("# Tuned by `esaf2c-study tune --controller esaf2c --budget 10 --population 5 "
                                      "--case disturbance")


@pytest.mark.parametrize("fix, message", [("delta", r"--fix delta: not searched for esaf2c"),
                                          ("lam,beta,set_plateau", r"--fix leaves nothing to search")])
def test_fixing_an_unsearched_or_every_parameter_is_refused_with_exit_2(tmp_path: Path, capsys, fix, message):
    rc, _ = _tune_cli(tmp_path, "--fix", fix)
    assert rc == 2
    assert re.search(message, capsys.readouterr().err)


def test_tune_gives_the_same_values_through_a_dask_scheduler_as_here(tmp_path: Path):
    """One task here, or cut into tasks over two worker processes behind a scheduler address: same numbers."""
    from dask.distributed import Client, LocalCluster

    cfg_path = tmp_path / "study.toml"
    cfg_path.write_text(TINY_TOML)
    cfg = load_study_config(cfg_path)
    params, env = load_vehicle_params(), load_environment()
    plants = tune.tuning_plants(cfg, params, ["nominal", "lossy"])
    here = tune.tune(cfg, "esaf2c", 4, "disturbance", params, env, plants=plants)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as lc, \
            Client(lc.scheduler_address) as client:
        there = tune.tune(cfg, "esaf2c", 4, "disturbance", params, env, plants=plants, client=client)
    assert there["best"] == here["best"] and there["cost"] == here["cost"] and there["curve"] == here["curve"]
    assert here["plants"] == ["nominal", "lossy"]
    for a in AXES:   # the curve is the best so far: it never rises, and it ends at the winner's cost
        c = here["curve"][a]
        assert len(c) == 4 and all(b <= a_ for a_, b in zip(c, c[1:])) and c[-1] == here["cost"][a]


def test_an_unreachable_scheduler_is_a_clear_exit_2(tmp_path: Path, capsys, monkeypatch):
    monkeypatch.setattr(distribute, "CONNECT_TIMEOUT_S", 2.0)   # the real connection attempt, sooner given up
    rc, _ = _tune_cli(tmp_path, "--scheduler", "tcp://127.0.0.1:9")
    assert rc == 2
    assert "cannot reach the Dask scheduler" in capsys.readouterr().err
