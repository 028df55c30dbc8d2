"""Limits of planned trajectories and their convex-hull checks (verification in ``plan``).

Limits (thesis (1.8)-(1.10)), mass-normalised: with ``f = a + g e3`` the collective
thrust per unit mass, ``||f_xy|| <= f_z tan(phi_max)`` (tilt) and
``f_min <= ||f|| <= f_max``. The sets ``{||v|| <= v_cap}``, the tilt cone and the thrust
ball are convex, so a Bézier curve whose control points lie in them stays in them for all
``t``; ``f_z >= f_min`` (a half-space) is the sufficient check for the lower thrust bound.
The hull is tightened by subdividing the hodograph (8 pieces) when a check fails.

:func:`onboard.planning.planner.plan` verifies every candidate with these checks; import
:class:`Limits` and the checks from this module.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.control.vehicle import GRAVITY_MPS2
from onboard.planning.airspace import Airspace, airspace_violation
from onboard.planning.planar import PlanarLimits, planar_violation, planar_violation_circle
from onboard.trajectories.bezier import FloatArray, subdivide_points
from onboard.trajectories.cylindrical import CylindricalTrajectory
from onboard.trajectories.trajectory import Trajectory

_add, _max, _min = np.add.reduce, np.maximum.reduce, np.minimum.reduce

__all__ = [
    "HULL_PARTS",
    "LimitReport",
    "Limits",
    "check_limits",
    "check_limits_cylindrical",
]

#: Hull subdivisions tried before a bound is declared violated (1 = the plain hull). The
#: finer hull is contained in the coarser one, so intermediate levels could only decide
#: the same way as 8 pieces at more cost; 8 pieces bring the bound within a few percent of
#: the true peak of a degree-9 rest-to-rest profile.
HULL_PARTS = (1, 8)


@dataclass(frozen=True, slots=True)
class Limits:
    """Bounds a planned trajectory must respect (thesis (1.8)-(1.10), Assumption 1.2).

    Attributes
    ----------
    v_max_mps : float
        Speed cap of nominal plans [m/s], > 0.
    tilt_max_deg : float
        Tilt limit ``phi_max`` [deg], in (0, 90).
    thrust_min_mps2, thrust_max_mps2 : float
        Mass-normalised collective thrust range ``f_min/m, f_max/m`` [m/s^2];
        ``0 <= thrust_min < g < thrust_max`` (the vehicle must be able to hover).
    reactive_speed_factor : float
        Reactive plans may fly at ``reactive_speed_factor * v_max_mps`` (1.5 in the thesis),
        >= 1.
    airspace : Airspace or None
        Obstacles and flight volume every planned 3-D trajectory keeps clear of
        (:mod:`onboard.planning.airspace`); ``None``: no such constraint. Circular
        trajectories are not checked against it (the loader checks the formation circle).
    planar : PlanarLimits or None
        A ground robot's plans also stay on its ground plane within these acceleration,
        turn-rate and curvature bounds (:mod:`onboard.planning.planar`); ``None``: an
        aircraft.
    """

    v_max_mps: float
    tilt_max_deg: float
    thrust_min_mps2: float
    thrust_max_mps2: float
    reactive_speed_factor: float = 1.5
    airspace: Airspace | None = None
    planar: PlanarLimits | None = None

    def __post_init__(self) -> None:
        for name in ("v_max_mps", "tilt_max_deg", "thrust_min_mps2", "thrust_max_mps2",
                     "reactive_speed_factor"):
            value = getattr(self, name)
            if not (isinstance(value, numbers.Real) and math.isfinite(value)):
                raise ValueError(f"Limits.{name} must be a finite number, got {value!r}")
        if not self.v_max_mps > 0.0:
            raise ValueError(f"Limits.v_max_mps must be > 0, got {self.v_max_mps}")
        if not 0.0 < self.tilt_max_deg < 90.0:
            raise ValueError(f"Limits.tilt_max_deg must be in (0, 90), got {self.tilt_max_deg}")
        if not 0.0 <= self.thrust_min_mps2 < GRAVITY_MPS2 < self.thrust_max_mps2:
            raise ValueError(
                "Limits need 0 <= thrust_min_mps2 < g < thrust_max_mps2 (the vehicle must "
                f"hover), got thrust_min_mps2={self.thrust_min_mps2}, "
                f"thrust_max_mps2={self.thrust_max_mps2}, g={GRAVITY_MPS2}"
            )
        if not self.reactive_speed_factor >= 1.0:
            raise ValueError(
                f"Limits.reactive_speed_factor must be >= 1, got {self.reactive_speed_factor}"
            )

    def speed_cap_mps(self, reactive: bool = False) -> float:
        """``v_max`` for nominal plans, ``reactive_speed_factor * v_max`` for reactive ones."""
        return self.v_max_mps * (self.reactive_speed_factor if reactive else 1.0)

    @property
    def a_horizontal_max_mps2(self) -> float:
        """Horizontal acceleration reachable at hover thrust: ``g tan(phi_max)`` [m/s^2]."""
        return GRAVITY_MPS2 * math.tan(math.radians(self.tilt_max_deg))

    @classmethod
    def from_vehicle(
        cls, vehicle: Any, v_max_mps: float, tilt_max_deg: float,
        reactive_speed_factor: float = 1.5, headroom: float = 0.2,
    ) -> Limits:
        """Limits from vehicle parameters (duck-typed: ``mass_kg``, ``thrust_min_n``,
        ``thrust_max_n``, e.g. :class:`onboard.control.vehicle.VehicleParams`).

        ``headroom`` in [0, 1) reserves that fraction of the maximum thrust for feedback at
        both ends of the range: ``f_max' = (1 - h) f_max``, ``f_min' = f_min + h f_max``.
        """
        if not 0.0 <= headroom < 1.0:
            raise ValueError(f"headroom must be in [0, 1), got {headroom}")
        mass = float(vehicle.mass_kg)
        f_max = float(vehicle.thrust_max_n) / mass
        f_min = float(vehicle.thrust_min_n) / mass
        return cls(v_max_mps, tilt_max_deg, f_min + headroom * f_max, (1.0 - headroom) * f_max,
                   reactive_speed_factor)


@dataclass(frozen=True, slots=True)
class LimitReport:
    """Hull bounds of a trajectory window and whether they satisfy the limits.

    ``speed_max_mps``, ``tilt_max_deg`` and ``thrust_max_mps2`` are upper bounds over the
    window, ``thrust_min_mps2`` a lower bound; ``reason`` names the violated bound.
    """

    ok: bool
    reason: str
    speed_max_mps: float
    tilt_max_deg: float
    thrust_min_mps2: float
    thrust_max_mps2: float


def _judge(speed: float, tilt: float, f_lo: float, f_hi: float, limits: Limits,
           reactive: bool, explain: bool = True) -> LimitReport | None:
    """The report of these hull bounds; ``None`` for a violated one if not ``explain``
    (a finer hull decides, and only its reason is ever read: the planner tries thousands
    of candidates, most of which fail the first hull)."""
    cap = limits.speed_cap_mps(reactive)
    if speed > cap:
        why = ("speed bound", speed, "exceeds cap", cap, "m/s")
    elif tilt > limits.tilt_max_deg:
        why = ("tilt bound", tilt, "exceeds tilt_max_deg", limits.tilt_max_deg, "deg")
    elif f_hi > limits.thrust_max_mps2:
        why = ("thrust bound", f_hi, "exceeds thrust_max", limits.thrust_max_mps2, "m/s^2")
    elif f_lo < limits.thrust_min_mps2:
        why = ("thrust bound", f_lo, "below thrust_min", limits.thrust_min_mps2, "m/s^2")
    else:
        return LimitReport(True, "ok", speed, tilt, f_lo, f_hi)
    return LimitReport(False, _beyond(*why), speed, tilt, f_lo, f_hi) if explain else None


def _beyond(what: str, value: float, relation: str, bound: float, unit: str) -> str:
    """``what value relation bound (by excess)``: the excess is stated on its own because a
    bound a hair over its limit (a waypoint speed equal to the cap, whose Bezier hull sits
    just above it) would otherwise print as two equal numbers."""
    digits = next((d for d in range(3, 10) if f"{value:.{d}f}" != f"{bound:.{d}f}"), 10)
    return (f"{what} {value:.{digits}f} {unit} {relation} {bound:.{digits}f} {unit} "
            f"(by {abs(value - bound):.2g} {unit})")


def _hover_report(limits: Limits, reactive: bool) -> LimitReport:
    return _judge(0.0, 0.0, GRAVITY_MPS2, GRAVITY_MPS2, limits, reactive)


def _tilt_bound(a_h: FloatArray, lift: FloatArray, lift_min: float | None = None) -> float:
    """``max atan2(a_h, lift)`` [deg], or 180 if any lift is <= 0 (``lift_min``: its
    minimum, if the caller has it).

    The tilt cone argument needs the thrust to point upwards: with ``lift <= 0`` somewhere
    in the hull the vertex maximum is no bound, so report the worst case (always violated).
    """
    if (float(_min(lift)) if lift_min is None else lift_min) <= 0.0:
        return 180.0
    return math.degrees(float(_max(np.arctan2(a_h, lift))))


def check_limits(
    traj: Trajectory, limits: Limits, t_a: float | None = None, t_b: float | None = None,
    reactive: bool = False,
) -> LimitReport:
    """Verify speed, tilt and thrust of a 3-D ENU trajectory on ``[t_a, t_b]`` by hull bounds.

    Control points of the velocity and acceleration hodographs are tested against the
    convex limit sets (tilt: ``atan2(||a_xy||, a_z + g)`` is quasi-convex, so its maximum
    over the hull is at a control point). If a bound fails, all pieces are subdivided
    (``HULL_PARTS``) before it is declared violated. ``reactive`` selects the reactive cap.
    With ``limits.airspace`` the position hull must keep its clearance too.
    """
    if traj.dim != 3:
        raise ValueError(f"check_limits needs a 3-D trajectory, got dim {traj.dim}")
    vel = traj.hodograph_pieces(1, t_a, t_b)
    acc = traj.hodograph_pieces(2, t_a, t_b)
    if vel.shape[0] == 0:
        return _hover_report(limits, reactive)
    finest = HULL_PARTS[-1]
    for parts in HULL_PARTS:
        v = subdivide_points(vel, parts).reshape(-1, 3)
        # The reductions as the ufuncs' own (.sum/.max/.min without numpy's Python
        # wrappers: the same C loops, ~1 us less each on ~5,000 checks a campaign run).
        speed = math.sqrt(float(_max(_add(v * v, axis=1))))
        if parts != finest and speed > limits.speed_cap_mps(reactive):
            continue  # the speed bound is judged first: a finer hull decides
        a = subdivide_points(acc, parts).reshape(-1, 3)
        lift = a[:, 2] + GRAVITY_MPS2
        a_h2 = a[:, 0] ** 2 + a[:, 1] ** 2
        lift_min = float(_min(lift))
        rep = _judge(speed, _tilt_bound(np.sqrt(a_h2), lift, lift_min), lift_min,
                     math.sqrt(float(_max(a_h2 + lift * lift))), limits, reactive,
                     explain=parts == finest)
        if rep is not None and rep.ok:
            break
    if rep.ok and limits.planar is not None:
        why = _planar(vel, acc, limits.planar)
        if why is not None:
            return _failed(rep, why)
    if rep.ok and limits.airspace is not None:
        why = airspace_violation(limits.airspace, traj.hodograph_pieces(0, t_a, t_b))
        if why is not None:
            return _failed(rep, why)
    return rep


def _failed(rep: LimitReport, why: str) -> LimitReport:
    return LimitReport(False, why, rep.speed_max_mps, rep.tilt_max_deg, rep.thrust_min_mps2,
                       rep.thrust_max_mps2)


def _planar(vel: FloatArray, acc: FloatArray, planar: PlanarLimits) -> str | None:
    """The planar checks, on finer hulls before a bound is declared violated."""
    why = None
    for parts in HULL_PARTS:
        v = subdivide_points(vel, parts).reshape(-1, vel.shape[1], 3)
        a = subdivide_points(acc, parts).reshape(-1, acc.shape[1], 3)
        why = planar_violation(v, a, planar)
        if why is None:
            return None
    return why


def check_limits_cylindrical(
    traj: CylindricalTrajectory, limits: Limits, t_a: float | None = None,
    t_b: float | None = None, reactive: bool = False,
) -> LimitReport:
    """Hull-bound verification of a circular trajectory on ``[t_a, t_b]``.

    With ``p = (r cos phi, r sin phi, z)``: ``||v||^2 = r^2 phi'^2 + z'^2`` is the squared
    norm of the Bézier curve ``(r phi', z')`` (exact hull test); the horizontal acceleration
    has tangential ``r phi''`` and centripetal ``r phi'^2`` parts, bounded per piece by
    ``r sqrt(max|phi''|^2 + max|phi'|^4)``; vertical ``z''`` from its hull.
    """
    pz, r = traj.phase_z, traj.radius_m
    vel = pz.hodograph_pieces(1, t_a, t_b) * np.array([r, 1.0])  # r phi', z'
    acc = pz.hodograph_pieces(2, t_a, t_b)  # phi'', z''
    if vel.shape[0] == 0:
        return _hover_report(limits, reactive)
    for parts in HULL_PARTS:
        v = subdivide_points(vel, parts).reshape(-1, vel.shape[1], 2)
        a = subdivide_points(acc, parts).reshape(-1, acc.shape[1], 2)
        w = np.abs(v[:, :, 0]).max(axis=1) / r
        a_h = r * np.sqrt(np.abs(a[:, :, 0]).max(axis=1) ** 2 + w**4)
        lift_lo = a[:, :, 1].min(axis=1) + GRAVITY_MPS2
        lift_hi = a[:, :, 1].max(axis=1) + GRAVITY_MPS2
        rep = _judge(math.sqrt(float((v * v).sum(axis=2).max())),
                     _tilt_bound(a_h, lift_lo),
                     float(lift_lo.min()),
                     math.sqrt(float((a_h**2 + np.maximum(lift_hi**2, lift_lo**2)).max())),
                     limits, reactive)
        if rep.ok:
            break
    if rep.ok and limits.planar is not None:
        why = planar_violation_circle(vel[:, :, 0] / r, vel[:, :, 1], r, limits.planar)
        if why is not None:
            return _failed(rep, why)
    return rep

