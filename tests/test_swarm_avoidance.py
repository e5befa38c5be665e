"""The swarm's avoidance, transit and slot outcome: pure checks, and proof in the pure closed loop of
:mod:`sim_bridge.bench.avoidance` (the app's batch control path flying the batch plant, with setpoints delayed
and positions aged; no SITL, no clock).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from esaf2c_offboard.control.path import PathSettings, shape_setpoints
from esaf2c_offboard.swarm.avoidance import AvoidanceSettings, avoid
from esaf2c_offboard.swarm.formation import (
    SlotFailure,
    SlotTracker,
    home_conflicts,
    on_leash,
    separations,
    swarm_exit,
    transit_duration_s,
    transit_layers_m,
    transit_leashed,
    transit_reference,
)
from sim_bridge.bench.avoidance import MIN_SEP_M, Result, Scenario, fly, grid


def permuted(seed: int) -> np.ndarray:
    """A 4 x 4 grid's slots (4 m apart) in a seeded random order."""
    g = grid(16)
    return g[np.random.default_rng(seed).permutation(16)]


HEAD_ON = (np.array([[0.0, 0.0, -1.0], [8.0, 0.0, -1.0]]), np.array([[8.0, 0.0, -1.0], [0.0, 0.0, -1.0]]))
FOUR_WAY = (np.array([[6.0, 0.0, -1.0], [0.0, 6.0, -1.0], [-6.0, 0.0, -1.0], [0.0, -6.0, -1.0]]),
            np.array([[-6.0, 0.0, -1.0], [0.0, -6.0, -1.0], [6.0, 0.0, -1.0], [0.0, 6.0, -1.0]]))
SCENARIOS = {
    "head_on_1x": Scenario(*HEAD_ON, 1),
    "head_on_4x": Scenario(*HEAD_ON, 4),
    "four_way_1x": Scenario(*FOUR_WAY, 1),
    "four_way_4x": Scenario(*FOUR_WAY, 4),
    "grid_reversed": Scenario(grid(16), grid(16)[::-1].copy(), 4, layers=2),
    **{f"grid_seed{k}": Scenario(grid(16), permuted(k), 4, layers=2) for k in (1, 2, 3)},
    "blocked": Scenario(grid(4), grid(4) + np.array([[0.0, -8.0, 0.0]] * 3 + [[20.0, -8.0, 0.0]]), 1, held=(1,),
                        fence_north_m=10.0),
}


@pytest.fixture(scope="module")
def flown() -> dict[str, Result]:
    """Every scenario, flown once in one batch (78 vehicles; a minute on a quiet machine, minutes on a loaded one)."""
    return dict(zip(SCENARIOS, fly(list(SCENARIOS.values()))))


@pytest.mark.timeout(900)
@pytest.mark.parametrize("name", [k for k in SCENARIOS if k != "blocked"])
def test_every_vehicle_reaches_its_slot_and_keeps_its_separation(flown: dict[str, Result], name: str) -> None:
    r = flown[name]
    assert r.exit == (0, "ok"), f"{name}: {r.exit[1]}; misses {np.round(r.miss_m, 2).tolist()}"
    assert all(r.reached)
    assert r.least_m >= 0.8 * MIN_SEP_M, f"{name}: least separation {r.least_m:.2f} m"


@pytest.mark.parametrize("name", ["head_on_1x", "head_on_4x"])
def test_a_head_on_pair_passes_within_the_runaway_error_bound(flown: dict[str, Result], name: str) -> None:
    assert flown[name].max_error_m < 5.0, f"{name}: tracking error {flown[name].max_error_m:.1f} m"


def test_a_held_vehicle_and_a_slot_beyond_the_fence_are_named_and_the_others_arrive(flown: dict[str, Result]) -> None:
    r = flown["blocked"]
    code, reason = r.exit
    assert code == 1
    assert "vehicle 1:" in reason and "vehicle 3: slot not reached" in reason
    assert "vehicle 0" not in reason and "vehicle 2" not in reason
    assert r.reached == [True, False, True, False]
    assert r.failures[3] is SlotFailure.NOT_REACHED


