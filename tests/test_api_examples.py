"""The API's examples, run as a user runs them, each against its own SITL (real UDP on 127.0.0.1, 3x real time)."""

from __future__ import annotations

import asyncio
import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from esaf2c_offboard.api import Vehicle
from esaf2c_offboard.mission import Trajectory, TrajectoryError, mission_from_items
from esaf2c_offboard.mission.plan import read_plan

ROOT = Path(__file__).resolve().parents[1]
PLAN = ROOT / "configs" / "square.plan"


def run_example(sitl, name: str, tmp_path: Path, *args: str, columns: tuple[str, ...] = ("x_m", "y_m", "z_m")
                ) -> tuple[subprocess.CompletedProcess[str], np.ndarray]:
    """Run ``examples/<name>`` against ``sitl``; the process and ``columns`` of its controlled steps' log rows."""
    cmd = [sys.executable, str(ROOT / "examples" / name), sitl.url, "--set", f'log.dir="{tmp_path}"', *args]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False, timeout=120)
    logs = list(tmp_path.glob("*.csv"))
    if len(logs) != 1:
        return proc, np.zeros((0, len(columns)))
    with logs[0].open() as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "control"]
    return proc, np.array([[float(r[c]) for c in columns] for r in rows])


def flown_and_landed(proc: subprocess.CompletedProcess[str], sitl) -> None:
    assert proc.returncode == 0, proc.stdout[-1500:] + proc.stderr[-2000:]
    assert "exit ok, landed yes" in proc.stdout
    assert sitl.state().landed and not sitl.state().armed


def test_the_figure8_example_flies_the_shape_and_lands(sitl_vehicle, tmp_path):
    sitl = sitl_vehicle(autopilot="px4", speed=3.0)
    proc, flown = run_example(sitl, "figure8.py", tmp_path, "--size", "1.2", "0.6", "--period", "8",
                              columns=("x_m", "y_m", "z_m", "u_ff_x"))
    flown_and_landed(proc, sitl)
    north, east = np.ptp(flown[:, 0]), np.ptp(flown[:, 1])
    assert north == pytest.approx(1.2, abs=0.15) and east == pytest.approx(0.6, abs=0.15)
    assert np.abs(flown[:, 3]).max() > 0.2          # the shape's velocity reached the log as the feed-forward


def test_the_plan_file_example_passes_every_waypoint_within_20_cm(sitl_vehicle, tmp_path):
    sitl = sitl_vehicle(autopilot="px4", speed=3.0)
    proc, flown = run_example(sitl, "plan_file.py", tmp_path, "--plan", str(PLAN))
    flown_and_landed(proc, sitl)
    plan = read_plan(PLAN)
    for p in mission_from_items(plan.items, plan.home_lat_lon_alt, 0.5).points:
        assert np.linalg.norm(flown - np.array(p.ned_m), axis=1).min() < 0.2, p


def test_the_own_reference_example_flies_the_users_circle_and_lands(sitl_vehicle, tmp_path):
    sitl = sitl_vehicle(autopilot="ardupilot", speed=3.0)
    proc, flown = run_example(sitl, "own_reference.py", tmp_path, "--radius", "0.5", "--period", "10")
    flown_and_landed(proc, sitl)
    assert np.ptp(flown[:, 1]) == pytest.approx(1.0, abs=0.15)     # the circle's diameter east


def test_the_api_refuses_an_infeasible_trajectory_holds_a_failing_function_and_lands_on_leaving(sitl_vehicle, tmp_path):
    sitl = sitl_vehicle(autopilot="px4", speed=3.0)
    fast = Trajectory.from_samples(np.array([0.0, 1.0]), np.array([[0.0, 0.0, -1.0], [5.0, 0.0, -1.0]]))

    def nan_after_1s(t_s: float):
        x = 0.3 * min(t_s, 1.0) if t_s < 1.0 else float("nan")
        return (x, 0.0, -1.0), (0.3 if t_s < 1.0 else 0.0, 0.0, 0.0)

    async def fly():
        v = Vehicle.connect(sitl.url, overrides=[f'log.dir="{tmp_path}"'])
        async with v:
            await v.takeoff(1.0)
            with pytest.raises(TrajectoryError, match="vehicle.max_vel_xy_mps"):
                await v.follow(fast)
            with pytest.raises(ValueError, match="duration_s"):
                await v.follow(nan_after_1s)
            await v.follow(nan_after_1s, duration_s=3.0)
            held = v.position_ned_m
        return v, held                                # left without land(): the block lands

    v, held = asyncio.run(fly())
    assert held is not None and held[0] == pytest.approx(0.3, abs=0.1)   # the last good point, x = 0.3 m
    assert v.result.exit_code == 0 and v.result.landed
    assert sitl.state().landed and not sitl.state().armed
