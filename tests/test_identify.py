"""Identification: the identify mission, ``esaf2c-study identify`` on logs (fits, exit 2), tuning on the result."""

from __future__ import annotations

import dataclasses
import gzip
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from esaf2c_offboard.config import ConfigError, controller_params, load_config
from esaf2c_offboard.control import controller_config, shipped_defaults
from esaf2c_offboard.mission import Mission
from sim_bridge import cli as study_cli
from sim_bridge.study import identify as ident
from sim_bridge.study.config import load_study_config
from sim_bridge.study.tune import evaluate
from sim_bridge.study.vehicle_id import identification_flight, identified_plants, load_vehicle_id
from sim_bridge.world.environment import load_environment
from sim_bridge.world.params import VehicleParams

DT = 0.01
FIXTURES = Path(__file__).with_name("fixtures")
_spec = importlib.util.spec_from_file_location("trim_logs", FIXTURES / "trim_logs.py")
trim_logs = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(trim_logs)
TINY_STUDY = """
[timing]
duration_s = 1.0
split_s = 0.5
[seeds]
train_first = 50000
train_count = 1
[tune.ranges.pid]
kp = { low = 0.5, high = 5.0, log = true }
"""


def write_csv(path: Path, u: np.ndarray, v: np.ndarray, dt_s: float = DT) -> Path:
    """An app-style flight CSV (the columns identify reads) of setpoints and velocities (3, L)."""
    with open(path, "w", encoding="utf-8") as fh:
        fh.write("t_s,phase,vx_mps,vy_mps,vz_mps,u_x,u_y,u_z\n")
        for k in range(u.shape[1]):
            fh.write(f"{k * dt_s:.4f},control,{v[0, k]:.5f},{v[1, k]:.5f},{v[2, k]:.5f},"
                     f"{u[0, k]:.5f},{u[1, k]:.5f},{u[2, k]:.5f}\n")
    return path


def test_identify_mission_doublets_each_axis_and_returns_to_start():
    cfg = load_config(None, ['mission.kind="identify"'])
    m = cfg.mission
    mission = Mission(m, (0.0, 0.0, 0.0))
    home = mission.first_target_ned_m
    t = np.arange(0.0, mission.duration_s, 0.01)
    refs = [mission.reference(ti) for ti in t]
    pos = np.array([r[0] for r in refs])
    vel = np.array([r[1] for r in refs])
    assert np.allclose(pos[-1], home) and np.allclose(mission.reference(mission.duration_s + 5.0)[0], home)
    excursion = np.max(np.abs(pos - home), axis=0)
    assert np.allclose(excursion, m.identify_excursion_m(), atol=0.01)
    assert set(np.round(np.unique(np.abs(vel)), 6)) == {0.0, m.identify_amplitude_mps}
    first_moving = [t[np.flatnonzero(vel[:, i])[0]] for i in range(3)]
    assert first_moving == sorted(first_moving) and first_moving[0] >= m.points[0].hold_s - 1e-9


def test_identify_excursion_outside_the_geofence_is_refused_at_load():
    with pytest.raises(ConfigError, match="x excursion of 3 m"):
        load_config(None, ['mission.kind="identify"', "mission.identify_amplitude_mps=1.5",
                           "mission.identify_step_s=2.0", "failsafe.fence_north_m=[-2.0, 2.0]",
                           'mission.identify_axes=["x"]'])
    load_config(None, ['mission.kind="identify"', "mission.identify_amplitude_mps=1.5",
                       "mission.identify_step_s=2.0", 'mission.identify_axes=["x"]'])


@pytest.fixture(scope="module")
def sitl_flights(tmp_path_factory):
    """The SITL's plant (default and +50 ms command latency) flying the identification in gusts, as CSV logs."""
    d = tmp_path_factory.mktemp("ident")
    env = load_environment(None, wind={"gusts_enabled": True})
    base = VehicleParams()
    u, v = identification_flight([base, dataclasses.replace(base, cmd_latency_s=0.05)], DT, 0.01, env)
    return [write_csv(d / f"flight{i}.csv", u[i], v[i]) for i in range(2)]


