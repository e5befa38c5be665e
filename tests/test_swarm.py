"""The swarm: geometry (pure), the swarm SITL's conventions and shared wind, and the app flying 3 vehicles.

The flights run a 3-vehicle swarm SITL in this process faster than real time over real UDP on
127.0.0.1; the app follows each vehicle's clock.
"""

from __future__ import annotations

import asyncio
import math
import os
import signal
import time
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from esaf2c_offboard.cli import make_link
from esaf2c_offboard.config import SwarmConfig, load_config
from esaf2c_offboard.link.wire import DIALECT
from esaf2c_offboard.phases import Phase
from esaf2c_offboard.swarm.formation import formation_slots, home_offsets_ned, separations
from esaf2c_offboard.swarm.run import fly_swarm, swarm_urls
from sim_bridge.sitl.config import HomeConfig, SitlConfig, SwarmSpawn
from sim_bridge.sitl.swarm import SwarmSitl, home_at, instance_config, spawn_points
from sim_bridge.world.environment import EnvironmentConfig
from sim_bridge.world.wind import WindConfig

#: a loaded test machine may stall a sped-up SITL's peer for a moment: PX4's offboard loss waits 3 sim s here;
#: the ground phases are short (arming 0.5 s after boot, disarming 0.5 s after touch-down), so a flight's
#: wall time is mostly its mission
ROBUST = {"rules": {"offboard_loss_timeout_s": 3.0, "prearm_delay_s": 0.5, "disarm_land_s": 0.5}}
HOVER_5S = "mission.points=[{x_m=0.5, y_m=0.0, alt_m=1.0, hold_s=5.0}]"
#: vehicles 0 and 1 spawn 4 m apart east; their slots are swapped, so they fly head on
HEAD_ON = ['swarm.formation="offsets"', "swarm.offsets=[{east_m=2.0}, {east_m=-2.0}]", "swarm.min_separation_m=1.5",
           "mission.points=[{x_m=0.0, y_m=0.0, alt_m=1.0, hold_s=10.0}]", "failsafe.max_error_m=10.0"]
#: transits near the vehicle's limits (2 m/s across, 1.5 m/s up and down, 2 m/s^2) and a short hold at the slot:
#: the flights that cross are mostly their transits
QUICK_TRANSIT = ["vehicle.max_vel_xy_mps=2.5", "swarm.transit_speed_mps=2.0", "swarm.transit_accel_mps2=2.0",
                 "vehicle.max_vel_up_mps=1.5", "vehicle.max_vel_down_mps=1.5",
                 "mission.points=[{x_m=0.0, y_m=0.0, alt_m=1.0, hold_s=3.0}]"]


# ------------------------------------------------------------------ geometry
def test_grid_slots_are_centred_and_spaced() -> None:
    slots = formation_slots(SwarmConfig(spacing_m=4.0), 4)
    assert slots == [(-2.0, -2.0, 0.0), (-2.0, 2.0, 0.0), (2.0, -2.0, 0.0), (2.0, 2.0, 0.0)]
    line = formation_slots(SwarmConfig(formation="line", spacing_m=3.0), 3)
    assert line == [(0.0, -3.0, 0.0), (0.0, 0.0, 0.0), (0.0, 3.0, 0.0)]


def test_explicit_offsets_need_one_slot_per_vehicle() -> None:
    cfg = load_config(None, ['swarm.formation="offsets"', "swarm.offsets=[{north_m=1.0, east_m=2.0, up_m=0.5}]"])
    assert formation_slots(cfg.swarm, 1) == [(1.0, 2.0, -0.5)]
    with pytest.raises(ValueError, match="1 slots for 2 vehicles"):
        formation_slots(cfg.swarm, 2)


def test_home_offsets_recover_the_spawn_grid() -> None:
    base = HomeConfig()
    spawns = spawn_points(4, 4.0)
    homes = [(h.lat_deg, h.lon_deg, h.alt_amsl_m + 0.4 * i) for i, h in enumerate(home_at(base, *p) for p in spawns)]
    offsets = home_offsets_ned(homes)
    for (n, e), o in zip(spawns, offsets):
        assert o[0] == pytest.approx(n - 2.0, abs=0.01) and o[1] == pytest.approx(e - 2.0, abs=0.01)
        assert o[2] == 0.0  # home altitudes (GNSS) differ by noise: each vehicle's altitude is above its own home


