"""The figure-8 (or the step) flown on a real autopilot by its own position controller and by the app, in one
sitting (opt-in).

    python tests/autopilot_tracking.py --px4 PX4_BUILD_DIR --ardupilot ARDUPILOT_SRC_DIR [--wind-mps 2] [--out DIR]
        [--mission figure8|step] [--controllers own,esaf2c,pid] [--set KEY=VALUE ...]

For each autopilot given (PX4 SIH: ``.../build/px4_sitl_default``; ArduCopter SITL: the source folder that holds
``build/sitl/bin/arducopter``) one autopilot process flies, one after the other, the app's default figure-8
(``mission.kind = "figure8"``: 2.4 x 1.2 m, 14 s a lap, three laps, peak 0.76 m/s):

- ``own``: the autopilot's own position controller, given the trajectory's position, velocity and acceleration
  at 50 Hz in SET_POSITION_TARGET_LOCAL_NED (PX4 OFFBOARD, ArduCopter GUIDED), from a pymavlink client;
- ``esaf2c`` and ``pid``: the app (``esaf2c-offboard``, its shipped SITL config for that autopilot).

Every flight starts where its take-off hands over, as the app's does: when NAV_TAKEOFF (PX4: the own controller's
hover target) is within ``TAKEOFF_TOL_M`` of 1 m, the trajectory placed at that north and east; each is scored
the same way: the RMSE per NED axis (eq. 35) of each LOCAL_POSITION_NED against the trajectory at that sample's
mission time, over the whole trajectory and its final hold. Decision: the own controller starts from the same
hand-over as the app, not from a settled hover, since the climb's last 0.15 m is otherwise most of the app's z
score and none of the own controller's. Decision: the app's score is recomputed from its flight log against the
mission's own reference, not read from its summary, whose reference runs one dead time ahead (the control
path's prediction), so both controllers are held to the same reference. ArduCopter flies in
wind (SIM_WIND_SPD ``--wind-mps`` from 45 deg, SIM_WIND_TURB 1, SIM_WIND_T 1); SIH has no wind model.
On PX4 SIH, EKF2 is first told the sensor noise SIH adds (:data:`PX4_SIH_EKF2`). Decision: every score is against
LOCAL_POSITION_NED, the estimate each controller flies on, not SIH's truth, which none of them can see.

``--mission step``: the default mission of the autopilot's shipped config instead (its hover points, the step),
the own controller given the reference's position at 50 Hz from the moment NAV_TAKEOFF is within 0.15 m of the
first point's altitude (the app's take-off ends there too); scored over the mission, and settled skipping
``log.settle_s`` after each change and the reference's lead before the next as the app's summary does, with the
settled z error split at 1 Hz into its slow wander and its fast noise (RMS of each part), and how long the step
rings per axis (:func:`ring_times`).
Prints a Markdown table and writes ``OUT/tracking.json``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as dialect
from scipy.signal import butter, sosfiltfilt

from esaf2c_offboard.config import load_config
from esaf2c_offboard.mission import Mission
from esaf2c_offboard.mission.config import MissionConfig
from real_autopilots import (
    AppRun,
    AutopilotProcess,
    Observer,
    Relay,
    ardupilot_process,
    free_udp_port,
    px4_process,
)

HOVER_ALT_M = 1.0
RATE_HZ = 50.0
#: PX4 refuses to arm for its first seconds ("Resolve system health failures first")
PX4_SETTLED_S = 12.0
#: every flight's take-off ends this close under its first altitude (the app's ``vehicle.takeoff_tolerance_m``)
TAKEOFF_TOL_M = 0.15
#: the settled z error is split here into its slow wander and its fast noise, Hz
SPLIT_HZ = 1.0
#: a step has settled once its error stays within this share of the step's size (the 5 % settling band), or
#: within ``MIN_BAND_M`` where that is wider: the hover's own wander in the wind (settled RMS up to 1 cm) must not
#: count as ringing
SETTLE_BAND, MIN_BAND_M = 0.05, 0.02
#: a change steps an axis when the error it opens there is at least this, m
MIN_STEP_M = 0.1
#: position, velocity and acceleration used (as acceleration, not force); yaw and yaw rate ignored
TYPE_MASK = dialect.POSITION_TARGET_TYPEMASK_YAW_IGNORE | dialect.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE


def figure8(start_ned_m: tuple[float, float, float]) -> Mission:
    """The app's default figure-8 about ``start_ned_m`` (the app's own mission code: one definition)."""
    return Mission(MissionConfig(kind="figure8"), start_ned_m)


def app_config(ap: AutopilotProcess) -> str:
    """The app's shipped config for this autopilot."""
    return "configs/px4-sitl.toml" if ap.flavour.name == "px4" else "configs/ardupilot-sitl.toml"


