"""Centre-of-sets type reduction, eqs. (8)-(10): EIASC, KM, EKM against the exhaustive search; the batch path."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from esaf2c_offboard.fuzzy import batch_type_reduce, type_reduce

FAST = ("eiasc", "km", "ekm")


@st.composite
def systems(draw, max_rules: int = 12, min_rules: int = 1):
    """Random interval systems with many ties and zeros: (f_lower, f_upper, y_left, y_right)."""
    m = draw(st.integers(min_rules, max_rules))
    unit = st.one_of(st.just(0.0), st.just(1.0), st.floats(0.0, 1.0))
    a = draw(st.lists(unit, min_size=m, max_size=m))
    b = draw(st.lists(unit, min_size=m, max_size=m))
    fl = [min(x, y) for x, y in zip(a, b)]
    fu = [max(x, y) for x, y in zip(a, b)]
    if draw(st.booleans()):
        fl = [0.0] * m
    if max(fu) < 1e-3:
        fu[draw(st.integers(0, m - 1))] = draw(st.floats(1e-3, 1.0))
    centre = st.one_of(st.just(0.5), st.floats(-10.0, 10.0))
    yl = draw(st.lists(centre, min_size=m, max_size=m))
    width = st.one_of(st.just(0.0), st.floats(0.0, 5.0))
    yr = [y + w for y, w in zip(yl, draw(st.lists(width, min_size=m, max_size=m)))]
    return fl, fu, yl, yr


@settings(max_examples=250, deadline=None)
@given(systems())
def test_eiasc_km_ekm_match_exhaustive_search(system):
    ref = type_reduce(*system, method="exhaustive")
    for method in FAST:
        y_l, y_r = type_reduce(*system, method=method)
        assert y_l == pytest.approx(ref[0], abs=1e-9), method
        assert y_r == pytest.approx(ref[1], abs=1e-9), method


@settings(max_examples=150, deadline=None)
@given(systems())
def test_output_interval_is_ordered_and_inside_the_consequents(system):
    _, _, yl, yr = system
    y_l, y_r = type_reduce(*system)
    assert y_l <= y_r + 1e-12
    assert min(yl) - 1e-12 <= y_l
    assert y_r <= max(yr) + 1e-12


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 9).flatmap(lambda m: st.tuples(
    st.lists(st.floats(0.01, 1.0), min_size=m, max_size=m),
    st.lists(st.floats(-5.0, 5.0), min_size=m, max_size=m))))
def test_type1_system_reduces_to_the_weighted_average(case):
    f, y = case
    expected = sum(fi * yi for fi, yi in zip(f, y)) / sum(f)
    for method in FAST + ("exhaustive",):
        y_l, y_r = type_reduce(f, f, y, y, method=method)
        assert y_l == pytest.approx(expected, abs=1e-9)
        assert y_r == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize("method", FAST + ("exhaustive",))
def test_degenerate_inputs_reduce_correctly(method):
    assert type_reduce([0.3], [0.9], [-1.0], [2.0], method) == pytest.approx((-1.0, 2.0))
    assert type_reduce([0.0], [0.4], [1.0], [1.5], method) == pytest.approx((1.0, 1.5))
    # all lower firings zero: the extremes are the extreme consequents of the rules that may fire
    got = type_reduce([0, 0, 0], [0.2, 0.5, 0.0], [1.0, 3.0, -7.0], [2.0, 4.0, 9.0], method)
    assert got == pytest.approx((1.0, 4.0))
    # equal consequents
    assert type_reduce([0.1, 0.2], [0.5, 0.6], [0.3, 0.3], [0.3, 0.3], method) == pytest.approx((0.3, 0.3))
    # a 3-rule case by hand: y_l switches after the smallest consequent, y_r before the largest
    y_l, y_r = type_reduce([0.2, 0.0, 0.1], [0.5, 0.4, 0.1], [0.1, 0.5, -0.3], [0.3, 0.9, 0.2], method)
    assert y_l == pytest.approx((-0.3 * 0.1 + 0.1 * 0.2 + 0.5 * 0.0) / 0.3)
    assert y_r == pytest.approx((0.3 * 0.2 + 0.9 * 0.4 + 0.2 * 0.1) / 0.7)


def test_consequents_in_any_order_give_the_same_result():
    fl, fu, yl, yr = [0.1, 0.3, 0.0, 0.2], [0.4, 0.8, 0.3, 0.2], [2.0, -1.0, 0.5, 1.0], [2.5, 0.0, 0.7, 3.0]
    perm = [2, 0, 3, 1]
    shuffled = [[v[i] for i in perm] for v in (fl, fu, yl, yr)]
    assert type_reduce(*shuffled) == pytest.approx(type_reduce(fl, fu, yl, yr), abs=1e-12)


@pytest.mark.parametrize("args, match", [
    (([0.1], [0.5], [2.0], [1.0]), r"y_left\[0\] = 2.0 > y_right"),
    (([0.0, 0.0], [0.0, 0.0], [0.0, 1.0], [1.0, 2.0]), "all firings are zero"),
    (([math.nan], [0.5], [0.0], [1.0]), r"f_lower\[0\] is not finite"),
    (([0.1], [0.5], [0.0], [math.inf]), r"y_right\[0\] is not finite"),
    (([0.6], [0.5], [0.0], [1.0]), r"f_lower\[0\] = 0.6 > f_upper"),
    (([-0.1], [0.5], [0.0], [1.0]), "negative"),
    (([], [], [], []), "at least one rule"),
    (([0.1, 0.2], [0.5], [0.0], [1.0]), "equal length"),
])
def test_bad_input_raises_a_clear_value_error(args, match):
    with pytest.raises(ValueError, match=match):
        type_reduce(*args)


def test_firings_far_below_the_largest_count_as_zero():
    # a lone 1e-38 upper firing would otherwise decide y_r = 2.5 against a 0.14 firing at 1.875
    system = ([0.0, 0.0], [1.9e-38, 0.137], [2.5, 0.375], [2.5, 1.875])
    for method in FAST + ("exhaustive",):
        assert type_reduce(*system, method=method) == pytest.approx((0.375, 1.875))


def test_unknown_method_is_rejected():
    with pytest.raises(ValueError, match="unknown method 'nie-tan'"):
        type_reduce([0.1], [0.2], [0.0], [1.0], method="nie-tan")


def test_eiasc_equals_pyit2fls_eiasc_on_random_inputs():
    pyit2fls = pytest.importorskip("pyit2fls")
    rng = np.random.default_rng(7)
    for _ in range(300):
        m = int(rng.integers(2, 10))
        f = np.sort(rng.random((m, 2)), axis=1)
        y = np.sort(rng.normal(0.0, 2.0, (m, 2)), axis=1)
        theirs = pyit2fls.EIASC_algorithm(np.column_stack([y, f]))
        ours = type_reduce(f[:, 0], f[:, 1], y[:, 0], y[:, 1])
        assert ours == pytest.approx((float(theirs[0]), float(theirs[1])), abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.lists(systems(max_rules=9, min_rules=9), min_size=1, max_size=6))
def test_batch_type_reduce_matches_scalar(batch):
    arrays = [np.array([s[k] for s in batch]) for k in range(4)]
    y_l, y_r = batch_type_reduce(*arrays)
    for i, system in enumerate(batch):
        ref = type_reduce(*system)
        assert y_l[i] == pytest.approx(ref[0], abs=1e-9)
        assert y_r[i] == pytest.approx(ref[1], abs=1e-9)


def test_batch_type_reduce_rejects_bad_input():
    ok = np.array([[0.1, 0.2]])
    with pytest.raises(ValueError, match="non-finite"):
        batch_type_reduce(ok, ok, np.array([[math.nan, 0.0]]), ok)
    with pytest.raises(ValueError, match="all firings are zero"):
        batch_type_reduce(ok * 0, ok * 0, ok, ok)
    with pytest.raises(ValueError, match="y_left > y_right"):
        batch_type_reduce(ok, ok, ok + 1.0, ok)
    with pytest.raises(ValueError, match="shape"):
        batch_type_reduce(ok, np.ones((1, 3)), ok, ok)
