"""Trajectory missions: CSV files and shapes through scipy splines, their checks at load, the batch table."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from esaf2c_offboard.config import ConfigError, load_config
from esaf2c_offboard.mission import Mission, MissionTable
from esaf2c_offboard.mission.config import MissionConfig
from esaf2c_offboard.mission.trajectory import TrajectoryError, read_trajectory_csv, shape_samples


def _write(tmp_path: Path, text: str, name: str = "traj.csv") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _line_csv(tmp_path: Path, speed_mps: float = 0.2, with_velocity: bool = True) -> Path:
    rows = ["t_s,x_m,y_m,alt_m" + (",vx_mps,vy_mps,vz_mps" if with_velocity else "")]
    for k in range(11):
        t = 0.5 * k
        rows.append(f"{t},{speed_mps * t},0.0,1.5" + (f",{speed_mps},0.0,0.0" if with_velocity else ""))
    return _write(tmp_path, "\n".join(rows) + "\n")


def test_csv_trajectory_is_placed_at_the_take_off_point_and_holds_its_last_point(tmp_path: Path) -> None:
    cfg = MissionConfig(kind="trajectory", trajectory_file=str(_line_csv(tmp_path)), hold_end_s=3.0)
    m = Mission(cfg, (2.0, -1.0, -1.5))
    assert m.first_target_ned_m == pytest.approx((2.0, -1.0, -1.5))
    assert m.duration_s == pytest.approx(8.0)
    pos, vel = m.reference(2.5)
    assert pos == pytest.approx((2.5, -1.0, -1.5))
    assert vel == pytest.approx((0.2, 0.0, 0.0))
    pos, vel = m.reference(7.0)
    assert pos == pytest.approx((3.0, -1.0, -1.5)) and vel == (0.0, 0.0, 0.0)


def test_csv_without_velocities_takes_them_from_the_spline(tmp_path: Path) -> None:
    rows = ["t_s,x_m,y_m,alt_m"] + [f"{t},{math.sin(t)},{t * 0.1},{1.0 + 0.1 * math.cos(t)}"
                                    for t in np.arange(0.0, 6.0, 0.25)]
    traj = read_trajectory_csv(_write(tmp_path, "\n".join(rows)))
    _, v, a = traj.state(np.array([2.0]))
    assert v[0] == pytest.approx([math.cos(2.0), 0.1, 0.1 * math.sin(2.0)], abs=2e-3)
    assert a[0, 0] == pytest.approx(-math.sin(2.0), abs=2e-2)


def test_figure8_has_its_size_laps_and_peak_speed_and_starts_and_ends_at_rest() -> None:
    cfg = load_config(None, ['mission.kind="figure8"']).mission
    m = Mission(cfg, (0.0, 0.0, -1.0))
    assert m.duration_s == pytest.approx(3 * 14.0 + 2.0 + 2.0)
    t = np.arange(0.0, m.trajectory.t_end_s, 0.01)
    p, v, _ = m.trajectory.state(t)
    assert p[:, 0].max() - p[:, 0].min() == pytest.approx(2.4, abs=1e-3)
    assert p[:, 1].max() - p[:, 1].min() == pytest.approx(1.2, abs=1e-3)
    assert np.hypot(v[:, 0], v[:, 1]).max() == pytest.approx(1.2 * 2 * math.pi / 14 * math.sqrt(2), rel=1e-3)
    end_vel = m.trajectory.state(np.array([m.trajectory.t_end_s]))[1]
    assert np.abs(v[0]).max() < 1e-9 and np.abs(end_vel).max() < 1e-9
    # the velocity is the position's rate
    assert np.gradient(p[:, 0], t)[1000] == pytest.approx(v[1000, 0], abs=1e-3)


def test_helix_climbs_its_height_over_the_laps() -> None:
    m = Mission(MissionConfig(kind="helix", helix_climb_m=0.6, shape_alt_m=1.0), (0.0, 0.0, -1.0))
    assert m.reference(m.duration_s)[0][2] == pytest.approx(-1.6, abs=1e-6)
    assert m.reference(0.0)[0] == pytest.approx((0.0, 0.0, -1.0))


@pytest.mark.parametrize(("text", "needle"), [
    ("t_s,x_m,y_m\n0,0,0\n1,0,0\n", "line 1: missing column(s) alt_m"),
    ("t_s,x_m,y_m,alt_m,vx_mps\n0,0,0,1,0\n1,0,0,1,0\n", "line 1: missing column(s) vy_mps, vz_mps"),
    ("t_s,x_m,y_m,alt_m,speed\n0,0,0,1,0\n", "line 1: unknown column 'speed'"),
    ("t_s,x_m,y_m,alt_m\n0,0,0,1\n1,0,0,1\n1,0.1,0,1\n", "line 4: t_s = 1 s is not after the previous 1 s"),
    ("t_s,x_m,y_m,alt_m\n0,0,0,1\n2,0,0,1\n1,0.1,0,1\n", "line 4: t_s = 1 s is not after"),
    ("t_s,x_m,y_m,alt_m\n0,0,0,1\n1,nan,0,1\n", "line 3: x_m = 'nan' is not finite"),
    ("t_s,x_m,y_m,alt_m\n0,0,0,1\n1,zero,0,1\n", "line 3: x_m = 'zero' is not a number"),
    ("t_s,x_m,y_m,alt_m\n0,0,0,1\n1,0,0\n", "line 3: 3 values, the header has 4"),
    ("t_s,x_m,y_m,alt_m\n0,0,0,1\n", "1 data row(s), a trajectory needs at least 2"),
    ("t_s,x_m,y_m,alt_m\n0.5,0,0,1\n1,0,0,1\n", "line 2: the first t_s is 0.5, expected 0"),
])
def test_malformed_csv_is_refused_naming_the_line(tmp_path: Path, text: str, needle: str) -> None:
    with pytest.raises(TrajectoryError) as err:
        read_trajectory_csv(_write(tmp_path, text))
    assert needle in str(err.value)


def test_config_refuses_a_bad_file_naming_the_key_and_line(tmp_path: Path) -> None:
    path = _write(tmp_path, "t_s,x_m,y_m,alt_m\n0,0,0,1\n1,x,0,1\n")
    with pytest.raises(ConfigError, match=r"mission\.trajectory_file: .* line 3: x_m = 'x' is not a number"):
        load_config(None, ['mission.kind="trajectory"', f'mission.trajectory_file="{path}"'])
    with pytest.raises(ConfigError, match=r"mission\.trajectory_file: .*cannot read"):
        load_config(None, ['mission.kind="trajectory"', f'mission.trajectory_file="{tmp_path / "none.csv"}"'])


def test_trajectory_beyond_the_speed_limit_is_refused_naming_the_time_and_limit(tmp_path: Path) -> None:
    path = _line_csv(tmp_path, speed_mps=1.5)
    with pytest.raises(ConfigError, match=r"at t = 0\.00 s the trajectory asks a horizontal speed of 1\.5 m/s, "
                                          r"above vehicle\.max_vel_xy_mps = 1 m/s"):
        load_config(None, ['mission.kind="trajectory"', f'mission.trajectory_file="{path}"'])
    load_config(None, ['mission.kind="trajectory"', f'mission.trajectory_file="{path}"', "vehicle.max_vel_xy_mps=2.0"])


def test_shape_beyond_the_acceleration_or_climb_limit_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"mission\.shape_\*: at t = .* horizontal acceleration .* "
                                          r"vehicle\.max_accel_mps2 = 0\.3"):
        load_config(None, ['mission.kind="figure8"', "vehicle.max_accel_mps2=0.3"])
    with pytest.raises(ConfigError, match=r"climb speed .* vehicle\.max_vel_up_mps = 0\.01"):
        load_config(None, ['mission.kind="helix"', "vehicle.max_vel_up_mps=0.01"])
    with pytest.raises(ConfigError, match=r"outside the geofence"):
        load_config(None, ['mission.kind="circle"', "mission.shape_size_m=[30.0, 30.0]", "vehicle.max_vel_xy_mps=20",
                           "vehicle.max_accel_mps2=50"])


def test_mission_table_serves_trajectories_as_each_mission_does(tmp_path: Path) -> None:
    fig8 = MissionConfig(kind="figure8")
    csv = MissionConfig(kind="trajectory", trajectory_file=str(_line_csv(tmp_path)))
    missions = [Mission(fig8, (0.0, 0.0, -1.0)), Mission(fig8, (3.0, 1.0, -1.0)), Mission(csv, (1.0, 2.0, -1.5)),
                Mission(MissionConfig(), (0.0, 0.0, 0.0)), None]
    shifts = [(0.1, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, -0.2, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)]
    table = MissionTable(missions, shifts)
    assert len(table.trajectories) == 2   # the two figure-8s share one spline call
    rng = np.random.default_rng(3)
    for _ in range(20):
        t = rng.uniform(-1.0, 50.0, size=(5, 3))
        pos, vel = table.reference(t)
        for i, m in enumerate(missions[:4]):
            for a in range(3):
                p, v = m.reference(float(t[i, a]))
                assert pos[i, a] == pytest.approx(p[a] + shifts[i][a], abs=1e-12)
                assert vel[i, a] == pytest.approx(v[a], abs=1e-12)


def test_csv_figure8_is_tracked_on_the_sitl_in_gusts_within_5_cm(tmp_path: Path) -> None:
    """A figure-8 lap from a CSV (positions and velocities) flown by the CLI on the SITL (gusts on, 3x) and landed."""
    t, p, v, _ = shape_samples("figure8", (2.4, 1.2), 14.0, 1, 2.0, 1.0, 0.0, step_s=0.1)
    rows = ["t_s,x_m,y_m,alt_m,vx_mps,vy_mps,vz_mps"] + [
        f"{tk:.2f},{x:.6f},{y:.6f},{-z:.6f},{vx:.6f},{vy:.6f},{vz:.6f}" for tk, (x, y, z), (vx, vy, vz) in zip(t, p, v)]
    path = _write(tmp_path, "\n".join(rows) + "\n")
    summary = tmp_path / "summary.json"
    proc = subprocess.run([sys.executable, "-m", "esaf2c_offboard", "--sitl", "--speed", "3", "--set",
                           'mission.kind="trajectory"', "--set", f'mission.trajectory_file="{path}"', "--set",
                           'log.dir=""', "--summary-json", str(summary)],
                          capture_output=True, text=True, check=False, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(summary.read_text())
    assert result["landed"] and result["mission_time_s"] > 17.0
    assert all(v <= 0.05 for v in result["rmse_m"].values()), result["rmse_m"]
