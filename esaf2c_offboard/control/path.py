"""The control path: one step from a position sample to a shaped velocity setpoint (pure).

The app, the study, the tuner and a swarm all fly this, in its scalar form (:class:`ControlPath`,
one vehicle, plain floats, the app's 100-250 Hz loop) or its batch form (:class:`BatchControlPath`,
N vehicles as (N, 3) arrays, stepped every ``period_s``); the two agree to 1e-9 on the same inputs.
One step, per NED axis:

1. delay compensation: the sampled state is advanced over the loop's dead time through the
   vehicle's velocity response, driven by the setpoints still in flight (:mod:`.predictor`); the
   dead time and the response are fixed (``predict_s`` a number) or estimated online
   (``predict_s = "auto"``, :mod:`.estimator`), 0 turns it off;
2. e = x_d - x and edot = v_d - v on the predicted state, with the reference taken one dead time
   ahead (the mission is known in advance, so the response does not lag it by the dead time);
   the reported velocity first less its bias against the position's motion when ``bias`` is on (:mod:`.bias`);
   edot from the reported velocity or a low-pass filtered difference of e (``edot``);
3. the axis controllers (ESAF2C, IT2-FSMC, T1-FSMC or PID): u_raw = controller.update(e, edot, dt);
   every controller alike then gets the feed-forward u_ff = feedforward * v_ref(t + d + feedforward_accel *
   tau), the reference's velocity one dead time d plus a share of the velocity response's time constant tau
   ahead (to first order v_ref(t + d) + feedforward_accel * tau * a_ref(t + d): the inverse of the
   first-order-plus-dead-time response, gain taken as 1), so a moving reference is tracked, not chased;
   a hover's v_ref is 0, so its setpoints do not change;
4. shaping (:mod:`.limits`): each step's change limited to ``max_accel_mps2 * dt`` (the horizontal
   change in norm, as PX4's MPC_ACC_HOR), then the setpoint to the velocity limits (the horizontal
   speed in norm, as MPC_XY_VEL_MAX).

Frames: NED (z down); positions m, velocities m/s, times s (the vehicle clock of the samples).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .base import AxisController, BatchAxisController
from .bias import BatchVelocityBias, BiasSettings, VelocityBias
from .estimator import MAX_GAP_S, EstimatorSettings, ResponseEstimator, UniformSampler
from .limits import VelocityLimits, slew, slew_batch
from .predictor import BatchPredictor, Predictor
from .response import ResponseModel

Vec3 = tuple[float, float, float]
ZERO: Vec3 = (0.0, 0.0, 0.0)
EDOT_SOURCES = ("velocity", "difference")


@dataclass(frozen=True)
class PathSettings:
    """What the path needs beyond the controllers: limits, edot source, delay compensation.

    ``predict_s``: the dead time to compensate (s), 0 = off, None = estimated online ("auto"),
    starting from ``model``'s dead time. ``model``: the velocity response the prediction flies
    through (with a fixed ``predict_s`` its dead time is replaced by ``predict_s``). ``period_s``:
    the nominal control period (the batch form's step, the online estimator's grid). ``feedforward``:
    the gain of the reference's velocity added to the controllers' output, 0 = off; ``feedforward_accel``:
    how many of the response's time constants further ahead that velocity is read (the acceleration term).
    ``bias``: the reported velocity's bias estimate (:mod:`.bias`), off by default.
    Decision: the model's gain is not divided out (an autopilot's velocity loop holds a unit gain, and an
    online gain estimate would scale the feed-forward with its noise).
    """

    limits: VelocityLimits = field(default_factory=VelocityLimits)
    max_accel_mps2: float = 4.0
    edot: str = "velocity"
    edot_filter_hz: float = 20.0
    predict_s: float | None = None
    model: ResponseModel = field(default_factory=ResponseModel)
    estimator: EstimatorSettings = field(default_factory=EstimatorSettings)
    period_s: float = 0.01
    feedforward: float = 1.0
    feedforward_accel: float = 1.0
    bias: BiasSettings = field(default_factory=BiasSettings)

    def __post_init__(self) -> None:
        if self.edot not in EDOT_SOURCES:
            raise ValueError(f"PathSettings.edot must be one of {EDOT_SOURCES}, got {self.edot!r}")
        if self.predict_s is not None and not (math.isfinite(self.predict_s) and 0.0 <= self.predict_s <= 1.0):
            raise ValueError(f"PathSettings.predict_s must be in [0, 1] s or None (auto), got {self.predict_s!r}")

    @property
    def auto(self) -> bool:
        """True when the dead time and the response are estimated online."""
        return self.predict_s is None

    def initial_model(self) -> ResponseModel:
        """The model the prediction starts with (the fixed one, or the prior of the online estimate)."""
        if self.predict_s is None:
            return self.model
        return ResponseModel(self.model.gain, self.model.tau_s, (self.predict_s,) * 3)


def shape_setpoint(u: Vec3, last: Vec3, dt_s: float, s: PathSettings) -> Vec3:
    """``u`` within the slew limit from ``last`` over ``dt_s``, then within the velocity limits (NED, m/s)."""
    return s.limits.clamp(slew(u, last, s.max_accel_mps2 * dt_s))


def shape_setpoints(u: np.ndarray, last: np.ndarray, dt_s: float | np.ndarray, s: PathSettings) -> np.ndarray:
    """:func:`shape_setpoint` for (N, 3) arrays; ``dt_s`` one, or one per row (N,)."""
    return s.limits.clamp_batch(slew_batch(u, last, s.max_accel_mps2 * dt_s))


@dataclass(frozen=True)
class PathStep:
    """What one step of the path computed (NED): the controllers' inputs and outputs and the prediction.

    ``ref``/``ref_vel`` the reference one dead time ahead (m, m/s), ``pos_hat``/``vel_hat`` the predicted
    state, ``e``/``edot`` the controller inputs, ``u_raw`` the controller outputs, ``u`` the shaped
    setpoint of ``u_raw + u_ff`` and ``u_ff`` the feed-forward (m/s).
    """

    ref: Vec3
    ref_vel: Vec3
    pos_hat: Vec3
    vel_hat: Vec3
    e: Vec3
    edot: Vec3
    u_raw: Vec3
    u: Vec3
    u_ff: Vec3 = ZERO


class ControlPath:
    """The scalar control path of one vehicle; see the module docstring."""

    def __init__(self, settings: PathSettings, controllers: Sequence[AxisController]) -> None:
        if len(controllers) != 3:
            raise ValueError(f"ControlPath needs 3 axis controllers (x, y, z), got {len(controllers)}")
        self.settings = settings
        self.controllers = list(controllers)
        self.predictor = Predictor(settings.initial_model(), settings.estimator.max_delay_s)
        self.estimator = (ResponseEstimator(1, settings.period_s, settings.model, settings.estimator)
                          if settings.auto else None)
        self._sampler = UniformSampler(settings.period_s)
        self.bias = VelocityBias(settings.bias) if settings.bias.on else None
        self.last: Vec3 = ZERO
        self._e_prev: Vec3 | None = None
        self._d: Vec3 = ZERO
        self._unestimated: tuple[float, Vec3, Vec3] | None = None

    @property
    def model(self) -> ResponseModel:
        """The response model the prediction uses now."""
        return self.predictor.model

    @property
    def estimates(self) -> int:
        """Accepted online estimates of the axes so far."""
        return int(self.estimator.updates.sum()) if self.estimator is not None else 0

    def reset(self) -> None:
        """After a pause in control (the vehicle flew itself): no setpoint in flight, no derivative kick, from rest."""
        self.estimate()   # a step's estimate left for later belongs before the reset
        self.predictor.reset()
        self._sampler.reset()
        if self.estimator is not None:
            self.estimator.reset()
        if self.bias is not None:
            self.bias.reset()
        self.last = ZERO
        self._e_prev = None
        self._d = ZERO

    def step(self, t_s: float, pos_ned_m: Vec3, vel_ned_mps: Vec3, mission_t_s: float,
             reference: Callable[[float], tuple[Vec3, Vec3]], dt_s: float, estimate: bool = True) -> PathStep:
        """One step from the sample taken at vehicle time ``t_s`` (mission time ``mission_t_s``), ``dt_s`` after
        the last.

        ``estimate`` False leaves the online estimate's part of the step to :meth:`estimate`."""
        s = self.settings
        if self.bias is not None:
            vel_ned_mps = self.bias.correct(pos_ned_m, vel_ned_mps, dt_s)
        pos_hat, vel_hat = self.predictor.predict(t_s, pos_ned_m, vel_ned_mps)
        delay = self.predictor.delay_s
        refs = {d: reference(mission_t_s + d) for d in set(delay)}
        ref = (refs[delay[0]][0][0], refs[delay[1]][0][1], refs[delay[2]][0][2])
        ref_vel = (refs[delay[0]][1][0], refs[delay[1]][1][1], refs[delay[2]][1][2])
        e = (ref[0] - pos_hat[0], ref[1] - pos_hat[1], ref[2] - pos_hat[2])
        if s.edot == "velocity":
            edot = (ref_vel[0] - vel_hat[0], ref_vel[1] - vel_hat[1], ref_vel[2] - vel_hat[2])
        else:
            edot = self._difference(e, dt_s)
        cx, cy, cz = self.controllers
        u_raw = (cx.update(e[0], edot[0], dt_s), cy.update(e[1], edot[1], dt_s), cz.update(e[2], edot[2], dt_s))
        if not all(math.isfinite(v) for v in u_raw):
            return PathStep(ref, ref_vel, pos_hat, vel_hat, e, edot, u_raw, self.last)
        ff = ZERO
        if s.feedforward != 0.0:
            tau = self.predictor.model.tau_s
            lead = (delay[0] + s.feedforward_accel * tau[0], delay[1] + s.feedforward_accel * tau[1],
                    delay[2] + s.feedforward_accel * tau[2])
            vff = {d: reference(mission_t_s + d)[1] for d in set(lead)}
            k = s.feedforward
            ff = (k * vff[lead[0]][0], k * vff[lead[1]][1], k * vff[lead[2]][2])
        u = shape_setpoint((u_raw[0] + ff[0], u_raw[1] + ff[1], u_raw[2] + ff[2]), self.last, dt_s, s)
        self.last = u
        self.predictor.record(t_s, u)
        if self.estimator is not None:
            self._unestimated = (t_s, u, vel_ned_mps)
            if estimate:
                self.estimate()
        return PathStep(ref, ref_vel, pos_hat, vel_hat, e, edot, u_raw, u, ff)

    def hold(self, u_ned_mps: Vec3) -> None:
        """A setpoint was sent outside :meth:`step` (zero velocity while the position is stale)."""
        self.last = u_ned_mps

    def _difference(self, e: Vec3, dt_s: float) -> Vec3:
        if self._e_prev is None:
            self._e_prev = e
            return ZERO
        alpha = dt_s / (dt_s + 1.0 / (2.0 * math.pi * self.settings.edot_filter_hz))
        prev, d = self._e_prev, self._d
        self._d = (d[0] + alpha * ((e[0] - prev[0]) / dt_s - d[0]), d[1] + alpha * ((e[1] - prev[1]) / dt_s - d[1]),
                   d[2] + alpha * ((e[2] - prev[2]) / dt_s - d[2]))
        self._e_prev = e
        return self._d

    def estimate(self) -> bool:
        """:meth:`BatchControlPath.estimate` of this vehicle: the last step's samples on the estimator's grid."""
        if self._unestimated is None:
            return False
        t_s, u, v = self._unestimated
        self._unestimated = None
        est = self.estimator
        assert est is not None
        points, restarted = self._sampler.add(t_s, u, v)
        if restarted:
            est.reset()
        changed = False
        for up, vp in points:
            changed |= est.record_one(up, vp)
        if changed:
            self.predictor.set_model(est.model(0))
        return changed


