"""Planar inclusions of a ground robot's reachable positions (issue 16, method-notes).

For a robot last seen at ``p`` with velocity ``v0`` (speed ``|v0|``, heading ``theta0``), an
elapsed time ``tau`` and bounds ``|v| <= v_max``, ``|p''| <= a_max`` (tangential and normal
parts together), ``|omega| <= omega_max``:

* :func:`speed_accel_set` (sound for every motion within the speed and acceleration
  bounds, reversals included): the disc ``B(p, R(tau))`` with
  ``R(tau) = int_0^tau min(v_max, |v0| + a_max s) ds`` (the speed grows at most at
  ``a_max``) intersected with the acceleration disc ``B(p + v0 tau, a_max tau^2 / 2)``.
  The planner's ``onboard.units.prediction.MotionLimits.planar`` sets are this set's 3-D
  form (a flat ellipsoid cover), which is what the give-way flies with.
* :func:`heading_set` (tighter; sound for a robot that drives **forwards**, ``v >= 0``):
  every velocity ``v(s) h(theta(s))`` lies in the cone of directions within
  ``beta = omega_max tau + delta`` of ``theta0`` (``delta`` covers the heading error of the
  estimate, ``asin(e_v / |v0|)``); for ``beta < pi/2`` that cone is convex, so the
  displacement, an integral of such vectors, lies in it too. The set is that sector of
  ``B(p, R(tau))`` intersected with the acceleration disc. A robot that may reverse (the
  shipped controller's signed speed allows it) is not covered: the sector is not used by
  the event generator, only measured (``benchmarks/planar_sets.py``).

Both grow by the position error ``e_p + e_v tau`` (Minkowski sum with a disc). Pure: data
in, sets out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["PlanarSample", "PlanarSet", "heading_set", "reach_radius_m", "speed_accel_set"]


@dataclass(frozen=True, slots=True)
class PlanarSample:
    """A robot's communicated state: position [m], velocity [m/s] (ENU, x-y), errors."""

    x_m: float
    y_m: float
    vx_mps: float
    vy_mps: float
    position_error_m: float = 0.0
    velocity_error_mps: float = 0.0


@dataclass(frozen=True, slots=True)
class PlanarSet:
    """``B(c_r, r_reach) ∩ B(c_a, r_acc)``, optionally cut to the sector of half-angle
    ``beta_rad`` about ``heading_rad`` from ``c_r`` (``beta >= pi``: no cut); every part
    grown by ``grow_m``."""

    cx_m: float
    cy_m: float
    reach_m: float
    ax_m: float
    ay_m: float
    acc_m: float
    grow_m: float
    heading_rad: float = 0.0
    beta_rad: float = math.pi

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Membership of points (arrays of x, y [m])."""
        dx, dy = np.asarray(x) - self.cx_m, np.asarray(y) - self.cy_m
        g = self.grow_m
        ok = np.hypot(dx, dy) <= self.reach_m + g
        ok &= np.hypot(np.asarray(x) - self.ax_m, np.asarray(y) - self.ay_m) <= self.acc_m + g
        if self.beta_rad < math.pi:
            # distance to the sector's cone: inside, or within g of one of its edges
            ang = np.abs((np.arctan2(dy, dx) - self.heading_rad + math.pi) % (2 * math.pi)
                         - math.pi)
            r = np.hypot(dx, dy)
            off = np.where(ang - self.beta_rad >= 0.5 * math.pi, r,
                           r * np.sin(np.clip(ang - self.beta_rad, 0.0, None)))
            ok &= (ang <= self.beta_rad) | (off <= g)
        return ok


def reach_radius_m(speed0_mps: float, v_max_mps: float, a_max_mps2: float,
                   tau_s: float) -> float:
    """``int_0^tau min(v_max, |v0| + a s) ds`` [m]: the farthest a speed-and-acceleration
    bounded motion gets from its start."""
    v0 = min(speed0_mps, v_max_mps)
    t_sat = (v_max_mps - v0) / a_max_mps2
    if tau_s <= t_sat:
        return v0 * tau_s + 0.5 * a_max_mps2 * tau_s * tau_s
    return v0 * t_sat + 0.5 * a_max_mps2 * t_sat * t_sat + v_max_mps * (tau_s - t_sat)


def speed_accel_set(s: PlanarSample, v_max_mps: float, a_max_mps2: float,
                    tau_s: float) -> PlanarSet:
    """The sound speed + acceleration set after ``tau_s`` (module doc)."""
    if not (tau_s >= 0.0 and v_max_mps > 0.0 and a_max_mps2 > 0.0):
        raise ValueError(f"need tau_s >= 0, v_max_mps > 0, a_max_mps2 > 0, got {tau_s}, "
                         f"{v_max_mps}, {a_max_mps2}")
    speed = math.hypot(s.vx_mps, s.vy_mps) + s.velocity_error_mps
    grow = s.position_error_m + s.velocity_error_mps * tau_s
    return PlanarSet(s.x_m, s.y_m, reach_radius_m(speed, v_max_mps, a_max_mps2, tau_s),
                     s.x_m + s.vx_mps * tau_s, s.y_m + s.vy_mps * tau_s,
                     0.5 * a_max_mps2 * tau_s * tau_s, grow)


def heading_set(s: PlanarSample, v_max_mps: float, a_max_mps2: float,
                omega_max_radps: float, tau_s: float) -> PlanarSet:
    """The forward-driving robot's sector set after ``tau_s`` (module doc); the speed +
    acceleration set where the sector argument does not hold (``beta >= pi/2``, or a speed
    too small to tell the heading)."""
    base = speed_accel_set(s, v_max_mps, a_max_mps2, tau_s)
    speed = math.hypot(s.vx_mps, s.vy_mps)
    if speed <= s.velocity_error_mps or omega_max_radps < 0.0:
        return base
    beta = omega_max_radps * tau_s + math.asin(min(s.velocity_error_mps / speed, 1.0))
    if beta >= 0.5 * math.pi:
        return base
    return PlanarSet(base.cx_m, base.cy_m, base.reach_m, base.ax_m, base.ay_m, base.acc_m,
                     base.grow_m, math.atan2(s.vy_mps, s.vx_mps), beta)
