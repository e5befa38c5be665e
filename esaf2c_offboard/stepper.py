"""What runs a flight's control steps: the :class:`Stepper` protocol and a single flight's own, :class:`SoloStepper`.

A stepper gives a :class:`~esaf2c_offboard.flight.Flight` its control path and controllers' states, ticks it
(``run_ticks``), runs the steps that passed its pipeline's checks (``step``), records them (``record``) and adds
the sequencing a swarm needs (a stagger before arming and landing, ``join`` for a common frame, ``tripped``).
It sees the flight through :class:`Flying`, what a stepper may use of it.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator
from typing import Protocol

from esaf2c_offboard.config import AppConfig, controller_params
from esaf2c_offboard.control import AXES, AxisController, controller_from_config
from esaf2c_offboard.control.base import ControllerState
from esaf2c_offboard.control.path import ControlPath, VehiclePath
from esaf2c_offboard.link.telemetry import Position
from esaf2c_offboard.link.vehicle import VehicleState
from esaf2c_offboard.log import Recorder
from esaf2c_offboard.phases import Phase
from esaf2c_offboard.step import Failsafe, StepPipeline, StepRecord, Vec3
from esaf2c_offboard.waits import VehicleWaits

log = logging.getLogger(__name__)


class Flying(Protocol):
    """What a stepper uses of the flight it steps."""

    cfg: AppConfig
    vehicle: VehicleState
    period_s: float
    pipeline: StepPipeline | None
    recorder: Recorder | None

    waits: VehicleWaits

    def tick(self, pos: Position | None, fresh: bool, tick_s: float) -> None: ...
    def log_model(self) -> None: ...


class Stepper(Protocol):
    """What a :class:`Flight` runs its control steps on and the sequencing a swarm adds (stagger, a common frame)."""

    arm_delay_s: float
    land_delay_s: float
    stop_streams: tuple[str, ...]

    def control_path(self) -> ControlPath | VehiclePath: ...
    def controller_states(self) -> list[ControllerState]: ...
    async def run_ticks(self, flight: Flying) -> None: ...
    def step(self, flight: Flying, st: StepRecord) -> None: ...
    def record(self, flight: Flying, st: StepRecord, sent: Vec3, latency_us: float | None, phase: Phase) -> None: ...
    async def join(self, flight: Flying) -> None: ...
    def tripped(self, flight: Flying, fs: Failsafe) -> None: ...


async def wall_deadlines(period_s: float) -> AsyncIterator[float]:
    """Absolute monotonic deadlines every ``period_s`` (no drift), each yielded once it has come; deadlines
    already a period behind are skipped (logged at debug), not run in a burst."""
    start = time.monotonic()
    k = 0
    while True:
        k += 1
        deadline = start + k * period_s
        delay = deadline - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        elif -delay > period_s:
            behind = int(-delay / period_s)
            log.debug("%d deadlines skipped (%.2f ms late)", behind, -delay * 1e3)
            k += behind
        yield start + k * period_s


class SoloStepper:
    """A single flight's steps: its own control path (one controller per axis) and tick loop, no stagger."""

    arm_delay_s = 0.0
    land_delay_s = 0.0
    stop_streams: tuple[str, ...] = ()

    def __init__(self, cfg: AppConfig) -> None:
        self.controllers: list[AxisController] = [controller_from_config(controller_params(cfg, a), a) for a in AXES]
        self.path = ControlPath(cfg.loop.path_settings(cfg.vehicle.velocity_limits(), cfg.vehicle.max_accel_mps2),
                                self.controllers)

    def control_path(self) -> ControlPath:
        return self.path

    def controller_states(self) -> list[ControllerState]:
        return [c.state for c in self.controllers]

    async def run_ticks(self, flight: Flying) -> None:
        """Tick ``flight`` on each position (vehicle clock) or each wall deadline, until cancelled."""
        vehicle = flight.vehicle
        if flight.cfg.loop.clock == "vehicle":
            while True:
                pos = await vehicle.next_position(2.0 * flight.period_s / vehicle.clock.speed)
                latest = pos if pos is not None else vehicle.position
                flight.tick(latest, pos is not None, latest.t_s if latest is not None else 0.0)
        last_seen: Position | None = None
        async for deadline in wall_deadlines(flight.period_s):
            pos = vehicle.position
            flight.tick(pos, pos is not None and pos is not last_seen, deadline)
            last_seen = pos

    def step(self, flight: Flying, st: StepRecord) -> None:
        pipeline = flight.pipeline
        assert pipeline is not None
        pipeline.path_step(st)
        pipeline.after(st)
        if self.path.estimate():   # once the setpoint is out: the online estimate is not in its latency
            flight.log_model()

    def record(self, flight: Flying, st: StepRecord, sent: Vec3, latency_us: float | None, phase: Phase) -> None:
        assert flight.recorder is not None
        flight.recorder(st, sent, latency_us, phase)

    async def join(self, flight: Flying) -> None:
        return None

    def tripped(self, flight: Flying, fs: Failsafe) -> None:
        return None


