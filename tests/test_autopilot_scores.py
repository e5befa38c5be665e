"""How the real-autopilot comparison (``tests/autopilot_tracking.py``) scores a step: how long it rings."""

from __future__ import annotations

import numpy as np
import pytest

from autopilot_tracking import ring_times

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