def test_separation_sees_a_head_on_pair_but_not_a_parallel_one() -> None:
    pos = np.array([[0.0, 0.0, -1.0], [0.0, 3.0, -1.0], [20.0, 0.0, -1.0]])
    flying = np.array([True, True, True])
    head_on = np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 0.0]])
    parallel = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    conflict, least = separations(pos, head_on, flying, 1.5, 1.0)
    assert conflict.tolist() == [True, True, False]
    assert least == pytest.approx([3.0, 3.0, 20.0], abs=1e-12)
    conflict, least = separations(pos, parallel, flying, 1.5, 1.0)
    assert conflict.tolist() == [False, False, False] and least[0] == pytest.approx(3.0, abs=1e-12)
    conflict, least = separations(pos, head_on, np.array([True, False, False]), 1.5, 1.0)
    assert conflict.tolist() == [False, False, False] and least[0] == math.inf
    # a braking vehicle's wider release limit (per vehicle) sees the pair that the plain limit clears
    wide = np.array([[0.0, 0.0, 0.0], [0.0, -0.5, 0.0], [0.0, 0.0, 0.0]])
    assert separations(pos, wide, flying, np.array([1.5, 1.5, 1.5]), 1.0)[0].tolist() == [False, False, False]
    assert separations(pos, wide, flying, np.array([3.0, 1.5, 1.5]), 1.0)[0].tolist() == [True, False, False]


def test_a_pair_inside_the_limit_is_a_conflict_only_while_it_closes() -> None:
    pos = np.array([[0.0, 0.0, -1.0], [0.0, 1.2, -1.0]])
    flying = np.ones(2, dtype=bool)
    parting = np.array([[0.0, -0.1, 0.0], [0.0, 0.1, 0.0]])
    assert separations(pos, parting, flying, 1.5, 1.0)[0].tolist() == [False, False]
    assert separations(pos, np.zeros((2, 3)), flying, 1.5, 1.0)[0].tolist() == [False, False]   # at rest
    assert separations(pos, -parting, flying, 1.5, 1.0)[0].tolist() == [True, True]


def test_separation_equals_the_pair_by_pair_closest_approach() -> None:
    """The Gram-matrix form against each pair's own closest approach, on a swarm 1 km from the common origin."""
    rng = np.random.default_rng(3)
    n, horizon_s = 40, 1.0
    pos = np.array([1000.0, -800.0, -5.0]) + rng.uniform(-6.0, 6.0, (n, 3))
    vel = rng.normal(0.0, 2.0, (n, 3))
    flying = rng.random(n) > 0.2
    limit = rng.uniform(0.5, 2.5, n)
    conflict, least = separations(pos, vel, flying, limit, horizon_s)
    for i in range(n):
        others = [j for j in range(n) if flying[j] and j != i]
        if not flying[i] or not others:
            assert not conflict[i] and least[i] == math.inf
            continue
        closest = []
        for j in others:
            dp, dv = pos[j] - pos[i], vel[j] - vel[i]
            t = min(max(-(dp @ dv) / (dv @ dv), 0.0), horizon_s)
            closest.append(float(np.linalg.norm(dp + t * dv)) if dp @ dv < 0.0 else math.inf)   # closing only
        assert least[i] == pytest.approx(min(float(np.linalg.norm(pos[j] - pos[i])) for j in others), abs=1e-9)
        assert conflict[i] == (min(closest) < limit[i])
    assert 0 < conflict.sum() < flying.sum()   # the draw holds both outcomes


def test_swarm_urls_follow_the_ports_of_vehicle_zero() -> None:
    cfg = load_config(None, ['link.url="udpin://0.0.0.0:14540"'])
    assert swarm_urls(cfg, 3) == ["udpin://0.0.0.0:14540", "udpin://0.0.0.0:14541", "udpin://0.0.0.0:14542"]
    ardu = load_config(None, ['link.url="udpin://0.0.0.0:14550"', "swarm.port_step=10"])
    assert swarm_urls(ardu, 2) == ["udpin://0.0.0.0:14550", "udpin://0.0.0.0:14560"]


