"""The SITL handle and the pytest fixture: state, lockstep, speed-up, restart, config loading."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from sim_bridge.sitl.config import SitlConfig, config_from_mapping, load_sitl_config
from sim_bridge.sitl.pytest_plugin import MavlinkClient
from sim_bridge.sitl.server import steps_due
from sim_bridge.world.environment import load_environment


def test_fixture_vehicles_run_side_by_side_on_their_own_ports(sitl_vehicle) -> None:
    a = sitl_vehicle(lockstep=True)
    b = sitl_vehicle(lockstep=True, autopilot="ardupilot")
    assert a.url != b.url and a.ports != b.ports
    a.advance(1.0)
    assert a.state().t_s == pytest.approx(1.0)
    assert b.state().t_s == 0.0
    assert b.state().mode == "STABILIZE"


def test_lockstep_advances_only_when_stepped(sitl_vehicle) -> None:
    sitl = sitl_vehicle(lockstep=True)
    t0 = sitl.state().t_s
    time.sleep(0.05)
    assert sitl.state().t_s == t0
    assert sitl.step(7).t_s == pytest.approx(t0 + 0.07)


@pytest.mark.timing
def test_speed_scales_sim_time_against_wall_time(sitl_vehicle) -> None:
    w_start = time.monotonic()
    sitl = sitl_vehicle(speed=20.0)
    s0, w0 = sitl.state().t_s, time.monotonic()
    st = sitl.wait_until(lambda s: s.t_s >= s0 + 4.0, 10.0)
    w1 = time.monotonic()
    # never ahead of K x the wall time since it started (a sim behind its pace after a stall catches up, so from
    # a later reading it may gain faster than K x wall), and not far behind it (loose: the machine is shared)
    assert st.t_s <= 20.0 * (w1 - w_start) + 0.05
    assert st.t_s - s0 >= 0.3 * 20.0 * (w1 - w0)


def test_a_control_step_is_taken_when_its_end_has_come_not_half_a_step_early() -> None:
    # the scaled wall clock 1.5 steps on (a wake-up 1 ms late at 5x, 10 ms steps): one step, one position sent
    due = [steps_due(0.0, k * 0.01, 0.01) for k in (0.4, 0.6, 0.999, 1.0, 1.5, 1.6, 1.999, 2.0, 3.2)]
    assert due == [0, 0, 0, 1, 1, 1, 1, 2, 3]
    assert steps_due(10.0, 10.0 + 3 * 0.004, 0.004) == 3   # whole steps, float sums of dt included


def test_wait_until_times_out_with_the_last_state(sitl_vehicle) -> None:
    sitl = sitl_vehicle(lockstep=True)
    with pytest.raises(TimeoutError, match="last state"):
        sitl.wait_until(lambda s: s.armed, 0.5)
    assert sitl.state().t_s == pytest.approx(0.5, abs=0.03)


def test_restart_mid_flight_resets_the_autopilot_and_boot_clock(sitl_vehicle) -> None:
    sitl = sitl_vehicle(lockstep=True, rules={"prearm_delay_s": 0.0})
    c = MavlinkClient(sitl)
    try:
        c.command(400, 1)
        c.command(22, 0, 0, 0, float("nan"), 0, 0, float("nan"))
        sitl.wait_until(lambda s: s.mode == "HOLD", 10.0)
        t_before = sitl.state().t_s
        sitl.restart()
        st = sitl.state()
        assert st.boot_s == 0.0 and st.t_s == t_before
        assert not st.armed and st.mode == "HOLD"
        lp = c.wait("LOCAL_POSITION_NED", cond=lambda m: m.time_boot_ms < 1000)
        assert lp.time_boot_ms < 100
        st = sitl.wait_until(lambda s: s.landed, 10.0)    # motors stopped: it falls
        assert st.alt_m == 0.0
        assert sitl.counters["reboots"] == 1
    finally:
        c.close()


def test_step_needs_lockstep(sitl_vehicle) -> None:
    sitl = sitl_vehicle(speed=1.0)
    with pytest.raises(ValueError, match="lockstep"):
        sitl.step(1)


def test_counters_survive_stop(sitl_vehicle) -> None:
    sitl = sitl_vehicle(lockstep=True)
    sitl.advance(0.5)
    sitl.stop()
    assert sitl.counters["tx_messages"] > 50


def test_shipped_config_equals_the_defaults() -> None:
    assert load_sitl_config() == SitlConfig()
    assert load_sitl_config(autopilot="ardupilot").rules == SitlConfig(autopilot="ardupilot").rules


@pytest.mark.parametrize(("doc", "match"), [
    ({"sitl": {"speed": "fast"}}, "sitl.speed: expected a number"),
    ({"sitl": {"sped": 1.0}}, "sitl.sped: unknown key"),
    ({"streams": {"local_position_ned": 900.0}}, "streams.local_position_ned"),
    ({"faults": {"loss": 2.0}}, "faults.loss"),
    ({"px4": {"offboard_loss_timeout_s": -1.0}}, "offboard_loss_timeout_s"),
    ({"ardupilot": {"guid_timeout": 3.0}}, "ardupilot.guid_timeout: unknown key"),
    ({"px4": {"autopilot": "ardupilot", "boot_mode": "LOITER"}}, "px4.autopilot"),
    ({"sitl": {"signing_key": "abcd"}}, "signing key"),
    ({"sitl": {"remote_port": 0}}, "remote_port"),
    ({"wind": {}}, "wind: unknown key"),
])
def test_bad_config_values_raise_naming_the_key(doc: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        config_from_mapping(doc)


def test_environment_from_the_study_config_blows_on_the_vehicle(sitl_vehicle) -> None:
    env = load_environment(Path(__file__).parent.parent / "configs" / "environment.toml",
                           wind={"mean_ned_mps": [1.0, -0.5, 0.0]})
    sitl = sitl_vehicle(lockstep=True, env=env, seed=4)
    assert sitl.environment.wind.mean_ned_mps == (1.0, -0.5, 0.0)
    assert sitl.step(1).wind_ned_mps == pytest.approx((1.0, -0.5, 0.0))


def test_gcs_link_streams_and_answers_on_its_own_ports(sitl_vehicle) -> None:
    sitl = sitl_vehicle(lockstep=True, gcs=True)
    assert len(sitl.ports) == 2
    offboard, gcs = MavlinkClient(sitl), MavlinkClient(sitl, gcs=True)
    try:
        assert gcs.wait("HEARTBEAT").autopilot == 12
        assert offboard.wait("HEARTBEAT").autopilot == 12
        assert gcs.command(21).result == 0
        assert sitl.state().mode == "LAND"
    finally:
        offboard.close()
        gcs.close()
