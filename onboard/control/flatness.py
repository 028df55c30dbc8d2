"""Differential-flatness map of a quadrotor reference (feedforward of the controller).

The flat outputs position (through snap) and yaw (through yaw acceleration) fix attitude,
collective thrust per mass, body rates and body angular accelerations (Mellinger & Kumar,
ICRA 2011; the yaw rate without Mellinger's simplification, see
/work/shared/design/quadrotor.md). With ``g e3`` gravity (ENU, z up)::

    t = a + g e3,   c = ||t||,   z_B = t / c
    x_B, y_B from z_B and the yaw psi (Mellinger's construction through x_C, y_C)
    p = -y_B . j / c,   q = x_B . j / c,   r from d/dt (y_B . x_C) = 0 (exact)

and the angular accelerations by differentiating once more (snap). Pure functions of their
arguments; scalar Python on purpose, because :class:`onboard.control.controller.FlatnessController`
calls :func:`_flat_map_scalar` at 250 Hz (small numpy calls cost ~1 us each).

:func:`flat_map` and :class:`FlatState` are defined here only; import them from this module.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from onboard.control.jit import kernel
from onboard.control.vehicle import GRAVITY_MPS2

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


def _floats(name: str, value: ArrayLike, n: int) -> list[float]:
    """``value`` as ``n`` finite Python floats (a list), or a ValueError naming ``name``."""
    arr = np.asarray(value, dtype=float)
    vals = arr.tolist()
    if arr.shape != (n,) or not all(map(math.isfinite, vals)):
        raise ValueError(f"{name} must be {n} finite numbers, got {value!r}")
    return vals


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
@kernel
def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@kernel
def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@kernel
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


@kernel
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
    # Dot products written out (same operand order as _dot): ~25 calls saved per step.
    z0, z1, z2 = zb
    x0, x1, x2 = xb
    y0, y1, y2 = yb
    xc0, xc1, _ = xc
    yc0, yc1, _ = yc
    j0, j1, j2 = jerk
    s0, s1, s2 = snap
    cdot = z0 * j0 + z1 * j1 + z2 * j2
    p = -(y0 * j0 + y1 * j1 + y2 * j2) / c
    q = (x0 * j0 + x1 * j1 + x2 * j2) / c
    # Exact yaw rate: d/dt (y_B . x_C) = 0 with dy_B/dt = p z_B - r x_B, dx_C/dt = dpsi y_C.
    # x_C, y_C have no z component; the ``* 0.0`` terms stay so that a zero sum keeps the
    # sign _dot gives it (den's sign picks the side of the singular-axis fallback).
    den = x0 * xc0 + x1 * xc1 + x2 * 0.0
    if abs(den) < _AXIS_EPS:
        den = math.copysign(_AXIS_EPS, den)
    zx, yy = z0 * xc0 + z1 * xc1 + z2 * 0.0, y0 * yc0 + y1 * yc1 + y2 * 0.0
    num = p * zx + dpsi * yy
    r = num / den
    dp = (-(y0 * s0 + y1 * s1 + y2 * s2) - 2.0 * cdot * p + c * q * r) / c
    dq = ((x0 * s0 + x1 * s1 + x2 * s2) - 2.0 * cdot * q - c * p * r) / c
    # dr: differentiate r = num / den with dz_B = -p y_B + q x_B, dy_B = p z_B - r x_B,
    # dx_B = -q z_B + r y_B, dx_C = dpsi y_C, dy_C = -dpsi x_C.
    dz0, dz1, dz2 = q * x0 - p * y0, q * x1 - p * y1, q * x2 - p * y2
    dy0, dy1, dy2 = p * z0 - r * x0, p * z1 - r * x1, p * z2 - r * x2
    dx0, dx1, dx2 = r * y0 - q * z0, r * y1 - q * z1, r * y2 - q * z2
    dnum = (dp * zx + p * ((dz0 * xc0 + dz1 * xc1 + dz2 * 0.0)
                           + dpsi * (z0 * yc0 + z1 * yc1 + z2 * 0.0)) + ddpsi * yy
            + dpsi * ((dy0 * yc0 + dy1 * yc1 + dy2 * 0.0)
                      - dpsi * (y0 * xc0 + y1 * xc1 + y2 * 0.0)))
    dden = (dx0 * xc0 + dx1 * xc1 + dx2 * 0.0) + dpsi * (x0 * yc0 + x1 * yc1 + x2 * 0.0)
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
    xb, yb, zb, c, w, dw, ok = _flat_map_scalar(tuple(a.tolist()), tuple(j.tolist()),
                                                tuple(s.tolist()),
                                                float(yaw_rad), float(yaw_rate_radps),
                                                float(yaw_acc_radps2))
    return FlatState(np.array([xb, yb, zb]).T, c, np.array(w), np.array(dw), ok)
