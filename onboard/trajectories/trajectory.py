"""Piecewise Bézier trajectories in time, their distance extrema, cylindrical trajectories.

A :class:`Trajectory` ``w(t)`` is a sequence of :class:`~onboard.trajectories.bezier.BezierCurve`
segments on contiguous intervals ``[t_i, t_i+1]`` (thesis Assumption 1.4). It gives position
and derivatives up to snap at any time, and holds outside its interval: before ``t0`` it
stays at the start point, after ``t1`` at the end point, with all derivatives zero (the
vehicle hovers; a planned trajectory that should start moving is joined C4-continuously to
the current one instead of relying on the hold).

:func:`distance_extrema` gives the time-synchronised minimum and maximum of
``s(t) = ||a(t) - b(t)||`` over an interval with the times where they occur (method.md
section 1): both trajectories are cut at the union of their breakpoints, elevated to one
degree and subtracted; ``||d(t)||^2`` is a Bernstein polynomial of degree ``2m`` on every
piece, and branch-and-bound on its coefficients gives both extrema to a tolerance in metres.

Circles ((2.3)-(2.4)) are in :mod:`onboard.trajectories.cylindrical`, which builds on
:class:`Trajectory`.
"""

from __future__ import annotations

from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from itertools import pairwise
from math import comb, factorial, isfinite

import numpy as np
from numpy.typing import ArrayLike

from onboard.trajectories.bezier import (
    BezierCurve,
    FloatArray,
    bernstein_product,
    de_casteljau,
    elevation_matrix,
    hodograph_points,
    refine_extrema,
    restrict_points_batch,
)

__all__ = [
    "CONTIGUITY_TOL_S",
    "FLAT_ORDER",
    "DistanceExtrema",
    "Trajectory",
    "distance_extrema",
    "distance_extrema_bounds",
]


#: Highest derivative returned by ``flat_outputs``: p, v, a, jerk, snap (differential
#: flatness of the quadrotor needs the trajectory through snap).
FLAT_ORDER = 4

#: Segments closer in time than this [s] are taken as contiguous. Planning adds durations
#: in floating point (t0 + T1 + T2 ...), so exact equality would reject sound input;
#: 1 ns is far below any control period.
CONTIGUITY_TOL_S = 1e-9


def _validate_times(t: FloatArray, name: str = "t") -> None:
    if not np.logical_and.reduce(np.isfinite(t), axis=None):  # .all(), less wrapping
        raise ValueError(f"{name} must be finite (no NaN/inf)")



@lru_cache(maxsize=32)
def _exponents(m: int) -> FloatArray:
    """``0, 1, ..., m`` as read-only floats: the powers ``x^j`` of the Taylor rows."""
    e = np.arange(m + 1, dtype=float)
    e.setflags(write=False)
    return e


def _hodograph_step(points: FloatArray, degree: int, durations: FloatArray) -> FloatArray:
    """Control points of the next derivative of curves of ``degree`` (S, degree + 1, n),
    each of its segment's duration (S,)."""
    return degree * (points[:, 1:] - points[:, :-1]) / durations[:, None, None]


@lru_cache(maxsize=32)
def _taylor_tensor(m: int, orders: int) -> FloatArray:
    """``W`` of shape ``(orders, m + 1, m + 1)`` mapping control points to midpoint Taylor
    coefficients in the parameter: ``c_k[i] = sum_l W[k, i, l] b_l``.

    With ``x = u - 1/2`` the k-th u-derivative is ``sum_i c_k[i] x^i`` where
    ``c_k[i] = w_u^(i+k)(1/2) / i!``; row ``w_u^(j)(1/2)`` is de Casteljau at 1/2 on the j-th
    hodograph of the identity (exact weights). Expanding about the midpoint keeps
    ``|x| <= 1/2``, so the powers shrink and the sums stay well conditioned: measured
    agreement with de Casteljau is ~1e-15 relative for degree 9 (tests/test_trajectory.py).
    """
    eye = np.eye(m + 1)
    mid = np.array([de_casteljau(hodograph_points(eye, 1.0, j), 0.5) for j in range(m + 1)])
    w = np.zeros((orders, m + 1, m + 1))
    for k in range(min(orders - 1, m) + 1):
        for i in range(m + 1 - k):
            w[k, i] = mid[i + k] / factorial(i)
    w.setflags(write=False)
    return w


