"""Frames and attitude algebra: quaternions (w, x, y, z), ENU/NED and FLU/FRD conversions.

The core works in the world frame ENU (x east, y north, z up) with body frame FLU
(x forward, y left, z up). MAVLink and PX4 speak NED/FRD; the conversions below are the
only place where the two meet (used by ``onboard/autopilot/translate.py`` and
``sim_bridge/vehicle.py``).

Quaternions are numpy arrays ``(w, x, y, z)`` of unit norm; ``q`` maps body vectors into
the world frame: ``v_world = R(q) @ v_body``. Composition follows the Hamilton product:
``q_a_c = quat_multiply(q_a_b, q_b_c)``.

All functions are pure. Vector functions accept ``(3,)`` or ``(N, 3)`` arrays; quaternion
functions take single ``(4,)`` quaternions unless stated.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "Q_IDENTITY",
    "Q_NED_FROM_ENU",
    "Q_FLU_FROM_FRD",
    "quat_multiply",
    "quat_conjugate",
    "quat_normalize",
    "quat_to_rotmat",
    "quat_from_rotmat",
    "quat_rotate",
    "quat_from_axis_angle",
    "quat_from_euler_zyx",
    "quat_to_euler_zyx",
    "quat_from_yaw",
    "yaw_from_quat",
    "tilt_angle_rad",
    "enu_to_ned",
    "ned_to_enu",
    "flu_to_frd",
    "frd_to_flu",
    "quat_enu_flu_to_ned_frd",
    "quat_ned_frd_to_enu_flu",
    "yaw_enu_to_ned",
    "yaw_ned_to_enu",
]

Q_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
_S = math.sqrt(0.5)
# ENU -> NED is the rotation by pi about the axis (1, 1, 0)/sqrt(2): it swaps x and y and
# flips z, i.e. R = 2 n n^T - I = [[0, 1, 0], [1, 0, 0], [0, 0, -1]].
Q_NED_FROM_ENU = np.array([0.0, _S, _S, 0.0])
# FRD -> FLU (and back) is the rotation by pi about the forward axis.
Q_FLU_FROM_FRD = np.array([0.0, 1.0, 0.0, 0.0])

_QUAT_NORM_TOL = 1e-6  # accepted |1 - ||q||| before a quaternion is called "not unit"


def _as_quat(q: ArrayLike, name: str = "q") -> NDArray[np.float64]:
    arr = np.asarray(q, dtype=float)
    if arr.shape != (4,):
        raise ValueError(f"{name} must have shape (4,) as (w, x, y, z), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr}")
    return arr


def _as_vec3(v: ArrayLike, name: str = "v") -> NDArray[np.float64]:
    arr = np.asarray(v, dtype=float)
    if arr.shape[-1:] != (3,) or arr.ndim > 2:
        raise ValueError(f"{name} must have shape (3,) or (N, 3), got {arr.shape}")
    return arr


def quat_multiply(q1: ArrayLike, q2: ArrayLike) -> NDArray[np.float64]:
    """Hamilton product ``q1 * q2`` (apply ``q2`` first, then ``q1``).

    Parameters
    ----------
    q1, q2 : array_like, shape (4,)
        Quaternions ``(w, x, y, z)``.

    Returns
    -------
    ndarray, shape (4,)
    """
    w1, x1, y1, z1 = _as_quat(q1, "q1")
    w2, x2, y2, z2 = _as_quat(q2, "q2")
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def quat_conjugate(q: ArrayLike) -> NDArray[np.float64]:
    """Conjugate ``(w, -x, -y, -z)``: the inverse rotation of a unit quaternion."""
    w, x, y, z = _as_quat(q)
    return np.array([w, -x, -y, -z])


def quat_normalize(q: ArrayLike) -> NDArray[np.float64]:
    """Unit quaternion with non-negative ``w`` (the two signs describe one rotation).

    Raises
    ------
    ValueError
        If ``q`` has (near) zero norm.
    """
    arr = _as_quat(q)
    n = float(np.linalg.norm(arr))
    if n < 1e-12:
        raise ValueError(f"q has zero norm and cannot be normalised: {arr}")
    arr = arr / n
    return -arr if arr[0] < 0.0 else arr


def quat_to_rotmat(q: ArrayLike) -> NDArray[np.float64]:
    """Rotation matrix ``R`` with ``v_world = R @ v_body``.

    Parameters
    ----------
    q : array_like, shape (4,)
        Unit quaternion ``(w, x, y, z)``; a small norm error is normalised away.

    Returns
    -------
    ndarray, shape (3, 3)
    """
    w, x, y, z = _as_quat(q)
    n2 = w * w + x * x + y * y + z * z
    if abs(n2 - 1.0) > 2 * _QUAT_NORM_TOL:
        if n2 < 1e-24:
            raise ValueError("q has zero norm")
        s = 1.0 / math.sqrt(n2)
        w, x, y, z = w * s, x * s, y * s, z * s
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_from_rotmat(R: ArrayLike) -> NDArray[np.float64]:
    """Unit quaternion (``w >= 0``) of a rotation matrix (Shepperd's method, stable everywhere).

    Parameters
    ----------
    R : array_like, shape (3, 3)
        Proper rotation matrix (orthonormal, det +1); checked to 1e-6.
    """
    m = np.asarray(R, dtype=float)
    if m.shape != (3, 3):
        raise ValueError(f"R must have shape (3, 3), got {m.shape}")
    if not np.allclose(m @ m.T, np.eye(3), atol=1e-6) or np.linalg.det(m) < 0:
        raise ValueError("R must be a proper rotation matrix (orthonormal, det = +1)")
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    # Pick the largest of 4w^2, 4x^2, 4y^2, 4z^2 to divide by, so no division by ~0.
    if tr > max(m[0, 0], m[1, 1], m[2, 2]):
        s = 2.0 * math.sqrt(1.0 + tr)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] >= m[1, 1] and m[0, 0] >= m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] >= m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    return quat_normalize(q)


def quat_rotate(q: ArrayLike, v: ArrayLike) -> NDArray[np.float64]:
    """Rotate body vector(s) ``v`` into the world frame: ``R(q) @ v``.

    Parameters
    ----------
    q : array_like, shape (4,)
    v : array_like, shape (3,) or (N, 3)
    """
    vec = _as_vec3(v)
    return vec @ quat_to_rotmat(q).T


def quat_from_axis_angle(axis: ArrayLike, angle_rad: float) -> NDArray[np.float64]:
    """Quaternion of a right-handed rotation by ``angle_rad`` about ``axis`` (any length > 0)."""
    a = _as_vec3(axis, "axis")
    if a.ndim != 1:
        raise ValueError("axis must have shape (3,)")
    n = float(np.linalg.norm(a))
    if n < 1e-12:
        raise ValueError("axis must be non-zero")
    h = 0.5 * float(angle_rad)
    return np.concatenate(([math.cos(h)], math.sin(h) * a / n))


def quat_from_euler_zyx(roll_rad: float, pitch_rad: float, yaw_rad: float) -> NDArray[np.float64]:
    """Quaternion of intrinsic Z-Y-X Euler angles (yaw, then pitch, then roll).

    The angles are relative to whichever world/body pair the caller uses (in ENU/FLU yaw is
    measured from east towards north; in NED/FRD from north towards east, as MAVLink ATTITUDE).
    """
    cr, sr = math.cos(0.5 * roll_rad), math.sin(0.5 * roll_rad)
    cp, sp = math.cos(0.5 * pitch_rad), math.sin(0.5 * pitch_rad)
    cy, sy = math.cos(0.5 * yaw_rad), math.sin(0.5 * yaw_rad)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def quat_to_euler_zyx(q: ArrayLike) -> tuple[float, float, float]:
    """Z-Y-X Euler angles ``(roll_rad, pitch_rad, yaw_rad)`` of ``q``; pitch in [-pi/2, pi/2]."""
    w, x, y, z = _as_quat(q)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    # Clamp: rounding can push |sin(pitch)| slightly above 1 at the gimbal-lock poles.
    sp = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    pitch = math.asin(sp)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def quat_from_yaw(yaw_rad: float) -> NDArray[np.float64]:
    """Level attitude with heading ``yaw_rad`` about the world up (ENU) axis."""
    h = 0.5 * float(yaw_rad)
    return np.array([math.cos(h), 0.0, 0.0, math.sin(h)])


def yaw_from_quat(q: ArrayLike) -> float:
    """Heading (rad) of the body x axis projected on the horizontal plane (ENU: east to north)."""
    return quat_to_euler_zyx(q)[2]


def tilt_angle_rad(q: ArrayLike) -> float:
    """Angle between body z and world z (rad, 0..pi): the tilt limited by thesis (1.8)."""
    w, x, y, z = _as_quat(q)
    n2 = w * w + x * x + y * y + z * z
    cos_tilt = (1.0 - 2.0 * (x * x + y * y) / n2) if n2 > 0 else 1.0
    return math.acos(max(-1.0, min(1.0, cos_tilt)))


def enu_to_ned(v: ArrayLike) -> NDArray[np.float64]:
    """World vector(s) ENU -> NED: ``(e, n, u) -> (n, e, -u)``. Shape (3,) or (N, 3)."""
    a = _as_vec3(v)
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


def ned_to_enu(v: ArrayLike) -> NDArray[np.float64]:
    """World vector(s) NED -> ENU: ``(n, e, d) -> (e, n, -d)`` (the map is its own inverse)."""
    return enu_to_ned(v)


def flu_to_frd(v: ArrayLike) -> NDArray[np.float64]:
    """Body vector(s) FLU -> FRD: ``(f, l, u) -> (f, -l, -u)``; also for body rates."""
    a = _as_vec3(v)
    return np.stack([a[..., 0], -a[..., 1], -a[..., 2]], axis=-1)


def frd_to_flu(v: ArrayLike) -> NDArray[np.float64]:
    """Body vector(s) FRD -> FLU (the map is its own inverse)."""
    return flu_to_frd(v)


def quat_enu_flu_to_ned_frd(q_enu_flu: ArrayLike) -> NDArray[np.float64]:
    """Attitude body-FLU->ENU to body-FRD->NED, as MAVLink ATTITUDE_QUATERNION/SET_ATTITUDE_TARGET.

    ``q_ned_frd = q_ned_enu * q_enu_flu * q_flu_frd``, returned with ``w >= 0``.
    """
    q = quat_multiply(Q_NED_FROM_ENU, quat_multiply(q_enu_flu, Q_FLU_FROM_FRD))
    return quat_normalize(q)


def quat_ned_frd_to_enu_flu(q_ned_frd: ArrayLike) -> NDArray[np.float64]:
    """Inverse of :func:`quat_enu_flu_to_ned_frd` (both fixed rotations are self-inverse)."""
    q = quat_multiply(Q_NED_FROM_ENU, quat_multiply(q_ned_frd, Q_FLU_FROM_FRD))
    return quat_normalize(q)


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """Heading ENU (from east, counter-clockwise) -> NED (from north, clockwise), in [-pi, pi)."""
    return _wrap_pi(0.5 * math.pi - float(yaw_enu_rad))


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """Heading NED -> ENU; the map ``psi -> pi/2 - psi`` is its own inverse."""
    return _wrap_pi(0.5 * math.pi - float(yaw_ned_rad))