# ------------------------------------------------------------------ the swarm SITL
def test_instances_follow_the_multi_vehicle_conventions() -> None:
    px4 = [instance_config(SitlConfig(), i, (0.0, 4.0 * i)) for i in range(3)]
    assert [(c.system_id, c.local_port, c.remote_port) for c in px4] == [(1, 14580, 14540), (2, 14581, 14541),
                                                                          (3, 14582, 14542)]
    ardu = instance_config(SitlConfig(autopilot="ardupilot"), 2, (0.0, 8.0))
    assert (ardu.system_id, ardu.local_port, ardu.remote_port) == (3, 14600, 14560)
    assert ardu.home.lon_deg > SitlConfig().home.lon_deg and ardu.home.lat_deg == SitlConfig().home.lat_deg


@pytest.mark.parametrize("batch_from", [501, 1])
def test_a_gust_front_reaches_each_vehicle_at_its_own_time(batch_from: int) -> None:
    wind = WindConfig(gusts_enabled=True, gust_velocity_z_mps=0.0, gust_mean_interval_s=1.0)
    env = EnvironmentConfig(wind=wind)
    cfg = replace(SitlConfig(environment=env, local_port=0),
                  swarm=SwarmSpawn(vehicles=3, spacing_m=10.0, columns=3, gust_front_mps=5.0, batch_from=batch_from))
    sitl = SwarmSitl(cfg)
    gusts = (sitl.batch.batch._gusts if sitl.batch.batch is not None  # type: ignore[union-attr]
             else [q._gusts for q in sitl.batch.scalars])
    g0, g1, g2 = gusts
    assert g0.peak_ned_mps == g1.peak_ned_mps == g2.peak_ned_mps       # one gust for all
    east = g0.peak_ned_mps[1] / math.hypot(*g0.peak_ned_mps[:2])       # the front's eastward share
    assert g1.start_s - g0.start_s == pytest.approx(10.0 * east / 5.0)
    assert g2.start_s - g0.start_s == pytest.approx(20.0 * east / 5.0)


def test_swarm_vehicles_speak_with_their_own_ids_and_homes(sitl_swarm) -> None:
    from sim_bridge.sitl.pytest_plugin import MavlinkClient

    swarm = sitl_swarm(3, speed=5.0)
    cfgs = swarm.call(lambda s: [v.config for v in s.vehicles])
    for i, c in enumerate(cfgs):
        port = swarm.handle.ports[i]
        client = MavlinkClient(SimpleNamespace(config=c, ports=[port], vehicle_address=(c.bind_host, port)))
        try:
            home = client.wait("HOME_POSITION", 5.0)
            assert home.get_srcSystem() == 1 + i
            assert home.latitude == round(c.home.lat_deg * 1e7) and home.longitude == round(c.home.lon_deg * 1e7)
        finally:
            client.close()


# ------------------------------------------------------------------ the app flying a swarm
def fly(swarm, overrides: list[str], scenario=None, timeout_s: float = 60.0):
    """Fly the app's swarm against ``swarm`` (a 3-vehicle swarm SITL in this process)."""
    cfg = load_config(None, ['log.dir=""', "link.connect_timeout_s=5.0", "failsafe.position_max_age_s=1.0",
                             "vehicle.prestream_s=0.3", HOVER_5S, "log.settle_s=2.5", *overrides])
    return asyncio.run(asyncio.wait_for(fly_swarm(cfg, swarm.urls, make_link, scenario=scenario, keep_samples=True),
                                        timeout_s))


