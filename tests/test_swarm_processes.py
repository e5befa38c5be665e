"""A swarm flown by several app processes (``swarm.processes``): the shared board across real processes, the frame
fixed alike in every shard, and flights of the swarm SITL (in this process, app-paced, real UDP on 127.0.0.1) whose
vehicles are split over two spawned app processes."""

from __future__ import annotations

import asyncio
import multiprocessing
import os
import signal
import time
from dataclasses import replace

import numpy as np
import pytest

from esaf2c_offboard.cli import make_link
from esaf2c_offboard.config import load_config
from esaf2c_offboard.swarm.board import SwarmBoard
from esaf2c_offboard.swarm.fleet import Swarm
from esaf2c_offboard.swarm.formation import home_offsets_ned
from esaf2c_offboard.swarm.processes import fly_processes, process_count, process_groups
from sim_bridge.sitl.config import HomeConfig
from sim_bridge.sitl.swarm import home_at
from test_swarm import HEAD_ON, HOVER_5S, QUICK_TRANSIT, ROBUST, assert_all_reached

WRITES = 3000


def _writer(name: str, lock: object, n: int, start: multiprocessing.synchronize.Event) -> None:
    """Another process: vehicle 1's row written WRITES times, every field of write k equal to k; its home once."""
    board = SwarmBoard.attach(name, n, lock)
    try:
        board.write_home(1, (45.0, 7.0, 300.0), gone=False)
        start.set()
        one = np.ones((1, 3))
        for k in range(1, WRITES + 1):
            board.write_state(1, one * k, one * k, np.array([True]), np.array([k]), np.array([float(k)]),
                              np.array([float(k)]))
    finally:
        board.close()


def test_board_rows_written_by_one_process_are_read_whole_by_another() -> None:
    ctx = multiprocessing.get_context("spawn")
    lock = ctx.Lock()
    board = SwarmBoard.create(2, lock)
    start = ctx.Event()
    try:
        board.write_state(0, np.full((1, 3), -1.0), np.zeros((1, 3)), np.array([True]), np.array([5]),
                          np.array([1.0]), np.array([0.02]))
        p = ctx.Process(target=_writer, args=(board.name, lock, 2, start))
        p.start()
        assert start.wait(30.0)
        seen = set()
        for _ in range(200_000):   # bounded: read while the other process writes
            pic = board.read()
            k = float(pic.speed[1])
            # each row read whole: never the fields of two different writes (the seqlock)
            assert (pic.pos_ned_m[1] == k).all() and (pic.vel_ned_mps[1] == k).all() and pic.rx_ns[1] == k
            assert pic.dead_time_s[1] == k
            seen.add(k)
            if not p.is_alive() and k == WRITES:
                break
        p.join(30.0)
        assert p.exitcode == 0
        assert len(seen) > 2 and max(seen) == WRITES   # reads interleaved the writes, and saw the last one
        pic = board.read()
        assert pic.home_known[1] and tuple(pic.home[1]) == (45.0, 7.0, 300.0) and not pic.home_known[0]
        assert pic.flying[0] and tuple(pic.pos_ned_m[0]) == (-1.0, -1.0, -1.0)   # this process's row, untouched
    finally:
        board.close()


def test_land_all_is_claimed_once_and_stops_are_counted() -> None:
    ctx = multiprocessing.get_context("spawn")
    board = SwarmBoard.create(3, ctx.Lock())
    other = SwarmBoard.attach(board.name, 3, board.lock)
    try:
        assert board.land_all() is None and other.stops() == (0, "")
        assert other.claim_land_all(2, "stale_position")
        assert not board.claim_land_all(0, "geofence")   # the first stays
        assert board.land_all() == (2, "stale_position")
        board.request_stop("SIGINT")
        assert other.stops() == (1, "SIGINT")
    finally:
        other.close()
        board.close()


