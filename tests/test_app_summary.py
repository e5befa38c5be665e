"""The streaming flight summary: equal to the batch computation it replaced, in bounded memory."""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from esaf2c_offboard import metrics
from esaf2c_offboard.cli import make_link
from esaf2c_offboard.config import load_config
from esaf2c_offboard.control import AXES
from esaf2c_offboard.flight import Flight
from esaf2c_offboard.log import FlightLog, Sample


def batch_summary(samples: Sequence[Sample], change_times_s: Sequence[float], first_target_ned_m: Sequence[float],
                  first_segment_end_s: float, settle_s: float, lead_s: float) -> dict[str, Any]:
    """The summary's figures as the app computed them before it streamed them: from every step kept in memory
    (settled: ``settle_s`` after a change and more than ``lead_s`` before the next)."""
    ctl = [s for s in samples if s.phase == "control"]
    out: dict[str, Any] = {k: {a: None for a in AXES} for k in ("rmse_m", "rmse_settled_m", "t_r_s", "t_s_s")}
    t = np.array([s.t_s for s in ctl])
    pos = np.array([s.pos for s in ctl])
    ref = np.array([s.ref for s in ctl])
    since_change = np.array([min((ti - c for c in change_times_s if c <= ti), default=ti) for ti in t])
    to_change = np.array([min((c - ti for c in change_times_s if c > ti), default=np.inf) for ti in t])
    settled = (since_change >= settle_s) & (to_change > lead_s)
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
    out["mission_time_s"] = float(t[-1] - t[0])
    out["loop_rate_hz"] = (len(ctl) - 1) / out["mission_time_s"]
    out["steps"] = len(ctl)
    lat = [s.latency_us for s in ctl if s.latency_us is not None]
    out["latency_us"] = {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                         "max": float(max(lat))}
    return out


def test_streaming_summary_equals_the_batch_computation_on_a_recorded_flight(sitl_vehicle):
    # 4x, not 8x: with the defaults tuned with slow_loop, at 8x the online response estimate reached 0.44 / 0.50 s
    # of dead time on x / y and the first step never settled within its 4 s; at 6x it settled in 2 of 4 runs, 4x: 5 of 5
    sitl = sitl_vehicle(autopilot="px4", speed=4.0, rules={"prearm_delay_s": 0.0})
    cfg = load_config(None, [f'link.url="{sitl.url}"', 'log.dir=""', "link.connect_timeout_s=5.0",
                             "failsafe.position_max_age_s=1.0", "log.settle_s=1.0",
                             ("mission.points=[{x_m=0.7, y_m=0.8, alt_m=1.0, hold_s=4.0}, "
                              "{x_m=0.2, y_m=0.8, alt_m=1.2, hold_s=2.0}]")])

    async def main() -> tuple[Any, Flight]:
        link = make_link(cfg)
        flight = Flight(cfg, link, FlightLog(keep_samples=True))
        try:
            return await asyncio.wait_for(flight.run(), 40.0), flight
        finally:
            await link.close()

    result, flight = asyncio.run(main())
    assert result.exit_code == 0, result.exit_reason
    m = flight.mission
    assert m is not None and len(m.change_times_s) == 2
    want = batch_summary(result.samples, m.change_times_s, m.first_target_ned_m, m.change_times_s[1], 1.0,
                         cfg.loop.reference_lead_s)
    got = result.summary
    assert got["steps"] == want["steps"] > 500
    for key in ("rmse_m", "rmse_settled_m", "t_r_s", "t_s_s"):
        for a in AXES:
            assert (got[key][a] is None) == (want[key][a] is None), (key, a)
            if want[key][a] is not None:
                assert got[key][a] == pytest.approx(want[key][a], rel=1e-9, abs=1e-12), (key, a)
    assert sum(v is not None for v in got["t_s_s"].values()) >= 2     # the first step was measured
    assert got["mission_time_s"] == pytest.approx(want["mission_time_s"], rel=1e-12)
    assert got["loop_rate_hz"] == pytest.approx(want["loop_rate_hz"], rel=1e-12)
    for q in ("p50", "p99", "max"):                                    # the histogram's documented 0.05 %
        assert got["latency_us"][q] == pytest.approx(want["latency_us"][q], rel=5e-4), q


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-0.5, 1.5), min_size=3, max_size=80), st.floats(0.0, 0.3))
def test_step_response_online_equals_rise_and_settling_time_over_the_samples(ys: list[float], t_step_s: float):
    t = 0.01 * np.arange(len(ys))
    online = metrics.StepResponse(0.1, 1.0, t_step_s)
    for ti, y in zip(t, ys):
        online.add(float(ti), y)
    assert online.rise_time() == metrics.rise_time(t, ys, 0.1, 1.0)
    assert online.settling_time() == metrics.settling_time(t, ys, 0.1, 1.0, t_step_s=t_step_s)


def test_log_histogram_percentiles_are_within_half_a_bin_of_numpys():
    rng = np.random.default_rng(3)
    values = np.concatenate([rng.lognormal(np.log(200.0), 0.4, 20000), rng.uniform(2000.0, 9000.0, 300)])
    hist = metrics.LogHistogram()
    for v in values:
        hist.add(float(v))
    for q in (0, 1, 50, 90, 99, 99.9, 100):
        exact = float(np.percentile(values, q))
        assert abs(hist.percentile(q) - exact) <= 5e-4 * exact, q
    assert hist.max == values.max() and metrics.LogHistogram().percentile(50) is None


def test_running_rmse_equals_the_batch_rmse():
    rng = np.random.default_rng(4)
    ref, y = rng.normal(size=5000), rng.normal(size=5000)
    r = metrics.RunningRmse()
    for a, b in zip(ref, y):
        r.add(float(a), float(b))
    assert r.value() == pytest.approx(metrics.rmse(ref, y), rel=1e-12) and metrics.RunningRmse().value() is None
