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
from typing import TYPE_CHECKING, Any

import numpy as np

from esaf2c_offboard import metrics
from esaf2c_offboard.config import AppConfig, ConfigError, SwarmConfig
from esaf2c_offboard.extras import require
from esaf2c_offboard.link import VehicleLink
from esaf2c_offboard.link.url import parse_url
from esaf2c_offboard.log import FlightLog
from esaf2c_offboard.phases import Phase
from esaf2c_offboard.report import FlightResult, SwarmReport
from esaf2c_offboard.swarm.fleet import Swarm, SwarmVehicle
from esaf2c_offboard.swarm.formation import SlotOutcome, swarm_exit

if TYPE_CHECKING:
    from esaf2c_offboard.swarm.board import SwarmBoard


@dataclass
class SwarmResult:
    """How the swarm's flight ended: exit code (0 = every vehicle flew and landed), summary, each vehicle's result."""

    exit_code: int
    report: SwarmReport
    results: list[FlightResult]
    offsets_ned_m: list[tuple[float, float, float]]
    #: this process's swarm's tally (None: merged from several processes')
    tally: SwarmTally | None = None

    @property
    def summary(self) -> dict[str, Any]:
        """The swarm summary JSON's dict (:meth:`SwarmReport.as_dict`)."""
        return self.report.as_dict()


@dataclass(frozen=True)
class SwarmTally:
    """What one process's swarm tells at its end, as plain data (a child process sends it to the parent): the
    homes' conflicts it refused, each vehicle's slot outcome (``vehicle``: its index in the whole swarm), the least
    separation (m; inf: never two flying), the holds, the guard's and the avoidance's vehicle steps, and the
    land-all it flew (None: none)."""

    refused: list[str]
    outcomes: list[SlotOutcome]
    min_separation_m: float
    separation_holds: int
    guard_steps: int
    avoid_steps: int
    avoid_unresolved: int
    landing_all: str | None

    @classmethod
    def of(cls, swarm: Swarm) -> SwarmTally:
        """The tally of ``swarm`` now (call it at the end)."""
        outcomes = [replace(o, vehicle=swarm.vehicle(o.vehicle)) for o in swarm.tracker.outcomes()]
        return cls(list(swarm.refused), outcomes, swarm.min_separation_m, swarm.separation_holds,
                   swarm.guard_steps, swarm.avoid_steps, swarm.avoid_unresolved, swarm.landing_all)


def check_swarm_config(cfg: AppConfig) -> None:
    """What a swarm needs of the config beyond its own ranges; ConfigError naming the key."""
    if cfg.link.backend == "mavsdk":
        raise ConfigError("link.backend: a swarm flies over the pymavlink backend (HOME_POSITION gives its frame)")
    if cfg.swarm.transit_min_m >= cfg.failsafe.max_error_m:   # a swarm's only: a single flight has no transit
        raise ConfigError(f"swarm.transit_min_m: expected under failsafe.max_error_m = {cfg.failsafe.max_error_m:g} m "
                          f"(a step that long trips the runaway check), got {cfg.swarm.transit_min_m:g}")
    if cfg.swarm.transit_leash_m >= cfg.failsafe.max_error_m:
        raise ConfigError(f"swarm.transit_leash_m: expected under failsafe.max_error_m = {cfg.failsafe.max_error_m:g} "
                          f"m (a reference that far ahead trips the runaway check), got {cfg.swarm.transit_leash_m:g}")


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
                    keep_samples: bool = False, first: int = 0, total: int | None = None,
                    board: SwarmBoard | None = None, stamp: str | None = None) -> SwarmResult:
    """Fly every vehicle at once (links already reachable at ``urls``); Ctrl-C / SIGTERM land all.

    ``scenario(swarm)`` runs alongside once the links are open (tests, scripts); it is cancelled at the end.
    ``keep_samples``: each result keeps its steps (for the top view, :func:`plot_top_view`). Decision: off by
    default, as a single flight without ``--plot``: 50 vehicles at 100 Hz keep 5000 objects a second, which
    grow memory and Python's full garbage collections (28 ms pauses, in the swarm's latency) with the flight.
    ``first``, ``total``, ``board``: these are vehicles ``first`` .. of a swarm of ``total`` flown by several
    processes, sharing the ``board`` (:mod:`~esaf2c_offboard.swarm.processes`); ``stamp``: the CSVs' time stamp
    (default now, UTC).
    """
    n = len(urls)
    check_swarm_config(cfg)
    swarm = Swarm(cfg, n, first, total, board)
    stamp = stamp or dt.datetime.now(dt.UTC).strftime("%Y%m%d-%H%M%S")
    # one link.vehicle_address would pin every vehicle's link to one vehicle: each link locks onto its own
    links = [make_link(replace(cfg, link=replace(cfg.link, url=u, vehicle_address=""))) for u in urls]
    for i, link in enumerate(links):
        path = Path(log_dir) / f"flight-{stamp}-{cfg.controller.name}-v{first + i}.csv" if log_dir else None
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
    tally = SwarmTally.of(swarm)
    report = swarm_report([tally], results, cfg.swarm)
    return SwarmResult(0 if report.exit == "ok" else 1, report, results, offsets, tally)