def _taylor_rows(points: FloatArray, durations: FloatArray, orders: int) -> FloatArray:
    """Midpoint Taylor rows of every segment, in time: shape ``(S, orders * n, m + 1)``.

    Row ``(k, d)`` holds the coefficients of ``x^i`` of the k-th time derivative of
    coordinate ``d`` (the u-derivative scaled by ``T^-k``).
    """
    segs, k1, n = points.shape
    w = _taylor_tensor(k1 - 1, orders).reshape(orders * k1, k1)
    coeffs = (w @ points).reshape(segs, orders, k1, n)
    scale = (durations[:, None] ** -np.arange(orders))[:, :, None, None]
    out = np.multiply(coeffs.transpose(0, 1, 3, 2), scale)
    return out.reshape(segs, orders * n, k1)


class Trajectory:
    """Piecewise Bézier trajectory ``w(t)`` on ``[t0, t1]`` in R^n (ENU metres for positions).

    Immutable value object. Segments may have different degrees; internally they are
    elevated to the largest degree ``m`` (same curve) so that evaluation is batched.

    Parameters
    ----------
    segments : sequence of BezierCurve
        Contiguous in time (``seg[i].t1 == seg[i+1].t0`` within ``CONTIGUITY_TOL_S``), all
        of the same dimension ``n``.

    Notes
    -----
    Outside ``[t0, t1]`` the trajectory holds: the start point before ``t0``, the end point
    after ``t1``, every derivative zero.
    """

    __slots__ = (
        "_segments", "_bp", "_bp_list", "_dur", "_m", "_n", "_ctrl", "_taylor", "_exps",
        "_start", "_end", "_memo",
    )

    def __init__(self, segments: Sequence[BezierCurve]) -> None:
        segs = tuple(segments)
        if not segs:
            raise ValueError("segments must hold at least one BezierCurve")
        # One pass over the segments: the planner builds a trajectory per candidate, most
        # of them the desired trajectory's tail behind a few new segments.
        pts = []
        n = m = None
        t_prev = None
        for i, s in enumerate(segs):
            if not isinstance(s, BezierCurve):
                raise ValueError(f"segments[{i}] must be a BezierCurve, got {type(s).__name__}")
            p = s._points
            k, d = p.shape
            if n is None:
                n, m = d, k - 1
            elif d != n:
                raise ValueError(f"segments[{i}] has dimension {d}, segments[0] has {n}")
            elif k - 1 > m:
                m = k - 1
            if t_prev is not None and abs(s._t0 - t_prev) > CONTIGUITY_TOL_S:
                raise ValueError(
                    f"segments must be contiguous: segments[{i - 1}].t1={t_prev} but "
                    f"segments[{i}].t0={s._t0}"
                )
            t_prev = s._t1
            pts.append(p)
        self._segments = segs
        self._n = n
        self._m = m
        bp_list = [s._t0 for s in segs] + [t_prev]
        # b <= a exactly where b - a <= 0 (a difference of doubles is 0 only between
        # equal ones): checked on the list, one numpy call fewer per candidate.
        if any(b <= a for a, b in pairwise(bp_list)):
            raise ValueError("segment start times must be strictly increasing")
        bp = np.array(bp_list)
        self._dur = bp[1:] - bp[:-1]
        self._bp = bp
        self._bp_list = bp_list
        elevated = np.array(
            [p if p.shape[0] == m + 1 else elevation_matrix(p.shape[0] - 1, m + 1 - p.shape[0])
             @ p for p in pts]
        )
        elevated.setflags(write=False)
        # Hodograph control points per derivative order, extended on demand by _hodo(k):
        # planning verifies many candidates and only needs orders 1-2 of most of them.
        self._ctrl = [elevated]
        # Midpoint Taylor rows for eval/flat_outputs, built on first evaluation.
        self._taylor = None
        self._exps = _exponents(m)
        self._start = elevated[0, 0].copy()
        self._end = elevated[-1, -1].copy()
        # Last scalar evaluation per order (-1: flat outputs), {order: (t, value)}: in a
        # control step the estimator, the unit and the controller ask for the same plan at
        # the same time. Values are handed out as copies, the memo never changes a result.
        self._memo: dict[int, tuple[float, FloatArray]] = {}

    def _hodo(self, k: int) -> FloatArray:
        """Hodograph control points of order ``k`` of every segment, (S, m - k + 1, n)."""
        ctrl, m = self._ctrl, self._m
        while len(ctrl) <= k:
            nxt = _hodograph_step(ctrl[-1], m - len(ctrl) + 1, self._dur)
            nxt.setflags(write=False)
            ctrl.append(nxt)
        return ctrl[k]

    def _rows(self) -> FloatArray:
        if self._taylor is None:
            # Taylor rows for orders 0..max(m, 4): flat outputs need snap even for low degrees.
            rows = _taylor_rows(self._ctrl[0], self._dur, max(self._m, FLAT_ORDER) + 1)
            rows.setflags(write=False)
            self._taylor = rows
        return self._taylor

    def start_flat_outputs(self) -> FloatArray:
        """``flat_outputs(t0)`` from the hodographs' first control points, shape ``(5, n)``.

        Exact (no Taylor rows needed): the planner's C4 check on candidates it may discard.
        """
        out = np.zeros((FLAT_ORDER + 1, self._n))
        top = min(FLAT_ORDER, self._m)
        ctrl = self._ctrl
        for k in range(min(top, max(2, len(ctrl) - 1)) + 1):
            out[k] = self._hodo(k)[0, 0]  # orders 1-2: check_limits reuses them
        first = ctrl[-1][:1]
        for k in range(len(ctrl), top + 1):
            # Jerk and snap of the first segment only, by _hodo's own differences: a
            # candidate's tail behind it never needs them.
            first = _hodograph_step(first, self._m - k + 1, self._dur[:1])
            out[k] = first[0, 0]
        return out

    def hodograph_pieces(
        self, order: int, t_a: float | None = None, t_b: float | None = None
    ) -> FloatArray:
        """Control points of ``d^order w / dt^order`` on the segments covering ``[t_a, t_b]``.

        Segments straddling a window edge are restricted to the window (de Casteljau), so
        the union of the returned control polygons is a hull of the derivative on exactly
        the window (held parts outside ``[t0, t1]`` are not included).

        Returns
        -------
        ndarray, shape (P, m - order + 1, n); P = 0 if the window misses the trajectory.
        """
        if order < 0 or order > self._m:
            raise ValueError(f"order must be in 0..{self._m}, got {order}")
        a = self.t0 if t_a is None else max(float(t_a), self.t0)
        b = self.t1 if t_b is None else min(float(t_b), self.t1)
        h = self._hodo(order)
        if not b > a:
            return h[:0]
        first = self.segment_index(a)
        last = self.segment_index(b)
        if b == self._bp_list[last] and last > first:
            last -= 1
        pieces = h[first : last + 1]
        if a > self._bp_list[first] or b < self._bp_list[last + 1]:
            pieces = pieces.copy()
            u_a = (a - self._bp_list[first]) / self._dur[first]
            u_b = (b - self._bp_list[last]) / self._dur[last]
            if first == last:
                pieces[0] = restrict_points_batch(pieces[:1], np.array([u_a]),
                                                  np.array([u_b]))[0]
            else:
                pieces[0] = restrict_points_batch(pieces[:1], np.array([u_a]), np.ones(1))[0]
                pieces[-1] = restrict_points_batch(pieces[-1:], np.zeros(1),
                                                   np.array([u_b]))[0]
        return pieces

    # -- constructors ---------------------------------------------------------------------
    @classmethod
    def from_points(cls, points: Sequence[ArrayLike], times: ArrayLike) -> Trajectory:
        """Trajectory from per-segment control points and breakpoints.

        Parameters
        ----------
        points : sequence of array_like, each shape (m_i + 1, n)
        times : array_like, shape (len(points) + 1,)
            Strictly increasing breakpoints [s].
        """
        times = np.asarray(times, dtype=float)
        if times.ndim != 1 or times.shape[0] != len(points) + 1:
            raise ValueError(
                f"times must have shape ({len(points) + 1},) for {len(points)} segments, "
                f"got {times.shape}"
            )
        _validate_times(times, "times")
        if np.any(np.diff(times) <= 0.0):
            raise ValueError("times must be strictly increasing")
        return cls([BezierCurve(p, a, b) for p, a, b in zip(points, times[:-1], times[1:],
                                                             strict=True)])

    @classmethod
    def hover(cls, p: ArrayLike, t0: float, t1: float, degree: int = 9) -> Trajectory:
        """Constant trajectory at point ``p`` (shape ``(n,)``) on ``[t0, t1]``."""
        p = np.asarray(p, dtype=float)
        if p.ndim != 1:
            raise ValueError(f"p must have shape (n,), got {p.shape}")
        return cls([BezierCurve(np.tile(p, (degree + 1, 1)), t0, t1)])

    # -- properties -----------------------------------------------------------------------
    @property
    def segments(self) -> tuple[BezierCurve, ...]:
        """The segments as given (not elevated)."""
        return self._segments

    @property
    def breakpoints(self) -> FloatArray:
        """Segment boundaries ``t_0 < t_1 < ... < t_S`` [s], shape ``(S + 1,)`` (a copy)."""
        return self._bp.copy()

    @property
    def t0(self) -> float:
        """Start time [s]."""
        return self._bp_list[0]

    @property
    def t1(self) -> float:
        """End time [s]."""
        return self._bp_list[-1]

    @property
    def dim(self) -> int:
        """Dimension ``n``."""
        return self._n

    @property
    def degree(self) -> int:
        """Largest segment degree ``m``."""
        return self._m

    def segment_index(self, t: float) -> int:
        """Index of the segment containing ``t`` (clamped to the first/last segment)."""
        i = bisect_right(self._bp_list, float(t)) - 1
        return min(max(i, 0), len(self._segments) - 1)

    # -- evaluation -----------------------------------------------------------------------
    def eval(self, t: ArrayLike, order: int = 0) -> FloatArray:
        """``d^order w / dt^order`` at time(s) ``t`` [s].

        Times are sorted once (a no-op for the usual increasing grid); each segment's run
        of times is then one ``(n, m+1) @ (m+1, N_i)`` product with the midpoint Taylor
        rows, so the cost is a handful of numpy calls per segment, not per time.

        Parameters
        ----------
        t : float or array_like, shape (N,)
        order : int
            0 position [m], 1 velocity [m/s], 2 acceleration [m/s^2], 3 jerk, 4 snap, ...

        Returns
        -------
        ndarray, shape (n,) for scalar ``t``, (N, n) for an array
        """
        if order < 0:
            raise ValueError(f"order must be >= 0, got {order}")
        if isinstance(t, float | int) or np.ndim(t) == 0:  # np.ndim alone: 4 us a call
            return self._eval_scalar(float(t), order)
        t_arr = np.asarray(t, dtype=float)
        tt = t_arr.reshape(-1)
        _validate_times(tt)
        n = self._n
        out = np.zeros((n, tt.shape[0]))
        if order <= self._m and tt.shape[0]:
            order_idx = None
            if tt.shape[0] > 1 and (tt[1:] < tt[:-1]).any():
                order_idx = np.argsort(tt, kind="stable")
                tt = tt[order_idx]
            cuts = np.searchsorted(tt, self._bp, side="left")
            cuts[-1] = np.searchsorted(tt, self._bp_list[-1], side="right")
            x = np.empty(tt.shape[0])
            rows = slice(order * n, (order + 1) * n)
            taylor = self._rows()
            # Only the segments holding times: a candidate's shadow asks a long desired
            # trajectory for a few times, and a Python loop over all its segments cost more
            # than the products.
            counts = cuts[1:] - cuts[:-1]
            busy = np.flatnonzero(counts > 0).tolist()
            span = slice(int(cuts[0]), int(cuts[-1]))
            seg = np.repeat(np.arange(len(counts)), counts)
            x[span] = (tt[span] - self._bp[seg]) / self._dur[seg] - 0.5
            powers = np.empty((self._m + 1, tt.shape[0]))
            powers[0, span] = 1.0
            for j in range(1, self._m + 1):
                np.multiply(powers[j - 1, span], x[span], out=powers[j, span])
            for i in busy:
                lo, hi = int(cuts[i]), int(cuts[i + 1])
                np.matmul(taylor[i, rows], powers[:, lo:hi], out=out[:, lo:hi])
            if order == 0:
                out[:, : cuts[0]] = self._start[:, None]
                out[:, cuts[-1] :] = self._end[:, None]
            if order_idx is not None:
                unsorted = np.empty_like(out)
                unsorted[:, order_idx] = out
                out = unsorted
        return out.T

    def _eval_scalar(self, t: float, order: int) -> FloatArray:
        bp = self._bp_list
        if not bp[0] <= t <= bp[-1] or order > self._m:
            if not isfinite(t):
                raise ValueError(f"t must be finite, got {t}")
            if order > 0:
                return np.zeros(self._n)
            return (self._start if t < bp[0] else self._end).copy()
        hit = self._memo.get(order)
        if hit is not None and hit[0] == t:
            return hit[1].copy()
        i = bisect_right(bp, t) - 1
        if i == len(bp) - 1:
            i -= 1
        x = (t - bp[i]) / (bp[i + 1] - bp[i]) - 0.5
        out = self._rows()[i, order * self._n : (order + 1) * self._n] @ (x**self._exps)
        self._memo[order] = (t, out)
        return out.copy()

    def flat_outputs(self, t: float) -> FloatArray:
        """Flat outputs at one time: rows position, velocity, acceleration, jerk, snap.

        The hot path of the 250 Hz controller: one bisection, one ``x^j`` power vector and
        one ``(5n, m+1)`` matrix-vector product on the cached midpoint Taylor rows.

        Parameters
        ----------
        t : float
            Time [s]; outside ``[t0, t1]`` the trajectory holds (zero derivatives).

        Returns
        -------
        ndarray, shape (5, n)
        """
        t = float(t)
        bp = self._bp_list
        if not bp[0] <= t <= bp[-1]:
            if not isfinite(t):
                raise ValueError(f"t must be finite, got {t}")
            out = np.zeros((FLAT_ORDER + 1, self._n))
            out[0] = self._start if t < bp[0] else self._end
            return out
        hit = self._memo.get(-1)
        if hit is not None and hit[0] == t:
            return hit[1].copy()
        i = bisect_right(bp, t) - 1
        if i == len(bp) - 1:
            i -= 1
        x = (t - bp[i]) / (bp[i + 1] - bp[i]) - 0.5
        rows = self._rows()[i, : (FLAT_ORDER + 1) * self._n]
        out = (rows @ (x**self._exps)).reshape(FLAT_ORDER + 1, self._n)
        self._memo[-1] = (t, out)
        return out.copy()

    # -- structure ------------------------------------------------------------------------
    def flat_outputs_many(self, t_s: Sequence[float], out: FloatArray) -> FloatArray:
        """:meth:`flat_outputs` at each of the times ``t_s`` into ``out`` (len(t_s), 5, n):
        the same arithmetic per time (one matrix-vector product each, as the single call's),
        without its memo and copies; for a shell that flies many control periods at once."""
        bp = self._bp_list
        t0, t1, last = bp[0], bp[-1], len(bp) - 2
        rows_all, width = self._rows(), (FLAT_ORDER + 1) * self._n
        inside, segs, xs = [], [], []
        for j, t in enumerate(t_s):
            if not t0 <= t <= t1:
                out[j] = self.flat_outputs(t)  # holds (or refuses a non-finite time)
                continue
            i = min(bisect_right(bp, t) - 1, last)
            inside.append(j)
            segs.append(i)
            xs.append((t - bp[i]) / (bp[i + 1] - bp[i]) - 0.5)
        if inside:
            # x**exps of every time in one call: element by element the same power as the
            # single call's (a broadcast scalar base either way), then its product per time.
            powers = np.power(np.array(xs)[:, None], self._exps)
            flat = out.reshape(len(out), width)
            if np.may_share_memory(flat, out):  # a view: each product written in place
                for j, i, pw in zip(inside, segs, powers, strict=True):
                    np.matmul(rows_all[i, :width], pw, out=flat[j])
            else:  # an ``out`` whose rows reshape only as a copy
                for j, i, pw in zip(inside, segs, powers, strict=True):
                    out[j] = (rows_all[i, :width] @ pw).reshape(FLAT_ORDER + 1, self._n)
        return out

    def split(self, t: float) -> tuple[Trajectory, Trajectory]:
        """Split at ``t`` with ``t0 < t < t1`` into trajectories on ``[t0, t]`` and ``[t, t1]``."""
        head, tail = self.pieces(t)
        return Trajectory(head), Trajectory(tail)

    def pieces(self, t: float) -> tuple[tuple[BezierCurve, ...], tuple[BezierCurve, ...]]:
        """The segments of :meth:`split`'s two parts, without building either trajectory:
        the planner joins the desired trajectory's tail to every candidate it builds."""
        t = float(t)
        if not self.t0 < t < self.t1:
            raise ValueError(f"split time t must be in ({self.t0}, {self.t1}), got {t}")
        i = self.segment_index(t)
        segs = self._segments
        if t == self._bp_list[i]:
            return segs[:i], segs[i:]
        left, right = segs[i].split(t)
        return segs[:i] + (left,), (right,) + segs[i + 1 :]

    def join(self, other: Trajectory) -> Trajectory:
        """Concatenation ``self`` then ``other``; needs ``other.t0 == self.t1``.

        Continuity is not enforced here (see :meth:`is_c4`).
        """
        if abs(other.t0 - self.t1) > CONTIGUITY_TOL_S:
            raise ValueError(f"other.t0={other.t0} must equal self.t1={self.t1} to join")
        return Trajectory(self._segments + other._segments)

    def splice(self, other: Trajectory) -> Trajectory:
        """``self`` up to ``other.t0``, then ``other`` (a replanned tail).

        If ``other`` starts after ``self.t1`` the gap is filled by hovering at the end
        point; if it starts at or before ``self.t0`` the result is ``other``.
        """
        if other.t0 <= self.t0 + CONTIGUITY_TOL_S:
            return other
        if other.t0 >= self.t1 - CONTIGUITY_TOL_S:
            head = self
            if other.t0 > self.t1 + CONTIGUITY_TOL_S:
                head = self.join(Trajectory.hover(self._end, self.t1, other.t0, self._m))
            return Trajectory(head._segments + other._segments)
        return Trajectory(self.pieces(other.t0)[0] + other._segments)

    def join_mismatch(self) -> FloatArray:
        """``||w^(k)(t_i^-) - w^(k)(t_i^+)||`` at every interior join, shape ``(S - 1, 5)``.

        Columns are orders 0..4 (m, m/s, m/s^2, m/s^3, m/s^4).
        """
        out = np.zeros((len(self._segments) - 1, FLAT_ORDER + 1))
        for k in range(min(FLAT_ORDER, self._m) + 1):
            c = self._hodo(k)
            out[:, k] = np.linalg.norm(c[:-1, -1] - c[1:, 0], axis=1)
        return out

    def is_c4(self, tol: float = 1e-6) -> bool:
        """True if position through snap are continuous at every join within ``tol``.

        ``tol`` is absolute, in the unit of each order; a single segment is C4.
        """
        return bool(np.all(self.join_mismatch() <= tol))

    def max_norm_bound(
        self, order: int = 0, t0: float | None = None, t1: float | None = None,
        tol: float | None = None,
    ) -> float:
        """Upper bound of ``max ||w^(order)(t)||`` over ``[t0, t1]`` (default: whole span).

        Convex-hull bound per segment (restricted to the window), tightened by subdivision
        to ``tol`` when given (see :meth:`BezierCurve.norm_bound`). Holding regions add
        the end points for ``order == 0`` and nothing for derivatives.
        """
        a = self.t0 if t0 is None else float(t0)
        b = self.t1 if t1 is None else float(t1)
        if not b >= a:
            raise ValueError(f"need t1 >= t0, got t0={a}, t1={b}")
        best = 0.0
        if order == 0 and a < self.t0:
            best = float(np.linalg.norm(self._start))
        if order == 0 and b > self.t1:
            best = max(best, float(np.linalg.norm(self._end)))
        for seg in self._segments:
            lo, hi = max(a, seg.t0), min(b, seg.t1)
            if hi <= lo:
                continue
            piece = seg if (lo == seg.t0 and hi == seg.t1) else seg.restrict(lo, hi)
            best = max(best, piece.norm_bound(order, tol))
        if a == b:
            best = max(best, float(np.linalg.norm(self.eval(a, order))))
        return best

    # -- serialisation --------------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-able form ``{"segments": [{"t0", "t1", "points": [[...], ...]}, ...]}``."""
        return {
            "segments": [
                {"t0": s.t0, "t1": s.t1, "points": s.points.tolist()} for s in self._segments
            ]
        }

    @classmethod
    def from_dict(cls, data: dict) -> Trajectory:
        """Inverse of :meth:`to_dict`; raises ValueError on malformed input."""
        try:
            segs = data["segments"]
            return cls([BezierCurve(s["points"], s["t0"], s["t1"]) for s in segs])
        except (KeyError, TypeError) as exc:
            raise ValueError(f"malformed trajectory dict: {exc!r}") from exc

    def __repr__(self) -> str:
        return (
            f"Trajectory(segments={len(self._segments)}, degree={self._m}, dim={self._n}, "
            f"t=[{self.t0}, {self.t1}])"
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Trajectory):
            return NotImplemented
        return self._segments == other._segments

    __hash__ = None  # type: ignore[assignment]  # value equality over arrays: unhashable


