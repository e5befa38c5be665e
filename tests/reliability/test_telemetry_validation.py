"""Bad telemetry: other systems, jumps, timestamps going back; rejected and counted while the app flies."""

from __future__ import annotations

import asyncio
import math
import socket

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from esaf2c_offboard.flight import Flight
from esaf2c_offboard.link.telemetry import LinkCounters, Position, PositionValidator
from rel_helpers import Encoder, fly, until, until_mission_time

MISSION = "mission.points=[{x_m=0.3, y_m=0.2, alt_m=1.0, hold_s=4.0}]"


def test_app_locks_onto_its_target_and_rejects_other_systems_jumps_and_backward_timestamps(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", speed=4.0, rules={"prearm_delay_s": 0.0})
    stranger = Encoder(7, 1)                   # an autopilot heard before ours
    other = Encoder(2, 1)                      # a second vehicle on the same network
    spoof = Encoder(1, 1)                      # frames claiming to be our vehicle (unsigned link)
    app_addr = ("127.0.0.1", sitl.config.remote_port)
    sent = {"stranger": 0, "foreign": 0, "jump": 0, "backwards": 0}

    async def scenario(flight: Flight) -> None:
        await until(lambda: flight.link.local_port != 0, what="the app's socket")
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            i = 0
            while flight._t0 is None:
                s.sendto(stranger.frame(stranger.mav.heartbeat_encode(2, 12, 129, 6 << 24 | 4 << 16, 4)), app_addr)
                s.sendto(stranger.frame(stranger.mav.local_position_ned_encode(10 * i, 5.0, 5.0, -3.0, 0, 0, 0)),
                         app_addr)
                if flight.vehicle.autopilot is not None:
                    sent["stranger"] += 2
                i += 1
                await asyncio.sleep(0.005)
            await until_mission_time(flight, 1.0)
            for _ in range(30):
                p = flight.vehicle.position
                t_ms = int(p.t_s * 1000)
                x, y, z = p.pos_ned_m
                frames = {
                    "foreign": [other.frame(other.mav.local_position_ned_encode(t_ms + 5, x + 4.0, y, z, 0, 0, 0)),
                                other.frame(other.mav.heartbeat_encode(2, 12, 129, 6 << 24 | 4 << 16, 4))],
                    "jump": [spoof.frame(spoof.mav.local_position_ned_encode(t_ms + 200, x + 1.5, y, z, 0, 0, 0))],
                    "backwards": [spoof.frame(spoof.mav.local_position_ned_encode(t_ms - 300, x, y + 0.5, z,
                                                                                  0, 0, 0))],
                }
                for kind, fs in frames.items():
                    for f in fs:
                        s.sendto(f, app_addr)
                    sent[kind] += len(fs)
                await asyncio.sleep(0.02)

    result, flight, _ = fly(sitl, ["link.target_system=1", "failsafe.max_jump_m=1.0", MISSION], scenario)
    c = result.summary["counters"]
    assert result.exit_code == 0 and result.failsafe is None and result.landed, result.exit_reason
    assert flight.link.target_system == 1 and sent["stranger"] > 0
    assert c["foreign_system"] >= sent["foreign"] + sent["stranger"] - 2
    # every spoof is rejected; a "jump" stamped 200 ms ahead counts as "backwards" instead when a real sample
    # newer than that has already arrived (the app's view lags a loaded, sped-up SITL by that much at times)
    assert c["rejected_jump"] + c["rejected_backwards"] == sent["jump"] + sent["backwards"] == 60
    assert c["rejected_backwards"] >= sent["backwards"] == 30
    assert c["vehicle_restarts"] == 0
    assert all(abs(s.pos[0]) < 0.5 and abs(s.pos[1]) < 0.5 for s in result.samples)   # no spoofed sample flown on


_finite = st.floats(-50.0, 50.0, allow_nan=False)
_value = st.one_of(_finite, st.sampled_from([math.nan, math.inf, -math.inf, 1e30]))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3000), _value, _finite, _finite, _value), min_size=1, max_size=60),
       st.floats(0.1, 5.0))
def test_validator_accepts_only_finite_forward_and_bounded_positions_and_counts_the_rest(
        samples: list[tuple[int, float, float, float, float]], max_jump_m: float) -> None:
    v = PositionValidator(max_jump_m=max_jump_m)
    c = LinkCounters()
    last: Position | None = None
    verdicts = []
    for t_ms, x, y, z, vx in samples:
        p = Position(t_ms / 1000.0, (x, y, z), (vx, 0.0, 0.0))
        verdict = v.check(p, c)
        verdicts.append(verdict)
        if verdict == "ok":
            assert all(math.isfinite(q) for q in (*p.pos_ned_m, *p.vel_ned_mps))
            if last is not None:
                assert p.t_s > last.t_s and math.dist(p.pos_ned_m, last.pos_ned_m) <= max_jump_m
            last = p
        elif verdict == "restart":
            assert last is not None and p.t_s < last.t_s - v.restart_backstep_s
            last = p
    rejected = c.rejected_nonfinite + c.rejected_jump + c.rejected_backwards
    assert rejected == sum(x not in ("ok", "restart") for x in verdicts)
    assert c.vehicle_restarts == verdicts.count("restart")


@pytest.mark.parametrize(("t_s", "pos", "verdict"), [
    (2.02, (0.0, 0.0, -1.0), "ok"),
    (2.02, (1.2, 0.0, -1.0), "jump"),
    (2.00, (0.0, 0.0, -1.0), "backwards"),
    (1.5, (0.0, 0.0, -1.0), "backwards"),
    (2.02, (math.nan, 0.0, -1.0), "nonfinite"),
    (0.01, (0.0, 0.0, 0.0), "restart"),
])
def test_validator_verdicts_after_one_good_sample(t_s: float, pos: tuple[float, float, float], verdict: str) -> None:
    v = PositionValidator(max_jump_m=1.0)
    c = LinkCounters()
    assert v.check(Position(2.0, (0.0, 0.0, -1.0), (0.0, 0.0, 0.0)), c) == "ok"
    assert v.check(Position(t_s, pos, (0.0, 0.0, 0.0)), c) == verdict
