"""The reported velocity's bias, estimated online against the reported position's own motion (pure; beyond
the paper).

An autopilot can report a velocity its position does not show: ArduCopter SITL in 2 m/s wind reports vx about
-0.024 m/s in a hover whose x does not move (``docs/reliability.md``). Every controller is given edot = v_ref - v
and the predictor flies the sampled velocity over the dead time, so a bias b holds ESAF2C's sliding surface
S = edot + delta e (eq. 19) at zero with e = b / delta off the reference (12 mm at the shipped x delta), and moves
the predicted position of every controller by about b tau (1 - exp(-d / tau)). The estimate, per NED axis,
once per step of dt seconds:

    b <- b + dt / (tau_b + dt) * (0.5 (v_prev + v) - (p - p_prev) / dt - b)

(the position's difference is the interval's mean velocity, hence the mean of its two samples), bounded to
``max_mps``; the path then flies v - b. Decision: off unless ``tau_b`` > 0, since a vehicle whose velocity and
position agree gains nothing from it and the study's plants have no bias; an interval that is not positive or
is longer than the estimator's ``MAX_GAP_S`` restarts the difference (a pause, a lost stream), and an
innovation above ``JUMP_MPS`` (a position reset: 4 cm in a 50 Hz step) or not finite is dropped. Frames: NED; m, m/s, s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .estimator import MAX_GAP_S

Vec3 = tuple[float, float, float]
#: an innovation above this (m/s) is a jump of the position, not its motion: dropped
JUMP_MPS = 2.0


@dataclass(frozen=True)
class BiasSettings:
    """``tau_s``: the estimate's time constant (s), 0 = off; ``max_mps``: the largest bias it may reach (m/s)."""

    tau_s: float = 0.0
    max_mps: float = 0.1

    @property
    def on(self) -> bool:
        """True when the bias is estimated."""
        return self.tau_s > 0.0


def _update(b: float, inno: float, a: float, m: float) -> float:
    """One axis's step of the estimate: ``b`` moved by ``a`` towards ``inno``, within +-``m``; a jump or NaN dropped."""
    if not abs(inno) <= JUMP_MPS:
        return b
    return min(m, max(-m, b + a * (inno - b)))


class VelocityBias:
    """The bias of one vehicle's reported velocity (plain floats); see the module docstring."""

    def __init__(self, settings: BiasSettings) -> None:
        self.settings = settings
        self.bias: Vec3 = (0.0, 0.0, 0.0)
        self._prev: tuple[Vec3, Vec3] | None = None

    def reset(self) -> None:
        """Forget the last sample (the next one restarts the difference); the bias is kept."""
        self._prev = None

    def correct(self, pos_ned_m: Vec3, vel_ned_mps: Vec3, dt_s: float) -> Vec3:
        """The sample's velocity less the bias, the bias updated with this sample first (m/s)."""
        s = self.settings
        prev, self._prev = self._prev, (pos_ned_m, vel_ned_mps)
        if prev is not None and 0.0 < dt_s <= MAX_GAP_S:
            (p0, v0), a = prev, dt_s / (s.tau_s + dt_s)
            new = [_update(b, 0.5 * (v0[i] + vel_ned_mps[i]) - (pos_ned_m[i] - p0[i]) / dt_s, a, s.max_mps)
                   for i, b in enumerate(self.bias)]
            self.bias = (new[0], new[1], new[2])
        b = self.bias
        return (vel_ned_mps[0] - b[0], vel_ned_mps[1] - b[1], vel_ned_mps[2] - b[2])


class BatchVelocityBias:
    """:class:`VelocityBias` of N vehicles, arrays (N, 3); the same numbers to 1e-12."""

    def __init__(self, n: int, settings: BiasSettings) -> None:
        self.settings = settings
        self.bias = np.zeros((n, 3))
        self._pos = np.zeros((n, 3))
        self._vel = np.zeros((n, 3))
        self._seen = np.zeros(n, dtype=bool)

    def reset(self, which: np.ndarray | None = None) -> None:
        """:meth:`VelocityBias.reset` for every vehicle, or only where ``which`` (N,) is True."""
        self._seen[slice(None) if which is None else which] = False

    def correct(self, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray, dt_s: float | np.ndarray,
                which: np.ndarray | None = None) -> np.ndarray:
        """:meth:`VelocityBias.correct` of the vehicles ``which`` (default all); the others' rows are their
        velocity less their bias, their state kept."""
        s = self.settings
        stepped = np.ones(len(self.bias), dtype=bool) if which is None else which
        dt = np.broadcast_to(np.asarray(dt_s, dtype=float), stepped.shape)
        going = stepped & self._seen & (dt > 0.0) & (dt <= MAX_GAP_S)
        if going.any():
            d = dt[going][:, None]
            inno = 0.5 * (self._vel[going] + vel_ned_mps[going]) - (pos_ned_m[going] - self._pos[going]) / d
            b = self.bias[going]
            new = np.clip(b + d / (s.tau_s + d) * (inno - b), -s.max_mps, s.max_mps)
            self.bias[going] = np.where(np.abs(inno) <= JUMP_MPS, new, b)
        self._pos[stepped] = pos_ned_m[stepped]
        self._vel[stepped] = vel_ned_mps[stepped]
        self._seen |= stepped
        out: np.ndarray = vel_ned_mps - self.bias
        return out