# -- distance between two trajectories ---------------------------------------------------
@dataclass(frozen=True, slots=True)
class DistanceExtrema:
    """Extrema of ``s(t) = ||a(t) - b(t)||`` over ``[t0, t1]``.

    Attributes
    ----------
    d_min_m, d_max_m : float
        Attained distances [m] at ``t_min``/``t_max`` [s], within ``tol`` of the extrema.
    d_min_lower_m, d_max_upper_m : float
        Rigorous bounds [m]: ``d_min_lower_m <= min s <= d_min_m`` and
        ``d_max_m <= max s <= d_max_upper_m`` (use these for safety checks).
    """

    d_min_m: float
    t_min: float
    d_max_m: float
    t_max: float
    d_min_lower_m: float
    d_max_upper_m: float


@lru_cache(maxsize=32)
def _composition_tables(m: int) -> tuple[FloatArray, np.ndarray, FloatArray]:
    """Tables for re-expanding midpoint Taylor rows on a sub-interval in Bernstein form.

    ``binom[i, j] = C(i, j)`` (i >= j), ``diff[i, j] = max(i - j, 0)`` and the
    power-to-Bernstein matrix ``mb[k, j] = C(k, j) / C(m, j)`` (j <= k).
    """
    k = np.arange(m + 1)
    binom = np.array([[comb(i, j) if i >= j else 0 for j in k] for i in k], dtype=float)
    diff = np.maximum(k[:, None] - k[None, :], 0)
    mb = np.array([[comb(kk, j) / comb(m, j) if j <= kk else 0.0 for j in k] for kk in k])
    for arr in (binom, diff, mb):
        arr.setflags(write=False)
    return binom, diff, mb


