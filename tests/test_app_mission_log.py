"""Mission references, the edot filter, the CSV log and the summary (pure parts of the app)."""

from __future__ import annotations

import csv
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from esaf2c_offboard.config import load_config
from esaf2c_offboard.control import AXES, make_controller
from esaf2c_offboard.control.path import ControlPath, PathSettings
from esaf2c_offboard.log import FlightLog, FlightSummary, Sample
from esaf2c_offboard.mission import Mission, MissionTable
from esaf2c_offboard.mission.config import MissionConfig, Waypoint


def test_case1_reference_steps_to_the_point_then_to_1_2_m_after_5_s_in_ned():
    m = Mission(load_config().mission, (0.0, 0.0, 0.0))
    assert m.reference(0.0) == ((0.7, 0.8, -1.0), (0.0, 0.0, 0.0))
    assert m.reference(4.99)[0] == (0.7, 0.8, -1.0)
    assert m.reference(5.0)[0] == (0.7, 0.8, -1.2)
    assert m.duration_s == 30.0 and m.change_times_s == [0.0, 5.0]
    assert m.first_target_ned_m == (0.7, 0.8, -1.0)


def test_waypoints_travel_at_cruise_speed_with_the_matching_velocity_reference():
    cfg = MissionConfig(kind="waypoints", points=(Waypoint(1.0, 0.0, 1.0, 2.0), Waypoint(1.0, 2.0, 1.0, 1.0)),
                        cruise_mps=0.5)
    m = Mission(cfg, (0.0, 0.0, -1.0))
    pos, vel = m.reference(1.0)
    assert pos == pytest.approx((0.5, 0.0, -1.0)) and vel == pytest.approx((0.5, 0.0, 0.0))
    assert m.reference(2.5) == ((1.0, 0.0, -1.0), (0.0, 0.0, 0.0))
    pos, vel = m.reference(6.0)
    assert pos == pytest.approx((1.0, 1.0, -1.0)) and vel == pytest.approx((0.0, 0.5, 0.0))
    assert m.duration_s == pytest.approx(2.0 + 2.0 + 4.0 + 1.0)


@given(st.floats(0.0, 100.0))
def test_sine_velocity_reference_is_the_derivative_of_the_position_reference(t):
    m = Mission(MissionConfig(kind="sine", sine_period_s=7.0), (0.0, 0.0, 0.0))
    h = 1e-5
    (p0, v), (p1, _) = m.reference(t), m.reference(t + h)
    for i in range(3):
        assert (p1[i] - p0[i]) / h == pytest.approx(v[i], abs=1e-3)
    assert -p0[2] == pytest.approx(1.0 + 0.2 * math.sin(2 * math.pi * t / 7.0))


def test_mission_table_gives_each_vehicles_own_reference_at_each_axis_time():
    """A swarm's table of missions (hover, waypoints, sine, identify, none; local-frame shifts) gives what each
    vehicle's own Mission gives, each axis at its own time, before, during and after the mission."""
    cfg = load_config().mission
    missions = [
        Mission(cfg, (0.0, 0.0, 0.0)),
        Mission(MissionConfig(kind="waypoints", points=(Waypoint(1.0, 0.0, 1.0, 2.0), Waypoint(1.0, 2.0, 1.5, 1.0)),
                              cruise_mps=0.5), (0.3, -0.2, -1.0)),
        Mission(MissionConfig(kind="sine", sine_period_s=7.0), (0.0, 0.0, 0.0)),
        Mission(load_config(None, ['mission.kind="identify"']).mission, (0.0, 0.0, -1.0)),
        None,
    ]
    shifts = [(0.0, 0.0, 0.0), (0.5, -0.25, 0.1), (0.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 0.0, 0.0)]
    table = MissionTable(missions, shifts)
    rng = np.random.default_rng(5)
    worst = 0.0
    for _ in range(400):
        t = rng.uniform(-1.0, 45.0, (len(missions), 3))
        pos, vel = table.reference(t)
        for i, m in enumerate(missions):
            for a in range(3):
                p, v = m.reference(float(t[i, a])) if m is not None else ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
                worst = max(worst, abs(pos[i, a] - p[a] - shifts[i][a]), abs(vel[i, a] - v[a]))
    assert worst < 1e-12
    assert pos[1].tolist() != pos[0].tolist()


