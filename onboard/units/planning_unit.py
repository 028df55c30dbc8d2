"""The planning unit T as the control units use it: desired trajectories from timed
waypoints, and :class:`PlanningT` / :class:`CircularStandOnPlanner` over
``onboard.planning.planner``.

The planning algorithm itself is :func:`onboard.planning.planner.plan`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.planning.airspace import clear_turns, free_distance_m, points_clear

# ------------------------------------------------------------------- planning unit T


def timed_trajectory(times_s: Sequence[float], points_m: np.ndarray, limits: Any,
                     flown_s: tuple[float, float] | None = None) -> Any:
    """Desired trajectory through timed waypoints: degree-9 segments at rest in a, j, s (1.12).

    Via velocities are Catmull-Rom (``(p_{i+1} - p_{i-1}) / (t_{i+1} - t_{i-1})``), the end
    velocities one-sided chords (zero where the path starts or ends with a hold, i.e. a
    repeated point); the limits are verified by ``onboard.planning.limits.check_limits``.
    ``flown_s = (t_a, t_b)``: the path is flown only then (a stand-on path replaced by its
    next change at ``t_b``), so ``limits.airspace`` is checked on that window alone.

    Raises
    ------
    ValueError
        If a segment violates ``limits`` (the message names the segment and the reason).
    """
    from onboard.planning.limits import check_limits
    from onboard.trajectories.segments import rest_segment
    from onboard.trajectories.trajectory import Trajectory

    t = np.asarray(times_s, dtype=float)
    p = np.asarray(points_m, dtype=float)
    vel = np.zeros_like(p)
    vel[1:-1] = (p[2:] - p[:-2]) / (t[2:] - t[:-2])[:, None]
    vel[0] = (p[1] - p[0]) / (t[1] - t[0])
    vel[-1] = (p[-1] - p[-2]) / (t[-1] - t[-2])
    # A waypoint repeated (a hold) must be passed at rest, or the path overshoots it.
    rows = p.tolist()
    for i in range(1, len(p) - 1):
        if _allclose(rows[i], rows[i - 1]) or _allclose(rows[i], rows[i + 1]):
            vel[i] = 0.0
    segs = [rest_segment(p[i], vel[i], p[i + 1], vel[i + 1], t[i], t[i + 1])
            for i in range(len(t) - 1)]
    traj = Trajectory(segs)
    if flown_s is None or limits.airspace is None:
        rep = check_limits(traj, limits)
    else:
        rep = check_limits(traj, dataclasses.replace(limits, airspace=None))
        rep = check_limits(traj, limits, *flown_s) if rep.ok else rep
    if not rep.ok:
        raise ValueError(f"waypoints {t[0]}..{t[-1]} s: desired trajectory violates the limits "
                         f"({rep.reason})")
    return traj


def _allclose(a: list[float], b: list[float]) -> bool:
    """``np.allclose(a, b)`` (its default tolerances, its arithmetic) for two points as
    lists: the band projection's paths have dozens of waypoints, and numpy's call costs
    ~50 us where this costs 1."""
    if not all(map(math.isfinite, a + b)):
        return bool(np.allclose(a, b))
    return all(abs(x - y) <= 1e-8 + 1e-5 * abs(y) for x, y in zip(a, b, strict=True))


#: Sampling step [s] of the band projection of ``w_G,d`` (:meth:`PlanningT.band_shadow`).
SHADOW_STEP_S = 1.0
#: Sampling step [s] of the band projection tried when the one at ``SHADOW_STEP_S`` breaks
#: the limits: smoother (it cuts the stand-on's corners more; the plan that follows it is
#: verified against the band and ``P_S`` as any other).
SHADOW_COARSE_STEP_S = 2.0
#: Share of the band width kept off the lower edge by the band projection, as
#: KeepSeparation's own ``band_margin``: nearer the lower edge the plan sits where ``P_S``
#: (which dead-reckons the stand-on and knows nothing of ``w_S``) soon reaches, and requests
#: and a reactive change follow (0.15 did so in the acceptance mission).
SHADOW_MARGIN = 0.3
#: Room [m] beyond the airspace's clearance kept by the band projection's samples: the
#: path through them may bulge between samples (and the planned via points follow it).
SHADOW_AIRSPACE_MARGIN_M = 0.3
#: Fastest turn [deg/s] of the band projection's direction around the stand-on where the
#: airspace turns it: 8 deg/s moves it ~0.5 m/s sideways at a 4-m distance, within the cap
#: on top of the stand-on's own speed (corridor: 15 deg/s still reached 2.7 m/s, an unlimited
#: turn 3.3 m/s, against the nominal 2.1).
SHADOW_TURN_STEP_DEG = 8.0
#: Fastest change [m/s] of the turned projection's distance from the stand-on, from the
#: give-way's own distance at the start to the band projection's.
SHADOW_STRETCH_MPS = 0.5
#: Band margins of the turned projection, tried in turn: along a wall the band's inner part
#: may not fit beside the stand-on (corridor: 0.3 of the band, 3.7 m, needed 3 m ahead of it
#: and broke the speed cap on the way; 0.05 fits).
SHADOW_TURN_MARGINS = (SHADOW_MARGIN, 0.05)


#: Horizontal turns [deg] from the direction away from the threat that the escape search
#: tries, nearest first (along a wall at 90 deg); never towards the threat (180 deg).
ESCAPE_TURNS_DEG = (45.0, -45.0, 90.0, -90.0, 135.0, -135.0)
#: Room an escape needs, relative to its first-guess acceleration and braking distance: the
#: planner may stretch both (x1.25 steps), so some room beyond the first guess is kept.
ESCAPE_ROOM_FACTOR = 1.5
#: Slowest escape tried [share of the nominal cap]: slower ones barely move off the threat.
ESCAPE_MIN_FACTOR = 0.3
#: Stretches an escape of the search tries upwards (1.25^5 = 3x its first guess): one fitted
#: to the free distance that needs more does not fit it, and a failing plan costs them all.
ESCAPE_SEARCH_ITERATIONS = 6
#: Escapes of the search planned per schedule (over all its switch times): bounds the cost
#: of a cornered give-way's schedule to about that many plans beyond the open-space one.
ESCAPE_SEARCH_BUDGET = 24


def _projection(t0: float, desired: Any, other: Any, horizon_s: float, step_s: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``desired`` seen from ``other`` at ``step_s`` on ``[t0, t0 + horizon_s]``: the times
    (with one more, for the hold at the end), ``other``'s positions, the distances and the
    unit directions (where ``desired`` meets ``other``, the previous direction)."""
    n = max(int(math.ceil(horizon_s / step_s)), 1)
    times = t0 + np.linspace(0.0, horizon_s, n + 1)
    o = np.asarray(other.eval(times), dtype=float)
    rel = np.asarray(desired.eval(times), dtype=float) - o
    dist = np.linalg.norm(rel, axis=1)
    unit = np.empty_like(rel)
    last = np.array([0.0, 1.0, 0.0])
    for i in range(len(times)):
        if dist[i] > 1e-6:
            last = rel[i] / dist[i]
        unit[i] = last
    # Repeat the last point: the shadow ends at rest and holds there.
    return np.append(times, times[-1] + step_s), o, dist, unit


