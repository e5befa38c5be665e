"""Closed-loop study runs on the real plant: settling, repeatability, batch == scalar."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from esaf2c_offboard.control import AXES
from sim_bridge.study.closed_loop import ControllerGroup, VehicleBlock, simulate, simulate_scalar
from sim_bridge.study.config import CONTROLLERS, Perturbation, load_controller_params, load_study_config
from sim_bridge.study.run import run_case, run_study
from sim_bridge.study.statistics import axis_metrics
from sim_bridge.world.environment import load_environment
from sim_bridge.world.params import load_vehicle_params

#: the study's tuned values of before the one loop (tuned with no loop latency, no slew limit, no prediction)
ZERO_LATENCY_TUNED = Path(__file__).with_name("data") / "tuned-zero-latency-loop.toml"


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
    tr, _ = simulate_scalar(cfg, case, ControllerGroup(name, 1), 0, params, env)
    for i, axis in enumerate(AXES):
        m = axis_metrics(cfg, "step", i, tr.t_s, tr.ref_ned_m[:, i], tr.pos_ned_m[:, 0, i], tr.u_ned_mps[:, 0, i],
                         tr.u_raw_ned_mps[:, 0, i], 1.0)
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
    segs = [VehicleBlock(case, ControllerGroup(c, 2), (3, 4), params, "nominal", (1e-5, 1e-5))
            for c in ("esaf2c", "pid")]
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
    segs = [VehicleBlock(cfg.case("noise"), ControllerGroup(name, 2), seeds, params, "nominal", powers),
            VehicleBlock(cfg.case("disturbance"), ControllerGroup(name, 2), seeds, params),
            VehicleBlock(cfg.case("sine"), ControllerGroup(name, 2), seeds, params)]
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
        gains = {"kp": 1.2, "ki": 0.1, "kd": 0.1, "i_max": 0.5, "tau_d": 0.0}
        gentle = ControllerGroup("pid", 1, {a: gains for a in AXES})
        tr, _ = simulate_scalar(cfg, cfg.case(case), gentle, 0, params, env)
        steady.append(max(axis_metrics(cfg, "step", i, tr.t_s, tr.ref_ned_m[:, i], tr.pos_ned_m[:, 0, i],
                                       tr.u_ned_mps[:, 0, i], tr.u_raw_ned_mps[:, 0, i], 1.0)["max_err_steady"]
                              for i in range(3)))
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
    cfg = short(8.0, 1.0)   # the hover check averages the last 5 s: after the take-off's climb
    # a rotor at half thrust: the four together could lift the vehicle, but not level
    broken = Perturbation("broken", set={"rotor_thrust_scale": (0.5, 1.0, 1.0, 1.0)}).apply(params)
    rep = run_case(cfg, "nominal", ["pid"], 1, broken, env, plant_name="broken", timing=False).report
    assert rep["authority"]["exceeded"]
    assert rep["authority"]["hover_thrust_fraction_end"] == pytest.approx(params.hover_thrust_frac / 0.5)
    assert rep["all_hover_failed"]
    nominal = run_case(cfg, "nominal", ["pid"], 1, params, env, timing=False).report
    assert not nominal["authority"]["exceeded"] and not nominal["all_hover_failed"]


def test_delay_compensation_ends_the_latency_limit_cycle_and_without_it_the_cycle_returns(world):
    """Values tuned on the old zero-latency loop (tests/data), behind +50 and +100 ms: x sits at the command
    limit for half the run without the prediction; with ``loop.predict_s = "auto"`` only the take-off's second."""
    params, env = world
    base = short(15.0, 7.0)
    tuned = load_controller_params(ZERO_LATENCY_TUNED)
    at_limit = {}
    for predict in ("0", "auto"):
        cfg = dataclasses.replace(base, loop=dataclasses.replace(base.loop, app_set=(f"loop.predict_s={predict}",)))
        segs = [VehicleBlock(cfg.case("disturbance"), ControllerGroup(c, 2, tuned[c]), (0, 1),
                             cfg.perturbations[p].apply(params), p)
                for c in ("esaf2c", "pid") for p in ("latency", "latency100")]
        for s, tr in zip(segs, simulate(cfg, segs, env)):
            u_max = tuned[s.group.name]["x"].get("u_max", 1.0)
            at_limit[predict, s.group.name, s.plant] = float(
                (np.abs(tr.u_raw_ned_mps[:, :, 0]) >= u_max - 1e-6).mean() * 15.0)
    for key, seconds in at_limit.items():
        if key[0] == "0":
            assert seconds > 5.0, (key, seconds)
        else:
            assert seconds < 1.5, (key, seconds)


def test_batch_and_scalar_study_loops_agree_with_the_online_delay_estimate(world):
    """With ``predict_s = "auto"`` the estimate refits inside the run; batch and scalar paths stay equal."""
    params, env = world
    base = short(3.0, 1.0)
    cfg = dataclasses.replace(base, loop=dataclasses.replace(base.loop, app_set=("loop.predict_s=auto",)))
    seg = VehicleBlock(cfg.case("disturbance"), ControllerGroup("esaf2c", 2), (3, 4), params, "lossy", (), 0.2)
    batch = simulate(cfg, [seg], env)[0]
    for j, seed in enumerate(seg.seeds):
        scalar, _ = simulate_scalar(cfg, seg.case, ControllerGroup("esaf2c", 1), seed, params, env, None, 0.2)
        np.testing.assert_allclose(batch.pos_ned_m[:, j], scalar.pos_ned_m[:, 0], atol=1e-9, rtol=0)
        np.testing.assert_allclose(batch.u_ned_mps[:, j], scalar.u_ned_mps[:, 0], atol=1e-9, rtol=0)
    assert not np.array_equal(batch.u_ned_mps[1:, 0], batch.u_ned_mps[:-1, 0])
