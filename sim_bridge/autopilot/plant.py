"""The plant the controllers under test fly: the world's quadrotor body with the autopilot's onboard loops (pure).

What an offboard velocity setpoint meets on a PX4-like vehicle (Fig. 5): the setpoint limits,
on an ArduCopter-like one GUIDED's acceleration and jerk shaping (``VehicleParams``' ``sp_`` fields,
:mod:`.shaping`), the command latency, then the onboard cascade every substep, whose rotor thrusts drive the body.
It lives here, not in ``world``, because everything but the rigid body is the autopilot's; it is
a body (subclass) so that the state, the disturbances and the outputs read as the body's.
``Quadrotor`` is the scalar path (the SITL's), ``QuadrotorBatch`` N vehicles for the study.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np

from esaf2c_offboard.control.limits import clamp_rows
from sim_bridge.autopilot.loops import OnboardLoops, OnboardLoopsBatch
from sim_bridge.autopilot.shaping import SetpointShaper, SetpointShaperBatch
from sim_bridge.world.body import QuadrotorBody, check_number, check_vec, substeps
from sim_bridge.world.body_batch import QuadrotorBodyBatch, sincos
from sim_bridge.world.environment import EnvironmentConfig
from sim_bridge.world.params import VehicleParams


class Quadrotor(QuadrotorBody):
    """One simulated quadrotor with its onboard loops and disturbances; pure, seeded, plain floats.

    Starts at rest; on the ground (landed, rotors idle) if ``pos_ned_m`` has z >= 0, otherwise
    in exact hover equilibrium (no wind). ``step`` advances ``dt_s`` in substeps of
    ``params.substep_s``; the velocity setpoint is NED (m/s), limited by the onboard loop to
    ``vel_xy_max_mps`` horizontally and ``climb_max_mps`` / ``descent_max_mps`` vertically.
    """

    def __init__(self, params: VehicleParams = VehicleParams(), env: EnvironmentConfig = EnvironmentConfig(),
                 seed: int = 0, pos_ned_m: Sequence[float] = (0.0, 0.0, 0.0), yaw_rad: float = 0.0) -> None:
        super().__init__(params, env, seed, pos_ned_m, yaw_rad)
        self.loops = OnboardLoops(params, yaw_rad)
        self._limits = params.velocity_limits()
        n_lat = int(round(params.cmd_latency_s / params.substep_s))
        self._fifo: deque | None = deque([(0.0, 0.0, 0.0)] * n_lat) if n_lat else None
        shaped = params.sp_accel_xy_mps2 > 0.0 or params.sp_accel_z_mps2 > 0.0
        self.shaper = SetpointShaper(params.sp_accel_xy_mps2, params.sp_jerk_xy_mps3, params.sp_accel_z_mps2,
                                     params.sp_jerk_z_mps3) if shaped else None
        if not self.on_ground:
            self.set_rotor_thrusts([self.loops.trim(self.ground_effect_ratio())] * 4)

    def step(self, vel_sp_ned_mps: Sequence[float] | np.ndarray, dt_s: float, yaw_sp_rad: float | None = None,
             motors_on: bool = True) -> None:
        """Advance ``dt_s`` (a multiple of ``substep_s``) with velocity setpoint NED (m/s).

        ``yaw_sp_rad`` None keeps the last yaw setpoint; ``motors_on`` False stops the rotors
        (disarmed) and resets the loop integrators.
        """
        cmd = check_vec("vel_sp_ned_mps", vel_sp_ned_mps)
        n_sub = substeps(dt_s, self.substep_s)
        if yaw_sp_rad is not None:
            check_number("yaw_sp_rad", yaw_sp_rad)
            self.loops.yaw_sp_rad = float(yaw_sp_rad)
        cx, cy, cz = cmd = self._limits.clamp((cmd[0], cmd[1], cmd[2]))
        on = bool(motors_on)
        if self.shaper is not None:
            if not on:
                self.shaper.reset()
            cx, cy, cz = cmd = self.shaper.step(cmd, dt_s)
        loops = self.loops
        fifo = self._fifo
        for _ in range(n_sub):
            if fifo is not None:
                fifo.append(cmd)
                cx, cy, cz = fifo.popleft()
            t1, t2, t3, t4 = loops.rotor_commands(cx, cy, cz, on, self.on_ground, self.vx_mps, self.vy_mps,
                                                  self.vz_mps, self.phi_rad, self.theta_rad, self.psi_rad,
                                                  self.p_radps, self.q_radps, self.r_radps)
            self.substep(t1, t2, t3, t4, on)
        self.check_finite()


class QuadrotorBatch(QuadrotorBodyBatch):
    """N quadrotors at once on numpy arrays: the equations of :class:`Quadrotor`, the same random streams per seed.

    The arguments are ``QuadrotorBodyBatch``'s; vehicle i equals ``Quadrotor(params[i], env_i, seeds[i])``.
    """

    def __init__(self, params: VehicleParams | Sequence[VehicleParams], env: EnvironmentConfig, seeds: Sequence[int],
                 pos_ned_m: np.ndarray | Sequence[float] | None = None, noise_power: Sequence[float] | None = None,
                 yaw_rad: float | Sequence[float] = 0.0, wind_on: Sequence[bool] | None = None) -> None:
        super().__init__(params, env, seeds, pos_ned_m, noise_power, yaw_rad, wind_on)
        n, h, a = self.n, self.substep_s, self.arrays
        self.loops = OnboardLoopsBatch(a, n, h, np.broadcast_to(np.asarray(yaw_rad, dtype=float), (n,)))
        self._lat = np.broadcast_to(np.rint(np.asarray(a["cmd_latency_s"]) / h).astype(int), (n,)).copy()
        self._lat_len = int(self._lat.max()) + 1
        self._lat_buf = np.zeros((self._lat_len, 3, n)) if self._lat_len > 1 else None
        self._cols = np.arange(n)
        shaped = np.any(np.asarray(a["sp_accel_xy_mps2"]) > 0.0) or np.any(np.asarray(a["sp_accel_z_mps2"]) > 0.0)
        self.shaper = SetpointShaperBatch(n, a["sp_accel_xy_mps2"], a["sp_jerk_xy_mps3"], a["sp_accel_z_mps2"],
                                          a["sp_jerk_z_mps3"]) if shaped else None
        self.set_rotor_thrusts(self.loops.trim(self.weight_n, self.ground_effect_ratio(), ~self.on_ground))

    def step(self, vel_sp_ned_mps: np.ndarray, dt_s: float, yaw_sp_rad: np.ndarray | float | None = None,
             motors_on: np.ndarray | bool = True) -> None:
        """Advance ``dt_s`` with velocity setpoints (N, 3) NED (m/s); see :meth:`Quadrotor.step`."""
        n = self.n
        cmd = np.array(vel_sp_ned_mps, dtype=float)
        if cmd.shape == (3,):
            cmd = np.tile(cmd, (n, 1))
        if cmd.shape != (n, 3):
            raise ValueError(f"vel_sp_ned_mps must have shape ({n}, 3), got {cmd.shape}")
        if not np.all(np.isfinite(cmd)):
            raise ValueError("vel_sp_ned_mps must be finite")
        n_sub = substeps(dt_s, self.substep_s)
        if yaw_sp_rad is not None:
            ysp = np.broadcast_to(np.asarray(yaw_sp_rad, dtype=float), (n,))
            if not np.all(np.isfinite(ysp)):
                raise ValueError("yaw_sp_rad must be finite")
            self.loops.yaw_sp_rad = ysp.copy()
        on = np.broadcast_to(np.asarray(motors_on, dtype=bool), (n,)).copy()
        a = self.arrays
        cmd = clamp_rows(cmd, a["vel_xy_max_mps"], a["climb_max_mps"], a["descent_max_mps"])
        if self.shaper is not None:
            self.shaper.reset(~on)
            cmd = self.shaper.step(cmd, dt_s)
        cmd = cmd.T.copy()
        for _ in range(n_sub):
            c = cmd
            if self._lat_buf is not None:
                self._lat_buf[self.substep_count % self._lat_len] = cmd
                c = self._lat_buf[(self.substep_count - self._lat) % self._lat_len, :, self._cols].T
            trig = sincos(self.state_rows[6:9])
            self.substep(self.loops.rotor_commands(c, on, self.on_ground, self.state_rows, trig), on, trig)
        self.check_finite()
