"""The app against real autopilots: PX4 v1.16 SIH and ArduCopter 4.7 SITL, through its CLI, over real UDP.

Opt-in: skipped unless ``PX4_SITL_DIR`` (a PX4 build folder, ``.../build/px4_sitl_default``) or
``ARDUPILOT_SITL_DIR`` (an ArduPilot source folder with ``build/sitl/bin/arducopter``) names a build
(``docs/reliability.md``, "Real autopilots", says how to build both and gives the figures). Each PX4
test starts its own PX4; the ArduPilot tests share one ArduCopter (its EKF needs ~40 s to be ready),
each landing it before the next. Every autopilot is a child process in a temporary folder, killed
by its pid at the end whatever happens.

Between the app and the autopilot's offboard link sits a UDP relay on 127.0.0.1 that can cut the
link and sees what reaches the vehicle; a second pymavlink client (the observer) watches the vehicle
on its other link (PX4's GCS port, ArduPilot's serial1) and plays the pilot who takes the mode.
"""

from __future__ import annotations

import csv
import math
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from esaf2c_offboard.cli import free_udp_ports
from esaf2c_offboard.link.url import format_address
from forger import ForgerThread
from real_autopilots import (
    AppRun,
    AutopilotProcess,
    Observer,
    Relay,
    ardupilot_process,
    free_udp_port,
    max_drift_m,
    px4_process,
    sih_home_east_of,
)

BACKENDS = ("pymavlink", "mavsdk")
#: Real time (PX4_SIM_SPEED_FACTOR, ArduCopter's --speedup). The app extrapolates the vehicle's clock with the
#: measured speed-up K, so an autopilot stalled for 0.3 / K s of wall time reads as a stale position; on 2
#: shared cores ArduCopter stalled 0.18-0.28 s (0.06 s of its own time) and tripped it at K = 2 and 5, PX4 at 4.
#: PX4's rcS also scales COM_OF_LOSS_T by K.
PX4_SPEED = 1.0
APM_SPEED = 1.0
#: PX4's EKF2 may reset its height by a metre or more in its first ~2 s: the app starts after that (see
#: docs/reliability.md: a first position taken before the reset poisons the app's jump filter).
PX4_SETTLED_S = 3.0
#: The missions' first point's altitude (configs/*-sitl.toml, paper Case 1) and the app's take-off tolerance (m).
FIRST_ALT_M, TAKEOFF_TOL_M = 1.0, 0.15
MISSION_S = 30.0
ARM = 400  # MAV_CMD_COMPONENT_ARM_DISARM


def _build(var: str, binary: str) -> Path | None:
    value = os.environ.get(var)
    if not value:
        return None
    path = Path(value)
    if not (path / binary).is_file():
        pytest.fail(f"{var}={value}: no {binary} there")
    return path


def px4_build() -> Path:
    path = _build("PX4_SITL_DIR", "bin/px4")
    if path is None:
        pytest.skip("PX4_SITL_DIR is not set (a PX4 build folder, .../build/px4_sitl_default)")
    return path


def ardupilot_build() -> Path:
    path = _build("ARDUPILOT_SITL_DIR", "build/sitl/bin/arducopter")
    if path is None:
        pytest.skip("ARDUPILOT_SITL_DIR is not set (an ArduPilot source folder with build/sitl/bin/arducopter)")
    return path


@dataclass
class Rig:
    """One autopilot, the relay in front of its offboard link and the observer on its other link."""

    ap: AutopilotProcess
    relay: Relay
    observer: Observer
    app_port: int

    def app(self, work_dir: Path, backend: str, *extra: str, settled: bool = True) -> AppRun:
        """The app for this autopilot (its shipped SITL config), listening where the relay sends; on PX4, with
        ``settled``, once its estimator has settled (ArduCopter sends no position before that)."""
        config = "configs/px4-sitl.toml" if self.ap.flavour.name == "px4" else "configs/ardupilot-sitl.toml"
        if settled and self.ap.flavour.name == "px4":
            self.observer.wait(lambda s: s.vehicle_s >= PX4_SETTLED_S, 60.0, f"PX4 at {PX4_SETTLED_S:g} s")
        run = AppRun(["-c", config, "--url", f"udpin://127.0.0.1:{self.app_port}", "--backend", backend, *extra],
                     work_dir)
        run.start()
        return run

    def wall_per_vehicle_s(self) -> float:
        """Wall seconds per vehicle second (1 / the speed-up)."""
        return 1.0 / self.ap.speed


