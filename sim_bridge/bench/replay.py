"""``python -m sim_bridge.bench.replay OUT``: a recorded closed loop of the app's path, to prove a speed change
changes no number.

The app's default config flies its mission (Case 1's hover points) for ``--ticks`` control steps (1100 by
default) through its :class:`~esaf2c_offboard.control.path.ControlPath` (delay compensation, the online
estimate, the three ESAF2C axes, the shaping) on the SITL's plant (:class:`~sim_bridge.autopilot.plant.Quadrotor`,
gusts on, seed 0), each step also through the recorder's parts (the CSV row of :class:`~esaf2c_offboard.log.
FlightLog` and :class:`~esaf2c_offboard.log.FlightSummary`). OUT gets one line per step (every number the path
and the controllers give, as ``repr``), then the CSV log's lines (its ``wall_s`` column is the step's index, not
a clock) and the summary. Run it on two checkouts and compare the files byte for byte (``cmp``): deterministic
code that was only made faster writes the same file.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

from esaf2c_offboard.config import controller_params, load_config
from esaf2c_offboard.control import AXES, controller_from_config
from esaf2c_offboard.control.path import ControlPath
from esaf2c_offboard.log import FlightLog, FlightSummary, Sample
from esaf2c_offboard.mission import Mission
from sim_bridge.autopilot.plant import Quadrotor
from sim_bridge.world.environment import load_environment
from sim_bridge.world.params import load_vehicle_params


def record(ticks: int) -> list[str]:
    """The replay's lines (see the module docstring)."""
    cfg = load_config(None, [])
    dt = 1.0 / cfg.loop.rate_hz
    controllers = [controller_from_config(controller_params(cfg, a), a) for a in AXES]
    path = ControlPath(cfg.loop.path_settings(cfg.vehicle.velocity_limits(), cfg.vehicle.max_accel_mps2),
                       controllers)
    env = load_environment()
    env = dataclasses.replace(env, wind=dataclasses.replace(env.wind, gusts_enabled=True))
    start = (0.0, 0.0, -1.0)
    quad = Quadrotor(load_vehicle_params(), env, 0, start)
    mission = Mission(cfg.mission, start)
    changes = mission.change_times_s
    summary = FlightSummary(change_times_s=changes, first_target_ned_m=mission.reference(0.0)[0],
                            first_segment_end_s=changes[1] if len(changes) > 1 else mission.duration_s,
                            settle_s=cfg.log.settle_s)
    lines: list[str] = []
    with tempfile.TemporaryDirectory() as tmp:
        csv = Path(tmp) / "replay.csv"
        flight_log = FlightLog(csv, keep_samples=False)
        applied = (0.0, 0.0, 0.0)
        for k in range(ticks):
            t = k * dt
            pos, vel = quad.measured_pos_ned_m(), quad.vel_ned_mps
            out = path.step(t, pos, vel, t, mission.reference, dt, estimate=False)
            path.estimate()
            states = [c.state for c in controllers]
            lines.append(repr((out, [(s.s, s.u, s.params, s.adapting) for s in states], path.model)))
            sample = Sample(t_s=t, wall_s=float(k), phase="control", pos=pos, vel=vel, ref=out.ref, e=out.e,
                            edot=out.edot, s=(states[0].s, states[1].s, states[2].s), u_raw=out.u_raw, u=out.u,
                            params=(states[0].params, states[1].params, states[2].params), failsafe="",
                            latency_us=100.0 + k % 7, u_ff=out.u_ff)
            flight_log.add(sample)
            summary.add(sample)
            applied = out.u
            quad.step(applied, dt)
        flight_log.close()
        lines += csv.read_text(encoding="utf-8").splitlines()
    result = summary.result(rate_hz=cfg.loop.rate_hz, counters={}, missed_deadlines=0, failsafe=None, landed=True,
                            exit_reason="ok", controller=cfg.controller.name, autopilot="px4")
    lines.append(json.dumps(result, sort_keys=True))
    return lines


def main(argv: list[str] | None = None) -> int:
    """Write the replay to OUT."""
    parser = argparse.ArgumentParser(prog="python -m sim_bridge.bench.replay", description=__doc__.split("\n")[0])
    parser.add_argument("out", type=Path, help="file to write")
    parser.add_argument("--ticks", type=int, default=1100, help="control steps (default 1100)")
    args = parser.parse_args(argv)
    args.out.write_text("\n".join(record(args.ticks)) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
