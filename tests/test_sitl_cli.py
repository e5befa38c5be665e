"""``esaf2c-sitl``: help lists every flag, bad input exits 2 with one line, a short run streams."""

from __future__ import annotations

import socket
import subprocess
import sys

import pytest

from sim_bridge.sitl.cli import build_parser, main
from sim_bridge.sitl.pytest_plugin import free_udp_port

FLAGS = ["--config", "--autopilot", "--bind", "--port", "--local-port", "--remote", "--gcs", "--gcs-port",
         "--gcs-local-port", "--speed", "--pace", "--seed", "--environment", "--gusts", "--turbulence", "--noise",
         "--vehicle", "--signing-key", "--home",
         "--rate", "--loss", "--delay", "--jitter", "--duplicate", "--reorder", "--prearm-delay",
         "--offboard-loss-timeout", "--offboard-loss-action", "--guided-timeout", "--system-id", "--vehicles",
         "--event-loop", "--duration", "--verbose"]


def test_help_documents_every_flag(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for flag in FLAGS:
        assert flag in out, flag
    documented = {o for a in build_parser()._actions for o in a.option_strings if o.startswith("--")}
    assert documented == set(FLAGS) | {"--help"}


@pytest.mark.parametrize(("argv", "match"), [
    (["--speed", "abc"], "--speed"),
    (["--speed", "0"], "speed"),
    (["--bogus"], "--bogus"),
    (["--loss", "1.5"], "loss"),
    (["--rate", "nothing=5"], "--rate"),
    (["--signing-key", "zz"], "signing key"),
    (["--home", "1,2"], "--home"),
    (["--local-port", "70000"], "local_port"),
    (["--port", "0"], "remote_port"),
    (["--config", "/nonexistent/sitl.toml"], "sitl.toml': No such file"),
    (["--environment", "/nonexistent/env.toml"], "env.toml"),
])
def test_bad_flags_exit_2_with_one_line(argv: list[str], match: str, capsys) -> None:
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err


def test_cli_runs_for_a_duration_and_streams_to_the_remote_port(tmp_path) -> None:
    port = free_udp_port()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(5.0)
    try:
        proc = subprocess.run([sys.executable, "-m", "sim_bridge.sitl", "--local-port", "0", "--port", str(port),
                               "--speed", "20", "--duration", "2", "--autopilot", "ardupilot", "--gusts"],
                              capture_output=True, text=True, timeout=30, cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
        assert "ardupilot vehicle 1/1" in proc.stdout
        assert "counters" in proc.stderr
        data = sock.recv(65535)
        assert data[0] == 0xFD and data[5] == 1 and data[6] == 1      # MAVLink 2 from 1/1
    finally:
        sock.close()


def test_disturbance_switches_turn_on_the_environment_sources() -> None:
    from sim_bridge.sitl.cli import config_from_args

    cfg = config_from_args(build_parser().parse_args(["--gusts", "--noise"]))
    assert cfg.environment.wind.gusts_enabled and cfg.environment.noise.enabled
    assert not cfg.environment.wind.dryden_enabled


def test_a_taken_local_port_falls_back_to_a_free_one(sitl_vehicle) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        taken = s.getsockname()[1]
        sitl = sitl_vehicle(lockstep=True, local_port=taken)
        assert sitl.ports[0] != taken and sitl.ports[0] > 0


def test_the_apps_sitl_child_command_takes_its_speed_from_the_parser_as_the_bench_builds_it():
    """``--speed`` unset (the swarm picks its own) falls back to one vehicle's 5x, never None."""
    from esaf2c_offboard import cli

    cmd = cli.sitl_command(14540, cli.build_parser().parse_args(["--sitl"]))
    assert cmd[cmd.index("--speed") + 1] == "5"
    cmd = cli.sitl_command(14540, cli.build_parser().parse_args(["--sitl", "--speed", "2.5"]))
    assert cmd[cmd.index("--speed") + 1] == "2.5"
