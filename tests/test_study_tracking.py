"""The study's tracking case: the app's figure-8 in gusts, its batch reference, a short run and its table."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from esaf2c_offboard.control import AXES
from esaf2c_offboard.mission import Mission
from esaf2c_offboard.tomlconfig import ConfigError, build
from sim_bridge.study.config import CONTROLLERS, StudyConfig, load_study_config
from sim_bridge.study.references import mission_config, reference_ned, start_ned_m
from sim_bridge.study.report import format_table
from sim_bridge.study.run import run_case
from sim_bridge.study.tune import evaluate
from sim_bridge.world.environment import load_environment
from sim_bridge.world.params import load_vehicle_params


@pytest.fixture(scope="module")
def world():
    return load_vehicle_params(), load_environment()


def short_figure8() -> StudyConfig:
    """The tracking case on a figure-8 of half the size and half the lap (the same peak speed), one lap in 8 s."""
    cfg = load_study_config()
    f8 = dataclasses.replace(cfg.reference.figure8, size_m=(1.2, 0.6), period_s=7.0, laps=1, ramp_s=1.0)
    return dataclasses.replace(cfg, timing=dataclasses.replace(cfg.timing, duration_s=8.0, split_s=4.0),
                               reference=dataclasses.replace(cfg.reference, figure8=f8))


def test_tracking_case_is_the_apps_figure8_in_gusts():
    cfg = load_study_config()
    case = cfg.case("tracking")
    assert (case.reference, case.wind, case.noise_powers) == ("figure8", True, ())
    f8 = cfg.reference.figure8
    assert (f8.size_m, f8.period_s, f8.ramp_s, f8.alt_m) == ((2.4, 1.2), 14.0, 2.0, 1.0)
    assert f8.laps * f8.period_s + f8.ramp_s == cfg.timing.duration_s == 30.0
    _, p, v = reference_ned(cfg, "figure8")
    assert p[0].tolist() == [0.0, 0.0, -1.0] == list(start_ned_m(cfg.reference, "figure8"))
    assert np.ptp(p[:, 0]) == pytest.approx(2.4, abs=1e-3) and np.ptp(p[:, 1]) == pytest.approx(1.2, abs=1e-3)
    assert 0.7 < np.hypot(v[:, 0], v[:, 1]).max() < 0.8   # under the 1 m/s command limit
    assert np.all(v[:, 2] == 0.0)


def test_a_figure8_longer_than_the_run_is_refused_naming_the_key():
    cfg = build(StudyConfig, {"reference": {"figure8": {"laps": 3}}})
    with pytest.raises(ConfigError, match=r"reference\.figure8\.laps: 3 laps .*\(44 s\) outlast the run's 30 s"):
        reference_ned(cfg, "figure8")


@pytest.mark.parametrize("kind", ["step", "sine", "figure8"])
def test_batch_reference_equals_the_scalar_mission_reference(kind):
    cfg = load_study_config()
    t, p, v = reference_ned(cfg, kind)
    mission = Mission(mission_config(cfg.reference, kind, cfg.timing.duration_s), start_ned_m(cfg.reference, kind))
    scalar = [mission.reference(tk) for tk in t.tolist()]
    np.testing.assert_allclose(p, [s[0] for s in scalar], atol=1e-9, rtol=0.0)
    np.testing.assert_allclose(v, [s[1] for s in scalar], atol=1e-9, rtol=0.0)


def test_tracking_run_gives_a_finite_rmse_per_axis_for_each_controller_and_a_table(world):
    params, env = world
    cfg = short_figure8()
    res = run_case(cfg, "tracking", CONTROLLERS, 2, params, env, timing=False)
    report = res.report
    for c in CONTROLLERS:
        assert res.traces[c].pos_ned_m[0].tolist() == [[0.0, 0.0, -1.0]] * 2   # from hover at the first point
        for a in AXES:
            rmse = report["results"][c][a]["rmse"]
            assert rmse["n"] == 2 and math.isfinite(rmse["mean"]) and 0.0 < rmse["mean"] < 0.1, (c, a, rmse)
    assert set(report["winner"]["x"]) >= {"rmse"} and "rmse_floor" not in report
    table = format_table(report)
    assert table.startswith("case tracking (plant nominal, 2 seeds)")
    assert sum(line.split()[:2] == [a, "rmse"] for line in table.splitlines() for a in AXES) == 3
    assert "t_r" not in table


def test_the_tuner_scores_a_parameter_set_on_the_tracking_case(world):
    params, env = world
    cfg = short_figure8()
    costs, rmses = evaluate(cfg, "tracking", "pid", [{}, {a: {"kp": 0.2} for a in AXES}], (100000,),
                            {"nominal": params}, env)
    assert costs.shape == rmses.shape == (2, 3) and np.all(np.isfinite(costs))
    assert np.all(rmses[1] > rmses[0])   # a gain of 0.2 /s lags the figure-8 more than the shipped PID