def swarm_exit_reason(tallies: Sequence[SwarmTally], results: Sequence[FlightResult], max_hold_s: float) -> str:
    """Why the swarm failed, or "ok": the homes' conflicts when it refused to fly, else each failed flight's
    reason, then each vehicle that flew to the end but failed its slot (:func:`swarm_exit`: not reached, or braked
    over ``swarm.max_hold_s``). ``results``: every vehicle's, in the swarm's order; ``tallies``: each process's
    (one for a swarm of one process). Decision: a vehicle is named once, by its flight's failure when it has one;
    the processes refuse the same conflicts (the same homes), so the first that refused says them."""
    for t in tallies:
        if t.refused:
            return "refused: " + "; ".join(t.refused)
    bad = [f"vehicle {i}: {r.exit_reason}" for i, r in enumerate(results) if r.exit_code != 0]
    failed = {i for i, r in enumerate(results) if r.exit_code != 0}
    outcomes = sorted((o for t in tallies for o in t.outcomes if o.vehicle not in failed), key=lambda o: o.vehicle)
    code, slots = swarm_exit(outcomes, max_hold_s)
    if code != 0:
        bad.append(slots)
    return "; ".join(bad) if bad else "ok"


def swarm_report(tallies: Sequence[SwarmTally], results: Sequence[FlightResult], scfg: SwarmConfig,
                 landing_all: str | None = None) -> SwarmReport:
    """The swarm's report: each vehicle's (``results``, in the swarm's order), the least separation seen (the least
    of the processes' ``tallies``), the pooled loop rate (the mean per vehicle) and latency (every vehicle's steps),
    the guard's and the avoidance's activity (summed), how it ended (:func:`swarm_exit_reason`); ``landing_all``:
    the swarm's land-all (default the first process's that flew one)."""
    lat = metrics.LogHistogram()   # pooled over the vehicles' steps
    for r in results:
        lat.merge(r.latency_us)
    rates = [r.report.loop_rate_hz for r in results if r.report.loop_rate_hz]
    least = min((t.min_separation_m for t in tallies), default=math.inf)
    if landing_all is None:
        landing_all = next((t.landing_all for t in tallies if t.landing_all), None)
    return SwarmReport(
        vehicles=[r.report for r in results],
        min_separation_m=least if math.isfinite(least) else None,
        min_separation_limit_m=scfg.min_separation_m, separation_holds=sum(t.separation_holds for t in tallies),
        landed=all(r.landed for r in results), exit=swarm_exit_reason(tallies, results, scfg.max_hold_s),
        landing_all=landing_all, loop_rate_hz=float(np.mean(rates)) if rates else None,
        missed_deadlines=sum(r.report.missed_deadlines for r in results),
        latency_us={"p50": lat.percentile(50), "p99": lat.percentile(99)},
        guard_steps=sum(t.guard_steps for t in tallies), avoid_steps=sum(t.avoid_steps for t in tallies),
        avoid_unresolved=sum(t.avoid_unresolved for t in tallies))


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