async def until_all_flying(sw, alt_m: float = 0.5, timeout_s: float = 30.0) -> None:
    """Wait (wall-bounded) until every vehicle is in control above ``alt_m``."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if all(f.flight.phase == Phase.CONTROL and f.flight.vehicle.position is not None
               and -f.flight.vehicle.position.pos_ned_m[2] > alt_m
               for f in sw.flights):
            return
        await asyncio.sleep(0.02)
    raise TimeoutError("not every vehicle flew")


@pytest.mark.timing
def test_three_vehicles_fly_their_slots_and_land(sitl_swarm) -> None:
    # 2x, not 4x: the swarm SITL and the three flights share this process (one GIL), and at 4x their queues
    # added about a second of loop latency (a setpoint acted ~1.5 s late), a loop no controller is tuned for
    swarm = sitl_swarm(3, speed=2.0, **ROBUST)
    seen: dict[str, float] = {}

    async def watch(sw) -> None:
        await until_all_flying(sw)
        steps0, batches0 = sw.vehicle_steps, sw.batch_steps
        await asyncio.sleep(1.0)
        seen["batch"] = (sw.vehicle_steps - steps0) / max(sw.batch_steps - batches0, 1)
        att = DIALECT.MAVLINK_MSG_ID_ATTITUDE
        seen["attitude_hz"] = swarm.call(lambda s: [1.0 / v.endpoints[0].intervals[att]
                                                    if v.endpoints[0].intervals[att] else 0.0 for v in s.vehicles])

    result = fly(swarm, ["swarm.stagger_s=0.5"], watch)
    s = result.summary
    # one batch step of the control path serves the vehicles whose positions came together (the swarm SITL
    # streams all three at once), and the streams the app never reads are stopped on its links
    assert seen["batch"] > 2.0, seen
    assert seen["attitude_hz"] == [0.0, 0.0, 0.0]
    assert result.exit_code == 0, s["exit"]
    assert s["landed"] and all(v["landed"] and v["exit"] == "ok" for v in s["vehicles"])
    assert [v["system_id"] for v in s["vehicles"]] == [1, 2, 3]
    assert s["min_separation_m"] > 3.0 and s["separation_holds"] == 0
    for v in s["vehicles"]:
        assert v["rmse_settled_m"]["z"] < 0.15
    # each vehicle flew its own slot: the last reference, in the common frame, is the point plus its slot
    slots = formation_slots(SwarmConfig(), 3)
    for r, o, slot in zip(result.results, result.offsets_ned_m, slots):
        last = [x for x in r.samples if x.phase == Phase.CONTROL][-1]
        assert last.ref[0] + o[0] == pytest.approx(0.5 + slot[0], abs=1e-6)
        assert last.ref[1] + o[1] == pytest.approx(slot[1], abs=1e-6)


@pytest.mark.timing
def test_separation_guard_alone_brakes_a_head_on_pair_with_the_avoidance_off(sitl_swarm) -> None:
    swarm = sitl_swarm(2, speed=2.0, **ROBUST)
    # no transit (its layers would pass the pair one over the other): the mission pushes them head on
    result = fly(swarm, ["swarm.avoidance=false", "swarm.transit_min_m=5.0", *HEAD_ON])
    s = result.summary
    assert s["separation_holds"] >= 2 and s["guard_steps"] > 0 and s["avoid_steps"] == 0, s
    assert all(v["separation_holds"] >= 1 for v in s["vehicles"])
    assert s["min_separation_m"] >= 1.0   # the guard's lead (age + dead time) holds it on a loaded machine
    assert s["landed"]
    held = [x for r in result.results for x in r.samples if x.phase == Phase.SEPARATION]
    assert held and all(x.u == (0.0, 0.0, 0.0) for x in held)


def assert_all_reached(result, least_m: float = 1.2) -> None:
    s = result.summary
    assert result.exit_code == 0 and s["exit"] == "ok", s["exit"]
    assert s["landed"] and s["min_separation_m"] >= least_m, s["min_separation_m"]
    assert s["avoid_steps"] > 0
    for v in s["vehicles"]:
        assert v["reached"] and v["time_to_slot_s"] is not None and v["slot_distance_m"] < 0.3, v
        assert v["home_source"] == "HOME_POSITION"


@pytest.mark.timing
def test_the_avoidance_lets_a_head_on_pair_pass_and_reach_its_slots(sitl_swarm) -> None:
    swarm = sitl_swarm(2, speed=2.0, **ROBUST)
    assert_all_reached(fly(swarm, ["swarm.avoidance=true", *HEAD_ON, *QUICK_TRANSIT], timeout_s=90.0))


@pytest.mark.timing
def test_four_vehicles_given_each_others_slots_cross_and_all_reach_them(sitl_swarm) -> None:
    swarm = sitl_swarm(4, speed=2.0, **ROBUST)
    # spawn grid (2 x 2, 4 m): each vehicle's slot is the diagonally opposite one, so every path crosses the middle
    result = fly(swarm, ["swarm.avoidance=true", 'swarm.formation="offsets"', "swarm.min_separation_m=1.5",
                         "failsafe.max_error_m=10.0",
                         "swarm.offsets=[{north_m=2.0, east_m=2.0}, {north_m=2.0, east_m=-2.0}, "
                         "{north_m=-2.0, east_m=2.0}, {north_m=-2.0, east_m=-2.0}]", *QUICK_TRANSIT],
                 timeout_s=120.0)
    assert_all_reached(result)


@pytest.mark.timing
def test_sixteen_vehicles_given_a_shuffled_grid_transit_and_all_reach_their_slots(sitl_swarm) -> None:
    # a seeded shuffle of the 4 x 4 spawn grid's slots (4 m apart): slots up to 14 m away, flown to by transits.
    # Its wall time is its sim time (the app's 16 steps and the SITL's 16 plants each 10 ms of it): short ground
    # phases, a quick landing, and quick transits, about 25 sim s in all
    swarm = sitl_swarm(16, speed=4.0, rules={**ROBUST["rules"], "land_speed_mps": 1.0})
    slots = formation_slots(SwarmConfig(), 16)
    order = np.random.default_rng(7).permutation(16)
    offsets = ", ".join(f"{{north_m={slots[k][0]}, east_m={slots[k][1]}}}" for k in order)
    result = fly(swarm, ["swarm.avoidance=true", 'swarm.formation="offsets"', f"swarm.offsets=[{offsets}]",
                         "swarm.min_separation_m=1.5", *QUICK_TRANSIT,
                         "mission.points=[{x_m=0.0, y_m=0.0, alt_m=1.0, hold_s=2.0}]", "log.settle_s=1.0"],
                 timeout_s=300.0)   # a hang guard only: the flight ends on sim time
    assert_all_reached(result)
    assert max(v["time_to_slot_s"] for v in result.summary["vehicles"]) > 8.0   # the far ones flew transits


@pytest.mark.timing
def test_a_slot_outside_the_geofence_fails_that_vehicle_and_the_others_land(sitl_swarm) -> None:
    swarm = sitl_swarm(3, speed=2.0, **ROBUST)
    result = fly(swarm, ["swarm.avoidance=true", 'swarm.formation="offsets"', "failsafe.fence_east_m=[-12.0, 12.0]",
                         "swarm.offsets=[{east_m=-4.0}, {east_m=0.0}, {east_m=14.0}]", "failsafe.max_error_m=20.0",
                         *QUICK_TRANSIT])
    s = result.summary
    assert result.exit_code == 1 and "vehicle 2:" in s["exit"] and "vehicle 0" not in s["exit"], s["exit"]
    assert not s["vehicles"][2]["reached"]
    assert all(v["landed"] for v in s["vehicles"])
    assert s["vehicles"][0]["exit"] == "ok" and s["vehicles"][1]["exit"] == "ok"


@pytest.mark.timing
def test_vehicles_at_one_home_are_refused_at_once_naming_them(sitl_swarm) -> None:
    swarm = sitl_swarm(2, spacing_m=0.5, speed=2.0, **ROBUST)
    result = fly(swarm, ["swarm.min_separation_m=1.5"], timeout_s=30.0)
    s = result.summary
    assert result.exit_code == 1
    assert s["exit"].startswith("refused: vehicles 0 and 1 report homes 0.50 m apart"), s["exit"]
    assert all(v["exit"].startswith("refused:") and not v["reached"] for v in s["vehicles"])
    assert all(not swarm.state(i).armed and swarm.state(i).landed for i in range(2))


@pytest.mark.timing
@pytest.mark.parametrize("policy", ["own", "land_all"])
def test_one_vehicles_failsafe_handles_that_vehicle_unless_land_all(sitl_swarm, policy: str) -> None:
    swarm = sitl_swarm(3, speed=4.0, **ROBUST)

    async def cut_vehicle_1(sw) -> None:
        await until_all_flying(sw)
        swarm.call(lambda s: setattr(s.vehicles[1].tx_faults, "faults",
                                     replace(s.vehicles[1].tx_faults.faults, loss=1.0)))

    result = fly(swarm, [f'swarm.on_vehicle_failsafe="{policy}"', 'failsafe.stale_action="hold"',
                         "mission.points=[{x_m=0.5, y_m=0.0, alt_m=1.0, hold_s=12.0}]"], cut_vehicle_1)
    v = result.summary["vehicles"]
    assert v[1]["exit"] == "stale_position"
    others = [v[0], v[2]]
    if policy == "own":
        assert all(o["exit"] == "ok" and o["landed"] for o in others)
    else:
        assert all(o["exit"] == "swarm:stale_position@1" and o["landed"] for o in others)
        assert result.summary["landing_all"] == "vehicle 1: stale_position"
    states = [swarm.state(i) for i in (0, 2)]
    assert all(st.landed for st in states)


@pytest.mark.timing
def test_ctrl_c_lands_every_vehicle(sitl_swarm) -> None:
    swarm = sitl_swarm(3, speed=4.0, **ROBUST)

    async def interrupt(sw) -> None:
        await until_all_flying(sw)
        os.kill(os.getpid(), signal.SIGINT)

    result = fly(swarm, ["mission.points=[{x_m=0.5, y_m=0.0, alt_m=1.0, hold_s=30.0}]"], interrupt)
    s = result.summary
    assert result.exit_code == 1
    assert all(v["exit"] == "signal:SIGINT" and v["landed"] for v in s["vehicles"]), s["exit"]
    assert all(swarm.state(i).landed and not swarm.state(i).armed for i in range(3))


@pytest.mark.timing
def test_three_single_vehicle_processes_in_the_px4_convention_fly_from_one_app(tmp_path) -> None:
    """Three ``esaf2c-sitl`` processes as PX4 instances 0-2 (system id 1+i, streaming to base+i), homes 4 m apart;
    app-paced, as the fixtures' SITL: wall-paced, a loaded machine made the app's setpoints late in sim time and
    the flight failed (a geofence, a slot not reached)."""
    import subprocess
    import sys

    from esaf2c_offboard.cli import free_udp_ports
    from sim_bridge.sitl.swarm import home_at

    base = free_udp_ports(3)
    procs = []
    for i in range(3):
        h = home_at(HomeConfig(), 0.0, 4.0 * i)
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "sim_bridge.sitl", "--speed", "2", "--pace", "app", "--offboard-loss-timeout", "3",
             "--prearm-delay", "0.5", "--port", str(base + i), "--local-port", "0",
             "--system-id", str(1 + i), "--home", f"{h.lat_deg},{h.lon_deg},{h.alt_amsl_m}"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    try:
        cfg = load_config(None, [f'link.url="udpin://127.0.0.1:{base}"', 'log.dir=""', "link.connect_timeout_s=20.0",
                                 "failsafe.position_max_age_s=1.0", 'swarm.formation="line"', HOVER_5S])
        result = asyncio.run(asyncio.wait_for(fly_swarm(cfg, swarm_urls(cfg, 3), make_link), 90.0))
    finally:
        for p in procs:
            p.terminate()
            p.wait(10.0)
    s = result.summary
    assert result.exit_code == 0, s["exit"]
    assert [v["system_id"] for v in s["vehicles"]] == [1, 2, 3] and s["landed"]
    assert [o[1] for o in result.offsets_ned_m] == pytest.approx([-4.0, 0.0, 4.0], abs=0.01)
    assert s["min_separation_m"] > 3.0


def test_bad_swarm_settings_are_named(capsys) -> None:
    from esaf2c_offboard.cli import main
    from esaf2c_offboard.config import ConfigError

    assert main(["--vehicles", "0"]) == 2
    assert "--vehicles / swarm.vehicles: expected 1 to 500, got 0" in capsys.readouterr().err
    cfg = load_config(None, ['swarm.urls=["udpin://0.0.0.0:14540"]'])
    with pytest.raises(ConfigError, match="swarm.urls: 1 URLs for 2 vehicles"):
        swarm_urls(cfg, 2)
    with pytest.raises(ConfigError, match="serial link has no next ports"):
        swarm_urls(load_config(None, ['link.url="serial:///dev/ttyUSB0:57600"']), 2)
    leash = load_config(None, ["swarm.transit_leash_m=2.0", "failsafe.max_error_m=1.5"])
    with pytest.raises(ConfigError, match="swarm.transit_leash_m: expected under failsafe.max_error_m = 1.5 m"):
        asyncio.run(fly_swarm(leash, ["udpin://127.0.0.1:14540"], make_link))
