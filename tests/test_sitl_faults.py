"""Link fault injection: seeded loss, delay, duplication and reordering, counted, in both directions."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_bridge.sitl.faults import FaultInjector, LinkFaults
from sim_bridge.sitl.pytest_plugin import MavlinkClient

LAND = 21


def raw_datagrams(c: MavlinkClient) -> list[bytes]:
    out = []
    c.sock.settimeout(0.0)
    while True:
        try:
            out.append(c.sock.recv(65535))
        except (BlockingIOError, TimeoutError):
            return out


@settings(max_examples=40, deadline=None)
@given(st.floats(0.0, 1.0), st.floats(0.0, 1.0), st.integers(0, 2**31))
def test_fault_plan_is_seeded_and_every_datagram_is_accounted(loss: float, dup: float, seed: int) -> None:
    faults = LinkFaults(loss=loss, duplicate=dup, delay_s=0.01, jitter_s=0.02)
    a, b = FaultInjector(faults, seed), FaultInjector(faults, seed)
    plans = [a.plan(i * 0.01) for i in range(200)]
    assert plans == [b.plan(i * 0.01) for i in range(200)]
    copies = sum(len(p) for p in plans)
    assert a.counters["passed"] + a.counters["dropped"] == 200
    assert copies == a.counters["passed"] + a.counters["duplicated"]
    assert all(0.01 <= r - i * 0.01 <= 0.03 + 1e-12 for i, p in enumerate(plans) for r in p)


def test_loss_fraction_matches_the_probability() -> None:
    inj = FaultInjector(LinkFaults(loss=0.3), seed=7)
    dropped = sum(not inj.plan(0.0) for _ in range(10000))
    assert dropped == inj.counters["dropped"]
    assert 0.28 < dropped / 10000 < 0.32


def test_bad_fault_values_raise_naming_the_field() -> None:
    with pytest.raises(ValueError, match="loss"):
        LinkFaults(loss=1.5)
    with pytest.raises(ValueError, match="delay_s"):
        LinkFaults(delay_s=float("nan"))
    with pytest.raises(ValueError, match="cut duration"):
        FaultInjector(LinkFaults(), 0).cut(0.0, -1.0)


def test_outgoing_loss_drops_what_the_counters_say(sitl_vehicle) -> None:
    sitl = sitl_vehicle(lockstep=True, seed=3, faults=LinkFaults(loss=0.5))
    c = MavlinkClient(sitl)
    try:
        got = 0
        for _ in range(10):
            sitl.advance(0.2)
            got += len(raw_datagrams(c))
        n = sitl.counters
        assert got == n["faults_tx_passed"]
        assert n["faults_tx_passed"] + n["faults_tx_dropped"] == n["tx_messages"]
        assert 0.4 < n["faults_tx_dropped"] / n["tx_messages"] < 0.6
    finally:
        c.close()


def test_duplication_sends_every_frame_twice(sitl_vehicle) -> None:
    sitl = sitl_vehicle(lockstep=True, faults=LinkFaults(duplicate=1.0))
    c = MavlinkClient(sitl)
    try:
        sitl.advance(0.1)
        frames = raw_datagrams(c)
        assert len(frames) == 2 * sitl.counters["tx_messages"]
        assert frames[0] == frames[1]
    finally:
        c.close()


def test_delay_holds_datagrams_for_sim_time(sitl_vehicle) -> None:
    sitl = sitl_vehicle(lockstep=True, faults=LinkFaults(delay_s=0.2))
    c = MavlinkClient(sitl)
    try:
        c.mav.command_long_send(1, 1, LAND, 0, 0, 0, 0, 0, 0, 0, 0)
        sitl.step(1)
        assert sitl.state().mode == "HOLD"                  # the command is still on the wire
        sitl.step(20)
        assert sitl.state().mode == "LAND"
        t_cmd = sitl.state().t_s
        ack = None
        while ack is None and sitl.state().t_s < t_cmd + 0.5:
            ack = next((m for m in c.recv() if m.get_type() == "COMMAND_ACK"), None)
            sitl.step(1)
        assert ack is not None and sitl.state().t_s >= t_cmd + 0.19
        assert sitl.counters["faults_rx_delayed"] == 1
    finally:
        c.close()


def test_reordering_delivers_out_of_sequence(sitl_vehicle) -> None:
    sitl = sitl_vehicle(lockstep=True, seed=1, faults=LinkFaults(reorder=0.3, reorder_delay_s=0.05))
    c = MavlinkClient(sitl)
    try:
        sitl.advance(1.0)
        seqs = [d[4] for d in raw_datagrams(c)]
        late = sum(1 for a, b in zip(seqs, seqs[1:]) if (b - a) % 256 > 128)
        assert late > 5
        assert sitl.counters["faults_tx_reordered"] > 5
    finally:
        c.close()


def test_faults_set_and_cleared_at_run_time(sitl_vehicle) -> None:
    sitl = sitl_vehicle(lockstep=True)
    c = MavlinkClient(sitl)
    try:
        sitl.faults.set("tx", loss=1.0)
        assert sitl.faults.get("tx").loss == 1.0 and sitl.faults.get("rx").loss == 0.0
        sitl.advance(0.5)
        assert raw_datagrams(c) == []
        sitl.faults.clear()
        sitl.advance(0.1)
        assert len(raw_datagrams(c)) > 5
        with pytest.raises(ValueError, match="unknown fault"):
            sitl.faults.set(los=0.1)
    finally:
        c.close()


def test_a_position_reset_offsets_the_reported_position_for_good_and_counts_in_odometry(sitl_vehicle) -> None:
    from sim_bridge.sitl.config import StreamRates

    sitl = sitl_vehicle(lockstep=True, streams=StreamRates(odometry=50.0))
    c = MavlinkClient(sitl)
    try:
        sitl.advance(0.2)
        before = c.wait("LOCAL_POSITION_NED")
        assert c.wait("ODOMETRY").reset_counter == 0
        sitl.reset_position((2.0, -1.0, 0.5))
        c.recv()
        for _ in range(3):                                     # it stays offset
            sitl.advance(0.1)
            lpn, odo = c.wait("LOCAL_POSITION_NED"), c.wait("ODOMETRY")
            truth = sitl.state().pos_ned_m
            assert (lpn.x - truth[0], lpn.y - truth[1], lpn.z - truth[2]) == pytest.approx((2.0, -1.0, 0.5), abs=1e-3)
            assert (odo.x, odo.y, odo.z) == pytest.approx((lpn.x, lpn.y, lpn.z), abs=0.05)
            assert odo.reset_counter == 1 and odo.frame_id == 1   # MAV_FRAME_LOCAL_NED
        assert lpn.time_boot_ms > before.time_boot_ms and sitl.counters["position_resets"] == 1
    finally:
        c.close()
