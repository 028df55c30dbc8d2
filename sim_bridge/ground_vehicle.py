"""Ground robots in the lockstep simulator: the diff-drive dynamics under the ground
controller, with the same ``sense`` / ``act`` interface as ``sim_bridge.lockstep``'s
quadrotor vehicles.

The robot (``sim_bridge.physics.diffdrive`` at the physics rate) starts at rest on its
trajectory's first point, facing along the trajectory's first motion, and stays on the
ground plane ``z`` of that point. Its estimate is the truth plus the scenario's sensor
noise (a robot's odometry and positioning fix; no filter). On stale telemetry it stops
(``v = omega = 0``), the ground counterpart of the quadrotor's level hover. Wind does not
act on a ground robot; a push (``tracking_disturbance``) is refused, not ignored.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from onboard.control.ground import (
    GroundControllerState,
    GroundEstimate,
    GroundGains,
    flat_feedforward,
    ground_update,
)
from sim_bridge.physics.diffdrive import DiffDriveParams, DiffDriveState, step


def diffdrive_params(robot: Any, ground_z_m: float) -> DiffDriveParams:
    """The simulator model of a ``diff_drive`` vehicle file (``RobotParams``)."""
    return DiffDriveParams(robot.track_width_m, robot.wheel_speed_max_mps,
                           robot.wheel_accel_max_mps2, robot.wheel_time_constant_s,
                           robot.slip, robot.noise_mps, ground_z_m)


def robot_gains(robot: Any) -> GroundGains:
    """Controller gains for a robot: its wheels' speed and turn-rate limits, and an
    acceleration command the wheels can follow (their rim acceleration)."""
    v_max, w_max = robot.body_limits()
    return GroundGains(v_max_mps=v_max, omega_max_radps=w_max,
                       a_max_mps2=robot.wheel_accel_max_mps2)


def start_heading_rad(traj: Any) -> float:
    """Heading along the trajectory's first motion (its first non-zero derivative)."""
    t0 = traj.t0
    for dt in (0.0, 0.05, 0.2, 1.0):
        f = traj.flat_outputs(t0 + dt)
        th, v, _ = flat_feedforward(f[1][0], f[1][1], f[2][0], f[2][1])
        if v > 1e-6 or math.hypot(f[2][0], f[2][1]) > 1e-9:
            return th
    return 0.0


class GroundVehicle:
    """A differential-drive robot flown (driven) by :mod:`onboard.control.ground`."""

    def __init__(self, robot: Any, traj: Any, scen: Any, rng: np.random.Generator,
                 push: Any = None) -> None:
        if push is not None:
            raise ValueError(f"tracking_disturbance: not supported for ground robot "
                             f"{robot.name!r} (a push is a force of the air on an aircraft)")
        p0 = np.asarray(traj.eval(traj.t0), dtype=float)
        self._params = diffdrive_params(robot, float(p0[2]))
        self._gains = robot_gains(robot)
        self._state = DiffDriveState(float(p0[0]), float(p0[1]), start_heading_rad(traj),
                                     z_m=float(p0[2]))
        self._ctrl = GroundControllerState()
        self._std = (scen.sensors.position_std_m, scen.sensors.velocity_std_mps)
        self._n_sub = max(int(round(scen.physics_hz / scen.control_hz)), 1)
        self._rng = rng
        self._est: GroundEstimate | None = None
        self._stop = False

    def _truth(self) -> tuple[np.ndarray, np.ndarray]:
        s = self._state
        return np.array(s.p_enu_m), np.array(s.v_enu_mps(self._params))

    def sense(self, t: float, traj: Any, t_ref: float | None = None, fix: Any = None) -> Any:
        from sim_bridge.lockstep import _Truth

        p, v = self._truth()
        n = self._rng.standard_normal(4)
        p_est = p + self._std[0] * np.array([n[0], n[1], 0.0])
        v_est = v + self._std[1] * np.array([n[2], n[3], 0.0])
        if fix is not None:
            p_est, v_est = fix.estimate(t, p_est, v_est)
            self._stop = fix.stale(t)
        self._est = GroundEstimate(float(p_est[0]), float(p_est[1]), float(v_est[0]),
                                   float(v_est[1]), self._state.yaw_rad)
        t_ref = t if t_ref is None else t_ref
        return _Truth(p, v, p_est, v_est, traj.eval(t_ref), traj.eval(t_ref, 1),
                      {"yaw_rad": self._state.yaw_rad})

    def act(self, t: float, traj: Any, dt: float, t_ref: float | None = None,
            setpoint: bool = True) -> dict:
        if self._stop:
            self._ctrl = GroundControllerState()
            v_cmd, w_cmd = 0.0, 0.0
        else:
            ref = traj.flat_outputs(t if t_ref is None else t_ref)
            self._ctrl, cmd = ground_update(self._ctrl, ref, self._est, dt, self._gains)
            v_cmd, w_cmd = cmd.v_cmd_mps, cmd.omega_cmd_radps
        h = dt / self._n_sub
        for _ in range(self._n_sub):
            self._state = step(self._state, v_cmd, w_cmd, h, self._rng, self._params)
        return {"v_cmd_mps": v_cmd, "omega_cmd_radps": w_cmd}
