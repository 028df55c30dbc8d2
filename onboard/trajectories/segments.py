"""Degree-9 trajectory segments fixed by their end derivatives (thesis Assumption 1.4).

Ten control points fix position through snap at both ends, so a segment is determined by
the derivative rows ``p, v, a, jerk, snap`` at ``t0`` and ``t1``
(:func:`segment_from_derivatives`). Planning joins a candidate C4-continuously to the current
trajectory at its start; joins between planned segments are at rest in acceleration, jerk
and snap as in (1.12) (:func:`rest_segment`), or take the full derivatives of the trajectory
they rejoin.

:mod:`onboard.planning.planner` builds its candidates with them; import them from this module.
"""

from __future__ import annotations

import math
from math import comb, factorial

import numpy as np
from numpy.typing import ArrayLike

from onboard.trajectories.bezier import BezierCurve, FloatArray

__all__ = ["SEGMENT_DEGREE", "rest_segment", "segment_from_derivatives"]

#: Degree of planned segments: 5 conditions (p..snap) at each end, Assumption 1.4.
SEGMENT_DEGREE = 9


def _check_derivs(name: str, value: ArrayLike, dim: int | None = None) -> FloatArray:
    arr = np.array(value, dtype=float)
    if arr.ndim != 2 or arr.shape[0] != 5 or (dim is not None and arr.shape[1] != dim):
        want = f"(5, {dim})" if dim is not None else "(5, n)"
        raise ValueError(f"{name} must have shape {want} (rows p, v, a, jerk, snap), "
                         f"got {arr.shape}")
    if not np.logical_and.reduce(np.isfinite(arr), axis=None):  # np.all, less wrapping
        raise ValueError(f"{name} must be finite (no NaN/inf)")
    arr.setflags(write=False)
    return arr


def _check_time(name: str, value: float, positive: bool = False) -> float:
    v = float(value)
    if not math.isfinite(v) or (positive and not v > 0.0):
        raise ValueError(f"{name} must be finite{' and > 0' if positive else ''}, got {value!r}")
    return v



def segment_from_derivatives(
    start_derivs: ArrayLike, end_derivs: ArrayLike, t0: float, t1: float
) -> BezierCurve:
    """Degree-9 segment with given position..snap at both ends.

    With ``T = t1 - t0`` and ``c_i = T^i (9 - i)! / 9!``: the forward differences at the
    start are ``Delta^i b_0 = c_i d_i`` and the backward differences at the end
    ``nabla^i b_9 = c_i e_i`` (the hodograph rule of method.md section 1 solved for the
    points); Newton's formula gives ``b_j = sum_i C(j, i) Delta^i b_0`` and
    ``b_{9-j} = sum_i C(j, i) (-1)^i nabla^i b_9`` for ``j = 0..4``.

    Parameters
    ----------
    start_derivs, end_derivs : array_like, shape (5, n)
        Rows ``p, v, a, jerk, snap`` at ``t0`` and ``t1``.
    t0, t1 : float
        ``t0 < t1`` [s].
    """
    d0 = _check_derivs("start_derivs", start_derivs)
    d1 = _check_derivs("end_derivs", end_derivs, d0.shape[1])
    t0 = _check_time("t0", t0)
    t1 = _check_time("t1", t1)
    if not t1 > t0:
        raise ValueError(f"t1 must be > t0, got t0={t0}, t1={t1}")
    return _segment(d0, d1, t0, t1)


def _segment(d0: FloatArray, d1: FloatArray, t0: float, t1: float) -> BezierCurve:
    """:func:`segment_from_derivatives` without the input checks (internal, validated)."""
    m = SEGMENT_DEGREE
    pts = np.empty((m + 1, d0.shape[1]))
    pts[:5] = _newton_points(d0, t1 - t0)
    pts[m - 4 :] = _newton_points(d1, -(t1 - t0))[::-1]
    return BezierCurve(pts, t0, t1)


#: ``N[j, i] = C(j, i) (9 - i)! / 9!``: Newton's forward formula with the hodograph scaling.
_NEWTON = np.array([[comb(j, i) * factorial(SEGMENT_DEGREE - i) / factorial(SEGMENT_DEGREE)
                     if i <= j else 0.0 for i in range(5)] for j in range(5)])


def _newton_points(derivs: FloatArray, duration: float) -> FloatArray:
    """First five control points ``b_0..b_4`` from derivatives at the start, shape (5, n).

    A negative ``duration`` gives the last five points in reverse order from derivatives
    at the end (``nabla^i b_9 = (-1)^i ...`` is the forward rule with ``T -> -T``).
    """
    powers = duration ** _ORDERS
    return _NEWTON @ (powers * derivs)


_ORDERS = np.arange(5.0)[:, None]


def _rest(p: ArrayLike, v: ArrayLike) -> FloatArray:
    """Derivative rows ``(p, v, 0, 0, 0)``: an end at rest in a, j, s as in (1.12)."""
    p = np.asarray(p, dtype=float)
    out = np.zeros((5, p.shape[0]))
    out[0], out[1] = p, v
    return out


def rest_segment(p0: ArrayLike, v0: ArrayLike, p1: ArrayLike, v1: ArrayLike, t0: float,
                 t1: float) -> BezierCurve:
    """Degree-9 segment from ``(p0, v0)`` to ``(p1, v1)`` with zero a, j, s at both ends (1.12).

    The points are ``b_k = p0 + k v0 T / 9`` and ``b_{9-k} = p1 - k v1 T / 9``, k = 0..4.
    """
    return segment_from_derivatives(_rest(p0, v0), _rest(p1, v1), t0, t1)


def _line_segment(p: FloatArray, v: FloatArray, t0: float, t1: float) -> BezierCurve:
    """Constant-velocity segment (rest in a, j, s at both ends)."""
    k = np.arange(SEGMENT_DEGREE + 1)[:, None] / SEGMENT_DEGREE
    return BezierCurve(p + k * v * (t1 - t0), t0, t1)