def test_two_shards_fix_the_frame_of_one_process_from_the_same_homes() -> None:
    cfg = load_config(None, ['log.dir=""'])
    homes = [(h.lat_deg, h.lon_deg, h.alt_amsl_m) for h in (home_at(HomeConfig(), 0.0, 4.0 * i) for i in range(4))]
    ctx = multiprocessing.get_context("spawn")
    board = SwarmBoard.create(4, ctx.Lock())
    other = SwarmBoard.attach(board.name, 4, board.lock)
    try:
        shards = [Swarm(cfg, 2, 0, 4, board), Swarm(cfg, 2, 2, 4, other)]
        shards[0].set_home(0, homes[0])
        shards[0].set_home(1, homes[1])
        shards[1].set_home(0, homes[2])
        assert not shards[0].frame_ready() and not shards[1].frame_ready()   # vehicle 3's home is not in
        shards[1].set_home(1, homes[3])
        assert shards[0].frame_ready() and shards[1].frame_ready()
        one = Swarm(cfg, 4)
        for i, h in enumerate(homes):
            one.set_home(i, h)
        assert one.frame_ready()
        assert [*shards[0].offsets, *shards[1].offsets] == one.offsets == home_offsets_ned(homes)   # bit for bit
        assert shards[1].slots == one.slots[2:] and shards[1].vehicle(0) == 2
    finally:
        other.close()
        board.close()


def test_home_conflicts_are_refused_alike_in_every_shard() -> None:
    cfg = load_config(None, ['log.dir=""', "swarm.min_separation_m=1.5"])
    homes = [(h.lat_deg, h.lon_deg, h.alt_amsl_m) for h in (home_at(HomeConfig(), 0.0, 0.5 * i) for i in range(2))]
    ctx = multiprocessing.get_context("spawn")
    board = SwarmBoard.create(2, ctx.Lock())
    try:
        shards = [Swarm(cfg, 1, 0, 2, board), Swarm(cfg, 1, 1, 2, board)]
        shards[0].set_home(0, homes[0])
        shards[1].set_home(0, homes[1])
        assert all(s.frame_ready() for s in shards)
        assert shards[0].refused == shards[1].refused and shards[0].refused[0].startswith("vehicles 0 and 1 report")
    finally:
        board.close()


def test_vehicles_split_into_contiguous_groups() -> None:
    assert process_groups(5, 2) == [range(0, 3), range(3, 5)]
    assert process_groups(4, 4) == [range(i, i + 1) for i in range(4)]
    assert process_count(4, 2) == 2 and process_count(1, 50) == 1 and process_count(0, 500) >= 1


# ------------------------------------------------------------------ flights over two processes
def fly(swarm, overrides: list[str], scenario=None, timeout_s: float = 90.0):
    """Fly the app's swarm against ``swarm`` from two app processes."""
    cfg = load_config(None, ['log.dir=""', "link.connect_timeout_s=10.0", "failsafe.position_max_age_s=1.0",
                             "vehicle.prestream_s=0.3", HOVER_5S, "log.settle_s=2.5", "swarm.process_margin_s=10.0",
                             *overrides])
    return asyncio.run(asyncio.wait_for(fly_processes(cfg, swarm.urls, make_link, processes=2, scenario=scenario),
                                        timeout_s))


@pytest.mark.timing
def test_a_head_on_pair_in_two_processes_passes_and_reaches_its_slots(sitl_swarm) -> None:
    # vehicle 0 in one process, vehicle 1 in the other: each sees the other through the board alone
    swarm = sitl_swarm(2, speed=2.0, **ROBUST)
    result = fly(swarm, ["swarm.avoidance=true", *HEAD_ON, *QUICK_TRANSIT])
    assert_all_reached(result)
    s = result.summary
    assert [v["vehicle"] for v in s["vehicles"]] == [0, 1] and [v["system_id"] for v in s["vehicles"]] == [1, 2]
    assert s["min_separation_m"] >= 1.2 and s["loop_rate_hz"] > 90.0 and s["latency_us"]["p99"] is not None
    assert [o[1] for o in result.offsets_ned_m] == pytest.approx([-2.0, 2.0], abs=0.01)


