"""Bad telemetry: other systems, jumps, timestamps going back; rejected and counted while the app flies."""

from __future__ import annotations

import asyncio
import math
import socket

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from esaf2c_offboard.flight import Flight
from esaf2c_offboard.link.autopilot import PX4
from esaf2c_offboard.link.telemetry import LinkCounters, Position, PositionValidator
from esaf2c_offboard.link.url import format_address
from rel_helpers import Encoder, fly, udp_socket_queue, until, until_mission_time

MISSION = "mission.points=[{x_m=0.3, y_m=0.2, alt_m=1.0, hold_s=4.0}]"


@pytest.mark.timing
def test_a_forger_on_another_port_with_the_vehicles_ids_changes_nothing_and_is_counted(sitl_vehicle, caplog):
    """The issue's forgery: from another UDP port, the vehicle's own system and component ids, before and during the
    flight: HEARTBEATs in other modes, LOCAL_POSITION_NED with NaN, 50 m away, and with a boot time back at 0.
    An autopilot heard before ours (system 7, ``link.target_system = 1``) and a second vehicle (system 2) too.
    The forger starts once the app has locked onto the vehicle: a forger heard first would win the lock (the
    limit docs/reliability.md states; signing is the answer to that). A second source before arming is refused
    (tests/test_link_identity.py) unless ``link.vehicle_address`` names the vehicle, as here."""
    sitl = sitl_vehicle(autopilot="px4", speed=2.0, rules={"prearm_delay_s": 0.0})
    forger = Encoder(1, 1)                     # claims to be our vehicle
    stranger = Encoder(7, 1)                   # an autopilot heard before ours
    other = Encoder(2, 1)                      # a second vehicle on the same network
    app_addr = ("127.0.0.1", sitl.config.remote_port)
    sent = {"before": 0, "during": 0}
    kernel_drops = []

    def forgeries(t_ms: int, x: float, y: float, z: float) -> list[bytes]:
        f = forger.mav
        return [forger.frame(f.heartbeat_encode(2, 12, 129, PX4.custom_mode("LAND"), 4)),
                forger.frame(f.heartbeat_encode(2, 12, 1, PX4.custom_mode("POSCTL"), 3)),
                forger.frame(f.local_position_ned_encode(t_ms + 5, math.nan, y, z, 0, 0, 0)),
                forger.frame(f.local_position_ned_encode(t_ms + 10, 50.0, -50.0, -80.0, 0, 0, 0)),
                forger.frame(f.local_position_ned_encode(0, x, y, z, 0, 0, 0)),
                stranger.frame(stranger.mav.heartbeat_encode(2, 12, 129, PX4.custom_mode("OFFBOARD"), 4)),
                other.frame(other.mav.local_position_ned_encode(t_ms + 5, x + 4.0, y, z, 0, 0, 0))]

    async def scenario(flight: Flight) -> None:
        await until(lambda: flight.link.local_port != 0, what="the app's socket")
        kernel_drops.append(udp_socket_queue(app_addr[1])[1])
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            i = 0
            while flight.phase != "control":    # while it locks (the stranger only), waits for a position, arms
                locked = flight.vehicle.autopilot is not None
                for frame in forgeries(10 * i, 50.0, -50.0, -80.0)[0 if locked else 5:]:
                    s.sendto(frame, app_addr)
                    sent["before"] += locked
                i += 1
                await asyncio.sleep(0.005)
            await until_mission_time(flight, 0.5)
            for _ in range(60):
                p = flight.vehicle.position
                for frame in forgeries(int(p.t_s * 1000), *p.pos_ned_m):
                    s.sendto(frame, app_addr)
                    sent["during"] += 1
                await asyncio.sleep(0.01)
        kernel_drops.append(udp_socket_queue(app_addr[1])[1])

    with caplog.at_level("INFO", logger="esaf2c_offboard"):
        result, flight, _ = fly(sitl, ["link.target_system=1", MISSION,
                                       f'link.vehicle_address="{format_address(sitl.vehicle_address)}"'], scenario)
    c = result.summary["counters"]
    assert result.exit_code == 0 and result.failsafe is None and result.landed, result.exit_reason
    assert flight.link.target_system == 1 and sent["during"] == 60 * 7 and sent["before"] > 0
    # a batch may straddle the lock; what the kernel dropped while the app stalled (its receive buffer full: on a
    # loaded machine) never reached it to be counted
    assert c["foreign_address"] >= sent["during"] + sent["before"] - 7 - (kernel_drops[1] - kernel_drops[0])
    assert (c["rejected_nonfinite"], c["rejected_jump"], c["vehicle_restarts"], c["position_resets"]) == (0, 0, 0, 0)
    modes = [r.getMessage() for r in caplog.records if r.getMessage().startswith("vehicle mode")]
    assert not any("LAND" in m.split("->")[1] or "POSCTL" in m for m in modes[:-1]), modes  # only its own landing
    ctl = [s for s in result.samples if s.phase == "control"]
    worst = max(ctl, key=lambda s: max(abs(s.pos[0]), abs(s.pos[1])))
    assert max(abs(worst.pos[0]), abs(worst.pos[1])) < 1.0, worst           # never flew on a forged sample
    assert abs(ctl[0].ref[0] - 0.3) < 1e-9 and -ctl[0].pos[2] < 5.0


