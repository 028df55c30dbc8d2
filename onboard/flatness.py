"""Differential-flatness map of a quadrotor reference (feedforward of the controller).

The flat outputs position (through snap) and yaw (through yaw acceleration) fix attitude,
collective thrust per mass, body rates and body angular accelerations (Mellinger & Kumar,
ICRA 2011; the yaw rate without Mellinger's simplification, see
/work/shared/design/quadrotor.md). With ``g e3`` gravity (ENU, z up)::

    t = a + g e3,   c = ||t||,   z_B = t / c
    x_B, y_B from z_B and the yaw psi (Mellinger's construction through x_C, y_C)
    p = -y_B . j / c,   q = x_B . j / c,   r from d/dt (y_B . x_C) = 0 (exact)

and the angular accelerations by differentiating once more (snap). Pure functions of their
arguments; scalar Python on purpose, because :class:`onboard.controller.FlatnessController`
calls :func:`_flat_map_scalar` at 250 Hz (small numpy calls cost ~1 us each).

``flat_map`` and ``FlatState`` are re-exported by :mod:`onboard.controller`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from onboard.vehicle_params import GRAVITY_MPS2

__all__ = ["FlatState", "flat_map"]

_C_EPS_MPS2 = 1e-3  # below this |a + g e3| [m/s^2] the flat map has no defined attitude
_AXIS_EPS = 1e-9  # |z_B x x_C| below this: body z along the heading, use the fallback axis


def _vec(name: str, value: ArrayLike, n: int) -> NDArray[np.float64]:
    arr = np.array(value, dtype=float)
    # math.isfinite over a short list is ~5x cheaper than np.isfinite(...).all() here.
    if arr.shape != (n,) or not all(map(math.isfinite, arr.tolist())):
        raise ValueError(f"{name} must be {n} finite numbers, got {value!r}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, slots=True, eq=False)
class FlatState:
    """Flat-map image of a reference point (see :func:`flat_map`).

    Attributes
    ----------
    R : ndarray (3, 3)   attitude, columns x_B, y_B, z_B in ENU.
    c_mps2 : float   collective thrust per mass ``c = ||a + g e3||``.
    w_radps : ndarray (3,)   body rates (p, q, r).
    dw_radps2 : ndarray (3,)   body angular accelerations.
    defined : bool   False when ``c`` is ~0 (free fall): attitude and rates are fallbacks.
    """

    R: NDArray[np.float64]
    c_mps2: float
    w_radps: NDArray[np.float64]
    dw_radps2: NDArray[np.float64]
    defined: bool


# ---- scalar vector helpers (tuples of 3 floats) -------------------------------------------
def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _body_axes(zb, psi: float):
    """Mellinger's x_B, y_B for body z ``zb`` and yaw ``psi``; also x_C, y_C."""
    cps, sps = math.cos(psi), math.sin(psi)
    xc, yc = (cps, sps, 0.0), (-sps, cps, 0.0)
    yb = _cross(zb, xc)
    n = math.sqrt(_dot(yb, yb))
    if n < _AXIS_EPS:
        # Body z points along the heading (a 90 degree tilt): any y_B normal to z_B works;
        # take the one nearest y_C so the attitude stays continuous with the yaw.
        yb = _cross(zb, _cross(yc, zb))
        n = math.sqrt(_dot(yb, yb))
    yb = (yb[0] / n, yb[1] / n, yb[2] / n)
    return _cross(yb, zb), yb, xc, yc


def _flat_map_scalar(acc, jerk, snap, psi: float, dpsi: float, ddpsi: float):
    """Scalar flat map: (xb, yb, zb, c, (p, q, r), (dp, dq, dr), defined)."""
    tx, ty, tz = acc[0], acc[1], acc[2] + GRAVITY_MPS2
    c = math.sqrt(tx * tx + ty * ty + tz * tz)
    defined = c >= _C_EPS_MPS2
    if not defined:
        # Free fall: no thrust direction. Hold level and drop the rate feedforward rather
        # than divide by ~0 (the output is then flagged infeasible).
        xb, yb, xc, yc = _body_axes((0.0, 0.0, 1.0), psi)
        return xb, yb, (0.0, 0.0, 1.0), c, (0.0, 0.0, dpsi), (0.0, 0.0, ddpsi), False
    zb = (tx / c, ty / c, tz / c)
    xb, yb, xc, yc = _body_axes(zb, psi)
    cdot = _dot(zb, jerk)
    p = -_dot(yb, jerk) / c
    q = _dot(xb, jerk) / c
    # Exact yaw rate: d/dt (y_B . x_C) = 0 with dy_B/dt = p z_B - r x_B, dx_C/dt = dpsi y_C.
    den = _dot(xb, xc)
    if abs(den) < _AXIS_EPS:
        den = math.copysign(_AXIS_EPS, den)
    zx, yy = _dot(zb, xc), _dot(yb, yc)
    num = p * zx + dpsi * yy
    r = num / den
    dp = (-_dot(yb, snap) - 2.0 * cdot * p + c * q * r) / c
    dq = (_dot(xb, snap) - 2.0 * cdot * q - c * p * r) / c
    # dr: differentiate r = num / den with dz_B = -p y_B + q x_B, dy_B = p z_B - r x_B,
    # dx_B = -q z_B + r y_B, dx_C = dpsi y_C, dy_C = -dpsi x_C.
    dzb = (q * xb[0] - p * yb[0], q * xb[1] - p * yb[1], q * xb[2] - p * yb[2])
    dyb = (p * zb[0] - r * xb[0], p * zb[1] - r * xb[1], p * zb[2] - r * xb[2])
    dxb = (r * yb[0] - q * zb[0], r * yb[1] - q * zb[1], r * yb[2] - q * zb[2])
    dnum = (dp * zx + p * (_dot(dzb, xc) + dpsi * _dot(zb, yc)) + ddpsi * yy
            + dpsi * (_dot(dyb, yc) - dpsi * _dot(yb, xc)))
    dden = _dot(dxb, xc) + dpsi * _dot(xb, yc)
    dr = (dnum * den - num * dden) / (den * den)
    return xb, yb, zb, c, (p, q, r), (dp, dq, dr), True


def flat_map(
    acc_mps2: ArrayLike,
    jerk_mps3: ArrayLike,
    snap_mps4: ArrayLike,
    yaw_rad: float = 0.0,
    yaw_rate_radps: float = 0.0,
    yaw_acc_radps2: float = 0.0,
) -> FlatState:
    """Differential-flatness map of a reference point to attitude, rates, angular accelerations.

    Parameters
    ----------
    acc_mps2, jerk_mps3, snap_mps4 : array_like (3,)
        Second to fourth time derivative of the flat output position [ENU].
    yaw_rad, yaw_rate_radps, yaw_acc_radps2 : float
        Flat output yaw ``psi`` and its first two derivatives.

    Returns
    -------
    FlatState
    """
    a, j, s = (_vec(n, v, 3) for n, v in (("acc_mps2", acc_mps2), ("jerk_mps3", jerk_mps3),
                                          ("snap_mps4", snap_mps4)))
    xb, yb, zb, c, w, dw, ok = _flat_map_scalar(a.tolist(), j.tolist(), s.tolist(),
                                                float(yaw_rad), float(yaw_rate_radps),
                                                float(yaw_acc_radps2))
    return FlatState(np.array([xb, yb, zb]).T, c, np.array(w), np.array(dw), ok)
