"""``python -m sim_bridge.bench.profile {app,scalar,study}``: where one control step's time goes (cProfile).

- ``app``: ``esaf2c-offboard --sitl`` flown in this process under cProfile (the SITL a child process, as the
  CLI starts it): per control step, the telemetry parse, the pipeline's checks, the control path and its parts,
  the send, the record and the online estimate, and the asyncio loop around them.
- ``scalar``: the study's scalar path (what ``sim_realtime_factor`` times: one vehicle, three ESAF2C axes, the
  disturbance case) under cProfile: the control path and the plant per step.
- ``study``: one task of ``esaf2c-study run`` (the disturbance case, four controllers, ``--seeds`` vehicles each,
  one batched path and plant) under cProfile: per lockstep step.

Each part's figure is its cumulative time per step (us) and its share of the step (%), the step being the first
row's (``tick`` of the flight, the whole closed loop). The profiler's clock is the wall clock (a CPU-time clock
is a system call per reading and would triple every figure), so run it on a quiet machine; the process's CPU
time per step is printed beside. With uvloop the ``sendto`` happens inside its transport, out of the profiler's
sight: ``app -- --event-loop asyncio`` shows it. cProfile adds a
near-constant cost per Python call, so parts made of many small calls read high; the shares locate the cost,
the bench's figures measure it.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any


def _key(fn: Callable[..., Any]) -> tuple[str, int, str]:
    """cProfile's key of a Python function: (file, first line, name)."""
    code = getattr(fn, "__code__", None) or fn.__func__.__code__  # type: ignore[attr-defined]
    return code.co_filename, code.co_firstlineno, code.co_name


def _builtin_key(name: str) -> tuple[str, int, str]:
    """cProfile's key of a C method such as ``sendto`` of a socket."""
    return "~", 0, name


def table(stats: pstats.Stats, parts: list[tuple[str, tuple[str, int, str], int]], steps: int,
          whole: tuple[str, int, str]) -> str:
    """A Markdown table: per part its calls per step, cumulative us per step and share of ``whole``'s."""
    raw: dict[tuple[str, int, str], Any] = stats.stats  # type: ignore[attr-defined]
    total = raw[whole][3] if whole in raw else 0.0
    lines = ["| part | calls / step | us / step | % of the step |", "|---|---:|---:|---:|"]
    for label, key, depth in parts:
        if key not in raw:
            lines.append(f"| {'&nbsp;' * 4 * depth}{label} | 0 | - | - |")
            continue
        calls, cum = raw[key][1], raw[key][3]
        share = 100.0 * cum / total if total else 0.0
        per_step = f"{calls / steps:.2f}" if calls >= steps / 100 else "once"
        lines.append(f"| {'&nbsp;' * 4 * depth}{label} | {per_step} | {1e6 * cum / steps:.1f} | {share:.1f} |")
    return "\n".join(lines)


def top(stats: pstats.Stats, n: int) -> str:
    """The ``n`` functions of most own time (cProfile's ``tottime``), for what the table's parts leave out."""
    raw: dict[tuple[str, int, str], Any] = stats.stats  # type: ignore[attr-defined]
    rows = sorted(raw.items(), key=lambda kv: kv[1][2], reverse=True)[:n]
    return "\n".join(f"  {1e3 * v[2]:9.1f} ms  {v[1]:8d} calls  {Path(f).name}:{line}({name})"
                     for (f, line, name), v in rows)


def _top(stats: pstats.Stats, n: int) -> str:
    """:func:`top` under a heading, or "" for ``n`` 0."""
    return f"\n\nthe {n} functions of most own CPU time:\n{top(stats, n)}" if n > 0 else ""


def _profiled(fn: Callable[[], Any]) -> tuple[pstats.Stats, Any, float]:
    """Run ``fn`` under cProfile: its stats, its result and the process's CPU time it took (s)."""
    prof = cProfile.Profile()
    cpu0 = time.process_time()
    prof.enable()
    try:
        result = fn()
    finally:
        prof.disable()
    return pstats.Stats(prof), result, time.process_time() - cpu0