def open_rig(ap: AutopilotProcess, app_port: int | None = None) -> Rig:
    """Relay (to ``app_port``, default a free one), autopilot and observer."""
    app_port = free_udp_port() if app_port is None else app_port
    relay = Relay(ap.offboard_port, app_port)
    ap.start()
    return Rig(ap, relay, Observer(ap), app_port)


def close_rig(rig: Rig) -> None:
    rig.observer.close()
    rig.relay.close()
    rig.ap.stop()


@dataclass
class Flight:
    """What one app run left: its summary, exit code, output, CSV rows and what the observer and relay saw."""

    summary: dict[str, Any]
    exit_code: int | None
    output: str
    rows: list[dict[str, str]]
    rig: Rig
    start_wall_s: float
    end_wall_s: float
    armed_wall_s: float


def control_rows(work_dir: Path) -> list[dict[str, str]]:
    """The flight CSV's rows of controlled steps (phase ``control``)."""
    logs = sorted(work_dir.glob("flight-*.csv"))
    assert logs, f"no flight CSV in {work_dir}"
    with logs[-1].open(newline="") as fh:
        return [r for r in csv.DictReader(fh) if r["phase"] == "control"]


def airborne(rig: Rig) -> None:
    """Until the app has the vehicle in OFFBOARD / GUIDED, armed, above half the first altitude."""
    want = rig.ap.flavour.offboard_mode
    rig.observer.wait(lambda s: s.mode == want and s.armed and s.pos_ned_m is not None
                      and -s.pos_ned_m[2] > 0.5 * FIRST_ALT_M, 120.0, f"{want}, armed, airborne")


def armed_at(rig: Rig, after_wall_s: float) -> float:
    """Wall time the observer first saw the vehicle armed after ``after_wall_s``."""
    return next(c.wall_s for c in rig.observer.seen.changes if c.armed and c.wall_s > after_wall_s)


def fly_mission(rig: Rig, work_dir: Path, backend: str, *extra: str) -> Flight:
    """The whole default mission (take off, Case 1's 30 s, land) through the CLI, started with the autopilot."""
    start = time.monotonic()
    run = rig.app(work_dir, backend, *extra, settled=False)
    try:
        summary = run.finish(timeout_s=240.0)
    finally:
        run.kill()
    return Flight(summary, run.exit_code, run.output, control_rows(work_dir), rig, start, time.monotonic(),
                  armed_at(rig, start))


def land_and_wait(rig: Rig) -> None:
    """The observer (as the pilot) lands the vehicle and waits until it is disarmed (shared ArduCopter)."""
    obs = rig.observer
    if obs.seen.armed:
        obs.set_mode(rig.ap.flavour.land_mode)
        obs.wait(lambda s: not s.armed, 60.0 * rig.wall_per_vehicle_s() + 30.0, "disarmed after LAND")


# -- the rigs -----------------------------------------------------------------------------------
@pytest.fixture
def px4_rig(tmp_path: Path) -> Iterator[Rig]:
    """A fresh PX4 SIH (default parameters) for one test."""
    rig = open_rig(px4_process(px4_build(), tmp_path / "px4", PX4_SPEED))
    try:
        yield rig
    finally:
        close_rig(rig)


@pytest.fixture(scope="module")
def apm_rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    """One ArduCopter SITL for the module's ArduPilot tests (parameters wiped at its start)."""
    rig = open_rig(ardupilot_process(ardupilot_build(), tmp_path_factory.mktemp("arducopter"), APM_SPEED))
    try:
        yield rig
    finally:
        close_rig(rig)


