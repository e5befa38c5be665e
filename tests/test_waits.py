"""The flight's waits (``esaf2c_offboard.waits``) without a vehicle: the vehicle clock is fed by hand, one tick at
a time, so every wait ends on simulated time, a signal or an event, never on a wall-clock sleep."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable

import pytest

from esaf2c_offboard.link.vehicle import VehicleState
from esaf2c_offboard.waits import WALL_SLACK_S, Abandoned, Interrupted, VehicleWaits

STEP_S = 0.1


def waits_at(t_s: float = 0.0) -> VehicleWaits:
    vehicle = VehicleState()
    vehicle.clock.observe(t_s, time.monotonic())
    return VehicleWaits(vehicle, vehicle_clock=True)


async def ticking(waits: VehicleWaits, wait: Awaitable[bool], on_tick: Callable[[int], None] = lambda k: None,
                  ticks: int = 100) -> bool:
    """``wait``'s result, the vehicle clock advanced by STEP_S at each of up to ``ticks`` ticks (the wait looks
    between two: a few turns of the event loop each)."""
    task = asyncio.ensure_future(wait)
    for k in range(ticks):
        for _ in range(5):
            await asyncio.sleep(0)
        if task.done():
            break
        waits.vehicle.clock.observe(waits.vehicle.now_s() + STEP_S, time.monotonic())
        on_tick(k)
        waits.ticked()
    return await task


def test_a_wait_ends_false_once_its_timeout_of_vehicle_time_has_passed():
    waits = waits_at(10.0)
    assert asyncio.run(ticking(waits, waits.wait_until(lambda: False, 1.0))) is False
    assert 11.0 <= waits.vehicle.now_s() < 11.0 + 2 * STEP_S


def test_a_wait_ends_true_at_the_tick_its_predicate_holds():
    waits = waits_at()
    assert asyncio.run(ticking(waits, waits.wait_until(lambda: waits.vehicle.now_s() >= 0.5, 5.0))) is True
    assert waits.vehicle.now_s() == pytest.approx(0.5)


def test_a_signal_interrupts_a_wait_unless_it_is_uninterruptible_and_a_second_one_abandons_every_wait():
    async def main() -> VehicleWaits:
        waits = waits_at()
        with pytest.raises(Interrupted):
            await ticking(waits, waits.wait_until(lambda: False, 5.0), lambda k: k == 3 and waits.interrupt("SIGINT"))
        assert waits.signal == "SIGINT" and waits.vehicle.now_s() < 1.0
        assert await ticking(waits, waits.wait_until(lambda: False, 1.0, interruptible=False)) is False
        with pytest.raises(Abandoned):
            await ticking(waits, waits.wait_until(lambda: False, 5.0, interruptible=False),
                          lambda k: k == 2 and waits.abandon())
        return waits

    waits = asyncio.run(main())
    assert waits.abandoned and 1.0 <= waits.vehicle.now_s() < 2.0


def test_the_wall_bound_is_the_timeout_at_the_clock_speed_but_never_slower_than_real_time_plus_the_slack():
    waits = waits_at()
    waits.vehicle.clock.speed = 10.0
    assert waits.wall_bound(30.0) == pytest.approx(3.0 + WALL_SLACK_S)
    waits.vehicle.clock.speed = 0.5
    assert waits.wall_bound(30.0) == pytest.approx(30.0 + WALL_SLACK_S)


def test_a_deadline_passes_on_the_vehicle_clock_and_says_what_is_left():
    waits = waits_at(100.0)
    deadline = waits.deadline(2.0)
    waits.vehicle.clock.observe(101.5, time.monotonic())
    assert not deadline.passed() and deadline.remaining_s() == pytest.approx(0.5)
    waits.vehicle.clock.observe(102.5, time.monotonic())
    assert deadline.passed() and deadline.remaining_s() == 0.0


def test_unless_signalled_gives_the_result_or_cancels_the_awaitable_when_a_signal_comes_first():
    async def main() -> tuple[str, bool]:
        waits = waits_at()
        done = asyncio.Event()

        async def connect() -> str:
            await done.wait()
            return "PX4"

        async def finish_later() -> None:
            await asyncio.sleep(0)
            done.set()

        asyncio.ensure_future(finish_later())
        got = await waits.unless_signalled(connect())
        never = asyncio.ensure_future(asyncio.Event().wait())
        asyncio.get_running_loop().call_soon(waits.interrupt, "SIGTERM")
        with pytest.raises(Interrupted):
            await waits.unless_signalled(never)
        return got, never.cancelled()

    assert asyncio.run(main()) == ("PX4", True)


def test_each_wake_of_the_mission_loop_is_seen_once():
    async def main() -> list[bool]:
        waits = waits_at()
        waits.wake()
        waits.wake()
        await waits.woken()
        second = asyncio.ensure_future(waits.woken())
        for _ in range(5):
            await asyncio.sleep(0)
        seen = [second.done()]
        waits.wake()
        await second
        return [*seen, second.done()]

    assert asyncio.run(main()) == [False, True]
