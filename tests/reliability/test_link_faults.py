"""A bad link (the SITL's fault injection), a cut link and a vehicle that reboots, while the app flies.

Times are sim (vehicle) seconds; the SITL runs faster than real time and the app follows its clock.
"""

from __future__ import annotations

import asyncio
import logging
import math

import pytest

from esaf2c_offboard.flight import Flight
from esaf2c_offboard.link.telemetry import LinkCounters, SequenceTracker
from esaf2c_offboard.log import format_summary
from rel_helpers import LoopLag, arm_command, fly, mode_command, send_to_vehicle, until, until_mission_time
from sim_bridge.sitl.faults import LinkFaults
from sim_bridge.world.environment import load_environment

NO_PREARM = {"prearm_delay_s": 0.0}
#: the real-time factor of the flights: a stall under PX4's COM_OF_LOSS_T (1 s sim) is one of 0.5 s wall, so a
#: loaded machine does not trip the vehicle's offboard-loss failsafe in the middle of a test, and a stalled loop
#: (``STALL_S``) costs ``STALL_S * SPEED`` = 1 s of sim time, as 0.25 s did at 4x
SPEED = 2.0

log = logging.getLogger(__name__)

@pytest.mark.timing
def test_hover_holds_within_0_3_m_rms_under_loss_delay_jitter_duplicates_reordering_and_gusts(sitl_vehicle):
    env = load_environment(None, wind={"gusts_enabled": True, "gust_mean_interval_s": 4.0})
    faults = LinkFaults(loss=0.2, delay_s=0.05, jitter_s=0.02, duplicate=0.05, reorder=0.05)
    sitl = sitl_vehicle(autopilot="px4", speed=SPEED, seed=2, env=env, faults=faults, rules=NO_PREARM)
    result, _, _ = fly(sitl, ["mission.points=[{x_m=0.7, y_m=0.8, alt_m=1.0, hold_s=10.0}]",
                              "link.command_retries=6"])
    s, c, vc = result.summary, result.summary["counters"], sitl.counters
    assert result.exit_code == 0 and result.failsafe is None and result.landed, result.exit_reason
    rms = s["rmse_settled_m"]
    assert all(v < 0.3 for v in rms.values()), rms
    gust = max(abs(smp.pos[0] - smp.ref[0]) + abs(smp.pos[1] - smp.ref[1]) for smp in result.samples
               if smp.phase == "control" and smp.t_s > 3.0)
    assert gust > 0.02                                           # the gusts did push it
    assert vc["faults_tx_dropped"] > 0 and vc["faults_rx_dropped"] > 0 and vc["faults_tx_reordered"] > 0
    # the app's own count of what the link did to the vehicle's stream (8-bit sequence numbers)
    assert c["lost"] >= 0.8 * vc["faults_tx_dropped"] * c["messages"] / vc["tx_messages"]
    assert c["reordered"] > 0 and c["duplicates"] > 0
    text = format_summary(s)
    assert f"lost {c['lost']}" in text and f"reordered {c['reordered']}" in text
    log.info("hover under faults: rmse_settled %s, app lost %d reordered %d duplicates %d, SITL tx dropped %d of %d",
             rms, c["lost"], c["reordered"], c["duplicates"], vc["faults_tx_dropped"], vc["tx_messages"])


def _cut_scenario(sitl, cut_s: float, record: dict, hand_back: bool):
    """Cut both directions at mission time 1.5 s; record sim times of the cut, the vehicle's failsafes, the app's
    phases."""
    async def scenario(flight: Flight) -> None:
        await until_mission_time(flight, 1.5)
        lag = LoopLag()
        lag.start()

        def cut(s) -> tuple[float, float, float]:
            for inj in (s.rx_faults, s.tx_faults):
                inj.cut(s.t_s, cut_s)
            return s.t_s, s.vehicle.boot_time_s(s.t_s), s.t_s - s.vehicle.last_setpoint_age_s(s.t_s)
        record["cut_t"], record["cut_boot"], record["last_setpoint_t"] = await asyncio.to_thread(sitl.call, cut)
        await until(lambda: flight.log.samples[-1].phase == "stale", what="zero-velocity setpoints")
        assert flight.vehicle.position is not None and flight.pipeline.stale_since_s is not None
        record["last_position_t"], record["app_stale_t"] = flight.vehicle.position.t_s, flight.pipeline.stale_since_s
        await until(lambda: flight.failsafe is not None, what="the app's failsafe")
        record["app_trip_t"] = flight.failsafe.vehicle_t_s
        record["stall_s"], record["clock_speed"] = lag.stop(), flight.vehicle.clock.speed
        end = await asyncio.to_thread(sitl.wait_until, lambda st: st.t_s > record["cut_t"] + cut_s + 1.0, 10.0)
        record["after_return"] = (end.mode, flight.phase)
        later = await asyncio.to_thread(sitl.wait_until, lambda st: st.t_s > end.t_s + 1.0, 10.0)
        record["after_return_1s"] = later.mode
        record["phase_1s"] = flight.phase
        if hand_back:
            send_to_vehicle(sitl, mode_command(sitl, "OFFBOARD"))
            await until(lambda: flight.phase == "control", what="control resumed")
            record["resumed_t"] = sitl.state().t_s
    return scenario


