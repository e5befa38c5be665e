"""The controller in your own loop: one step of the app's control path, from a position sample to a velocity setpoint.

Embed this, not a bare ``make_controller(name, axis).update(e, edot, dt)``: the shipped controller values were tuned
inside the control path (:mod:`esaf2c_offboard.control.path`: delay compensation over the loop's dead time, the
reference read one dead time ahead, the reference's velocity fed forward, the slew and velocity limits), and they
are safe there, not bare (flown bare on a fast loop without integral action, RotorPy's Crazyflie in 1.8 m/s of wind,
IT2-FSMC sinks from 1 m to below the ground and PID is 0.3 m off 10 s after a step). :class:`Embedded` is that path
for one vehicle with the app config's ``[loop]``, ``[vehicle]`` limits and ``[controller]``, the same arithmetic the
app flies; it reads no clock and does no I/O: the times are the samples' own.

    from esaf2c_offboard.embed import make_control_path

    ctl = make_control_path()                            # or make_control_path(load_config("my.toml"))
    vel_ned_mps = ctl.step(t_s, pos_ned_m, vel_ned_mps, reference)   # every sample, at loop.rate_hz

Frames: NED (z down); positions m, velocities m/s, times s. ``reference`` is a fixed point to hold (NED, m)
or a function of time ``t_s -> (pos_ned_m, vel_ned_mps)`` that the path reads ahead of ``t_s``.
Decision: a sample that is not finite, or not later than the last one, is dropped and counted
(``dropped``) and the step returns zero velocity, the hold the app sends while its position is stale: a
controller fed a NaN could keep it in its state for good.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

from esaf2c_offboard.config import AppConfig, controller_params
from esaf2c_offboard.control import AXES, controller_from_config
from esaf2c_offboard.control.path import ZERO, ControlPath, PathStep, Vec3

#: a point to hold (NED, m), or a function of time ``t_s -> (pos_ned_m, vel_ned_mps)``
Reference = Sequence[float] | Callable[[float], tuple[Vec3, Vec3]]


class Embedded:
    """The control path of one vehicle for the user's own loop; see the module docstring."""

    def __init__(self, path: ControlPath) -> None:
        self.path = path
        self.last_step: PathStep | None = None
        self.dropped = 0
        self._t_last: float | None = None

    def step(self, t_s: float, pos_ned_m: Sequence[float], vel_ned_mps: Sequence[float],
             reference: Reference) -> Vec3:
        """The velocity setpoint (NED, m/s) to send for the sample taken at ``t_s`` (s): position (m), velocity (m/s).

        The first step's dt is the loop's period (``loop.rate_hz``), each later one the time since the last sample.
        """
        if len(pos_ned_m) != 3 or len(vel_ned_mps) != 3:
            raise ValueError(f"pos_ned_m and vel_ned_mps must hold 3 numbers each, got {pos_ned_m!r}, {vel_ned_mps!r}")
        if not all(math.isfinite(v) for v in (t_s, *pos_ned_m, *vel_ned_mps)) or (
                self._t_last is not None and t_s <= self._t_last):
            self.dropped += 1
            self.path.hold(ZERO)
            return ZERO
        dt_s = self.path.settings.period_s if self._t_last is None else t_s - self._t_last
        self._t_last = t_s
        pos = (float(pos_ned_m[0]), float(pos_ned_m[1]), float(pos_ned_m[2]))
        vel = (float(vel_ned_mps[0]), float(vel_ned_mps[1]), float(vel_ned_mps[2]))
        self.last_step = self.path.step(t_s, pos, vel, t_s, _reference(reference), dt_s)
        return self.last_step.u

    def reset(self) -> None:
        """After a pause in control (the vehicle flew itself): the path from rest, the next sample's dt the period."""
        self.path.reset()
        self._t_last = None


def make_control_path(cfg: AppConfig | None = None) -> Embedded:
    """:class:`Embedded` with ``cfg``'s controller, loop and limits (None: the app's defaults, as ``AppConfig()``).

    ``esaf2c_offboard.config.load_config(path, overrides)`` reads a TOML and ``--set``-style overrides, e.g.
    ``load_config(None, ["controller.name=pid", "controller.x.kp=2"])``.
    """
    cfg = cfg if cfg is not None else AppConfig()
    controllers = [controller_from_config(controller_params(cfg, a), a) for a in AXES]
    settings = cfg.loop.path_settings(cfg.vehicle.velocity_limits(), cfg.vehicle.max_accel_mps2)
    return Embedded(ControlPath(settings, controllers))


def _reference(reference: Reference) -> Callable[[float], tuple[Vec3, Vec3]]:
    """``reference`` as the path's function of time; a point is held (zero velocity)."""
    if callable(reference):
        return reference
    if len(reference) != 3 or not all(math.isfinite(v) for v in reference):
        raise ValueError(f"reference must be 3 finite NED coordinates (m) or a function of time, got {reference!r}")
    point = (float(reference[0]), float(reference[1]), float(reference[2]))
    return lambda _t: (point, ZERO)
