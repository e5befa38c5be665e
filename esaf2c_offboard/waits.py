"""The flight's waits: every wait bounded on the vehicle clock and on the wall clock, and ended by a signal.

One :class:`VehicleWaits` per flight holds the signal heard (Ctrl-C, SIGTERM, a swarm's land), the events that
wake a wait (a tick of the loop) and the mission loop (a failsafe, a signal, the mission's end), and the loop's
clock. The flight, its failsafe actions (``recovery.py``), its arming and landing and a swarm's vehicle wait
through it. A wait that a signal interrupts raises :class:`Interrupted`; after a second signal any wait raises
:class:`Abandoned`.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from typing import TypeVar

from esaf2c_offboard.link.vehicle import VehicleState

#: a wait on the vehicle clock ends on the wall clock too, after its timeout (at the clock's speed) and this much
WALL_SLACK_S = 5.0
#: how long a wait sleeps at most between two looks at its predicate (wall s), when no tick wakes it
POLL_S = 0.02

T = TypeVar("T")


class FlightError(RuntimeError):
    """The flight could not start or continue (vehicle never ready, link lost, ...)."""


class Interrupted(Exception):
    """A signal (Ctrl-C, SIGTERM) arrived before the controllers took over."""


class Abandoned(Exception):
    """A second signal: exit now, the autopilot's own failsafe (COM_OF_LOSS_T, GUID_TIMEOUT) in charge."""


class Deadline:
    """``timeout_s`` of vehicle time from now, bounded on the wall clock too (:meth:`VehicleWaits.wall_bound`)."""

    def __init__(self, waits: VehicleWaits, timeout_s: float) -> None:
        self.vehicle = waits.vehicle
        self.vehicle_s = self.vehicle.now_s() + timeout_s
        self.wall_s = time.monotonic() + waits.wall_bound(timeout_s)

    def passed(self) -> bool:
        """True once either clock is past its deadline."""
        return self.vehicle.now_s() > self.vehicle_s or time.monotonic() > self.wall_s

    def remaining_s(self) -> float:
        """Vehicle s left (0 once passed on the vehicle clock)."""
        return max(self.vehicle_s - self.vehicle.now_s(), 0.0)


class VehicleWaits:
    """The waits of one flight over ``vehicle``; ``vehicle_clock``: the loop runs on the vehicle's clock
    (``loop.clock = "vehicle"``), else on the monotonic wall clock."""

    def __init__(self, vehicle: VehicleState, *, vehicle_clock: bool) -> None:
        self.vehicle = vehicle
        self.vehicle_clock = vehicle_clock
        #: the first signal's name (None: none heard)
        self.signal: str | None = None
        #: a second signal came: every wait raises :class:`Abandoned`
        self.abandoned = False
        self._signalled = asyncio.Event()
        self._mission = asyncio.Event()
        self._tick = asyncio.Event()

    # -- what wakes the waits ----------------------------------------------------------------
    def interrupt(self, name: str) -> None:
        """The first signal, ``name``: an interruptible wait raises :class:`Interrupted`."""
        self.signal = name
        self._signalled.set()
        self.wake()
        self.ticked()

    def abandon(self) -> None:
        """A second signal: every wait raises :class:`Abandoned`."""
        self.abandoned = True
        self.wake()
        self.ticked()

    def ticked(self) -> None:
        """A tick of the loop: the waits look at their predicates again."""
        self._tick.set()

    def wake(self) -> None:
        """Wake the mission loop (:meth:`woken`): a failsafe, a signal, the mission's end."""
        self._mission.set()

    async def woken(self) -> None:
        """Until the mission loop is woken (:meth:`wake`); each wake is seen once."""
        await self._mission.wait()
        self._mission.clear()

    # -- the clocks and the waits ------------------------------------------------------------
    def loop_now(self) -> float:
        """The loop's clock now (s): the vehicle's, or the monotonic wall clock (``loop.clock``)."""
        return self.vehicle.now_s() if self.vehicle_clock else time.monotonic()

    def wall_bound(self, timeout_s: float) -> float:
        """Wall s a wait of ``timeout_s`` vehicle s may take at most: at the clock's speed, plus a slack."""
        return timeout_s / max(self.vehicle.clock.speed, 1.0) + WALL_SLACK_S

    def deadline(self, timeout_s: float) -> Deadline:
        """``timeout_s`` vehicle s from now, bounded on the wall clock too."""
        return Deadline(self, timeout_s)

    async def unless_signalled(self, aw: Awaitable[T]) -> T:
        """``aw``'s result, unless a signal comes first: then ``aw`` is cancelled and :class:`Interrupted` raised."""
        task = asyncio.ensure_future(aw)
        signalled = asyncio.ensure_future(self._signalled.wait())
        await asyncio.wait((task, signalled), return_when=asyncio.FIRST_COMPLETED)
        signalled.cancel()
        if not task.done():
            task.cancel()
            await asyncio.wait((task,))
            raise Interrupted()
        return task.result()

    async def wait_until(self, pred: Callable[[], bool], timeout_s: float, *, interruptible: bool = True,
                         wall_fallback: bool = False) -> bool:
        """Wait until ``pred()`` or ``timeout_s`` of vehicle time; :class:`Interrupted` on a signal if interruptible.

        Bounded on the wall clock too (:meth:`wall_bound`), so a vehicle clock that stops advancing (forged
        traffic) never holds it. ``wall_fallback``: before the vehicle has sent a timestamp, the timeout runs on
        the wall clock. Decision: the wall bound divides by the clock's speed-up, at least 1.
        """
        start_v, start_w = self.vehicle.now_s(), time.monotonic()
        while True:
            if pred():
                return True
            if self.abandoned:
                raise Abandoned()
            if interruptible and self.signal is not None:
                raise Interrupted()
            elapsed = self.vehicle.now_s() - start_v
            wall = time.monotonic() - start_w
            if wall_fallback and not self.vehicle.clock.started:
                elapsed = wall
            if elapsed >= timeout_s or wall >= self.wall_bound(timeout_s):
                return False
            self._tick.clear()
            try:
                await asyncio.wait_for(self._tick.wait(), POLL_S)
            except TimeoutError:
                pass

    async def pause(self, timeout_s: float, *, interruptible: bool = True) -> None:
        """Wait ``timeout_s`` of vehicle time (bounded as :meth:`wait_until`)."""
        await self.wait_until(lambda: False, timeout_s, interruptible=interruptible)
