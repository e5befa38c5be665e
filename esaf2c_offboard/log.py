"""The flight log: one CSV row per control step, flushed as it goes, and the flight summary, computed as it goes.

Columns: ``t_s`` (loop clock, s: mission time; in ``takeoff`` rows the time since the take-off
began, as the mission clock starts at its altitude), ``wall_s``, the phase, NED position (m),
velocity (m/s), reference (m), then per axis e (m), edot (m/s), S, u_raw (controller output,
m/s), u_ff (the feed-forward added to it, m/s), u (the setpoint sent, m/s) and the controller's adaptive
parameters, then the
failsafe state, the position-to-setpoint latency (us) and the link counters so far (lost,
duplicate or late, malformed, foreign, rejected telemetry). The file is flushed at least
every ``flush_s`` of wall time, so a SIGKILL loses at most that much. Neither keeps the steps
in memory (only a :class:`FlightLog` asked to, for a plot or a test), so a flight of any length
runs in bounded memory.
"""

from __future__ import annotations

import bisect
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from esaf2c_offboard import metrics
from esaf2c_offboard.control import AXES
from esaf2c_offboard.control.base import ControllerState
from esaf2c_offboard.extras import require
from esaf2c_offboard.mission import Mission
from esaf2c_offboard.phases import Phase
from esaf2c_offboard.step.record import StepRecord, Vec3

log = logging.getLogger(__name__)
#: link counters in each CSV row (see :func:`link_columns`).
LINK_COLUMNS = ("lost", "dup_or_late", "malformed", "foreign", "rejected")


def link_columns(c: dict[str, int]) -> tuple[int, int, int, int, int]:
    """The CSV's link counters from LinkCounters.as_dict()."""
    return (c["lost"], c["duplicates"] + c["reordered"], c["bad_crc"] + c["bad_data"] + c["bad_signature"],
            c["foreign_system"], c["rejected_nonfinite"] + c["rejected_jump"] + c["rejected_backwards"])


@dataclass
class Sample:
    """One control step as logged: NED m, m/s; ``params`` per axis; latency in us (None: no new position)."""

    t_s: float
    wall_s: float
    phase: str
    pos: tuple[float, float, float]
    vel: tuple[float, float, float]
    ref: tuple[float, float, float]
    e: tuple[float, float, float]
    edot: tuple[float, float, float]
    s: tuple[float, float, float]
    u_raw: tuple[float, float, float]
    u: tuple[float, float, float]
    params: tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]
    failsafe: str
    latency_us: float | None
    link: tuple[int, int, int, int, int] = (0, 0, 0, 0, 0)
    u_ff: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass
class FlightLog:
    """Writes the steps of one flight to ``path`` (None: no file); keeps them in ``samples`` if ``keep_samples``.

    Kept samples (for a plot of the flight, or a test) grow with the flight: 250 Hz for an hour is 900 000.
    """

    path: Path | None = None
    flush_s: float = 0.1
    keep_samples: bool = True
    samples: list[Sample] = field(default_factory=list)
    _fh: IO[str] | None = None
    _row_fmt: str = ""
    _last_flush: float = 0.0

    def _open(self, first: Sample) -> None:
        assert self.path is not None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "w", newline="", encoding="utf-8")  # noqa: SIM115 - open for the whole flight
        header = ["t_s", "wall_s", "phase", "x_m", "y_m", "z_m", "vx_mps", "vy_mps", "vz_mps",
                  "x_ref_m", "y_ref_m", "z_ref_m"]
        for a in AXES:
            header += [f"e_{a}", f"edot_{a}", f"S_{a}", f"u_raw_{a}", f"u_ff_{a}", f"u_{a}"]
        for a, params in zip(AXES, first.params):
            header += [f"p{i}_{a}" for i in range(len(params))]
        header += ["failsafe", "latency_us", *LINK_COLUMNS]
        self._fh.write(",".join(header) + "\n")
        n_float = 9 + 18 + sum(len(p) for p in first.params)
        self._row_fmt = "%.4f,%.4f,%s," + "%.9g," * n_float + "%s,%s" + ",%d" * len(LINK_COLUMNS) + "\n"
        self._last_flush = time.monotonic()

    @property
    def keeps_rows(self) -> bool:
        """True when a step's whole row is used: written to ``path`` or kept in ``samples``."""
        return self.keep_samples or self.path is not None

    def add(self, sample: Sample) -> None:
        """Record one step; writes it and flushes when ``flush_s`` of wall time has passed."""
        if self.keep_samples:
            self.samples.append(sample)
        if self.path is None:
            return
        if self._fh is None:
            self._open(sample)
        row: list[Any] = [sample.t_s, sample.wall_s, sample.phase, *sample.pos, *sample.vel, *sample.ref]
        for i in range(3):
            row += [sample.e[i], sample.edot[i], sample.s[i], sample.u_raw[i], sample.u_ff[i], sample.u[i]]
        for params in sample.params:
            row += params
        row += [sample.failsafe, "" if sample.latency_us is None else f"{sample.latency_us:.1f}", *sample.link]
        fh = self._fh
        assert fh is not None   # opened above
        fh.write(self._row_fmt % tuple(row))  # %-formatting: a quarter of csv.writer's cost per row
        now = time.monotonic()
        if now - self._last_flush >= self.flush_s:
            fh.flush()
            self._last_flush = now

    def close(self) -> None:
        """Flush and close the CSV."""
        if self._fh is not None:
            self._fh.flush()
            self._fh.close()
            self._fh = None