@pytest.mark.timing
def test_a_killed_process_loses_its_vehicles_and_the_others_land(sitl_swarm) -> None:
    swarm = sitl_swarm(2, speed=2.0, **ROBUST)

    async def kill_process_1(shards) -> None:
        await until_in_mission(swarm, 2)
        shards[1].process.kill()

    result = fly(swarm, ["mission.points=[{x_m=0.5, y_m=0.0, alt_m=1.0, hold_s=20.0}]"], kill_process_1)
    s = result.summary
    assert result.exit_code == 1
    assert "vehicle 1: process 1 (vehicles 1-1) lost: exited with code -9" in s["exit"], s["exit"]
    assert s["vehicles"][0]["exit"] == "swarm:process_lost@1" and s["vehicles"][0]["landed"], s["vehicles"][0]
    assert s["landing_all"] == "vehicle 1: process_lost" and not s["landed"]
    assert swarm.state(0).landed and not swarm.state(0).armed


async def until_in_mission(swarm, n: int) -> None:
    """Wall-bounded: every SITL vehicle above 0.95 m (the take-off ends within 0.15 m of the 1 m point)."""
    end = time.monotonic() + 60.0
    while time.monotonic() < end and not all(swarm.state(i).alt_m > 0.95 for i in range(n)):
        await asyncio.sleep(0.05)


@pytest.mark.timing
def test_land_all_in_one_process_lands_the_vehicles_of_the_other(sitl_swarm) -> None:
    swarm = sitl_swarm(2, speed=2.0, **ROBUST)

    async def cut_vehicle_1(shards) -> None:
        await until_in_mission(swarm, 2)
        swarm.call(lambda s: setattr(s.vehicles[1].tx_faults, "faults",
                                     replace(s.vehicles[1].tx_faults.faults, loss=1.0)))

    result = fly(swarm, ['swarm.on_vehicle_failsafe="land_all"', 'failsafe.stale_action="hold"',
                         "mission.points=[{x_m=0.5, y_m=0.0, alt_m=1.0, hold_s=20.0}]"], cut_vehicle_1)
    v = result.summary["vehicles"]
    assert v[1]["exit"] == "stale_position"
    assert v[0]["exit"] == "swarm:stale_position@1" and v[0]["landed"], v[0]["exit"]
    assert result.summary["landing_all"] == "vehicle 1: stale_position" and result.exit_code == 1
    assert swarm.state(0).landed


@pytest.mark.timing
def test_ctrl_c_to_the_parent_lands_the_vehicles_of_every_process(sitl_swarm) -> None:
    swarm = sitl_swarm(2, speed=2.0, **ROBUST)

    async def interrupt(shards) -> None:
        await until_in_mission(swarm, 2)
        os.kill(os.getpid(), signal.SIGINT)

    result = fly(swarm, ["mission.points=[{x_m=0.5, y_m=0.0, alt_m=1.0, hold_s=30.0}]"], interrupt)
    s = result.summary
    assert result.exit_code == 1
    assert all(v["exit"] == "signal:SIGINT" and v["landed"] for v in s["vehicles"]), [v["exit"] for v in s["vehicles"]]
    assert all(swarm.state(i).landed and not swarm.state(i).armed for i in range(2))


def test_processes_is_a_flag_and_a_checked_key_and_one_process_never_loads_the_board() -> None:
    import subprocess
    import sys

    from esaf2c_offboard.cli import build_parser, resolve_config
    from esaf2c_offboard.config import ConfigError

    assert resolve_config(build_parser().parse_args(["--processes", "0"])).swarm.processes == 0
    assert load_config(None).swarm.processes == 1
    with pytest.raises(ConfigError, match="swarm.processes"):
        load_config(None, ["swarm.processes=-1"])
    code = ("import sys, esaf2c_offboard.cli, esaf2c_offboard.swarm.run\n"
            "assert not {'esaf2c_offboard.swarm.processes', 'esaf2c_offboard.swarm.board', 'multiprocessing'}"
            " & set(sys.modules), sorted(m for m in sys.modules if 'multiprocessing' in m or 'board' in m)\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
