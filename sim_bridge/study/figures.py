"""PNG figures of a study run, laid out like the paper's Figs. 7-15 and 20 (matplotlib, Agg backend).

Positions and altitude are shown up-positive (altitude = -z NED) as in the paper's plots; errors
and commands per axis are NED. Single-run curves are the first evaluation seed of each controller;
the error plots add the 5-95 % band over all seeds of the Monte Carlo.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from esaf2c_offboard.control import AXES
from sim_bridge.study.config import PAPER_NAMES

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from sim_bridge.study.run import CaseResult

_COLOURS = {"pid": "tab:gray", "t1fsmc": "tab:green", "it2fsmc": "tab:blue", "esaf2c": "tab:red"}
_AXIS_NAMES = ("x (m)", "y (m)", "altitude (m)")
_COEFFS = ("v0l", "v1l", "v2l", "v0r", "v1r", "v2r")


def _up(a: np.ndarray, axis: int) -> np.ndarray:
    """NED position along ``axis`` as plotted (altitude up for z)."""
    return -a if axis == 2 else a


def _save(fig: Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def positions_figure(result: CaseResult, path: Path) -> Path:
    """Reference and position per axis for every controller (paper Figs. 7, 8, 11, 12)."""
    fig, axs = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for i, ax in enumerate(axs):
        first = next(iter(result.traces.values()))
        ax.plot(first.t_s, _up(first.ref_ned_m[:, i], i), "k--", lw=1.2, label="reference")
        for name, tr in result.traces.items():
            ax.plot(tr.t_s, _up(tr.pos_ned_m[:, 0, i], i), color=_COLOURS[name], lw=1.0, label=PAPER_NAMES[name])
        ax.set_ylabel(_AXIS_NAMES[i])
        ax.grid(alpha=0.3)
    axs[0].legend(loc="lower right", fontsize=8, ncol=5)
    axs[0].set_title(_title(result, "position"))
    axs[-1].set_xlabel("time (s)")
    return _save(fig, path)


def errors_figure(result: CaseResult, path: Path) -> Path:
    """Tracking error per axis: first seed, and the 5-95 % band over the seeds (paper Figs. 9, 13)."""
    fig, axs = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for i, ax in enumerate(axs):
        for name, tr in result.traces.items():
            err = tr.ref_ned_m[:, None, i] - tr.pos_ned_m[:, :, i]
            if i == 2:
                err = -err
            lo, hi = np.percentile(err, [5, 95], axis=1)
            ax.fill_between(tr.t_s, lo, hi, color=_COLOURS[name], alpha=0.15, lw=0)
            ax.plot(tr.t_s, err[:, 0], color=_COLOURS[name], lw=0.9, label=PAPER_NAMES[name])
        ax.set_ylabel(f"error {_AXIS_NAMES[i]}")
        ax.grid(alpha=0.3)
    axs[0].legend(loc="upper right", fontsize=8, ncol=4)
    axs[0].set_title(_title(result, "tracking error (band: 5-95 % over seeds)"))
    axs[-1].set_xlabel("time (s)")
    return _save(fig, path)


def control_figure(result: CaseResult, path: Path) -> Path:
    """Velocity commands per axis, NED m/s (paper Figs. 10, 14: chattering shows here)."""
    fig, axs = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for i, ax in enumerate(axs):
        for name, tr in result.traces.items():
            ax.plot(tr.t_s, tr.u_ned_mps[:, 0, i], color=_COLOURS[name], lw=0.8, label=PAPER_NAMES[name])
        ax.set_ylabel(f"u_{AXES[i]} (m/s, NED)")
        ax.grid(alpha=0.3)
    axs[0].legend(loc="upper right", fontsize=8, ncol=4)
    axs[0].set_title(_title(result, "control signal"))
    axs[-1].set_xlabel("time (s)")
    return _save(fig, path)


def noise_figure(result: CaseResult, path: Path) -> Path:
    """Altitude under each position-noise power, one panel per power (paper Fig. 15)."""
    first_tr = next(iter(result.traces.values()))
    powers = sorted(set(result.noise_power.tolist()))
    fig, axs = plt.subplots(len(powers), 1, figsize=(8, 2.8 * len(powers)), sharex=True, squeeze=False)
    for ax, p in zip(axs[:, 0], powers):
        first = int(np.flatnonzero(result.noise_power == p)[0])
        ax.plot(first_tr.t_s, -first_tr.ref_ned_m[:, 2], "k--", lw=1.2, label="reference")
        for name, tr in result.traces.items():
            ax.plot(tr.t_s, -tr.pos_ned_m[:, first, 2], color=_COLOURS[name], lw=0.9, label=PAPER_NAMES[name])
        dt = first_tr.t_s[1] - first_tr.t_s[0]
        ax.set_title(f"noise power {p:g} m^2 s (std {np.sqrt(p / dt) * 100:.1f} cm)", fontsize=9)
        ax.set_ylabel("altitude (m)")
        ax.grid(alpha=0.3)
    axs[0, 0].legend(loc="lower right", fontsize=8, ncol=5)
    axs[-1, 0].set_xlabel("time (s)")
    return _save(fig, path)


def adaptation_figure(result: CaseResult, name: str, path: Path) -> Path:
    """The six consequent coefficients of the most-adapted rule per axis over time (paper Fig. 20).

    "Most adapted": the rule whose coefficients moved farthest from zero by the end of the run.
    """
    hist = result.adaptation[name]  # (T, 3, 54)
    t = next(iter(result.traces.values())).t_s
    fig, axs = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for i, ax in enumerate(axs):
        per_rule = hist[:, i, :].reshape(hist.shape[0], -1, 6)
        rule = int(np.argmax(np.linalg.norm(per_rule[-1], axis=1)))
        for j, label in enumerate(_COEFFS):
            ax.plot(t, per_rule[:, rule, j], lw=1.0, label=label)
        ax.set_ylabel(f"{AXES[i]}: rule {rule + 1}")
        ax.grid(alpha=0.3)
    axs[0].legend(loc="upper right", fontsize=8, ncol=6)
    axs[0].set_title(_title(result, f"{PAPER_NAMES[name]} consequent parameters (from zero)"))
    axs[-1].set_xlabel("time (s)")
    return _save(fig, path)


def _title(result: CaseResult, what: str) -> str:
    rep = result.report
    return f"{rep['case']} case, {rep['plant']} plant: {what}"


def case_figures(result: CaseResult, out_dir: Path) -> list[Path]:
    """Every figure of one case result into ``out_dir``; returns the paths written."""
    stem = f"{result.report['case']}_{result.report['plant']}"
    paths = [positions_figure(result, out_dir / f"{stem}_positions.png"),
             errors_figure(result, out_dir / f"{stem}_errors.png"),
             control_figure(result, out_dir / f"{stem}_control.png")]
    if result.report.get("noise_powers"):
        paths.append(noise_figure(result, out_dir / f"{stem}_noise.png"))
    for name in result.adaptation:
        paths.append(adaptation_figure(result, name, out_dir / f"{stem}_adaptation_{name}.png"))
    return paths


def robustness_figure(summary: dict, case: str, path: Path) -> Path:
    """Mean RMSE over x, y, z per plant and controller (bars), from ``report.robustness_summary``."""
    plants = summary[case]
    names = [c for c in next(iter(plants.values())) if c in PAPER_NAMES]
    fig, ax = plt.subplots(figsize=(9, 4))
    width = 0.8 / len(names)
    for j, name in enumerate(names):
        vals = [np.mean([plants[p][name][a]["rmse"] for a in AXES]) for p in plants]
        ax.bar(np.arange(len(plants)) + (j - (len(names) - 1) / 2) * width, vals, width,
               color=_COLOURS[name], label=PAPER_NAMES[name])
    ax.set_xticks(np.arange(len(plants)), list(plants))
    ax.set_ylabel("RMSE, mean of x, y, z (m)")
    ax.set_title(f"{case} case: robustness to the plant (tuned on the nominal plant, not retuned)")
    ax.legend(fontsize=8, ncol=len(names))
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)
