"""The 9-rule TSK base of Table 1: firing intervals (eq. 7) and consequents."""

from __future__ import annotations

import pytest

from esaf2c_offboard.fuzzy import (
    N_PARAMS,
    RULE_LABELS,
    Partition,
    RuleBase,
    consequents,
    it2_evaluate,
)


def test_rules_follow_table1_order():
    assert RULE_LABELS[0] == ("N", "N")
    assert RULE_LABELS[1] == ("N", "Z")
    assert RULE_LABELS[4] == ("Z", "Z")
    assert RULE_LABELS[8] == ("P", "P")


def test_product_firing_multiplies_memberships_of_each_input():
    rb = RuleBase(Partition())
    le = rb.memberships(1.0)
    ld = rb.memberships(-3.0)
    fl, fu = rb.firing(1.0, -3.0)
    # rule index = 3 * row(e) + row(edot), so (Z, N) is index 3
    assert fl[3] == pytest.approx(le[1] * ld[0])
    assert fu[3] == pytest.approx(le[4] * ld[3])
    assert fu[8] == pytest.approx(le[5] * ld[5])
    assert fu[5] == 0.0  # edot = -3 is not P
    assert all(lo <= up for lo, up in zip(fl, fu))


def test_min_t_norm_takes_the_smaller_membership():
    rb = RuleBase(Partition(), t_norm="min")
    le = rb.memberships(1.0)
    ld = rb.memberships(-3.0)
    fl, fu = rb.firing(1.0, -3.0)
    assert fl[3] == pytest.approx(min(le[1], ld[0]))
    assert fu[4] == pytest.approx(min(le[4], ld[4]))


def test_unknown_t_norm_is_rejected():
    with pytest.raises(ValueError, match="t_norm"):
        RuleBase(t_norm="max")


def test_consequents_are_linear_in_e_and_edot_and_ordered():
    params = [0.0] * N_PARAMS
    params[0:6] = [1.0, 2.0, 3.0, 0.5, 0.0, 0.0]   # rule 1: v_l = 1 + 2 e + 3 edot, v_r = 0.5
    yl, yr = consequents(params, 0.5, -1.0)
    assert yl[0] == pytest.approx(-1.0) and yr[0] == pytest.approx(0.5)
    yl, yr = consequents(params, 1.0, 1.0)
    assert yl[0] == pytest.approx(0.5) and yr[0] == pytest.approx(6.0)
    assert yl[1:] == [0.0] * 8


def test_constant_consequents_give_that_constant():
    params = [0.7, 0.0, 0.0, 0.7, 0.0, 0.0] * 9
    assert it2_evaluate(RuleBase(), params, 1.3, -0.4) == pytest.approx(0.7)


def test_it2_evaluate_rejects_bad_input():
    with pytest.raises(ValueError, match="finite"):
        it2_evaluate(RuleBase(), [0.0] * N_PARAMS, float("nan"), 0.0)
    with pytest.raises(ValueError, match="54"):
        it2_evaluate(RuleBase(), [0.0] * 5, 0.0, 0.0)
