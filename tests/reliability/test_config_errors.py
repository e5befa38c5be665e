"""Every class of config error and bad flag: exit status 2 and one line naming the key or flag and what was expected.

Both command lines: the app (``esaf2c-offboard``) and the SITL (``esaf2c-sitl``).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from esaf2c_offboard import cli as app_cli
from sim_bridge.sitl import cli as sitl_cli

KEY64 = "ab" * 32


def _run(main, argv: list[str], capsys) -> tuple[int, str, str]:
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def _one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]


# (argv, what the line must name, what it must say was expected)
APP_FLAGS = [
    (["--bogus"], "--bogus", "unrecognized"),
    (["--controller", "lqr"], "--controller", "choose from"),
    (["--backend", "grpc"], "--backend", "choose from"),
    (["--speed", "abc"], "--speed", "float"),
    (["--speed", "-1"], "--speed", "positive"),
    (["--seed", "1.5"], "--seed", "int"),
    (["--sitl-autopilot", "inav"], "--sitl-autopilot", "choose from"),
    (["--set"], "--set", "expected one argument"),
    (["--set", "loop.rate_hz"], "--set", "section.key=value"),
    (["--url", "ftp://host:1"], "link.url", "expected one of udpin, udpout, tcp, serial"),
    (["--url", "udpout://127.0.0.1:0"], "link.url", "non-zero port"),
]
APP_KEYS = [
    ("loop.bogus=1", "loop.bogus", "unknown key (known: rate_hz"),          # unknown key
    ("bogus.x=1", "bogus", "unknown key (known: link"),                     # unknown section
    ('loop.rate_hz="fast"', "loop.rate_hz", "expected a number"),           # wrong type
    ("loop.rate_hz=nan", "loop.rate_hz", "expected a finite number"),       # not finite
    ("loop.rate_hz=0", "loop.rate_hz", "expected a value >= 1"),            # below the range
    ("log.flush_s=0.5", "log.flush_s", "expected a value <= 0.2"),          # above the range
    ("vehicle.max_vel_xy_mps=-1", "vehicle.max_vel_xy_mps", "expected a value > 0"),
    ("link.command_retries=2.5", "link.command_retries", "expected an integer"),
    ("failsafe.resume_on_mode_return=1", "failsafe.resume_on_mode_return", "expected true or false"),
    ('loop.clock="moon"', "loop.clock", "expected one of vehicle, wall"),   # not a choice
    ("failsafe.fence_north_m=[1.0]", "failsafe.fence_north_m", "expected 2 numbers"),
    ("failsafe.fence_north_m=[5.0, -5.0]", "failsafe.fence_north_m", "min < max"),
    ("mission.points=[]", "mission.points", "at least one entry"),
    ("mission.points=[{x_m=0.5, bogus=1}]", "mission.points[0].bogus", "unknown key"),
    ("mission.points=[{x_m=50.0}]", "mission.points[0]", "outside the geofence"),
    ('link.signing_key="zz"', "link.signing_key", "64 hex digits"),
    ("controller.x.bogus=1", "controller.x", "unknown parameter 'bogus'"),
    ("controller.z.lam=-1", "controller.z", "lam must be > 0"),
    ("controller.pid.z.iota=0.5", "controller.pid.z", "unknown parameter 'iota'"),   # not the one flown
    ("controller.esaf2c.w.iota=0.5", "controller.esaf2c.w", "expected an axis table"),
    ("controller.esaf2c.z.iota=-1", "controller.esaf2c.z", "iota must be > 0"),
]
APP_FILES = [
    ("loop = 5\n", "loop", "expected a table"),
    ("[loop\nrate_hz = 1\n", "not valid TOML", "Expected ']'"),
    ('[loop]\nrate_hz = "x"\n', "loop.rate_hz", "expected a number"),
    ("[failsafe]\nstale_action = 3\n", "failsafe.stale_action", "expected a string"),
]


@pytest.mark.parametrize(("argv", "names", "expected"), APP_FLAGS)
def test_app_bad_flag_exits_2_with_one_line(argv: list[str], names: str, expected: str, capsys) -> None:
    code, out, err = _run(app_cli.main, argv, capsys)
    line = _one_line(err)
    assert code == 2 and out == "" and names in line and expected in line, line


@pytest.mark.parametrize(("override", "names", "expected"), APP_KEYS)
def test_app_bad_config_key_exits_2_naming_the_key(override: str, names: str, expected: str, capsys) -> None:
    code, out, err = _run(app_cli.main, ["--set", override, "--print-config"], capsys)
    line = _one_line(err)
    assert code == 2 and out == "" and f"config error: {names}" in line and expected in line, line


@pytest.mark.parametrize(("text", "names", "expected"), APP_FILES)
def test_app_bad_config_file_exits_2_naming_the_key(text: str, names: str, expected: str, tmp_path: Path,
                                                    capsys) -> None:
    path = tmp_path / "app.toml"
    path.write_text(text)
    code, out, err = _run(app_cli.main, ["-c", str(path), "--print-config"], capsys)
    line = _one_line(err)
    assert code == 2 and out == "" and names in line and expected in line, line


def test_app_missing_config_file_exits_2_naming_the_file(tmp_path: Path, capsys) -> None:
    code, _, err = _run(app_cli.main, ["-c", str(tmp_path / "nope.toml")], capsys)
    line = _one_line(err)
    assert code == 2 and "nope.toml" in line and "No such file" in line


def test_app_signing_with_the_mavsdk_backend_exits_2_before_connecting(capsys) -> None:
    code, _, err = _run(app_cli.main, ["--backend", "mavsdk", "--set", f'link.signing_key="{KEY64}"',
                                       "--url", "udpin://127.0.0.1:0"], capsys)
    line = _one_line(err)
    assert code == 2 and "link.signing_key" in line and "link.backend = mavsdk" in line


SITL_FLAGS = [
    (["--bogus"], "--bogus", "unrecognized"),
    (["--autopilot", "inav"], "--autopilot", "choose from"),
    (["--speed", "abc"], "--speed", "float"),
    (["--speed", "5000"], "sitl.speed", "<= 1000"),
    (["--seed", "1.5"], "--seed", "int"),
    (["--loss", "2"], "faults.loss", "<= 1"),
    (["--delay", "-1"], "faults.delay_s", ">= 0"),
    (["--jitter", "nan"], "faults.jitter_s", "finite"),
    (["--rate", "attitude=fast"], "--rate", "not a number"),
    (["--rate", "bogus=5"], "--rate", "STREAM=HZ"),
    (["--rate", "attitude=1000"], "streams.attitude", "<= 250"),
    (["--offboard-loss-timeout", "0"], "offboard_loss_timeout_s", "> 0"),
    (["--offboard-loss-action", "explode"], "--offboard-loss-action", "choose from"),
    (["--guided-timeout", "-2"], "guided_timeout_s", ">= 0"),
    (["--prearm-delay", "nan"], "prearm_delay_s", "finite"),
    (["--duration", "-1"], "--duration", ">= 0"),
    (["--signing-key", "abc"], "signing key", "64 hex digits"),
    (["--home", "a,b,c"], "--home", "LAT,LON,ALT"),
    (["--home", "100,0,0"], "home.lat_deg", "<= 90"),
    (["--local-port", "70000"], "sitl.local_port", "<= 65535"),
    (["--vehicle", "/nonexistent/vehicle.toml"], "vehicle.toml", "No such file"),
]
SITL_FILES = [
    ('[sitl]\nspeed = "fast"\n', "sitl.speed", "expected a number"),
    ("[sitl]\nbogus = 1\n", "sitl.bogus", "unknown key"),
    ("[weird]\n", "weird", "unknown key"),
    ("sitl = 3\n", "sitl", "expected a table"),
    ("[faults]\nloss = 2.0\n", "faults.loss", "<= 1"),
    ('[px4]\noffboard_loss_action = "explode"\n', "px4.offboard_loss_action", "expected one of hold, land"),
    ("[px4]\noffboard_loss_timeout_s = -1.0\n", "offboard_loss_timeout_s", "> 0"),
    ("[ardupilot]\nbogus = 1.0\n", "ardupilot.bogus", "unknown key"),
    ("[streams]\nattitude = 900.0\n", "streams.attitude", "<= 250"),
    ('[sitl]\nsigning_key = "abc"\n', "sitl.signing_key", "64 hex digits"),
    ("[home]\nlat_deg = 100.0\n", "home.lat_deg", "<= 90"),
    ("[sitl\n", "not valid TOML", "Expected ']'"),
]


@pytest.mark.parametrize(("argv", "names", "expected"), SITL_FLAGS)
def test_sitl_bad_flag_exits_2_with_one_line(argv: list[str], names: str, expected: str, capsys) -> None:
    code, out, err = _run(sitl_cli.main, argv, capsys)
    line = _one_line(err)
    assert code == 2 and out == "" and names in line and expected in line, line


@pytest.mark.parametrize(("text", "names", "expected"), SITL_FILES)
def test_sitl_bad_config_file_exits_2_naming_the_key(text: str, names: str, expected: str, tmp_path: Path,
                                                     capsys) -> None:
    path = tmp_path / "sitl.toml"
    path.write_text(text)
    code, out, err = _run(sitl_cli.main, ["--config", str(path)], capsys)
    line = _one_line(err)
    assert code == 2 and out == "" and str(path) in line and names in line and expected in line, line


@pytest.mark.parametrize("module", ["esaf2c_offboard", "sim_bridge.sitl"])
def test_real_process_exits_2_with_nothing_on_stdout(module: str) -> None:
    proc = subprocess.run([sys.executable, "-m", module, "--speed", "-5"], capture_output=True, timeout=60, check=False)
    assert proc.returncode == 2 and proc.stdout == b""
    line = _one_line(proc.stderr.decode())
    assert "speed" in line
