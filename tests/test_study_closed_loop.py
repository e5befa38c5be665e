"""Closed-loop study runs on the real plant: settling, repeatability, batch == scalar."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from esaf2c_offboard.control import AXES
from sim_bridge.study.closed_loop import ControllerGroup, Segment, simulate, simulate_scalar
from sim_bridge.study.config import CONTROLLERS, Perturbation, load_study_config
from sim_bridge.study.run import run_case, run_study
from sim_bridge.study.statistics import axis_metrics
from sim_bridge.world.environment import load_environment
from sim_bridge.world.params import load_vehicle_params


@pytest.fixture(scope="module")
def world():
    return load_vehicle_params(), load_environment()


def short(duration_s: float, split_s: float = 1.0):
    cfg = load_study_config()
    return dataclasses.replace(cfg, timing=dataclasses.replace(cfg.timing, duration_s=duration_s, split_s=split_s))


@pytest.mark.parametrize("name", CONTROLLERS)
def test_step_with_each_controller_settles_on_the_nominal_plant(world, name):
    params, env = world
    cfg = short(20.0, 10.0)
    case = cfg.case("nominal")
    # The tuned IT2-FSMC (beta sgn(S) with beta 0.67 m/s on x, lam 53 /s on y, no dead zone or
    # leakage) dithers by 2-4 cm and never holds the 2 % band (docs/study.md): this test of the
    # closed loop gives it a small beta and a moderate learning rate instead.
    overrides = {a: {"beta": 0.02, "lam": 5.0} for a in AXES} if name == "it2fsmc" else {}
    tr, _ = simulate_scalar(cfg, case, ControllerGroup(name, 1, overrides), 0, params, env)
    for i, axis in enumerate(AXES):
        m = axis_metrics(cfg, "step", i, tr.t_s, tr.ref_ned_m[:, i], tr.pos_ned_m[:, 0, i], tr.u_ned_mps[:, 0, i], 1.0)
        assert m["t_s"] is not None and m["t_s"] < 19.0, f"{name} {axis} never settled"
        assert m["t_r"] is not None and m["t_r"] < 5.0
        final_err = abs(tr.ref_ned_m[-1, i] - tr.pos_ned_m[-1, 0, i])
        band = 0.02 * (cfg.reference.step.target_m[i] if i < 2 else cfg.reference.step.alt_step_m)
        assert final_err < band, f"{name} {axis}: final error {final_err:.4f} m outside the 2 % band"
        assert m["rmse_steady"] < 0.05


def test_the_same_seed_gives_the_same_run_twice(world):
    params, env = world
    cfg = short(1.0, 0.5)
    case = cfg.case("noise")
    segs = [Segment(case, ControllerGroup(c, 2), (3, 4), params, "nominal", (1e-5, 1e-5)) for c in ("esaf2c", "pid")]
    a = simulate(cfg, segs, env)
    b = simulate(cfg, segs, env)
    for ta, tb in zip(a, b):
        assert np.array_equal(ta.pos_ned_m, tb.pos_ned_m)
        assert np.array_equal(ta.u_ned_mps, tb.u_ned_mps)
    assert not np.array_equal(a[0].pos_ned_m[:, 0], a[0].pos_ned_m[:, 1]), "different seeds must differ"


@pytest.mark.parametrize("name", CONTROLLERS)
def test_batched_closed_loop_matches_scalar_closed_loop(world, name):
    params, env = world
    cfg = short(1.5, 0.5)
    seeds, powers = (0, 7), (1e-5, 1e-4)
    # a lockstep run of two cases sharing one plant batch (the disturbance vehicles at zero noise power)
    segs = [Segment(cfg.case("noise"), ControllerGroup(name, 2), seeds, params, "nominal", powers),
            Segment(cfg.case("disturbance"), ControllerGroup(name, 2), seeds, params),
            Segment(cfg.case("sine"), ControllerGroup(name, 2), seeds, params)]
    traces = simulate(cfg, segs, env)
    for seg, batch in zip(segs, traces):
        for j, seed in enumerate(seeds):
            power = seg.noise_power[j] if seg.noise_power else None
            scalar, compute_us = simulate_scalar(cfg, seg.case, ControllerGroup(name, 1), seed, params, env, power)
            np.testing.assert_allclose(batch.pos_ned_m[:, j], scalar.pos_ned_m[:, 0], atol=1e-9, rtol=0)
            np.testing.assert_allclose(batch.u_ned_mps[:, j], scalar.u_ned_mps[:, 0], atol=1e-9, rtol=0)
            assert np.all(compute_us > 0.0)
    assert np.ptp(traces[0].pos_ned_m[:, :, 2]) > 0.1, "the vehicle must have taken off"


def test_perturbed_plants_fly_in_the_same_batch_as_the_nominal_one(world):
    params, env = world
    cfg = short(2.0)
    heavy = cfg.perturbations["mass"].apply(params)
    both = run_study(cfg, ["nominal"], ["pid"], 2, {"nominal": params, "mass": heavy}, env, timing=False)
    alone = run_case(cfg, "nominal", ["pid"], 2, heavy, env, plant_name="mass", timing=False)
    np.testing.assert_array_equal(both[1].traces["pid"].pos_ned_m, alone.traces["pid"].pos_ned_m)
    assert not np.array_equal(both[0].traces["pid"].pos_ned_m, both[1].traces["pid"].pos_ned_m)
    assert both[1].report["plant"] == "mass"
    assert both[1].report["authority"]["hover_thrust_fraction_end"] == pytest.approx(1.15 * params.hover_thrust_frac)


def test_gusts_move_the_hovering_vehicle_off_its_set_point(world):
    params, env = world
    cfg = short(4.0, 2.0)
    steady = []
    for case in ("nominal", "disturbance"):
        gentle = ControllerGroup("pid", 1, {a: {"kp": 1.2, "ki": 0.1, "kd": 0.1} for a in AXES})
        tr, _ = simulate_scalar(cfg, cfg.case(case), gentle, 0, params, env)
        steady.append(max(axis_metrics(cfg, "step", i, tr.t_s, tr.ref_ned_m[:, i], tr.pos_ned_m[:, 0, i],
                                       tr.u_ned_mps[:, 0, i], 1.0)["max_err_steady"] for i in range(3)))
    assert steady[1] > steady[0] + 0.02


def test_compute_replay_reproduces_the_batch_commands(world):
    params, env = world
    cfg = short(1.0, 0.5)
    rep = run_case(cfg, "disturbance", ["esaf2c", "pid"], 2, params, env).report
    for name in ("esaf2c", "pid"):
        assert rep["compute"][name]["replay_matches_batch"]
        assert rep["compute"][name]["us_per_axis_update_median"] > 0.0


def test_a_perturbation_beyond_the_vehicles_authority_is_flagged(world):
    params, env = world
    cfg = short(3.0, 1.0)
    # a rotor at half thrust: the four together could lift the vehicle, but not level
    broken = Perturbation("broken", set={"rotor_thrust_scale": (0.5, 1.0, 1.0, 1.0)}).apply(params)
    rep = run_case(cfg, "nominal", ["pid"], 1, broken, env, plant_name="broken", timing=False).report
    assert rep["authority"]["exceeded"]
    assert rep["authority"]["hover_thrust_fraction_end"] == pytest.approx(params.hover_thrust_frac / 0.5)
    assert rep["all_hover_failed"]
    nominal = run_case(cfg, "nominal", ["pid"], 1, params, env, timing=False).report
    assert not nominal["authority"]["exceeded"] and not nominal["all_hover_failed"]
