"""Planning limits of ground robots: on the ground plane, acceleration, turn rate, curvature.

A differential-drive robot moves on its ground plane with speed ``v = |p'|``, acceleration
``|p''| <= a_max`` (its tangential and normal parts both), turn rate
``omega = (p' x p'') / |p'|^2 <= omega_max`` and curvature ``kappa = omega / v``. The
checks are hull bounds on the Bézier pieces, as the quadrotor's in
:mod:`onboard.planning.limits`:

* **on the plane**: every control point of ``z'`` and ``z''`` is zero (within
  ``PLANE_TOL``), so ``z`` is constant;
* **acceleration**: ``|p''_xy|`` at the control points (a disc is convex);
* **turn rate**: the cross product ``c(t) = x' y'' - y' x''`` is a polynomial whose Bézier
  control points follow from the two hodographs by the Bernstein product, so
  ``|c| <= max |c_k|`` on a piece; a lower speed bound ``v_lo`` is the least projection of
  the velocity control points on their mean direction (the hull lies beyond that line).
  Then ``|omega| <= max |c_k| / v_lo^2`` and ``kappa <= max |c_k| / v_lo^3``. A piece with
  ``c = 0`` (a straight line, also through rest: the robot reverses) needs no speed bound.
  A curved piece whose hull reaches zero speed (a start or stop, an escape's brake and the
  return from it) has no finite bound by hulls: there the robot turns on the spot, which a
  differential drive can (its wheels' turn rate at rest is ``2 v_wheel / b``) and the
  ground controller does (``onboard.control.ground``: ``omega`` clipped, ``|xi| >=
  xi_min``); what that costs in tracking is in the declared tracking bound
  (``tests/test_ground_control.py``), not in the planned turn rate.

Circles (the formation) have ``omega = phi'`` and ``kappa = 1 / r`` exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache

import numpy as np

__all__ = ["PLANE_TOL", "PlanarLimits", "planar_violation", "planar_violation_circle"]

#: Largest |z'| [m/s] and |z''| [m/s^2] control point of a plan still on the ground plane:
#: float rounding of the segment construction, far below any motion.
PLANE_TOL = 1e-9
#: |p' x p''| [m^2/s^3] below which a piece counts as straight (rounding of a line).
STRAIGHT_TOL = 1e-9


@dataclass(frozen=True, slots=True)
class PlanarLimits:
    """A ground robot's bounds beyond the speed cap: acceleration [m/s^2], turn rate
    [rad/s], curvature [1/m] (``inf``: none; a differential drive turns on the spot)."""

    a_max_mps2: float
    omega_max_radps: float
    curvature_max_1pm: float = math.inf

    def __post_init__(self) -> None:
        for name in ("a_max_mps2", "omega_max_radps", "curvature_max_1pm"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and value > 0.0 and not math.isnan(value)):
                raise ValueError(f"PlanarLimits.{name} must be > 0, got {value!r}")


@cache
def _product_weights(m: int, n: int) -> np.ndarray:
    """W[k, i, j]: the Bernstein product's weight of ``a_i b_j`` in coefficient ``k``."""
    w = np.zeros((m + n + 1, m + 1, n + 1))
    for i in range(m + 1):
        for j in range(n + 1):
            w[i + j, i, j] = math.comb(m, i) * math.comb(n, j) / math.comb(m + n, i + j)
    return w


def _cross_points(vel: np.ndarray, acc: np.ndarray) -> np.ndarray:
    """Bézier control points (P, m + n + 1) of ``x' y'' - y' x''`` per piece."""
    w = _product_weights(vel.shape[1] - 1, acc.shape[1] - 1)
    return (np.einsum("kij,pi,pj->pk", w, vel[:, :, 0], acc[:, :, 1])
            - np.einsum("kij,pi,pj->pk", w, vel[:, :, 1], acc[:, :, 0]))


def planar_violation(vel: np.ndarray, acc: np.ndarray, lim: PlanarLimits) -> str | None:
    """Why pieces with velocity / acceleration control points ``vel`` (P, m, 3) and
    ``acc`` (P, m - 1, 3) break ``lim`` (None: they keep it)."""
    if vel.shape[0] == 0:
        return None
    vz, az = float(np.abs(vel[:, :, 2]).max()), float(np.abs(acc[:, :, 2]).max())
    if vz > PLANE_TOL or az > PLANE_TOL:
        return f"leaves the ground plane (|z'| up to {vz:.3g} m/s, |z''| {az:.3g} m/s^2)"
    a = float(np.sqrt((acc[:, :, :2] ** 2).sum(axis=2)).max())
    if a > lim.a_max_mps2:
        return f"acceleration bound {a:.4f} m/s^2 exceeds a_max {lim.a_max_mps2} m/s^2"
    cross = np.abs(_cross_points(vel, acc)).max(axis=1)
    mean = vel[:, :, :2].mean(axis=1)
    norm = np.sqrt((mean**2).sum(axis=1))
    u = mean / np.maximum(norm, 1e-300)[:, None]
    v_lo = np.maximum(np.einsum("pmi,pi->pm", vel[:, :, :2], u).min(axis=1), 0.0)
    # Pieces through rest are turned on the spot (module doc): only moving ones are bounded.
    curved = (cross > STRAIGHT_TOL) & (v_lo > 0.0)
    if not np.any(curved):
        return None
    omega = float((cross[curved] / v_lo[curved] ** 2).max())
    if omega > lim.omega_max_radps:
        return f"turn rate bound {omega:.4f} rad/s exceeds omega_max {lim.omega_max_radps} rad/s"
    kappa = float((cross[curved] / v_lo[curved] ** 3).max())
    if kappa > lim.curvature_max_1pm:
        return (f"curvature bound {kappa:.4f} 1/m exceeds curvature_max "
                f"{lim.curvature_max_1pm} 1/m")
    return None


def planar_violation_circle(phase_rate: np.ndarray, vz: np.ndarray, radius_m: float,
                            lim: PlanarLimits) -> str | None:
    """The same checks on a circle: phase-rate (P, m) and ``z'`` control points (P, m)."""
    if phase_rate.shape[0] == 0:
        return None
    if float(np.abs(vz).max()) > PLANE_TOL:
        return "leaves the ground plane (a height change)"
    omega = float(np.abs(phase_rate).max())
    if omega > lim.omega_max_radps:
        return f"turn rate bound {omega:.4f} rad/s exceeds omega_max {lim.omega_max_radps} rad/s"
    if 1.0 / radius_m > lim.curvature_max_1pm:
        return f"curvature {1.0 / radius_m:.4f} 1/m exceeds curvature_max"
    return None