@dataclass(frozen=True, slots=True)
class PlanningT:
    """The planning unit T over ``onboard.planning.planner`` (tasks + the one planning algorithm).

    Implements the :mod:`onboard.units.interfaces` protocols :class:`GiveWayPlanner` and
    :class:`StandOnPlanner`; every result starts from the current plan's full state at ``t0``
    (C4 join); the slower changes keep the plan's past (``splice``), the escape starts at
    ``t0``.

    Attributes
    ----------
    limits : onboard.planning.limits.Limits
        Speed (nominal and reactive), tilt and thrust limits of this agent.
    evade_cruise_s : float
        Cruise time of a reactive escape [s]: long enough to cover the verification horizon.
    join_min_s : float
        Shortest join onto a new desired trajectory [s] (stand-on).
    """

    limits: Any
    evade_cruise_s: float = 10.0
    join_min_s: float = 1.5

    def evade(self, t0: float, traj: Any, threat_center_m: np.ndarray,
              threat_velocity_mps: np.ndarray) -> Any:
        """The preferred flyable escape (the first of :meth:`escapes`), or ``None``."""
        return next(self.escapes(t0, traj, threat_center_m, threat_velocity_mps), None)

    def escapes(self, t0: float, traj: Any, threat_center_m: np.ndarray,
                threat_velocity_mps: np.ndarray, budget: list[int] | None = None
                ) -> Iterator[Any]:
        """Flyable escapes from ``traj``'s state at ``t0``, best first (lazily planned).

        First straight away from the threat for ``evade_cruise_s``. Where the airspace has
        obstacles, or blocks that escape, the directions of :meth:`escape_directions`
        follow (along a wall, up, down), each cruising only as long as the free distance
        along it allows (:func:`onboard.planning.airspace.free_distance_m`), slower where
        even a stop at full speed does not fit. Each is verified by the planner, the
        airspace included; the caller verifies them against ``P_S`` in this order and
        takes the first that passes. ``budget`` (a one-element list the caller shares
        between the switch times of one schedule) caps the other directions planned: a
        cornered give-way would otherwise plan nine escapes at every switch time tried.
        """
        primary = self._escape(t0, traj, threat_center_m, threat_velocity_mps, None,
                               self.evade_cruise_s, None)
        if primary is not None:
            yield primary
        space = self.limits.airspace
        if space is None:
            return
        start = np.asarray(traj.eval(t0), dtype=float)
        dirs = self.escape_directions(start, threat_center_m)
        full = (self.evade_cruise_s, self.limits.reactive_speed_factor)
        if not space.obstacles and self._fit(free_distance_m(space, start, dirs[0])) == full:
            return  # open space: the escape of the thesis alone, whether or not it was found
        for e in dirs[int(primary is not None):]:
            if e[2] != 0.0 and getattr(self.limits, "planar", None) is not None:
                continue  # a ground robot has no up or down
            fit = self._fit(free_distance_m(space, start, e))
            if fit is None:
                continue
            if budget is not None:
                if budget[0] <= 0:
                    return
                budget[0] -= 1
            cand = self._escape(t0, traj, threat_center_m, threat_velocity_mps, e, *fit,
                                max_iterations=ESCAPE_SEARCH_ITERATIONS)
            if cand is not None:
                yield cand

    def escape_directions(self, p_m: np.ndarray, threat_center_m: np.ndarray
                          ) -> list[np.ndarray]:
        """Unit escape directions, preferred first: horizontally away from the threat (east
        when on top of it), turned by ``ESCAPE_TURNS_DEG``, then straight up and down."""
        e = (np.asarray(p_m, dtype=float) - np.asarray(threat_center_m, dtype=float))[:2]
        n = float(np.linalg.norm(e))
        e = e / n if n > 1e-9 else np.array([1.0, 0.0])
        out = []
        for turn in (0.0,) + ESCAPE_TURNS_DEG:
            c, s = math.cos(math.radians(turn)), math.sin(math.radians(turn))
            out.append(np.array([c * e[0] - s * e[1], s * e[0] + c * e[1], 0.0]))
        return out + [np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0])]

    def _stop_distance_m(self, factor: float) -> float:
        """Room [m] an escape at ``factor`` of the speed cap needs without cruising: its
        acceleration and braking at the planner's first-guess durations, times
        ``ESCAPE_ROOM_FACTOR`` for the stretches the search may take."""
        from onboard.planning.planner import ESCAPE_SPEED_FRACTION, PEAK_SPEED_RATIO, _a_ref

        speed = ESCAPE_SPEED_FRACTION * factor * self.limits.v_max_mps
        return ESCAPE_ROOM_FACTOR * PEAK_SPEED_RATIO * speed * speed / _a_ref(self.limits)

    def _fit(self, free_m: float) -> tuple[float, float] | None:
        """``(cruise_s, speed_factor)`` of an escape that fits ``free_m`` metres, or ``None``."""
        from onboard.planning.planner import ESCAPE_SPEED_FRACTION, MIN_SEGMENT_S

        factor = self.limits.reactive_speed_factor
        stop = self._stop_distance_m(factor)
        if free_m >= stop:
            speed = ESCAPE_SPEED_FRACTION * factor * self.limits.v_max_mps
            return min(self.evade_cruise_s, max((free_m - stop) / speed, MIN_SEGMENT_S)), factor
        slow = factor * math.sqrt(free_m / stop)  # the stop distance grows as speed^2
        return (MIN_SEGMENT_S, slow) if slow >= ESCAPE_MIN_FACTOR else None

    def escape_room(self, t0: float, traj: Any, threat_center_m: np.ndarray) -> float:
        """Share of the horizontal :meth:`escape_directions` with room for a full-speed
        escape (1 without an airspace): the event generator requests earlier the less room
        is left. Up and down are extras, not counted: near the floor "down" is always
        closed, and open space must count as open."""
        space = self.limits.airspace
        if space is None:
            return 1.0
        start = np.asarray(traj.eval(t0), dtype=float)
        dirs = self.escape_directions(start, threat_center_m)[:-2]
        stop = self._stop_distance_m(self.limits.reactive_speed_factor)
        return sum(free_distance_m(space, start, e) >= stop for e in dirs) / len(dirs)

    def _escape(self, t0: float, traj: Any, threat_center_m: np.ndarray,
                threat_velocity_mps: np.ndarray, direction: np.ndarray | None,
                cruise_s: float, speed_factor: float | None, max_iterations: int = 32) -> Any:
        from onboard.planning.planner import Evade, plan

        task = Evade(traj.flat_outputs(t0), t0, threat_center_m, threat_velocity_mps,
                     speed_factor=speed_factor, cruise_s=cruise_s, direction=direction)
        # No refinement: the shortest escape matters less than planning it in time, and the
        # escape is verified against P_S anyway. Not spliced: it is only followed from t0 on
        # (the event generator switches to it at t0), and a splice costs a Trajectory build.
        res = plan(task, self.limits, refine_steps=0, max_iterations=max_iterations)
        # Only a flyable escape is a contingency: one beyond the limits (thrust tilts of
        # 58-72 deg against 30 were flown, issue 12), or into an obstacle, cannot be flown,
        # so no guarantee rests on it. ``None`` makes the event generator look further.
        return res.trajectory if res.feasible else None

    def keep_separation(self, t0: float, traj: Any, desired: Any, other: Any, s_lo_m: float,
                        s_hi_m: float, horizon_s: float, *, enter_by_s: float = 0.0,
                        reactive: bool = False) -> Any:
        """A plan that keeps ``[s_lo_m, s_hi_m]`` from ``other`` (``KeepSeparation``) and
        rejoins ``desired``, else follows its band projection; ``None`` if neither verifies.
        ``enter_by_s`` and ``reactive`` as in ``KeepSeparation`` (a return from an escape)."""
        from onboard.planning.planner import KeepSeparation, plan

        if not s_lo_m < s_hi_m:
            return None
        enter_by_s = min(enter_by_s, horizon_s)
        task = KeepSeparation(traj.flat_outputs(t0), t0, desired, other, s_lo_m, s_hi_m,
                              horizon_s, enter_by_s=enter_by_s, reactive=reactive)
        res = plan(task, self.limits)
        if res.feasible:
            return traj.splice(res.trajectory)
        # No rejoin with w_G,d inside the horizon: w_G,d itself conflicts with w_S up to the
        # horizon's end (the stand-on takes the give-way's path or destination). Keep the
        # band by following w_G,d's projection into it instead, the closest path to w_G,d
        # the band allows; the return to w_G,d itself follows once data shows it is clear.
        shadow = self.band_shadow(t0, desired, other, s_lo_m, s_hi_m, horizon_s,
                                  np.asarray(traj.eval(t0), dtype=float))
        if shadow is None:
            return None
        res = plan(KeepSeparation(traj.flat_outputs(t0), t0, shadow, other, s_lo_m, s_hi_m,
                                  horizon_s, enter_by_s=enter_by_s, reactive=reactive),
                   self.limits)
        return traj.splice(res.trajectory) if res.feasible else None

    def band_shadow(self, t0: float, desired: Any, other: Any, s_lo_m: float, s_hi_m: float,
                    horizon_s: float, from_m: np.ndarray | None = None) -> Any:
        """``desired`` projected into the band around ``other`` on ``[t0, t0 + horizon_s]``.

        Radial projection of ``desired(t)`` onto ``[s_lo + m, s_hi - m]`` around
        ``other(t)`` at ``SHADOW_STEP_S`` (margins as ``shadow_distance_m`` with
        ``SHADOW_MARGIN``: the interpolation between samples may cut corners), ending at
        rest: a timed path through those points (:func:`timed_trajectory`). A point the
        airspace does not leave clear (the band's side where a wall is), where that path
        breaks the limits, turns about the
        vertical through ``other(t)`` until it is (:func:`clear_turns`): the give-way keeps
        its distance ahead of or behind the stand-on, along the wall, turning from the
        direction of ``from_m`` (the give-way's position at ``t0``: the plan's via points
        start there). ``None`` if it breaks the limits.
        """
        from onboard.planning.planner import shadow_distance_m

        times, o, dist, unit = _projection(t0, desired, other, horizon_s, SHADOW_STEP_S)
        space = self.limits.airspace
        rel = shadow_distance_m(dist, s_lo_m, s_hi_m, SHADOW_MARGIN)[:, None] * unit
        plain = self._timed(times, o + rel)
        if plain is not None:
            return plain
        if space is None or points_clear(space, o + rel).all():
            # Within the limits only between the samples' bulges (the rest-in-a segments
            # through them overshoot the speed a little, and by how much depends on where
            # the samples fall: acceptance, data at 6.048 s: 2.131 m/s against 2.1, at
            # 6.008 s within): the coarser sampling, smoother, before giving up. Without
            # it a data time 40 ms off left the give-way without a proactive plan and in
            # a chase of its t_k into an escape (bench CI, and the lockstep with a 0.05-s
            # compute delay).
            times, o, dist, unit = _projection(t0, desired, other, horizon_s,
                                               SHADOW_COARSE_STEP_S)
            pts = o + shadow_distance_m(dist, s_lo_m, s_hi_m, SHADOW_MARGIN)[:, None] * unit
            clear = space is None or points_clear(space, pts).all()
            return self._timed(times, pts) if clear else None
        for margin in SHADOW_TURN_MARGINS:
            rel = shadow_distance_m(dist, s_lo_m, s_hi_m, margin)[:, None] * unit
            pts = clear_turns(space, o, rel, SHADOW_AIRSPACE_MARGIN_M,
                              SHADOW_TURN_STEP_DEG * SHADOW_STEP_S, from_m,
                              SHADOW_STRETCH_MPS * SHADOW_STEP_S)
            shadow = None if pts is None else self._timed(times, pts)
            if shadow is not None:
                return shadow
        return None

    def _timed(self, times: np.ndarray, pts: np.ndarray) -> Any:
        """The shadow through ``pts`` at ``times[:-1]``, held at rest until ``times[-1]``."""
        try:
            return timed_trajectory(times, np.vstack([pts, pts[-1]]), self.limits)
        except ValueError:
            return None

    def brake(self, t0: float, traj: Any) -> Any:
        """Brake to hover from ``traj``'s state at ``t0`` (``BrakeToHover``), or ``None``."""
        from onboard.planning.planner import BrakeToHover, plan

        if float(np.linalg.norm(traj.eval(t0, 1))) < 0.05:
            return None  # already at rest
        res = plan(BrakeToHover(traj.flat_outputs(t0), t0), self.limits)
        return traj.splice(res.trajectory) if res.feasible else None

    def rejoin(self, t0: float, traj: Any, desired: Any, reactive: bool = False) -> Any:
        """Join ``desired`` at its first breakpoint at least ``join_min_s`` ahead that keeps
        the limits (the reactive speed cap if ``reactive``: a give-way coming back from an
        escape); if none does from the current state (large jerk or snap make long joins
        swing out), brake to hover first (``BrakeToHover``) and join from rest. ``None`` if
        neither works."""
        from onboard.planning.planner import BrakeToHover, plan

        new = self._join(t0, traj, desired, reactive)
        if new is not None:
            return new
        res = plan(BrakeToHover(traj.flat_outputs(t0), t0), self.limits)
        if not res.feasible:
            return None
        braked = traj.splice(res.trajectory)
        return self._join(res.trajectory.t1, braked, desired, reactive)

    def _join(self, t0: float, traj: Any, desired: Any, reactive: bool) -> Any:
        from onboard.planning.limits import check_limits
        from onboard.trajectories.segments import segment_from_derivatives
        from onboard.trajectories.trajectory import Trajectory

        start = traj.flat_outputs(t0)
        cands = [b for b in desired.breakpoints if b >= t0 + self.join_min_s]
        if not cands or cands[-1] < desired.t1:
            cands.append(max(desired.t1, t0 + self.join_min_s))
        for tj in cands:
            seg = segment_from_derivatives(start, desired.flat_outputs(tj), t0, tj)
            tail = desired.pieces(tj)[1] if desired.t0 < tj < desired.t1 else ()
            new = Trajectory((seg,) + tuple(tail))
            if check_limits(new, self.limits, t0, tj, reactive).ok:
                return traj.splice(new)
        return None


@dataclass(frozen=True, slots=True)
class CircularStandOnPlanner:
    """Stand-on planner on a circle: a change is ``("speed", v_mps)`` or ``("z", z_m)``."""

    limits: Any
    omega_min_radps: float
    omega_max_radps: float
    hold_s: float = 600.0

    def rejoin(self, t0: float, traj: Any, change: tuple[str, float]) -> Any:
        from onboard.planning.planner import CircularSpeedChange, HeightChange, plan

        start = traj.phase_z.flat_outputs(t0)
        kind, value = change
        d = 1.0 if start[1, 0] >= 0 else -1.0
        if kind == "speed":
            w = min(max(d * value / traj.radius_m, self.omega_min_radps), self.omega_max_radps)
            task = CircularSpeedChange(start, t0, w, traj.radius_m, traj.center_m,
                                       self.omega_min_radps, self.omega_max_radps, self.hold_s)
        else:
            task = HeightChange(start, t0, value, traj.radius_m, traj.center_m, self.hold_s)
        res = plan(task, self.limits)
        return res.trajectory if res.feasible else None
