"""Foxglove's standard schemas in JSON, for the run folder's ``/foxglove/...`` topics.

Foxglove's 3-D panel draws only messages of its standard schemas, found by schema name; a
JSON message under the name ``foxglove.PoseInFrame`` with that schema's fields is one.
These topics are written *beside* the giveway topics they repeat (docs/run-folder.md), at
10 Hz of log time, so a run folder opens in Foxglove's 3-D panel while every reader of
``/state`` and ``/prediction`` goes on as before.  Times are ``{sec, nsec}`` of the run's
time base (Foxglove's JSON form of a time), frame ``world`` the scenario's ENU frame.

Pure: dicts in, dicts out (the logger encodes them).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

__all__ = ["FOXGLOVE_PERIOD_S", "FOXGLOVE_SCHEMAS", "ellipsoid_pose_size", "pose_in_frame",
           "prediction_scene"]

#: Log-time period of the /foxglove topics [s]: enough for a 3-D view, a tenth of /state.
FOXGLOVE_PERIOD_S = 0.1
FRAME = "world"
_P_S_RGBA = (0.6, 0.2, 0.9, 0.3)


def _time(t: float) -> dict[str, int]:
    ns = round(t * 1e9)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _vec(x: Sequence[float]) -> dict[str, float]:
    return {"x": float(x[0]), "y": float(x[1]), "z": float(x[2])}


def _pose(p: Sequence[float], q_xyzw: Sequence[float] = (0.0, 0.0, 0.0, 1.0)) -> dict:
    return {"position": _vec(p), "orientation": {"x": float(q_xyzw[0]), "y": float(q_xyzw[1]),
                                                 "z": float(q_xyzw[2]), "w": float(q_xyzw[3])}}


def pose_in_frame(t: float, p_enu_m: Sequence[float]) -> dict[str, Any]:
    """``foxglove.PoseInFrame`` of a position [m, ENU] at run time ``t`` [s]."""
    return {"timestamp": _time(t), "frame_id": FRAME, "pose": _pose(p_enu_m)}


def ellipsoid_pose_size(center: Sequence[float], shape: Sequence[Sequence[float]]
                        ) -> tuple[list[float], list[float], list[float]]:
    """Position, orientation ``(x, y, z, w)`` and diameters of the sphere primitive that is
    the ellipsoid ``{x : (x - c)^T Q^-1 (x - c) <= 1}``: Q's eigenvectors are its axes,
    twice the square roots of its eigenvalues the diameters."""
    q = np.asarray(shape, dtype=float)
    w, v = np.linalg.eigh(0.5 * (q + q.T))
    if np.linalg.det(v) < 0.0:
        v[:, 0] = -v[:, 0]  # a rotation, not a reflection
    diam = 2.0 * np.sqrt(np.clip(w, 0.0, None))
    return [float(x) for x in center], _quat_xyzw(v), [float(x) for x in diam]


def _quat_xyzw(r: np.ndarray) -> list[float]:
    """Unit quaternion of the rotation matrix ``r`` (Shepperd's method, stable branch)."""
    tr = float(np.trace(r))
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + r[i, i] - r[j, j] - r[k, k], 1e-12))
        q = [0.0, 0.0, 0.0, (r[k, j] - r[j, k]) / s]
        q[i], q[j], q[k] = s / 4, (r[j, i] + r[i, j]) / s, (r[k, i] + r[i, k]) / s
    n = math.sqrt(sum(x * x for x in q))
    return [float(x / n) for x in q]


def _entity(t: float, entity_id: str, spheres: list[dict]) -> dict[str, Any]:
    # Every array of the schema is present: Foxglove's JSON reader does not fill them in.
    return {"timestamp": _time(t), "frame_id": FRAME, "id": entity_id,
            "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": [],
            "arrows": [], "cubes": [], "spheres": spheres, "cylinders": [], "lines": [],
            "triangles": [], "texts": [], "models": []}


def prediction_scene(t: float, ellipsoids: Iterable[dict]) -> dict[str, Any]:
    """``foxglove.SceneUpdate`` with one entity ``p_s``: the ``P_S`` ellipsoids (the
    ``/prediction`` records' ``{center, shape}``) as scaled, turned sphere primitives."""
    r, g, b, a = _P_S_RGBA
    spheres = []
    for e in ellipsoids:
        pos, quat, size = ellipsoid_pose_size(e["center"], e["shape"])
        spheres.append({"pose": _pose(pos, quat), "size": _vec(size),
                        "color": {"r": r, "g": g, "b": b, "a": a}})
    return {"deletions": [], "entities": [_entity(t, "p_s", spheres)]}


_TIME = {"type": "object", "properties": {"sec": {"type": "integer"},
                                          "nsec": {"type": "integer"}}}
_V3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_Q = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_POSE = {"type": "object", "properties": {"position": _V3, "orientation": _Q}}


def _schema(title: str, properties: dict) -> dict[str, Any]:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title,
            "type": "object", "additionalProperties": True,
            "properties": {"t": {"type": "number", "description": "time on the run's "
                                 "common base [s]"}, **properties}, "required": ["t"]}


#: Topic -> JSON schema; the title is Foxglove's schema name, which the 3-D panel keys on.
FOXGLOVE_SCHEMAS: dict[str, dict[str, Any]] = {
    "/foxglove/pose": _schema("foxglove.PoseInFrame", {
        "timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE}),
    "/foxglove/p_s": _schema("foxglove.SceneUpdate", {
        "deletions": {"type": "array"}, "entities": {"type": "array", "items": {
            "type": "object", "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                                             "id": {"type": "string"},
                                             "spheres": {"type": "array"}}}}}),
}
