"""Study statistics, floors, config validation, the JSON/CSV report and the ``run`` CLI."""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from esaf2c_offboard.control import AXES
from esaf2c_offboard.tomlconfig import build
from sim_bridge.study import cli
from sim_bridge.study.config import (
    CONTROLLERS,
    Perturbation,
    StudyConfig,
    load_controller_params,
    load_study_config,
)
from sim_bridge.study.references import rate_limited_floor, reference_ned
from sim_bridge.study.report import paper_table2, paper_table3
from sim_bridge.study.statistics import aggregate, pick_winners
from sim_bridge.world.params import load_vehicle_params

SHORT_TOML = """
[timing]
duration_s = 1.0
dt_s = 0.01
split_s = 0.5
[cases.disturbance]
reference = "step"
wind = true
[cases.noise]
reference = "step"
wind = true
noise_powers = [1e-6, 1e-4]
[cases.sine]
reference = "sine"
"""


def run_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    cli.add_run_arguments(parser)
    return cli.run_main(parser.parse_args(argv))


def test_aggregate_gives_mean_std_and_student_t_interval():
    s = aggregate([1.0, 2.0, 3.0])
    assert s["mean"] == pytest.approx(2.0)
    assert s["std"] == pytest.approx(1.0)
    half = 4.302652729911275 / math.sqrt(3.0)
    assert s["ci95"] == pytest.approx([2.0 - half, 2.0 + half])
    assert s["n"] == 3 and s["fraction"] == 1.0


def test_aggregate_leaves_out_runs_that_never_settled():
    s = aggregate([None, 4.0, None, 6.0])
    assert s["fraction"] == 0.5 and s["n"] == 2
    assert s["mean"] == pytest.approx(5.0)
    none = aggregate([None, None])
    assert none == {"n": 0, "fraction": 0.0, "mean": None, "std": None, "ci95": None}


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=2, max_size=40))
def test_aggregate_interval_is_centred_on_the_mean_and_shrinks_with_more_seeds(values):
    s = aggregate(values)
    lo, hi = s["ci95"]
    assert lo <= s["mean"] <= hi
    assert (lo + hi) / 2 == pytest.approx(s["mean"], abs=1e-9)
    doubled = aggregate(values * 4)
    assert doubled["ci95"][1] - doubled["ci95"][0] <= hi - lo + 1e-9


def test_step_floor_matches_the_bang_bang_formula():
    t = np.arange(3000) * 0.01
    ref = np.full(t.size, 0.7)
    y = rate_limited_floor(t, ref, 0.0, 1.0)
    floor = float(np.sqrt(np.mean((ref - y) ** 2)))
    # continuous A^3 / (3 u T) plus the half-sample term A^2 dt / (2 T) of sampling before each move
    assert floor == pytest.approx(math.sqrt(0.7 ** 3 / (3 * 1.0 * 30.0) + 0.7 ** 2 * 0.01 / (2 * 30.0)), rel=1e-3)
    assert np.max(np.abs(np.diff(y))) <= 0.01 + 1e-12


@settings(max_examples=40, deadline=None)
@given(st.floats(0.1, 3.0), st.floats(0.1, 3.0))
def test_a_faster_command_limit_lowers_the_floor(slow, fast):
    t = np.arange(500) * 0.01
    ref = np.full(t.size, 1.0)
    lo, hi = sorted((slow, fast))
    r_lo = np.sqrt(np.mean((ref - rate_limited_floor(t, ref, 0.0, lo)) ** 2))
    r_hi = np.sqrt(np.mean((ref - rate_limited_floor(t, ref, 0.0, hi)) ** 2))
    assert r_hi <= r_lo + 1e-12