def step_mission(ap: AutopilotProcess) -> Mission:
    """The default mission of the app's shipped config for ``ap`` (hover points in the local frame)."""
    return Mission(load_config(app_config(ap)).mission, (0.0, 0.0, 0.0))


def settled_windows(ap: AutopilotProcess) -> tuple[float, float]:
    """What the app's summary skips after and before each change on ``ap`` (s): ``log.settle_s`` and the
    reference's lead, ``loop.reference_lead_s``, of the app's shipped config."""
    cfg = load_config(app_config(ap))
    return cfg.log.settle_s, cfg.loop.reference_lead_s


def rmse_per_axis(mission: Mission, t_s: np.ndarray, pos_ned_m: np.ndarray) -> list[float]:
    """RMSE (m) per NED axis of the positions against the mission's reference at their mission times."""
    keep = (t_s >= 0.0) & (t_s <= mission.duration_s)
    ref = np.array([mission.reference(float(t))[0] for t in t_s[keep]])
    return [float(v) for v in np.sqrt(np.mean((pos_ned_m[keep] - ref) ** 2, axis=0))]


def step_scores(mission: Mission, t_s: np.ndarray, pos_ned_m: np.ndarray, settle_s: float,
                lead_s: float = 0.0) -> dict[str, Any]:
    """The step's RMSE and settled RMSE per NED axis (m), and the settled z error's RMS below and above
    ``SPLIT_HZ`` (m; each settled window resampled at 50 Hz, its mean kept in the slow part, split by a zero-phase
    4th-order Butterworth filter, the windows pooled), and how long each axis rings (:func:`ring_times`).

    Settled skips ``settle_s`` after each change and ``lead_s`` before the next one, as the app's summary does
    (``loop.reference_lead_s``: the app's control path flies its reference up to that far ahead, so it leaves for
    the next point before the change). Decision: the same windows for every flight, the own controller's too, so
    they are scored alike."""
    keep = (t_s >= 0.0) & (t_s <= mission.duration_s)
    t, pos = t_s[keep], pos_ned_m[keep]
    err = pos - np.array([mission.reference(float(x))[0] for x in t])
    changes = np.array(mission.change_times_s)
    k = np.searchsorted(changes, t, side="right") - 1
    since = t - changes[k]
    before_next = np.where(k + 1 < len(changes), changes[np.minimum(k + 1, len(changes) - 1)] - t, np.inf)
    settled = (since >= settle_s) & (before_next > lead_s)
    bounds = [*(c - lead_s for c in changes[1:]), mission.duration_s]
    slow: list[np.ndarray] = []
    fast: list[np.ndarray] = []
    sos = butter(4, SPLIT_HZ, fs=RATE_HZ, output="sos")
    for c0, c1 in zip(changes, bounds):
        grid = np.arange(c0 + settle_s, c1, 1.0 / RATE_HZ)
        if len(grid) < 50:
            continue
        z = np.interp(grid, t, err[:, 2])
        low = sosfiltfilt(sos, z)
        slow.append(low)
        fast.append(z - low)
    rms = [float(np.sqrt(np.mean(np.concatenate(part) ** 2))) if part else math.nan for part in (slow, fast)]
    return {"rmse_m": [float(v) for v in np.sqrt(np.mean(err ** 2, axis=0))],
            "settled_m": [float(v) for v in np.sqrt(np.mean(err[settled] ** 2, axis=0))],
            "settled_z_slow_fast_m": rms, "ring_s": ring_times(t, err, changes, bounds), "samples": int(len(t))}


