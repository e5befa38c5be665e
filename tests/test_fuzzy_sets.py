"""IT2 trapezoidal sets, eqs. (3)-(4), and the N/Z/P partition."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from esaf2c_offboard.fuzzy import IT2Trapezoid, Partition, RuleBase


def test_lower_mf_follows_eq3_and_upper_mf_follows_eq4():
    s = IT2Trapezoid(m=1.0, a=2.0, b=3.0, c=0.5, d=1.0, w=0.8)
    # eq. (3): height w, half-width a, plateau c
    assert s.lower(1.0) == pytest.approx(0.8)
    assert s.lower(1.5) == pytest.approx(0.8)
    assert s.lower(2.0) == pytest.approx(0.8 * (1.0 + 2.0 - 2.0) / (2.0 - 0.5))
    assert s.lower(-0.5) == pytest.approx(0.8 * (-0.5 - 1.0 + 2.0) / 1.5)
    assert s.lower(3.0) == 0.0
    # eq. (4): height 1, half-width b, plateau d
    assert s.upper(2.0) == pytest.approx(1.0)
    assert s.upper(3.0) == pytest.approx((1.0 + 3.0 - 3.0) / 2.0)
    assert s.upper(-1.5) == pytest.approx((-1.5 - 1.0 + 3.0) / 2.0)
    assert s.upper(4.0) == 0.0
    assert s.membership(2.5) == (s.lower(2.5), s.upper(2.5))


def test_simplified_set_has_triangular_lower_and_trapezoidal_upper():
    s = IT2Trapezoid.simplified(m=0.0, b=5.0, d=1.0)
    assert (s.a, s.c, s.w) == (5.0, 0.0, 1.0)
    assert s.lower(1.0) == pytest.approx(0.8)
    assert s.upper(1.0) == pytest.approx(1.0)
    assert s.upper(3.0) == pytest.approx(0.5)
    assert s.lower(3.0) == pytest.approx(0.4)


def test_type1_set_has_equal_lower_and_upper():
    s = IT2Trapezoid.type1(m=0.0, b=4.0, d=1.0)
    assert s.is_type1
    for x in (-4.5, -2.0, 0.0, 0.7, 2.5, 3.9):
        assert s.lower(x) == s.upper(x)


def test_shoulders_saturate_outside_their_plateau():
    n = IT2Trapezoid.simplified(m=-5.0, b=5.0, d=1.0, side="left")
    p = IT2Trapezoid.simplified(m=5.0, b=5.0, d=1.0, side="right")
    assert n.membership(-50.0) == (1.0, 1.0)
    assert p.membership(50.0) == (1.0, 1.0)
    assert n.upper(-3.0) == pytest.approx(0.75)
    assert p.lower(2.0) == pytest.approx(0.4)


@pytest.mark.parametrize("kwargs, name", [
    (dict(m=0, a=1.0, b=2.0, c=0.0, d=2.0), "b"),
    (dict(m=0, a=3.0, b=2.0, c=0.0, d=0.5), "a"),
    (dict(m=0, a=1.0, b=2.0, c=0.8, d=0.5), "c"),
    (dict(m=0, a=1.0, b=2.0, c=0.0, d=0.5, w=0.0), "w"),
    (dict(m=0, a=1.0, b=2.0, c=0.0, d=0.5, w=1.5), "w"),
    (dict(m=math.nan, a=1.0, b=2.0), "m"),
    (dict(m=0, a=1.0, b=2.0, side="middle"), "side"),
    (dict(m=0, a=1.0, b=2.0, c=-0.1), "c"),
])
def test_invalid_set_parameters_raise_naming_the_parameter(kwargs, name):
    with pytest.raises(ValueError, match=rf"parameter {name}\b"):
        IT2Trapezoid(**kwargs)


@given(st.floats(-3, 3), st.floats(0.1, 3), st.floats(0, 1), st.floats(0, 1), st.floats(0, 1),
       st.floats(0.05, 1), st.floats(-10, 10), st.sampled_from(["none", "left", "right"]))
def test_lower_never_exceeds_upper(m, a, fb, fc, fd, w, x, side):
    b = a * (1.0 + fb)
    c = fc * a * 0.99
    d = c + fd * (b - c) * 0.99
    s = IT2Trapezoid(m=m, a=a, b=b, c=c, d=d, w=w, side=side)
    lo, up = s.membership(x)
    assert 0.0 <= lo <= up + 1e-12 <= 1.0 + 1e-12


def test_partition_clamps_inputs_to_the_universe_and_some_rule_always_fires():
    rb = RuleBase(Partition())
    assert rb.memberships(12.0) == rb.memberships(5.0)
    for x in (-5.0, -2.5, 0.0, 2.5, 5.0):
        assert max(rb.memberships(x)[3:]) > 0.0
    assert rb.memberships(0.0) == (0.0, 1.0, 0.0, 0.0, 1.0, 0.0)


def test_partition_rejects_sets_that_leave_gaps():
    with pytest.raises(ValueError, match="half_width"):
        Partition(universe=5.0, half_width=2.0, plateau=0.5)
    with pytest.raises(ValueError, match="plateau"):
        Partition(plateau=-1.0)


@given(st.floats(-7.0, 7.0), st.floats(0.0, 2.0), st.booleans())
def test_rule_base_memberships_equal_the_partition_sets(x, plateau, type1):
    p = Partition(universe=5.0, half_width=4.0, plateau=plateau, type1=type1)
    xc = p.clamp(x)
    expected = [s.lower(xc) for s in p.sets()] + [s.upper(xc) for s in p.sets()]
    assert RuleBase(p).memberships(x) == pytest.approx(expected, abs=1e-12)