def _window_points(trajs: Sequence[Trajectory], edges: FloatArray) -> list[FloatArray]:
    """Bernstein control points of each trajectory on every piece between ``edges``.

    Returns one array of shape (P, m_i + 1, n) per trajectory. The pieces must not straddle
    a breakpoint; pieces outside ``[t0, t1]`` are the hold at the start or end point.
    Instead of two de Casteljau subdivisions (2m numpy steps) each piece is re-expanded
    from its segment's midpoint Taylor rows: with ``x = u - 1/2 = x_0 + w v`` on the piece,
    ``a_j = sum_i c_i C(i, j) x_0^(i-j) w^j`` are its power coefficients in ``v`` and
    ``b = M a`` its Bernstein points. That is a fixed number of batched products whatever
    the degree, shared by all trajectories of one degree; ``|x_0| <= 1/2`` and ``w <= 1``
    keep it as well conditioned as the Taylor evaluation (~1e-13 m against de Casteljau,
    tests/test_trajectory.py).
    """
    lo, hi = edges[:-1], edges[1:]
    mid = 0.5 * (lo + hi)
    rows, x0, width = [], [], []
    for traj in trajs:
        s = np.searchsorted(traj._bp, mid, side="right") - 1
        np.clip(s, 0, len(traj._segments) - 1, out=s)
        t_seg = traj._bp[s]
        dur = traj._dur[s]
        u_a = np.clip((lo - t_seg) / dur, 0.0, 1.0)
        u_b = np.clip((hi - t_seg) / dur, 0.0, 1.0)
        rows.append(traj._rows()[s, : traj._n, :])
        x0.append(u_a - 0.5)
        width.append(u_b - u_a)
    degrees = {t._m for t in trajs}
    if len(degrees) == 1 and len({t._n for t in trajs}) == 1:
        groups = [(list(range(len(trajs))), np.concatenate(rows), np.concatenate(x0),
                   np.concatenate(width))]
    else:
        groups = [([i], rows[i], x0[i], width[i]) for i in range(len(trajs))]
    out: list[FloatArray] = [np.empty(0)] * len(trajs)
    count = len(mid)
    for members, coef, x_0, w in groups:
        m = trajs[members[0]]._m
        binom, diff, mb = _composition_tables(m)
        powers = np.arange(m + 1)
        compose = binom * (x_0[:, None] ** powers)[:, diff] * (w[:, None] ** powers)[:, None, :]
        pts = np.matmul(coef @ compose, mb.T).transpose(0, 2, 1)
        for j, i in enumerate(members):
            piece = pts[j * count : (j + 1) * count]
            piece[mid <= trajs[i].t0] = trajs[i]._start
            piece[mid >= trajs[i].t1] = trajs[i]._end
            out[i] = piece
    return out


