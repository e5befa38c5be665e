"""The typed flight report: what a flight, a swarm's vehicle and a swarm tell when they end (frozen dataclasses).

Each layer fills its own part once: the flight (:class:`FlightReport`), the swarm its vehicle's place in it
(:class:`SwarmPlace`), the CLI the log's path (``dataclasses.replace``). :meth:`FlightReport.as_dict` is the
summary JSON, a stable interface: its keys keep their names and meanings (add, never rename); its schema is
``docs/summary.schema.json``. Units as in the key names (m, s, Hz, us); positions NED.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

from esaf2c_offboard.control.response import ResponseModel
from esaf2c_offboard.log import Sample
from esaf2c_offboard.metrics import LogHistogram
from esaf2c_offboard.step import Failsafe, FailsafeReason

PerAxis = dict[str, "float | None"]


@dataclass(frozen=True)
class SwarmPlace:
    """A vehicle's place in a swarm: its index, system id, separation holds, link URL and home in the common frame
    (NED m; None before the frame was fixed), the message that gave its home, and its slot: reached (within
    ``swarm.slot_tolerance_m`` at the end of its hold), since when (s of its mission), how far at the end (m),
    how long the separation guard braked it and the avoidance changed its setpoints (s), and those in steps."""

    vehicle: int
    system_id: int
    separation_holds: int
    url: str = ""
    home_offset_ned_m: list[float] | None = None
    home_source: str | None = None
    reached: bool = False
    time_to_slot_s: float | None = None
    slot_distance_m: float | None = None
    held_s: float = 0.0
    avoiding_s: float = 0.0
    guard_steps: int = 0
    avoid_steps: int = 0


@dataclass(frozen=True)
class FlightReport:
    """One flight's summary: the mission's figures (RMSE eq. 35, rise 10-90 %, settling 2 %), the loop, the link,
    how it ended (``exit``: ``"ok"``, a failsafe's label or the error), the take-off and the velocity response."""

    controller: str
    autopilot: str
    rmse_m: PerAxis
    rmse_settled_m: PerAxis
    t_r_s: PerAxis
    t_s_s: PerAxis
    loop_rate_hz: float | None
    loop_rate_target_hz: float
    wall_rate_hz: float | None
    missed_deadlines: int
    steps: int
    latency_us: dict[str, float | None]
    counters: dict[str, int]
    failsafe: str | None
    landed: bool
    exit: str
    mission_time_s: float
    takeoff: dict[str, Any]
    failsafes: list[str] = field(default_factory=list)
    response: dict[str, Any] = field(default_factory=dict)
    log: str | None = None
    swarm: SwarmPlace | None = None

    def as_dict(self) -> dict[str, Any]:
        """The summary JSON's dict (a swarm's vehicle has its place's keys at the top level, as before)."""
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "swarm"}
        if self.swarm is not None:
            out.update({f.name: getattr(self.swarm, f.name) for f in fields(self.swarm)})
        return out


@dataclass(frozen=True)
class SwarmReport:
    """A swarm's summary: each vehicle's report, the least separation seen (m; None: never two flying) and its
    limit, the separation holds, whether all landed, how it ended, the pooled loop rate (Hz) and latency (us), and
    the vehicle steps the separation guard braked, the avoidance changed, and it left unresolved."""

    vehicles: list[FlightReport]
    min_separation_m: float | None
    min_separation_limit_m: float
    separation_holds: int
    landed: bool
    exit: str
    landing_all: str | None
    loop_rate_hz: float | None
    missed_deadlines: int
    latency_us: dict[str, float | None]
    guard_steps: int = 0
    avoid_steps: int = 0
    avoid_unresolved: int = 0

    def as_dict(self) -> dict[str, Any]:
        """The swarm summary JSON's dict."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["vehicles"] = [v.as_dict() for v in self.vehicles]
        return out


@dataclass
class FlightResult:
    """How the flight ended: exit code (0 ok, 1 failsafe or error), reason (the summary's ``exit``), what stopped it
    (typed; None: it flew), landed, the report; the steps if its log kept any; its steps' latency histogram (us)."""

    exit_code: int
    exit_reason: str
    failsafe: str | None
    landed: bool
    report: FlightReport
    samples: list[Sample]
    latency_us: LogHistogram = field(default_factory=LogHistogram)
    stop: Failsafe | None = None

    @property
    def summary(self) -> dict[str, Any]:
        """The summary JSON's dict (:meth:`FlightReport.as_dict`), made anew on each read."""
        return self.report.as_dict()


def exit_reason(stop: Failsafe | None, failsafe: str | None, land_failure: str | None) -> str:
    """The summary's ``exit``: what stopped the flight (a signal's label, ``"signal:SIGINT"``, else its detail,
    an error's text), else the mission's failsafe's label, else why the landing was not confirmed, else ``"ok"``."""
    if stop is not None:
        return stop.label if stop.reason == FailsafeReason.SIGNAL else stop.detail
    return failsafe or land_failure or "ok"


def response_report(model: ResponseModel, estimates: int) -> dict[str, Any]:
    """The summary's ``response``: the velocity response flown with (gain, tau_s s, delay_s s per NED axis) and
    how many online estimates changed it."""
    return {"gain": list(model.gain), "tau_s": list(model.tau_s), "delay_s": list(model.delay_s),
            "estimates": estimates}
