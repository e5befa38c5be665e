"""The control path's pieces: the response fit, the predictor, the online estimate, the shaping, scalar = batch."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from esaf2c_offboard.control import CONFIGS, make_batch_controller, make_controller
from esaf2c_offboard.control.batch import BatchFuzzySlidingModeController
from esaf2c_offboard.control.estimator import EstimatorSettings, ResponseEstimator, UniformSampler
from esaf2c_offboard.control.factory import controller_config
from esaf2c_offboard.control.limits import VelocityLimits
from esaf2c_offboard.control.path import (
    BatchControlPath,
    ControlPath,
    PathSettings,
    shape_setpoint,
    shape_setpoints,
)
from esaf2c_offboard.control.predictor import BatchPredictor, Predictor
from esaf2c_offboard.control.response import ResponseModel, fit_fopdt

T = 0.01


def fopdt_response(u: np.ndarray, gain: float, tau_s: float, delay_s: float, sub: int = 20) -> np.ndarray:
    """The velocity of a continuous first order plus dead time driven by ``u`` held over each period T."""
    dt = T / sub
    lag = int(round(delay_s / dt))
    uf = np.repeat(u, sub)
    v = np.zeros(uf.size)
    for i in range(1, uf.size):
        ui = uf[i - 1 - lag] if i - 1 - lag >= 0 else 0.0
        v[i] = v[i - 1] + dt * (gain * ui - v[i - 1]) / tau_s
    return v[::sub]


def steps(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.choice([-0.6, -0.2, 0.0, 0.3, 0.6], size=n // 25).repeat(25)[:n]


@pytest.mark.parametrize(("gain", "tau_s", "delay_s"), [(1.0, 0.3, 0.0), (1.0, 0.3, 0.05), (0.85, 0.5, 0.123),
                                                       (1.1, 0.15, 0.02)])
def test_fit_recovers_gain_time_constant_and_dead_time(gain: float, tau_s: float, delay_s: float) -> None:
    u = steps(600, 3)
    v = fopdt_response(u, gain, tau_s, delay_s) + 0.003 * np.random.default_rng(4).standard_normal(600)
    fit = fit_fopdt(u, v, T)
    assert float(fit.gain) == pytest.approx(gain, rel=0.05)
    assert float(fit.tau_s) == pytest.approx(tau_s, rel=0.06)
    assert float(fit.delay_s) == pytest.approx(delay_s, abs=0.004)
    assert float(fit.fit_pct) > 95.0


def test_fit_of_flat_data_is_refused() -> None:
    fit = fit_fopdt(np.zeros(200), np.zeros(200), T)
    assert fit.fit_pct == -np.inf
    assert fit.excitation_mps == 0.0


def test_fit_works_on_a_batch_at_once() -> None:
    u = np.stack([steps(500, s) for s in range(4)])
    v = np.stack([fopdt_response(u[i], 1.0, 0.2 + 0.1 * i, 0.01 * i) for i in range(4)])
    fit = fit_fopdt(u[:, None, :], v[:, None, :], T)
    assert fit.tau_s.shape == (4, 1)
    np.testing.assert_allclose(fit.tau_s[:, 0], [0.2, 0.3, 0.4, 0.5], rtol=0.05)
    np.testing.assert_allclose(fit.delay_s[:, 0], [0.0, 0.01, 0.02, 0.03], atol=0.003)


def test_predictor_matches_the_analytic_response_to_a_held_setpoint() -> None:
    pred = Predictor(ResponseModel(tau_s=(0.3, 0.3, 0.3), delay_s=(0.1, 0.1, 0.0)))
    for k in range(20):
        pred.record(k * T, (1.0, -0.5, 2.0))
    p, v = pred.predict(0.2, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    a = math.exp(-0.1 / 0.3)
    assert p[0] == pytest.approx(0.1 - 0.3 * (1.0 - a), abs=1e-12)
    assert v[0] == pytest.approx(1.0 - a, abs=1e-12)
    assert v[1] == pytest.approx(-0.5 * (1.0 - a), abs=1e-12)
    assert (p[2], v[2]) == (0.0, 0.0)  # no dead time on z: the sample itself


def test_predictor_coasts_before_the_first_setpoint() -> None:
    pred = Predictor(ResponseModel(delay_s=(0.05, 0.05, 0.05)))
    p, v = pred.predict(1.0, (1.0, 2.0, 3.0), (0.4, 0.0, -0.2))
    assert p == pytest.approx((1.02, 2.0, 2.99))
    assert v == (0.4, 0.0, -0.2)


def test_batch_predictor_equals_the_scalar_one() -> None:
    rng = np.random.default_rng(0)
    models = [ResponseModel((1.0, 1.1, 0.9), (0.3, 0.25, 0.2), (0.05, 0.047, 0.02 * i)) for i in range(5)]
    scalar = [Predictor(m) for m in models]
    batch = BatchPredictor(5, models[0], T)
    batch.set_model(*(np.array([getattr(m, f) for m in models]) for f in ("gain", "tau_s", "delay_s")))
    worst = 0.0
    for k in range(200):
        pos, vel, u = rng.normal(size=(3, 5, 3))
        bp, bv = batch.predict(pos, vel)
        for i, sp in enumerate(scalar):
            p, v = sp.predict(k * T, tuple(pos[i]), tuple(vel[i]))
            worst = max(worst, float(np.abs(np.subtract(p, bp[i])).max()), float(np.abs(np.subtract(v, bv[i])).max()))
            sp.record(k * T, tuple(u[i]))
        batch.record(u)
    assert worst < 1e-12


def test_estimator_finds_the_loop_and_keeps_the_prior_without_excitation() -> None:
    n = 2000
    u = np.zeros((2, 3, n))
    u[0] = steps(n, 5)       # vehicle 0 is excited on every axis, vehicle 1 hovers
    v = np.zeros_like(u)
    for ax in range(3):
        v[0, ax] = fopdt_response(u[0, ax], 1.0, 0.35, 0.07)
    prior = ResponseModel(delay_s=(0.02, 0.02, 0.02))
    est = ResponseEstimator(2, T, prior, EstimatorSettings())
    for k in range(n):
        est.record(u[:, :, k], v[:, :, k])
    np.testing.assert_allclose(est.delay_s[0], 0.07, atol=0.004)
    np.testing.assert_allclose(est.tau_s[0], 0.35, rtol=0.05)
    np.testing.assert_array_equal(est.delay_s[1], 0.02)
    assert est.updates[0].min() > 0 and est.updates[1].max() == 0


def test_sampler_puts_jittered_stamps_on_a_uniform_grid() -> None:
    s = UniformSampler(T)
    out, restarted = s.add(1.000, (1.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert len(out) == 1 and not restarted
    out, _ = s.add(1.013, (2.0, 0.0, 0.0), (1.3, 0.0, 0.0))      # passes the grid point 1.010
    assert len(out) == 1
    assert out[0][0] == (1.0, 0.0, 0.0) and out[0][1][0] == pytest.approx(1.0)
    out, restarted = s.add(1.5, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))  # a gap: the grid starts again
    assert restarted and len(out) == 1


def test_diagonal_setpoint_is_limited_in_horizontal_norm() -> None:
    s = PathSettings(limits=VelocityLimits(xy_mps=1.0), max_accel_mps2=1000.0)
    u = shape_setpoint((3.0, 3.0, 0.0), (0.0, 0.0, 0.0), T, s)
    assert math.hypot(u[0], u[1]) == pytest.approx(1.0)
    assert u[0] == pytest.approx(u[1])
    batch = shape_setpoints(np.array([[3.0, 3.0, 5.0], [0.3, -0.2, -5.0]]), np.zeros((2, 3)), T, s)
    np.testing.assert_allclose(batch[0], [u[0], u[1], 0.7])
    np.testing.assert_allclose(batch[1], [0.3, -0.2, -1.0])


def test_slew_limit_bounds_the_horizontal_change_in_norm() -> None:
    s = PathSettings(max_accel_mps2=4.0)
    u = shape_setpoint((1.0, 1.0, 1.0), (0.0, 0.0, 0.0), T, s)
    assert math.hypot(u[0], u[1]) == pytest.approx(0.04)
    assert u[2] == pytest.approx(0.04)


def _axis_values(name: str, joint: bool) -> dict[str, dict[str, float]]:
    """The controllers' built-in values (gentle on the crude plant below); for a joint batch, different on each
    axis (the gains and the universe), so the stacked per-system constants are tested."""
    gentle = dataclasses.asdict(CONFIGS[name]())
    if name == "pid":
        gentle["tau_d"] = 0.05
    if not joint:
        return {a: gentle for a in "xyz"}
    return {a: {**gentle, "beta": gentle["beta"] * (1.0 + 0.3 * k), "lam": gentle["lam"] * (1.0 - 0.2 * k),
                "universe": gentle["universe"] * (1.0 + 0.5 * k),
                "set_half_width": gentle["set_half_width"] * (1.0 + 0.5 * k)} for k, a in enumerate("xyz")}


def _paths(settings: PathSettings, name: str, n: int, joint: bool) -> tuple[list[ControlPath], BatchControlPath]:
    """n scalar paths and the batch of n, per axis or (``joint``) one stacked controller for the three axes."""
    values = _axis_values(name, joint)
    scalar = [ControlPath(settings, [make_controller(name, a, **values[a]) for a in "xyz"]) for _ in range(n)]
    if joint:
        ctrl = BatchFuzzySlidingModeController.stacked([controller_config(name, a, **values[a]) for a in "xyz"], n)
        return scalar, BatchControlPath(settings, [[], [], []], n, joint=[(slice(0, n), ctrl)])
    return scalar, BatchControlPath(
        settings, [[(slice(0, n), make_batch_controller(name, a, n, **values[a]))] for a in "xyz"], n)


def _plant_step(p: np.ndarray, v: np.ndarray, u: np.ndarray, tau_s: float = 0.35) -> None:
    for _ in range(10):
        v += (T / 10) * (u - v) / tau_s
        p += (T / 10) * v


@pytest.mark.parametrize(("name", "joint"), [("esaf2c", False), ("t1fsmc", False), ("it2fsmc", False),
                                             ("pid", False), ("esaf2c", True), ("t1fsmc", True), ("it2fsmc", True)])
@pytest.mark.parametrize("predict_s", [0.0, 0.05, None])
@pytest.mark.parametrize("edot", ["velocity", "difference"])
def test_batch_path_equals_scalar_path(name: str, joint: bool, predict_s: float | None, edot: str) -> None:
    """The same samples through the scalar and the batch path give the same setpoints to 1e-9, with a batch
    controller per axis or (``joint``) one for the three axes, the scalar path's online estimate made after
    the step (as the app does) and the batch's within it.

    The controllers fly their built-in values, gentle on this crude plant: a closed loop in a limit cycle
    (the shipped high gains behind a filtered difference of e here) would grow 1e-16 into anything.
    """
    n = 3
    settings = PathSettings(predict_s=predict_s, edot=edot, estimator=EstimatorSettings(first_fit_s=0.5, refit_s=0.5))
    scalar, batch = _paths(settings, name, n, joint)
    targets = np.array([[0.7, 0.8, -1.0], [-0.5, 0.2, -1.5], [0.1, -0.9, -0.5]])

    def reference(t_m: float, lead: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return targets + 0.0 * lead, np.zeros((n, 3))

    p, v = np.zeros((n, 3)), np.zeros((n, 3))
    lag: list[np.ndarray] = [np.zeros((n, 3))] * 5
    worst = 0.0
    for k in range(600):
        step = batch.step(p, v, k * T, reference)
        for i, path in enumerate(scalar):   # the app's way: the online estimate once the setpoint is out
            out = path.step(k * T, tuple(p[i]), tuple(v[i]), k * T,
                            lambda t, i=i: (tuple(targets[i]), (0.0, 0.0, 0.0)), T, estimate=False)
            path.estimate()
            worst = max(worst, float(np.abs(np.subtract(out.u, step.u[i])).max()))
        lag.append(step.u.copy())
        _plant_step(p, v, lag.pop(0))
    assert worst < 1e-9
    if predict_s is None:  # the online estimate took over on the axes that moved most (vehicle 0's)
        assert batch.estimator is not None and batch.estimator.updates[0].min() > 0


@pytest.mark.parametrize(("name", "joint"), [("esaf2c", False), ("pid", False), ("esaf2c", True)])
@pytest.mark.parametrize("edot", ["velocity", "difference"])
def test_masked_batch_steps_equal_each_vehicles_own_path(name: str, joint: bool, edot: str) -> None:
    """A swarm's batch steps only the vehicles whose positions arrived, each with its own mission time: every
    vehicle's setpoints equal its own scalar path's on its own steps to 1e-9, however the others step, and a
    vehicle that did not step keeps its setpoint (a batch controller per axis, or one for the three; the batch's
    online estimate made after the step, as a swarm does)."""
    n = 3
    settings = PathSettings(predict_s=None, edot=edot, estimator=EstimatorSettings(first_fit_s=0.5, refit_s=0.5))
    scalar, batch = _paths(settings, name, n, joint)
    targets = np.array([[0.7, 0.8, -1.0], [-0.5, 0.2, -1.5], [0.1, -0.9, -0.5]])
    rng = np.random.default_rng(3)

    def target(i: int, t_s: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        w = 0.3 * (i + 1)   # a moving reference, so a wrong mission time shows
        return (targets[i, 0] + 0.3 * math.sin(w * t_s), targets[i, 1], targets[i, 2]), (0.3 * w * math.cos(w * t_s),
                                                                                         0.0, 0.0)

    def reference(t_m: np.ndarray, lead: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ref, vel = np.zeros((n, 3)), np.zeros((n, 3))
        for i in range(n):
            for a in range(3):
                r, rv = target(i, float(t_m[i]) + float(lead[i, a]))
                ref[i, a], vel[i, a] = r[a], rv[a]
        return ref, vel

    p, v = np.zeros((n, 3)), np.zeros((n, 3))
    steps = np.zeros(n, dtype=int)       # each vehicle's own step count: its clock
    start = np.array([0.0, 0.4, 1.1])    # and its own mission start
    worst, held, masked = 0.0, 0, 0
    for _ in range(500):
        which = rng.random(n) < [1.0, 0.7, 0.4]
        if not which.any():
            continue
        before = batch.last.copy()
        t_m = steps * T + start
        out = batch.step(p, v, t_m, reference, np.full(n, T), which, estimate=False)   # a swarm's way
        batch.estimate()
        for i, path in enumerate(scalar):
            if not which[i]:
                masked += 1
                held += int(np.array_equal(out.u[i], before[i]))
                continue
            mine = path.step(steps[i] * T, tuple(p[i]), tuple(v[i]), float(t_m[i]), lambda t, i=i: target(i, t), T)
            worst = max(worst, float(np.abs(np.subtract(mine.u, out.u[i])).max()))
        steps += which
        u = np.where(which[:, None], out.u, 0.0)
        for i in np.flatnonzero(which):   # each vehicle's plant advances on its own steps only
            pi, vi = p[i:i + 1], v[i:i + 1]
            _plant_step(pi, vi, u[i:i + 1])
            p[i], v[i] = pi[0], vi[0]
    assert worst < 1e-9
    assert masked > 100 and held == masked
    assert batch.estimator is not None and batch.estimator.updates[2].sum() > 0


@pytest.mark.parametrize(("name", "joint"), [("esaf2c", True), ("pid", False)])
@pytest.mark.parametrize("predict_s", [0.05, None])
def test_batch_path_equals_scalar_path_on_a_slower_stream(name: str, joint: bool, predict_s: float | None) -> None:
    """Positions one, two or three periods apart (a stream slower than the loop), and now and then a gap over
    MAX_GAP_S: the batch path holds the last setpoint over the periods between, as the scalar path's stamps and
    grid do, so both give the same setpoints to 1e-9; and the online estimate still comes. Without the hold (each
    step one period to the prediction and the estimate, the controllers still given the true dt) the two part:
    the check that this test can fail."""
    n = 3
    settings = PathSettings(predict_s=predict_s, estimator=EstimatorSettings(first_fit_s=0.5, refit_s=0.5))
    targets = np.array([[0.7, 0.8, -1.0], [-0.5, 0.2, -1.5], [0.1, -0.9, -0.5]])

    def reference(t_m: np.ndarray, lead: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return targets + 0.0 * lead, np.zeros((n, 3))

    def fly(held: bool) -> tuple[float, ControlPath, BatchControlPath]:
        scalar, batch = _paths(settings, name, n, joint)
        if not held:
            batch._held_periods = lambda dt_s, which: None   # type: ignore[method-assign]
        rng = np.random.default_rng(5)
        p, v = np.zeros((n, 3)), np.zeros((n, 3))
        t = np.zeros(n)                     # each vehicle's clock: its stamps
        worst = 0.0
        for k in range(400):
            periods = rng.choice([1, 1, 2, 3], size=n) if k % 97 else np.array([1, 12, 2])
            dt = periods * T if k else np.full(n, T)
            t = t + dt if k else t
            out = batch.step(p, v, t, reference, dt, np.ones(n, dtype=bool), estimate=False)
            batch.estimate()
            for i, path in enumerate(scalar):
                mine = path.step(float(t[i]), tuple(p[i]), tuple(v[i]), float(t[i]),
                                 lambda _t, i=i: (tuple(targets[i]), (0.0, 0.0, 0.0)), float(dt[i]))
                worst = max(worst, float(np.abs(np.subtract(mine.u, out.u[i])).max()))
            _plant_step(p, v, out.u)
        return worst, scalar[0], batch

    worst, scalar0, batch = fly(held=True)
    assert worst < 1e-9
    if predict_s is None:
        assert batch.estimator is not None and batch.estimator.updates[0].min() > 0
        assert scalar0.estimates > 0
    assert fly(held=False)[0] > 1e-4