def test_step_reference_is_the_papers_case_1():
    cfg = load_study_config()
    t, p, v = reference_ned(cfg, "step")
    assert t.size == 3000 and t[1] - t[0] == pytest.approx(0.01)
    assert p[0].tolist() == [0.7, 0.8, -1.0]
    assert p[int(5.0 / 0.01)].tolist() == [0.7, 0.8, -1.2]
    assert p[int(5.0 / 0.01) - 1, 2] == -1.0
    assert np.all(v == 0.0)


def test_sine_reference_rate_is_the_derivative_of_its_position():
    cfg = load_study_config()
    t, p, v = reference_ned(cfg, "sine")
    np.testing.assert_allclose(np.gradient(p, t, axis=0)[1:-1], v[1:-1], atol=2e-3)
    assert -p[0, 2] == pytest.approx(cfg.reference.sine.alt_offset_m)


def test_paper_tables_come_from_the_package_data():
    t2 = paper_table2()
    assert t2["x"]["rmse"]["pid"] == 0.356
    assert t2["z"]["t_s"]["esaf2c"] == 5.84
    assert paper_table3() == {"pid": 10.16, "t1fsmc": 33.34, "it2fsmc": 56.46, "esaf2c": 53.68}


def test_shipped_study_config_equals_the_built_in_defaults():
    assert load_study_config() == StudyConfig()


def test_shipped_study_config_loads_and_keeps_training_seeds_apart():
    cfg = load_study_config()
    assert set(cfg.cases) == {"nominal", "sine", "disturbance", "noise", "tracking"}
    assert cfg.case("noise").noise_powers == (1e-6, 1e-5, 1e-4)
    assert not set(cfg.seeds.evaluation(cfg.seeds.eval_max)) & set(cfg.seeds.training())
    assert set(cfg.tune.ranges) == set(CONTROLLERS)
    assert set(cfg.perturbations) == {"mass", "rotor", "battery", "vel_loop", "latency", "latency100", "lossy",
                                      "slow_loop", "no_integral", "fast_loop", "guided"}
    assert set(cfg.tune.plants) <= {"nominal", *cfg.perturbations}


@pytest.mark.parametrize("doc, needle", [
    ({"timing": {"dt_s": -0.01}}, "timing.dt_s"),
    ({"timing": {"durations": 3}}, "durations"),
    ({"cases": {"x": {"reference": "ramp"}}}, "cases.x.reference"),
    ({"seeds": {"eval_first": 0, "eval_max": 100, "train_first": 50}}, "overlap"),
    ({"tune": {"ranges": {"pid": {"kp": {"low": 2.0, "high": 1.0}}}}}, "tune.ranges.pid.kp"),
])
def test_bad_study_config_names_the_key(doc, needle):
    with pytest.raises(ValueError, match=needle):
        build(StudyConfig, doc)


def test_winner_is_the_lowest_mean_and_settling_needs_the_most_settled_seeds():
    def s(mean, frac=1.0, half=0.005):
        return {"mean": mean, "fraction": frac, "n": 10, "std": 0.0, "ci95": [mean - half, mean + half]}
    res = {c: {a: {} for a in AXES} for c in ("pid", "esaf2c")}
    for a in AXES:
        res["pid"][a] = {"rmse": s(0.10), "t_s": s(2.0, frac=0.5)}
        res["esaf2c"][a] = {"rmse": s(0.12), "t_s": s(5.0, frac=1.0)}
    winners, signif = pick_winners(res)
    assert winners["x"]["rmse"] == "pid" and signif["x"]["rmse"]
    assert winners["y"]["t_s"] == "esaf2c"


def test_perturbation_changes_only_the_named_fields():
    base = load_vehicle_params()
    cfg = load_study_config()
    heavy = cfg.perturbations["mass"].apply(base)
    assert heavy.mass_kg == pytest.approx(1.15 * base.mass_kg)
    assert heavy.cmd_latency_s == base.cmd_latency_s
    late = cfg.perturbations["latency"].apply(base)
    assert late.cmd_latency_s == pytest.approx(base.cmd_latency_s + 0.05)
    assert cfg.perturbations["rotor"].apply(base).rotor_thrust_scale == (0.9, 1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="no_such_field"):
        Perturbation("bad", scale={"no_such_field": 2.0}).apply(base)


