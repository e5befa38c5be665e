"""The study's reports: the paper's tables beside ours, the robustness summary, CSV and JSON."""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from esaf2c_offboard.control import AXES
from sim_bridge.study.config import PAPER_NAMES


def paper_table2() -> dict[str, dict[str, dict[str, float]]]:
    """The paper's Table 2 (disturbance, step): axis -> metric (t_r, t_s, rmse) -> controller -> value."""
    text = resources.files("sim_bridge.study.data").joinpath("paper_table2_disturbance.csv").read_text()
    rows = [r for r in csv.reader(line for line in text.splitlines() if line and not line.startswith("#"))]
    cols = list(PAPER_NAMES)  # the paper's column order
    out: dict[str, dict[str, dict[str, float]]] = {}
    for axis, metric, *vals, _unit in rows:
        out.setdefault(axis, {})[metric.lower()] = {c: float(v) for c, v in zip(cols, vals)}
    return out


def paper_table3() -> dict[str, float]:
    """The paper's Table 3: MATLAB seconds for one 30 s run, per controller."""
    text = resources.files("sim_bridge.study.data").joinpath("paper_table3_compute.csv").read_text()
    inv = {v: k for k, v in PAPER_NAMES.items()}
    out = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            name, sec = line.split(",")
            out[inv[name]] = float(sec)
    return out


def _fmt(stat: Mapping[str, Any], digits: int = 3) -> str:
    if stat.get("mean") is None:
        return "not settled"
    lo, hi = stat["ci95"]
    s = f"{stat['mean']:.{digits}f} [{lo:.{digits}f},{hi:.{digits}f}]"
    if stat.get("fraction", 1.0) < 1.0:
        s += f" ({100 * stat['fraction']:.0f}%)"
    return s


def format_table(report: Mapping[str, Any]) -> str:
    """The report as the paper's Table 2: rows axis x (t_r, t_s, RMSE), a column per controller.

    Each cell: our mean [95 % interval] (settled share when not all did); in the disturbance case
    the paper's value follows in braces. Then the extra metrics, the RMSE floor and the compute time.
    """
    res = report["results"]
    ctrls = list(res)
    paper = paper_table2() if report["case"] == "disturbance" and report.get("plant") == "nominal" else {}
    head = f"{'axis':<4} {'metric':<14}" + "".join(f" {PAPER_NAMES[c]:>38}" for c in ctrls)
    lines = [f"case {report['case']} (plant {report['plant']}, {report['seeds']} seeds): mean [95% CI]"
             + (" {paper Table 2}" if paper else ""), head, "-" * len(head)]
    rows = ["t_r", "t_s", "rmse"] if report["reference"] == "step" else ["rmse"]
    extra = ["rmse_transient", "rmse_steady", "max_err_steady", "effort", "tv", "t_at_limit"]
    for axis in AXES:
        for m in rows + extra:
            cells = []
            for c in ctrls:
                cell = _fmt(res[c][axis][m])
                if paper and m in paper.get(axis, {}):
                    cell += f" {{{paper[axis][m][c]:g}}}"
                cells.append(f" {cell:>38}")
            lines.append(f"{axis:<4} {m:<14}" + "".join(cells))
        if "rmse_floor" in report:
            fl = report["rmse_floor"][axis]
            ratios = "".join(f" {res[c][axis]['rmse_over_floor']:>38.3f}" for c in ctrls)
            lines.append(f"{axis:<4} {'rmse/floor':<14}{ratios}   (floor {fl['rmse_floor']:.4f} m at "
                         f"{fl['limit_up_mps']:g}/{fl['limit_down_mps']:g} m/s)")
        win = report["winner"][axis]
        lines.append(f"{axis:<4} winner: rmse {win.get('rmse')}"
                     + (f", t_r {win.get('t_r')}, t_s {win.get('t_s')}" if "t_r" in win else ""))
    if "compute" in report:
        t3 = paper_table3()
        lines.append("compute (scalar path, median): " + "; ".join(
            f"{PAPER_NAMES[c]} {v['us_per_axis_update_median']:.1f} us/axis, {v['s_per_run_controller_only']:.3f} s"
            f"/run {{paper {t3[c]:g} s MATLAB}}" for c, v in report["compute"].items()))
    au = report["authority"]
    if au["exceeded"]:
        lines.append(f"authority EXCEEDED: hover needs {100 * au['hover_thrust_fraction_end']:.0f}% of the weakest "
                     "rotor's thrust at the end: no controller can hover")
    if report.get("all_hover_failed"):
        lines.append("no controller held altitude within 0.3 m over the last 5 s")
    for p, sub in report.get("by_noise_power", {}).items():
        lines.append(f"noise power {p} m^2 s ({sub['seeds']} seeds): RMSE mean " + "; ".join(
            f"{axis} " + ", ".join(f"{PAPER_NAMES[c]} {_mean(sub['results'][c][axis]['rmse'])}" for c in ctrls)
            + f" -> {sub['winner'][axis]['rmse']}" for axis in AXES))
    return "\n".join(lines)


