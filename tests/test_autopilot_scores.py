"""How the real-autopilot comparison (``tests/autopilot_tracking.py``) scores a step: how long it rings."""

from __future__ import annotations

import numpy as np
import pytest

from autopilot_tracking import ring_times, step_scores
from esaf2c_offboard.mission import Mission
from esaf2c_offboard.mission.config import MissionConfig, Waypoint

T = np.arange(0.0, 10.0, 0.02)


def test_the_ring_runs_from_the_first_arrival_to_the_last_exit_from_the_band():
    x = np.clip(0.5 * (1.0 - T), 0.0, None)         # 0.5 m closed at 0.5 m/s: within 2.5 cm from 0.95 s
    x[(T >= 2.0) & (T < 2.2)] = 0.05                # one excursion out of the band, back at 2.2 s
    y = np.where(T < 4.0, 0.5 * np.exp(-T), 0.0)    # never leaves the band once in it
    z = np.full_like(T, 0.05)                       # no step on z: 5 cm is under MIN_STEP_M
    err = np.stack([x, y, z], axis=1)
    ring = ring_times(T, err, np.array([0.0]), [10.0])
    assert ring[0] == pytest.approx(2.2 - 0.96, abs=0.021)
    assert ring[1] == 0.0
    assert ring[2] is None


def test_a_step_that_never_settles_rings_its_whole_window_and_a_later_change_counts_on_its_own():
    err = np.zeros((T.size, 3))
    err[:, 0] = np.where(np.cos(np.pi * T) >= 0.0, 0.3, -0.3)          # a limit cycle, never inside the band
    err[T >= 5.0, 1] = 0.2 * np.exp(-(T[T >= 5.0] - 5.0) / 0.2)        # y steps at the second change only
    ring = ring_times(T, err, np.array([0.0, 5.0]), [5.0, 10.0])
    assert ring[0] == pytest.approx(5.0)
    assert ring[1] == 0.0


def test_the_reference_lead_before_a_change_is_neither_settled_nor_ringing():
    """The app leaves for the next point up to its reference's lead before the change: a 0.2 m step at 5 s met
    0.25 s early counts in neither the settled error nor the ring of the window before it."""
    mission = Mission(MissionConfig(points=(Waypoint(0.0, 0.0, 1.0, 5.0), Waypoint(0.0, 0.0, 1.2, 5.0))),
                      (0.0, 0.0, 0.0))
    t = np.arange(0.0, 10.0, 0.02)
    z = np.where(t < 4.75, -1.0, -1.2)      # on each point exactly, early by 0.25 s
    z[t < 1.0] = -0.85                      # the take-off's last 0.15 m, closed at 1 s
    pos = np.stack([np.zeros_like(t), np.zeros_like(t), z], axis=1)
    early = step_scores(mission, t, pos, settle_s=3.0, lead_s=0.3)
    assert early["settled_m"][2] == 0.0 and early["ring_s"][2] == 0.0
    late = step_scores(mission, t, pos, settle_s=3.0)
    assert late["settled_m"][2] > 0.04 and late["ring_s"][2] > 3.7   # from 1 s to the window's end