def ring_times(t_s: np.ndarray, err_m: np.ndarray, changes: np.ndarray, ends: list[float]) -> list[float | None]:
    """Per NED axis, how long the first change that steps it rings (s): from the error's first entry into the
    settling band (``SETTLE_BAND`` of the step, at least ``MIN_BAND_M``) to its last exit from it before the
    window's end (``ends``: the next change, less the reference's lead in :func:`step_scores`; 0 when it never
    leaves again; the window's length when it never settles). Decision: counted from the
    first arrival, not from the change, so the approach at the velocity limit (a second or more for the step's
    metre) is not counted as ringing; None where no change opens an error of ``MIN_STEP_M`` on the axis (a
    flight that takes off at its first point)."""
    out: list[float | None] = []
    for axis in range(3):
        ring: float | None = None
        for c0, c1 in zip(changes, ends):
            inside = (t_s >= c0) & (t_s < c1)
            if not inside.any():
                continue
            e = np.abs(err_m[inside, axis])
            if e[0] < MIN_STEP_M:
                continue
            t, band = t_s[inside], max(SETTLE_BAND * e[0], MIN_BAND_M)
            arrived = np.flatnonzero(e <= band)
            if arrived.size == 0:
                ring = float(c1 - c0)
            else:
                left = np.flatnonzero(e[arrived[0]:] > band)
                back = min(arrived[0] + left[-1] + 1, len(t) - 1) if left.size else arrived[0]
                ring = float(t[back] - t[arrived[0]])
            break
        out.append(ring)
    return out


