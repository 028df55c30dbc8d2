"""The :class:`~onboard.runtime.loop.Tracker` of a ground robot driven through a PX4 rover.

A PX4 rover takes velocity setpoints and flies its own heading and speed loops
(:mod:`onboard.autopilot.rover`), so the companion closes only the position loop, with the
ground controller's velocity-setpoint form (:func:`onboard.control.ground.velocity_setpoint`:
reference velocity plus a proportional position correction, capped at the robot's top
speed). The reference comes from the same core and control units as a quadrotor's (the
flat outputs, of which a planar agent uses x and y).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.autopilot.translate import Attitude, LocalPosition
from onboard.control.frames import yaw_from_quat
from onboard.control.ground import GroundEstimate, GroundGains, velocity_setpoint
from onboard.runtime.guidance import LocalState, filtered_state

__all__ = ["VelocityTrackOutput", "RoverTracker"]


@dataclass(frozen=True, slots=True)
class VelocityTrackOutput:
    """Controller output the shell turns into SET_POSITION_TARGET_LOCAL_NED (ENU).

    ``saturated``: the correction asked for more than the robot's top speed and was cut.
    """

    v_sp_enu_mps: np.ndarray
    saturated: bool
    feasible: bool
    fields: dict


class RoverTracker:
    """Position filter plus the velocity-setpoint law, for the robot ``vehicle``.

    Parameters
    ----------
    vehicle : RobotParams
        A diff_drive vehicle file (``onboard.config.vehicles.load_vehicle``): its body
        limits cap the setpoint.
    dt_s : float
        Control period [s] (the filter's nominal step).
    pos_sigma_m, vel_sigma_mps : float
        Noise of the autopilot's position [m] and velocity [m/s] estimates per axis.
    accel_noise : float
        Jerk noise intensity of the filter [m/s^2 per sqrt(s)]: a small robot changes its
        acceleration by about its wheel acceleration limit within a second.
    """

    ground = True
    hover_thrust_norm = 0.0  # read by nobody for a rover; the Tracker protocol has it

    def __init__(self, vehicle: Any, dt_s: float, pos_sigma_m: float = 0.02,
                 vel_sigma_mps: float = 0.05, accel_noise: float = 2.0) -> None:
        from onboard.control.estimation import PositionFilter

        v_max, omega_max = vehicle.body_limits()
        self.gains = GroundGains(v_max_mps=v_max, omega_max_radps=omega_max,
                                 a_max_mps2=float(vehicle.wheel_accel_max_mps2))
        # The drive to the start point (the multicopter's take-off) at half the robot's
        # top speed and acceleration: room for the position correction on top.
        self.start_caps = (0.5 * v_max, 0.5 * self.gains.a_max_mps2)
        self.filter = PositionFilter(dt_s, accel_noise, pos_sigma_m, vel_sigma_mps)
        self._pos: LocalPosition | None = None
        self._att: Attitude | None = None
        self.rejected = 0

    def observe(self, position: LocalPosition | None, attitude: Attitude | None) -> None:
        if position is not None and position is not self._pos:
            if self.filter.t is None or position.t >= self.filter.t:
                _, report = self.filter.update(position.t, position.p_enu_m, position.v_enu_mps)
                self.rejected += not report.accepted
            self._pos = position
        self._att = attitude

    def estimate(self, t: float) -> LocalState | None:
        return None if self._pos is None else filtered_state(self.filter, self._att, t)

    def control(self, t: float, ref: np.ndarray, state: LocalState) -> VelocityTrackOutput:
        """Track ``ref`` (5, 3) = position, velocity, ... [ENU]; only x and y are used."""
        ref = np.asarray(ref, dtype=float)
        p, v = np.asarray(state.p_enu_m, dtype=float), np.asarray(state.v_enu_mps, dtype=float)
        est = GroundEstimate(float(p[0]), float(p[1]), float(v[0]), float(v[1]),
                             yaw_from_quat(state.q_wxyz))
        rows = tuple(tuple(float(c) for c in row[:2]) for row in ref[:3])
        sp = velocity_setpoint(rows, est, self.gains)
        v_sp = np.array([sp.vx_enu_mps, sp.vy_enu_mps, 0.0])
        if float(np.hypot(v_sp[0], v_sp[1])) < self.gains.xi_min_mps:
            # A PX4 rover steers onto any velocity's direction: millimetre-per-second
            # corrections of sensor noise would spin it on the spot at rest. Stand still.
            v_sp = np.zeros(3)
        feasible = bool(np.all(np.isfinite(v_sp)))
        if not feasible:
            v_sp = np.zeros(3)
        # velocity_setpoint caps the speed at v_max: asking for more is saturation.
        wanted = rows[1][0] + self.gains.kp_vel_per_s * (rows[0][0] - est.x_m), \
            rows[1][1] + self.gains.kp_vel_per_s * (rows[0][1] - est.y_m)
        saturated = math.hypot(*wanted) > self.gains.v_max_mps * (1.0 + 1e-9)
        err = math.hypot(rows[0][0] - est.x_m, rows[0][1] - est.y_m)
        return VelocityTrackOutput(v_sp_enu_mps=v_sp, saturated=saturated, feasible=feasible,
                                   fields={"yaw_sp_rad": sp.yaw_enu_rad, "e_xy_m": err})
