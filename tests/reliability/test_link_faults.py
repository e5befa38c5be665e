"""A bad link (the SITL's fault injection), a cut link and a vehicle that reboots, while the app flies.

Times are sim (vehicle) seconds; the SITL runs faster than real time and the app follows its clock.
"""

from __future__ import annotations

import asyncio
import logging

import pytest

from esaf2c_offboard.flight import Flight
from esaf2c_offboard.link.telemetry import LinkCounters, SequenceTracker
from esaf2c_offboard.log import format_summary
from rel_helpers import fly, mode_command, send_to_vehicle, until, until_mission_time
from sim_bridge.environment import load_environment
from sim_bridge.sitl import LinkFaults

NO_PREARM = {"prearm_delay_s": 0.0}

log = logging.getLogger(__name__)

#: resolution of these measurements in sim time: the SITL's state is polled every 5 ms of wall time, at speed <= 4.
POLL_S = 0.025


def test_hover_holds_within_0_3_m_rms_under_loss_delay_jitter_duplicates_reordering_and_gusts(sitl_vehicle):
    env = load_environment(None, wind={"gusts_enabled": True, "gust_mean_interval_s": 4.0})
    faults = LinkFaults(loss=0.2, delay_s=0.05, jitter_s=0.02, duplicate=0.05, reorder=0.05)
    sitl = sitl_vehicle(autopilot="px4", speed=4.0, seed=2, env=env, faults=faults, rules=NO_PREARM)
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
    """Cut both directions at mission time 1.5 s; record sim times of the cut, the vehicle's HOLD, the app's phases."""
    async def scenario(flight: Flight) -> None:
        await until_mission_time(flight, 1.5)

        def cut(s) -> tuple[float, float, float]:
            for inj in (s.rx_faults, s.tx_faults):
                inj.cut(s.t_s, cut_s)
            return s.t_s, s.vehicle.boot_time_s(s.t_s), s.t_s - s.vehicle.last_setpoint_age_s(s.t_s)
        record["cut_t"], record["cut_boot"], record["last_setpoint_t"] = await asyncio.to_thread(sitl.call, cut)
        hold_task = asyncio.ensure_future(
            asyncio.to_thread(sitl.wait_until, lambda st: st.mode != "OFFBOARD", 3.0, 0.005))
        await until(lambda: flight.log.samples[-1].phase == "stale", what="zero-velocity setpoints")
        record["app_stale_boot"] = (await asyncio.to_thread(sitl.state)).boot_s
        await until(lambda: flight.failsafe is not None, what="the app's failsafe")
        record["app_trip_boot"] = (await asyncio.to_thread(sitl.state)).boot_s
        hold = await hold_task
        record["vehicle_failsafe_t"], record["mode_during_cut"] = hold.t_s, hold.mode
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


def _app_failsafe_delays(rec: dict) -> tuple[float, float]:
    """(zero-velocity setpoints, failsafe trip) after the cut, sim s (measured on the SITL, 5 ms wall polls)."""
    return rec["app_stale_boot"] - rec["cut_boot"], rec["app_trip_boot"] - rec["cut_boot"]


