"""Trajectory planning unit T: planning tasks and the one algorithm that solves them.

A *task* (frozen dataclass) states the boundary conditions, constraints and goal; it builds
a candidate trajectory for any *stretch* ``x > 0`` (durations scaled by ``x`` from a first
guess; for :class:`KeepSeparation` a later rejoin time), in one or more candidate
*families* (e.g. GoTo: one segment, or brake first). The *algorithm* :func:`plan` is the
same for every task (method.md section 2): walk stretches on a geometric grid from the
first guess, verify every candidate with convex-hull bounds on its control points (speed,
tilt, thrust range) and the task's own constraint (e.g. the separation band via
:func:`onboard.trajectories.trajectory.distance_extrema_bounds`), bracket the shortest passing
stretch
and bisect. A candidate is only ever returned after verification, so a result with
``feasible=True`` satisfies every bound for all ``t``, not just at samples.

Segments are degree 9 (thesis Assumption 1.4), built in :mod:`onboard.trajectories.segments`; every
candidate starts with the current derivatives at ``t0`` (C4 join with the current
trajectory). Candidates are verified against :class:`Limits` (thesis (1.8)-(1.10)) by the
convex-hull checks of :mod:`onboard.planning.limits`. Import those names from the two modules
that define them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from onboard.control.vehicle import GRAVITY_MPS2
from onboard.planning.limits import (
    LimitReport,
    Limits,
    check_limits,
    check_limits_cylindrical,
)
from onboard.trajectories.bezier import BezierCurve, FloatArray
from onboard.trajectories.cylindrical import CylindricalTrajectory
from onboard.trajectories.segments import (
    _check_derivs,
    _check_time,
    _line_segment,
    _newton_points,
    _rest,
    _segment,
)
from onboard.trajectories.trajectory import Trajectory, distance_extrema_bounds

__all__ = [
    "C4_TOL",
    "ESCAPE_SPEED_FRACTION",
    "GOTO_HEADING_COS",
    "MAX_SHRINK_STEPS",
    "MIN_SEGMENT_S",
    "PEAK_ACCEL_RATIO",
    "PEAK_SPEED_RATIO",
    "BrakeToHover",
    "Candidate",
    "CircularSpeedChange",
    "Evade",
    "GoTo",
    "HeightChange",
    "Infeasible",
    "KeepSeparation",
    "PlanResult",
    "PlanningTask",
    "ViaPoints",
    "plan",
]

#: Shortest planned segment [s]; below a few control periods (250 Hz) a segment is noise.
MIN_SEGMENT_S = 0.05
#: Mismatch of position..snap at the start that still counts as a C4 join (absolute, in
#: each order's unit): rounding of the forward differences is ~1e-12 here.
C4_TOL = 1e-6


class Infeasible(Exception):
    """Raised by a task when no candidate exists for the stretch (or at all)."""


def _check_vec(name: str, value: ArrayLike, dim: int = 3) -> FloatArray:
    arr = np.array(value, dtype=float).reshape(-1)
    if arr.shape != (dim,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be {dim} finite numbers, got {value!r}")
    arr.setflags(write=False)
    return arr


# -- tasks -------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Candidate:
    """A candidate plan: the trajectory, the end of its newly planned part and its kind.

    Attributes
    ----------
    trajectory : Trajectory or CylindricalTrajectory
        Starts at the task's ``t0`` with the task's start derivatives.
    planned_until : float
        Limits are verified on ``[t0, planned_until]`` [s]; after it the trajectory is a
        given one (the desired trajectory) or the hold at its end point.
    reactive : bool
        Verify against the reactive speed cap.
    t_rejoin : float or None
        Time [s] from which the trajectory equals the desired one (KeepSeparation).
    t_enter : float or None
        Time [s] from which the band's upper edge holds (KeepSeparation from outside the
        band, ``enter_by_s > 0``); ``None``: from ``t0``.
    """

    trajectory: Trajectory | CylindricalTrajectory
    planned_until: float
    reactive: bool = False
    t_rejoin: float | None = None
    t_enter: float | None = None


class PlanningTask(Protocol):
    """What :func:`plan` needs from a task (every task class below implements it)."""

    t0: float

    def start_derivatives(self) -> FloatArray:
        """Rows p..snap at ``t0`` the plan must continue (C4 join), (5, 3) or (5, 2)."""

    def families(self) -> int:
        """Number of candidate families, tried in order (e.g. direct, then brake first)."""

    def candidate(self, stretch: float, limits: Limits, family: int = 0) -> Candidate:
        """The candidate for stretch ``x > 0`` (1 = first guess) of a family; raises
        :class:`Infeasible` past the family's range."""

    def constraint(self, cand: Candidate) -> str | None:
        """The task's own constraint: ``None`` if met, else the reason."""

    def direct(self, limits: Limits) -> Candidate | None:
        """A candidate to try before the search (e.g. keep following), or ``None``."""

    def futile(self) -> str | None:
        """Optional. Why no candidate of any stretch or family can meet the task (its
        constraint fails at ``t0`` for every trajectory that starts at the start state), or
        ``None`` if the search must decide. A sound shortcut only: ``None`` is always
        correct, and a task without the method is searched."""


