"""The :class:`~onboard.runtime.loop.Tracker` of a ground robot driven through a PX4 rover.

A PX4 rover takes velocity setpoints and flies its own heading and speed loops
(:mod:`onboard.autopilot.rover`), so the companion closes only the position loop: the
reference velocity plus a proportional correction of the position error, both horizontal,
capped at the robot's top speed. The reference comes from the same core and control units
as a quadrotor's (the flat outputs, of which a planar agent uses x and y).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.autopilot.translate import Attitude, LocalPosition
from onboard.runtime.guidance import LocalState

__all__ = ["VelocityTrackOutput", "RoverTracker", "POSITION_GAIN_PER_S"]

#: Position error -> velocity correction [1/s]: a 10 cm error asks for 0.15 m/s more.
POSITION_GAIN_PER_S = 1.5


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
    """Position filter plus the velocity law above, for a robot of ``vehicle`` (its
    ``wheel_speed_max_mps`` is the top speed).

    Parameters
    ----------
    vehicle : robot vehicle params (``onboard.config.vehicles.load_vehicle`` of a diff_drive
        file)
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

        self.speed_max_mps = float(vehicle.wheel_speed_max_mps)
        if not (math.isfinite(self.speed_max_mps) and self.speed_max_mps > 0.0):
            raise ValueError(f"RoverTracker: wheel_speed_max_mps must be > 0, got "
                             f"{self.speed_max_mps}")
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
        if self._pos is None:
            return None
        est = self.filter.predict(max(t, self.filter.t))
        q = self._att.q_wxyz if self._att is not None else np.array([1.0, 0.0, 0.0, 0.0])
        return LocalState(t=t, p_enu_m=est.p_m, v_enu_mps=est.v_mps, a_enu_mps2=est.a_mps2,
                          q_wxyz=q)

    def control(self, t: float, ref: np.ndarray, state: LocalState) -> VelocityTrackOutput:
        """Track ``ref`` (5, 3) = position, velocity, ... [ENU]; only x and y are used."""
        ref = np.asarray(ref, dtype=float)
        err = ref[0, :2] - np.asarray(state.p_enu_m, dtype=float)[:2]
        v = ref[1, :2] + POSITION_GAIN_PER_S * err
        feasible = bool(np.all(np.isfinite(v)))
        if not feasible:
            v = np.zeros(2)
        speed = float(np.hypot(v[0], v[1]))
        saturated = speed > self.speed_max_mps
        if saturated:
            v = v * (self.speed_max_mps / speed)
        return VelocityTrackOutput(v_sp_enu_mps=np.array([v[0], v[1], 0.0]),
                                   saturated=saturated, feasible=feasible,
                                   fields={"speed_sp_mps": min(speed, self.speed_max_mps),
                                           "e_xy_m": float(np.hypot(err[0], err[1]))})