def test_identify_fits_every_axis_and_sees_50_ms_more_dead_time(sitl_flights, tmp_path):
    out = []
    for i, log in enumerate(sitl_flights):
        code = study_cli.main(["identify", str(log), "--out", str(tmp_path / f"id{i}.toml"),
                               "--json", str(tmp_path / f"id{i}.json")])
        assert code == 0
        out.append(json.loads((tmp_path / f"id{i}.json").read_text())["axes"])
    for axis in "xyz":
        assert out[0][axis]["fit_pct"] >= 80.0 and out[1][axis]["fit_pct"] >= 80.0
        assert 0.035 <= out[1][axis]["delay_s"] - out[0][axis]["delay_s"] <= 0.065
        assert 0.0 < out[0][axis]["tau_s_se"] < out[0][axis]["tau_s"]
    assert load_vehicle_id(tmp_path / "id0.toml")["x"]["tau_s"] == pytest.approx(out[0]["x"]["tau_s"])
    assert {r["gain"] for r in out[0].values()} == {1.0}                      # held at 1 unless --free-gain
    free = ident.identify([sitl_flights[0]], settings=ident.Settings(unit_gain=False))["axes"]
    assert all(0.9 < free[a]["gain"] < 1.4 and free[a]["gain_se"] > 0.0 for a in "xyz")


def test_identified_plant_responds_like_the_identified_vehicle():
    ident_ = {a: {"gain": 1.0, "tau_s": 0.6, "delay_s": 0.2, "tau_s_se": 0.1, "delay_s_se": 0.005} for a in "xyz"}
    nominal, corners, check = identified_plants(ident_, VehicleParams(), DT, 0.01, np.geomspace(0.3, 1.0, 4))
    # two standard errors of the x/y mean (independent fits), not of one axis; the dead time at its 10 ms floor
    assert check["identified"]["tau_s_2se"] == pytest.approx(2 * 0.1 / np.sqrt(2))
    assert check["identified"]["delay_s_2se"] == pytest.approx(0.01)
    assert nominal.vel_loop_speed_scale < 1.0 and nominal.cmd_latency_s > 0.0
    for axis in "xy":
        assert check["plant"][axis]["tau_s"] == pytest.approx(0.6, rel=0.1)
        assert check["plant"][axis]["delay_s"] == pytest.approx(0.2, abs=0.015)
    slow, fast = corners["id_slow_late"].set, corners["id_fast_early"].set
    assert slow["vel_loop_speed_scale"] < nominal.vel_loop_speed_scale < fast["vel_loop_speed_scale"]
    assert fast["cmd_latency_s"] < nominal.cmd_latency_s < slow["cmd_latency_s"]


def test_the_steady_weight_adds_the_steady_windows_rmse_to_the_cost(tmp_path):
    (tmp_path / "study.toml").write_text(TINY_STUDY)
    cfg = load_study_config(tmp_path / "study.toml")
    plants = {"nominal": VehicleParams()}
    args = ("disturbance", "pid", [{a: {"kp": 1.0} for a in "xyz"}], [50000], plants, load_environment(None))
    base, rmse = evaluate(cfg, *args)
    weighted, _ = evaluate(dataclasses.replace(cfg, tune=dataclasses.replace(cfg.tune, steady_weight=2.0)), *args)
    steady = (weighted - base) / 2.0                       # the RMSE of the steady window [split_s, end], m
    assert np.all(steady > 0.0) and np.all(steady < rmse)  # the steady window is past the step's transient


def _exit2(tmp_path, capsys, log: Path, *extra: str) -> str:
    assert study_cli.main(["identify", str(log), "--out", str(tmp_path / "id.toml"), *extra]) == 2
    assert not (tmp_path / "id.toml").exists()
    return capsys.readouterr().err