def robustness_summary(reports: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Per case, plant, controller and axis: mean RMSE (m), its ratio to the nominal plant's, command
    variation (m/s) and time at the command limit (s); plus the authority check per plant."""
    out: dict[str, Any] = {}
    nominal = {r["case"]: r for r in reports if r["plant"] == "nominal"}
    for r in reports:
        block = out.setdefault(r["case"], {}).setdefault(r["plant"], {})
        block["authority"] = r["authority"]
        block["all_hover_failed"] = r["all_hover_failed"]
        for c, per_axis in r["results"].items():
            block[c] = {}
            for a in AXES:
                m = per_axis[a]
                rm = m["rmse"]["mean"]
                ref = nominal.get(r["case"])
                base = ref["results"][c][a]["rmse"]["mean"] if ref is not None else None
                block[c][a] = {"rmse": rm, "rmse_vs_nominal": rm / base if base else None,
                               "tv": m["tv"]["mean"], "t_at_limit": m["t_at_limit"]["mean"]}
        block["winner"] = {a: r["winner"][a]["rmse"] for a in AXES}
    return out


def format_robustness(summary: Mapping[str, Any]) -> str:
    """The robustness summary as text: RMSE (m) per plant and controller, x / y / z, and the winners."""
    lines = []
    for case, plants in summary.items():
        ctrls = [c for c in next(iter(plants.values())) if c not in ("authority", "all_hover_failed", "winner")]
        lines.append(f"robustness, case {case}: mean RMSE x / y / z (m) [mean ratio to the nominal plant]; "
                     "winner x / y / z")
        lines.append(f"{'plant':<10}" + "".join(f" {PAPER_NAMES[c]:>28}" for c in ctrls) + "  winner")
        for pname, block in plants.items():
            cells = []
            for c in ctrls:
                v = block[c]
                ratios = [v[a]["rmse_vs_nominal"] for a in AXES if v[a]["rmse_vs_nominal"] is not None]
                tag = f"[{sum(ratios) / len(ratios):.2f}]" if ratios else "[n/a]"
                cells.append(f"{v['x']['rmse']:.3f}/{v['y']['rmse']:.3f}/{v['z']['rmse']:.3f} {tag}")
            flag = " AUTHORITY EXCEEDED" if block["authority"]["exceeded"] else ""
            flag += " (no controller holds altitude)" if block["all_hover_failed"] else ""
            w = block["winner"]
            lines.append(f"{pname:<10}" + "".join(f"{c:>29}" for c in cells) + f"  {w['x']}/{w['y']}/{w['z']}{flag}")
    return "\n".join(lines)


def _mean(stat: Mapping[str, Any]) -> str:
    return "n/a" if stat.get("mean") is None else f"{stat['mean']:.4f}"


def csv_rows(report: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The report as long-form rows: case, plant, noise power, axis, metric, controller, stats, paper value."""
    paper = paper_table2() if report["case"] == "disturbance" and report.get("plant") == "nominal" else {}
    rows = []
    blocks = [("", report["results"])] + [(p, s["results"]) for p, s in report.get("by_noise_power", {}).items()]
    for power, res in blocks:
        for c, per_axis in res.items():
            for axis, mets in per_axis.items():
                for m, s in mets.items():
                    if not isinstance(s, dict):
                        continue
                    ci = s["ci95"] or [None, None]
                    rows.append({"case": report["case"], "plant": report["plant"], "noise_power": power,
                                 "axis": axis, "metric": m, "controller": c, "n": s["n"],
                                 "fraction": s["fraction"], "mean": s["mean"], "std": s["std"],
                                 "ci95_low": ci[0], "ci95_high": ci[1],
                                 "paper": paper.get(axis, {}).get(m, {}).get(c, "")})
    return rows


def write_csv(reports: Sequence[Mapping[str, Any]], path: str | Path) -> None:
    """Write the long-form rows of every report to ``path``."""
    rows = [r for rep in reports for r in csv_rows(rep)]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]) if rows else ["case"])
    w.writeheader()
    w.writerows(rows)
    Path(path).write_text(buf.getvalue())


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _finite_or_none(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite_or_none(v) for v in obj]
    return obj


def to_json(report: Mapping[str, Any]) -> str:
    """The report as JSON (non-finite numbers become null)."""
    return json.dumps(_finite_or_none(report), indent=1, default=_json_default)
