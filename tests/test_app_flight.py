"""End to end: the app flies the SITL over UDP on 127.0.0.1 (PX4 and ArduPilot flavours, both backends).

The SITL runs faster than real time; the app follows the vehicle's clock, so the
controllers see the true dt and no test waits for simulated time to pass.
"""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import Awaitable, Callable

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from esaf2c_offboard.cli import make_link
from esaf2c_offboard.config import load_config
from esaf2c_offboard.flight import Flight
from esaf2c_offboard.link.autopilot import FLAVOURS, PX4
from esaf2c_offboard.link.telemetry import Position
from esaf2c_offboard.link.wire import DIALECT
from esaf2c_offboard.phases import Phase
from esaf2c_offboard.report import FlightResult
from esaf2c_offboard.step import missed_deadlines

#: SITL flights on the wall clock: run beside a busy core with --cpu-hog
pytestmark = pytest.mark.timing

SHORT_CASE1 = "mission.points=[{x_m=0.7, y_m=0.8, alt_m=1.0, hold_s=5.0}, {x_m=0.7, y_m=0.8, alt_m=1.2, hold_s=7.0}]"
HOVER_6S = "mission.points=[{x_m=0.7, y_m=0.8, alt_m=1.0, hold_s=6.0}]"


def fly(sitl, overrides: list[str], scenario: Callable[[Flight], Awaitable[None]] | None = None,
        timeout_s: float = 40.0) -> tuple[FlightResult, Flight]:
    """Fly one flight of the app against ``sitl`` (in this process), with an optional scenario alongside."""
    # a loaded test machine may stall this process (the app and the SITL's thread) for a moment; the vehicle's
    # clock counts that stall ``speed`` times over, so the age allowed is 0.5 s of wall time (at least 1 s)
    robust = [f"failsafe.position_max_age_s={min(max(1.0, 0.5 * sitl.config.speed), 10.0):g}"]
    cfg = load_config(None, [f'link.url="{sitl.url}"', 'log.dir=""', "link.connect_timeout_s=5.0", *robust,
                             *overrides])

    async def main() -> tuple[FlightResult, Flight]:
        link = make_link(cfg)
        flight = Flight(cfg, link)
        side = asyncio.create_task(scenario(flight)) if scenario else None
        try:
            result = await asyncio.wait_for(flight.run(), timeout_s)
        finally:
            await link.close()
        if side is not None:
            if side.done() and not side.cancelled() and side.exception() is not None:
                raise side.exception()
            side.cancel()
            await asyncio.wait([side], timeout=1.0)
        return result, flight

    return asyncio.run(main())