class OwnController:
    """A pymavlink client that flies the figure-8 with the autopilot's own position controller."""

    def __init__(self, ap: AutopilotProcess, url: str, csv_path: Path | None = None, step: bool = False) -> None:
        self.ap = ap
        self.csv_path = csv_path
        self.step = step
        self.conn = mavutil.mavlink_connection(url, source_system=250, source_component=191, dialect="ardupilotmega")
        self.pos: tuple[float, float, float] | None = None
        self.vehicle_s = 0.0
        self.mode = ""
        self.armed = False
        self.track: list[tuple[float, float, float, float]] = []
        self.texts: list[str] = []
        self._next_heartbeat_s = 0.0

    def pump(self, duration_s: float = 0.0) -> None:
        """Read what arrived (for ``duration_s`` wall seconds at least)."""
        end = time.monotonic() + duration_s
        while True:
            if time.monotonic() >= self._next_heartbeat_s:   # PX4 arms and talks only to a link it hears
                self.conn.mav.heartbeat_send(dialect.MAV_TYPE_GCS, dialect.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                self._next_heartbeat_s = time.monotonic() + 1.0
            msg = self.conn.recv_match(blocking=True, timeout=0.005)
            if msg is not None and msg.get_srcSystem() == self.ap.system_id and msg.get_srcComponent() == 1:
                kind = msg.get_type()
                if kind == "LOCAL_POSITION_NED":
                    self.vehicle_s, self.pos = msg.time_boot_ms / 1000.0, (msg.x, msg.y, msg.z)
                    self.track.append((self.vehicle_s, msg.x, msg.y, msg.z))
                elif kind == "STATUSTEXT":
                    self.texts.append(str(msg.text))
                elif kind == "HEARTBEAT":
                    self.mode = self.ap.flavour.mode_name(int(msg.custom_mode))
                    self.armed = bool(msg.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED)
            if msg is None and time.monotonic() >= end:
                return

    def until(self, pred: Any, timeout_s: float, what: str, send: Any = None, ask: Any = None) -> None:
        """Pump (``send()`` at 50 Hz, ``ask()`` at 1 Hz) until ``pred()``; RuntimeError naming ``what`` after
        ``timeout_s`` wall seconds."""
        end = time.monotonic() + timeout_s
        next_ask = 0.0
        while not pred():
            now = time.monotonic()
            if now > end:
                raise RuntimeError(f"{what} not reached within {timeout_s:g} s (mode {self.mode}, armed {self.armed}, "
                                   f"position {self.pos}, last texts {self.texts[-3:]})")
            if send is not None:
                send()
            if ask is not None and now >= next_ask:
                ask()
                next_ask = now + 1.0
            self.pump(1.0 / RATE_HZ)

    def command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(self.ap.system_id, 1, command, 0, *p)

    def target(self, pos: Any, vel: Any = (0.0, 0.0, 0.0), acc: Any = (0.0, 0.0, 0.0)) -> None:
        """One SET_POSITION_TARGET_LOCAL_NED (NED m, m/s, m/s^2; yaw held)."""
        self.conn.mav.set_position_target_local_ned_send(
            0, self.ap.system_id, 1, dialect.MAV_FRAME_LOCAL_NED, TYPE_MASK, *map(float, pos), *map(float, vel),
            *map(float, acc), 0.0, 0.0)

    def fly(self) -> dict[str, Any]:
        """Take off towards the hover, fly the figure-8 (or the step) from the hand-over, land; the scores."""
        fl = self.ap.flavour
        self.until(lambda: self.mode != "", 60.0, "a HEARTBEAT")
        self.command(dialect.MAV_CMD_SET_MESSAGE_INTERVAL, dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1e6 / RATE_HZ)
        self.until(lambda: self.pos is not None and self.vehicle_s >= (PX4_SETTLED_S if fl.name == "px4" else 0.0),
                   120.0, "a settled position")
        assert self.pos is not None
        x0, y0, _ = self.pos
        hover = (x0, y0, -HOVER_ALT_M)
        if fl.name == "px4":
            self.until(lambda: self.mode == fl.offboard_mode and self.armed, 60.0, "OFFBOARD and armed",
                       send=lambda: self.target(hover), ask=lambda: (
                           self.command(dialect.MAV_CMD_DO_SET_MODE, *fl.mode_params(fl.offboard_mode)),
                           self.command(dialect.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)))
        else:
            self.until(lambda: self.mode == fl.offboard_mode and self.armed, 90.0, "GUIDED and armed", ask=lambda: (
                self.command(dialect.MAV_CMD_DO_SET_MODE, *fl.mode_params(fl.offboard_mode)),
                self.command(dialect.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)))
            self.command(dialect.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, HOVER_ALT_M)
        if self.step:
            return self.fly_step(hover)
        self.until(lambda: self.pos is not None and -self.pos[2] >= HOVER_ALT_M - TAKEOFF_TOL_M, 60.0,
                   "the hover altitude", send=lambda: self.target(hover) if fl.name == "px4" else None)
        assert self.pos is not None
        mission = figure8((self.pos[0], self.pos[1], -HOVER_ALT_M))
        traj = mission.trajectory
        assert traj is not None
        t0 = self.vehicle_s
        start = len(self.track)

        def send() -> None:
            p, v, a = traj.state(np.array(self.vehicle_s - t0))
            self.target(p + mission.offset_ned_m, v, a)

        self.until(lambda: self.vehicle_s - t0 >= mission.duration_s, mission.duration_s * 3.0 + 30.0,
                   "the trajectory's end", send=send)
        t, pos = self.land(t0, start)
        return {"rmse_m": rmse_per_axis(mission, t, pos), "samples": len(t)}

    def fly_step(self, hover: tuple[float, float, float]) -> dict[str, Any]:
        """The shipped config's default mission after the take-off (module docstring); its step scores."""
        mission = step_mission(self.ap)
        alt0 = -mission.first_target_ned_m[2]
        self.until(lambda: self.pos is not None and -self.pos[2] >= alt0 - TAKEOFF_TOL_M, 60.0,
                   "the first point's altitude",
                   send=lambda: self.target(hover) if self.ap.flavour.name == "px4" else None)
        t0 = self.vehicle_s
        start = len(self.track)

        def send() -> None:
            pos, vel = mission.reference(self.vehicle_s - t0)
            self.target(pos, vel)

        self.until(lambda: self.vehicle_s - t0 >= mission.duration_s, mission.duration_s * 3.0 + 30.0,
                   "the mission's end", send=send)
        t, pos = self.land(t0, start)
        return step_scores(mission, t, pos, *settled_windows(self.ap))

    def land(self, t0: float, start: int) -> tuple[np.ndarray, np.ndarray]:
        """LAND and wait for the disarm; the track since ``start`` (mission time s, NED m), saved as CSV."""
        fl = self.ap.flavour
        track = np.array(self.track[start:])
        if self.csv_path is not None:
            np.savetxt(self.csv_path, np.column_stack((track[:, 0] - t0, track[:, 1:])), delimiter=",",
                       header="t_s,x_m,y_m,z_m", comments="", fmt="%.4f")
        self.command(dialect.MAV_CMD_DO_SET_MODE, *fl.mode_params(fl.land_mode))
        self.until(lambda: not self.armed, 90.0, "disarmed after LAND",
                   ask=lambda: self.command(dialect.MAV_CMD_DO_SET_MODE, *fl.mode_params(fl.land_mode)))
        self.conn.close()
        return track[:, 0] - t0, track[:, 1:]


def app_flight(ap: AutopilotProcess, app_port: int, controller: str, work_dir: Path, step: bool = False,
               extra: tuple[str, ...] = ()) -> dict[str, Any]:
    """The app flies the figure-8 (or the step) with ``controller`` and the ``--set`` overrides ``extra``; its scores
    recomputed from its log (module docstring)."""
    shape = () if step else ("--set", 'mission.kind="figure8"', "--set", f"mission.shape_alt_m={HOVER_ALT_M}")
    sets = tuple(a for kv in extra for a in ("--set", kv))
    run = AppRun(["-c", app_config(ap), "--url", f"udpin://127.0.0.1:{app_port}", "--controller", controller,
                  *shape, *sets], work_dir)
    run.start()
    try:
        summary = run.finish(timeout_s=300.0)
    finally:
        run.kill()
    (log,) = sorted(work_dir.glob("flight-*.csv"))[-1:]
    with log.open(newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["phase"] == "control"]
    t = np.array([float(r["t_s"]) for r in rows])
    pos = np.array([[float(r["x_m"]), float(r["y_m"]), float(r["z_m"])] for r in rows])
    if step:
        scores = step_scores(step_mission(ap), t, pos, *settled_windows(ap))
        return {**scores, "summary_settled_m": summary.get("rmse_settled_m"), "exit": summary.get("exit"),
                "exit_code": run.exit_code}
    first_ref = (float(rows[0]["x_ref_m"]), float(rows[0]["y_ref_m"]), float(rows[0]["z_ref_m"]))
    mission = figure8((first_ref[0], first_ref[1], -HOVER_ALT_M))   # the reference starts at rest at its start
    return {"rmse_m": rmse_per_axis(mission, t, pos), "summary_rmse_m": summary.get("rmse_m"),
            "exit": summary.get("exit"), "exit_code": run.exit_code, "samples": len(rows)}


def set_wind(observer: Observer, wind_mps: float) -> None:
    """ArduCopter's SITL wind: ``wind_mps`` from 45 deg, turbulence 1, SIM_WIND_T 1."""
    for name, value in (("SIM_WIND_SPD", wind_mps), ("SIM_WIND_DIR", 45.0), ("SIM_WIND_TURB", 1.0),
                        ("SIM_WIND_T", 1.0)):
        observer.set_param(name, value)


#: PX4 SIH adds accelerometer and gyro noise far above what EKF2's defaults assume (0.35 m/s^2, 0.015 rad/s);
#: its local position is then not self-consistent and drifts, whoever flies. EKF2 is told the noise SIH adds
#: before any flight, the same for the autopilot's own controller and the app's.
PX4_SIH_EKF2 = (("EKF2_ACC_NOISE", 1.0), ("EKF2_GYR_NOISE", 0.09))


def fly_autopilot(ap: AutopilotProcess, out: Path, wind_mps: float, controllers: list[str], step: bool = False,
                  extra: tuple[str, ...] = ()) -> dict[str, Any]:
    """``controllers`` (own, esaf2c, pid, ...), one after the other, on one autopilot process; a name repeated
    flies again (its results as ``name#2`` ...)."""
    app_port = free_udp_port()
    relay = Relay(ap.offboard_port, app_port)
    ap.start()
    observer = Observer(ap)
    results: dict[str, Any] = {}
    try:
        observer.wait(lambda s: s.mode != "", 60.0, "the autopilot's HEARTBEAT")
        if ap.flavour.name == "ardupilot":
            set_wind(observer, wind_mps)
        else:
            for name, value in PX4_SIH_EKF2:
                observer.set_param(name, value)
        for controller in controllers:
            observer.wait(lambda s: not s.armed, 60.0, "disarmed")
            runs = sum(k.split("#")[0] == controller for k in results)
            name = f"{controller}#{runs + 1}" if runs else controller
            tag = f"{ap.flavour.name}-{name.replace('#', '-')}"
            if controller == "own":
                own = OwnController(ap, f"udpin:127.0.0.1:{app_port}", out / f"{tag}.csv", step)
                results[name] = own.fly()
                continue
            results[name] = app_flight(ap, app_port, controller, out / tag, step, extra)
    finally:
        observer.close()
        relay.close()
        ap.stop()
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--px4", type=Path, help="PX4 build folder (.../build/px4_sitl_default)")
    parser.add_argument("--ardupilot", type=Path, help="ArduPilot source folder holding build/sitl/bin/arducopter")
    parser.add_argument("--wind-mps", type=float, default=2.0, help="ArduCopter's SIM_WIND_SPD, m/s (default 2)")
    parser.add_argument("--controllers", default="own,esaf2c,pid",
                        help="what flies, in turn: own (the autopilot's) and the app's controllers (default "
                             "own,esaf2c,pid)")
    parser.add_argument("--out", type=Path, default=None, help="folder for the logs and tracking.json")
    parser.add_argument("--mission", choices=("figure8", "step"), default="figure8",
                        help="the figure-8 (default) or the shipped config's default mission, the step")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a config override for the app's flights (repeatable)")
    args = parser.parse_args(argv)
    if args.px4 is None and args.ardupilot is None:
        parser.error("give --px4 and/or --ardupilot")
    out = args.out or Path(tempfile.mkdtemp(prefix="tracking-"))
    out.mkdir(parents=True, exist_ok=True)
    table: dict[str, Any] = {}
    controllers = args.controllers.split(",")
    step, extra = args.mission == "step", tuple(args.set)
    if args.px4 is not None:
        table["px4"] = fly_autopilot(px4_process(args.px4, out / "px4-run", 1.0), out, args.wind_mps, controllers,
                                     step, extra)
    if args.ardupilot is not None:
        table["ardupilot"] = fly_autopilot(ardupilot_process(args.ardupilot, out / "apm-run", 1.0), out,
                                           args.wind_mps, controllers, step, extra)
    (out / "tracking.json").write_text(json.dumps(table, indent=2))
    if step:
        print("| autopilot | controller | RMSE x / y / z (m) | settled x / y / z (m) | settled z slow / fast (m) "
              "| rings x / y / z (s) |\n|---|---|---|---|---|---|")
    else:
        print("| autopilot | controller | RMSE x / y / z (m) |\n|---|---|---|")
    for name, flights in table.items():
        for controller, r in flights.items():
            cells = [" / ".join("-" if v is None else f"{v:.3f}" for v in r[k])
                     for k in ("rmse_m", "settled_m", "settled_z_slow_fast_m", "ring_s") if k in r]
            print(f"| {name} | {controller} | " + " | ".join(cells) + " |")
    print(f"(logs in {out})", file=sys.stderr)
    return 0 if all(math.isfinite(v) for f in table.values() for r in f.values() for v in r["rmse_m"]) else 1


if __name__ == "__main__":
    sys.exit(main())