SETTINGS = AvoidanceSettings(radius_m=MIN_SEP_M)


def test_a_head_on_pair_turns_each_to_its_own_right_and_slows() -> None:
    pos = np.array([[0.0, 0.0, -1.0], [4.0, 0.0, -1.0]])
    vel = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    step = avoid(pos, vel, vel, vel, np.ones(2, dtype=bool), SETTINGS)
    assert step.adjusted.tolist() == [True, True]
    north_bound, south_bound = step.u_safe
    assert north_bound[1] > 0.03 and south_bound[1] < -0.03  # east for the one flying north, west for the other
                                                              # (a 0.04 m/s slew step from the last setpoint)
    assert north_bound[0] < 1.0 and south_bound[0] > -1.0
    np.testing.assert_allclose(north_bound, -south_bound, atol=1e-12)


def test_vehicles_clear_of_each_other_get_the_path_shaping_unchanged() -> None:
    pos = grid(9, 10.0)
    ask = np.tile([[3.0, 3.0, 0.0]], (9, 1))
    last = np.tile([[0.5, 0.0, 0.0]], (9, 1))
    step = avoid(pos, last, ask, last, np.ones(9, dtype=bool), SETTINGS)
    assert not step.adjusted.any()
    path = shape_setpoints(ask, last, 0.01, PathSettings())   # slewed 4 m/s^2 x 0.01 s from the last, then limited
    np.testing.assert_allclose(step.u_safe, path, atol=1e-15)


def test_two_vehicles_at_one_spot_part_east_and_west_by_index_and_a_nan_ask_holds() -> None:
    pos = np.zeros((3, 3))
    pos[2] = (50.0, 0.0, 0.0)
    ask = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]])
    last = np.zeros((3, 3))
    step = avoid(pos, last, ask, last, np.ones(3, dtype=bool), SETTINGS)
    assert step.u_safe[0, 1] > 0.0 > step.u_safe[1, 1]
    np.testing.assert_array_equal(step.u_safe[2], [0.0, 0.0, 0.0])


def test_an_old_position_and_a_long_dead_time_act_earlier() -> None:
    pos = np.array([[0.0, 0.0, -1.0], [6.0, 0.0, -1.0]])
    vel = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    fresh = avoid(pos, vel, vel, vel, np.ones(2, dtype=bool), dataclasses.replace(SETTINGS, horizon_s=1.5))
    late = avoid(pos, vel, vel, vel, np.ones(2, dtype=bool), dataclasses.replace(SETTINGS, horizon_s=1.5), 0.3, 0.2)
    assert not fresh.adjusted.any() and late.adjusted.all()


def test_the_transit_cruises_at_its_speed_and_stops_at_the_slot() -> None:
    start = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])
    slot = np.array([[10.0, 0.0, -1.0], [0.2, 0.0, -1.0]])
    total = transit_duration_s(start, slot, 1.0, 0.5)
    assert total[0] == pytest.approx(12.0)               # 10 m at 1 m/s plus the ramps' 2 s
    pos, vel = transit_reference(start, slot, 1.0, 0.5, 6.0)
    np.testing.assert_allclose(pos[0], [5.0, 0.0, -1.0])
    np.testing.assert_allclose(vel[0], [1.0, 0.0, 0.0])
    assert vel[1, 0] == 0.0 and pos[1, 0] == pytest.approx(0.2)   # a short leg: a triangle, done by then
    end, still = transit_reference(start, slot, 1.0, 0.5, np.array([30.0, 30.0]))
    np.testing.assert_allclose(end, slot)
    np.testing.assert_array_equal(still, 0.0)


def test_vehicles_reporting_one_home_are_named_with_their_homes() -> None:
    homes = [(47.3977420, 8.5455940, 488.0), (47.3977420, 8.5455940, 488.4), (47.3977420, 8.5456470, 488.0)]
    lines = home_conflicts(homes, 1.5)
    assert len(lines) == 1
    assert lines[0].startswith("vehicles 0 and 1 report homes 0.00 m apart") and "47.3977420, 8.5455940" in lines[0]
    assert home_conflicts(homes[::2], 1.5) == []


