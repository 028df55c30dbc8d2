"""Tracking controller of a differential-drive robot on its flat outputs (x, y).

Two degrees of freedom, as the quadrotor's :mod:`onboard.control.controller`: the
feedforward comes from flatness, the feedback corrects the tracking error.

* **Flatness** (:func:`flat_feedforward`): heading ``theta = atan2(y', x')``, speed
  ``v = |p'|``, turn rate ``omega = (x' y'' - y' x'') / v^2``.
* **Dynamic feedback linearisation**: with the speed as an extra state ``xi`` (``xi' = a``)
  the unicycle's acceleration is ``p'' = R(theta) (a, xi omega)``, linear in the input
  ``(a, omega)``. The outer loop asks ``u = p''_ref + k_d (p'_ref - p') + k_p (p_ref - p)``;
  then ``a = u . h`` and ``omega = (h x u) / xi`` with ``h`` the heading. ``xi`` is signed
  (the robot may reverse), so a plan through rest in a straight line is tracked without a
  turn; the division uses ``|xi| >= xi_min``, and with ``omega`` saturated at the robot's
  turn rate a start or stop off the current heading becomes a turn on the spot, not a
  singularity.

The MAVLink shell's rover takes velocity setpoints (PX4 rover offboard: velocity in x, y,
heading from its direction): :func:`velocity_setpoint` gives that form of the same loop.

Everything here is pure: state, reference, estimate and time step in, command out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = [
    "GroundCommand",
    "GroundControllerState",
    "GroundEstimate",
    "GroundGains",
    "VelocitySetpoint",
    "flat_feedforward",
    "ground_update",
    "velocity_setpoint",
]


@dataclass(frozen=True, slots=True)
class GroundGains:
    """Outer-loop gains and the robot's command limits.

    ``kp_per_s2`` and ``kd_per_s`` place both error poles (critically damped at
    ``kd^2 = 4 kp``); ``xi_min_mps`` is the speed below which ``omega`` is computed as at
    that speed; ``v_max_mps`` / ``omega_max_radps`` / ``a_max_mps2`` clip the commands;
    ``kp_vel_per_s`` is the position gain of the velocity-setpoint form.
    """

    v_max_mps: float
    omega_max_radps: float
    a_max_mps2: float
    kp_per_s2: float = 4.0
    kd_per_s: float = 4.0
    xi_min_mps: float = 0.02
    kp_vel_per_s: float = 1.5

    def __post_init__(self) -> None:
        for name in self.__slots__:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"GroundGains.{name} must be finite and > 0, got {value!r}")


@dataclass(frozen=True, slots=True)
class GroundEstimate:
    """Estimated robot state: position [m], velocity [m/s] (world ENU), heading [rad]."""

    x_m: float
    y_m: float
    vx_mps: float
    vy_mps: float
    yaw_rad: float


@dataclass(frozen=True, slots=True)
class GroundControllerState:
    """The dynamic extension's state: the commanded (signed) speed ``xi`` [m/s]."""

    xi_mps: float = 0.0


@dataclass(frozen=True, slots=True)
class GroundCommand:
    """Body command: speed along the heading [m/s] and turn rate [rad/s, CCW]."""

    v_cmd_mps: float
    omega_cmd_radps: float


@dataclass(frozen=True, slots=True)
class VelocitySetpoint:
    """Rover velocity setpoint (world ENU) and the heading it implies [rad, from east]."""

    vx_enu_mps: float
    vy_enu_mps: float
    yaw_enu_rad: float


def flat_feedforward(vx: float, vy: float, ax: float, ay: float,
                     v_eps_mps: float = 1e-6) -> tuple[float, float, float]:
    """``(theta, v, omega)`` of the flat outputs' derivatives; at rest (``v < v_eps``)
    the heading is that of the acceleration (where the robot is about to go) and
    ``omega = 0``."""
    v = math.hypot(vx, vy)
    if v < v_eps_mps:
        return math.atan2(ay, ax) if math.hypot(ax, ay) > 0.0 else 0.0, v, 0.0
    return math.atan2(vy, vx), v, (vx * ay - vy * ax) / (v * v)


def _clip(x: float, bound: float) -> float:
    return min(max(x, -bound), bound)


def ground_update(state: GroundControllerState, ref_enu: tuple[tuple[float, ...], ...],
                  est: GroundEstimate, dt_s: float, gains: GroundGains
                  ) -> tuple[GroundControllerState, GroundCommand]:
    """One control step: the new extension state and the command held until the next.

    ``ref_enu`` holds the reference's position, velocity and acceleration rows (x, y, ...)
    at the step's time (``Trajectory.flat_outputs`` rows 0-2; z ignored).
    """
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise ValueError(f"dt_s must be finite and > 0, got {dt_s}")
    (px, py), (vx, vy), (ax, ay) = ((r[0], r[1]) for r in ref_enu[:3])
    ux = ax + gains.kd_per_s * (vx - est.vx_mps) + gains.kp_per_s2 * (px - est.x_m)
    uy = ay + gains.kd_per_s * (vy - est.vy_mps) + gains.kp_per_s2 * (py - est.y_m)
    c, s = math.cos(est.yaw_rad), math.sin(est.yaw_rad)
    a = _clip(ux * c + uy * s, gains.a_max_mps2)
    xi = state.xi_mps
    xi_div = math.copysign(max(abs(xi), gains.xi_min_mps), xi if xi != 0.0 else 1.0)
    omega = _clip((c * uy - s * ux) / xi_div, gains.omega_max_radps)
    xi_next = _clip(xi + a * dt_s, gains.v_max_mps)
    return GroundControllerState(xi_next), GroundCommand(xi_next, omega)


def velocity_setpoint(ref_enu: tuple[tuple[float, ...], ...], est: GroundEstimate,
                      gains: GroundGains) -> VelocitySetpoint:
    """The velocity-setpoint form for a rover that steers itself onto the velocity's
    direction (PX4 rover offboard): ``v_sp = p'_ref + k (p_ref - p)``, capped at
    ``v_max``; the heading is that of ``v_sp``, or of the flat feedforward when the setpoint
    is (nearly) zero, so a stop does not command a spin."""
    (px, py), (vx, vy), (ax, ay) = ((r[0], r[1]) for r in ref_enu[:3])
    sx = vx + gains.kp_vel_per_s * (px - est.x_m)
    sy = vy + gains.kp_vel_per_s * (py - est.y_m)
    n = math.hypot(sx, sy)
    if n > gains.v_max_mps:
        sx, sy = sx * gains.v_max_mps / n, sy * gains.v_max_mps / n
    if n > gains.xi_min_mps:
        yaw = math.atan2(sy, sx)
    elif math.hypot(vx, vy) > 0.0 or math.hypot(ax, ay) > 0.0:
        yaw = flat_feedforward(vx, vy, ax, ay)[0]
    else:
        yaw = est.yaw_rad
    return VelocitySetpoint(sx, sy, yaw)