_finite = st.floats(-50.0, 50.0, allow_nan=False)
_value = st.one_of(_finite, st.sampled_from([math.nan, math.inf, -math.inf, 1e30]))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3000), _value, _finite, _finite, _value), min_size=1, max_size=60),
       st.floats(0.1, 5.0), st.integers(2, 5))
def test_validator_accepts_only_finite_forward_and_confirmed_positions_and_counts_the_rest(
        samples: list[tuple[int, float, float, float, float]], max_jump_m: float, confirm: int) -> None:
    v = PositionValidator(max_jump_m=max_jump_m, confirm_samples=confirm)
    c = LinkCounters()
    last: Position | None = None
    verdicts = []
    for t_ms, x, y, z, vx in samples:
        p = Position(t_ms / 1000.0, (x, y, z), (vx, 0.0, 0.0))
        verdict = v.check(p, c)
        unbelieved = 0  # the samples just before this one that were not accepted
        for earlier in reversed(verdicts):
            if earlier in ("ok", "restart", "reset"):
                break
            unbelieved += earlier != "nonfinite"
        verdicts.append(verdict)
        if verdict in ("ok", "reset", "restart"):
            assert all(math.isfinite(q) for q in (*p.pos_ned_m, *p.vel_ned_mps))
            fits = last is not None and p.t_s > last.t_s and math.dist(p.pos_ned_m, last.pos_ned_m) <= max_jump_m
            assert fits or unbelieved >= confirm - 1            # a new track only after confirm consistent samples
            if verdict == "restart":
                assert last is not None and p.t_s < last.t_s - v.restart_backstep_s
            elif last is not None:
                assert p.t_s > last.t_s
            last = p
    rejected = c.rejected_nonfinite + c.rejected_jump + c.rejected_backwards
    assert rejected == sum(x in ("nonfinite", "jump", "backwards") for x in verdicts)
    assert c.vehicle_restarts == verdicts.count("restart") and c.position_resets == verdicts.count("reset")


@pytest.mark.parametrize(("t_s", "pos", "verdict"), [
    (2.02, (0.0, 0.0, -1.0), "ok"),
    (2.02, (1.2, 0.0, -1.0), "jump"),
    (2.00, (0.0, 0.0, -1.0), "backwards"),
    (1.5, (0.0, 0.0, -1.0), "backwards"),
    (2.02, (math.nan, 0.0, -1.0), "nonfinite"),
    (0.01, (0.0, 0.0, 0.0), "backwards"),  # a restart only once confirmed (tests/test_link_telemetry.py)
])
def test_validator_verdicts_after_a_confirmed_track(t_s: float, pos: tuple[float, float, float], verdict: str) -> None:
    v = PositionValidator(max_jump_m=1.0, confirm_samples=3)
    c = LinkCounters()
    assert [v.check(Position(t, (0.0, 0.0, -1.0), (0.0, 0.0, 0.0)), c) for t in (1.98, 1.99, 2.0)][-1] == "ok"
    assert v.check(Position(t_s, pos, (0.0, 0.0, 0.0)), c) == verdict