def _assert_vehicle_held_once_during_the_cut(sitl, rec: dict, cut_s: float) -> None:
    """PX4's offboard-loss failsafe (COM_OF_LOSS_T = 1 s after the last setpoint) took HOLD once, inside the cut.

    The vehicle logs its failsafe at the control step (10 ms) it takes it, so the bound is exact to one step.
    """
    sitl.wait_until(lambda st: st.t_s > rec["cut_t"] + cut_s, 10.0)
    [(t_hold, mode)] = sitl.call(lambda s: list(s.vehicle.failsafe_log))
    assert mode == "HOLD" and rec["cut_t"] < t_hold < rec["cut_t"] + cut_s
    assert 1.0 < t_hold - rec["last_setpoint_t"] <= 1.0 + 0.01 + 1e-9, (t_hold, rec["last_setpoint_t"])


#: wall s the app's event loop can stall when the in-process SITL thread and other load share the cores
#: (seen: 0.125 s with one of the two cores taken by another process, 0.3 s beside five other test runs)
STALL_S = 0.5


def _late_s(rec: dict, period_s: float) -> float:
    """How late (app-clock s) a check at every tick can come: a tick, two periods of wall time without positions
    (vehicle-clock loop), after the longest stall of the loop measured over the cut, at the clock's speed."""
    return (rec["stall_s"] + 2.0 * period_s / rec["clock_speed"]) * rec["clock_speed"] + 1e-3


def _assert_app_failsafes(rec: dict, age_s: float, zero_s: float, cut_s: float, period_s: float) -> None:
    """The app: zero velocity once its last position is older than ``age_s``, its failsafe ``zero_s`` later.

    Instants on the app's clock (the vehicle's, extrapolated through the cut). The app checks at every tick,
    so each instant comes at most a tick after the loop's longest stall late (:func:`_late_s`; the stall is
    measured, not assumed, so the bound holds on a loaded machine), and never early.
    """
    late_s = _late_s(rec, period_s)
    assert rec["last_position_t"] <= rec["cut_boot"] + 1e-3, rec    # time_boot_ms rounds down to the ms
    waited = rec["app_stale_t"] - rec["last_position_t"]
    assert age_s < waited <= age_s + late_s, waited
    assert zero_s <= rec["app_trip_t"] - rec["app_stale_t"] <= zero_s + late_s, rec
    assert rec["app_trip_t"] < rec["cut_boot"] + cut_s, rec         # both while the link was still cut