def test_a_vehicle_braked_longer_than_max_hold_fails_even_at_its_slot() -> None:
    tracker = SlotTracker(2, 0.3, 10.0)
    slots = np.zeros((2, 3))
    both = np.ones(2, dtype=bool)
    for k in range(1200):
        tracker.update(both, k * 0.01, slots + [[0.1, 0.0, 0.0], [0.0, 0.0, 0.0]], slots, 0.01,
                       np.array([False, k < 1100]), np.array([k < 50, False]))
    first, second = tracker.outcomes()
    assert first.reached and first.failure is None and first.time_to_slot_s == 0.0 and first.avoid_steps == 50
    assert second.failure is SlotFailure.HELD and second.held_s == pytest.approx(11.0)
    assert swarm_exit([first, second], 10.0) == (1, "vehicle 1: braked 11.0 s, over swarm.max_hold_s = 10 s")
    assert swarm_exit([first], 10.0) == (0, "ok")


def test_the_guard_predicts_from_positions_carried_over_their_age() -> None:
    pos = np.array([[0.0, 0.0, -1.0], [4.0, 0.0, -1.0]])
    vel = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    flying = np.ones(2, dtype=bool)
    fresh, least = separations(pos, vel, flying, 1.5, 1.0)
    late, least_late = separations(pos, vel, flying, 1.5, 1.0, np.array([0.4, 0.4]))
    assert not fresh.any() and late.all()           # 4 m closing at 2 m/s: 2 m in 1 s; 1.2 m from 0.4 s later
    np.testing.assert_allclose([least, least_late], 4.0)


def test_a_layered_transit_climbs_crosses_and_comes_down_to_the_slot() -> None:
    start = np.array([[0.0, 0.0, -1.0], [0.0, 4.0, -1.0]])
    slot = np.array([[8.0, 4.0, -1.0], [8.0, 0.0, -1.0]])
    up = transit_layers_m(2, 2, 2.0)
    np.testing.assert_array_equal(up, [2.0, 4.0])
    total = transit_duration_s(start, slot, 1.0, 0.5, up, 0.5)
    assert total[1] - total[0] == pytest.approx(2 * 2.0 / 0.5)   # 2 m more up and down at 0.5 m/s
    mid, _ = transit_reference(start, slot, 1.0, 0.5, total / 2, up, 0.5)
    np.testing.assert_allclose(mid[:, 2], [-3.0, -5.0])
    end, still = transit_reference(start, slot, 1.0, 0.5, total, up, 0.5)
    np.testing.assert_allclose(end, slot, atol=1e-12)
    np.testing.assert_array_equal(still, 0.0)


def fly_leashed(leash_m: float | None, braked_s: tuple[float, float] = (0.0, 0.0),
                pushed_s: tuple[float, float] = (0.0, 0.0), push_mps: tuple[float, float, float] = (2.0, 0.0, 0.0),
                ) -> tuple[float, np.ndarray, float]:
    """A point vehicle on a 12 m layered transit north, as the path flies it: velocity = the reference's
    (feed-forward) plus 2/s x the error, the controller's share saturated at 1 m/s and the whole at 2 m/s; braked to
    rest over ``braked_s`` or pushed by ``push_mps`` (NED) more over ``pushed_s`` (s; the guard, the avoidance), its
    transit clock held by :func:`transit_leashed` and its reference drawn in by :func:`on_leash` (None: neither).
    Its largest error (m), where it ends (NED m) and when the transit's clock ended with it at its slot (s)."""
    start, slot = np.array([[0.0, 0.0, -1.0]]), np.array([[12.0, 0.0, -1.0]])
    pos, tau, worst, dt = start.copy(), 0.0, 0.0, 0.02
    duration = float(transit_duration_s(start, slot, 1.5, 0.5, 1.8, 1.0)[0])
    for k in range(3000):
        t = k * dt
        if leash_m is not None and transit_leashed(start, slot, 1.5, 0.5, np.array([tau]), pos, leash_m, 1.8, 1.0)[0]:
            tau -= dt   # the clock stands still over this step
        ref, ref_vel = transit_reference(start, slot, 1.5, 0.5, tau, 1.8, 1.0)
        if leash_m is not None:
            ref = on_leash(ref, pos, leash_m)
        worst = max(worst, float(np.linalg.norm(ref - pos)))
        pull = 2.0 * (ref - pos)
        u = ref_vel + pull * min(1.0, 1.0 / max(float(np.linalg.norm(pull)), 1e-9))
        u *= min(1.0, 2.0 / max(float(np.linalg.norm(u)), 1e-9))
        if braked_s[0] <= t < braked_s[1]:
            u[:] = 0.0
        if pushed_s[0] <= t < pushed_s[1]:
            u += push_mps
        pos = pos + u * dt
        tau += dt
        if tau >= duration and np.linalg.norm(pos - slot) < 0.02:
            return worst, pos[0], t
    return worst, pos[0], math.inf