@dataclass(frozen=True)
class BatchStep:
    """One batch step's arrays (N, 3): as :class:`PathStep`."""

    ref: np.ndarray
    ref_vel: np.ndarray
    pos_hat: np.ndarray
    vel_hat: np.ndarray
    e: np.ndarray
    edot: np.ndarray
    u_raw: np.ndarray
    u: np.ndarray
    u_ff: np.ndarray


#: which vehicles each batch controller flies: (index into the N vehicles, controller); in a ``joint`` plan a
#: controller flies the three axes of its vehicles at once (``BatchFuzzySlidingModeController.stacked``), its
#: systems the vehicles' x, then their y, then their z
AxisPlan = Sequence[tuple[slice | np.ndarray, BatchAxisController]]
#: the batch reference: (mission time s, scalar or (N,), look-ahead (N, 3) s) -> reference position and velocity (N, 3)
BatchReference = Callable[[float | np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


class BatchControlPath:
    """The control path of N vehicles stepped together every ``settings.period_s``; see the module docstring.

    ``plans[a]`` lists, for axis a (x, y, z), which vehicles each batch controller flies (one
    controller type and parameter set each), so vehicles with different controllers share a step.

    A swarm steps only the vehicles whose position arrived (``which``), each with its own dt and
    mission time: the others keep their controller state, their setpoints in flight and their last
    setpoint, so a vehicle's numbers do not depend on when the others step. A step ``dt_s`` of k
    periods (a stream slower than the loop, a lost position) held the last setpoint k periods: the
    prediction flies it over k slots and the online estimate gets the k - 1 grid points between, the
    setpoint held and the velocity interpolated, as the scalar path's :class:`UniformSampler` makes
    them (a gap over ``MAX_GAP_S`` restarts the estimate). Decision: k is dt rounded to whole periods
    (the batch's slots are periods), so the two forms agree to 1e-9 when the stamps are whole periods
    apart and within half a period of a stamp's jitter otherwise.
    """

    def __init__(self, settings: PathSettings, plans: Sequence[AxisPlan], n: int,
                 fit_phase: np.ndarray | None = None, joint: AxisPlan = ()) -> None:
        """``fit_phase``: see :class:`~.estimator.ResponseEstimator` (``phase``). ``joint``: vehicles whose three
        axes one controller flies (one update instead of three), in addition to ``plans``."""
        if len(plans) != 3:
            raise ValueError(f"BatchControlPath needs a plan per axis (x, y, z), got {len(plans)}")
        self.settings = settings
        self.plans = [list(p) for p in plans]
        self.joint = list(joint)
        self.n = n
        self.predictor = BatchPredictor(n, settings.initial_model(), settings.period_s,
                                        settings.estimator.max_delay_s)
        self.estimator = (ResponseEstimator(n, settings.period_s, settings.model, settings.estimator, fit_phase)
                          if settings.auto else None)
        self.bias = BatchVelocityBias(n, settings.bias) if settings.bias.on else None
        self.last = np.zeros((n, 3))
        self._e_prev = np.zeros((n, 3))
        self._e_seen = np.zeros(n, dtype=bool)   # per vehicle: a first e is known (the difference edot)
        self._sampled = np.zeros(n, dtype=bool)  # per vehicle: a step since the start or a reset (dt means a gap)
        self._v_prev = np.zeros((n, 3))          # and its velocity sample then (m/s)
        self._d = np.zeros((n, 3))
        #: the last step's part for :meth:`estimate`: (u, v, which, the periods held and what was held, dt or None)
        self._unestimated: tuple[np.ndarray, np.ndarray, np.ndarray | None,
                                 tuple[np.ndarray, np.ndarray, np.ndarray] | None] | None = None

    def reset(self, which: np.ndarray | None = None) -> None:
        """:meth:`ControlPath.reset` for every vehicle, or only where ``which`` (N,) is True."""
        self.estimate()
        rows = slice(None) if which is None else which
        self.predictor.reset(which)
        if self.estimator is not None:
            self.estimator.reset(which)
        if self.bias is not None:
            self.bias.reset(which)
        self.last[rows] = 0.0
        self._e_seen[rows] = False
        self._sampled[rows] = False
        self._d[rows] = 0.0

    def step(self, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray, mission_t_s: float | np.ndarray,
             reference: BatchReference, dt_s: np.ndarray | None = None,
             which: np.ndarray | None = None, estimate: bool = True) -> BatchStep:
        """One period for the N vehicles from their samples (N, 3) at mission time ``mission_t_s`` (one, or (N,)).

        ``dt_s`` (N,) the controllers' step per vehicle (default: ``period_s``); ``which`` (N,) the vehicles
        stepped (default: all): the others' rows of the result are not meaningful and their state is kept.
        ``estimate`` False leaves the online estimate's part of the step to :meth:`estimate` (see there);
        ``vel_ned_mps`` and ``which`` are read then, so they must not change before.
        """
        s = self.settings
        pred = self.predictor
        if self.bias is not None:
            vel_ned_mps = self.bias.correct(pos_ned_m, vel_ned_mps, s.period_s if dt_s is None else dt_s, which)
        held = self._held_periods(dt_s, which)
        gaps = None   # for the estimate: the periods held, the setpoints held over them, each vehicle's dt
        if held is not None:
            gaps = (held, pred.newest.copy(), np.asarray(dt_s))
            pred.hold(held)
        pos_hat, vel_hat = pred.predict(pos_ned_m, vel_ned_mps)
        ref, ref_vel = reference(mission_t_s, pred.delay_s)
        e = ref - pos_hat
        dt: float | np.ndarray = s.period_s if dt_s is None else dt_s
        if which is not None:
            dt = np.where(which, dt, 0.0)
        if s.edot == "velocity":
            edot = ref_vel - vel_hat
        else:
            edot = self._difference(e, dt, which)
        u_raw = np.empty((self.n, 3))
        for a, plan in enumerate(self.plans):
            ea, eda = e[:, a], edot[:, a]
            for idx, ctrl in plan:
                u_raw[idx, a] = ctrl.update(ea[idx], eda[idx], dt if isinstance(dt, float) else dt[idx])
        for idx, ctrl in self.joint:
            ej, edj = e[idx].T, edot[idx].T   # (3, m): x of every vehicle, then y, then z
            dtj = dt if isinstance(dt, float) else np.tile(dt[idx], 3)
            u_raw[idx] = ctrl.update(ej.ravel(), edj.ravel(), dtj).reshape(ej.shape).T
        ff = np.zeros((self.n, 3))
        if s.feedforward != 0.0:
            ff = s.feedforward * reference(mission_t_s, pred.delay_s + s.feedforward_accel * pred.tau_s)[1]
        u = shape_setpoints(u_raw + ff, self.last, dt, s)
        if which is not None:
            u[~which] = self.last[~which]
        self.last = u
        pred.record(u, which)
        if self.estimator is not None:
            # deferred, a copy of u: a hold before estimate() writes into self.last (u); the caller's arrays are read
            self._unestimated = (u if estimate else u.copy(), vel_ned_mps, which, gaps)
            if estimate:
                self.estimate()
        self._sampled[slice(None) if which is None else which] = True
        return BatchStep(ref, ref_vel, pos_hat, vel_hat, e, edot, u_raw, u, ff)

    def replace_sent(self, u_ned_mps: np.ndarray, which: np.ndarray) -> None:
        """The setpoints (N, 3) NED m/s sent instead of the last step's ``u`` by the vehicles ``which`` (N,) (a
        swarm's collision avoidance changed them): the last setpoint, the newest one in flight of the prediction
        and the online estimate's sample of the step become them."""
        self.last[which] = u_ned_mps[which]
        self.predictor.newest[which] = u_ned_mps[which]
        if self._unestimated is not None:   # a step's estimate left for later holds a copy of its u
            self._unestimated[0][which] = u_ned_mps[which]

    def _held_periods(self, dt_s: np.ndarray | None, which: np.ndarray | None) -> np.ndarray | None:
        """Per vehicle, the periods beyond one its last setpoint was held before this step (dt in whole periods,
        0 at a first step); None when every one is 0."""
        if dt_s is None:
            return None
        stepped = self._sampled if which is None else which & self._sampled
        held = np.where(stepped, np.rint(np.asarray(dt_s) / self.settings.period_s) - 1.0, 0.0).astype(int)
        return held if held.max(initial=0) > 0 else None

    def estimate(self) -> bool:
        """The online estimate's part of the last step (its samples; a refit when one is due), left by
        :meth:`step` with ``estimate`` False; True when it changed a model. Before the next step every number is
        the same as inline: the app and a swarm run it once the setpoints are out (a refit of 8 vehicles took
        3 ms, a one-vehicle one 0.3 ms, in their latency)."""
        if self._unestimated is None:
            return False
        u, v, which, gaps = self._unestimated
        self._unestimated = None
        est = self.estimator
        assert est is not None
        changed = False
        if gaps is not None:   # the grid points a slower step skipped (see the class docstring)
            held, u_held, dt_s = gaps
            restart = (held > 0) & (dt_s > MAX_GAP_S + 1e-9)
            if restart.any():
                est.reset(restart)
                held = np.where(restart, 0, held)
            v_prev = self._v_prev
            for j in range(1, int(held.max(initial=0)) + 1):
                w = (j / (held + 1.0))[:, None]
                changed |= est.record(u_held, v_prev + w * (v - v_prev), held >= j)
        rows = slice(None) if which is None else which
        self._v_prev[rows] = v[rows]
        changed |= est.record(u, v, which)
        if not changed:
            return False
        self.predictor.set_model(est.gain, est.tau_s, est.delay_s)
        return True

    def _difference(self, e: np.ndarray, dt: float | np.ndarray, which: np.ndarray | None) -> np.ndarray:
        """The low-pass filtered difference of e (N, 3), zero at a vehicle's first step, as
        :meth:`ControlPath._difference`."""
        stepped = np.ones(self.n, dtype=bool) if which is None else which
        first = stepped & ~self._e_seen
        going = stepped & self._e_seen
        if going.any():
            dtg = dt if isinstance(dt, float) else dt[going][:, None]
            alpha = dtg / (dtg + 1.0 / (2.0 * math.pi * self.settings.edot_filter_hz))
            d = self._d[going]
            self._d[going] = d + alpha * ((e[going] - self._e_prev[going]) / dtg - d)
        self._d[first] = 0.0
        self._e_prev[stepped] = e[stepped]
        self._e_seen |= stepped
        return self._d.copy()

    def vehicle(self, i: int) -> VehiclePath:
        """Vehicle ``i``'s view of the batch: what a flight reads and sets on its own path."""
        return VehiclePath(self, i)


class VehiclePath:
    """One vehicle of a :class:`BatchControlPath`, seen as a flight sees its :class:`ControlPath`: its last
    setpoint, its response model and estimates; hold and reset act on its row only."""

    def __init__(self, batch: BatchControlPath, i: int) -> None:
        self.batch = batch
        self.i = i
        self._row = np.zeros(batch.n, dtype=bool)
        self._row[i] = True

    @property
    def last(self) -> Vec3:
        """The vehicle's last setpoint (NED, m/s)."""
        x, y, z = self.batch.last[self.i].tolist()
        return (x, y, z)

    @property
    def model(self) -> ResponseModel:
        """The response model its prediction uses now (the online estimate's, else the fixed one)."""
        src = self.batch.estimator if self.batch.estimator is not None else self.batch.predictor
        i = self.i
        return ResponseModel(tuple(src.gain[i].tolist()), tuple(src.tau_s[i].tolist()),
                             tuple(src.delay_s[i].tolist()))

    @property
    def estimates(self) -> int:
        """Accepted online estimates of its axes so far."""
        est = self.batch.estimator
        return int(est.updates[self.i].sum()) if est is not None else 0

    def hold(self, u_ned_mps: Vec3) -> None:
        """A setpoint was sent outside the batch step (zero velocity while the position is stale, a brake)."""
        self.batch.last[self.i] = u_ned_mps

    def reset(self) -> None:
        """:meth:`ControlPath.reset` for this vehicle only."""
        self.batch.reset(self._row)
