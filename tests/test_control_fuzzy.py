"""ESAF2C, IT2-FSMC and T1-FSMC on tiny plants: convergence, dead zone, leakage, chattering, limits, batch."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from esaf2c_offboard.control import (
    ESAF2CConfig,
    FuzzySlidingModeController,
    IT2FSMCConfig,
    T1FSMCConfig,
    make_batch_controller,
    make_controller,
)
from esaf2c_offboard.fuzzy.sets import Partition

#: explicit tuning so these tests do not depend on the shipped defaults.
TUNED = dict(delta=0.8, lam=5.0, beta=0.2, u_max=1.0, theta_max=5.0)
SMOOTH = dict(TUNED, kappa=0.1, iota=0.2, deadzone=0.005)
PARAMS = {"esaf2c": SMOOTH, "t1fsmc": SMOOTH, "it2fsmc": TUNED}
TAU_S = 0.3
DT_S = 0.01


def velocity_loop_step(x: float, v: float, u: float, dt: float) -> tuple[float, float]:
    """First-order velocity loop: x' = v, v' = (u - v) / tau (m, m/s)."""
    v += dt * (u - v) / TAU_S
    return x + dt * v, v


def double_integrator_step(x: float, v: float, u: float, dt: float) -> tuple[float, float]:
    """Double integrator x'' = u (u read as acceleration, m/s^2)."""
    v += dt * u
    return x + dt * v, v


def fly(controller, plant, x_ref: float = 1.0, t_s: float = 20.0, disturbance=lambda t: 0.0):
    """Closed loop from rest at 0 to the step ``x_ref``; returns (positions, commands)."""
    x = v = 0.0
    xs, us = [], []
    for k in range(round(t_s / DT_S)):
        u = controller.update(x_ref - x, -v, DT_S)
        x, v = plant(x, v, u + disturbance(k * DT_S), DT_S)
        xs.append(x)
        us.append(u)
    return np.array(xs), np.array(us)


def total_variation(u: np.ndarray) -> float:
    return float(np.sum(np.abs(np.diff(u))))


@pytest.mark.parametrize("name", ["esaf2c", "it2fsmc", "t1fsmc"])
@pytest.mark.parametrize("plant, tol, t_settle",
                         [(velocity_loop_step, 0.01, 6.0), (double_integrator_step, 0.02, 10.0)])
def test_step_converges_from_zero_parameters(name, plant, tol, t_settle):
    c = make_controller(name, "x", **PARAMS[name])
    assert c.state.params == (0.0,) * 54
    xs, _ = fly(c, plant)
    settled = xs[int(t_settle / DT_S):]
    assert np.max(np.abs(settled - 1.0)) < tol
    assert max(abs(p) for p in c.state.params) > 0.01


def test_dead_zone_stops_adaptation_inside_the_boundary():
    c = make_controller("esaf2c", "x", **dict(SMOOTH, deadzone=0.05))
    c.update(0.02, 0.01, DT_S)         # S = 0.026 inside the dead zone
    assert not c.state.adapting
    assert c.state.params == (0.0,) * 54
    c.update(0.2, 0.0, DT_S)           # S = 0.16 outside
    assert c.state.adapting
    before = c.state.params
    assert max(before) > 0.0
    c.update(-0.01, -0.03, DT_S)       # S = -0.038 inside again: no change at all, leakage included
    assert c.state.params == before


@pytest.mark.parametrize("kappa", [0.2, 1.0])
def test_leakage_bounds_parameters_at_the_eq30_equilibrium(kappa):
    # persistent S > 0 that the output never cancels (no plant): without leakage the parameters grow
    # without bound; with leakage they settle where lam * s_dz * W * phi = kappa * |s_dz| * v
    e, edot, lam = 0.5, 0.1, 2.0
    big = dict(lam=lam, kappa=kappa, deadzone=0.01, iota=0.2, beta=0.2, u_max=1e9, theta_max=1e9, delta=0.8)
    c = make_controller("esaf2c", "x", **big)
    for _ in range(4000):
        c.update(e, edot, 0.05)
    fl, fu = c.state.f_lower, c.state.f_upper
    total = sum(fl) + sum(fu)
    p = c.state.params
    for i in range(9):
        for j, phi in enumerate((1.0, e, edot)):
            assert p[6 * i + j] == pytest.approx(lam * fl[i] / total * phi / kappa, rel=1e-6, abs=1e-12)
            assert p[6 * i + 3 + j] == pytest.approx(lam * fu[i] / total * phi / kappa, rel=1e-6, abs=1e-12)
    unleaked = make_controller("esaf2c", "x", **dict(big, kappa=0.0))
    for _ in range(4000):
        unleaked.update(e, edot, 0.05)
    assert max(unleaked.state.params) > 10.0 * max(p)


def test_leakage_keeps_parameters_bounded_under_a_persistent_disturbance():
    def gusts(t: float) -> float:
        return 0.3 * math.sin(1.7 * t) + 0.2 * math.copysign(1.0, math.sin(0.31 * t))

    norms = {}
    for kappa in (0.0, 0.5):
        c = make_controller("esaf2c", "x", **dict(SMOOTH, kappa=kappa, theta_max=1e6))
        xs, _ = fly(c, velocity_loop_step, t_s=120.0, disturbance=gusts)
        norms[kappa] = math.hypot(*c.state.params)
        assert np.max(np.abs(xs[-2000:] - 1.0)) < 0.5
    assert norms[0.5] < 3.0
    assert norms[0.5] < norms[0.0]


def test_sat_removes_the_chattering_of_sign():
    tv = {}
    for name in ("esaf2c", "it2fsmc"):
        c = make_controller(name, "x", **PARAMS[name])
        _, us = fly(c, double_integrator_step)
        tv[name] = total_variation(us)
    assert tv["esaf2c"] < 10.0
    assert tv["it2fsmc"] > 10.0 * tv["esaf2c"]


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50)), min_size=1, max_size=60),
       st.sampled_from(["esaf2c", "it2fsmc", "t1fsmc"]), st.floats(0.1, 3.0))
def test_output_and_parameter_limits_hold(inputs, name, u_max):
    c = make_controller(name, "x", **dict(PARAMS[name], u_max=u_max, theta_max=2.0, lam=50.0))
    for e, edot in inputs:
        u = c.update(e, edot, 0.02)
        assert abs(u) <= u_max
        assert math.hypot(*c.state.params) <= 2.0 + 1e-9


def test_adaptation_freezes_while_saturated_in_the_direction_of_s():
    c = make_controller("esaf2c", "x", **dict(SMOOTH, u_max=0.1))
    c.update(3.0, 0.0, DT_S)      # robust term alone saturates: u_raw = 0.2 > 0.1 with S > 0
    assert c.state.u == pytest.approx(0.1)
    assert not c.state.adapting
    assert c.state.params == (0.0,) * 54


def test_robust_term_is_beta_sat_for_esaf2c_and_beta_sign_for_it2fsmc():
    c = make_controller("esaf2c", "x", **SMOOTH)
    c.update(0.05, 0.0, DT_S)     # S = 0.04, iota = 0.2
    assert c.state.u_robust == pytest.approx(0.2 * 0.04 / 0.2)
    assert c.state.S == pytest.approx(0.04)
    c = make_controller("it2fsmc", "x", **TUNED)
    c.update(0.05, 0.0, DT_S)
    assert c.state.u_robust == pytest.approx(0.2)


def test_t1fsmc_uses_type1_sets_and_it2_uses_a_footprint():
    t1 = make_controller("t1fsmc", "x", **SMOOTH)
    it2 = make_controller("esaf2c", "x", **SMOOTH)
    t1.update(1.0, 0.5, DT_S)
    it2.update(1.0, 0.5, DT_S)
    assert t1.state.f_lower == t1.state.f_upper
    assert any(lo < up for lo, up in zip(it2.state.f_lower, it2.state.f_upper))


def test_reset_returns_to_zero_consequents():
    c = make_controller("esaf2c", "x", **SMOOTH)
    fly(c, velocity_loop_step, t_s=2.0)
    assert max(map(abs, c.state.params)) > 0.0
    c.reset()
    assert c.state.params == (0.0,) * 54
    assert c.update(0.0, 0.0, DT_S) == 0.0


@pytest.mark.parametrize("e, edot, dt, match", [
    (math.nan, 0.0, 0.01, "e must be finite"),
    (0.0, math.inf, 0.01, "edot must be finite"),
    (0.0, 0.0, 0.0, "dt must be > 0"),
    (0.0, 0.0, -0.01, "dt must be > 0"),
    (0.0, 0.0, math.nan, "dt must be finite"),
])
def test_non_finite_input_or_bad_dt_raises(e, edot, dt, match):
    c = make_controller("esaf2c", "x")
    with pytest.raises(ValueError, match=match):
        c.update(e, edot, dt)


def test_adaptation_is_rate_independent():
    # the law is continuous-time times dt: 100 Hz and 250 Hz end close to each other
    finals = []
    for dt in (0.01, 0.004):
        c = FuzzySlidingModeController(ESAF2CConfig(**SMOOTH))
        x = v = 0.0
        for _ in range(round(5.0 / dt)):
            u = c.update(1.0 - x, -v, dt)
            x, v = velocity_loop_step(x, v, u, dt)
        finals.append(x)
    assert finals[0] == pytest.approx(finals[1], abs=0.01)


@pytest.mark.parametrize("name", ["esaf2c", "it2fsmc", "t1fsmc"])
def test_batch_equals_scalar_in_closed_loop(name):
    n = 4
    refs = np.array([1.0, -0.5, 2.0, 0.3])
    batch = make_batch_controller(name, "z", n, **PARAMS[name])
    scalars = [make_controller(name, "z", **PARAMS[name]) for _ in range(n)]
    xb = np.zeros(n)
    vb = np.zeros(n)
    xs = [0.0] * n
    vs = [0.0] * n
    for _ in range(300):
        ub = batch.update(refs - xb, -vb, DT_S)
        for i in range(n):
            us = scalars[i].update(refs[i] - xs[i], -vs[i], DT_S)
            assert ub[i] == pytest.approx(us, abs=1e-9)
            xs[i], vs[i] = velocity_loop_step(xs[i], vs[i], us, DT_S)
        vb = vb + DT_S * (ub - vb) / TAU_S
        xb = xb + DT_S * vb
    for i in range(n):
        assert np.allclose(batch.params[i], scalars[i].state.params, atol=1e-9)


def test_configs_validate_fields_by_name():
    with pytest.raises(ValueError, match=r"ESAF2CConfig.iota must be > 0"):
        ESAF2CConfig(iota=0.0)
    with pytest.raises(ValueError, match=r"T1FSMCConfig.kappa must be >= 0"):
        T1FSMCConfig(kappa=-1.0)
    with pytest.raises(ValueError, match=r"IT2FSMCConfig.t_norm"):
        IT2FSMCConfig(t_norm="lukasiewicz")
    with pytest.raises(ValueError, match=r"set_half_width"):
        ESAF2CConfig(set_half_width=1.0)


def test_the_lower_plateau_narrows_the_footprint_and_closes_it_at_the_upper_one() -> None:
    """c = d: lower = upper membership everywhere (no footprint); 0 < c < d: between the paper's c = 0 and that."""
    xs = np.linspace(-5.0, 5.0, 201)
    def gap(c: float) -> float:
        sets = Partition(5.0, 5.0, 1.0, lower_plateau=c).sets()
        return max(s.upper(x) - s.lower(x) for s in sets for x in xs)
    assert gap(1.0) == 0.0
    assert 0.0 < gap(0.5) < gap(0.0)
    a = make_controller("esaf2c", "x", set_plateau=0.8, set_lower_plateau=0.8)
    b = make_controller("esaf2c", "x", set_plateau=0.8, set_lower_plateau=0.0)
    rng = np.random.default_rng(3)
    diff = max(abs(a.update(e, d, 0.01) - b.update(e, d, 0.01)) for e, d in rng.uniform(-2.0, 2.0, (300, 2)))
    assert diff > 1e-3


