"""Fuzz: random and mutated datagrams at the SITL and at the app while they fly, and at their parsers.

The UDP runs send 20 000 datagrams each (1 000 000 with ``ESAF2C_RUNSLOW=1`` / ``--runslow``),
generated from a seeded numpy corpus mutator, in bursts small enough for the receive buffer so
that every datagram reaches the parser. 20 000 are some 2 800 of each of the seven kinds, each
hostile frame 60 times or more: what 100 000 showed (every datagram read and counted, the flight
kept) they show too, in a fifth of the time. The hypothesis tests drive the parsing entry points
directly (``Sitl.on_datagram``, the link's per-datagram parser) for the shrinking power.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from esaf2c_offboard.link.mavlink import MavlinkLink
from rel_helpers import (
    ARM,
    SET_MODE,
    VEL_ONLY,
    Blaster,
    Encoder,
    FuzzGenerator,
    command_corpus,
    hostile_telemetry_frames,
    hostile_value_frames,
    slow_enabled,
    udp_socket_queue,
    vehicle_corpus,
)
from sim_bridge.sitl.endpoint import Endpoint
from sim_bridge.sitl.pytest_plugin import MavlinkClient, make_sitl_config
from sim_bridge.sitl.server import Sitl

SITL_DROPS = ("rx_bad_crc", "rx_bad_frame", "rx_truncated", "rx_unknown_id")
BURST = 150
#: wall s a wait on an event (datagrams read, a reply) may take on a loaded machine before the test fails
SAFETY_S = 30.0
APP_BURST = 50

log = logging.getLogger(__name__)


@pytest.fixture
def n_datagrams(request: pytest.FixtureRequest) -> int:
    return 1_000_000 if slow_enabled(request.config) else 20_000


def _sitl_accounted(c: dict[str, int]) -> int:
    return sum(c.get(k, 0) for k in (*SITL_DROPS, "rx_messages"))


# ------------------------------------------------------------------ the SITL over UDP
def test_sitl_keeps_flying_through_hostile_datagrams_and_counts_them(sitl_vehicle, n_datagrams: int) -> None:
    sitl = sitl_vehicle(lockstep=True, seed=5, rules={"prearm_delay_s": 0.0})
    c = MavlinkClient(sitl)
    blaster = Blaster(sitl.vehicle_address)
    gen = FuzzGenerator(command_corpus(), hostile_value_frames(), seed=11)
    try:
        def good_setpoint() -> None:
            st_ = sitl.state()
            vz = max(-0.8, min(0.8, 1.5 * (-1.0 - st_.pos_ned_m[2])))
            vx, vy = (max(-0.5, min(0.5, -1.5 * p)) for p in st_.pos_ned_m[:2])
            c.mav.set_position_target_local_ned_send(0, 1, 1, 1, VEL_ONLY, 0, 0, 0, vx, vy, vz, 0, 0, 0, 0, 0)

        good_setpoint()
        sitl.step(1)
        assert c.command(SET_MODE, 1, 6, 0).result == 0
        assert c.command(ARM, 1).result == 0
        for _ in range(300):                                       # climb to 1 m
            good_setpoint()
            sitl.step(1)
        c.recv()
        before = sitl.counters
        rules_before = sitl.call(lambda s: s.rules)
        sent_good = 0
        max_speed = 0.0
        t0 = time.monotonic()
        while blaster.sent < n_datagrams:
            blaster.send(gen.batch(min(BURST, n_datagrams - blaster.sent)))
            # the burst is read before the next is sent (the receive buffer never overflows); the bound is a
            # safety net for a stalled thread, not the decision
            expected = before["rx_datagrams"] + blaster.sent + sent_good
            read_by = time.monotonic() + SAFETY_S
            while sitl.counters["rx_datagrams"] < expected:
                assert time.monotonic() < read_by, f"the SITL read {sitl.counters['rx_datagrams']} of {expected}"
                time.sleep(0.0005)
            # the next valid datagram after a burst is understood: it answers with our unique ts1
            marker = 10_000 + blaster.sent
            c.mav.timesync_send(0, marker)
            good_setpoint()
            sent_good += 2
            sitl.step(2)
            reply = c.wait("TIMESYNC", timeout_s=SAFETY_S, cond=lambda m, marker=marker: m.ts1 == marker)
            assert reply.tc1 > 0
            st_ = sitl.state()
            assert all(math.isfinite(v) for v in (*st_.pos_ned_m, *st_.vel_ned_mps))
            max_speed = max(max_speed, max(abs(v) for v in st_.vel_ned_mps))
            assert st_.mode == "OFFBOARD" and st_.armed, st_
        wall = time.monotonic() - t0
        after = sitl.counters
        st_ = sitl.state()
    finally:
        blaster.close()
        c.close()
    delta = {k: after.get(k, 0) - before.get(k, 0) for k in after}
    junk = sum(gen.kinds[k] for k in ("random", "truncated", "mutated", "bad_length", "unknown_id"))
    assert delta["rx_datagrams"] == blaster.sent + sent_good          # nothing lost on the way in
    assert sum(delta.get(k, 0) for k in SITL_DROPS) >= 0.99 * junk      # what it dropped, it counted
    assert delta.get("setpoints_rejected_nonfinite", 0) >= 0.9 * gen.kinds["hostile"] * 9 / len(gen.hostile)
    assert delta.get("setpoints_clamped", 0) >= 0.9 * gen.kinds["hostile"] * 6 / len(gen.hostile)
    assert delta.get("ack_denied", 0) > 0 and delta.get("rx_bad_values", 0) > 0
    assert sitl.call(lambda s: s.rules) == rules_before                 # no absurd PARAM_SET got through
    assert st_.alt_m == pytest.approx(1.0, abs=0.35) and st_.mode == "OFFBOARD"
    assert max_speed <= sitl.call(lambda s: s.rules.vel_max_xy_mps) + 0.5
    log.info("SITL fuzz: %d datagrams in %.1f s; kinds %s; counted %s", blaster.sent, wall, gen.kinds,
             {k: delta.get(k, 0) for k in (*SITL_DROPS, "rx_messages", "setpoints_rejected_nonfinite",
                                           "setpoints_clamped", "ack_denied")})


# ------------------------------------------------------------------ the app over UDP
@pytest.mark.timing
def test_app_keeps_flying_through_hostile_datagrams_and_counts_them(sitl_vehicle, tmp_path: Path,
                                                                    n_datagrams: int) -> None:
    """The app hovers (in its own process) while the datagrams arrive, then lands on SIGTERM.

    Real time, bursts of ``APP_BURST``: the SITL's own stream (some 130 datagrams a second, 1 kB each in the
    kernel's accounting) then fills what the receive buffer holds beyond a burst only when the app stalls for
    a second; at 4x a loaded machine's 0.3 s stalls overflowed it.
    """
    sitl = sitl_vehicle(autopilot="px4", speed=1.0, seed=3, rules={"prearm_delay_s": 0.0})
    summary = tmp_path / "summary.json"
    cmd = [sys.executable, "-m", "esaf2c_offboard", "--url", sitl.url, "--summary-json", str(summary),
           "--set", f'log.dir="{tmp_path}"', "--set", "link.connect_timeout_s=10.0",
           "--set", "mission.points=[{x_m=0.3, y_m=0.2, alt_m=1.0, hold_s=600.0}]"]
    app_port = sitl.config.remote_port
    # foreign-system frames, mutated; plus valid-CRC NaN/inf positions with the vehicle's own id (from another port:
    # the app's address lock drops them before their values are looked at)
    gen = FuzzGenerator(vehicle_corpus(system=42), hostile_telemetry_frames(system=1), seed=12)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    blaster = Blaster(("127.0.0.1", app_port))
    try:
        sitl.wait_until(lambda s: s.armed and s.alt_m > 0.7, 60.0)
        t_start = sitl.state().t_s
        wall0 = time.monotonic()
        _, drops0 = udp_socket_queue(app_port)
        while blaster.sent < n_datagrams and proc.poll() is None:
            blaster.send(gen.batch(min(APP_BURST, n_datagrams - blaster.sent)))
            while udp_socket_queue(app_port)[0] > 32_000 and proc.poll() is None:   # let the app read
                time.sleep(0.002)
        kernel_drops = udp_socket_queue(app_port)[1] - drops0
        t_fuzz = sitl.state().t_s - t_start
        wall = time.monotonic() - wall0
        # one more second of hover, and at least 5 s of it: the settled figures skip log.settle_s (3 s) of it
        sitl.wait_until(lambda s: s.t_s > t_start + max(t_fuzz + 1.0, 5.0), 20.0)
        proc.send_signal(signal.SIGTERM)                                     # then land it
        _, err = proc.communicate(timeout=60)
    finally:
        blaster.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert blaster.sent == n_datagrams, err.decode()[-3000:]                 # all sent while it hovered
    data = json.loads(summary.read_text())
    c = data["counters"]
    assert data["failsafes"] == ["signal:SIGTERM"] and data["landed"] is True, data
    assert all(v < 0.15 for v in data["rmse_settled_m"].values()), data["rmse_settled_m"]
    junk = sum(gen.kinds[k] for k in ("random", "truncated", "mutated", "bad_length", "unknown_id"))
    assert kernel_drops == 0 and c["datagrams"] >= n_datagrams        # every fuzz datagram was read
    assert c["bad_crc"] + c["bad_data"] + c["unknown_msgid"] >= 0.95 * junk - gen.kinds["truncated"]
    assert c["foreign_address"] >= gen.kinds["glued"] + gen.kinds["hostile"]
    assert c["rejected_nonfinite"] == 0 and c["foreign_system"] == 0      # nothing from another port got further
    vc = sitl.counters
    assert vc.get("setpoints_rejected_nonfinite", 0) == 0 and vc.get("setpoints_clamped", 0) == 0
    rows = list(csv.DictReader(next(tmp_path.glob("flight-*.csv")).open()))
    u = [float(r[f"u_{a}"]) for r in rows for a in "xyz"]
    assert u and all(math.isfinite(v) for v in u)
    assert max(abs(float(r["u_x"])) for r in rows) <= 1.0 and max(abs(float(r["u_y"])) for r in rows) <= 1.0
    assert all(-1.0 <= float(r["u_z"]) <= 0.7 for r in rows)
    log.info("app fuzz: %d datagrams in %.1f s wall (%.1f s sim); kinds %s; app counters %s",
             blaster.sent, wall, t_fuzz, gen.kinds, c)


# ------------------------------------------------------------------ the parsers, directly
def _bare_sitl() -> tuple[Sitl, Endpoint]:
    sitl = Sitl(make_sitl_config(autopilot="px4", rules={"prearm_delay_s": 0.0}))
    return sitl, sitl.add_endpoint("offboard", ("127.0.0.1", 9))


_CMD_FRAMES = command_corpus()
_MUTATION = st.tuples(st.sampled_from(range(len(_CMD_FRAMES))),
                      st.lists(st.tuples(st.integers(0, 300), st.integers(0, 255)), min_size=1, max_size=4),
                      st.integers(1, 300))


def _mutate(frames: list[bytes], spec: tuple[int, list[tuple[int, int]], int]) -> bytes:
    i, edits, cut = spec
    b = bytearray(frames[i])
    for pos, val in edits:
        b[pos % len(b)] = val
    return bytes(b[:cut])


_GCS = Encoder(255, 190)
_SETPOINT = _GCS.frame(_GCS.mav.set_position_target_local_ned_encode(0, 1, 1, 1, VEL_ONLY, 0, 0, 0, 0.2, 0.0, 0.0,
                                                                    0, 0, 0, 0, 0))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(st.binary(min_size=1, max_size=300), _MUTATION.map(lambda s: _mutate(_CMD_FRAMES, s))),
                min_size=1, max_size=4))
def test_sitl_parser_counts_every_junk_datagram_and_understands_the_next_valid_one(junk: list[bytes]) -> None:
    sitl, ep = _bare_sitl()
    for data in junk:
        before = _sitl_accounted(sitl.counters)
        sitl.on_datagram(ep, data, ("127.0.0.1", 40000))
        assert _sitl_accounted(sitl.counters) > before, data           # dropped or parsed, never unseen
    accepted = sitl.counters["setpoints_accepted"]
    sitl.on_datagram(ep, _SETPOINT, ("127.0.0.1", 40000))
    assert sitl.counters["setpoints_accepted"] == accepted + 1


_VEHICLE = Encoder(1, 1)
_HEARTBEAT = _VEHICLE.frame(_VEHICLE.mav.heartbeat_encode(2, 12, 129, 6 << 16, 4))
_FOREIGN_FRAMES = vehicle_corpus(system=42)
_MUTATION_V = st.tuples(st.sampled_from(range(len(_FOREIGN_FRAMES))),
                        st.lists(st.tuples(st.integers(0, 300), st.integers(0, 255)), min_size=1, max_size=4),
                        st.integers(1, 300))
_APP_DROPS = ("bad_crc", "bad_data", "bad_signature", "unknown_msgid", "foreign_system", "foreign_address",
              "messages")


def _locked_link() -> MavlinkLink:
    link = MavlinkLink("udpin://127.0.0.1:0")
    link._on_datagram(_HEARTBEAT, ("127.0.0.1", 9))
    assert link.target_system == 1
    return link


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(st.binary(min_size=1, max_size=300),
                          _MUTATION_V.map(lambda s: _mutate(_FOREIGN_FRAMES, s)),
                          st.sampled_from(hostile_telemetry_frames(system=1))), min_size=1, max_size=4),
       st.integers(1000, 4_000_000))
def test_app_parser_understands_the_next_valid_position_after_any_junk(junk: list[bytes], t_ms: int) -> None:
    link = _locked_link()
    for dt_ms in (30, 20, 10):                                    # a track the link believes
        link._on_datagram(_VEHICLE.frame(_VEHICLE.mav.local_position_ned_encode(t_ms - dt_ms, 0.1, 0.2, -1.0,
                                                                                0.0, 0.0, 0.0)), ("127.0.0.1", 9))
    for data in junk:
        link._on_datagram(data, ("127.0.0.1", 9))
    good = _VEHICLE.frame(_VEHICLE.mav.local_position_ned_encode(t_ms, 0.1, 0.2, -1.0, 0.0, 0.0, 0.0))
    link._on_datagram(good, ("127.0.0.1", 9))
    assert link.state.position is not None and link.state.position.t_s == pytest.approx(t_ms / 1000.0)
    assert link.state.position.pos_ned_m == pytest.approx((0.1, 0.2, -1.0))


def test_app_parser_counts_a_truncated_datagram() -> None:
    link = _locked_link()
    frame = _VEHICLE.frame(_VEHICLE.mav.local_position_ned_encode(5000, 0.1, 0.2, -1.0, 0.0, 0.0, 0.0))
    for data in (frame[:12], b"\xfd" * 40):
        before = sum(getattr(link.state.counters, k) for k in _APP_DROPS)
        link._on_datagram(data, ("127.0.0.1", 9))
        assert sum(getattr(link.state.counters, k) for k in _APP_DROPS) > before, data


@pytest.mark.parametrize("value", [1e38, -1e38, math.inf, 61.0])
def test_absurd_param_set_is_refused_and_the_old_value_echoed(sitl_vehicle, value: float) -> None:
    sitl = sitl_vehicle(lockstep=True)
    c = MavlinkClient(sitl)
    try:
        c.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", value, 9)
        echo = c.wait("PARAM_VALUE", cond=lambda m: m.param_id == "COM_OF_LOSS_T")
    finally:
        c.close()
    assert echo.param_value == pytest.approx(1.0)
    assert sitl.call(lambda s: s.rules.offboard_loss_timeout_s) == 1.0
    assert sitl.counters["rx_bad_values"] == 1