#: the states and link columns of a step nobody keeps the row of (see :class:`Recorder`)
_NO_STATES = [ControllerState(s=math.nan)] * 3
_NO_LINK = (0, 0, 0, 0, 0)


class Recorder:
    """The step pipeline's recorder: a step as a :class:`Sample` into the CSV log and the summary.

    ``states`` gives the axis controllers' states after the step (x, y, z), ``counters`` the link's counters.
    Decision: with no CSV and no kept samples only the summary reads the step, and it reads no controller state,
    so the states (54 consequents per axis; a tenth of a swarm's CPU per vehicle step) are then not read.
    """

    def __init__(self, flight_log: FlightLog, summary: FlightSummary, states: Callable[[], list[ControllerState]],
                 counters: Callable[[], dict[str, int]]) -> None:
        self.log = flight_log
        self.summary = summary
        self.states = states
        self.counters = counters

    def __call__(self, st: StepRecord, sent: Vec3, latency_us: float | None, phase: Phase) -> None:
        """Record ``st`` logged as ``phase`` (CONTROL, TAKEOFF, STALE or SEPARATION; a stale one says so in its
        failsafe column) with the setpoint ``sent`` (NED m/s) and its latency (us)."""
        rows = self.log.keeps_rows
        s = self.states() if rows else _NO_STATES
        sample = Sample(
            t_s=st.t_m, wall_s=st.wall_s, phase=phase, pos=st.pos.pos_ned_m, vel=st.pos.vel_ned_mps,
            ref=st.ref, e=st.e, edot=st.edot, s=(s[0].s, s[1].s, s[2].s), u_raw=st.u_raw, u=sent,
            params=(s[0].params, s[1].params, s[2].params), failsafe="stale" if phase == Phase.STALE else "",
            latency_us=latency_us, link=link_columns(self.counters()) if rows else _NO_LINK, u_ff=st.u_ff)
        if rows:
            self.log.add(sample)
        self.summary.add(sample)