async def until_mission_time(flight: Flight, t_s: float, timeout_s: float = 20.0) -> None:
    """Wait (wall-bounded) until the flight's mission clock reaches ``t_s`` (vehicle seconds)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        p = flight.vehicle.position
        pl = flight.pipeline
        t0 = pl.t0_s if pl is not None and pl.track is flight.mission else None   # past the take-off
        if t0 is not None and p is not None and p.t_s - t0 >= t_s:
            return
        await asyncio.sleep(0.005)
    raise TimeoutError(f"mission time {t_s} s not reached")


def pilot_sets_mode(sitl, mode: str) -> None:
    """A second MAVLink user (system 255, a GCS) switches the vehicle's mode, as a pilot would."""
    flavour = FLAVOURS[sitl.config.autopilot]

    class Sink:
        data = b""

        def write(self, b: bytes) -> None:
            Sink.data = b

    mav = mavlink2.MAVLink(Sink(), srcSystem=255, srcComponent=190)
    mav.command_long_send(1, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, *flavour.mode_params(mode), 0, 0, 0, 0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(Sink.data, sitl.vehicle_address)


def settled(result: FlightResult) -> dict[str, float]:
    return result.summary["rmse_settled_m"]


def test_px4_flies_case1_on_the_vehicle_clock_and_lands(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", speed=5.0)
    result, _ = fly(sitl, [SHORT_CASE1])
    assert result.exit_code == 0 and result.exit_reason == "ok" and result.landed
    assert all(v < 0.1 for v in settled(result).values()), settled(result)
    assert result.summary["mission_time_s"] == pytest.approx(12.0, abs=0.1)
    t = np.array([s.t_s for s in result.samples if s.phase == "control"])
    dt = np.diff(t)  # the controllers' dt is vehicle time (about one 10 ms step), not wall time (a fifth of it)
    assert dt.min() >= 0.005 and np.median(dt) <= 0.02 + 1e-6
    wall_ctl = result.samples[-1].wall_s - next(s.wall_s for s in result.samples if s.phase == "control")
    assert wall_ctl < 12.0 / 1.5  # faster than real time (x5 asked; the paced SITL keeps the app's pace when loaded)
    assert result.summary["t_r_s"]["x"] is not None and 0.5 < result.summary["t_r_s"]["x"] < 4.0
    state = sitl.state()
    assert not state.armed and state.landed and state.pos_ned_m[0] == pytest.approx(0.7, abs=0.15)


def test_ardupilot_waits_for_arming_takes_off_with_nav_takeoff_and_flies_case1(sitl_vehicle, caplog):
    sitl = sitl_vehicle(autopilot="ardupilot", speed=5.0, rules={"prearm_delay_s": 8.0})
    with caplog.at_level("INFO"):
        result, _ = fly(sitl, [SHORT_CASE1])
    assert result.exit_code == 0 and result.landed, result.exit_reason
    assert all(v < 0.1 for v in settled(result).values()), settled(result)
    assert any("Need Position Estimate" in r.getMessage() for r in caplog.records)  # STATUSTEXT shown
    first = next(s for s in result.samples if s.phase == "control")
    assert -first.pos[2] > 0.8  # the controllers took over after NAV_TAKEOFF climbed
    assert not sitl.state().armed


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_every_autopilot_takes_off_apart_and_starts_the_mission_clock_at_the_takeoff_altitude(sitl_vehicle, autopilot):
    sitl = sitl_vehicle(autopilot=autopilot, speed=5.0, rules={"prearm_delay_s": 0.0})
    result, _ = fly(sitl, ["mission.points=[{x_m=0.7, y_m=0.8, alt_m=1.0, hold_s=4.0}]"])
    assert result.exit_code == 0 and result.landed, result.exit_reason
    climb = [s for s in result.samples if s.phase == "takeoff"]
    ctl = [s for s in result.samples if s.phase == "control"]
    assert climb and -climb[0].pos[2] < 0.2 and climb[0].t_s < 0.1          # logged from the ground, on its own
    assert ctl[0].t_s < 0.05 and -ctl[0].pos[2] >= 1.0 - 0.15 - 0.05          # mission time 0 at the altitude
    assert abs(ctl[0].pos[0]) < 0.1 and abs(ctl[0].pos[1]) < 0.1             # climbed straight up: the step is whole
    takeoff = result.summary["takeoff"]
    assert takeoff["reached"] and not takeoff["in_case"] and takeoff["alt_m"] == pytest.approx(1.0)
    assert 0.5 < takeoff["duration_s"] < 10.0
    assert result.summary["mission_time_s"] == pytest.approx(4.0, abs=0.1)
    assert result.summary["rmse_m"]["z"] < 0.1                               # the climb is not in the mission's RMSE


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_takeoff_in_case_starts_the_mission_clock_on_the_ground_and_counts_the_climb(sitl_vehicle, autopilot):
    sitl = sitl_vehicle(autopilot=autopilot, speed=5.0, rules={"prearm_delay_s": 0.0})
    result, _ = fly(sitl, ["mission.points=[{x_m=0.7, y_m=0.8, alt_m=1.0, hold_s=4.0}]",
                           "mission.takeoff_in_case=true"])
    assert result.exit_code == 0 and result.landed, result.exit_reason
    flown = [s for s in result.samples if s.phase in ("takeoff", "control")]
    assert flown[0].t_s < 0.1 and -flown[0].pos[2] < 0.2                    # mission time 0 on the ground
    takeoff = result.summary["takeoff"]
    assert takeoff["reached"] and takeoff["in_case"] and 0.5 < takeoff["duration_s"] < 4.0
    assert result.summary["mission_time_s"] == pytest.approx(4.0, abs=0.1)  # the climb inside the 4 s
    assert result.summary["rmse_m"]["z"] > 0.15                              # and inside the figures


def test_arming_gives_up_after_the_bounded_wait_with_the_autopilots_reason(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="ardupilot", speed=10.0, rules={"prearm_delay_s": 60.0})
    result, _ = fly(sitl, [HOVER_6S, "vehicle.ready_timeout_s=4.0", "vehicle.arm_retry_s=1.0"])
    assert result.exit_code == 1 and not sitl.state().armed
    assert "vehicle.ready_timeout_s" in result.exit_reason and "Need Position Estimate" in result.exit_reason


def test_pid_t1fsmc_and_it2fsmc_fly_too(sitl_vehicle):
    for name in ("pid", "t1fsmc", "it2fsmc"):
        sitl = sitl_vehicle(autopilot="px4", speed=5.0, rules={"prearm_delay_s": 1.0})
        edot = "difference" if name == "t1fsmc" else "velocity"  # the filtered difference of e, once
        result, _ = fly(sitl, ['mission.points=[{x_m=0.3, y_m=0.0, alt_m=0.8, hold_s=3.5}]',
                               f'controller.name="{name}"', f'loop.edot="{edot}"'])
        assert result.exit_code == 0 and result.summary["controller"] == name
        assert result.summary["rmse_settled_m"]["z"] < 0.15


def test_mavsdk_backend_flies_the_same_mission(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", speed=4.0)  # MAVSDK's own timers run on the wall clock
    result, _ = fly(sitl, ['link.backend="mavsdk"', 'mission.points=[{x_m=0.7, y_m=0.8, alt_m=1.0, hold_s=5.0}]'])
    assert result.exit_code == 0 and result.landed, result.exit_reason
    assert all(v < 0.1 for v in settled(result).values()), settled(result)


def test_signed_link_flies_against_a_sitl_that_refuses_unsigned(sitl_vehicle):
    key = bytes(range(1, 33))
    sitl = sitl_vehicle(autopilot="px4", speed=5.0, signing_key=key)
    result, _ = fly(sitl, [f'link.signing_key="{key.hex()}"',
                           'mission.points=[{x_m=0.0, y_m=0.0, alt_m=0.6, hold_s=3.0}]'])
    assert result.exit_code == 0 and result.landed, result.exit_reason
    assert result.summary["counters"]["bad_signature"] == 0


def test_wall_clock_loop_runs_on_absolute_deadlines_at_250_hz(tmp_path):
    from sim_bridge.bench.app import fly_app

    summary = fly_app(250.0, "wall", 1.5, str(tmp_path))
    assert summary["exit"] == "ok" and summary["landed"]
    # the logged span loses the deadlines a stall swallowed at either end (a loaded machine: up to 0.25 s);
    # they are counted as missed, so steps + missed is the whole 1.5 s at 250 Hz: no drift
    assert 1.25 <= summary["mission_time_s"] <= 1.5 + 0.01
    assert summary["steps"] + summary["missed_deadlines"] == pytest.approx(375, abs=3)


def test_a_deadline_is_missed_when_its_control_period_passes_with_no_step():
    assert [missed_deadlines(0.0, gap, 0.01) for gap in (0.01, 0.015, 0.016, 0.02, 0.025, 0.03)] == [0, 0, 1, 1, 1, 2]


def flying_unlinked(hold_s: float) -> Flight:
    """A flight at 100 Hz in its control phase, OFFBOARD and armed, hovering at 1 m for ``hold_s``, on a link
    that is not opened (what it sends goes nowhere): the tests feed its ticks or positions themselves."""
    cfg = load_config(None, ["loop.rate_hz=100", f"mission.points=[{{x_m=0.0, y_m=0.0, alt_m=1.0, hold_s={hold_s}}}]"])
    link = make_link(cfg)
    link.state.autopilot = PX4
    link.state.on_heartbeat(PX4.custom_mode("OFFBOARD"), DIALECT.MAV_MODE_FLAG_SAFETY_ARMED)
    flight = Flight(cfg, link)
    flight.prepare((0.0, 0.0, -1.0))
    flight.phase = Phase.CONTROL
    return flight


def test_the_flight_counts_missed_deadlines_on_its_clock_up_to_the_mission_end():
    flight = flying_unlinked(1.0)
    for k in [*range(10), *range(13, 96), 130]:   # mission 10.00 .. 11.00 s: 10.10-10.12 missed, a stall from
        t_s = 10.0 + 0.01 * k                     # 10.95 past the end: 10.96-10.99 missed, none after it
        flight.tick(Position(t_s, (0.0, 0.0, -1.0), (0.0, 0.0, 0.0)), True, t_s)
    assert flight.pipeline.mission_done and flight.pipeline.missed_deadlines == 3 + 4


def test_positions_that_arrive_together_each_get_a_control_step():
    """A sped-up SITL, or a radio that batches, delivers several LOCAL_POSITION_NED at once: the vehicle-clock loop
    steps on each in order (dt one period each), so no control period of the mission goes without a step."""
    flight = flying_unlinked(2.0)
    state = flight.vehicle

    async def bursts_of_three() -> None:
        ticker = asyncio.create_task(flight.stepper.run_ticks(flight))
        for k in range(0, 90, 3):
            for t_s in (10.0 + 0.01 * (k + i) for i in range(3)):
                state.accept_position(Position(t_s, (0.0, 0.0, -1.0), (0.0, 0.0, 0.0)))
            await asyncio.sleep(0.006)
        ticker.cancel()
        await asyncio.wait([ticker], timeout=1.0)

    asyncio.run(bursts_of_three())
    t = np.array([s.t_s for s in flight.log.samples if s.phase == Phase.CONTROL])
    assert len(t) >= 80 and np.allclose(np.diff(t), 0.01)
    assert flight.pipeline.missed_deadlines == 0
