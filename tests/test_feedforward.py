"""The reference's velocity as a feed-forward of the control path, alike for every controller (pure)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from esaf2c_offboard.config import load_config
from esaf2c_offboard.control import AXES, make_batch_controller, make_controller
from esaf2c_offboard.control.estimator import EstimatorSettings
from esaf2c_offboard.control.path import BatchControlPath, ControlPath, PathSettings
from esaf2c_offboard.mission import Mission, MissionTable
from esaf2c_offboard.mission.config import MissionConfig

T = 0.01


def _scalar(settings: PathSettings, name: str) -> ControlPath:
    return ControlPath(settings, [make_controller(name, a) for a in AXES])


def _fly(settings: PathSettings, name: str, mission: Mission, tau_s: float = 0.3, delay_steps: int = 5,
         ) -> float:
    """Fly ``mission`` through the scalar path on a first-order-plus-dead-time velocity response; the RMSE (m)."""
    path = _scalar(settings, name)
    p, v = np.array(mission.first_target_ned_m), np.zeros(3)
    lag = [np.zeros(3)] * delay_steps
    err = []
    for k in range(round(mission.duration_s / T)):
        out = path.step(k * T, tuple(p), tuple(v), k * T, mission.reference, T)
        lag.append(np.array(out.u))
        v = v + (lag.pop(0) - v) * (T / tau_s)
        p = p + v * T
        err.append(np.subtract(mission.reference((k + 1) * T)[0], p))
    return float(np.sqrt(np.mean(np.square(err), axis=0)).max())


def test_hover_setpoints_do_not_change_with_the_feed_forward() -> None:
    hover = Mission(load_config().mission, (0.0, 0.0, 0.0))
    on, off = _scalar(PathSettings(), "esaf2c"), _scalar(PathSettings(feedforward=0.0), "esaf2c")
    p = (0.0, 0.0, -0.5)
    for k in range(300):
        a = on.step(k * T, p, (0.0, 0.0, 0.0), k * T, hover.reference, T)
        b = off.step(k * T, p, (0.0, 0.0, 0.0), k * T, hover.reference, T)
        assert a.u == b.u and a.u_ff == (0.0, 0.0, 0.0)


def test_feed_forward_is_the_reference_velocity_a_dead_time_and_a_time_constant_ahead() -> None:
    settings = PathSettings(predict_s=0.05, feedforward=0.8, feedforward_accel=1.0, max_accel_mps2=1000.0)
    path = _scalar(settings, "pid")

    def ramp(t: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        return (0.1 * t * t, 0.0, -1.0), (0.2 * t, 0.0, 0.0)

    out = path.step(0.0, (0.1 * 2.05 ** 2, 0.0, -1.0), (0.2 * 2.05, 0.0, 0.0), 2.0, ramp, T)
    assert out.u_ff[0] == pytest.approx(0.8 * 0.2 * (2.0 + 0.05 + 0.3))
    assert out.u[0] == pytest.approx(out.u_raw[0] + out.u_ff[0])


@pytest.mark.parametrize("name", ["esaf2c", "pid"])
def test_feed_forward_tracks_a_figure8_that_feedback_alone_chases(name: str) -> None:
    fig8 = Mission(MissionConfig(kind="figure8", shape_laps=1), (0.0, 0.0, -1.0))
    settings = PathSettings(predict_s=0.05)
    chased = _fly(PathSettings(predict_s=0.05, feedforward=0.0), name, fig8)
    tracked = _fly(settings, name, fig8)
    assert tracked < 0.02 < chased
    assert tracked < 0.3 * chased


@pytest.mark.parametrize("predict_s", [0.05, None])
def test_batch_feed_forward_equals_the_scalar_one(predict_s: float | None) -> None:
    n = 2
    settings = PathSettings(predict_s=predict_s, estimator=EstimatorSettings(first_fit_s=0.5, refit_s=0.5))
    missions = [Mission(MissionConfig(kind="figure8"), (0.0, 0.0, -1.0)),
                Mission(MissionConfig(kind="circle"), (1.0, 0.0, -1.0))]
    table = MissionTable(missions, [(0.0, 0.0, 0.0)] * n)
    scalar = [_scalar(settings, "esaf2c") for _ in range(n)]
    batch = BatchControlPath(settings, [[(slice(None), make_batch_controller("esaf2c", a, n))] for a in AXES], n)

    def reference(t_m: float, lead: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return table.reference(t_m + lead)

    p = np.array([m.first_target_ned_m for m in missions])
    v = np.zeros((n, 3))
    worst = 0.0
    for k in range(800):
        step = batch.step(p, v, k * T, reference)
        for i, path in enumerate(scalar):
            out = path.step(k * T, tuple(p[i]), tuple(v[i]), k * T, missions[i].reference, T)
            worst = max(worst, float(np.abs(np.subtract(out.u, step.u[i])).max()))
        assert np.abs(step.u_ff).max() > 0.0 or k < 10
        v += (step.u - v) * (T / 0.3)
        p += v * T
    assert worst < 1e-9
    assert math.isfinite(worst)
