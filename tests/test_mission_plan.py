"""QGroundControl plans and MAVLink mission items: parsed, converted about the home, refused naming the item."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from esaf2c_offboard.config import ConfigError, load_config
from esaf2c_offboard.mission import Mission, mission_from_items
from esaf2c_offboard.mission.items import MissionItem
from esaf2c_offboard.mission.plan import PlanError, read_plan

PLAN = Path(__file__).parent / "data" / "square.plan"
HOME = (47.397742, 8.545594, 488.0)


def _edited(tmp_path: Path, edit) -> Path:
    data = json.loads(PLAN.read_text())
    edit(data["mission"])
    path = tmp_path / "edited.plan"
    path.write_text(json.dumps(data))
    return path


def test_plan_file_becomes_items_home_and_speed() -> None:
    plan = read_plan(PLAN)
    assert plan.home_lat_lon_alt == HOME
    assert plan.speed_mps == 5.0
    assert [i.command for i in plan.items] == [22, 178, 16, 16, 16, 16, 19, 21]
    assert plan.items[3].param1 == 2.0 and np.isnan(plan.items[3].param4)


def test_plan_flies_through_every_waypoint_about_the_home_at_the_plans_capped_speed() -> None:
    cfg = load_config(None, [f'mission.plan="{PLAN}"', "mission.cruise_mps=0.8"]).mission
    m = Mission(cfg, (0.0, 0.0, 0.0))
    assert m.first_target_ned_m == pytest.approx((0.0, 0.0, -1.0))
    wps = np.array(m.waypoints_ned_m)
    assert wps[:4] == pytest.approx(np.array([[1.5, 0.0, -1.0], [1.5, 1.5, -1.2], [0.0, 1.5, -1.2], [-1.0, 0.5, -1.0]]),
                                    abs=2e-3)
    t = np.arange(0.0, m.duration_s, 0.01)
    ref = np.array([m.reference(tk)[0] for tk in t])
    vel = np.array([m.reference(tk)[1] for tk in t])
    for w in wps:
        assert np.linalg.norm(ref - w, axis=1).min() < 3e-3   # the reference passes every waypoint (0.01 s apart)
    assert np.linalg.norm(vel, axis=1).max() <= 0.5 + 1e-3   # DO_CHANGE_SPEED 0.5 m/s, under cruise_mps 0.8
    k = int(np.argmin(np.linalg.norm(ref - wps[1], axis=1)))
    assert np.linalg.norm(vel[k]) < 1e-6   # the waypoint with a 2 s hold stops there
    held = (t > m.change_times_s[2] + 0.1) & (t < m.change_times_s[3] - 0.1)
    assert np.abs(ref[held] - wps[1]).max() < 1e-9


def test_items_are_converted_in_relative_and_amsl_frames_with_return_to_launch() -> None:
    items = [MissionItem(0, 3, 22, z=2.0), MissionItem(1, 0, 16, x=HOME[0] + 1e-5, y=HOME[1], z=HOME[2] + 1.5),
             MissionItem(2, 6, 16, x=HOME[0], y=HOME[1] + 1e-5, z=1.0), MissionItem(3, 2, 20)]
    route = mission_from_items(items, HOME, 1.0)
    assert route.takeoff_alt_m == 2.0
    expected_ned_m = np.array([(1.1132, 0.0, -1.5), (0.0, 0.7534, -1.0), (0.0, 0.0, -1.0)])
    assert np.array([p.ned_m for p in route.points]) == pytest.approx(expected_ned_m, abs=1e-3)


@pytest.mark.parametrize(("items", "needle"), [
    ([MissionItem(0, 3, 22, z=1.0), MissionItem(1, 2, 177)], "mission item 1 (177 MAV_CMD_DO_JUMP)"),
    ([MissionItem(0, 3, 22, z=1.0), MissionItem(1, 10, 16, x=47.4, y=8.5, z=1.0)],
     "mission item 1 (16 MAV_CMD_NAV_WAYPOINT): frame 10 (MAV_FRAME_GLOBAL_TERRAIN_ALT) is not flown"),
    ([MissionItem(0, 3, 82, x=47.4, y=8.5, z=1.0)], "mission item 0 (82 MAV_CMD_NAV_SPLINE_WAYPOINT)"),
    ([MissionItem(0, 3, 22, z=1.0), MissionItem(1, 3, 21), MissionItem(2, 3, 16, z=1.0)],
     "mission item 2 (16 MAV_CMD_NAV_WAYPOINT): after mission item 1 (21 MAV_CMD_NAV_LAND)"),
    ([MissionItem(0, 3, 22, z=1.0)], "no waypoint"),
])
def test_items_the_app_cannot_fly_are_refused_naming_the_item(items: list[MissionItem], needle: str) -> None:
    with pytest.raises(PlanError) as err:
        mission_from_items(items, HOME, 1.0)
    assert needle in str(err.value)


def test_bad_plans_are_refused_at_load_naming_the_problem(tmp_path: Path) -> None:
    survey = _edited(tmp_path, lambda m: m["items"].insert(2, {"type": "ComplexItem", "complexItemType": "survey"}))
    with pytest.raises(ConfigError, match=r"mission\.plan: .*items\[2\]: a 'survey' complex item cannot be flown"):
        load_config(None, [f'mission.plan="{survey}"'])
    broken = tmp_path / "broken.plan"
    broken.write_text("{not json")
    with pytest.raises(ConfigError, match=r"mission\.plan: .*not a readable plan file"):
        load_config(None, [f'mission.plan="{broken}"'])
    with pytest.raises(ConfigError, match=r"mission\.plan: a plan file and mission\.source"):
        load_config(None, [f'mission.plan="{PLAN}"', 'mission.source="vehicle"'])


def test_vehicle_source_is_accepted_and_flies_the_route_it_is_given() -> None:
    cfg = load_config(None, ['mission.source="vehicle"']).mission
    with pytest.raises(ValueError, match="downloaded"):
        Mission(cfg, (0.0, 0.0, 0.0))
    route = mission_from_items(read_plan(PLAN).items, HOME, 0.5)
    m = Mission(cfg, (0.0, 0.0, 0.0), route=route)
    assert m.reference(m.duration_s)[0] == pytest.approx((0.0, 0.0, -1.0), abs=1e-3)


@pytest.mark.parametrize("override", ['mission.plan="{bad}"', 'mission.kind="trajectory"'])
def test_cli_exits_2_with_one_line_on_a_bad_file_and_never_takes_off(tmp_path: Path, override: str) -> None:
    bad = tmp_path / "bad.plan"
    bad.write_text("[]")
    csv = tmp_path / "bad.csv"
    csv.write_text("t_s,x_m,y_m,alt_m\n0,0,0,1\n0,1,0,1\n")
    args = ["--set", override.format(bad=bad)]
    if "trajectory" in override:
        args += ["--set", f'mission.trajectory_file="{csv}"']
    proc = subprocess.run([sys.executable, "-m", "esaf2c_offboard", "--sitl", *args], capture_output=True, text=True,
                          check=False, timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("esaf2c-offboard: config error: mission.")
    assert "line 3" in lines[0] or "not a QGroundControl plan" in lines[0]



def test_plan_flies_on_the_sitl_passing_every_waypoint_within_20_cm(tmp_path: Path) -> None:
    """The CLI flies the plan on the SITL (its own process, gusts on, 3x real time) and lands."""
    proc = subprocess.run([sys.executable, "-m", "esaf2c_offboard", "--sitl", "--speed", "3", "--set",
                           f'mission.plan="{PLAN}"', "--set", "mission.hold_end_s=0.5", "--set",
                           f'log.dir="{tmp_path}"'], capture_output=True, text=True, check=False, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "landed yes" in proc.stdout
    (log,) = tmp_path.glob("*.csv")
    with log.open() as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "control"]
    flown = np.array([[float(r["x_m"]), float(r["y_m"]), float(r["z_m"])] for r in rows])
    for p in mission_from_items(read_plan(PLAN).items, HOME, 0.5).points:
        assert np.linalg.norm(flown - np.array(p.ned_m), axis=1).min() < 0.2, p
