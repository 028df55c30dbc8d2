"""Static obstacles and the flight volume, and the hull checks that keep plans clear of them.

A Bézier piece lies in the convex hull of its control points, so it keeps a clearance ``c``
from an obstacle if the control points all lie in one convex set at distance ``>= c`` from
it: for a box a half-space beyond one face (``x <= x_min - c``, ...), for a vertical
cylinder a half-space above or below it, or a vertical half-space ``n . (p - centre) >=
r + c`` with ``n`` towards the piece's mean point. Inside the volume shrunk by ``c`` is a
box containment, exact for the hull. Pieces that fail are halved (de Casteljau) up to
``HULL_DEPTH`` times: the hull then shrinks onto the curve, so a curve that truly keeps the
clearance with some room passes, and one that does not is reported with the first obstacle
(or volume face) it may come nearer than ``c`` to.

Pure: the scenario loader builds an :class:`Airspace`, :class:`onboard.planning.limits.Limits`
carries it into every planning check.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from onboard.trajectories.bezier import FloatArray, subdivide_points

__all__ = [
    "HULL_DEPTH",
    "Airspace",
    "Box",
    "Cylinder",
    "airspace_from_record",
    "airspace_record",
    "airspace_violation",
    "clear_turns",
    "free_distance_m",
    "obstacle_distance_m",
    "points_clear",
    "violation_counts",
    "volume_distance_m",
]

#: Halvings of a failing piece before a clearance is declared violated: 2^6 = 64 pieces
#: per segment bring a degree-9 hull within a few centimetres of a 2-s, 5-m segment.
HULL_DEPTH = 6


@dataclass(frozen=True, slots=True)
class Box:
    """An axis-aligned box obstacle ``[min_m, max_m]`` [m, ENU] (tuples keep it hashable)."""

    min_m: tuple[float, float, float]
    max_m: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Cylinder:
    """A vertical cylinder obstacle: ``centre_m`` (x, y), ``radius_m``, ``z_min_m..z_max_m``."""

    center_m: tuple[float, float]
    radius_m: float
    z_min_m: float
    z_max_m: float


@dataclass(frozen=True, slots=True)
class Airspace:
    """Where an agent may fly: inside the volume, ``clearance_m`` from its faces and from
    every obstacle [m].

    Attributes
    ----------
    volume_min_m, volume_max_m : tuple of 3 floats
        The flight volume (a box, ENU [m]).
    obstacles : tuple of Box or Cylinder
    clearance_m : float
        Least distance of every planned trajectory to every obstacle and face [m]; it
        covers the tracking error, so the flown position stays clear too.
    """

    volume_min_m: tuple[float, float, float]
    volume_max_m: tuple[float, float, float]
    obstacles: tuple[Box | Cylinder, ...] = ()
    clearance_m: float = 0.5

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.volume_min_m, float), np.asarray(self.volume_max_m, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi - lo > 2 * self.clearance_m):
            raise ValueError(f"Airspace needs a volume wider than twice the clearance "
                             f"{self.clearance_m} m on every axis, got {self.volume_min_m}.."
                             f"{self.volume_max_m}")
        if not (math.isfinite(self.clearance_m) and self.clearance_m >= 0.0):
            raise ValueError(f"Airspace.clearance_m must be >= 0, got {self.clearance_m}")


# ------------------------------------------------------------------ point distances


def obstacle_distance_m(obs: Box | Cylinder, points_m: FloatArray) -> FloatArray:
    """Euclidean distance of each point (shape (N, 3)) to ``obs`` [m]; < 0 inside it (the
    depth to its nearest face)."""
    p = np.asarray(points_m, dtype=float).reshape(-1, 3)
    if isinstance(obs, Box):
        q = np.maximum(np.asarray(obs.min_m) - p, p - np.asarray(obs.max_m))
    else:
        r = np.linalg.norm(p[:, :2] - np.asarray(obs.center_m), axis=1) - obs.radius_m
        z = np.maximum(obs.z_min_m - p[:, 2], p[:, 2] - obs.z_max_m)
        q = np.stack([r, z], axis=1)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return np.where(q.max(axis=1) > 0.0, outside, q.max(axis=1))


def volume_distance_m(space: Airspace, points_m: FloatArray) -> FloatArray:
    """Distance of each point to the nearest volume face [m]; < 0 outside the volume."""
    p = np.asarray(points_m, dtype=float).reshape(-1, 3)
    return np.minimum(p - np.asarray(space.volume_min_m),
                      np.asarray(space.volume_max_m) - p).min(axis=1)


# ------------------------------------------------------------------ hull checks


@functools.lru_cache(maxsize=64)
def _arrays(space: Airspace) -> tuple[FloatArray, ...]:
    """The airspace as arrays (built once per airspace): volume shrunk by the clearance,
    boxes and cylinders grown by it."""
    c = space.clearance_m
    boxes = [o for o in space.obstacles if isinstance(o, Box)]
    cyls = [o for o in space.obstacles if isinstance(o, Cylinder)]
    b_lo = np.array([o.min_m for o in boxes], dtype=float).reshape(-1, 3) - c
    b_hi = np.array([o.max_m for o in boxes], dtype=float).reshape(-1, 3) + c
    cyl = np.array([(*o.center_m, o.radius_m + c, o.z_min_m - c, o.z_max_m + c)
                    for o in cyls], dtype=float).reshape(-1, 5)
    return (np.asarray(space.volume_min_m) + c, np.asarray(space.volume_max_m) - c,
            b_lo, b_hi, cyl)


def _clear(space: Airspace, pts: FloatArray) -> np.ndarray:
    """Per piece (``pts`` shape (P, K, 3)): its control points lie inside the shrunk volume
    and, for every obstacle, in one half-space at least the clearance away from it (so the
    curve piece does too)."""
    v_lo, v_hi, b_lo, b_hi, cyl = _arrays(space)
    lo, hi = pts.min(axis=1), pts.max(axis=1)
    ok = np.all(lo >= v_lo, axis=1) & np.all(hi <= v_hi, axis=1)
    if len(b_lo):
        ok &= np.all(np.any(hi[:, None, :] <= b_lo, axis=2)
                     | np.any(lo[:, None, :] >= b_hi, axis=2), axis=1)
    for cx, cy, r, z_lo, z_hi in cyl:
        sep = (hi[:, 2] <= z_lo) | (lo[:, 2] >= z_hi)
        rel = pts[:, :, :2] - (cx, cy)
        n = rel.mean(axis=1)
        n /= np.maximum(np.linalg.norm(n, axis=1), 1e-12)[:, None]
        ok &= sep | (np.einsum("pkj,pj->pk", rel, n).min(axis=1) >= r)
    return ok


def _describe(space: Airspace, p_m: FloatArray) -> str:
    """The nearest reason a point is not clear (volume face or obstacle)."""
    c = space.clearance_m
    if float(volume_distance_m(space, p_m)[0]) < c:
        return f"airspace: may come within {c} m of the flight volume's faces"
    d = [float(obstacle_distance_m(o, p_m)[0]) for o in space.obstacles]
    i = int(np.argmin(d))
    o = space.obstacles[i]
    what = (f"box {list(o.min_m)}..{list(o.max_m)}" if isinstance(o, Box)
            else f"cylinder at {list(o.center_m)} r={o.radius_m}")
    return f"airspace: may come within {c} m of obstacle {i} ({what})"


def _point_clear(space: Airspace, p_m: FloatArray, extra_m: float = 0.0) -> np.ndarray:
    """Exact test of points (N, 3) on the curve: at least the clearance (plus ``extra_m``)
    from everything."""
    c = space.clearance_m + extra_m
    ok = volume_distance_m(space, p_m) >= c
    for o in space.obstacles:
        ok &= obstacle_distance_m(o, p_m) >= c
    return ok


def points_clear(space: Airspace, p_m: FloatArray, extra_m: float = 0.0) -> np.ndarray:
    """Per point (N, 3): at least the clearance plus ``extra_m`` from every obstacle and
    volume face."""
    return _point_clear(space, np.asarray(p_m, dtype=float).reshape(-1, 3), extra_m)


def airspace_violation(space: Airspace, pieces: FloatArray) -> str | None:
    """``None`` if every curve piece (position control points, shape (P, K, 3)) keeps the
    airspace's clearance from every obstacle and stays inside its volume, else the reason.

    A piece's end points lie on the curve: one that is not clear is a true violation and
    ends the check at once (most failing candidates, e.g. an escape into a wall).
    """
    pts = np.asarray(pieces, dtype=float)
    if pts.shape[0] == 0:
        return None
    ends = np.concatenate([pts[:, 0], pts[-1:, -1]])
    bad_end = ~_point_clear(space, ends)
    if bad_end.any():
        return _describe(space, ends[np.argmax(bad_end)][None])
    for depth in range(HULL_DEPTH + 1):
        ok = _clear(space, pts)
        if ok.all():
            return None
        if depth == HULL_DEPTH:
            break
        pts = subdivide_points(pts[~ok], 2).reshape(-1, pts.shape[1], 3)
        mids = pts[1::2, 0]  # the halving points, on the curve
        bad_mid = ~_point_clear(space, mids)
        if bad_mid.any():
            return _describe(space, mids[np.argmax(bad_mid)][None])
    bad = pts[~ok][0]
    return _describe(space, bad.mean(axis=0)[None]) + " (hull bound)"


#: Turns [deg] about the vertical and elevations [deg] that :func:`clear_turns` tries.
TURNS_DEG = np.arange(0.0, 180.1, 5.0)
ELEVATIONS_DEG = np.arange(-60.0, 60.1, 10.0)


def clear_turns(space: Airspace, centres_m: FloatArray, rel_m: FloatArray, margin_m: float,
                max_step_deg: float = 180.0, from_m: FloatArray | None = None,
                max_stretch_m: float = math.inf) -> FloatArray | None:
    """``centres_m + rel_m`` (both (N, 3), a path's samples in time order), each offset
    turned (its length kept) by the least angle that puts the point ``clearance +
    margin_m`` clear of the airspace, or ``None`` if some cannot be.

    The turns tried are about the vertical (``TURNS_DEG``) with the elevation also moved
    (``ELEVATIONS_DEG``); one sense of turn about the vertical serves all points (the one
    with the least total turn), so that points of a path do not alternate from one side of
    a wall to the other, and a point's direction differs from the previous one's by at
    most ``max_step_deg`` where a clear one that near exists (it comes back from a turn
    gradually, too); ``from_m``, where the path starts (clear), replaces the first point,
    and the lengths move from its distance towards the offsets' by at most
    ``max_stretch_m`` per point. A band projection (distances from ``centres_m`` kept)
    that would lie in a wall or above the ceiling goes along the wall instead.
    """
    c = np.asarray(centres_m, dtype=float).reshape(-1, 3)
    rel = np.asarray(rel_m, dtype=float).reshape(-1, 3)
    r = np.maximum(np.linalg.norm(rel, axis=1), 1e-12)
    u0 = rel / r[:, None]
    if from_m is not None:
        r_prev = float(np.linalg.norm(np.asarray(from_m, dtype=float) - c[0]))
        for i in range(1, len(r)):
            r_prev = r[i] = r_prev + min(max(r[i] - r_prev, -max_stretch_m), max_stretch_m)
        rel = u0 * r[:, None]
    elif _point_clear(space, c + rel, margin_m).all():
        return c + rel
    turns = np.radians(TURNS_DEG)
    turn, elev = (g.ravel() for g in np.meshgrid(turns, np.radians(ELEVATIONS_DEG)))
    step = math.radians(max_step_deg)
    best, best_cost = None, math.inf
    for sense in (1.0, -1.0):
        out, cost, prev, first = (c + rel).copy(), 0.0, None, 0
        if from_m is not None:
            out[0] = np.asarray(from_m, dtype=float)
            prev, first = (out[0] - c[0]) / max(float(np.linalg.norm(out[0] - c[0])), 1e-12), 1
        for i in range(first, len(c)):
            az0 = math.atan2(rel[i, 1], rel[i, 0])
            el0 = math.asin(min(max(rel[i, 2] / r[i], -1.0), 1.0))
            # The offset itself, turns at its own elevation, then every elevation.
            az = az0 + sense * np.concatenate([turns, turn])
            el = np.concatenate([np.full(len(turns), el0), elev])
            u = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
            ok = _point_clear(space, c[i] + r[i] * u, margin_m)
            if not ok.any():
                cost = math.inf
                break
            ang = np.arccos(np.clip(u @ u0[i], -1.0, 1.0))
            if prev is not None:
                moved = np.arccos(np.clip(u @ prev, -1.0, 1.0))
                near = ok & (moved <= step)
                ok, ang = (near, ang) if near.any() else (ok, moved)
            j = int(np.argmin(np.where(ok, ang, np.inf)))
            out[i], prev = c[i] + r[i] * u[j], u[j]
            cost += float(np.arccos(np.clip(u[j] @ u0[i], -1.0, 1.0)))
        if cost < best_cost:
            best, best_cost = out, cost
    return best


# ------------------------------------------------------------------ ray casts


def _slab(p: FloatArray, e: FloatArray, lo: FloatArray, hi: FloatArray) -> tuple[float, float]:
    """Entry and exit parameters of the ray ``p + s e`` through the box ``[lo, hi]``."""
    s0, s1 = -math.inf, math.inf
    for a in range(3):
        if abs(e[a]) < 1e-12:
            if not lo[a] <= p[a] <= hi[a]:
                return math.inf, -math.inf
            continue
        u, v = (lo[a] - p[a]) / e[a], (hi[a] - p[a]) / e[a]
        s0, s1 = max(s0, min(u, v)), min(s1, max(u, v))
    return s0, s1


def _cylinder_hit(p: FloatArray, e: FloatArray, obs: Cylinder, c: float) -> tuple[float, float]:
    z0, z1 = _slab(p, e, np.array([-math.inf, -math.inf, obs.z_min_m - c]),
                   np.array([math.inf, math.inf, obs.z_max_m + c]))
    d, exy = p[:2] - np.asarray(obs.center_m), e[:2]
    a, b, r = float(exy @ exy), float(d @ exy), obs.radius_m + c
    k = float(d @ d) - r * r
    if a < 1e-12:
        r0, r1 = (-math.inf, math.inf) if k <= 0.0 else (math.inf, -math.inf)
    else:
        disc = b * b - a * k
        if disc < 0.0:
            return math.inf, -math.inf
        r0, r1 = (-b - math.sqrt(disc)) / a, (-b + math.sqrt(disc)) / a
    return max(z0, r0), min(z1, r1)


def free_distance_m(space: Airspace, p_m: FloatArray, direction: FloatArray) -> float:
    """How far [m] ``p_m`` can move along ``direction`` before it comes within the clearance
    of an obstacle or of a volume face (0 if it already is)."""
    p = np.asarray(p_m, dtype=float)
    e = np.asarray(direction, dtype=float)
    e = e / max(float(np.linalg.norm(e)), 1e-12)
    c = space.clearance_m
    lo, hi = np.asarray(space.volume_min_m) + c, np.asarray(space.volume_max_m) - c
    if np.logical_or.reduce(p < lo) or np.logical_or.reduce(p > hi):  # np.any, unwrapped
        return 0.0
    free = _slab(p, e, lo, hi)[1]
    for obs in space.obstacles:
        if isinstance(obs, Box):
            s0, s1 = _slab(p, e, np.asarray(obs.min_m) - c, np.asarray(obs.max_m) + c)
        else:
            s0, s1 = _cylinder_hit(p, e, obs, c)
        if s0 <= s1 and s1 >= 0.0:
            free = min(free, max(s0, 0.0))
    return max(float(free), 0.0)


# ------------------------------------------------------------------ flown positions


def violation_counts(space: Airspace, points_m: FloatArray) -> tuple[int, int]:
    """``(inside an obstacle, outside the volume)``: how many of the positions (N, 3) are
    (no clearance: these are the positions flown, not plans)."""
    p = np.asarray(points_m, dtype=float).reshape(-1, 3)
    inside = np.zeros(len(p), dtype=bool)
    for obs in space.obstacles:
        inside |= obstacle_distance_m(obs, p) < 0.0
    return int(inside.sum()), int((volume_distance_m(space, p) < 0.0).sum())


def airspace_record(space: Airspace) -> dict:
    """JSON form of an airspace (``summary.json`` and log metadata ``airspace``)."""
    obstacles = [{"kind": "box", "min_m": list(o.min_m), "max_m": list(o.max_m)}
                 if isinstance(o, Box) else
                 {"kind": "cylinder", "center_m": list(o.center_m), "radius_m": o.radius_m,
                  "z_min_m": o.z_min_m, "z_max_m": o.z_max_m} for o in space.obstacles]
    return {"volume_min_m": list(space.volume_min_m), "volume_max_m": list(space.volume_max_m),
            "clearance_m": space.clearance_m, "obstacles": obstacles}


def airspace_from_record(rec: dict) -> Airspace:
    """Inverse of :func:`airspace_record` (``ValueError``/``KeyError`` on a bad record)."""
    obstacles = tuple(
        Box(tuple(o["min_m"]), tuple(o["max_m"])) if o["kind"] == "box" else
        Cylinder(tuple(o["center_m"]), float(o["radius_m"]), float(o["z_min_m"]),
                 float(o["z_max_m"])) for o in rec["obstacles"])
    return Airspace(tuple(rec["volume_min_m"]), tuple(rec["volume_max_m"]), obstacles,
                    float(rec["clearance_m"]))