def test_a_lower_plateau_above_the_upper_one_or_on_type1_is_refused() -> None:
    with pytest.raises(ValueError, match="set_lower_plateau must be <= set_plateau"):
        make_controller("esaf2c", "x", set_plateau=0.5, set_lower_plateau=0.6)
    with pytest.raises(ValueError, match="type-1 set has no footprint"):
        make_controller("t1fsmc", "x", set_lower_plateau=0.1)


def test_batch_controller_with_a_lower_plateau_equals_the_scalar_one() -> None:
    n = 5
    batch = make_batch_controller("it2fsmc", "y", n, set_plateau=1.2, set_lower_plateau=0.4)
    scalars = [make_controller("it2fsmc", "y", set_plateau=1.2, set_lower_plateau=0.4) for _ in range(n)]
    rng = np.random.default_rng(4)
    for _ in range(100):
        e, edot = rng.uniform(-3.0, 3.0, (2, n))
        u = batch.update(e, edot, 0.01)
        np.testing.assert_allclose(u, [c.update(a, b, 0.01) for c, a, b in zip(scalars, e, edot)], atol=1e-9)


RECORDED = Path(__file__).parent / "data" / "fuzzy-controller-recorded.csv"


@pytest.mark.parametrize("config, column", [
    (ESAF2CConfig(), "u_esaf2c_mps"), (IT2FSMCConfig(), "u_it2fsmc_mps"), (T1FSMCConfig(), "u_t1fsmc_mps"),
    (ESAF2CConfig(t_norm="min"), "u_esaf2c_min_mps"),
])
def test_fuzzy_controller_flies_the_recorded_sequence_as_recorded(config, column):
    """300 steps (e, edot, dt) with a step in e and short steps, the output as the controller gave it once (1e-12).

    The configs are the classes' defaults, so a re-tune of the shipped defaults does not move the record.
    """
    with RECORDED.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    c = FuzzySlidingModeController(config)
    got = [c.update(float(r["e_m"]), float(r["edot_mps"]), float(r["dt_s"])) for r in rows]
    want = [float(r[column]) for r in rows]
    assert len(set(want)) > 200          # mostly unsaturated: the rules and the adaptation shape the output
    assert max(abs(g - w) for g, w in zip(got, want)) <= 1e-12