def test_edot_as_a_filtered_difference_converges_to_the_slope_of_a_ramp():
    path = ControlPath(PathSettings(edot="difference", edot_filter_hz=20.0, predict_s=0.0),
                       [make_controller("pid", a) for a in AXES])
    def hold(t_s: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        return (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    for k in range(200):                          # e = 0 - x: the vehicle moves at (-0.5, 1, 0) m/s
        out = path.step(0.01 * k, (-0.5 * 0.01 * k, 0.01 * k, 0.0), (0.0, 0.0, 0.0), 0.01 * k, hold, 0.01)
    assert out.edot == pytest.approx((0.5, -1.0, 0.0), rel=1e-6)


def _sample(t: float, x: float) -> Sample:
    z3 = (0.0, 0.0, 0.0)
    return Sample(t, t, "control", (x, 0.0, -1.0), z3, (1.0, 0.0, -1.0), (1.0 - x, 0.0, 0.0), z3, z3, z3, z3,
                  ((0.1, 0.2), (), ()), "", 100.0 + t)


def test_summary_has_rmse_rise_settling_rate_and_latency():
    samples = [_sample(0.01 * k, min(0.01 * k, 1.0)) for k in range(501)]  # ramp to 1 m in 1 s, then hold
    summary = FlightSummary(change_times_s=[0.0], first_target_ned_m=(1.0, 0.0, -1.0), first_segment_end_s=5.0,
                            settle_s=2.0)
    for sample in samples:
        summary.add(sample)
    s = summary.result(rate_hz=100.0, counters={"lost": 2}, missed_deadlines=3, failsafe=None, landed=True,
                       exit_reason="ok", controller="esaf2c", autopilot="px4")
    assert s["t_r_s"]["x"] == pytest.approx(0.8, abs=0.011) and s["t_s_s"]["x"] == pytest.approx(0.99, abs=0.011)
    assert s["rmse_settled_m"]["x"] == pytest.approx(0.0, abs=1e-12) and s["rmse_m"]["x"] > 0.2
    assert s["loop_rate_hz"] == pytest.approx(100.0) and s["missed_deadlines"] == 3  # the flight's count
    assert s["latency_us"]["p50"] == pytest.approx(102.5, rel=5e-4) and s["counters"] == {"lost": 2}
    assert s["failsafe"] is None and s["landed"] and s["exit"] == "ok"


def test_the_loop_rate_counts_the_time_the_mission_clock_was_held():
    # 301 steps at 100 Hz, the mission clock held over 100 of them (a transit waiting for its vehicle)
    times = [0.01 * k for k in range(100)] + [0.99] * 100 + [0.99 + 0.01 * k for k in range(1, 102)]
    summary = FlightSummary(change_times_s=[0.0], first_target_ned_m=(1.0, 0.0, -1.0), first_segment_end_s=5.0,
                            settle_s=2.0)
    for t in times:
        summary.add(_sample(t, 1.0))
    args = dict(rate_hz=100.0, counters={}, missed_deadlines=0, failsafe=None, landed=True, exit_reason="ok",
                controller="esaf2c", autopilot="px4")
    assert summary.result(**args)["loop_rate_hz"] == pytest.approx(150.0)   # over mission time alone: inflated
    held = summary.result(**args, held_s=1.0)
    assert held["loop_rate_hz"] == pytest.approx(100.0) and held["mission_time_s"] == pytest.approx(2.0)


def test_flight_log_is_flushed_while_it_is_written(tmp_path: Path):
    path = tmp_path / "f.csv"
    flog = FlightLog(path, flush_s=1e-6)
    for k in range(5):
        flog.add(_sample(0.01 * k, 0.1 * k))
    rows = list(csv.reader(path.open()))  # read before close: already on disk
    assert len(rows) == 6 and rows[0][:3] == ["t_s", "wall_s", "phase"] and "p1_x" in rows[0]
    assert rows[0][-5:] == ["lost", "dup_or_late", "malformed", "foreign", "rejected"]
    assert float(rows[-1][rows[0].index("x_m")]) == pytest.approx(0.4)
    flog.close()


def test_the_feed_forward_is_logged_next_to_the_controller_output(tmp_path: Path):
    path = tmp_path / "f.csv"
    flog = FlightLog(path, flush_s=1e-6)
    flog.add(replace(_sample(0.0, 0.1), u_raw=(0.25, 0.0, 0.0), u_ff=(0.5, -0.125, 0.0625), u=(0.75, -0.125, 0.0625)))
    flog.close()
    header, row = list(csv.reader(path.open()))
    for a, ff in zip("xyz", (0.5, -0.125, 0.0625)):
        i = header.index(f"u_ff_{a}")
        assert header[i - 1] == f"u_raw_{a}" and header[i + 1] == f"u_{a}"
        assert float(row[i]) == ff
    assert float(row[header.index("u_raw_x")]) == 0.25 and float(row[header.index("u_x")]) == 0.75
