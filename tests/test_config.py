"""The app config: defaults, validation naming the key, --set overrides, the shipped configs, CLI exit 2."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from esaf2c_offboard.cli import main
from esaf2c_offboard.config import (
    AppConfig,
    ConfigError,
    config_from_dict,
    controller_params,
    dump_config,
    load_config,
    parse_override,
)
from esaf2c_offboard.control import controller_config
from esaf2c_offboard.mission.config import CASE1_POINTS

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def test_defaults_are_the_papers_case1_at_100_hz_on_px4s_offboard_port():
    cfg = load_config()
    assert cfg.link.url == "udpin://0.0.0.0:14540" and cfg.loop.rate_hz == 100.0
    assert cfg.mission.points == CASE1_POINTS
    assert [(p.x_m, p.y_m, p.alt_m) for p in cfg.mission.points] == [(0.7, 0.8, 1.0), (0.7, 0.8, 1.2)]
    assert cfg.mission.points[0].hold_s == 5.0 and cfg.failsafe.position_max_age_s == 0.3
    assert cfg.controller.name == "esaf2c"


@pytest.mark.parametrize("data, message", [
    ({"loop": {"rate": 100}}, r"^loop\.rate: unknown key"),
    ({"bogus": {}}, r"^bogus: unknown key"),
    ({"loop": {"rate_hz": "fast"}}, r"^loop\.rate_hz: expected a number"),
    ({"loop": {"rate_hz": 0.5}}, r"^loop\.rate_hz: expected a value >= 1"),
    ({"loop": {"rate_hz": 5000}}, r"^loop\.rate_hz: expected a value <= 1000"),
    ({"loop": {"clock": "gps"}}, r"^loop\.clock: expected one of vehicle, wall"),
    ({"loop": {"velocity_bias_tau_s": -5.0}}, r"^loop\.velocity_bias_tau_s: expected a value >= 0"),
    ({"link": {"source_system": True}}, r"^link\.source_system: expected an integer"),
    ({"link": {"url": "udp:14540"}}, r"^link\.url: connection string"),
    ({"link": {"signing_key": "abcd"}}, r"^link\.signing_key: expected 64 hex digits"),
    ({"failsafe": {"position_max_age_s": 0.0}}, r"^failsafe\.position_max_age_s: expected a value > 0"),
    ({"failsafe": {"fence_north_m": [1.0]}}, r"^failsafe\.fence_north_m: expected 2 numbers"),
    ({"failsafe": {"fence_north_m": [1.0, -1.0]}}, r"^failsafe\.fence_north_m: expected \[min, max\]"),
    ({"mission": {"points": []}}, r"^mission\.points: expected at least one entry"),
    ({"mission": {"points": [{"x_m": 0, "y_m": 0, "alt": 1}]}}, r"^mission\.points\[0\]\.alt: unknown key"),
    ({"mission": {"points": [{"x_m": 50.0}]}}, r"^mission\.points\[0\]: outside the geofence"),
    ({"controller": {"x": {"kp": 1.0}}}, r"^controller\.x: unknown parameter 'kp'"),
    ({"controller": {"name": "lqr"}}, r"^controller\.name: expected one of"),
    ({"log": {"flush_s": 1.0}}, r"^log\.flush_s: expected a value <= 0.2"),
])
def test_invalid_config_names_the_key_and_what_was_expected(data, message):
    with pytest.raises(ConfigError, match=message):
        config_from_dict(data)


def test_set_overrides_parse_as_toml_and_merge_into_nested_tables():
    assert parse_override("loop.rate_hz=250") == (["loop", "rate_hz"], 250)
    assert parse_override("link.url=tcp://127.0.0.1:5760") == (["link", "url"], "tcp://127.0.0.1:5760")
    cfg = load_config(None, ["loop.rate_hz=250", "controller.z.lam=2.5", 'failsafe.stale_action="land"'])
    assert cfg.loop.rate_hz == 250.0 and cfg.controller.z == {"lam": 2.5} and cfg.failsafe.stale_action == "land"
    with pytest.raises(ConfigError, match="expected section.key=value"):
        parse_override("rate_hz")


def test_a_controllers_own_table_applies_only_when_it_flies_and_wins_over_the_axis_table():
    both = ["controller.z.delta=0.9", "controller.esaf2c.z.iota=0.5", "controller.esaf2c.z.delta=1.3"]
    esaf2c = controller_params(load_config(None, both), "z")
    assert (esaf2c.iota, esaf2c.delta) == (0.5, 1.3)
    pid = controller_params(load_config(None, [*both[1:], 'controller.name="pid"']), "z")
    assert pid == controller_config("pid", "z")   # PID has no iota: the table is not its own
    with_table = load_config(None, [*both[1:], 'controller.name="t1fsmc"'])   # T1-FSMC has an iota: not its table
    assert controller_params(with_table, "z") == controller_config("t1fsmc", "z")


def test_printed_config_loads_back_to_the_same_config():
    cfg = load_config(None, ["loop.rate_hz=250", "controller.x.delta=0.9"])
    again = config_from_dict(tomllib.loads(dump_config(cfg)))
    assert again.loop == cfg.loop and again.mission == cfg.mission and again.failsafe == cfg.failsafe
    assert again.controller.x["delta"] == 0.9
    assert again.controller.x["lam"] == controller_config("esaf2c", "x").lam  # the shipped default, printed


@pytest.mark.parametrize("name", ["px4-sitl.toml", "ardupilot-sitl.toml", "real-flight.toml"])
def test_shipped_configs_load(name):
    cfg = load_config(CONFIGS / name)
    assert isinstance(cfg, AppConfig)


def test_real_flight_config_is_conservative():
    cfg = load_config(CONFIGS / "real-flight.toml")
    assert cfg.vehicle.max_vel_xy_mps <= 0.5 and cfg.failsafe.fence_alt_max_m <= 3.0
    assert cfg.failsafe.signal_action == "land"


def test_cli_config_errors_and_bad_flags_exit_2_with_one_line(capsys):
    assert main(["--set", "loop.rate_hz=-3", "--print-config"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "loop.rate_hz" in err
    with pytest.raises(SystemExit) as exc:
        main(["--controller", "lqr"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--controller" in err and "esaf2c" in err
    assert main(["--config", "/nonexistent.toml"]) == 2
    assert "/nonexistent.toml" in capsys.readouterr().err


def test_print_config_shows_the_merged_result_and_help_documents_exit_codes():
    out = subprocess.run([sys.executable, "-m", "esaf2c_offboard", "--print-config", "--controller", "pid",
                          "--set", "loop.rate_hz=250"], capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 0
    data = tomllib.loads(out.stdout)
    assert data["loop"]["rate_hz"] == 250.0 and data["controller"]["name"] == "pid"
    assert data["controller"]["x"]["kp"] == controller_config("pid", "x").kp
    help_text = subprocess.run([sys.executable, "-m", "esaf2c_offboard", "--help"], capture_output=True,
                               text=True, timeout=60, check=False).stdout
    assert "exit codes: 0" in help_text and "2 bad flag" in help_text
