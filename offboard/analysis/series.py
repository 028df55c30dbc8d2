"""Time series of a run, pure arrays in and out: separation, band violations, phase difference,
tilt, Bézier references."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from scipy.special import comb


def separation_series(
    t_g: np.ndarray, p_g: np.ndarray, t_s: np.ndarray, p_s: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Separation ``s(t) = |p_S(t) - p_G(t)|`` on the give-way's sample times.

    Parameters
    ----------
    t_g, p_g : (n,), (n, 3)
        Give-way sample times [s] and positions [m, ENU].
    t_s, p_s : (m,), (m, 3)
        Stand-on sample times [s] (increasing) and positions; linearly interpolated onto
        ``t_g`` (exact where the times coincide, as in lockstep runs).

    Returns
    -------
    t, s : (k,), (k,)
        The give-way times inside the stand-on's time span, and the separation [m].
    """
    if len(t_s) == 0 or len(t_g) == 0:
        return np.empty(0), np.empty(0)
    inside = (t_g >= t_s[0]) & (t_g <= t_s[-1])
    t = t_g[inside]
    return t, np.linalg.norm(on_times(t, t_s, p_s) - p_g[inside], axis=1)


def on_times(t: np.ndarray, t_src: np.ndarray, x_src: np.ndarray) -> np.ndarray:
    """``x_src`` (n, k) sampled at ``t_src`` taken at times ``t`` by linear interpolation.

    When the times are the same (lockstep: both agents log every control step) the samples
    are returned as they are, so recomputed quantities match the simulator's bit for bit.
    """
    if len(t) == len(t_src) and np.array_equal(t, t_src):
        return x_src
    return np.column_stack([np.interp(t, t_src, x_src[:, k]) for k in range(x_src.shape[1])])


def intervals(t: np.ndarray, mask: np.ndarray) -> list[tuple[float, float]]:
    """Maximal runs of consecutive True samples as ``(t_first, t_last)`` [s]."""
    if not mask.any():
        return []
    m = mask.astype(np.int8)
    edges = np.diff(np.concatenate([[0], m, [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    return [(float(t[a]), float(t[b])) for a, b in zip(starts, ends, strict=True)]


def band_violations(
    t: np.ndarray, s: np.ndarray, s_min_m: float | None, s_max_m: float | None
) -> dict[str, Any]:
    """Extremes of ``s`` and the control steps outside ``[s_min, s_max]`` (strict).

    Returns counts ``violations_min`` (``s < s_min``), ``violations_max`` (``s > s_max``)
    and the time intervals of each.
    """
    i_min, i_max = int(np.argmin(s)), int(np.argmax(s))
    low = s < s_min_m if s_min_m is not None else np.zeros(len(s), bool)
    high = s > s_max_m if s_max_m is not None else np.zeros(len(s), bool)
    return {
        "s_min_m": s_min_m,
        "s_max_m": s_max_m,
        "min_separation_m": float(s[i_min]),
        "t_min_separation_s": float(t[i_min]),
        "max_separation_m": float(s[i_max]),
        "t_max_separation_s": float(t[i_max]),
        "violations_min": int(low.sum()),
        "violations_max": int(high.sum()),
        "violation_intervals_min_s": intervals(t, low),
        "violation_intervals_max_s": intervals(t, high),
    }


def phase_difference_deg(p_a: np.ndarray, p_b: np.ndarray, center_m: Sequence[float]) -> np.ndarray:
    """Phase of ``p_b`` minus phase of ``p_a`` about the circle centre, in ``[0, 360)`` deg.

    Phases are the ENU azimuths ``atan2(y - c_y, x - c_x)`` of the horizontal positions.
    """
    c = np.asarray(center_m, dtype=float)
    phi_a = np.arctan2(p_a[:, 1] - c[1], p_a[:, 0] - c[0])
    phi_b = np.arctan2(p_b[:, 1] - c[1], p_b[:, 0] - c[0])
    return np.mod(np.degrees(phi_b - phi_a), 360.0)


def tilt_deg(q: np.ndarray) -> np.ndarray:
    """Tilt [deg]: angle between body z (FLU) and world up, from quaternions (w, x, y, z).

    ``cos(tilt)`` is the z component of the body z axis in world, ``1 - 2 (x^2 + y^2)``
    for a unit quaternion. ``q`` has shape (n, 4); it is normalised first.
    """
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2), -1.0, 1.0)))


def bezier_eval(points: np.ndarray, t0: float, t1: float, t: np.ndarray) -> np.ndarray:
    """Evaluate one Bézier segment at times ``t`` (held constant outside ``[t0, t1]``).

    Bernstein form ``sum_i C(n, i) u^i (1 - u)^(n - i) P_i`` with ``u = (t - t0)/(t1 - t0)``;
    written here from the definition so the analysis does not rely on the code it checks.
    ``points`` (n+1, d) -> (len(t), d).
    """
    n = len(points) - 1
    u = np.clip((np.asarray(t, float) - t0) / (t1 - t0), 0.0, 1.0)[:, None]
    i = np.arange(n + 1)[None, :]
    basis = comb(n, i) * u**i * (1.0 - u) ** (n - i)
    return basis @ np.asarray(points, float)


def reference_from_trajectories(records: Sequence[Mapping[str, Any]], t: np.ndarray) -> np.ndarray:
    """The logged trajectory in force at each time ``t`` evaluated there, ``(len(t), 3)``.

    The record in force is the last one logged at or before ``t``; before the first, the
    first. Times outside all segments hold the nearest end (``onboard.trajectories.trajectory``'s
    rule). Cylindrical records (``kind`` ``"cylindrical"``, docs/run-folder.md) are mapped from
    ``(phi, z)`` to ENU.
    """
    out = np.full((len(t), 3), np.nan)
    starts = np.array([r["t"] for r in records])
    which = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(records) - 1)
    for k, rec in enumerate(records):
        sel = np.flatnonzero(which == k)
        segs = rec["segments"]
        if len(sel) == 0 or not segs:
            continue
        seg_t1 = np.array([s["t1"] for s in segs])
        seg_idx = np.clip(np.searchsorted(seg_t1, t[sel], side="left"), 0, len(segs) - 1)
        for j in np.unique(seg_idx):
            s = segs[j]
            rows = sel[seg_idx == j]
            if rec.get("kind") == "cylindrical":
                out[rows] = _cylinder_point(rec, bezier_eval(np.asarray(s["points"], float)[:, :2],
                                                             s["t0"], s["t1"], t[rows]))
            else:
                out[rows] = bezier_eval(np.asarray(s["points"], float)[:, :3], s["t0"], s["t1"],
                                        t[rows])
    return out


def _cylinder_point(rec: Mapping[str, Any], phi_z: np.ndarray) -> np.ndarray:
    """``(phi [rad], z [m])`` rows of a cylindrical ``/trajectory`` record to ENU [m]."""
    cx, cy = (float(x) for x in rec["center_m"][:2])
    r = float(rec["radius_m"])
    return np.column_stack([cx + r * np.cos(phi_z[:, 0]), cy + r * np.sin(phi_z[:, 0]),
                            phi_z[:, 1]])