@pytest.fixture(scope="module", params=BACKENDS)
def px4_flight(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Flight:
    """The mission flown on a fresh PX4 SIH with one backend (PX4 killed after it); the tests below read it."""
    rig = open_rig(px4_process(px4_build(), tmp_path_factory.mktemp(f"px4-{request.param}"), PX4_SPEED))
    try:
        # PX4 refuses to arm for its first ~3-4 s ("Resolve system health failures first"): a short pre-stream
        # makes the app's first try come early, so its retries are what arms it unless its wait for a
        # confirmed position (EKF2 resets its height at boot) outlasted the refusals
        return fly_mission(rig, tmp_path_factory.mktemp(f"app-px4-{request.param}"), request.param,
                           "--set", "vehicle.prestream_s=0.3")
    finally:
        close_rig(rig)


@pytest.fixture(scope="module", params=BACKENDS)
def apm_flight(request: pytest.FixtureRequest, apm_rig: Rig, tmp_path_factory: pytest.TempPathFactory) -> Flight:
    """The mission flown on the shared ArduCopter with one backend (the first one waits out its EKF)."""
    apm_rig.observer.wait(lambda s: not s.armed, 60.0, "disarmed before the flight")
    return fly_mission(apm_rig, tmp_path_factory.mktemp(f"app-apm-{request.param}"), request.param)


# -- the mission: connect, arm (retried while refused), OFFBOARD / GUIDED, fly, land ------------------
def check_mission_flown_and_landed(f: Flight, settled_rmse_max_m: float) -> None:
    """Flown to its end and landed, settled RMSE below ``settled_rmse_max_m`` per axis, armed in OFFBOARD /
    GUIDED by the app's arm commands, tried again after each refusal."""
    s, rig = f.summary, f.rig
    assert f.exit_code == 0, f.output[-3000:]
    assert (s["exit"], s["failsafe"], s["failsafes"], s["landed"]) == ("ok", None, [], True)
    assert s["mission_time_s"] >= MISSION_S - 0.5  # the last step comes a position gap (on PX4 up to 0.13 s) early
    # the loop steps on each position; PX4 stamps them on its estimator's 8 ms grid, ArduPilot at the asked rate
    assert s["loop_rate_hz"] >= 0.8 * s["loop_rate_target_hz"]
    for axis, rmse in s["rmse_settled_m"].items():
        assert rmse is not None and rmse < settled_rmse_max_m, f"settled RMSE {axis} {rmse}"
    seen = rig.observer.seen
    armed = next(c for c in seen.changes if c.wall_s == f.armed_wall_s)
    assert armed.mode == rig.ap.flavour.offboard_mode, f"armed in {armed.mode}"
    rig.observer.wait(lambda o: not o.armed, 3.0, "disarmed after the landing")  # its HEARTBEAT comes at 1 Hz
    # arming: a refusal by the vehicle is followed by another try, until one is accepted
    during = f.start_wall_s, f.armed_wall_s
    arms = [w for w, cmd, p1 in rig.relay.commands if cmd == ARM and p1 == 1.0 and during[0] <= w <= during[1]]
    refusals = [w for w, cmd, result in rig.relay.acks if cmd == ARM and result != 0 and during[0] <= w <= during[1]]
    assert arms, "no arm command reached the vehicle"
    if refusals:
        assert arms[-1] > refusals[-1], "no arm command after the last refusal"


def check_no_corrupt_or_lost_messages(f: Flight) -> None:
    """On loopback no frame is corrupt or lost: a message id the dialect lacks is neither bad data nor a gap.
    Bad data is only what is no MAVLink at all (ArduCopter SITL writes its boot text to serial0)."""
    c = f.summary["counters"]
    junk = [w for w in f.rig.relay.junk_wall_s if f.start_wall_s <= w <= f.end_wall_s]
    assert (c["bad_crc"], c["lost"]) == (0, 0), c
    assert c["bad_data"] <= len(junk), (c, len(junk))


def check_mission_clock_starts_after_takeoff(f: Flight) -> None:
    """The take-off is a phase of its own on every autopilot: mission time 0 is at the first point's altitude."""
    first = f.rows[0]
    assert float(first["t_s"]) < 0.1
    assert -float(first["z_m"]) >= FIRST_ALT_M - TAKEOFF_TOL_M, f"mission started at altitude {-float(first['z_m'])}"


@pytest.mark.timeout(300)
def test_px4_flies_the_mission_and_lands(px4_flight: Flight) -> None:
    # SIH's estimate wanders by up to 0.6 m under way in this build (../shared/AUTOPILOT_SITL.md); the app flies it
    check_mission_flown_and_landed(px4_flight, settled_rmse_max_m=0.8)


def test_px4_link_counts_nothing_corrupt_or_lost(px4_flight: Flight) -> None:
    check_no_corrupt_or_lost_messages(px4_flight)


def test_px4_mission_clock_starts_after_takeoff(px4_flight: Flight) -> None:
    check_mission_clock_starts_after_takeoff(px4_flight)


# -- a link cut: the app stops hearing and reaching the vehicle ------------------------------------
def cut_mid_flight(rig: Rig, run: AppRun, hover_s: float, cut_s: float) -> tuple[float, float, float]:
    """Cut the link both ways ``hover_s`` vehicle s after take-off, for ``cut_s``; (cut wall s, cut vehicle s,
    back wall s)."""
    airborne(rig)
    rig.observer.wait_vehicle_s(hover_s, 60.0)
    t_cut, v_cut = time.monotonic(), rig.observer.seen.vehicle_s
    rig.relay.cut.set()
    try:
        rig.observer.wait_vehicle_s(cut_s, 60.0)
    finally:
        rig.relay.cut.clear()
    return t_cut, v_cut, time.monotonic()


def check_app_link_failsafe(summary: dict[str, Any], exit_code: int | None, output: str) -> None:
    """The app's side of a cut: zero velocity once the position is stale, then its stale failsafe; exit 1."""
    assert exit_code == 1, output[-3000:]
    assert (summary["exit"], summary["failsafes"], summary["landed"]) == ("stale_position", ["stale_position"], False)
    assert "zero velocity" in output and "failsafe: stale_position -> hold" in output


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.timeout(240)
def test_px4_link_cut_trips_its_offboard_loss_failsafe_and_the_app_never_resumes(px4_rig: Rig, tmp_path: Path,
                                                                                 backend: str) -> None:
    rig = px4_rig
    run = rig.app(tmp_path / "app", backend)
    try:
        t_cut, v_cut, t_back = cut_mid_flight(rig, run, hover_s=6.0, cut_s=3.0)
        summary = run.finish(timeout_s=60.0)
        t_exit = time.monotonic()
    finally:
        run.kill()
    check_app_link_failsafe(summary, run.exit_code, run.output)
    obs = rig.observer
    loss_t = obs.param("COM_OF_LOSS_T")
    assert loss_t == pytest.approx(1.0)
    # PX4's own offboard-loss failsafe: COM_OF_LOSS_T after the last setpoint, out of OFFBOARD
    failsafe_v = next(v for w, v, t in obs.seen.texts if w > t_cut and "Failsafe activated" in t)
    assert loss_t - 0.1 <= failsafe_v - v_cut <= loss_t + 0.5, (v_cut, failsafe_v)
    left = next(c for c in obs.seen.changes if c.wall_s > t_cut)
    assert left.mode != "OFFBOARD" and left.armed and left.vehicle_s - v_cut <= loss_t + 1.5, left
    # the app never commands the vehicle again once the link is back (MAVSDK's Offboard plugin goes on
    # re-sending the last setpoint at 20 Hz by itself until the app closes it on its way out)
    assert rig.relay.setpoints_after(t_back if backend == "pymavlink" else t_exit) == []
    # with no RC, PX4 (COM_OBL_RC_ACT 0, position mode) then lands it by itself and disarms
    obs.wait(lambda s: not s.armed, 40.0, "PX4 landing on its own")
    assert all(c.mode != "OFFBOARD" for c in obs.seen.changes if c.wall_s > t_cut and c.armed)


# -- a second client takes the mode: the app stops commanding, the pilot keeps the vehicle --------------
def take_mode(rig: Rig, run: AppRun, mode: str, hover_s: float) -> tuple[float, dict[str, Any]]:
    """The observer switches to ``mode`` ``hover_s`` vehicle s after take-off; (wall s it saw the mode, summary)."""
    airborne(rig)
    rig.observer.wait_vehicle_s(hover_s, 60.0)
    t_ask = time.monotonic()
    assert rig.observer.set_mode(mode) == 0
    rig.observer.wait(lambda s: s.mode == mode, 10.0, mode)
    t_seen = next(c.wall_s for c in rig.observer.seen.changes if c.wall_s >= t_ask and c.mode == mode)
    return t_seen, run.finish(timeout_s=60.0)


def check_mode_taken(rig: Rig, run: AppRun, mode: str, t_seen: float, summary: dict[str, Any]) -> None:
    """The app's side (exit 1, ``mode_taken``, not one setpoint more) and the vehicle's: still in the pilot's mode."""
    assert run.exit_code == 1, run.output[-3000:]
    assert (summary["exit"], summary["failsafes"], summary["landed"]) == (f"mode_taken:{mode}", [f"mode_taken:{mode}"],
                                                                          False)
    # setpoints stop once the app sees the mode in a HEARTBEAT (1 Hz): none a period after the observer saw it
    late = rig.relay.setpoints_after(t_seen + 1.0 * rig.wall_per_vehicle_s() + 0.3)
    assert late == [], f"{len(late)} setpoints after the mode was taken"
    rig.observer.wait_vehicle_s(2.0, 30.0)
    seen = rig.observer.seen
    assert (seen.mode, seen.armed) == (mode, True)
    assert all(c.mode == mode for c in seen.changes if c.wall_s >= t_seen)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.timeout(180)
def test_px4_mode_taken_by_a_second_client_stops_the_app_and_leaves_the_vehicle_to_it(px4_rig: Rig, tmp_path: Path,
                                                                                     backend: str) -> None:
    rig = px4_rig
    run = rig.app(tmp_path / "app", backend)
    try:
        t_seen, summary = take_mode(rig, run, "HOLD", hover_s=6.0)
    finally:
        run.kill()
    check_mode_taken(rig, run, "HOLD", t_seen, summary)
    assert -rig.observer.seen.pos_ned_m[2] > 0.5 * FIRST_ALT_M, "PX4's HOLD keeps its altitude"


# -- bounded exits on a real autopilot: a landing it does not confirm in time, a second source on the app's port --
#: a hover so short the bounded-exit tests reach their landing soon after the take-off
SHORT_HOVER = f"mission.points=[{{x_m=0.0, y_m=0.0, alt_m={FIRST_ALT_M}, hold_s=3.0}}]"
#: a landing bound far shorter than a landing from the first altitude (PX4 descends at MPC_LAND_SPEED 0.7 m/s,
#: ArduCopter at LAND_SPEED 0.5 m/s, and both detect the touch-down a second or more later)
LAND_TIMEOUT_S = 0.5


def check_land_not_confirmed(rig: Rig, run: AppRun, summary: dict[str, Any], start_wall_s: float) -> None:
    """The app's side (exit 1, the bound and what it last saw named, not landed) and the vehicle's: it goes on
    landing in its land mode by itself and disarms, and the app sent no setpoint after asking for it. The bound
    ends either wait: the mode seen in a HEARTBEAT (1 Hz), or the touch-down."""
    land = rig.ap.flavour.land_mode
    assert run.exit_code == 1, run.output[-3000:]
    assert summary["landed"] is False and summary["failsafes"] == [], summary
    bound = f"within vehicle.land_timeout_s = {LAND_TIMEOUT_S:g} s"
    assert summary["exit"].startswith((f"not landed {bound}", f"vehicle did not accept {land} {bound}")), summary
    assert "last seen:" in summary["exit"] and "the autopilot's own failsafe in charge" in run.output
    obs = rig.observer
    obs.wait(lambda s: not s.armed, 60.0 * rig.wall_per_vehicle_s() + 30.0, f"landed and disarmed in {land}")
    landing = next(c.wall_s for c in obs.seen.changes if c.wall_s > start_wall_s and c.armed and c.mode == land)
    assert rig.relay.setpoints_after(landing + 0.5) == []


@pytest.mark.timeout(180)
def test_px4_landing_not_confirmed_in_its_bound_exits_1_and_px4_lands_by_itself(px4_rig: Rig, tmp_path: Path) -> None:
    start = time.monotonic()
    run = px4_rig.app(tmp_path / "app", "pymavlink", "--set", SHORT_HOVER,
                      "--set", f"vehicle.land_timeout_s={LAND_TIMEOUT_S}")
    try:
        summary = run.finish(timeout_s=120.0)
    finally:
        run.kill()
    check_land_not_confirmed(px4_rig, run, summary, start)


def fly_beside_a_forger(rig: Rig, tmp_path: Path, backend: str, *extra: str,
                        timeout_s: float) -> tuple[AppRun, dict[str, Any], ForgerThread]:
    """The app run to its end while a forger sends PX4's own ids to the app's port from before its start."""
    forger = ForgerThread(rig.app_port, rig.ap.system_id)
    try:
        run = rig.app(tmp_path / "app", backend, *extra)
        try:
            summary = run.finish(timeout_s=timeout_s)
        finally:
            run.kill()
    finally:
        forger.stop()
    return run, summary, forger


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.timeout(180)
def test_px4_second_source_on_the_apps_port_is_refused_before_arming(px4_rig: Rig, tmp_path: Path,
                                                                     backend: str) -> None:
    """A forger claims PX4's system id on the app's port before the app starts: the app exits 1 within 90 s
    naming both sources (pymavlink: the forger's and the relay's addresses) and PX4 is never armed."""
    rig = px4_rig
    start = time.monotonic()
    run, summary, forger = fly_beside_a_forger(rig, tmp_path, backend, timeout_s=90.0)
    assert run.exit_code == 1, run.output[-3000:]
    assert summary["exit"] != "ok", summary
    # the one line naming the conflict and the setting that settles it (MAVSDK's: the pymavlink backend)
    setting = "link.vehicle_address" if backend == "pymavlink" else 'link.backend = "pymavlink"'
    lines = [line for line in run.output.splitlines() if forger.forger.address in line and setting in line]
    assert lines, run.output[-3000:]
    if backend == "pymavlink":
        assert format_address(rig.relay.app_sock.getsockname()) in lines[0], lines[0]
    assert not any(c.armed for c in rig.observer.seen.changes if c.wall_s > start)
    assert rig.relay.setpoints_after(start) == []


@pytest.mark.timeout(180)
def test_px4_with_vehicle_address_flies_and_lands_beside_a_second_source(px4_rig: Rig, tmp_path: Path) -> None:
    rig = px4_rig
    relay = format_address(rig.relay.app_sock.getsockname())
    run, summary, forger = fly_beside_a_forger(rig, tmp_path, "pymavlink", "--set", SHORT_HOVER,
                                               "--set", f'link.vehicle_address="{relay}"', timeout_s=120.0)
    assert run.exit_code == 0, run.output[-3000:]
    assert (summary["exit"], summary["landed"]) == ("ok", True), summary
    assert summary["counters"].get("foreign_source", 0) > 0 and forger.forger.sent > 100, summary["counters"]
    assert all(abs(float(r["x_m"])) < 1.0 for r in control_rows(tmp_path / "app")), "flew on the forger's word"


# -- ArduCopter: one instance for all (its EKF takes ~40 s), landed after each test ---------------------
@pytest.mark.timeout(300)
def test_ardupilot_flies_the_mission_and_lands(apm_flight: Flight) -> None:
    # ArduCopter sends LOCAL_POSITION_NED only once its EKF can arm, so the app's first try is accepted
    check_mission_flown_and_landed(apm_flight, settled_rmse_max_m=0.3)


def test_ardupilot_link_counts_nothing_corrupt_or_lost(apm_flight: Flight) -> None:
    check_no_corrupt_or_lost_messages(apm_flight)


def test_ardupilot_mission_clock_starts_after_takeoff(apm_flight: Flight) -> None:
    check_mission_clock_starts_after_takeoff(apm_flight)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.timeout(240)
def test_ardupilot_link_cut_keeps_it_hovering_in_guided_and_the_app_never_resumes(apm_rig: Rig, tmp_path: Path,
                                                                                  backend: str) -> None:
    rig, obs = apm_rig, apm_rig.observer
    obs.wait(lambda s: not s.armed, 60.0, "disarmed before the flight")
    guid_timeout_s = obs.param("GUID_TIMEOUT")
    run = rig.app(tmp_path / "app", backend)
    try:
        t_cut, v_cut, t_back = cut_mid_flight(rig, run, hover_s=4.0, cut_s=guid_timeout_s + 3.0)
        summary = run.finish(timeout_s=60.0)
        t_exit = time.monotonic()
        obs.wait_vehicle_s(2.0, 30.0)
        t_end = time.monotonic()
        check_app_link_failsafe(summary, run.exit_code, run.output)
        # ArduCopter's GUIDED timeout stops the vehicle where it is; no mode change, it stays armed and airborne
        after_cut = [c for c in obs.seen.changes if c.wall_s > t_cut]
        assert all(c.mode == "GUIDED" and c.armed for c in after_cut), after_cut
        assert max_drift_m(obs.seen.track, t_cut, t_end) < 0.5
        still = [v for w, vs, _, v in obs.seen.track if vs > v_cut + guid_timeout_s + 1.0 and w <= t_end]
        assert still and max(max(abs(x) for x in v) for v in still) < 0.15
        assert -obs.seen.pos_ned_m[2] > 0.5 * FIRST_ALT_M
        assert rig.relay.setpoints_after(t_back if backend == "pymavlink" else t_exit) == []
    finally:
        run.kill()
        land_and_wait(rig)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.timeout(240)
def test_ardupilot_mode_taken_by_a_second_client_stops_the_app_and_leaves_the_vehicle_to_it(
        apm_rig: Rig, tmp_path: Path, backend: str) -> None:
    rig = apm_rig
    rig.observer.wait(lambda s: not s.armed, 60.0, "disarmed before the flight")
    run = rig.app(tmp_path / "app", backend)
    try:
        t_seen, summary = take_mode(rig, run, "LOITER", hover_s=4.0)
        # LOITER flies the pilot's sticks: with the SITL's RC throttle low, ArduCopter descends (and lands)
        check_mode_taken(rig, run, "LOITER", t_seen, summary)
    finally:
        run.kill()
        land_and_wait(rig)


@pytest.mark.timeout(240)
def test_ardupilot_landing_not_confirmed_in_its_bound_exits_1_and_it_lands_by_itself(apm_rig: Rig,
                                                                                      tmp_path: Path) -> None:
    rig = apm_rig
    rig.observer.wait(lambda s: not s.armed, 60.0, "disarmed before the flight")
    start = time.monotonic()
    run = rig.app(tmp_path / "app", "pymavlink", "--set", SHORT_HOVER,
                  "--set", f"vehicle.land_timeout_s={LAND_TIMEOUT_S}")
    try:
        summary = run.finish(timeout_s=150.0)
        check_land_not_confirmed(rig, run, summary, start)
    finally:
        run.kill()
        land_and_wait(rig)


# -- a swarm: three PX4 instances flown by one app process -------------------------------------------
#: the swarm's PX4 instances (multi-vehicle convention: system id 1 + i, binds 14580 + i, streams to 14540 + i);
#: other jobs on this machine use instances 1 and 2
SWARM_INSTANCES = (5, 6, 7)
#: their homes, a row running east this far apart (m), and the hover's altitude (m) and length (vehicle s)
SWARM_SPACING_M, SWARM_ALT_M, SWARM_HOVER_S = 4.0, 1.0, 10.0


def least_separation_seen_m(rigs: list[Rig], t0_wall_s: float, t1_wall_s: float) -> float:
    """Least distance (m) between any two vehicles as their observers saw them from ``t0_wall_s`` to ``t1_wall_s``:
    vehicle k's LOCAL_POSITION_NED plus its SIH home (k x SWARM_SPACING_M east; one flat ground, so no vertical
    offset), the others' tracks interpolated to vehicle 0's sample times."""
    def track(k: int) -> tuple[np.ndarray, np.ndarray]:
        t = [(w, p) for w, _, p, _ in rigs[k].observer.seen.track if t0_wall_s <= w <= t1_wall_s]
        assert len(t) > 10, f"vehicle {k}: {len(t)} positions seen"
        return np.array([w for w, _ in t]), np.array([p for _, p in t]) + [0.0, k * SWARM_SPACING_M, 0.0]

    tracks = [track(k) for k in range(len(rigs))]
    at = tracks[0][0]
    pos = [np.column_stack([np.interp(at, w, p[:, a]) for a in range(3)]) for w, p in tracks]
    return min(float(np.linalg.norm(pos[a] - pos[b], axis=1).min())
               for a in range(len(pos)) for b in range(a + 1, len(pos)))


@pytest.fixture
def px4_swarm(tmp_path: Path) -> Iterator[list[Rig]]:
    """Three PX4 SIH processes on instances 5-7, homes 4 m apart eastwards, each behind its relay; the relays
    send to three consecutive free ports, the swarm's ``--url`` and the next two."""
    build = px4_build()
    base = free_udp_ports(len(SWARM_INSTANCES))
    rigs: list[Rig] = []
    try:
        for k, n in enumerate(SWARM_INSTANCES):
            ap = px4_process(build, tmp_path / f"px4-{n}", PX4_SPEED, instance=n,
                             home_deg=sih_home_east_of(k * SWARM_SPACING_M))
            rigs.append(open_rig(ap, base + k))
        yield rigs
    finally:
        for rig in rigs:
            close_rig(rig)


@pytest.mark.timeout(180)
def test_px4_swarm_of_three_instances_flies_from_one_app_process_and_lands(px4_swarm: list[Rig],
                                                                           tmp_path: Path) -> None:
    rigs = px4_swarm
    for rig in rigs:
        rig.observer.wait(lambda s: s.vehicle_s >= PX4_SETTLED_S, 60.0, f"PX4 at {PX4_SETTLED_S:g} s")
    start = time.monotonic()
    run = AppRun(["-c", "configs/px4-sitl.toml", "--vehicles", str(len(rigs)),
                  "--url", f"udpin://127.0.0.1:{rigs[0].app_port}",
                  "--set", 'swarm.formation="line"', "--set", f"swarm.spacing_m={SWARM_SPACING_M}",
                  "--set", f"mission.points=[{{x_m=0.0, y_m=0.0, alt_m={SWARM_ALT_M}, hold_s={SWARM_HOVER_S}}}]"],
                 tmp_path / "app")
    run.start()
    try:
        summary = run.finish(timeout_s=120.0)
    finally:
        run.kill()
    assert run.exit_code == 0, run.output[-4000:]
    assert (summary["exit"], summary["landed"], summary["separation_holds"]) == ("ok", True, 0), summary
    vehicles = summary["vehicles"]
    assert [v["system_id"] for v in vehicles] == [r.ap.system_id for r in rigs] == [1 + n for n in SWARM_INSTANCES]
    for v in vehicles:
        assert (v["exit"], v["failsafes"], v["landed"]) == ("ok", [], True), v
        assert v["mission_time_s"] >= SWARM_HOVER_S - 0.5
        assert v["loop_rate_hz"] >= 90.0, v
        assert all(r is not None and r < 0.8 for r in v["rmse_settled_m"].values()), v["rmse_settled_m"]
    # the common frame: the homes PX4 reported, a row 4 m apart eastwards (SIH_LOC_* are float32: 0.07 m east),
    # horizontally only: their altitudes (SIH's GPS, 0.5 m of noise, when EKF2 took its origin) differed by up to
    # 1 m, so each vehicle's altitudes are above its own home, and all take off to the mission's 1 m
    homes = [v["home_offset_ned_m"] for v in vehicles]
    for a, b in zip(homes, homes[1:]):
        assert math.dist(a[:2], b[:2]) == pytest.approx(SWARM_SPACING_M, abs=0.5), homes
        assert b[1] - a[1] > 0.0 and b[2] == 0.0, homes
    assert [v["takeoff"]["alt_m"] for v in vehicles] == pytest.approx([SWARM_ALT_M] * len(rigs))
    assert summary["min_separation_m"] > 2.0
    for rig in rigs:
        seen = rig.observer.seen
        rig.observer.wait(lambda o: not o.armed, 3.0, "disarmed after the landing")  # its HEARTBEAT comes at 1 Hz
        # armed in OFFBOARD, then PX4's LAND: the app's last setpoint reached it before its LAND command did
        assert next(c.mode for c in seen.changes if c.wall_s > start and c.armed) == "OFFBOARD", seen.changes
        landing = next(c.wall_s for c in seen.changes if c.wall_s > start and c.mode == rig.ap.flavour.land_mode)
        assert rig.relay.setpoints_after(start), "no setpoint reached the vehicle"
        assert rig.relay.setpoints_after(landing) == []
    # the same from outside: PX4's own positions on its GCS link, each about its SIH home, while all are armed
    # (disarmed on the ground, EKF2's position wanders by half a metre)
    armed = [[c.wall_s for c in r.observer.seen.changes if c.wall_s > start and c.armed] for r in rigs]
    disarmed = [[c.wall_s for c in r.observer.seen.changes if c.wall_s > a[0] and not c.armed] for r, a in
                zip(rigs, armed)]
    assert all(armed) and all(disarmed), [r.observer.seen.changes for r in rigs]
    seen_m = least_separation_seen_m(rigs, max(a[0] for a in armed), min(d[0] for d in disarmed))
    assert seen_m > 2.0
    print(f"swarm of {len(rigs)} PX4: least separation {summary['min_separation_m']:.2f} m (PX4's own positions "
          f"{seen_m:.2f} m), loop {summary['loop_rate_hz']:.1f} Hz, latency p50 / p99 "
          f"{summary['latency_us']['p50']:.0f} / {summary['latency_us']['p99']:.0f} us; RMSE x/y/z m " + ", ".join(
              "/".join(f"{v['rmse_m'][a]:.3f}" for a in "xyz") for v in vehicles))
