"""Motion-capture frames to the autopilot's local NED frame (pure).

A mocap system reports positions in its own right-handed frame: VICON and Qualisys are
Z-up, OptiTrack (Motive) is Y-up by default, and which horizontal axis points where
depends on how the lab calibrated its ground plane. A :class:`MocapFrame` names, for each
mocap axis x, y, z, the direction it points in the lab's local frame, as three letters from
N, S, E, W, U, D: ``"ENU"`` is a Z-up system whose x points east (north = where the
vehicles' nose points when their rigid body is created), ``"EUS"`` is Motive's Y-up with x
east (so z points south), ``"NED"`` is already NED. The letters must make a right-handed
frame: a left-handed or repeated-axis spec is refused.

Orientation: the rigid body must be created (its zero attitude) with the vehicle level and
its nose along the frame's N axis, so that a mocap attitude ``R_m`` (body -> mocap) becomes
``R_ned_frd = C R_m C^T`` with ``C`` the matrix of this frame (mocap -> NED). The origin
offset moves the mocap origin to the autopilot's local origin (its home): the vehicle's
home expressed in the mocap frame's NED axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from onboard.control.frames import quat_from_rotmat, quat_to_rotmat

__all__ = ["MocapFrame", "parse_axes", "PRESETS"]

_DIRECTIONS = {"N": (1.0, 0.0, 0.0), "S": (-1.0, 0.0, 0.0), "E": (0.0, 1.0, 0.0),
               "W": (0.0, -1.0, 0.0), "D": (0.0, 0.0, 1.0), "U": (0.0, 0.0, -1.0)}

#: Names a lab config may use instead of letters.
PRESETS = {"z_up": "ENU", "y_up": "EUS", "ned": "NED", "flu": "NWU"}


def parse_axes(spec: str) -> NDArray[np.float64]:
    """The matrix ``C`` (mocap vector -> NED vector) of ``spec`` ("ENU", "y_up", ...).

    Raises
    ------
    ValueError
        Not three of N/S/E/W/U/D, two letters on one axis, or a left-handed frame.
    """
    letters = PRESETS.get(spec, spec).upper()
    if len(letters) != 3 or any(c not in _DIRECTIONS for c in letters):
        raise ValueError(f"frame {spec!r}: expected 3 letters of N, S, E, W, U, D (the "
                         f"directions of mocap x, y, z) or one of {sorted(PRESETS)}")
    c = np.array([_DIRECTIONS[ch] for ch in letters]).T  # column k = where mocap axis k points
    det = float(np.linalg.det(c))
    if abs(det) < 0.5:
        raise ValueError(f"frame {spec!r}: two mocap axes point along one direction")
    if det < 0:
        raise ValueError(f"frame {spec!r}: left-handed (mocap systems are right-handed); "
                         f"flip one letter, e.g. {letters[:2]}{_opposite(letters[2])}")
    return c


def _opposite(ch: str) -> str:
    return {"N": "S", "S": "N", "E": "W", "W": "E", "U": "D", "D": "U"}[ch]


@dataclass(frozen=True, slots=True)
class MocapFrame:
    """A mocap frame: its axes (``parse_axes`` spec) and the vehicle's home in it.

    Attributes
    ----------
    axes : str
        Three letters or a preset name (see the module docstring).
    home_ned_m : tuple of 3 float
        The autopilot's local origin expressed in mocap coordinates rotated to NED (m):
        subtracted so that the autopilot's local frame stays home-relative.
    """

    axes: str = "ENU"
    home_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        parse_axes(self.axes)
        if len(self.home_ned_m) != 3 or not np.all(np.isfinite(self.home_ned_m)):
            raise ValueError(f"home_ned_m must be 3 finite numbers, got {self.home_ned_m!r}")

    @property
    def matrix(self) -> NDArray[np.float64]:
        """``C``: mocap vector -> NED vector."""
        return parse_axes(self.axes)

    def position_ned_m(self, p_mocap_m: ArrayLike) -> NDArray[np.float64]:
        """A mocap position (m) as the autopilot's local NED position (m)."""
        return self.matrix @ np.asarray(p_mocap_m, dtype=float) - np.asarray(self.home_ned_m)

    def position_mocap_m(self, p_ned_m: ArrayLike) -> NDArray[np.float64]:
        """The inverse of :meth:`position_ned_m` (the emulator draws poses with it)."""
        return self.matrix.T @ (np.asarray(p_ned_m, dtype=float) + np.asarray(self.home_ned_m))

    def quat_ned_frd(self, q_mocap_wxyz: ArrayLike) -> NDArray[np.float64]:
        """A mocap attitude (w, x, y, z; body -> mocap) as the FRD -> NED attitude."""
        c = self.matrix
        return quat_from_rotmat(c @ quat_to_rotmat(q_mocap_wxyz) @ c.T)

    def quat_mocap(self, q_ned_frd_wxyz: ArrayLike) -> NDArray[np.float64]:
        """The inverse of :meth:`quat_ned_frd`."""
        c = self.matrix
        return quat_from_rotmat(c.T @ quat_to_rotmat(q_ned_frd_wxyz) @ c)
