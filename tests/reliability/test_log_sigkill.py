"""No data lost: the flight log survives a SIGKILL of the app mid-flight.

The SITL runs in real time here (speed 1), so 0.2 s of wall time is 0.2 s of flight.
"""

from __future__ import annotations

import csv
import itertools
import logging
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

log = logging.getLogger(__name__)


def _fly_and_kill(sitl, tmp_path: Path, kill_after_s: float) -> tuple[Path, float, float]:
    """Start the app's CLI, SIGKILL it ``kill_after_s`` wall seconds after its take-off (its first control step).

    Returns (log path, monotonic time of the kill, the vehicle's altitude then).
    """
    cmd = [sys.executable, "-m", "esaf2c_offboard", "--url", sitl.url, "--set", f'log.dir="{tmp_path}"',
           "--set", "link.connect_timeout_s=10.0", "--set", "vehicle.prestream_s=0.3",
           "--set", "mission.points=[{x_m=0.2, y_m=0.1, alt_m=0.8, hold_s=20.0}]"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=tmp_path,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        sitl.wait_until(lambda s: s.armed and s.mode == "OFFBOARD" and s.alt_m >= 0.8 - 0.15, 20.0)
        end = time.monotonic() + 10.0
        while not any(tmp_path.glob("flight-*.csv")) and time.monotonic() < end:
            time.sleep(0.005)
        time.sleep(kill_after_s)
        alt = sitl.state().alt_m
        t_kill = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    return next(tmp_path.glob("flight-*.csv")), t_kill, alt


def _check_log(path: Path, t_kill: float) -> list[dict[str, str]]:
    text = path.read_text(encoding="utf-8")
    rows = list(csv.reader(text.splitlines()))
    header, body = rows[0], rows[1:]
    assert text.endswith("\n"), "the log ends in the middle of a row"
    assert body and all(len(r) == len(header) for r in body)
    records = [dict(zip(header, r)) for r in body]
    for r in records:
        for key in ("t_s", "wall_s", "x_m", "y_m", "z_m", "u_x", "u_y", "u_z"):
            assert math.isfinite(float(r[key])), (key, r)
    for _, rows in itertools.groupby(records, key=lambda r: r["phase"] == "takeoff"):  # take-off time, mission time
        t = [float(r["t_s"]) for r in rows]
        assert all(b >= a for a, b in itertools.pairwise(t))
    missing_s = t_kill - float(records[-1]["wall_s"])
    assert missing_s <= 0.2, f"the last {missing_s:.3f} s of samples are missing"
    log.info("SIGKILL: %d rows parsed, the last %.0f ms missing", len(records), missing_s * 1000)
    return records


@pytest.mark.timing
def test_flight_log_survives_sigkill_with_at_most_0_2_s_missing(sitl_vehicle, tmp_path: Path):
    sitl = sitl_vehicle(autopilot="px4", speed=1.0, rules={"prearm_delay_s": 0.0})
    path, t_kill, alt = _fly_and_kill(sitl, tmp_path, kill_after_s=1.03)
    records = _check_log(path, t_kill)
    assert alt > 0.1 and len([r for r in records if r["phase"] == "control"]) > 40   # it was flying


@pytest.mark.slow
def test_flight_log_survives_sigkill_at_many_moments(sitl_vehicle, tmp_path: Path):
    for i, after in enumerate((0.05, 0.33, 0.61, 0.97, 1.26, 1.79)):
        sitl = sitl_vehicle(autopilot="px4", speed=1.0, rules={"prearm_delay_s": 0.0})
        d = tmp_path / str(i)
        d.mkdir()
        path, t_kill, _ = _fly_and_kill(sitl, d, kill_after_s=after)
        _check_log(path, t_kill)
