"""Every failsafe, end to end against the SITL over UDP on 127.0.0.1."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from esaf2c_offboard.control.limits import VelocityLimits
from esaf2c_offboard.control.path import PathSettings, shape_setpoint
from esaf2c_offboard.flight import Flight
from esaf2c_offboard.phases import Phase
from esaf2c_offboard.step import outside_fence, runaway
from esaf2c_offboard.takeoff import TakeoffState
from test_app_flight import HOVER_6S, fly, pilot_sets_mode, until_mission_time

#: SITL flights on the wall clock: run beside a busy core with --cpu-hog
pytestmark = pytest.mark.timing


def test_stale_position_sends_zero_velocity_then_switches_to_hold(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", speed=4.0)

    async def scenario(flight: Flight) -> None:
        await until_mission_time(flight, 2.0)
        await asyncio.to_thread(sitl.cut_link, 3.0, "tx")  # the vehicle's telemetry stops reaching us

    result, _ = fly(sitl, [HOVER_6S, "failsafe.position_max_age_s=0.3", "failsafe.stale_zero_s=0.5"], scenario)
    assert result.exit_code == 1 and result.failsafe == "stale_position"
    stale = [s for s in result.samples if s.phase == "stale"]
    assert stale and all(s.u == (0.0, 0.0, 0.0) for s in stale)
    assert sitl.state().mode == "HOLD" and sitl.state().armed


def test_stale_position_can_land_instead(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="ardupilot", speed=4.0)

    async def scenario(flight: Flight) -> None:
        await until_mission_time(flight, 1.0)
        # 3 s, as above: with 1.5 s a loaded machine (a SITL behind its speed, the app's clock extrapolating with
        # the speed it measured) once left the stale spell under stale_zero_s (seen in CI's whole suite)
        await asyncio.to_thread(sitl.cut_link, 3.0, "tx")

    result, _ = fly(sitl, [HOVER_6S, "failsafe.position_max_age_s=0.3", 'failsafe.stale_action="land"'], scenario)
    assert result.failsafe == "stale_position" and result.exit_code == 1 and result.landed
    assert not sitl.state().armed


def test_pilot_taking_the_mode_stops_the_setpoints(sitl_vehicle, caplog):
    sitl = sitl_vehicle(autopilot="px4", speed=4.0)

    async def scenario(flight: Flight) -> None:
        await until_mission_time(flight, 2.0)
        pilot_sets_mode(sitl, "POSCTL")

    with caplog.at_level("WARNING"):
        result, flight = fly(sitl, [HOVER_6S], scenario)
    assert result.exit_code == 1 and result.failsafe == "mode_taken:POSCTL"
    assert any("pilot took the vehicle" in r.getMessage() for r in caplog.records)
    sent = flight.vehicle.counters.setpoints_sent
    assert sitl.counters["setpoints_accepted"] <= sent
    assert sitl.state().mode == "POSCTL" and sitl.state().armed  # the app left it to the pilot


def test_link_loss_and_return_resumes_only_when_the_mode_is_handed_back(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", speed=4.0)
    waited: list[str] = []

    async def scenario(flight: Flight) -> None:
        await until_mission_time(flight, 1.5)
        await asyncio.to_thread(sitl.cut_link, 2.0, "both")
        while flight.phase != "wait_mode":
            await asyncio.sleep(0.005)
        await asyncio.to_thread(sitl.wait_until, lambda st: st.mode == "HOLD", 10.0)  # vehicle's own failsafe
        await asyncio.sleep(0.3)
        waited.append(flight.phase)  # link back, mode not handed back: still waiting, not commanding
        pilot_sets_mode(sitl, "OFFBOARD")

    result, _ = fly(sitl, ['mission.points=[{x_m=0.7, y_m=0.8, alt_m=1.0, hold_s=10.0}]',
                           "failsafe.position_max_age_s=0.3", "failsafe.resume_on_mode_return=true",
                           "failsafe.mode_return_wait_s=30"], scenario)
    assert waited == ["wait_mode"]
    assert result.exit_code == 0 and result.landed, result.exit_reason
    assert result.summary["failsafes"] == ["stale_position"]
    last_stale = max(s.t_s for s in result.samples if s.phase == "stale")
    assert sum(1 for s in result.samples if s.phase == "control" and s.t_s > last_stale) > 50  # resumed


def test_runaway_controller_output_lands(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", speed=4.0)
    result, _ = fly(sitl, [HOVER_6S, 'controller.name="pid"', "controller.x.kp=100.0", "controller.x.u_max=50.0"])
    assert result.failsafe == "runaway_output" and result.exit_code == 1 and result.landed
    assert not sitl.state().armed


def test_leaving_the_geofence_lands(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", speed=4.0)
    result, _ = fly(sitl, ['mission.kind="sine"', "mission.sine_amplitude_m=[1.5, 0.0, 0.0]",
                           "mission.sine_period_s=8.0", "mission.sine_duration_s=10.0",
                           "failsafe.fence_north_m=[-1.0, 1.0]"])
    assert result.failsafe == "geofence" and result.exit_code == 1 and result.landed
    last = [s for s in result.samples if s.phase == "control"][-1]
    assert abs(last.pos[0]) > 0.9


def test_vehicle_restart_stops_commanding_and_exits(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", speed=4.0)

    async def scenario(flight: Flight) -> None:
        await until_mission_time(flight, 1.5)
        await asyncio.to_thread(sitl.restart)

    result, _ = fly(sitl, [HOVER_6S], scenario)
    assert result.failsafe == "vehicle_restart" and result.exit_code == 1
    assert result.summary["counters"]["vehicle_restarts"] == 1


def test_sigterm_lands_waits_until_landed_and_writes_log_and_summary(sitl_vehicle, tmp_path: Path):
    sitl = sitl_vehicle(autopilot="px4", speed=4.0)
    summary = tmp_path / "summary.json"
    cmd = [sys.executable, "-m", "esaf2c_offboard", "--url", sitl.url, "--summary-json", str(summary),
           "--set", f'log.dir="{tmp_path}"', "--set", "link.connect_timeout_s=5.0"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        sitl.wait_until(lambda st: st.armed and st.alt_m > 0.5, 60.0)   # the app starts in wall time: slow when loaded
        csv = next(tmp_path.glob("flight-*.csv"))
        # the mission's first rows flushed (it flies then, not only climbs), bounded on the sim's clock
        sitl.wait_until(lambda st: ",control," in csv.read_text(), 30.0)
        rows_before = csv.read_text().count("\n")
        assert rows_before > 10  # flushed while flying, not only at the end
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 1, err.decode()[-2000:]
    data = json.loads(summary.read_text())
    assert data["exit"] == "signal:SIGTERM" and data["landed"] is True and data["failsafe"] == "signal:SIGTERM"
    assert set(data["rmse_m"]) == {"x", "y", "z"} and data["latency_us"]["p50"] > 0
    assert not sitl.state().armed and sitl.state().landed
    assert b"RMSE" in out



def test_a_signal_during_the_take_off_lands_and_reads_as_one_in_the_mission(sitl_vehicle):
    """SIGTERM while the controllers climb: the same failsafe as in the mission (``signal:SIGTERM`` -> land)."""
    sitl = sitl_vehicle(autopilot="px4", speed=4.0)

    async def scenario(flight: Flight) -> None:
        while flight.phase != Phase.TAKEOFF:
            await asyncio.sleep(0.005)
        flight.request_stop("SIGTERM")

    result, flight = fly(sitl, [HOVER_6S], scenario)
    assert (result.exit_code, result.exit_reason, result.failsafe) == (1, "signal:SIGTERM", "signal:SIGTERM")
    assert result.landed and flight.takeoff.state != TakeoffState.REACHED
    assert not sitl.state().armed and sitl.state().landed

def test_nonfinite_or_runaway_output_and_errors_are_recognised():
    assert runaway((math.nan, 0.0, 0.0), (0.0, 0.0, 0.0), 10.0, 5.0) == "nonfinite_output"
    assert runaway((0.0, math.inf, 0.0), (0.0, 0.0, 0.0), 10.0, 5.0) == "nonfinite_output"
    assert runaway((0.0, 0.0, -10.5), (0.0, 0.0, 0.0), 10.0, 5.0) == "runaway_output"
    assert runaway((0.5, 0.0, 0.0), (0.0, 6.0, 0.0), 10.0, 5.0) == "runaway_error"
    assert runaway((0.5, -0.5, 0.3), (1.0, 1.0, 1.0), 10.0, 5.0) is None


def test_geofence_box_includes_its_faces_and_uses_altitude_up():
    box = ((-1.0, 1.0), (-2.0, 2.0), 3.0)
    assert not outside_fence((1.0, -2.0, -3.0), *box)
    assert outside_fence((1.01, 0.0, -1.0), *box)
    assert outside_fence((0.0, -2.5, -1.0), *box)
    assert outside_fence((0.0, 0.0, -3.2), *box)


def test_the_path_limits_the_slew_and_the_horizontal_speed_as_norms():
    s = PathSettings(limits=VelocityLimits(xy_mps=1.0, up_mps=0.8, down_mps=0.5), max_accel_mps2=2.0)
    out = shape_setpoint((5.0, -5.0, -5.0), (0.0, 0.0, 0.0), 0.01, s)
    assert out == pytest.approx((0.02 / math.sqrt(2), -0.02 / math.sqrt(2), -0.02))   # the change, in norm
    for _ in range(200):
        out = shape_setpoint((5.0, -5.0, -5.0), out, 0.01, s)
    assert out == pytest.approx((math.sqrt(0.5), -math.sqrt(0.5), -0.8))
    for _ in range(200):
        out = shape_setpoint((0.0, 0.0, 3.0), out, 0.01, s)
    assert out == pytest.approx((0.0, 0.0, 0.5))


def test_a_diagonal_command_leaves_the_path_at_most_max_vel_xy_horizontally_in_its_direction():
    s = PathSettings(limits=VelocityLimits(xy_mps=1.0), max_accel_mps2=100.0)
    vx, vy, _ = shape_setpoint((1.0, 1.0, 0.0), (0.0, 0.0, 0.0), 1.0, s)
    assert math.hypot(vx, vy) == pytest.approx(1.0) and vx == pytest.approx(vy)


RESET_NED_M = (1.2, -1.6, 0.0)  # 2 m: an EKF's local frame moving on a GPS or vision reset


@pytest.mark.parametrize(("action", "odometry_hz"), [("shift", 0.0), ("shift", 100.0), ("hold", 0.0), ("land", 0.0)])
def test_a_position_reset_mid_hover_is_counted_and_ends_as_the_config_says(sitl_vehicle, action, odometry_hz):
    from sim_bridge.sitl.config import StreamRates

    sitl = sitl_vehicle(autopilot="px4", speed=4.0, rules={"prearm_delay_s": 0.0},
                        streams=StreamRates(odometry=odometry_hz))  # PX4 streams ODOMETRY on its onboard link

    async def scenario(flight: Flight) -> None:
        await until_mission_time(flight, 2.0)
        await asyncio.to_thread(sitl.reset_position, RESET_NED_M)  # reported position jumps and stays offset

    result, flight = fly(sitl, [HOVER_6S, f'failsafe.on_position_reset="{action}"'], scenario)
    c, st = result.summary["counters"], sitl.state()
    # believed after 3 consistent samples (2 rejected), or on the second when ODOMETRY's reset_counter announced it
    assert c["position_resets"] == 1 and c["rejected_jump"] == (1 if odometry_hz else 2)
    assert flight.vehicle.reset_shift_ned_m == pytest.approx(RESET_NED_M, abs=0.05)
    if action == "shift":
        assert result.exit_code == 0 and result.landed and result.failsafe is None, result.exit_reason
        assert math.dist(st.pos_ned_m[:2], (0.7, 0.8)) < 0.2           # the vehicle did not chase the jump
        last = [s for s in result.samples if s.phase == "control"][-1]
        assert last.ref[:2] == pytest.approx((0.7 + 1.2, 0.8 - 1.6), abs=0.01)   # moved with the frame
    else:
        assert result.exit_code == 1 and result.failsafe == "position_reset"
        if action == "hold":
            assert st.mode == "HOLD" and st.armed
        else:
            assert result.landed and not st.armed