def profile_app(argv: list[str], top_n: int = 0) -> str:
    """``esaf2c-offboard --sitl`` (plus ``argv``) under cProfile; the per-step table of its control steps."""
    from esaf2c_offboard import cli, eventloop
    from esaf2c_offboard.control.esaf2c import FuzzySlidingModeController
    from esaf2c_offboard.control.limits import VelocityLimits
    from esaf2c_offboard.control.path import ControlPath, shape_setpoint
    from esaf2c_offboard.control.predictor import Predictor
    from esaf2c_offboard.flight import Flight
    from esaf2c_offboard.link.mavlink import MavlinkLink
    from esaf2c_offboard.link.vehicle import VehicleState
    from esaf2c_offboard.link.wire import DIALECT
    from esaf2c_offboard.log import FlightLog, FlightSummary, Recorder
    from esaf2c_offboard.step.pipeline import StepPipeline
    from esaf2c_offboard.stepper import SoloStepper

    with tempfile.TemporaryDirectory() as tmp:
        args = cli.build_parser().parse_args(["--sitl", "--set", f'log.dir="{tmp}"', *argv])
        args.speed_given = args.speed is not None
        args.speed = args.speed if args.speed is not None else cli.SITL_SPEED
        cfg = cli.resolve_config(args)
        stats, result, cpu_s = _profiled(lambda: eventloop.run(cli.fly(cfg, args), cfg.loop.event_loop))
    steps = max(int(result.summary["steps"]), 1)
    k = _key
    parts: list[tuple[str, tuple[str, int, str], int]] = [
        ("one tick of the flight (the step)", k(Flight.tick), 0),
        ("pipeline checks before the path", k(StepPipeline.before), 1),
        ("control path (`ControlPath.step`)", k(ControlPath.step), 1),
        ("prediction over the dead time", k(Predictor.predict), 2),
        ("mission reference (per look-ahead)", k(StepPipeline.reference), 2),
        ("axis controllers (3 ESAF2C updates)", k(FuzzySlidingModeController.update), 2),
        ("slew and velocity limits", k(shape_setpoint), 2),
        ("send (guard, encode, `sendto`)", k(MavlinkLink.send_velocity_ned), 1),
        ("the link's last guard", k(VelocityLimits.guard), 2),
        ("`sendto` system call", _builtin_key("<method 'sendto' of '_socket.socket' objects>"), 2),
        ("record (CSV row and summary)", k(Recorder.__call__), 1),
        ("CSV row", k(FlightLog.add), 2),
        ("summary figures", k(FlightSummary.add), 2),
        ("controller states for the row", k(SoloStepper.controller_states), 2),
        ("online estimate (after the send)", k(ControlPath.estimate), 1),
        ("telemetry: pymavlink's parse of a datagram", k(DIALECT.MAVLink.parse_char), 0),
        ("telemetry: a position accepted (validator, clock, wake-up)", k(VehicleState.accept_position), 0),
    ]
    head = (f"`python -m sim_bridge.bench.profile app {' '.join(argv)}`".replace(" `", "`") +
            f": {steps} control steps, process CPU {1e6 * cpu_s / steps:.0f} us per step (profiled)\n\n")
    return head + table(stats, parts, steps, k(Flight.tick)) + _top(stats, top_n)


def _scalar_case(seconds: float) -> tuple[Any, Any, Any, Any]:
    """The study config cut to ``seconds`` of flight, the disturbance case, the plant's parameters and environment."""
    import dataclasses

    from sim_bridge.study.config import load_study_config
    from sim_bridge.world.environment import load_environment
    from sim_bridge.world.params import load_vehicle_params

    cfg = load_study_config()
    cfg = dataclasses.replace(cfg, timing=dataclasses.replace(cfg.timing, duration_s=seconds,
                                                              split_s=min(cfg.timing.split_s, seconds / 2)))
    return cfg, cfg.case("disturbance"), load_vehicle_params(), load_environment()


def profile_scalar(seconds: float, top_n: int = 0) -> str:
    """The study's scalar path (one vehicle, three ESAF2C axes, the disturbance case) under cProfile."""
    from esaf2c_offboard.control.esaf2c import FuzzySlidingModeController
    from esaf2c_offboard.control.path import ControlPath, shape_setpoint
    from esaf2c_offboard.control.predictor import Predictor
    from sim_bridge.autopilot.plant import Quadrotor
    from sim_bridge.study.closed_loop import ControllerGroup, simulate_scalar

    cfg, case, params, env = _scalar_case(seconds)
    stats, (trace, _), cpu_s = _profiled(
        lambda: simulate_scalar(cfg, case, ControllerGroup("esaf2c", 1), 0, params, env))
    steps = trace.t_s.size
    k = _key
    parts = [
        ("one closed-loop step (`simulate_scalar`)", k(simulate_scalar), 0),
        ("control path (`ControlPath.step`)", k(ControlPath.step), 1),
        ("prediction over the dead time", k(Predictor.predict), 2),
        ("axis controllers (3 ESAF2C updates)", k(FuzzySlidingModeController.update), 2),
        ("slew and velocity limits", k(shape_setpoint), 2),
        ("online estimate", k(ControlPath.estimate), 2),
        ("plant (`Quadrotor.step`)", k(Quadrotor.step), 1),
        ("measured position", k(Quadrotor.measured_pos_ned_m), 1),
    ]
    head = (f"`python -m sim_bridge.bench.profile scalar --seconds {seconds:g}`: {steps} steps, "
            f"CPU {1e6 * cpu_s / steps:.0f} us per step (profiled)\n\n")
    return head + table(stats, parts, steps, k(simulate_scalar)) + _top(stats, top_n)