def test_identify_exits_2_on_a_short_a_hover_a_saturated_or_a_foreign_log(tmp_path, capsys):
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 30.0, DT)
    steps = 0.4 * np.sign(np.sin(2 * np.pi * t / 4.0))
    excited = np.stack([steps, steps, steps])
    short = write_csv(tmp_path / "short.csv", excited[:, :300], excited[:, :300])
    assert "at least 8 s needed" in _exit2(tmp_path, capsys, short)
    hover_u = 0.005 * rng.standard_normal((3, t.size))
    hover = write_csv(tmp_path / "hover.csv", hover_u, hover_u + 0.02 * rng.standard_normal((3, t.size)))
    assert "barely moves" in _exit2(tmp_path, capsys, hover)
    saturated = write_csv(tmp_path / "sat.csv", np.full((3, t.size), 1.0), np.full((3, t.size), 0.9))
    err = _exit2(tmp_path, capsys, saturated, "--axes", "x")
    assert "axis x: 0.0 s of excited data" in err and "axis y" not in err
    bang = np.stack([np.where(steps > 0, 1.0, -1.0)] * 3)
    assert "sits at its limit 1.00 m/s" in _exit2(tmp_path, capsys, write_csv(tmp_path / "bang.csv", bang, bang))
    foreign = tmp_path / "notes.txt"
    foreign.write_text("hello\n")
    assert "neither an esaf2c-offboard CSV" in _exit2(tmp_path, capsys, foreign)
    assert "cannot read" in _exit2(tmp_path, capsys, tmp_path / "missing.ulg")


def unzipped(name: str, tmp_path: Path) -> Path:
    """A gzipped log fixture (tests/fixtures/trim_logs.py) written out under ``tmp_path``."""
    out = tmp_path / name.removesuffix(".gz")
    out.write_bytes(gzip.decompress((FIXTURES / name).read_bytes()))
    return out


def _agree(autopilot: dict, app: dict) -> None:
    """The time constants fitted from the autopilot's log and from the app's CSV are within 30 % (issue 12)."""
    for axis in "xyz":
        assert 1 / 1.3 < autopilot[axis]["tau_s"] / app[axis]["tau_s"] < 1.3


def test_dataflash_fits_the_response_to_the_guided_command_as_the_apps_csv_does(tmp_path):
    """The app's identification flight on ArduCopter SITL: its DataFlash log and the app's CSV of the same flight."""
    log = unzipped("arducopter-identify.BIN.gz", tmp_path)
    s = ident.read_log(log)
    assert s.source.endswith("(GUIP)") and s.spans_s[0] == pytest.approx((41.69, 87.51), abs=0.01)   # GUIDED
    assert np.median(np.diff(s.t_u_s)) < 0.025 and np.median(np.diff(s.t_v_s)) == pytest.approx(0.1, abs=0.001)
    assert s.u[:, 2].min() == pytest.approx(-1.0) and s.u[:, 2].max() == pytest.approx(0.7)   # NED: up at 1, down 0.7
    dataflash = ident.identify([log])["axes"]
    app = ident.identify([unzipped("arducopter-identify.csv.gz", tmp_path)])["axes"]
    _agree(dataflash, app)
    assert all(r["fit_pct"] >= 80.0 for r in (*dataflash.values(), *app.values()))
    # GUIP is stamped as the setpoint arrives: the link and the app's loop are not in its dead time
    assert all(dataflash[a]["delay_s"] < app[a]["delay_s"] for a in "xyz")
    bare = tmp_path / "no-guip.BIN"
    bare.write_bytes(trim_logs.trim_bin(log.read_bytes(), keep=("PSCN", "PSCE", "PSCD", "MODE")))
    with pytest.raises(ident.IdentifyError, match="no GUIP velocity targets"):
        ident.read_log(bare)


def test_ulog_fits_z_once_px4s_takeoff_is_over_as_the_apps_csv_does(tmp_path):
    """The app's identification flight on PX4 SIH: its ULog and the app's CSV of the same flight."""
    log = unzipped("px4-identify.ulg.gz", tmp_path)
    s = ident.read_log(log)
    assert s.source.endswith("(vehicle_local_position_setpoint)")           # 10 Hz, trajectory_setpoint 5 Hz
    assert s.spans_s == (pytest.approx((15.22, 57.69), abs=0.01),)          # take-off FLIGHT (OFFBOARD from 10.25 s)
    assert len(s.t_u_s) == 684 and np.all(np.isfinite(s.u), axis=1).sum() == 515   # NaN setpoints: dropped on the grid
    ulog = ident.identify([log])["axes"]
    app = ident.identify([unzipped("px4-identify.csv.gz", tmp_path)])["axes"]
    _agree(ulog, app)
    # y fits 67 / 77 %: PX4 SIH's own velocity estimate is poor in y (docs/identify.md)
    assert all(r[a]["fit_pct"] >= 80.0 for r in (ulog, app) for a in "xz")
    from_offboard = dataclasses.replace(s, spans_s=((10.25, s.spans_s[0][1]),))   # on the ground and the take-off ramp
    z = [(u[2], v[2]) for u, v in ident.on_grid(from_offboard, 0.04)]
    assert ident.identify_axis("z", z, 0.04, ident.Settings())["fit_pct"] < 0.0 < 80.0 < ulog["z"]["fit_pct"]


