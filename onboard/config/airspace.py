"""The scenario's ``[[obstacles]]`` and ``[flight_volume]`` -> :class:`Airspace` (schema:
``docs/scenarios.md``), and the load-time checks of the agents' start against it.

Kept apart from :mod:`onboard.config.scenarios` (which calls it) so that module stays
readable; the field readers and :class:`ScenarioError` are that module's.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from onboard.config.scenarios import (
    POS_LIMIT_M,
    Z_RANGE_M,
    ScenarioError,
    _get,
    _no_extra,
    _num,
    _str,
    _table,
    _vec,
)
from onboard.planning.airspace import (
    Airspace,
    Box,
    Cylinder,
    obstacle_distance_m,
    volume_distance_m,
)

#: The default flight volume reaches this far [m] beyond every waypoint (and the formation
#: circle) horizontally and above the highest: generous, yet a box the bench's geofence and
#: the planner can hold an escape to (a 10-s escape at 1.5 v_max covers ~50 m).
DEFAULT_VOLUME_MARGIN_M = 100.0
#: Default clearance of every plan from obstacles and volume faces [m]: the tracking-error
#: bound (0.2 m) plus the half-width of a small quadrotor (~0.15 m) and some room.
DEFAULT_CLEARANCE_M = 0.5


def _box(d: Mapping, path: str) -> Box:
    _no_extra(d, path, {"kind", "min_m", "max_m"})
    lo = _vec(d, "min_m", path, 3, -POS_LIMIT_M, POS_LIMIT_M)
    hi = _vec(d, "max_m", path, 3, -POS_LIMIT_M, POS_LIMIT_M)
    if not np.all(hi > lo):
        raise ScenarioError(f"{path}.max_m", f"must exceed min_m={lo.tolist()} on every "
                                             f"axis, got {hi.tolist()}")
    return Box(tuple(lo.tolist()), tuple(hi.tolist()))


def _cylinder(d: Mapping, path: str) -> Cylinder:
    _no_extra(d, path, {"kind", "center_m", "radius_m", "z_min_m", "z_max_m"})
    c = _vec(d, "center_m", path, 2, -POS_LIMIT_M, POS_LIMIT_M)
    z_lo = _num(d, "z_min_m", path, -POS_LIMIT_M, POS_LIMIT_M)
    return Cylinder(tuple(c.tolist()), _num(d, "radius_m", path, 0.0, 1000.0, lo_open=True),
                    z_lo, _num(d, "z_max_m", path, z_lo, POS_LIMIT_M, lo_open=True))


def _default_volume(points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m = DEFAULT_VOLUME_MARGIN_M
    lo, hi = points_m.min(axis=0) - m, points_m.max(axis=0) + m
    lo[2], hi[2] = Z_RANGE_M[0], min(hi[2], Z_RANGE_M[1])
    return lo, hi


def parse_airspace(raw: Mapping[str, Any], points_m: np.ndarray, tracking_m: float
                   ) -> Airspace:
    """The airspace of a scenario table; ``points_m`` (N, 3) are every position the
    scenario names (waypoints, formation circle extremes) for the default volume,
    ``tracking_m`` the tracking-error bound the clearance must cover."""
    obstacles = []
    items = _get(raw, "obstacles", "", [])
    if not isinstance(items, list):
        raise ScenarioError("obstacles", "must be an array of tables [[obstacles]]")
    for i, o in enumerate(items):
        op = f"obstacles.{i}"
        if not isinstance(o, Mapping):
            raise ScenarioError(op, "must be a table")
        kind = _str(o, "kind", op, choices=("box", "cylinder"))
        obstacles.append(_box(o, op) if kind == "box" else _cylinder(o, op))
    vd = _table(raw, "flight_volume", "", {})
    p = "flight_volume"
    _no_extra(vd, p, {"min_m", "max_m", "clearance_m"})
    lo0, hi0 = _default_volume(points_m)
    lo = _vec(vd, "min_m", p, 3, -POS_LIMIT_M, POS_LIMIT_M, lo0.tolist())
    hi = _vec(vd, "max_m", p, 3, -POS_LIMIT_M, POS_LIMIT_M, hi0.tolist())
    clearance = _num(vd, "clearance_m", p, 0.0, 10.0, DEFAULT_CLEARANCE_M)
    if clearance < tracking_m:
        raise ScenarioError(f"{p}.clearance_m", f"must be >= the tracking-error bound "
                                                f"{tracking_m} m (the flown position may be "
                                                f"that far from the plan), got {clearance}")
    if not np.all(hi - lo > 2.0 * clearance):
        raise ScenarioError(f"{p}.max_m", f"must exceed min_m={lo.tolist()} by more than "
                                          f"twice clearance_m={clearance} on every axis, got "
                                          f"{hi.tolist()}")
    return Airspace(tuple(lo.tolist()), tuple(hi.tolist()), tuple(obstacles), clearance)


def check_clear(space: Airspace, p_m: np.ndarray, field: str, what: str) -> None:
    """Refuse a position (``what``, e.g. "the stand-on starts") nearer than the clearance to
    an obstacle or a volume face: no plan could keep the clearance from there."""
    c = space.clearance_m
    d_vol = float(volume_distance_m(space, p_m)[0])
    if d_vol < c:
        where = "outside" if d_vol < 0.0 else f"within clearance_m={c} m of the faces of"
        raise ScenarioError(field, f"{what} at {np.round(p_m, 3).tolist()}, {where} the "
                                   f"flight volume {list(space.volume_min_m)}.."
                                   f"{list(space.volume_max_m)}")
    for i, obs in enumerate(space.obstacles):
        d = float(obstacle_distance_m(obs, p_m)[0])
        if d < c:
            where = "inside" if d < 0.0 else f"within clearance_m={c} m of"
            raise ScenarioError(field, f"{what} at {np.round(p_m, 3).tolist()}, {where} "
                                       f"obstacles.{i}")
