"""Fly a swarm from one asyncio process: a link and a flight per vehicle, the swarm summary and the top view.

URLs: ``swarm.urls`` when given, else ``link.url`` for vehicle 0 and the next ports (``swarm.port_step``)
for the others, as the autopilots' multi-vehicle conventions number them (PX4 +1, ArduPilot +10).
"""

from __future__ import annotations

import asyncio
import datetime as dt
import gc
import math
import signal
from collections.abc import Callable, Coroutine, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from esaf2c_offboard import metrics
from esaf2c_offboard.config import AppConfig, ConfigError
from esaf2c_offboard.extras import require
from esaf2c_offboard.link import VehicleLink
from esaf2c_offboard.link.url import parse_url
from esaf2c_offboard.log import FlightLog
from esaf2c_offboard.phases import Phase
from esaf2c_offboard.report import FlightResult, SwarmReport
from esaf2c_offboard.swarm.fleet import Swarm, SwarmVehicle
from esaf2c_offboard.swarm.formation import swarm_exit


@dataclass
class SwarmResult:
    """How the swarm's flight ended: exit code (0 = every vehicle flew and landed), summary, each vehicle's result."""

    exit_code: int
    report: SwarmReport
    results: list[FlightResult]
    offsets_ned_m: list[tuple[float, float, float]]

    @property
    def summary(self) -> dict[str, Any]:
        """The swarm summary JSON's dict (:meth:`SwarmReport.as_dict`)."""
        return self.report.as_dict()


def swarm_urls(cfg: AppConfig, n: int) -> list[str]:
    """The link URL of each of ``n`` vehicles; ConfigError when they cannot be numbered."""
    if cfg.swarm.urls:
        if len(cfg.swarm.urls) != n:
            raise ConfigError(f"swarm.urls: {len(cfg.swarm.urls)} URLs for {n} vehicles")
        for u in cfg.swarm.urls:
            try:
                parse_url(u)
            except ValueError as exc:
                raise ConfigError(f"swarm.urls: {exc}") from None
        return list(cfg.swarm.urls)
    first = parse_url(cfg.link.url)
    if first.kind == "serial":
        raise ConfigError("link.url: a serial link has no next ports; list each vehicle in swarm.urls")
    if first.port + (n - 1) * cfg.swarm.port_step > 65535:
        raise ConfigError(f"link.url: {n} vehicles from port {first.port} pass 65535")
    return [str(replace(first, port=first.port + i * cfg.swarm.port_step)) for i in range(n)]


async def fly_swarm(cfg: AppConfig, urls: Sequence[str], make_link: Callable[[AppConfig], VehicleLink],
                    log_dir: str | None = None,
                    scenario: Callable[[Swarm], Coroutine[Any, Any, None]] | None = None,
                    keep_samples: bool = False) -> SwarmResult:
    """Fly every vehicle at once (links already reachable at ``urls``); Ctrl-C / SIGTERM land all.

    ``scenario(swarm)`` runs alongside once the links are open (tests, scripts); it is cancelled at the end.
    ``keep_samples``: each result keeps its steps (for the top view, :func:`plot_top_view`). Decision: off by
    default, as a single flight without ``--plot``: 50 vehicles at 100 Hz keep 5000 objects a second, which
    grow memory and Python's full garbage collections (28 ms pauses, in the swarm's latency) with the flight.
    """
    n = len(urls)
    if cfg.link.backend == "mavsdk":
        raise ConfigError("link.backend: a swarm flies over the pymavlink backend (HOME_POSITION gives its frame)")
    if cfg.swarm.transit_min_m >= cfg.failsafe.max_error_m:   # a swarm's only: a single flight has no transit
        raise ConfigError(f"swarm.transit_min_m: expected under failsafe.max_error_m = {cfg.failsafe.max_error_m:g} m "
                          f"(a step that long trips the runaway check), got {cfg.swarm.transit_min_m:g}")
    if cfg.swarm.transit_leash_m >= cfg.failsafe.max_error_m:
        raise ConfigError(f"swarm.transit_leash_m: expected under failsafe.max_error_m = {cfg.failsafe.max_error_m:g} "
                          f"m (a reference that far ahead trips the runaway check), got {cfg.swarm.transit_leash_m:g}")
    swarm = Swarm(cfg, n)
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%d-%H%M%S")
    # one link.vehicle_address would pin every vehicle's link to one vehicle: each link locks onto its own
    links = [make_link(replace(cfg, link=replace(cfg.link, url=u, vehicle_address=""))) for u in urls]
    for i, link in enumerate(links):
        path = Path(log_dir) / f"flight-{stamp}-{cfg.controller.name}-v{i}.csv" if log_dir else None
        SwarmVehicle(cfg, link, FlightLog(path, cfg.log.flush_s, keep_samples=keep_samples), swarm, i)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, swarm.request_stop, sig.name)
    clock: asyncio.Task[None] | None = None
    try:
        for link in links:
            await link.open()
        # Decision: what exists now (modules, config, links, the flights) lives as long as the process, so it is
        # frozen out of Python's full garbage collections: one over it took 16-29 ms here, a pause in every
        # vehicle's latency; in flight they scan only what the flight made.
        gc.freeze()
        clock = asyncio.create_task(swarm.run_clock())
        side: asyncio.Task[None] | None = asyncio.create_task(scenario(swarm)) if scenario else None
        results = list(await asyncio.gather(*(f.run() for f in swarm.flights)))
        if side is not None:
            if side.done() and not side.cancelled() and side.exception() is not None:
                raise side.exception()  # type: ignore[misc]
            side.cancel()
    finally:
        gc.unfreeze()
        if clock is not None:
            clock.cancel()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        for link in links:
            await link.close()
    offsets = swarm.offsets or [(0.0, 0.0, 0.0)] * n
    outcomes = swarm.tracker.outcomes()
    for i, (r, o) in enumerate(zip(results, outcomes)):
        assert r.report.swarm is not None
        r.report = replace(r.report, swarm=replace(
            r.report.swarm, url=urls[i], home_offset_ned_m=list(offsets[i]) if swarm.offsets else None,
            reached=o.reached, time_to_slot_s=o.time_to_slot_s,
            slot_distance_m=o.distance_m if math.isfinite(o.distance_m) else None, held_s=o.held_s,
            avoiding_s=o.avoiding_s, guard_steps=o.guard_steps, avoid_steps=o.avoid_steps))
    report = swarm_report(swarm, results)
    return SwarmResult(0 if report.exit == "ok" else 1, report, results, offsets)