@pytest.mark.timing
def test_link_cut_2s_engages_both_failsafes_and_control_resumes_only_when_the_mode_is_handed_back(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", speed=SPEED, rules=NO_PREARM)
    rec: dict = {}
    result, flight, _ = fly(sitl, ["mission.points=[{x_m=0.3, y_m=0.2, alt_m=1.0, hold_s=7.0}]",
                                   "failsafe.resume_on_mode_return=true", "failsafe.mode_return_wait_s=30"],
                            _cut_scenario(sitl, 2.0, rec, hand_back=True))
    _assert_app_failsafes(rec, flight.cfg.failsafe.position_max_age_s, flight.cfg.failsafe.stale_zero_s, 2.0,
                          flight.period_s)
    assert "stale_position" in result.summary["failsafes"]
    _assert_vehicle_held_once_during_the_cut(sitl, rec, 2.0)
    # link back: the app waits in HOLD, streaming nothing that moves the vehicle, until OFFBOARD is handed back
    mode, phase = rec["after_return"]
    assert mode == "HOLD" and phase in ("hold", "wait_mode") and rec["phase_1s"] == "wait_mode"
    assert rec["after_return_1s"] == "HOLD"
    assert result.exit_code == 0 and result.landed, result.exit_reason
    assert rec["resumed_t"] > rec["cut_t"] + 3.0


@pytest.mark.timing
def test_link_cut_2s_without_resume_leaves_the_vehicle_holding_and_exits(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", speed=SPEED, rules=NO_PREARM)
    rec: dict = {}
    result, flight, _ = fly(sitl, ["mission.points=[{x_m=0.3, y_m=0.2, alt_m=1.0, hold_s=6.0}]"],
                            _cut_scenario(sitl, 2.0, rec, hand_back=False))
    assert result.exit_code == 1 and result.failsafe == "stale_position"
    _assert_app_failsafes(rec, flight.cfg.failsafe.position_max_age_s, flight.cfg.failsafe.stale_zero_s, 2.0,
                          flight.period_s)
    _assert_vehicle_held_once_during_the_cut(sitl, rec, 2.0)
    st = sitl.state()
    assert st.mode == "HOLD" and st.armed and st.alt_m > 0.3       # left hovering in HOLD, not commanded
    last_setpoint_t = sitl.call(lambda s: s.t_s - s.vehicle.last_setpoint_age_s(s.t_s))
    assert last_setpoint_t <= rec["cut_t"]                          # not one setpoint after the link came back
    assert st.t_s > rec["cut_t"] + 2.0


@pytest.mark.timing
def test_app_sends_zero_velocity_within_its_configured_position_age_of_a_cut(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", speed=1.0, rules=NO_PREARM)
    rec: dict = {}

    async def scenario(flight: Flight) -> None:
        await until_mission_time(flight, 1.0)
        lag = LoopLag()
        lag.start()

        def cut(s) -> float:
            s.rx_faults.cut(s.t_s, 1.0)
            s.tx_faults.cut(s.t_s, 1.0)
            return s.vehicle.boot_time_s(s.t_s)
        rec["cut_boot"] = await asyncio.to_thread(sitl.call, cut)
        await until(lambda: flight.log.samples[-1].phase == "stale", what="zero-velocity setpoints")
        assert flight.vehicle.position is not None and flight.pipeline.stale_since_s is not None
        rec["last_position_t"], rec["stale_since"] = flight.vehicle.position.t_s, flight.pipeline.stale_since_s
        rec["stall_s"], rec["clock_speed"] = lag.stop(), flight.vehicle.clock.speed

    _, flight, _ = fly(sitl, ["mission.points=[{x_m=0.0, y_m=0.0, alt_m=0.8, hold_s=2.5}]",
                              "failsafe.stale_zero_s=2.0"], scenario)
    age = flight.cfg.failsafe.position_max_age_s
    assert rec["last_position_t"] <= rec["cut_boot"] + 1e-3, rec    # time_boot_ms rounds down to the ms
    waited = rec["stale_since"] - rec["last_position_t"]
    assert age < waited <= age + _late_s(rec, flight.period_s), (waited, rec)      # see _assert_app_failsafes


def _reboot(sitl, flight: Flight, rec: dict) -> None:
    """Reboot the vehicle; ``rec`` gets, in the SITL's thread before the reboot is heard, its sim time, its counters
    and the mission time then (the app's mission clock started at ``flight.pipeline.t0_s`` on the old boot's clock)."""
    t0 = flight.pipeline.t0_s

    def reboot(s) -> None:
        rec["restart_mission_t"] = s.vehicle.boot_time_s(s.t_s) - t0
        s.reboot()
        rec["restart_t"], rec["at_restart"] = s.t_s, dict(s.counters)
    return asyncio.to_thread(sitl.call, reboot)


def _restart_scenario(sitl, rec: dict):
    async def scenario(flight: Flight) -> None:
        await until_mission_time(flight, 1.5)
        await _reboot(sitl, flight, rec)
    return scenario


RESTART_FLIGHT = ["mission.points=[{x_m=0.3, y_m=0.2, alt_m=1.0, hold_s=4.0}]", "failsafe.restart_wait_s=3.0"]


@pytest.mark.timing
def test_vehicle_restart_mid_flight_with_exit_stops_commanding_at_once(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", speed=SPEED, rules=NO_PREARM)
    rec: dict = {}
    result, flight, _ = fly(sitl, RESTART_FLIGHT + ['failsafe.on_vehicle_restart="exit"'],
                            _restart_scenario(sitl, rec))
    after = sitl.counters
    assert result.failsafe == "vehicle_restart" and result.exit_code == 1, result.summary.get("failsafes")
    assert result.summary["counters"]["vehicle_restarts"] == 1
    accepted_after = after.get("setpoints_accepted", 0) - rec["at_restart"].get("setpoints_accepted", 0)
    # at most what was already on the wire or queued in the SITL's socket when it rebooted: 0.1 s of the app's
    # stream, plus what queued there while the SITL's thread stalled (STALL_S wall: STALL_S * SPEED sim s of it)
    assert accepted_after <= (0.1 + STALL_S * SPEED) * flight.cfg.loop.rate_hz, accepted_after
    assert not sitl.state().armed                                # nobody re-armed the rebooted vehicle


@pytest.mark.timing
def test_vehicle_restart_with_wait_leaves_it_alone_and_exits_when_nobody_hands_it_back(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", speed=SPEED, rules=NO_PREARM)
    rec: dict = {}
    result, _, _ = fly(sitl, RESTART_FLIGHT + ['failsafe.on_vehicle_restart="wait"'], _restart_scenario(sitl, rec))
    st = sitl.state()
    assert result.failsafe == "vehicle_restart" and result.exit_code == 1, result.summary.get("failsafes")
    # it waited restart_wait_s on its clock, which extrapolates through stalls the SITL then drops: at most
    # a stalled loop ahead of the sim's
    assert st.t_s - rec["restart_t"] >= 3.0 - STALL_S * SPEED
    # only zero-velocity setpoints went out, which PX4 ignores outside OFFBOARD: the vehicle lies where it fell
    assert not st.armed and st.mode == "HOLD" and st.landed
    assert all(smp.u == (0.0, 0.0, 0.0) for smp in result.samples if smp.phase not in ("takeoff", "control"))


@pytest.mark.timing
def test_vehicle_restart_with_wait_resumes_the_mission_once_the_pilot_arms_and_hands_offboard_back(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", speed=SPEED, rules={**NO_PREARM, "takeoff_alt_m": 1.0})
    rec: dict = {}

    async def scenario(flight: Flight) -> None:
        await until_mission_time(flight, 1.5)
        await _reboot(sitl, flight, rec)
        # the rebooted autopilot (disarmed, HOLD) lets the vehicle fall; the app must not touch it
        down = await asyncio.to_thread(sitl.wait_until, lambda st: st.landed, 10.0)
        idle = await asyncio.to_thread(sitl.wait_until, lambda st: st.t_s > down.t_s + 0.5, 10.0)
        rec["before_pilot"] = (idle.mode, idle.armed, flight.phase)
        send_to_vehicle(sitl, mode_command(sitl, "TAKEOFF"), arm_command())     # the pilot takes off again
        up = await asyncio.to_thread(sitl.wait_until, lambda st: st.alt_m > 0.7 and st.mode != "TAKEOFF", 20.0)
        rec["pilot_alt_m"] = up.alt_m
        send_to_vehicle(sitl, mode_command(sitl, "OFFBOARD"))                   # and hands it back
        await until(lambda: flight.phase == "control", what="control resumed")
        rec["resumed_t"] = (await asyncio.to_thread(sitl.state)).t_s

    result, _, _ = fly(sitl, RESTART_FLIGHT + ['failsafe.on_vehicle_restart="wait"', "failsafe.restart_wait_s=30"],
                       scenario)
    assert rec["before_pilot"] == ("HOLD", False, "wait_mode"), rec
    assert result.exit_code == 0 and result.landed and result.summary["failsafes"] == ["vehicle_restart"]
    control = [smp for smp in result.samples if smp.phase == "control"]
    gap = max(range(1, len(control)), key=lambda i: control[i].wall_s - control[i - 1].wall_s)   # the outage
    stopped, resumed, final = control[gap - 1].t_s, control[gap].t_s, control[-1]
    # mission time resumed where the reboot stopped it (1.5 s, or later by the thread hop to the SITL on a loaded
    # machine: the last step is on a position sent before the reboot) and the rest of the hold was flown
    assert 1.45 <= stopped <= rec["restart_mission_t"] + 0.01, (stopped, rec)
    assert stopped <= resumed <= stopped + 0.05 and final.t_s >= 3.9, (stopped, resumed)
    assert math.dist(final.pos, final.ref) < 0.3, (final.pos, final.ref)


def test_a_late_packet_is_counted_as_reordered_not_as_lost():
    c = LinkCounters()
    tracker = SequenceTracker()
    for seq in (10, 11, 13, 12, 14, 16, 17):       # 12 arrives late, 15 never arrives
        tracker.observe(seq, c)
    assert (c.lost, c.reordered, c.duplicates) == (1, 1, 0)
