"""Cylindrical trajectories and phases on a circle, thesis (2.3)-(2.4).

:class:`CylindricalTrajectory` maps a 2-D trajectory ``(phi(t), z(t))`` (a
:class:`~onboard.trajectories.trajectory.Trajectory`) to
``p(t) = (x_m + r cos phi, y_m + r sin phi, z)`` with derivatives through snap; the phase of
a position (:func:`phase_of`, (2.3)) and the angle between two agents
(:func:`phase_difference_deg`, (2.4)) follow.

It builds on :mod:`onboard.trajectories.trajectory`; import its names from this module.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from onboard.trajectories.bezier import FloatArray
from onboard.trajectories.trajectory import FLAT_ORDER, Trajectory

__all__ = ["CylindricalTrajectory", "phase_difference_deg", "phase_of"]


def _circle_derivatives(phi: FloatArray, radius_m: float, upto: int = FLAT_ORDER) -> FloatArray:
    """Derivatives of ``r e^{i phi(t)}`` given ``phi`` and its time derivatives.

    Parameters
    ----------
    phi : ndarray, shape (5, N)
        ``phi, phi', phi'', phi''', phi''''`` [rad, rad/s, ...].

    upto : int
        Highest derivative wanted; the rows above it are left unset (each derivative
        needs ``phi``'s up to its own order only).

    Returns
    -------
    ndarray, shape (5, N, 2)
        x, y offsets from the centre and their derivatives through snap. With
        ``q = r e^{i phi}``: ``q' = i f1 q``, ``q'' = (i f2 - f1^2) q``,
        ``q''' = (i f3 - 3 f1 f2 - i f1^3) q``,
        ``q'''' = (i f4 - 3 f2^2 - 4 f1 f3 - 6 i f1^2 f2 + f1^4) q`` (chain rule).
    """
    f0 = phi[0]
    out = np.empty((FLAT_ORDER + 1,) + f0.shape + (2,))
    rows = _circle_rows(phi, radius_m * np.cos(f0), radius_m * np.sin(f0), upto)
    for k, (x, y) in enumerate(rows):
        out[k, ..., 0], out[k, ..., 1] = x, y
    return out


def _circle_rows(phi, c, s, upto: int) -> list[tuple]:
    """``(x, y)`` of the circle's derivatives 0..``upto`` from ``phi``'s derivatives and
    ``c, s = r cos(phi), r sin(phi)``, on floats (one time, the lockstep's hot path, where
    numpy on 1-element arrays cost 85 us a call) or arrays alike: one formula, so the same
    numbers either way (tests/test_trajectory.py compares them). Powers are products: a
    product rounds the same on floats and arrays, but numpy's ``power`` on arrays is its own
    SIMD loop where the CPU has AVX-512, and differs from the C ``pow`` of a float ``**`` in
    the last bit for about 3 % of arguments."""
    f1, f2, f3, f4 = phi[1], phi[2], phi[3], phi[4]
    rows = [(c, s)]
    for k in range(1, upto + 1):
        if k == 1:  # re 0
            rows.append((-(f1 * s), f1 * c))
            continue
        if k == 2:
            re, im = -f1 * f1, f2
        elif k == 3:
            re, im = -3.0 * f1 * f2, f3 - f1 * f1 * f1
        else:
            re, im = f1 * f1 * f1 * f1 - 3.0 * f2 * f2 - 4.0 * f1 * f3, f4 - 6.0 * f1 * f1 * f2
        rows.append((re * c - im * s, re * s + im * c))
    return rows


class CylindricalTrajectory:
    """Circular movement ``p(t) = (x_m + r cos phi(t), y_m + r sin phi(t), z(t))``.

    Parameters
    ----------
    phase_z : Trajectory
        2-D trajectory with columns ``phi`` [rad] (mathematically positive about ``+z``,
        ENU) and the height ``z`` [m] (absolute, ENU up).
    radius_m : float
        Circle radius ``r`` > 0 [m].
    center_m : array_like, shape (2,) or (3,)
        Centre ``p_m`` [m]; only ``x_m, y_m`` are used (the height comes from ``z(t)``).
    """

    __slots__ = ("_pz", "_r", "_c", "_memo")

    def __init__(self, phase_z: Trajectory, radius_m: float, center_m: ArrayLike) -> None:
        if not isinstance(phase_z, Trajectory) or phase_z.dim != 2:
            raise ValueError("phase_z must be a 2-D Trajectory (columns phi [rad], z [m])")
        r = float(radius_m)
        if not (np.isfinite(r) and r > 0.0):
            raise ValueError(f"radius_m must be finite and > 0, got {radius_m}")
        c = np.asarray(center_m, dtype=float).reshape(-1)
        if c.shape not in ((2,), (3,)) or not np.all(np.isfinite(c)):
            raise ValueError(f"center_m must be finite with shape (2,) or (3,), got {c.shape}")
        self._pz = phase_z
        self._r = r
        self._c = c[:2].copy()
        # The last flat outputs (t, rows): sense, act and the tracking monitor of one control
        # step ask for the same time, and the circle's derivatives are small-array numpy.
        self._memo: tuple[float, FloatArray] | None = None

    @property
    def phase_z(self) -> Trajectory:
        return self._pz

    @property
    def radius_m(self) -> float:
        return self._r

    @property
    def center_m(self) -> FloatArray:
        """Centre ``(x_m, y_m)`` [m] (a copy)."""
        return self._c.copy()

    @property
    def t0(self) -> float:
        return self._pz.t0

    @property
    def t1(self) -> float:
        return self._pz.t1

    dim = 3

    def _cartesian(self, pz: FloatArray, upto: int = FLAT_ORDER) -> FloatArray:
        """``pz`` of shape (5, N, 2) (phi, z derivatives) to (5, N, 3) cartesian (the rows
        through ``upto``; the others unset)."""
        out = np.empty(pz.shape[:2] + (3,))
        out[..., :2] = _circle_derivatives(pz[..., 0], self._r, upto)
        out[0, :, :2] += self._c
        out[..., 2] = pz[..., 1]
        return out

    def flat_outputs(self, t: float) -> FloatArray:
        """Rows p, v, a, j, s in ENU at one time ``t`` [s], shape ``(5, 3)``."""
        t = float(t)
        hit = self._memo
        if hit is not None and hit[0] == t:
            return hit[1].copy()
        pz = self._pz.flat_outputs(t).tolist()
        phi = [row[0] for row in pz]
        xy = _circle_rows(phi, self._r * math.cos(phi[0]), self._r * math.sin(phi[0]),
                          FLAT_ORDER)
        cx, cy = self._c.tolist()
        out = np.array([(x + cx, y + cy, pz[0][1]) if k == 0 else (x, y, pz[k][1])
                        for k, (x, y) in enumerate(xy)])
        self._memo = (t, out)
        return out.copy()

    def eval(self, t: ArrayLike, order: int = 0) -> FloatArray:
        """Cartesian derivative of order 0..4 at ``t``: shape ``(3,)`` or ``(N, 3)``."""
        if not 0 <= order <= FLAT_ORDER:
            raise ValueError(f"order must be in 0..{FLAT_ORDER}, got {order}")
        t_arr = np.asarray(t, dtype=float)
        tt = t_arr.reshape(-1)
        # Derivative k of the circle needs phi's derivatives up to k only: the higher ones
        # are left zero, not evaluated (the lockstep asks for p and v at every step).
        pz = np.zeros((FLAT_ORDER + 1, tt.shape[0], 2))
        for k in range(order + 1):
            pz[k] = self._pz.eval(tt, k)
        out = self._cartesian(pz, order)[order]
        return out[0] if t_arr.ndim == 0 else out

    def to_dict(self) -> dict:
        """JSON-able form ``{"kind": "cylindrical", "radius_m", "center_m", "phase_z"}``."""
        return {"kind": "cylindrical", "radius_m": self._r, "center_m": self._c.tolist(),
                "phase_z": self._pz.to_dict()}

    @classmethod
    def from_dict(cls, data: dict) -> CylindricalTrajectory:
        try:
            return cls(Trajectory.from_dict(data["phase_z"]), data["radius_m"], data["center_m"])
        except (KeyError, TypeError) as exc:
            raise ValueError(f"malformed cylindrical trajectory dict: {exc!r}") from exc


def phase_of(p: ArrayLike, center: ArrayLike) -> FloatArray | float:
    """Phase ``Phi(p)`` of (2.3) in radians, in ``(-pi, pi]``.

    The angle of ``p' = p - p_m`` in the xy-plane (the cases of (2.3) are those of
    ``atan2``). Undefined on the axis of the circle, which raises ValueError.

    Parameters
    ----------
    p : array_like, shape (2,), (3,) or (N, 2|3)
        Position(s) [m, ENU].
    center : array_like, shape (2,) or (3,)
        Centre ``p_m`` [m].
    """
    p = np.asarray(p, dtype=float)
    c = np.asarray(center, dtype=float).reshape(-1)
    dx = p[..., 0] - c[0]
    dy = p[..., 1] - c[1]
    if np.any((dx == 0.0) & (dy == 0.0)):
        raise ValueError("phase undefined: p lies on the vertical axis through center")
    phi = np.arctan2(dy, dx)
    return float(phi) if phi.ndim == 0 else phi


def phase_difference_deg(phi1: ArrayLike, phi2: ArrayLike) -> FloatArray | float:
    """Angle between two agents ``mod(Phi_1 - Phi_2, 360 deg)`` of (2.4), in ``[0, 360)``.

    Inputs are phases in **radians** (as returned by :func:`phase_of`); the result is in
    degrees, as in the thesis.
    """
    diff = np.degrees(np.asarray(phi1, dtype=float) - np.asarray(phi2, dtype=float))
    out = diff - np.floor(diff / 360.0) * 360.0
    # floor can leave exactly 360.0 for tiny negative inputs; fold it back into [0, 360).
    out = np.where(out >= 360.0, out - 360.0, out)
    return float(out) if out.ndim == 0 else out