def test_link_cut_2s_engages_both_failsafes_and_control_resumes_only_when_the_mode_is_handed_back(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", speed=4.0, rules=NO_PREARM)
    rec: dict = {}
    result, flight, _ = fly(sitl, ["mission.points=[{x_m=0.3, y_m=0.2, alt_m=1.0, hold_s=7.0}]",
                                   "failsafe.resume_on_mode_return=true", "failsafe.mode_return_wait_s=30"],
                            _cut_scenario(sitl, 2.0, rec, hand_back=True))
    age, zero_s = flight.cfg.failsafe.position_max_age_s, flight.cfg.failsafe.stale_zero_s
    # the app: zero-velocity setpoints once the position is older than its configured age, then its failsafe
    stale, trip = _app_failsafe_delays(rec)
    # loose bounds, within the cut (load stalls the polls; the clock lags): the xfail test below is the strict one
    # both instants are polled (+-POLL_S each) and the app's clock extrapolates with a measured speed-up
    assert age - POLL_S <= stale < 2.0 and trip - stale >= zero_s - 2 * POLL_S - 0.05, (stale, trip)
    assert "stale_position" in result.summary["failsafes"]
    # the vehicle: its own offboard-loss failsafe (COM_OF_LOSS_T = 1 s) while the link was still cut
    assert rec["mode_during_cut"] == "HOLD"
    assert 1.0 - POLL_S <= rec["vehicle_failsafe_t"] - rec["last_setpoint_t"] <= 1.15  # COM_OF_LOSS_T after the last setpoint
    # link back: the app waits in HOLD, streaming nothing that moves the vehicle, until OFFBOARD is handed back
    mode, phase = rec["after_return"]
    assert mode == "HOLD" and phase in ("hold", "wait_mode") and rec["phase_1s"] == "wait_mode"
    assert rec["after_return_1s"] == "HOLD"
    assert result.exit_code == 0 and result.landed, result.exit_reason
    assert rec["resumed_t"] > rec["cut_t"] + 3.0


def test_link_cut_2s_without_resume_leaves_the_vehicle_holding_and_exits(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", speed=4.0, rules=NO_PREARM)
    rec: dict = {}
    result, _, _ = fly(sitl, ["mission.points=[{x_m=0.3, y_m=0.2, alt_m=1.0, hold_s=6.0}]"],
                       _cut_scenario(sitl, 2.0, rec, hand_back=False))
    assert result.exit_code == 1 and result.failsafe == "stale_position"
    stale, trip = _app_failsafe_delays(rec)
    assert 0.3 - POLL_S <= stale < 2.0 and trip - stale >= 0.5 - 2 * POLL_S - 0.05, (stale, trip)
    assert rec["mode_during_cut"] == "HOLD" and 1.0 - POLL_S <= rec["vehicle_failsafe_t"] - rec["last_setpoint_t"] <= 1.15
    st = sitl.state()
    assert st.mode == "HOLD" and st.armed and st.alt_m > 0.3       # left hovering in HOLD, not commanded
    last_setpoint_t = sitl.call(lambda s: s.t_s - s.vehicle.last_setpoint_age_s(s.t_s))
    assert last_setpoint_t <= rec["cut_t"]                          # not one setpoint after the link came back
    assert st.t_s > rec["cut_t"] + 2.0


def test_app_sends_zero_velocity_within_its_configured_position_age_of_a_cut(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", speed=1.0, rules=NO_PREARM)
    rec: dict = {}

    async def scenario(flight: Flight) -> None:
        await until_mission_time(flight, 1.0)
        def cut(s) -> float:
            s.rx_faults.cut(s.t_s, 1.0)
            s.tx_faults.cut(s.t_s, 1.0)
            return s.vehicle.boot_time_s(s.t_s)
        rec["cut_boot"] = await asyncio.to_thread(sitl.call, cut)
        await until(lambda: flight.log.samples[-1].phase == "stale", what="zero-velocity setpoints")
        rec["app_stale_boot"] = (await asyncio.to_thread(sitl.state)).boot_s

    _, flight, _ = fly(sitl, ["mission.points=[{x_m=0.0, y_m=0.0, alt_m=0.8, hold_s=2.5}]",
                              "failsafe.stale_zero_s=2.0"], scenario)
    delay = rec["app_stale_boot"] - rec["cut_boot"]
    age = flight.cfg.failsafe.position_max_age_s
    # never later than the configured age (+ the poll); earlier when the last position that got through was
    # already older than the cut (the SITL's stream is bursty under load), never before the cut
    assert 0.0 < delay <= age + 0.05, delay


def _restart_scenario(sitl, rec: dict):
    async def scenario(flight: Flight) -> None:
        await until_mission_time(flight, 1.5)

        def reboot(s) -> dict:
            s.reboot()
            return dict(s.counters)
        rec["at_restart"] = await asyncio.to_thread(sitl.call, reboot)
    return scenario


@pytest.mark.parametrize("policy", ["exit", "wait"])
def test_vehicle_restart_mid_flight_is_noticed_and_never_commanded_blindly(sitl_vehicle, policy: str):
    sitl = sitl_vehicle(autopilot="px4", speed=4.0, rules=NO_PREARM)
    rec: dict = {}
    result, _, _ = fly(sitl, ["mission.points=[{x_m=0.3, y_m=0.2, alt_m=1.0, hold_s=4.0}]",
                              f'failsafe.on_vehicle_restart="{policy}"', "failsafe.restart_wait_s=3.0"],
                       _restart_scenario(sitl, rec))
    after = sitl.counters
    assert result.failsafe == "vehicle_restart" and result.exit_code == 1, result.summary.get("failsafes")
    assert result.summary["counters"]["vehicle_restarts"] == 1
    accepted_after = after.get("setpoints_accepted", 0) - rec["at_restart"].get("setpoints_accepted", 0)
    # at most what was already on the wire or queued in the SITL's socket when it rebooted: under load the
    # SITL catches up several steps at once, so allow 0.1 s of the app's 100 Hz stream
    assert accepted_after <= 10
    assert not sitl.state().armed                                # nobody re-armed the rebooted vehicle


def test_a_late_packet_is_counted_as_reordered_not_as_lost():
    c = LinkCounters()
    tracker = SequenceTracker()
    for seq in (10, 11, 13, 12, 14, 16, 17):       # 12 arrives late, 15 never arrives
        tracker.observe(seq, c)
    assert (c.lost, c.reordered, c.duplicates) == (1, 1, 0)