def test_run_writes_the_documented_json_csv_and_figures(tmp_path: Path):
    cfg = tmp_path / "study.toml"
    cfg.write_text(SHORT_TOML)
    out = tmp_path / "run.json"
    rc = run_cli(["--case", "noise", "--seeds", "4", "--controllers", "pid,esaf2c", "--config", str(cfg),
                  "--plant", "nominal,latency",
                  "--json", str(out), "--csv", str(tmp_path / "run.csv"), "--plots", str(tmp_path / "png"),
                  "--no-progress"])
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["case"] == "noise" and doc["seeds"] == 4
    for name in ("pid", "esaf2c"):
        for axis in AXES:
            m = doc["results"][name][axis]
            for key in ("rmse", "t_r", "t_s"):
                assert set(m[key]) >= {"mean", "std", "ci95", "fraction"}
            assert m["rmse"]["mean"] > 0.0
            assert m["rmse"]["ci95"][0] <= m["rmse"]["mean"] <= m["rmse"]["ci95"][1]
            assert m["t_s"]["mean"] is None or m["t_s"]["fraction"] > 0.0
    for axis in AXES:
        assert doc["winner"][axis]["rmse"] in ("pid", "esaf2c")
        assert doc["rmse_floor"][axis]["rmse_floor"] > 0.0
    assert set(doc["by_noise_power"]) == {"1e-06", "0.0001"}
    assert doc["by_noise_power"]["1e-06"]["seeds"] == 2
    assert set(doc["compute"]) == {"pid", "esaf2c"}
    rows = list(csv.DictReader((tmp_path / "run.csv").open()))
    assert {r["controller"] for r in rows} == {"pid", "esaf2c"}
    assert {r["noise_power"] for r in rows} == {"", "1e-06", "0.0001"}
    pngs = sorted(p.name for p in (tmp_path / "png").iterdir())
    assert "noise_nominal_positions.png" in pngs and "noise_nominal_adaptation_esaf2c.png" in pngs
    assert "noise_latency_errors.png" in pngs and "noise_robustness.png" in pngs
    assert doc["runs"][0]["plant"] == "latency"
    rob = doc["robustness"]["noise"]["latency"]
    assert rob["pid"]["x"]["rmse"] == pytest.approx(doc["runs"][0]["results"]["pid"]["x"]["rmse"]["mean"])
    assert rob["authority"]["exceeded"] is False
    assert {r["plant"] for r in rows} == {"nominal", "latency"}
    assert all((tmp_path / "png" / p).stat().st_size > 10_000 for p in pngs)


def test_disturbance_table_prints_the_papers_values_beside_ours(tmp_path: Path, capsys):
    cfg = tmp_path / "study.toml"
    cfg.write_text(SHORT_TOML)
    assert run_cli(["--case", "disturbance", "--seeds", "2", "--controllers", "esaf2c", "--config", str(cfg),
                    "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "{0.0721}" in text and "{5.84}" in text and "paper 53.68 s" in text


@pytest.mark.parametrize("argv, needle", [
    (["--case", "storm"], "unknown case"),
    (["--controllers", "pid,lqr"], "lqr"),
    (["--seeds", "0"], "seeds"),
    (["--plant", "broken"], "unknown plant"),
])
def test_run_rejects_bad_input_with_exit_2(argv, needle, capsys):
    assert run_cli(argv + ["--no-progress"]) == 2
    assert needle in capsys.readouterr().err


def test_controller_params_file_with_an_unknown_parameter_is_rejected(tmp_path: Path):
    p = tmp_path / "bad.toml"
    p.write_text("[pid.x]\nkp = 1.0\nkq = 2.0\n")
    with pytest.raises(ValueError, match="kq"):
        load_controller_params(p)