def test_identify_drops_non_finite_samples_and_names_a_malformed_csv(sitl_flights, tmp_path, capsys):
    lines = sitl_flights[0].read_text().splitlines()
    for k in range(100, len(lines), 97):   # every 97th sample broken: NaN velocity, inf setpoint
        f = lines[k].split(",")
        f[2 + k % 2 * 3] = "nan" if k % 2 == 0 else "inf"
        lines[k] = ",".join(f)
    holes = tmp_path / "holes.csv"
    holes.write_text("\n".join(lines) + "\n")
    clean = ident.identify([sitl_flights[0]])["axes"]
    got = ident.identify([holes])["axes"]
    for axis in "xyz":
        assert got[axis]["fit_pct"] >= 80.0 and got[axis]["tau_s"] == pytest.approx(clean[axis]["tau_s"], rel=0.1)
    lines[50] = lines[50].replace("control,", "control,fast,", 1).rsplit(",", 1)[0]
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    assert "is not a number" in _exit2(tmp_path, capsys, bad)


def test_tune_on_a_vehicle_id_writes_an_app_config_that_flies_as_it_is(tmp_path):
    (tmp_path / "study.toml").write_text(TINY_STUDY)
    (tmp_path / "id.toml").write_text("".join(
        f"[axes.{a}]\ngain = 1.0\ntau_s = 0.5\ndelay_s = 0.18\ntau_s_se = 0.05\ndelay_s_se = 0.02\n" for a in "xyz"))
    out = tmp_path / "tuned.toml"
    code = study_cli.main(["tune", "--controller", "pid", "--budget", "2", "--config", str(tmp_path / "study.toml"),
                           "--vehicle-id", str(tmp_path / "id.toml"), "--out", str(out), "--json",
                           str(tmp_path / "t.json"), "--workers", "0", "--no-progress"])
    assert code == 0
    result = json.loads((tmp_path / "t.json").read_text())
    assert result["plants"] == ["nominal", "id_slow_late", "id_slow_early", "id_fast_late", "id_fast_early"]
    assert result["steady_weight"] == 1.0                    # the hold is scored (vehicle_id.STEADY_WEIGHT)
    shipped = shipped_defaults()["pid"]
    for a in "xyz":   # the search started at the shipped defaults, flew them first and kept nothing costlier
        assert result["start"][a] == {p: shipped[a][p] for p in result["start"][a]}
        assert result["start_cost"][a] == result["curve"][a][0] >= result["cost"][a]
    assert result["vehicle_id"]["plant"]["x"]["tau_s"] == pytest.approx(0.5, rel=0.1)
    cfg = load_config(out)                                   # esaf2c-offboard -c tuned.toml reads exactly this
    assert cfg.controller.name == "pid" and cfg.loop.response_tau_s == (0.5, 0.5, 0.5)
    assert cfg.loop.response_delay_s == (0.18, 0.18, 0.18)
    for a in "xyz":   # in PID's own tables: the file flies --controller esaf2c on its defaults too
        assert cfg.controller.pid[a]["kp"] == pytest.approx(result["best"][a]["kp"])
        assert controller_params(cfg, a).kp == pytest.approx(result["best"][a]["kp"])
    other = load_config(out, ['controller.name="esaf2c"'])
    assert [controller_params(other, a) for a in "xyz"] == [controller_config("esaf2c", a) for a in "xyz"]
    assert "--vehicle-id" in out.read_text().splitlines()[0]
    assert study_cli.main(["tune", "--controller", "pid,esaf2c", "--budget", "2", "--vehicle-id",
                           str(tmp_path / "id.toml"), "--workers", "0"]) == 2
