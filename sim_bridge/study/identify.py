"""``esaf2c-study identify``: a vehicle's velocity response from its flight logs, per NED axis.

Reads the app's CSV log (``esaf2c_offboard.log``: ``u_x`` sent, ``vx_mps`` measured, the steps of
phase ``control``), a PX4 ULog (pyulog: the velocity setpoint against ``vehicle_local_position``
vx/vy/vz, while ``vehicle_status.nav_state`` is OFFBOARD and PX4's take-off is over) or an ArduPilot
DataFlash log (pymavlink DFReader: the guided velocity command GUIP vX/vY/vZ against PSCN/PSCE/PSCD
VN/VE/VD, while the MODE is GUIDED). Each log is put on a uniform grid (setpoint held, velocity interpolated)
and every axis is fitted with the one fitter, :func:`esaf2c_offboard.control.response.fit_fopdt`
(gain, time constant, dead time). Scoring and uncertainty come from ``blocks`` contiguous blocks of
the axis's excited span: each block is predicted by the model fitted on the others (held out;
``fit_pct`` is the variance of the measured velocity those simulations account for, pooled over the
blocks), and the spread of those leave-one-block-out fits is the jackknife standard error
(``*_se``). The reported values are the fit on all the data.

A log that cannot identify an axis (too short, barely excited, its setpoint at one value or at its
limit throughout, no first-order model fits) raises :class:`IdentifyError` naming the axis and
what is missing; the CLI exits 2 with it.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from esaf2c_offboard.control import AXES
from esaf2c_offboard.control.response import fit_fopdt, fit_pct, simulate_fopdt

#: PX4 vehicle_status.nav_state of OFFBOARD and takeoff_status.takeoff_state of FLIGHT; ArduCopter's GUIDED
#: mode number and its VelAccel sub-mode (GUIP Type)
PX4_NAV_OFFBOARD, PX4_TAKEOFF_FLIGHT, COPTER_GUIDED, GUIDED_VELACCEL = 14, 5, 4, 4


#: a held-out fit under this (percent) does not describe the axis well enough to tune on (``identify`` says so)
GOOD_FIT_PCT = 80.0


class IdentifyError(ValueError):
    """The logs cannot identify the vehicle; the message says what is missing."""


@dataclass(frozen=True)
class Stream:
    """A log's samples: setpoint stamps ``t_u_s`` (N,) with NED setpoints ``u`` (N, 3, m/s) and velocity
    stamps ``t_v_s`` (M,) with NED velocities ``v`` (M, 3, m/s); spans to use ``spans_s`` [(t0, t1), ...]."""

    source: str
    t_u_s: np.ndarray
    u: np.ndarray
    t_v_s: np.ndarray
    v: np.ndarray
    spans_s: tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class Settings:
    """How the logs are fitted: grid period (s, 0 = the logs' own), blocks, the longest dead time (s),
    what an axis needs (seconds of excited data, setpoint spread m/s, share at the limit), and whether
    the gain is fitted. By default it is held at 1 (``fit_fopdt(unit_gain=True)``): PX4's and
    ArduPilot's velocity loops integrate their error, and on closed-loop data with wind a free gain
    trades against the time constant (on the SITL it fitted gains of 1.1-1.5 and time constants 20-50 %
    long, and simulated worse on held-out data than the unit-gain fit)."""

    period_s: float = 0.0
    blocks: int = 6
    max_delay_s: float = 0.5
    min_duration_s: float = 8.0
    min_excitation_mps: float = 0.03
    max_saturated: float = 0.9
    unit_gain: bool = True


def _spans(t_s: np.ndarray, active: np.ndarray) -> tuple[tuple[float, float], ...]:
    """The time spans where ``active`` holds (stamps ``t_s``)."""
    out, start = [], None
    for t, a in zip(t_s, active):
        if a and start is None:
            start = t
        elif not a and start is not None:
            out.append((float(start), float(t)))
            start = None
    if start is not None:
        out.append((float(start), float(t_s[-1])))
    return tuple(out)


def read_csv(path: Path) -> Stream:
    """The app's flight CSV: the setpoint sent and the velocity of each control step (vehicle clock)."""
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        need = ["t_s", "phase", "vx_mps", "vy_mps", "vz_mps", "u_x", "u_y", "u_z"]
        if header is None or any(c not in header for c in need):
            raise IdentifyError(f"{path}: not an esaf2c-offboard flight CSV (needs columns {', '.join(need)})")
        idx = [header.index(c) for c in need]
        rows = [[r[i] for i in idx] for r in reader if len(r) == len(header)]
    control = [r for r in rows if r[1] == "control"]
    if not control:
        raise IdentifyError(f"{path}: no control steps in the log")
    try:
        data = np.array([[r[0], *r[2:]] for r in control], dtype=float)
    except ValueError as exc:
        raise IdentifyError(f"{path}: a value of t_s, v* or u_* is not a number ({exc})") from None
    t = data[:, 0]
    return Stream(str(path), t, data[:, 4:7], t, data[:, 1:4], ((float(t[0]), float(t[-1])),))


def _ulog_field(d: dict[str, np.ndarray], names: Sequence[str], path: Path, topic: str) -> np.ndarray:
    for n in names:
        if n in d:
            return np.asarray(d[n], float)
    raise IdentifyError(f"{path}: {topic} has none of the fields {', '.join(names)}")


def _state_spans(t_end_s: float, states: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[tuple[float, float], ...]:
    """The spans up to ``t_end_s`` where every state holds: each (stamps s, flags) holds its last flag from its
    stamp on, and does not hold before its first stamp."""
    stamps = np.unique(np.concatenate([t for t, _ in states] + [[t_end_s]]))
    active = np.ones(len(stamps), bool)
    for t, flag in states:
        i = np.searchsorted(t, stamps, side="right") - 1
        active &= (i >= 0) & np.asarray(flag, bool)[np.maximum(i, 0)]
    active[-1] = False
    return _spans(stamps, active)


def read_ulog(path: Path) -> Stream:
    """A PX4 ULog: the velocity setpoint (``vehicle_local_position_setpoint`` or ``trajectory_setpoint``
    velocity, whichever is logged more often: PX4's default profile logs them at about 10 and 5 Hz) and
    ``vehicle_local_position`` vx, vy, vz (NED), while OFFBOARD (``vehicle_status.nav_state``) and in flight
    (``takeoff_status.takeoff_state``; each condition is skipped when its topic is not logged).

    In flight, because OFFBOARD starts on the ground: until PX4's take-off state machine reaches FLIGHT, the
    vehicle is landed, spooling up or in the take-off ramp (``MPC_TKO_RAMP_T``, 3 s), where it cannot follow
    a vertical setpoint (on PX4 SIH: 2.2 m/s down commanded on the ground, a -1 m/s climb flown at -0.45 m/s),
    and those seconds alone spoiled the z fit (-41 %).
    """
    from pyulog import ULog  # here: only this reader needs it

    names = ["trajectory_setpoint", "vehicle_local_position_setpoint", "vehicle_local_position", "vehicle_status",
             "takeoff_status"]
    try:
        ulog = ULog(str(path), names)
    except Exception as exc:  # noqa: BLE001 - pyulog raises bare Exceptions on foreign files
        raise IdentifyError(f"{path}: not a readable ULog ({exc})") from None
    topics = {d.name: d.data for d in ulog.data_list if d.multi_id == 0}
    setpoints = [t for t in names[:2] if t in topics]
    if not setpoints or "vehicle_local_position" not in topics:
        raise IdentifyError(f"{path}: the ULog needs vehicle_local_position and trajectory_setpoint "
                            "(or vehicle_local_position_setpoint)")
    sp_topic = max(setpoints, key=lambda t: len(topics[t]["timestamp"]))
    sp, lp = topics[sp_topic], topics["vehicle_local_position"]
    u = np.stack([_ulog_field(sp, (f"velocity[{i}]", f"v{a}"), path, sp_topic) for i, a in enumerate(AXES)], axis=1)
    v = np.stack([_ulog_field(lp, (f"v{a}",), path, "vehicle_local_position") for a in AXES], axis=1)
    t_u, t_v = sp["timestamp"] * 1e-6, lp["timestamp"] * 1e-6
    states = [(topics[topic]["timestamp"] * 1e-6, topics[topic][field] == value)
              for topic, field, value in (("vehicle_status", "nav_state", PX4_NAV_OFFBOARD),
                                          ("takeoff_status", "takeoff_state", PX4_TAKEOFF_FLIGHT))
              if topic in topics]
    spans = _state_spans(max(t_u[-1], t_v[-1]), states) if states else ((float(t_v[0]), float(t_v[-1])),)
    return Stream(f"{path} ({sp_topic})", t_u, u, t_v, v, spans)


def read_dataflash(path: Path) -> Stream:
    """An ArduPilot DataFlash log: the guided velocity command (GUIP vX, vY, vZ of type VelAccel, logged as
    each SET_POSITION_TARGET arrives; ArduCopter's NEU frame, z negated to NED) against the velocity the
    position controller measures (PSCN/PSCE/PSCD VN, VE, VD: the EKF's, NED), while GUIDED (the MODE
    messages; the whole log without them).

    Not PSCx TVN/TVE/TVD: that is ArduPilot's own target, the command after its acceleration and jerk
    shaping, which the vehicle follows within about 60 ms; fitting it identifies only the inner loop, while
    the app's setpoint goes through the shaping too (ArduCopter SITL: tau 0.06 s against 0.45 s from the
    app's CSV). A log without GUIP velocity targets (no velocity setpoints flown) cannot identify the vehicle.
    """
    from pymavlink import DFReader

    try:
        log = DFReader.DFReader_binary(str(path), zero_time_base=True)
    except Exception as exc:  # noqa: BLE001 - DFReader raises bare Exceptions on foreign files
        raise IdentifyError(f"{path}: not a readable DataFlash log ({exc})") from None
    rows: dict[str, list[tuple[float, float]]] = {"PSCN": [], "PSCE": [], "PSCD": []}
    keys = {"PSCN": "VN", "PSCE": "VE", "PSCD": "VD"}
    guip: list[tuple[float, float, float, float]] = []
    modes: list[tuple[float, int]] = []
    while True:
        m = log.recv_match(type=["GUIP", "PSCN", "PSCE", "PSCD", "MODE"])
        if m is None:
            break
        name = m.get_type()
        if name == "MODE":
            modes.append((m.TimeUS * 1e-6, int(m.ModeNum)))
        elif name == "GUIP":
            if int(m.Type) == GUIDED_VELACCEL:
                guip.append((m.TimeUS * 1e-6, float(m.vX), float(m.vY), -float(m.vZ)))
        else:
            rows[name].append((m.TimeUS * 1e-6, float(getattr(m, keys[name]))))
    if not all(rows.values()):
        raise IdentifyError(f"{path}: the log has no PSCN/PSCE/PSCD messages (position controller not logged)")
    if len(guip) < 2:
        raise IdentifyError(f"{path}: the log has no GUIP velocity targets (GUIDED velocity setpoints, as "
                            "the app sends them): nothing to fit the velocity against")
    n = min(len(r) for r in rows.values())
    arr = [np.asarray(rows[k][:n]) for k in ("PSCN", "PSCE", "PSCD")]
    t_v = arr[0][:, 0]
    v = np.stack([a[:, 1] for a in arr], axis=1)
    g = np.asarray(guip)
    mode = np.asarray(modes, float).reshape(-1, 2)
    spans = (_state_spans(float(t_v[-1]), [(mode[:, 0], mode[:, 1] == COPTER_GUIDED)]) if modes
             else ((float(t_v[0]), float(t_v[-1])),))
    return Stream(f"{path} (GUIP)", g[:, 0], g[:, 1:4], t_v, v, spans)


def read_log(path: str | Path) -> Stream:
    """Any of the three log kinds, by its content (CSV header, ULog magic, DataFlash header)."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            head = fh.read(16)
    except OSError as exc:
        raise IdentifyError(f"{p}: cannot read ({exc.strerror})") from None
    if head.startswith(b"ULog"):
        return read_ulog(p)
    if head[:2] == b"\xa3\x95":
        return read_dataflash(p)
    if head.startswith(b"t_s,"):
        return read_csv(p)
    raise IdentifyError(f"{p}: neither an esaf2c-offboard CSV, a PX4 ULog nor an ArduPilot DataFlash log")


def _period(streams: Sequence[Stream], settings: Settings) -> float:
    """The grid period: given, or the coarsest median sample interval of the logs (to 1 ms)."""
    if settings.period_s > 0.0:
        return settings.period_s
    dts = [float(np.median(np.diff(s.t_v_s))) for s in streams if len(s.t_v_s) > 1]
    return max(0.001, round(max(dts, default=0.01), 3))


def on_grid(stream: Stream, period_s: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each span of ``stream`` on a uniform grid: (setpoints (3, L), velocities (3, L) interpolated).

    A setpoint logged at every step (the app's CSV) is held from its stamp, as the autopilot holds it;
    one logged more sparsely than every second grid point (PX4 at 5-10 Hz, ArduPilot at 10 Hz) is
    interpolated instead: holding a snapshot taken up to 0.1 s after the setpoint changed would shift
    it late by half the logging interval on average, and the fitted dead time short by as much.
    Samples with a non-finite stamp or value are dropped first.
    """
    ok_u = np.isfinite(stream.t_u_s) & np.all(np.isfinite(stream.u), axis=1)
    ok_v = np.isfinite(stream.t_v_s) & np.all(np.isfinite(stream.v), axis=1)
    if ok_u.sum() < 2 or ok_v.sum() < 2:
        return []
    stream = Stream(stream.source, stream.t_u_s[ok_u], stream.u[ok_u], stream.t_v_s[ok_v], stream.v[ok_v],
                    stream.spans_s)
    sparse = float(np.median(np.diff(stream.t_u_s))) > 2.0 * period_s
    out = []
    for t0, t1 in stream.spans_s:
        t0 = max(t0, stream.t_u_s[0], stream.t_v_s[0])
        t1 = min(t1, stream.t_u_s[-1], stream.t_v_s[-1])
        if t1 - t0 < 10 * period_s:
            continue
        grid = np.arange(t0, t1, period_s)
        if sparse:
            u = np.stack([np.interp(grid, stream.t_u_s, stream.u[:, i]) for i in range(3)])
        else:
            iu = np.clip(np.searchsorted(stream.t_u_s, grid, side="right") - 1, 0, len(stream.t_u_s) - 1)
            u = stream.u[iu].T
        v = np.stack([np.interp(grid, stream.t_v_s, stream.v[:, i]) for i in range(3)])
        out.append((u, v))
    return out


def _excited(u: np.ndarray, period_s: float, share: float = 0.3, pad_s: float = 2.0) -> np.ndarray:
    """The samples of one axis's setpoint that carry its excitation: those within ``pad_s`` of a sample away
    from the setpoint's median by ``share`` of its largest deviation (the rest is hover, where wind moves
    the velocity and the setpoint hardly does, and the other axes' excitation)."""
    dev = np.abs(u - np.median(u))
    top = float(dev.max())
    if top <= 0.0:
        return np.arange(0)
    pad = int(round(pad_s / period_s))
    hits = np.convolve((dev > share * top).astype(float), np.ones(2 * pad + 1))[pad:pad + len(u)]
    return np.flatnonzero(hits > 0.0)


def identify_axis(axis: str, pieces: Sequence[tuple[np.ndarray, np.ndarray]], period_s: float,
                  settings: Settings) -> dict[str, Any]:
    """One axis fitted from its (setpoint, velocity) pieces (each (L,)): the fit, its held-out score and
    its jackknife standard errors; IdentifyError saying what is missing."""
    us, vs = [], []
    for u, v in pieces:
        idx = _excited(u, period_s)
        us.append(u[idx])
        vs.append(v[idx])
    u_all, v_all = np.concatenate(us), np.concatenate(vs)
    dur = len(u_all) * period_s
    k = settings.blocks
    if dur < settings.min_duration_s or len(u_all) < 16 * k:
        raise IdentifyError(f"axis {axis}: {dur:.1f} s of excited data, at least {settings.min_duration_s:g} s "
                            f"needed (fly mission.kind = \"identify\" with this axis in mission.identify_axes)")
    spread = float(np.std(u_all))
    if spread < settings.min_excitation_mps:
        raise IdentifyError(f"axis {axis}: the setpoint barely moves (std {spread:.3f} m/s, at least "
                            f"{settings.min_excitation_mps:g} m/s needed): raise mission.identify_amplitude_mps")
    top = float(np.max(np.abs(u_all)))
    saturated = float(np.mean(np.abs(u_all) >= 0.98 * top))
    if saturated > settings.max_saturated:
        raise IdentifyError(f"axis {axis}: the setpoint sits at its limit {top:.2f} m/s for {100 * saturated:.0f} % "
                            f"of the data (at most {100 * settings.max_saturated:.0f} %): a saturated "
                            "command says nothing about the response; lower the amplitude or raise the limits")
    whole = fit_fopdt(u_all, v_all, period_s, settings.max_delay_s, unit_gain=settings.unit_gain)
    if not np.isfinite(whole.fit_pct):
        raise IdentifyError(f"axis {axis}: no first order plus dead time model fits the data")
    b = len(u_all) // k
    ub, vb = u_all[:k * b].reshape(k, b), v_all[:k * b].reshape(k, b)
    train_u = np.stack([np.delete(ub, i, axis=0).ravel() for i in range(k)])
    train_v = np.stack([np.delete(vb, i, axis=0).ravel() for i in range(k)])
    folds = fit_fopdt(train_u, train_v, period_s, settings.max_delay_s, unit_gain=settings.unit_gain)
    ok = np.isfinite(folds.fit_pct)
    if ok.sum() < 2:
        raise IdentifyError(f"axis {axis}: too few blocks of the data fit on their own ({int(ok.sum())} of {k})")
    pred = simulate_fopdt(ub, vb[:, 0], folds.gain, folds.tau_s, folds.delay_s, period_s)
    err = np.var(vb - pred, axis=1)[ok].sum()
    var = np.var(vb, axis=1)[ok].sum()
    held_out = 100.0 * (1.0 - err / var) if var > 0.0 else -math.inf
    n_ok = int(ok.sum())
    out: dict[str, Any] = {"gain": float(whole.gain), "tau_s": float(whole.tau_s), "delay_s": float(whole.delay_s),
                           "fit_pct": float(held_out), "fit_pct_train": float(whole.fit_pct)}
    for name in ("gain", "tau_s", "delay_s"):
        vals = getattr(folds, name)[ok]
        out[f"{name}_se"] = float(math.sqrt((n_ok - 1) / n_ok * np.sum((vals - vals.mean()) ** 2)))
    out.update({"duration_s": dur, "excitation_mps": spread, "blocks": n_ok,
                "block_fit_pct": [float(x) for x in fit_pct(vb, pred)]})
    return out


def identify(paths: Sequence[str | Path], axes: Sequence[str] = AXES,
             settings: Settings = Settings()) -> dict[str, Any]:
    """Identify the vehicle from the logs at ``paths``: ``{"axes": {axis: {...}}, "period_s", "logs"}``.

    Several logs are pooled (each on the coarsest grid among them). IdentifyError lists every axis that
    cannot be identified and why.
    """
    if not paths:
        raise IdentifyError("no log given")
    streams = [read_log(p) for p in paths]
    period = _period(streams, settings)
    grids = [piece for s in streams for piece in on_grid(s, period)]
    if not grids:
        raise IdentifyError("no span of the logs under offboard control (OFFBOARD / GUIDED / control steps)")
    result: dict[str, Any] = {"axes": {}, "period_s": period, "logs": [s.source for s in streams]}
    problems = []
    for axis in axes:
        i = AXES.index(axis)
        try:
            result["axes"][axis] = identify_axis(axis, [(u[i], v[i]) for u, v in grids], period, settings)
        except IdentifyError as exc:
            problems.append(str(exc))
    if problems:
        raise IdentifyError("; ".join(problems))
    return result


def vehicle_id_toml(result: dict[str, Any], command: str) -> str:
    """The identification as TOML (``--vehicle-id`` of ``esaf2c-study tune``), headed by its command."""
    import tomli_w

    lines = [f"# Identified by `{command}`",
             "# first order plus dead time per NED axis (esaf2c_offboard.control.response): gain, tau_s, delay_s;",
             "# fit_pct on held-out blocks, *_se jackknife standard errors over the blocks."]
    body = {"period_s": result["period_s"], "logs": result["logs"],
            "axes": {a: {k: v for k, v in r.items() if k != "block_fit_pct"} for a, r in result["axes"].items()}}
    return "\n".join(lines) + "\n\n" + tomli_w.dumps(body)