class _Task:
    """Defaults for the optional parts of :class:`PlanningTask`."""

    __slots__ = ()

    def start_derivatives(self) -> FloatArray:
        return self.start  # type: ignore[attr-defined]

    def families(self) -> int:
        return 1

    def constraint(self, cand: Candidate) -> str | None:
        return None

    def _once(self, key: Any, compute: Any) -> Any:
        """``compute()``, evaluated once per ``key`` for this task (in its ``_memo`` dict):
        what candidates of different stretches ask alike (the same call, so the same
        values)."""
        memo = self._memo  # type: ignore[attr-defined]
        if key not in memo:
            memo[key] = compute()
        return memo[key]

    def direct(self, limits: Limits) -> Candidate | None:
        return None

    def futile(self) -> str | None:
        return None


def _init(task: Any, dim: int = 3, **vectors: int) -> None:
    """Validate and freeze the common fields of a task (``start``, ``t0``, vectors)."""
    object.__setattr__(task, "start", _check_derivs("start", task.start, dim))
    object.__setattr__(task, "t0", _check_time("t0", task.t0))
    for name, n in vectors.items():
        object.__setattr__(task, name, _check_vec(name, getattr(task, name), n))


#: Peak of ``S'`` and ``S''`` for the degree-9 rest-to-rest profile
#: ``S(u) = sum_{k>=5} B_k^9(u)``: ``9 B_4^8(1/2) = 2.461`` and ``max 72 (B_3^7 - B_4^7) =
#: 9.372`` (evaluated on a 1e5 grid). A move of ``d`` in ``T`` peaks at ``2.46 d / T``
#: speed and ``9.37 d / T^2`` acceleration; a velocity change ``dv`` peaks at ``2.46 dv / T``.
#: They give each task's first duration guess; the search then goes either way.
PEAK_SPEED_RATIO = 2.461
PEAK_ACCEL_RATIO = 9.372


def _a_ref(limits: Limits) -> float:
    """Largest acceleration magnitude any axis allows [m/s^2], for first duration guesses."""
    return max(limits.a_horizontal_max_mps2, limits.thrust_max_mps2 - GRAVITY_MPS2,
               GRAVITY_MPS2 - limits.thrust_min_mps2)


def _move_duration(dist: float, cap: float, limits: Limits) -> float:
    """First duration guess for a rest-to-rest move of ``dist`` [m] (peak ratios above)."""
    return max(MIN_SEGMENT_S, PEAK_SPEED_RATIO * dist / cap,
               math.sqrt(PEAK_ACCEL_RATIO * dist / _a_ref(limits)))


def _brake_segment(start: FloatArray, t0: float, stretch: float,
                   limits: Limits) -> BezierCurve:
    """Stop from ``start`` at its fifth control point ``b_4`` (see :class:`BrakeToHover`)."""
    dur = max(MIN_SEGMENT_S,
              PEAK_SPEED_RATIO * float(np.linalg.norm(start[1])) / _a_ref(limits)) * stretch
    stop = _newton_points(start, dur)[4]
    return _segment(start, _rest(stop, np.zeros(start.shape[1])), t0, t0 + dur)


#: GoTo tries one segment only when the start velocity points within 60 deg of the goal.
#: Otherwise a single segment must loop out ~4/9 v0 T and back, which grows with T, so no
#: stretch can satisfy the speed cap.
GOTO_HEADING_COS = 0.5


@dataclass(frozen=True, slots=True)
class GoTo(_Task):
    """Fly from the current state to rest at ``goal_m`` (ENU [m]).

    Families, in order: one segment (only if the start velocity heads towards the goal,
    ``GOTO_HEADING_COS``); a braking segment followed by a rest-to-rest segment, both
    stretched together. The second also covers starts whose acceleration makes every
    single segment overshoot the speed cap.
    """

    start: FloatArray
    t0: float
    goal_m: FloatArray
    reactive: bool = False

    def __post_init__(self) -> None:
        _init(self, goal_m=3)

    def _heading_ok(self) -> bool:
        rel = self.goal_m - self.start[0]
        speed = float(np.linalg.norm(self.start[1]))
        return speed < 1e-9 or float(self.start[1] @ rel) >= (
            GOTO_HEADING_COS * speed * float(np.linalg.norm(rel)))

    def families(self) -> int:
        return 2 if self._heading_ok() else 1

    def candidate(self, stretch: float, limits: Limits, family: int = 0) -> Candidate:
        cap = limits.speed_cap_mps(self.reactive)
        goal = _rest(self.goal_m, np.zeros(3))
        if family == 0 and self._heading_ok():
            dist = float(np.linalg.norm(self.goal_m - self.start[0]))
            base = max(_move_duration(dist, cap, limits),
                       PEAK_SPEED_RATIO * float(np.linalg.norm(self.start[1])) / _a_ref(limits))
            t1 = self.t0 + base * stretch
            return Candidate(Trajectory([_segment(self.start, goal, self.t0, t1)]), t1,
                             self.reactive)
        brake = _brake_segment(self.start, self.t0, stretch, limits)
        stop = brake.points[-1]
        t2 = brake.t1 + _move_duration(float(np.linalg.norm(self.goal_m - stop)), cap,
                                       limits) * stretch
        move = _segment(_rest(stop, np.zeros(3)), goal, brake.t1, t2)
        return Candidate(Trajectory([brake, move]), t2, self.reactive)


