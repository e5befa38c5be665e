"""The event loop the app (and the SITL) runs on: uvloop where it is installed, else asyncio's own.

``loop.event_loop`` (``--event-loop``): ``"auto"`` takes uvloop when it imports and the standard loop
otherwise (a swarm: the standard loop, :func:`for_vehicles`); ``"uvloop"`` insists on it (a clear error when it
is missing); ``"asyncio"`` forces the standard loop.
Decision: uvloop is a dependency of the app on the platforms it supports (``sys_platform != "win32"`` in
``pyproject.toml``), not an extra: it is one compiled wheel with no dependencies of its own, drop-in for asyncio,
and the app's latency is what it buys (docs/speed.md), so a plain install should fly with it; Windows, where it
does not exist, falls back to the standard loop.
"""

from __future__ import annotations

import asyncio
import importlib
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

from esaf2c_offboard.tomlconfig import ConfigError

#: the choices of ``loop.event_loop`` / ``--event-loop``
EVENT_LOOPS = ("auto", "uvloop", "asyncio")
T = TypeVar("T")
LoopFactory = Callable[[], asyncio.AbstractEventLoop]


def _uvloop_factory() -> LoopFactory | None:
    """uvloop's ``new_event_loop``, or None when uvloop does not import."""
    try:
        module = importlib.import_module("uvloop")
    except ImportError:
        return None
    factory: LoopFactory = module.new_event_loop
    return factory


def loop_factory(choice: str) -> LoopFactory | None:
    """The loop factory ``choice`` names (None: asyncio's default loop); ConfigError for an unknown choice or for
    ``"uvloop"`` when it is not installed."""
    if choice not in EVENT_LOOPS:
        raise ConfigError(f"loop.event_loop: expected one of {', '.join(EVENT_LOOPS)}, got {choice!r}")
    if choice == "asyncio":
        return None
    factory = _uvloop_factory()
    if factory is None and choice == "uvloop":
        raise ConfigError("loop.event_loop: uvloop is not installed (pip install uvloop; it has no Windows build)")
    return factory


def for_vehicles(choice: str, vehicles: int) -> str:
    """The loop ``choice`` means for a flight of ``vehicles``: ``"auto"`` is asyncio's own loop for a swarm (more
    than one vehicle); a forced choice stays. Decision: measured at N = 50 against one swarm SITL, the swarm's p99
    latency on uvloop was three to four times that on asyncio's loop at the same CPU per vehicle step, with missed
    deadlines where asyncio's loop had none (docs/speed.md); one vehicle's latency is the same on both."""
    return "asyncio" if choice == "auto" and vehicles > 1 else choice


def resolved(choice: str) -> str:
    """The loop ``choice`` runs on: ``"uvloop"`` or ``"asyncio"`` (ConfigError as :func:`loop_factory`)."""
    return "asyncio" if loop_factory(choice) is None else "uvloop"


def run(main: Coroutine[Any, Any, T], choice: str = "auto") -> T:
    """``asyncio.run(main)`` on the loop ``choice`` names (see the module docstring)."""
    try:
        factory = loop_factory(choice)
    except ConfigError:
        main.close()
        raise
    with asyncio.Runner(loop_factory=factory) as runner:
        return runner.run(main)


def loop_name(loop: asyncio.AbstractEventLoop) -> str:
    """``"uvloop"`` or ``"asyncio"``: what ``loop`` is."""
    return "uvloop" if type(loop).__module__.startswith("uvloop") else "asyncio"