def _relative_curve(a: Trajectory, b: Trajectory, edges: FloatArray) -> FloatArray:
    """Control points of ``a - b`` on every piece between ``edges``, shape (P, m+1, n)."""
    m = max(a._m, b._m)
    pa, pb = _window_points((a, b), edges)
    if a._m < m:
        pa = np.einsum("ij,pjd->pid", elevation_matrix(a._m, m - a._m), pa)
    if b._m < m:
        pb = np.einsum("ij,pjd->pid", elevation_matrix(b._m, m - b._m), pb)
    return pa - pb


def distance_extrema_bounds(
    a: Trajectory, b: Trajectory, t0: float, t1: float, tol: float = 1e-6
) -> DistanceExtrema:
    """Minimum and maximum of ``||a(t) - b(t)||`` over ``[t0, t1]`` with bounds.

    Parameters
    ----------
    a, b : Trajectory
        Same dimension; each holds outside its own interval.
    t0, t1 : float
        Window [s], ``t0 <= t1``.
    tol : float
        Accuracy [m] of the returned distances, > 0.

    Returns
    -------
    DistanceExtrema
    """
    if a.dim != b.dim:
        raise ValueError(f"a and b must have the same dimension, got {a.dim} and {b.dim}")
    t0, t1, tol = float(t0), float(t1), float(tol)
    _validate_times(np.array([t0, t1]), "t0, t1")
    if not t1 >= t0:
        raise ValueError(f"need t1 >= t0, got t0={t0}, t1={t1}")
    if not tol > 0.0:
        raise ValueError(f"tol must be > 0, got {tol}")
    if t1 == t0:
        d = float(np.linalg.norm(a.eval(t0) - b.eval(t0)))
        return DistanceExtrema(d, t0, d, t0, d, d)
    inner = np.concatenate([a._bp, b._bp])
    edges = np.unique(np.concatenate([[t0, t1], inner[(inner > t0) & (inner < t1)]]))
    d = _relative_curve(a, b, edges)
    sq = bernstein_product(d, d)
    (d_min, t_min, lower), (d_max, t_max, upper) = refine_extrema(  # type: ignore[misc]
        sq, edges[:-1], edges[1:], tol)
    return DistanceExtrema(d_min, t_min, d_max, t_max, lower, upper)


def distance_extrema(
    a: Trajectory, b: Trajectory, t0: float, t1: float, tol: float = 1e-6
) -> tuple[float, float, float, float]:
    """``(d_min, t_at_min, d_max, t_at_max)`` of ``||a(t) - b(t)||`` over ``[t0, t1]``.

    Distances [m] are attained values within ``tol`` [m] of the true extrema; times [s].
    See :func:`distance_extrema_bounds` for the rigorous bounds.
    """
    r = distance_extrema_bounds(a, b, t0, t1, tol)
    return r.d_min_m, r.t_min, r.d_max_m, r.t_max