def test_a_transit_on_its_leash_never_leads_a_braked_vehicle_by_more_than_the_leash_and_it_reaches_its_slot() -> None:
    free_error, _, free_s = fly_leashed(1.0)
    lead, end, done_s = fly_leashed(1.0, braked_s=(6.0, 10.0))   # braked 4 s at cruise, as the guard did
    assert free_error < 0.5                                       # unhindered, the leash never acts
    assert lead <= 1.0 + 1.5 * 0.02 + 1e-9                        # held: never more than the leash (one step) ahead
    np.testing.assert_allclose(end, [12.0, 0.0, -1.0], atol=0.02)
    assert 1.0 < done_s - free_s < 4.0                           # later, by less than it was braked: no deadlock
    assert fly_leashed(None, braked_s=(6.0, 10.0))[0] > 5.0       # the clock running on: past failsafe.max_error_m


def test_a_vehicle_pushed_past_its_transits_reference_lets_its_clock_run_and_reaches_its_slot() -> None:
    error, end, done_s = fly_leashed(1.0, pushed_s=(6.0, 8.0))   # pushed 4 m on, as the avoidance did
    assert error < 3.0                # the reference catches up (held there, it ran away: 30 m, past its slot)
    np.testing.assert_allclose(end, [12.0, 0.0, -1.0], atol=0.02)
    assert done_s < fly_leashed(1.0)[2] + 1.0


def test_a_vehicle_pushed_aside_stays_within_the_leash_of_its_reference_and_reaches_its_slot() -> None:
    error, end, _ = fly_leashed(1.0, pushed_s=(6.0, 10.0), push_mps=(0.0, 1.5, 0.0))   # pushed 6 m east over 4 s
    assert error <= 1.0 + 1e-9
    np.testing.assert_allclose(end, [12.0, 0.0, -1.0], atol=0.02)
    assert fly_leashed(None, pushed_s=(6.0, 10.0), push_mps=(0.0, 1.5, 0.0))[0] > 1.5


def test_solving_some_vehicles_among_all_gives_their_setpoints_of_all_solved() -> None:
    # what one process of a swarm flown by several solves: its own vehicles, the others' only as neighbours
    rng = np.random.default_rng(3)
    n = 24
    pos = np.column_stack((rng.uniform(-6.0, 6.0, (n, 2)), np.full(n, -1.0)))
    vel = rng.uniform(-1.0, 1.0, (n, 3)) * np.array([1.0, 1.0, 0.0])
    ask = -pos * np.array([0.5, 0.5, 0.0])
    active = np.ones(n, dtype=bool)
    every = avoid(pos, vel, ask, vel, active, SETTINGS, 0.02, 0.01)
    mine = np.zeros(n, dtype=bool)
    mine[:10] = True
    some = avoid(pos, vel, ask, vel, active, SETTINGS, 0.02, 0.01, solve=mine)
    assert every.adjusted[:10].any()
    np.testing.assert_allclose(some.u_safe[mine], every.u_safe[mine], atol=1e-9)
    assert (some.adjusted[mine] == every.adjusted[mine]).all() and not some.adjusted[~mine].any()