def profile_study(seeds: int, seconds: float, top_n: int = 0) -> str:
    """One ``esaf2c-study run`` task (the disturbance case, the four controllers, ``seeds`` each) under cProfile."""
    from esaf2c_offboard.control.batch import BatchFuzzySlidingModeController
    from esaf2c_offboard.control.estimator import ResponseEstimator
    from esaf2c_offboard.control.path import BatchControlPath, shape_setpoints
    from esaf2c_offboard.control.pid import BatchPIDController
    from esaf2c_offboard.control.predictor import BatchPredictor
    from sim_bridge.autopilot.plant import QuadrotorBatch
    from sim_bridge.study.closed_loop import ControllerGroup, VehicleBlock, simulate
    from sim_bridge.study.config import CONTROLLERS

    cfg, case, params, env = _scalar_case(seconds)
    seed_list = tuple(cfg.seeds.evaluation(seeds))
    blocks = [VehicleBlock(case, ControllerGroup(c, seeds), seed_list, params, "nominal",
                           case.seed_noise_powers(seeds)) for c in CONTROLLERS]
    stats, traces, cpu_s = _profiled(lambda: simulate(cfg, blocks, env))
    steps = traces[0].t_s.size
    k = _key
    parts = [
        ("one lockstep step (`simulate`)", k(simulate), 0),
        ("control path (`BatchControlPath.step`)", k(BatchControlPath.step), 1),
        ("prediction over the dead time", k(BatchPredictor.predict), 2),
        ("fuzzy controllers (ESAF2C, IT2-, T1-FSMC; x, y, z)", k(BatchFuzzySlidingModeController.update), 2),
        ("PID controllers (x, y, z)", k(BatchPIDController.update), 2),
        ("slew and velocity limits", k(shape_setpoints), 2),
        ("online estimate", k(BatchControlPath.estimate), 2),
        ("estimator samples and refits", k(ResponseEstimator.record), 3),
        ("plant (`QuadrotorBatch.step`)", k(QuadrotorBatch.step), 1),
        ("measured positions", k(QuadrotorBatch.measured_pos_ned_m), 1),
    ]
    head = (f"`python -m sim_bridge.bench.profile study --seeds {seeds} --seconds {seconds:g}`: {steps} steps of "
            f"{4 * seeds} vehicles, CPU {1e6 * cpu_s / steps:.0f} us per step (profiled)\n\n")
    return head + table(stats, parts, steps, k(simulate)) + _top(stats, top_n)


def main(argv: list[str] | None = None) -> int:
    """Print the per-step table of the part asked for; exit 2 on a bad flag."""
    parser = argparse.ArgumentParser(prog="python -m sim_bridge.bench.profile", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="what", required=True)
    app = sub.add_parser("app", help="esaf2c-offboard --sitl under cProfile")
    app.add_argument("app_args", nargs=argparse.REMAINDER, help="more esaf2c-offboard flags (after --)")
    scalar = sub.add_parser("scalar", help="the study's scalar path (sim_realtime_factor's) under cProfile")
    scalar.add_argument("--seconds", type=float, default=30.0, help="simulated seconds (default 30)")
    study = sub.add_parser("study", help="one esaf2c-study run task under cProfile")
    study.add_argument("--seeds", type=int, default=100, help="vehicles per controller (default 100)")
    study.add_argument("--seconds", type=float, default=30.0, help="simulated seconds (default 30)")
    for p in (app, scalar, study):
        p.add_argument("--top", type=int, default=0, metavar="N", help="also list the N functions of most own time")
    args = parser.parse_args(argv)
    if args.what == "app":
        extra = [a for a in args.app_args if a != "--"]
        sys.stdout.write(profile_app(extra, args.top) + "\n")
    elif args.what == "scalar":
        sys.stdout.write(profile_scalar(args.seconds, args.top) + "\n")
    else:
        sys.stdout.write(profile_study(args.seeds, args.seconds, args.top) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