def swarm_exit_reason(swarm: Swarm, results: Sequence[FlightResult]) -> str:
    """Why the swarm failed, or "ok": the homes' conflicts when it refused to fly, else each failed flight's
    reason, then each vehicle that flew to the end but failed its slot (:func:`swarm_exit`: not reached, or braked
    over ``swarm.max_hold_s``). Decision: a vehicle is named once, by its flight's failure when it has one."""
    if swarm.refused:
        return "refused: " + "; ".join(swarm.refused)
    bad = [f"vehicle {i}: {r.exit_reason}" for i, r in enumerate(results) if r.exit_code != 0]
    failed = {i for i, r in enumerate(results) if r.exit_code != 0}
    code, slots = swarm_exit([o for o in swarm.tracker.outcomes() if o.vehicle not in failed], swarm.scfg.max_hold_s)
    if code != 0:
        bad.append(slots)
    return "; ".join(bad) if bad else "ok"


def swarm_report(swarm: Swarm, results: Sequence[FlightResult]) -> SwarmReport:
    """The swarm's report: each vehicle's, the least separation seen, the pooled loop rate and latency, the guard's
    and the avoidance's activity, how it ended (:func:`swarm_exit_reason`)."""
    lat = metrics.LogHistogram()   # pooled over the vehicles' steps
    for r in results:
        lat.merge(r.latency_us)
    rates = [r.report.loop_rate_hz for r in results if r.report.loop_rate_hz]
    return SwarmReport(
        vehicles=[r.report for r in results],
        min_separation_m=swarm.min_separation_m if math.isfinite(swarm.min_separation_m) else None,
        min_separation_limit_m=swarm.scfg.min_separation_m, separation_holds=swarm.separation_holds,
        landed=all(r.landed for r in results), exit=swarm_exit_reason(swarm, results),
        landing_all=swarm.landing_all, loop_rate_hz=float(np.mean(rates)) if rates else None,
        missed_deadlines=sum(r.report.missed_deadlines for r in results),
        latency_us={"p50": lat.percentile(50), "p99": lat.percentile(99)}, guard_steps=swarm.guard_steps,
        avoid_steps=swarm.avoid_steps, avoid_unresolved=swarm.avoid_unresolved)


def format_swarm_summary(summary: dict[str, Any]) -> str:
    """The swarm summary as a few terminal lines: one per vehicle, then the swarm's."""
    lines = []
    for v in summary["vehicles"]:
        r = v.get("rmse_m") or {}
        rmse = "/".join("-" if r.get(a) is None else f"{r[a]:.3f}" for a in ("x", "y", "z"))
        lines.append(f"vehicle {v.get('vehicle')}: exit {v['exit']}, landed {v['landed']}, rmse x/y/z {rmse} m, "
                     f"separation holds {v.get('separation_holds', 0)}, slot reached {v.get('reached')}")
    def num(v: float | None, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    lines.append(f"swarm: exit {summary['exit']}, all landed {summary['landed']}, least separation "
                 f"{num(summary['min_separation_m'], '.2f')} m, holds {summary['separation_holds']}, avoidance "
                 f"steps {summary.get('avoid_steps', 0)}, loop "
                 f"{num(summary['loop_rate_hz'], '.1f')} Hz, latency p99 {num(summary['latency_us']['p99'], '.0f')} us")
    return "\n".join(lines)


def plot_top_view(result: SwarmResult, path: str | Path) -> None:
    """PNG of every vehicle's track seen from above in the common frame (east right, north up), slots marked."""
    matplotlib = require("matplotlib", "study")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 7))
    for i, (r, o) in enumerate(zip(result.results, result.offsets_ned_m)):
        pts = [s for s in r.samples if s.phase in (Phase.CONTROL, Phase.SEPARATION, Phase.STALE)]
        if not pts:
            continue
        north = [s.pos[0] + o[0] for s in pts]
        east = [s.pos[1] + o[1] for s in pts]
        line, = ax.plot(east, north, lw=1.0, label=f"vehicle {i}")
        ax.plot([s.ref[1] + o[1] for s in pts[-1:]], [s.ref[0] + o[0] for s in pts[-1:]], "x", color=line.get_color())
        held = [s for s in pts if s.phase == Phase.SEPARATION]
        ax.plot([s.pos[1] + o[1] for s in held], [s.pos[0] + o[0] for s in held], ".", color="red", ms=3)
    ax.set_xlabel("east (m, common frame)")
    ax.set_ylabel("north (m, common frame)")
    ax.set_aspect("equal")
    ax.set_title("swarm tracks from above (x: last reference, red: separation holds)")
    if len(result.results) <= 12:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
