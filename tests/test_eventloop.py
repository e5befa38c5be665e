"""The event loop the app and the SITL run on: ``loop.event_loop`` / ``--event-loop`` pick it, uvloop or asyncio's."""

from __future__ import annotations

import asyncio
import importlib.util
import sys

import pytest

from esaf2c_offboard import cli, eventloop
from esaf2c_offboard.config import ConfigError, load_config
from sim_bridge.sitl import cli as sitl_cli

HAVE_UVLOOP = importlib.util.find_spec("uvloop") is not None


async def _running_loop_name() -> str:
    return eventloop.loop_name(asyncio.get_running_loop())


def test_asyncio_choice_runs_the_standard_loop() -> None:
    assert eventloop.run(_running_loop_name(), "asyncio") == "asyncio"
    assert eventloop.resolved("asyncio") == "asyncio"


@pytest.mark.skipif(not HAVE_UVLOOP, reason="uvloop is not installed here")
def test_uvloop_and_auto_run_uvloop_where_it_is_installed() -> None:
    assert eventloop.run(_running_loop_name(), "uvloop") == "uvloop"
    assert eventloop.run(_running_loop_name(), "auto") == "uvloop"


def test_a_swarm_under_auto_runs_the_standard_loop_and_a_forced_choice_stays() -> None:
    assert [eventloop.for_vehicles(c, 1) for c in eventloop.EVENT_LOOPS] == ["auto", "uvloop", "asyncio"]
    assert [eventloop.for_vehicles(c, 50) for c in eventloop.EVENT_LOOPS] == ["asyncio", "uvloop", "asyncio"]


def test_auto_falls_back_to_asyncio_and_a_forced_uvloop_names_what_is_missing(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "uvloop", None)   # import uvloop now raises ImportError
    assert eventloop.run(_running_loop_name(), "auto") == "asyncio"
    with pytest.raises(ConfigError, match=r"loop\.event_loop: uvloop is not installed"):
        eventloop.run(_running_loop_name(), "uvloop")


def test_unknown_choice_is_a_config_error_naming_the_key() -> None:
    with pytest.raises(ConfigError, match=r"loop\.event_loop: expected one of auto, uvloop, asyncio"):
        eventloop.loop_factory("trio")
    with pytest.raises(ConfigError, match=r"^loop\.event_loop"):
        load_config(None, ['loop.event_loop="trio"'])


def test_the_flag_sets_the_config_key_and_the_sitl_child_gets_the_same_loop() -> None:
    args = cli.build_parser().parse_args(["--sitl", "--event-loop", "asyncio"])
    cfg = cli.resolve_config(args)
    assert cfg.loop.event_loop == "asyncio"
    assert load_config(None, []).loop.event_loop == "auto"
    cmd = cli.sitl_command(14540, args, cfg.loop.event_loop)
    assert cmd[cmd.index("--event-loop") + 1] == "asyncio"
    sitl_args = sitl_cli.build_parser().parse_args(cmd[3:])
    assert sitl_cli.config_from_args(sitl_args).event_loop == "asyncio"


def test_sitl_runs_as_a_batch_process_by_default() -> None:
    assert sitl_cli.config_from_args(sitl_cli.build_parser().parse_args([])).sched_batch is True
