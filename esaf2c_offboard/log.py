"""The flight log: one CSV row per control step, flushed as it goes, and the end-of-flight summary.

Columns: mission time ``t_s`` (vehicle clock), ``wall_s``, the phase, NED position (m),
velocity (m/s), reference (m), then per axis e (m), edot (m/s), S, u_raw (controller output,
m/s), u (the setpoint sent, m/s) and the controller's adaptive parameters, then the
failsafe state, the position-to-setpoint latency (us) and the link counters so far (lost,
duplicate or late, malformed, foreign, rejected telemetry). The file is flushed at least
every ``flush_s`` of wall time, so a SIGKILL loses at most that much.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Any

import numpy as np

from esaf2c_offboard import metrics
from esaf2c_offboard.control import AXES
from esaf2c_offboard.phases import Phase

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


@dataclass
class FlightLog:
    """Collects the samples of one flight and writes them to ``path`` (None: memory only)."""

    path: Path | None = None
    flush_s: float = 0.1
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
            header += [f"e_{a}", f"edot_{a}", f"S_{a}", f"u_raw_{a}", f"u_{a}"]
        for a, params in zip(AXES, first.params):
            header += [f"p{i}_{a}" for i in range(len(params))]
        header += ["failsafe", "latency_us", *LINK_COLUMNS]
        self._fh.write(",".join(header) + "\n")
        n_float = 9 + 15 + sum(len(p) for p in first.params)
        self._row_fmt = "%.4f,%.4f,%s," + "%.9g," * n_float + "%s,%s" + ",%d" * len(LINK_COLUMNS) + "\n"
        self._last_flush = time.monotonic()

    def add(self, sample: Sample) -> None:
        """Record one step; writes it and flushes when ``flush_s`` of wall time has passed.

        With a file, the adaptive parameters (162 numbers a step) go to the file only: the
        samples kept in memory for the summary drop them, so a long flight does not fill the
        companion computer's memory.
        """
        if self.path is None:
            self.samples.append(sample)
            return
        self.samples.append(replace(sample, params=()))
        if self._fh is None:
            self._open(sample)
        row: list[Any] = [sample.t_s, sample.wall_s, sample.phase, *sample.pos, *sample.vel, *sample.ref]
        for i in range(3):
            row += [sample.e[i], sample.edot[i], sample.s[i], sample.u_raw[i], sample.u[i]]
        for params in sample.params:
            row += params
        row += [sample.failsafe, "" if sample.latency_us is None else f"{sample.latency_us:.1f}", *sample.link]
        self._fh.write(self._row_fmt % tuple(row))  # %-formatting: a quarter of csv.writer's cost per row
        now = time.monotonic()
        if now - self._last_flush >= self.flush_s:
            self._fh.flush()
            self._last_flush = now

    def close(self) -> None:
        """Flush and close the CSV."""
        if self._fh is not None:
            self._fh.flush()
            self._fh.close()
            self._fh = None


def _finite_or_none(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def summarize(samples: Sequence[Sample], *, change_times_s: Sequence[float], first_target_ned_m: Sequence[float],
              first_segment_end_s: float, settle_s: float, rate_hz: float, counters: dict[str, int],
              missed_deadlines: int, failsafe: str | None, landed: bool, exit_reason: str, controller: str,
              autopilot: str) -> dict[str, Any]:
    """The flight summary: RMSE (eq. 35), t_r (10-90 %) and t_s (2 %) per axis, loop rate, latency.

    ``rmse_m`` covers every controlled step; ``rmse_settled_m`` skips ``settle_s`` after each
    reference change; t_r and t_s are measured on the first step (start -> first point).
    ``missed_deadlines`` (control periods with no control step) is the flight's count, reported as given.
    """
    ctl = [s for s in samples if s.phase == Phase.CONTROL]
    out: dict[str, Any] = {
        "controller": controller, "autopilot": autopilot,
        "rmse_m": {a: None for a in AXES}, "rmse_settled_m": {a: None for a in AXES},
        "t_r_s": {a: None for a in AXES}, "t_s_s": {a: None for a in AXES},
        "loop_rate_hz": None, "loop_rate_target_hz": rate_hz, "missed_deadlines": missed_deadlines, "steps": len(ctl),
        "latency_us": {"p50": None, "p99": None, "max": None},
        "counters": dict(counters), "failsafe": failsafe, "landed": landed, "exit": exit_reason,
        "mission_time_s": 0.0,
    }
    if not ctl:
        return out
    t = np.array([s.t_s for s in ctl])
    pos = np.array([s.pos for s in ctl])
    ref = np.array([s.ref for s in ctl])
    since_change = np.array([min((ti - c for c in change_times_s if c <= ti), default=ti) for ti in t])
    settled = since_change >= settle_s
    first = t < first_segment_end_s
    for i, a in enumerate(AXES):
        out["rmse_m"][a] = metrics.rmse(ref[:, i], pos[:, i])
        if settled.any():
            out["rmse_settled_m"][a] = metrics.rmse(ref[settled, i], pos[settled, i])
        if first.sum() > 2:
            y0, yf = float(pos[0, i]), float(first_target_ned_m[i])
            if abs(yf - y0) > 0.05:
                out["t_r_s"][a] = metrics.rise_time(t[first], pos[first, i], y0, yf)
                out["t_s_s"][a] = metrics.settling_time(t[first], pos[first, i], y0, yf, t_step_s=float(t[0]))
    span = float(t[-1] - t[0])
    out["mission_time_s"] = span
    if span > 0.0:
        out["loop_rate_hz"] = (len(ctl) - 1) / span
    lat = [s.latency_us for s in ctl if s.latency_us is not None]
    if lat:
        out["latency_us"] = {"p50": metrics.percentile(lat, 50), "p99": metrics.percentile(lat, 99),
                             "max": float(max(lat))}
    return out


def format_summary(summary: dict[str, Any]) -> str:
    """The summary as a few terminal lines."""
    def f(v: Any, fmt: str = ".3f") -> str:
        return "-" if v is None else format(v, fmt)

    lines = [(f"controller {summary['controller']} on {summary['autopilot']}: exit {summary['exit']}, "
              f"landed {'yes' if summary['landed'] else 'no'}, failsafe {summary['failsafe'] or 'none'}")]
    for key, label in (("rmse_m", "RMSE (m)"), ("rmse_settled_m", "RMSE settled (m)"),
                       ("t_r_s", "rise t_r (s)"), ("t_s_s", "settling t_s (s)")):
        lines.append(f"  {label:17s} " + "  ".join(f"{a} {f(summary[key][a])}" for a in AXES))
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
    """PNG of the flight: position vs reference and the setpoints per axis."""
    import matplotlib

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