def _finite_or_none(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


class FlightSummary:
    """The flight summary, computed step by step in bounded memory: RMSE (eq. 35), t_r (10-90 %) and t_s (2 %)
    per axis, loop rate, latency.

    ``rmse_m`` covers every controlled step; ``rmse_settled_m`` skips ``settle_s`` after each reference change
    (``change_times_s``, mission s) and the ``lead_s`` before it: the logged reference is the one the control path
    tracks, read up to one dead time ahead (its delay compensation), so it changes up to that much earlier. t_r and
    t_s are measured on the first step (from the first controlled position to ``first_target_ned_m``, on the steps
    before ``first_segment_end_s``). Latency percentiles come
    from a :class:`~esaf2c_offboard.metrics.LogHistogram`: within 0.05 % of the exact ones; everything else
    equals the batch computation over the same steps.
    """

    def __init__(self, *, change_times_s: Sequence[float], first_target_ned_m: Sequence[float],
                 first_segment_end_s: float, settle_s: float, takeoff_in_case: bool = False,
                 lead_s: float = 0.0) -> None:
        self._phases = (Phase.CONTROL, Phase.TAKEOFF) if takeoff_in_case else (Phase.CONTROL,)
        self._changes = sorted(change_times_s)
        self._target = tuple(float(v) for v in first_target_ned_m)
        self._first_end = first_segment_end_s
        self._settle_s = settle_s
        self._lead_s = lead_s
        self._rmse = [metrics.RunningRmse() for _ in AXES]
        self._rmse_settled = [metrics.RunningRmse() for _ in AXES]
        self._steps: list[metrics.StepResponse | None] = []   # per axis, from the first step on (None: no step)
        self._first_n = 0
        self._t_first: float | None = None
        self._t_last = 0.0
        self._wall_first = self._wall_last = 0.0
        self.n = 0
        #: the latency of the counted steps (us): a swarm pools its vehicles' histograms
        self.latency = metrics.LogHistogram()

    @classmethod
    def of_mission(cls, mission: Mission | None, *, settle_s: float, takeoff_in_case: bool,
                   lead_s: float = 0.0) -> FlightSummary:
        """The summary of ``mission``'s flight: its reference changes, its first target and the end of its first
        segment (its end if it has one segment); None: no mission was made (one change at 0, target the origin);
        ``lead_s``: how far ahead the logged reference runs (the path's prediction, s)."""
        if mission is None:
            return cls(change_times_s=[0.0], first_target_ned_m=(0.0, 0.0, 0.0), first_segment_end_s=0.0,
                       settle_s=settle_s, takeoff_in_case=takeoff_in_case)
        changes = mission.change_times_s
        return cls(change_times_s=changes, first_target_ned_m=mission.first_target_ned_m,
                   first_segment_end_s=changes[1] if len(changes) > 1 else mission.duration_s, settle_s=settle_s,
                   takeoff_in_case=takeoff_in_case, lead_s=lead_s)

    def add(self, sample: Sample) -> None:
        """One logged step; only the mission's controlled ones count (phase ``control``, and ``takeoff`` when the
        take-off is in the case)."""
        if sample.phase not in self._phases:
            return
        t, pos, ref = sample.t_s, sample.pos, sample.ref
        if self._t_first is None:
            self._t_first = t
            self._wall_first = sample.wall_s
            self._steps = [metrics.StepResponse(pos[i], yf, t) if abs(yf - pos[i]) > 0.05 else None
                           for i, yf in enumerate(self._target)]
        self.n += 1
        self._t_last = t
        self._wall_last = sample.wall_s
        k = bisect.bisect_right(self._changes, t) - 1
        settled = ((t - self._changes[k] if k >= 0 else t) >= self._settle_s
                   and (k + 1 >= len(self._changes) or self._changes[k + 1] - t > self._lead_s))
        for i in range(3):
            self._rmse[i].add(ref[i], pos[i])
            if settled:
                self._rmse_settled[i].add(ref[i], pos[i])
        if t < self._first_end:
            self._first_n += 1
            for i, step in enumerate(self._steps):
                if step is not None:
                    step.add(t, pos[i])
        if sample.latency_us is not None:
            self.latency.add(sample.latency_us)

    def result(self, *, rate_hz: float, counters: dict[str, int], missed_deadlines: int, failsafe: str | None,
               landed: bool, exit_reason: str, controller: str, autopilot: str,
               takeoff: dict[str, Any] | None = None, held_s: float = 0.0) -> dict[str, Any]:
        """The summary's dict; ``missed_deadlines`` (control periods with no control step) is the flight's count;
        ``takeoff`` (the flight's report of it: altitude, in the case, reached, duration) is reported as given;
        ``held_s``: the loop-clock s the mission clock stood still over counted steps (a swarm's transit waiting
        for its vehicle), which the loop's rate counts as time stepped."""
        steps = self._steps if self._first_n > 2 else [None, None, None]
        span = self._t_last - self._t_first if self._t_first is not None else 0.0
        wall = self._wall_last - self._wall_first
        lat = self.latency
        return {
            "controller": controller, "autopilot": autopilot,
            "rmse_m": {a: r.value() for a, r in zip(AXES, self._rmse)},
            "rmse_settled_m": {a: r.value() for a, r in zip(AXES, self._rmse_settled)},
            "t_r_s": {a: s.rise_time() if s else None for a, s in zip(AXES, steps)},
            "t_s_s": {a: s.settling_time() if s else None for a, s in zip(AXES, steps)},
            "loop_rate_hz": (self.n - 1) / (span + held_s) if span + held_s > 0.0 else None,
            "loop_rate_target_hz": rate_hz,
            "wall_rate_hz": (self.n - 1) / wall if wall > 0.0 else None,
            "missed_deadlines": missed_deadlines, "steps": self.n,
            "latency_us": {"p50": lat.percentile(50), "p99": lat.percentile(99),
                           "max": lat.max if lat.n else None},
            "counters": dict(counters), "failsafe": failsafe, "landed": landed, "exit": exit_reason,
            "mission_time_s": span,
            "takeoff": dict(takeoff or {"alt_m": None, "in_case": False, "reached": False, "duration_s": None}),
        }


def format_summary(summary: dict[str, Any]) -> str:
    """The summary as a few terminal lines."""
    def f(v: Any, fmt: str = ".3f") -> str:
        return "-" if v is None else format(v, fmt)

    lines = [(f"controller {summary['controller']} on {summary['autopilot']}: exit {summary['exit']}, "
              f"landed {'yes' if summary['landed'] else 'no'}, failsafe {summary['failsafe'] or 'none'}")]
    for key, label in (("rmse_m", "RMSE (m)"), ("rmse_settled_m", "RMSE settled (m)"),
                       ("t_r_s", "rise t_r (s)"), ("t_s_s", "settling t_s (s)")):
        lines.append(f"  {label:17s} " + "  ".join(f"{a} {f(summary[key][a])}" for a in AXES))
    to = summary["takeoff"]
    lines.append(f"  take-off to {f(to['alt_m'], '.2f')} m{' (in the case)' if to['in_case'] else ''}: "
                 + (f"reached in {to['duration_s']:.2f} s" if to["reached"] else "not reached"))
    lat = summary["latency_us"]
    lines.append(f"  loop {f(summary['loop_rate_hz'], '.1f')} Hz of {summary['loop_rate_target_hz']:g} Hz, "
                 f"{summary['missed_deadlines']} missed; latency p50 {f(lat['p50'], '.0f')} us, "
                 f"p99 {f(lat['p99'], '.0f')} us")
    c = summary["counters"]
    lines.append("  link: " + ", ".join(f"{k} {v}" for k, v in c.items() if v))
    return "\n".join(lines)


def write_summary_json(summary: dict[str, Any], path: str | Path) -> None:
    """Write the summary as JSON (NaN-free: non-finite numbers become null)."""
    def clean(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list):
            return [clean(x) for x in v]
        if isinstance(v, float):
            return _finite_or_none(v)
        return v

    Path(path).write_text(json.dumps(clean(summary), indent=2) + "\n", encoding="utf-8")


def plot_flight(samples: Sequence[Sample], path: str | Path) -> None:
    """PNG of the flight: position vs reference and the setpoints per axis; MissingExtra without ``[study]``."""
    matplotlib = require("matplotlib", "study")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ctl = [s for s in samples if s.phase == Phase.CONTROL]
    if not ctl:
        log.warning("no controlled steps to plot")
        return
    t = np.array([s.t_s for s in ctl])
    fig, axes = plt.subplots(3, 2, figsize=(11, 7), sharex=True)
    for i, a in enumerate(AXES):
        sign = -1.0 if a == "z" else 1.0
        label = "alt (m, up)" if a == "z" else f"{a} (m)"
        axes[i, 0].plot(t, [sign * s.ref[i] for s in ctl], "k--", label="reference")
        axes[i, 0].plot(t, [sign * s.pos[i] for s in ctl], label="position")
        axes[i, 0].set_ylabel(label)
        axes[i, 1].plot(t, [s.u[i] for s in ctl], label="setpoint sent")
        axes[i, 1].plot(t, [s.u_raw[i] for s in ctl], alpha=0.5, label="controller output")
        axes[i, 1].set_ylabel(f"v_{a} NED (m/s)")
    axes[0, 0].legend()
    axes[0, 1].legend()
    axes[2, 0].set_xlabel("mission time (s)")
    axes[2, 1].set_xlabel("mission time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
