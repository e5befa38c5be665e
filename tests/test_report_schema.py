"""The summary JSON is a stable interface: a real flight's and a real swarm's validate against docs/summary.schema.json,
with every key the summary had before the typed report (pinned here)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jsonschema
import pytest

from esaf2c_offboard import cli
from esaf2c_offboard.phases import Action
from esaf2c_offboard.report import exit_reason
from esaf2c_offboard.step import Failsafe, FailsafeReason

SCHEMA = json.loads((Path(__file__).resolve().parents[1] / "docs" / "summary.schema.json").read_text())
SHORT = ['mission.points=[{x_m=0.0, y_m=0.0, alt_m=0.8, hold_s=2.0}]', 'log.dir=""']
#: every key of a single flight's summary before the typed report (collected from a real ``--sitl`` run)
FLIGHT_KEYS = {
    "controller", "autopilot", "rmse_m", "rmse_m.x", "rmse_m.y", "rmse_m.z", "rmse_settled_m", "rmse_settled_m.x",
    "rmse_settled_m.y", "rmse_settled_m.z", "t_r_s", "t_r_s.x", "t_r_s.y", "t_r_s.z", "t_s_s", "t_s_s.x", "t_s_s.y",
    "t_s_s.z", "loop_rate_hz", "loop_rate_target_hz", "wall_rate_hz", "missed_deadlines", "steps", "latency_us",
    "latency_us.p50", "latency_us.p99", "latency_us.max", "counters", "counters.datagrams", "counters.messages",
    "counters.bad_crc", "counters.bad_data", "counters.bad_signature", "counters.foreign_system",
    "counters.foreign_address", "counters.unknown_msgid", "counters.lost", "counters.reordered",
    "counters.duplicates", "counters.rejected_nonfinite", "counters.rejected_jump", "counters.rejected_backwards",
    "counters.vehicle_restarts", "counters.position_resets", "counters.setpoints_sent", "counters.setpoints_guarded",
    "failsafe", "landed", "exit", "mission_time_s", "takeoff", "takeoff.alt_m", "takeoff.in_case",
    "takeoff.reached", "takeoff.duration_s", "failsafes", "response", "response.gain", "response.tau_s",
    "response.delay_s", "response.estimates", "log"}
#: a swarm vehicle's keys besides a flight's (``log`` was not among them; it may be now)
VEHICLE_KEYS = (FLIGHT_KEYS - {"log"}) | {"vehicle", "system_id", "separation_holds", "url", "home_offset_ned_m"}
SWARM_KEYS = {"vehicles", "min_separation_m", "min_separation_limit_m", "separation_holds", "landed", "exit",
              "landing_all", "loop_rate_hz", "missed_deadlines", "latency_us"}


def dotted(d: dict[str, Any], prefix: str = "") -> set[str]:
    """Every key of ``d`` and of its nested dicts, as dotted paths."""
    out = set()
    for k, v in d.items():
        out.add(prefix + k)
        if isinstance(v, dict):
            out |= dotted(v, f"{prefix}{k}.")
    return out


def summary_of(tmp_path: Path, *args: str) -> dict[str, Any]:
    path = tmp_path / "summary.json"
    sets = [a for s in SHORT for a in ("--set", s)]
    code = cli.main(["--sitl", "--no-gusts", "--summary-json", str(path), *sets, *args])
    summary = json.loads(path.read_text())
    assert code in (0, 1) and (code == 0) == (summary["exit"] == "ok")
    return summary


def test_the_schema_is_valid_and_rejects_a_summary_without_a_key():
    jsonschema.Draft202012Validator.check_schema(SCHEMA)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"controller": "esaf2c"}, SCHEMA)


def test_a_real_flights_summary_validates_and_has_every_key_of_before(tmp_path):
    summary = summary_of(tmp_path)
    jsonschema.validate(summary, SCHEMA)
    assert FLIGHT_KEYS <= dotted(summary)
    del summary["rmse_m"]
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(summary, SCHEMA)


def test_a_real_swarms_summary_validates_and_has_every_key_of_before(tmp_path):
    summary = summary_of(tmp_path, "--vehicles", "2", "--set", "swarm.stagger_s=0.0")
    jsonschema.validate(summary, SCHEMA)
    assert set(summary) >= SWARM_KEYS and len(summary["vehicles"]) == 2
    for v in summary["vehicles"]:
        assert VEHICLE_KEYS <= dotted(v)


def test_the_exit_is_a_signals_label_or_an_errors_text_else_the_failsafe_else_the_failed_landing_else_ok():
    signal = Failsafe(FailsafeReason.SIGNAL, Action.LAND, 3.0, "SIGINT")
    error = Failsafe(FailsafeReason.ERROR, Action.EXIT, 3.0, "vehicle not ready")
    assert exit_reason(signal, "geofence", "not landed") == "signal:SIGINT"
    assert exit_reason(error, "geofence", None) == "vehicle not ready"
    assert exit_reason(None, "geofence", "not landed") == "geofence"
    assert exit_reason(None, None, "not landed") == "not landed"
    assert exit_reason(None, None, None) == "ok"