@dataclass(frozen=True, slots=True)
class ViaPoints(_Task):
    """Pass via ``points_m`` (shape (k, 3), ENU [m]) and stop at the last one.

    Via points are passed at rest in a, j, s (1.12) with chord-length (Catmull-Rom) velocity
    directions; a stretch scales every duration by ``x`` and every via velocity by ``1/x``,
    i.e. the same path flown slower (bounds fall as ``1/x`` and ``1/x^2``).
    """

    start: FloatArray
    t0: float
    points_m: FloatArray
    reactive: bool = False

    def __post_init__(self) -> None:
        _init(self)
        pts = np.array(self.points_m, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 1 or not np.all(
                np.isfinite(pts)):
            raise ValueError(f"points_m must be finite with shape (k, 3), k >= 1, got {pts.shape}")
        chain = np.vstack([self.start[0], pts])
        if np.any(np.linalg.norm(np.diff(chain, axis=0), axis=1) < 1e-6):
            raise ValueError("points_m must not repeat a point (or the start position)")
        pts.setflags(write=False)
        object.__setattr__(self, "points_m", pts)

    def candidate(self, stretch: float, limits: Limits, family: int = 0) -> Candidate:
        cap = limits.speed_cap_mps(self.reactive)
        chain = np.vstack([self.start[0], self.points_m])
        chords = np.linalg.norm(np.diff(chain, axis=0), axis=1)
        durations = np.maximum(MIN_SEGMENT_S, chords / cap) * stretch
        vel = np.zeros_like(chain)
        vel[1:-1] = (chain[2:] - chain[:-2]) / (durations[:-1] + durations[1:])[:, None]
        segs, t = [], self.t0
        prev = self.start
        for i, dur in enumerate(durations):
            end = _rest(chain[i + 1], vel[i + 1])
            segs.append(_segment(prev, end, t, t + dur))
            prev, t = end, t + dur
        return Candidate(Trajectory(segs), t, self.reactive)


@dataclass(frozen=True, slots=True)
class BrakeToHover(_Task):
    """Stop as soon as the limits allow, without reversing: end at rest at ``b_4``.

    With the end at the fifth control point the velocity control points are the start's
    four followed by zeros, so the speed never grows beyond what the start implies.
    Braking uses the reactive speed cap by default (it may start from a reactive plan).
    """

    start: FloatArray
    t0: float
    reactive: bool = True

    def __post_init__(self) -> None:
        _init(self)

    def candidate(self, stretch: float, limits: Limits, family: int = 0) -> Candidate:
        seg = _brake_segment(self.start, self.t0, stretch, limits)
        return Candidate(Trajectory([seg]), seg.t1, self.reactive)


def _circular_candidate(task: Any, omega1: float, z1: float, stretch: float,
                        limits: Limits) -> Candidate:
    """Phase/height change on a circle: one (phi, z) segment, then a constant-omega hold.

    The end phase ``phi1 = phi0 + (omega0 + omega1) T / 2`` makes the angular-rate control
    points ``w0 x4, (w0 + w1)/2, w1 x4``: phi' stays between the two rates, so a rate
    within ``[omega_min, omega_max]`` at both ends stays within it throughout.
    """
    st, r = task.start, task.radius_m
    w0 = float(st[1, 0])
    cap = limits.speed_cap_mps(False)
    dz = abs(z1 - float(st[0, 1]))
    base = max(MIN_SEGMENT_S, PEAK_SPEED_RATIO * r * abs(omega1 - w0) / _a_ref(limits),
               PEAK_SPEED_RATIO * dz / cap, math.sqrt(PEAK_ACCEL_RATIO * dz / _a_ref(limits)))
    t1 = task.t0 + base * stretch
    phi1 = float(st[0, 0]) + 0.5 * (w0 + omega1) * (t1 - task.t0)
    end = _rest([phi1, z1], [omega1, 0.0])
    seg = _segment(st, end, task.t0, t1)
    hold = _line_segment(np.array([phi1, z1]), np.array([omega1, 0.0]), t1, t1 + task.hold_s)
    cyl = CylindricalTrajectory(Trajectory([seg, hold]), r, task.center_m)
    return Candidate(cyl, t1 + task.hold_s, False)


def _init_circular(task: Any) -> None:
    _init(task, dim=2)
    r = _check_time("radius_m", task.radius_m, positive=True)
    object.__setattr__(task, "radius_m", r)
    c = np.array(task.center_m, dtype=float).reshape(-1)
    if c.shape not in ((2,), (3,)) or not np.all(np.isfinite(c)):
        raise ValueError(f"center_m must be 2 or 3 finite numbers, got {task.center_m!r}")
    object.__setattr__(task, "center_m", c)
    object.__setattr__(task, "hold_s", _check_time("hold_s", task.hold_s, positive=True))


@dataclass(frozen=True, slots=True)
class CircularSpeedChange(_Task):
    """Phase correction on a circle: change the angular rate to ``omega_to_radps``.

    ``start`` holds rows p..snap of ``(phi [rad], z [m])`` at ``t0``; the result is a
    :class:`CylindricalTrajectory` that holds the new rate for ``hold_s`` after the change.
    """

    start: FloatArray
    t0: float
    omega_to_radps: float
    radius_m: float
    center_m: FloatArray
    omega_min_radps: float
    omega_max_radps: float
    hold_s: float = 10.0

    def __post_init__(self) -> None:
        _init_circular(self)
        lo, hi, w = (float(self.omega_min_radps), float(self.omega_max_radps),
                     float(self.omega_to_radps))
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise ValueError(f"need finite omega_min_radps <= omega_max_radps, got {lo}, {hi}")
        if not lo <= w <= hi:
            raise ValueError(f"omega_to_radps must be in [{lo}, {hi}], got {w}")

    def candidate(self, stretch: float, limits: Limits, family: int = 0) -> Candidate:
        return _circular_candidate(self, float(self.omega_to_radps), float(self.start[0, 1]),
                                   stretch, limits)


@dataclass(frozen=True, slots=True)
class HeightChange(_Task):
    """Height change on a circle from ``z_from_m = start[0, 1]`` to ``z_to_m`` (e.g. z_l to z_h)
    keeping the current angular rate; rows of ``start`` as in :class:`CircularSpeedChange`."""

    start: FloatArray
    t0: float
    z_to_m: float
    radius_m: float
    center_m: FloatArray
    hold_s: float = 10.0

    def __post_init__(self) -> None:
        _init_circular(self)
        object.__setattr__(self, "z_to_m", _check_time("z_to_m", self.z_to_m))

    @property
    def z_from_m(self) -> float:
        return float(self.start[0, 1])

    def candidate(self, stretch: float, limits: Limits, family: int = 0) -> Candidate:
        return _circular_candidate(self, float(self.start[1, 0]), self.z_to_m, stretch, limits)


#: Largest margin kept off the band's upper edge by a shadow [m]. The lower edge keeps the
#: full ``band_margin`` share (there ``P_S`` soon reaches a plan that sits near it); the
#: upper one need not scale with the band: in the relay (a 10-m band) 30 % of it pulled the
#: shadow 3 m inside, and the rejoin, one via step long, then had to cover those 3 m
#: sideways (tilt 57 deg against 26, or 19 m/s): no plan passed, and the give-way flew the
#: stand-on's second swerve on ``w_G,d``, 194-252 steps beyond ``s_max`` (issue 11).
UPPER_SHADOW_MARGIN_M = 1.0
#: How far outside the band a start must be for KeepSeparation.futile [m]: ten times the
#: C4_TOL by which a candidate's start may differ from it.
BAND_START_SLACK_M = 10.0 * C4_TOL


def shadow_distance_m(dist_m: FloatArray, s_lo_m: float, s_hi_m: float,
                      band_margin: float) -> FloatArray:
    """Distances ``dist_m`` clipped into the band's inner part, as the shadows use it:
    ``band_margin`` of the width off the lower edge, at most ``UPPER_SHADOW_MARGIN_M`` off
    the upper one."""
    m = band_margin * (s_hi_m - s_lo_m)
    return np.clip(dist_m, s_lo_m + m, s_hi_m - min(m, UPPER_SHADOW_MARGIN_M))


@dataclass(frozen=True, slots=True)
class KeepSeparation(_Task):
    """Proactive change: keep ``s_lo_m <= ||w(t) - other(t)|| <= s_hi_m`` on
    ``[t0, t0 + horizon_s]`` and rejoin ``desired`` as early as possible.

    Candidates shadow the desired trajectory projected into the band around ``other``
    (via points every ``<= via_step_s``, kept ``band_margin`` of the band width off its
    edges) and rejoin ``desired`` with its full derivatives at ``t_rejoin``; the stretch
    pushes the rejoin time later. The band is verified with
    :func:`~onboard.trajectories.trajectory.distance_extrema_bounds` (rigorous bounds, ``tol_m``).

    A return from outside the band (after an escape) sets ``enter_by_s > 0``: the candidate
    flies one segment from the start to the band projection at an entry time ``t_enter``
    (first guess from the excess distance, scaled by the stretch, at most ``t0 +
    enter_by_s``: the deadline), then shadows and rejoins as above; ``s_lo_m`` holds
    throughout, ``s_hi_m`` from ``t_enter`` on. With ``enter_by_s = 0`` the band holds from
    ``t0`` (a start outside it can never pass). ``reactive`` verifies the planned part
    against the reactive speed cap (a start at an escape's speed is above the nominal one).
    """

    start: FloatArray
    t0: float
    desired: Trajectory
    other: Trajectory
    s_lo_m: float
    s_hi_m: float
    horizon_s: float
    via_step_s: float = 1.0
    band_margin: float = 0.3
    tol_m: float = 1e-3
    enter_by_s: float = 0.0
    reactive: bool = False
    # Values the candidates of several stretches share, computed once (see _once).
    _memo: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _init(self)
        for name in ("desired", "other"):
            traj = getattr(self, name)
            if not isinstance(traj, Trajectory) or traj.dim != 3:
                raise ValueError(f"{name} must be a 3-D Trajectory, got {traj!r}")
        lo = _check_time("s_lo_m", self.s_lo_m)
        hi = _check_time("s_hi_m", self.s_hi_m)
        if not 0.0 <= lo < hi:
            raise ValueError(f"need 0 <= s_lo_m < s_hi_m, got s_lo_m={lo}, s_hi_m={hi}")
        _check_time("horizon_s", self.horizon_s, positive=True)
        _check_time("via_step_s", self.via_step_s, positive=True)
        _check_time("tol_m", self.tol_m, positive=True)
        if not 0.0 <= self.band_margin < 0.5:
            raise ValueError(f"band_margin must be in [0, 0.5), got {self.band_margin}")
        if not (math.isfinite(self.enter_by_s) and 0.0 <= self.enter_by_s <= self.horizon_s):
            raise ValueError(f"enter_by_s must be in [0, horizon_s={self.horizon_s}], "
                             f"got {self.enter_by_s}")

    def _tail(self, t: float) -> tuple[BezierCurve, ...]:
        d = self.desired
        if t < d.t0 or t >= d.t1:
            return ()
        return d.segments if t == d.t0 else d.pieces(t)[1]

    def direct(self, limits: Limits) -> Candidate | None:
        here = self.desired.flat_outputs(self.t0)
        if np.abs(here - self.start).max() > C4_TOL:
            return None
        tail = self._tail(self.t0)
        traj = Trajectory(tail) if tail else Trajectory.hover(self.start[0], self.t0,
                                                              self.t0 + self.horizon_s)
        return Candidate(traj, self.t0, False, self.t0)

    def futile(self) -> str | None:
        # Without enter_by_s the band binds from t0, where every candidate is at the start
        # (within C4_TOL, which _verify allows): outside the band by more, none can pass.
        # The give-way asked this after every escape, 15 candidates each (relay campaign:
        # 151 of 291 plans, 40 % of the planning time of those runs).
        if self.enter_by_s > 0.0:
            return None
        d = float(np.linalg.norm(self.start[0] - self.other.eval(self.t0)))
        if self.s_lo_m - BAND_START_SLACK_M <= d <= self.s_hi_m + BAND_START_SLACK_M:
            return None
        return (f"start {d:.3f} m from the other, outside [s_lo_m={self.s_lo_m:.3f}, "
                f"s_hi_m={self.s_hi_m:.3f}], with no entry time (enter_by_s=0)")

    def constraint(self, cand: Candidate) -> str | None:
        t_end = self.t0 + self.horizon_s
        r = distance_extrema_bounds(cand.trajectory, self.other, self.t0, t_end, self.tol_m)
        if r.d_min_lower_m < self.s_lo_m:
            return (f"separation {r.d_min_m:.3f} m at t={r.t_min:.3f} s below "
                    f"s_lo_m={self.s_lo_m}")
        if cand.t_enter is not None and cand.t_enter > self.t0:
            # Outside the band at t0: its upper edge binds from the entry time on only.
            r = distance_extrema_bounds(cand.trajectory, self.other, cand.t_enter, t_end,
                                        self.tol_m)
        if r.d_max_upper_m > self.s_hi_m:
            return (f"separation {r.d_max_m:.3f} m at t={r.t_max:.3f} s above "
                    f"s_hi_m={self.s_hi_m}")
        return None

    def _shadow(self, t: FloatArray) -> FloatArray:
        """The desired position projected into the inner band around ``other`` (N, 3)."""
        o = self.other.eval(t)
        rel = self.desired.eval(t) - o
        dist = np.linalg.norm(rel, axis=1)
        target = shadow_distance_m(dist, self.s_lo_m, self.s_hi_m, self.band_margin)
        away = self.start[0] - o  # fallback direction where desired meets other
        unit = np.where(dist[:, None] > 1e-9, rel / np.maximum(dist, 1e-9)[:, None],
                        away / np.maximum(np.linalg.norm(away, axis=1), 1e-9)[:, None])
        return o + target[:, None] * unit

    def families(self) -> int:
        # A return from an escape may brake first (family 1): one segment from the escape's
        # speed back into the band loops out ~4/9 v0 T first, beyond the speed cap.
        moving = float(np.linalg.norm(self.start[1])) > 1e-3
        return 2 if self.enter_by_s > 0.0 and moving else 1

    def _entry_s(self, start: FloatArray, t_start: float, stretch: float, cap: float) -> float:
        """Time from ``t_start`` (at ``start``) to the band projection [s], 0 without
        ``enter_by_s``; raises :class:`Infeasible` past the deadline ``t0 + enter_by_s``."""
        if self.enter_by_s <= 0.0:
            return 0.0
        point = self._once(("shadow", t_start),
                           lambda: self._shadow(np.array([t_start]))[0])
        gap = float(np.linalg.norm(point - start[0]))
        # A rest-to-rest move's duration relative to the band: a first guess only (the
        # search shrinks it while candidates pass).
        entry = max(0.5, PEAK_SPEED_RATIO * gap / cap) * stretch
        if t_start + entry > self.t0 + self.enter_by_s:
            raise Infeasible(f"no entry into the band by enter_by_s={self.enter_by_s}")
        return entry

    def _band_velocity(self, dt: float) -> tuple[FloatArray, float]:
        """The band projection's velocity at ``t0`` (a forward difference over ``dt``) and
        its difference from the start velocity [m/s]."""
        q = self._shadow(np.array([self.t0, self.t0 + dt]))
        v1 = (q[1] - q[0]) / dt
        v1.setflags(write=False)
        return v1, float(np.linalg.norm(v1 - self.start[1]))

    def candidate(self, stretch: float, limits: Limits, family: int = 0) -> Candidate:
        cap = limits.speed_cap_mps(self.reactive)
        segs, t_s, prev = [], self.t0, self.start
        if family == 1:
            # Match the band projection's velocity first (an escape's speed away from the
            # band is shed, its speed along the band kept): the entry is then a move
            # relative to a point that moves with the band, not a chase from rest.
            dt = 0.05
            v1, dv = self._once("match", lambda: self._band_velocity(dt))
            t_s = self.t0 + max(MIN_SEGMENT_S, PEAK_SPEED_RATIO * dv / _a_ref(limits)) * stretch
            prev = _rest(self.start[0] + 0.5 * (self.start[1] + v1) * (t_s - self.t0), v1)
            segs = [_segment(self.start, prev, self.t0, t_s)]
        entry = self._entry_s(prev, t_s, stretch, cap)
        gap = self._once("gap", lambda: float(np.linalg.norm(self.desired.eval(self.t0)
                                                             - self.start[0])))
        span = max(0.5, gap / cap) * stretch
        t_e = t_s + entry
        t_r = t_e + span
        if t_r - self.t0 > self.horizon_s + self.via_step_s:
            raise Infeasible(f"no rejoin with desired within horizon_s={self.horizon_s}")
        n_via = max(0, math.ceil(span / self.via_step_s) - 1)
        tau = t_e + span * np.arange(1, n_via + 1) / (n_via + 1)
        if entry > 0.0:
            tau = np.concatenate([[t_e], tau])  # the entry point heads the via points
            n_via += 1
        h = 0.05 * min(self.via_step_s, span)  # central-difference step for via velocities
        q = self._shadow(np.concatenate([tau, tau - h, tau + h])).reshape(3, n_via, 3)
        ends = [_rest(q[0, i], (q[2, i] - q[1, i]) / (2 * h)) for i in range(n_via)]
        ends.append(self.desired.flat_outputs(t_r))
        t = t_s
        for i, end in enumerate(ends):
            t_next = tau[i] if i < n_via else t_r
            segs.append(_segment(prev, end, t, t_next))
            prev, t = end, t_next
        return Candidate(Trajectory(segs + list(self._tail(t_r))), t_r, self.reactive, t_r,
                         t_e if self.enter_by_s > 0.0 else None)


@dataclass(frozen=True, slots=True)
class Evade(_Task):
    """Reactive change: move away from a threat now, at up to ``speed_factor * v_max``.

    The escape velocity ``v`` satisfies ``v - threat_velocity_mps`` parallel to the escape
    direction (away from ``threat_center_m``, horizontal by default) with ``||v||`` at
    ``ESCAPE_SPEED_FRACTION`` of the cap; the plan accelerates to it, cruises ``cruise_s``
    and brakes to hover. ``speed_factor=None`` uses ``limits.reactive_speed_factor``.
    ``direction`` (a 3-D vector) replaces the direction away from the threat: the escape
    search along a wall, up or down (``PlanningT.escapes``); the threat's horizontal
    velocity is still matched.
    """

    start: FloatArray
    t0: float
    threat_center_m: FloatArray
    threat_velocity_mps: FloatArray
    speed_factor: float | None = None
    cruise_s: float = 2.0
    horizontal: bool = True
    direction: FloatArray | None = None
    # What every stretch's candidate shares, per limits (see _motion and _once): the search
    # builds ~3 candidates per escape, ~1,800 escapes per campaign run.
    _memo: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _init(self, threat_center_m=3, threat_velocity_mps=3)
        if self.direction is not None:
            d = _check_vec("direction", self.direction)
            if not float(np.linalg.norm(d)) > 1e-9:
                raise ValueError(f"direction must be a non-zero vector, got {self.direction!r}")
            object.__setattr__(self, "direction", d)
        if self.speed_factor is not None and not (
                math.isfinite(self.speed_factor) and self.speed_factor > 0.0):
            raise ValueError(f"speed_factor must be finite and > 0, got {self.speed_factor}")
        _check_time("cruise_s", self.cruise_s, positive=True)

    def escape_velocity(self, limits: Limits) -> FloatArray:
        """Target velocity [m/s, ENU] for these limits."""
        factor = limits.reactive_speed_factor if self.speed_factor is None else self.speed_factor
        if factor > limits.reactive_speed_factor:
            raise ValueError(f"speed_factor {factor} exceeds limits.reactive_speed_factor "
                             f"{limits.reactive_speed_factor}")
        speed = ESCAPE_SPEED_FRACTION * factor * limits.v_max_mps
        e = self.start[0] - self.threat_center_m
        vt = self.threat_velocity_mps.copy()
        if self.direction is not None:
            e = self.direction.copy()
            vt[2] = 0.0
        elif self.horizontal:
            e = e * [1.0, 1.0, 0.0]
            vt[2] = 0.0
        n = float(np.linalg.norm(e))
        if n < 1e-9:  # on top of the threat: leave perpendicular to its motion (or east)
            e = np.array([-vt[1], vt[0], 0.0])
            n = float(np.linalg.norm(e))
            e, n = (e, n) if n > 1e-9 else (np.array([1.0, 0.0, 0.0]), 1.0)
        e = e / n
        # ||vt + lam e|| = speed: lam = -e.vt + sqrt((e.vt)^2 - |vt|^2 + speed^2). No positive
        # root means the threat outruns us along e: then simply flee along e at full speed.
        ev = float(e @ vt)
        disc = ev * ev - float(vt @ vt) + speed * speed
        lam = -ev + math.sqrt(disc) if disc > 0.0 else 0.0
        return vt + lam * e if lam > 0.0 else speed * e

    def _motion(self, limits: Limits) -> tuple[FloatArray, float, float, float]:
        """``(v, a_ref, ||v||, ||v - v_0||)`` for ``limits``: none of it depends on the
        stretch, so it is computed once per task and limits (the same values every time)."""
        def compute() -> tuple[FloatArray, float, float, float]:
            v = self.escape_velocity(limits)
            v.setflags(write=False)
            return (v, _a_ref(limits), float(np.linalg.norm(v)),
                    float(np.linalg.norm(v - self.start[1])))

        return self._once(("motion", limits), compute)

    def candidate(self, stretch: float, limits: Limits, family: int = 0) -> Candidate:
        v, a, speed, dv = self._motion(limits)
        t1 = self.t0 + max(MIN_SEGMENT_S, PEAK_SPEED_RATIO * dv / a) * stretch
        p1 = self.start[0] + 0.5 * (self.start[1] + v) * (t1 - self.t0)
        t2 = t1 + self.cruise_s
        p2 = p1 + v * self.cruise_s
        t3 = t2 + max(MIN_SEGMENT_S, PEAK_SPEED_RATIO * speed / a) * stretch
        segs = [_segment(self.start, _rest(p1, v), self.t0, t1),
                _line_segment(p1, v, t1, t2),
                _segment(_rest(p2, v), _rest(p2 + 0.5 * v * (t3 - t2), np.zeros(3)), t2, t3)]
        return Candidate(Trajectory(segs), t3, True)


#: Evade aims at this fraction of the reactive cap: the hull of the acceleration segment
#: overshoots the end speed slightly, and a plan at exactly the cap would need long stretches.
ESCAPE_SPEED_FRACTION = 0.95


# -- the algorithm -----------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class PlanResult:
    """Outcome of :func:`plan`.

    Attributes
    ----------
    trajectory : Trajectory, CylindricalTrajectory or None
        The verified plan if ``feasible``, else ``None``: a candidate that failed its checks
        is never handed out where a plan is expected (an escape beyond the limits was once
        flown and logged as if verified).
    feasible : bool
    reason : str
        ``"ok"`` or why no candidate passed.
    iterations : int
        Candidates built and verified.
    t_rejoin : float or None
        KeepSeparation: time [s] from which the plan equals the desired trajectory.
    report : LimitReport or None
        Hull bounds of the accepted (or last) candidate's planned part.
    stretch : float or None
        Stretch of the accepted candidate (1 = the task's physical lower bound).
    last_candidate : Trajectory, CylindricalTrajectory or None
        If not ``feasible``: the last candidate tried (violating ``reason``), for diagnosis
        only; ``None`` if none could be built.
    """

    trajectory: Trajectory | CylindricalTrajectory | None
    feasible: bool
    reason: str
    iterations: int
    t_rejoin: float | None = None
    report: LimitReport | None = field(default=None, repr=False)
    stretch: float | None = None
    last_candidate: Trajectory | CylindricalTrajectory | None = field(default=None, repr=False)


def _verify(task: PlanningTask, cand: Candidate, limits: Limits):
    traj = cand.trajectory
    base = traj.phase_z if isinstance(traj, CylindricalTrajectory) else traj
    flat = base.start_flat_outputs() if base.t0 == task.t0 else base.flat_outputs(task.t0)
    mismatch = float(np.abs(flat - task.start_derivatives()).max())
    if mismatch > C4_TOL:
        return f"start derivatives differ by {mismatch:.3g} (not a C4 join)", None
    report = None
    if cand.planned_until > task.t0:
        check = (check_limits_cylindrical if isinstance(traj, CylindricalTrajectory)
                 else check_limits)
        report = check(traj, limits, task.t0, cand.planned_until, cand.reactive)
        if not report.ok:
            return report.reason, report
    return task.constraint(cand), report


def plan(task: PlanningTask, limits: Limits, *, growth: float = 1.25,
         max_iterations: int = 32, refine_steps: int = 3) -> PlanResult:
    """Turn any planning task into a verified trajectory (the one planning algorithm).

    0. If ``task.futile()`` says no candidate can pass, return infeasible at once.
    1. Try ``task.direct`` (e.g. keep following the desired trajectory).
    2. For each family in order: stretch ``x = 1`` (the task's first guess), then
       ``growth^-i`` down while candidates pass, or ``growth^i`` up until one passes (and,
       if none does, ``growth^-i`` down); each candidate is verified (C4 start, hull bounds
       of its planned part, the task constraint).
    3. Bisect (geometrically) between the failing and the passing stretch ``refine_steps``
       times, keeping only verified candidates: the result is within
       ``growth^(2^-refine_steps)`` of the shortest passing stretch of the family.

    Parameters
    ----------
    task : PlanningTask
    limits : Limits
    growth : float
        Ratio between successive stretches, > 1.
    max_iterations : int
        Candidates tried upwards before giving up (down: at most ``MAX_SHRINK_STEPS``).
    refine_steps : int
        Bisection steps after bracketing.

    Raises
    ------
    ValueError
        If ``limits`` is not a :class:`Limits`, ``growth <= 1`` or ``max_iterations < 1``.
    """
    if not isinstance(limits, Limits):
        raise ValueError(f"limits must be a Limits, got {type(limits).__name__}")
    if not (math.isfinite(growth) and growth > 1.0):
        raise ValueError(f"growth must be finite and > 1, got {growth}")
    if max_iterations < 1 or refine_steps < 0:
        raise ValueError("max_iterations must be >= 1 and refine_steps >= 0")
    count = [0]
    # Optional (the _Task default says None): a task written before it still plans.
    futile = getattr(task, "futile", None)
    why_not = futile() if futile is not None else None
    if why_not is not None:
        return PlanResult(None, False, f"infeasible before any candidate: {why_not}", 0)
    direct = task.direct(limits)
    if direct is not None:
        count[0] += 1
        why, rep = _verify(task, direct, limits)
        if why is None:
            return PlanResult(direct.trajectory, True, "ok", count[0], direct.t_rejoin, rep, 0.0)
    failures = []
    last = None
    for family in range(task.families()):
        found, last_f, reason, report = _search(task, limits, family, growth, max_iterations,
                                                refine_steps, count)
        if found is not None:
            (cand, rep), x = found
            return PlanResult(cand.trajectory, True, "ok", count[0], cand.t_rejoin, rep, x)
        last = last_f if last_f is not None else last
        failures.append(reason)
    return PlanResult(None, False,
                      f"infeasible after {count[0]} candidates: {'; '.join(failures)}", count[0],
                      None, last[1] if last else None,
                      last_candidate=last[0].trajectory if last else None)


def _search(task: PlanningTask, limits: Limits, family: int, growth: float,
            max_iterations: int, refine_steps: int, count: list[int]):
    """One family: bracket the shortest passing stretch, then bisect (see :func:`plan`).

    Returns ``(((candidate, report), stretch) or None, (last candidate, report) or None,
    reason, report)``.
    """
    last = None
    reason = "no candidate"

    past_range = [False]
    # An obstacle in the way is named in the reason even when the last candidates (shorter
    # stretches) failed on speed instead: the airspace is what longer stretches met.
    blocked: list[str] = []

    def attempt(x: float):
        # Infeasible (no candidate at this stretch, e.g. beyond the horizon) is a failed
        # attempt like any other: it must never escape plan(), whichever loop asked.
        nonlocal last, reason
        try:
            cand = task.candidate(x, limits, family)
        except Infeasible as exc:
            if not past_range[0]:
                reason = f"{exc}; last candidate: {reason}"
            past_range[0] = True
            return None
        count[0] += 1
        why, rep = _verify(task, cand, limits)
        if why is not None:
            last, reason = (cand, rep), why
            if why.startswith("airspace") and not blocked:
                blocked.append(why)
        return (cand, rep) if why is None else None

    def shrink(x_pass: float, start: int, best):
        """Walk down from a passing stretch until a candidate fails: (lo, hi, best)."""
        for i in range(start, start + MAX_SHRINK_STEPS):
            x = growth**-i
            ok = attempt(x)
            if ok is None:
                return x, x_pass, best
            x_pass, best = x, ok
        return None, x_pass, best

    lo = hi = best = None
    best = attempt(1.0)
    if best is not None:
        lo, hi, best = shrink(1.0, 1, best)
    elif not past_range[0]:
        lo = 1.0
        for i in range(1, max_iterations):
            x = growth**i
            best = attempt(x)
            if best is not None:
                hi = x
                break
            if past_range[0]:
                break  # longer stretches are past the task's range too
            lo = x
    if best is None:
        # Longer never helped (e.g. a start acceleration whose overshoot grows with T):
        # try shorter than the first guess.
        for i in range(1, MAX_SHRINK_STEPS + 1):
            x = growth**-i
            best = attempt(x)
            if best is not None:
                lo, hi, best = shrink(x, i + 1, best)
                break
    if best is None:
        if blocked and blocked[0] not in reason:
            reason = f"{reason}; earlier: {blocked[0]}"
        return None, last, reason, last[1] if last else None
    if lo is not None:
        for _ in range(refine_steps):
            mid = math.sqrt(lo * hi)
            ok = attempt(mid)
            if ok is None:
                lo = mid
            else:
                hi, best = mid, ok
    return (best, hi), last, "ok", best[1]


#: Stretches tried below the first guess; 0.8^6 = 0.26 covers guesses up to ~4x too long.
MAX_SHRINK_STEPS = 6
