"""Bézier curves in R^n on a time interval (thesis Section 2.3).

A curve of degree ``m`` on ``[t0, t1]`` is ``w(t) = sum_k b_k B_k^m(u)`` with
``u = (t - t0) / T``, ``T = t1 - t0`` and the Bernstein polynomials
``B_k^m(u) = C(m, k) u^k (1 - u)^(m - k)`` (2.5)-(2.6). Everything here is exact to floating
point in the sense that it only uses convex combinations of control points (de Casteljau,
degree elevation, subdivision) or finite differences (hodographs); no monomial
conversion happens in this module.

The module is a thin class (:class:`BezierCurve`) over small pure functions on control-point
arrays, which :mod:`onboard.trajectories.trajectory` calls directly in its batched hot paths:

- :func:`bernstein_basis` - the basis matrix ``B[i, k] = B_k^m(u_i)``;
- :func:`split_points` - de Casteljau subdivision at a parameter;
- :func:`elevate_points` / :func:`elevation_matrix` - degree elevation;
- :func:`hodograph_points` - control points of the k-th time derivative;
- :func:`bernstein_product` - product (or inner product) of Bernstein polynomials, e.g.
  ``||d(u)||^2`` of degree ``2m``;
- :func:`refine_extrema` - branch-and-bound for the minimum and maximum of ``sqrt(f)`` for
  a non-negative Bernstein polynomial ``f`` (distances, norms of derivatives) to a tolerance.
"""

from __future__ import annotations

from functools import lru_cache
from math import comb, isfinite, sqrt

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: Upper limit on the branch-and-bound rounds of :func:`refine_extremum`. Each round halves
#: the parameter width, so 60 rounds resolve 2^-60 of an interval: below double precision of
#: any time in seconds, i.e. the cap only ends loops that could no longer make progress.
MAX_REFINE_ROUNDS = 60


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@lru_cache(maxsize=64)
def binomials(m: int) -> FloatArray:
    """Row ``C(m, k), k = 0..m`` as a read-only float array of shape ``(m + 1,)``."""
    if m < 0:
        raise ValueError(f"degree m must be >= 0, got {m}")
    return _readonly(np.array([comb(m, k) for k in range(m + 1)], dtype=float))


def bernstein_basis(m: int, u: ArrayLike) -> FloatArray:
    """Bernstein basis matrix ``B[i, k] = B_k^m(u_i)`` (2.6).

    Parameters
    ----------
    m : int
        Degree, ``m >= 0``.
    u : array_like, shape (N,)
        Curve parameters; values outside ``[0, 1]`` extrapolate the polynomial.

    Returns
    -------
    ndarray, shape (N, m + 1)
    """
    u = np.asarray(u, dtype=float).reshape(-1, 1)
    k = np.arange(m + 1)
    return binomials(m) * u**k * (1.0 - u) ** (m - k)


def de_casteljau(points: ArrayLike, u: float) -> FloatArray:
    """Point of the curve at parameter ``u`` by de Casteljau's algorithm, shape ``(n,)``."""
    b = np.array(points, dtype=float)
    for r in range(1, b.shape[0]):
        b[: b.shape[0] - r] = (1.0 - u) * b[: b.shape[0] - r] + u * b[1 : b.shape[0] - r + 1]
    return b[0]


def split_points(points: ArrayLike, u: float) -> tuple[FloatArray, FloatArray]:
    """Subdivide control points at parameter ``u`` (de Casteljau).

    Parameters
    ----------
    points : array_like, shape (m + 1, n)
    u : float
        Split parameter; ``0 < u < 1`` for a proper subdivision.

    Returns
    -------
    left, right : ndarray, shape (m + 1, n) each
        Control points of the curve on ``[0, u]`` and ``[u, 1]`` (each reparametrised to
        ``[0, 1]``); ``left[-1] == right[0]`` is the point at ``u``.
    """
    b = np.array(points, dtype=float)
    m = b.shape[0] - 1
    left = np.empty_like(b)
    right = np.empty_like(b)
    left[0] = b[0]
    right[m] = b[m]
    for r in range(1, m + 1):
        b = (1.0 - u) * b[:-1] + u * b[1:]
        left[r] = b[0]
        right[m - r] = b[-1]
    return left, right


@lru_cache(maxsize=64)
def elevation_matrix(m: int, r: int) -> FloatArray:
    """Matrix ``E`` of shape ``(m + r + 1, m + 1)`` with ``points_elevated = E @ points``.

    Raising the degree from ``m`` to ``m + r`` keeps the curve; the new control points are
    ``b'_i = sum_k C(m, k) C(r, i - k) / C(m + r, i) b_k`` (convex weights).
    """
    if m < 0 or r < 0:
        raise ValueError(f"degree m and elevation r must be >= 0, got m={m}, r={r}")
    e = np.zeros((m + r + 1, m + 1))
    for i in range(m + r + 1):
        for k in range(max(0, i - r), min(m, i) + 1):
            e[i, k] = comb(m, k) * comb(r, i - k) / comb(m + r, i)
    return _readonly(e)


def elevate_points(points: ArrayLike, r: int = 1) -> FloatArray:
    """Control points of the same curve at degree ``m + r``, shape ``(m + r + 1, n)``."""
    b = np.asarray(points, dtype=float)
    if r == 0:
        return b.copy()
    return elevation_matrix(b.shape[0] - 1, r) @ b


def hodograph_points(points: ArrayLike, duration: float, k: int = 1) -> FloatArray:
    """Control points of the k-th time derivative of a curve of duration ``T``.

    ``d^k w / dt^k`` has degree ``m - k`` and control points
    ``m! / (m - k)! * Delta^k b_i / T^k`` (method.md section 1). For ``k > m`` the derivative
    is identically zero and one zero control point is returned.

    Returns
    -------
    ndarray, shape (max(m - k, 0) + 1, n)
    """
    b = np.asarray(points, dtype=float)
    m = b.shape[0] - 1
    if k < 0:
        raise ValueError(f"derivative order k must be >= 0, got {k}")
    if k > m:
        return np.zeros((1, b.shape[1]))
    d = b
    for j in range(k):
        d = (m - j) * np.diff(d, axis=0) / duration
    return d


@lru_cache(maxsize=64)
def _product_weights(m: int, n: int) -> tuple[FloatArray, FloatArray]:
    """Weights ``C(m,i) C(n,j) / C(m+n, i+j)`` and the anti-diagonal summation matrix."""
    w = np.outer(binomials(m), binomials(n))
    s = np.zeros(((m + 1) * (n + 1), m + n + 1))
    for i in range(m + 1):
        for j in range(n + 1):
            w[i, j] /= comb(m + n, i + j)
            s[i * (n + 1) + j, i + j] = 1.0
    return _readonly(w), _readonly(s)


def bernstein_product(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Bernstein coefficients of a product of Bernstein polynomials.

    For scalar polynomials ``a`` (degree m, shape ``(m+1,)``) and ``b`` (degree n) this is
    the product of degree ``m + n``. For vector-valued curves (shapes ``(m+1, d)`` and
    ``(n+1, d)``) it is the inner product ``<a(u), b(u)>``, e.g. ``||d(u)||^2`` with
    ``a = b = d``. A leading batch axis is allowed: ``(P, m+1, d)`` and ``(P, n+1, d)``.

    ``c_l = sum_{i+j=l} C(m,i) C(n,j) / C(m+n,l) <a_i, b_j>``.

    Returns
    -------
    ndarray, shape (m + n + 1,) or (P, m + n + 1)
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.ndim == 1:
        a = a[:, None]
    if b.ndim == 1:
        b = b[:, None]
    batched = a.ndim == 3
    if not batched:
        a, b = a[None], b[None]
    m, n = a.shape[1] - 1, b.shape[1] - 1
    w, s = _product_weights(m, n)
    gram = np.einsum("pid,pjd->pij", a, b) * w
    c = gram.reshape(gram.shape[0], -1) @ s
    return c if batched else c[0]


#: Children per subdivision step of :func:`refine_extremum`. The Bernstein bound of a piece
#: converges quadratically in its width, so reaching a 1e-6 m gap needs the width reduced by
#: ~10^3-10^4: 3-4 rounds at fan-out 16 instead of ~13 halvings. Each round is one batched
#: matrix product, so fewer, wider rounds cost less (8, 16, 32 measured with
#: benchmarks/bench_bezier.py pairs: 16 was fastest, by ~10 %).
REFINE_FANOUT = 16


@lru_cache(maxsize=64)
def _subdivision_matrix(m: int, parts: int) -> FloatArray:
    """Matrix ``H`` of shape ``(m + 1, parts (m + 1))``: ``c @ H`` gives the coefficients on
    the ``parts`` equal sub-intervals of ``[0, 1]``, concatenated.

    Built by de Casteljau on the identity, so every column holds convex weights and the
    batched product is as stable as the scalar algorithm.
    """
    eye = np.eye(m + 1)
    cols = []
    rest = eye
    for i in range(parts - 1):
        # Split the remaining [i/parts, 1] at the relative position of (i+1)/parts.
        left, rest = split_points(rest, 1.0 / (parts - i))
        cols.append(left.T)
    cols.append(rest.T)
    return _readonly(np.hstack(cols))


def subdivide_points(points: ArrayLike, parts: int) -> FloatArray:
    """Control points of curve(s) cut into ``parts`` equal pieces.

    The union of the pieces' control polygons is a tighter hull of the same curve.

    Parameters
    ----------
    points : array_like, shape (m + 1, n) or (P, m + 1, n)
    parts : int, >= 1

    Returns
    -------
    ndarray, shape (parts, m + 1, n) or (P, parts, m + 1, n)
    """
    b = np.asarray(points, dtype=float)
    if parts < 1:
        raise ValueError(f"parts must be >= 1, got {parts}")
    k, n = b.shape[-2], b.shape[-1]
    if parts == 1:
        return b[..., None, :, :]
    sub = _subdivision_matrix(k - 1, parts).T @ b
    return sub.reshape(b.shape[:-2] + (parts, k, n))


def refine_extremum(
    coeffs: ArrayLike,
    t_lo: ArrayLike,
    t_hi: ArrayLike,
    tol: float,
    maximize: bool = False,
) -> tuple[float, float, float]:
    """Minimum or maximum of ``sqrt(f(t))`` for non-negative Bernstein polynomials ``f``.

    One side of :func:`refine_extrema`; returns ``(value, t_at, bound)`` as described there.
    """
    lo, hi = refine_extrema(coeffs, t_lo, t_hi, tol, find_min=not maximize, find_max=maximize)
    return hi if maximize else lo  # type: ignore[return-value]


def refine_extrema(
    coeffs: ArrayLike,
    t_lo: ArrayLike,
    t_hi: ArrayLike,
    tol: float,
    find_min: bool = True,
    find_max: bool = True,
) -> tuple[tuple[float, float, float] | None, tuple[float, float, float] | None]:
    """Minimum and maximum of ``sqrt(f(t))`` for non-negative Bernstein polynomials ``f``.

    Branch and bound over a batch of pieces, each a polynomial on its own time interval:
    the Bernstein coefficients of a piece bound it from below and above (convex hull), its
    end coefficients are exact values. A piece is dropped when its bound cannot beat the
    best attained value by more than ``tol`` in the ``sqrt`` metric (metres, for squared
    distances); the others are cut into ``REFINE_FANOUT`` parts (one matrix product for the
    whole batch) until none remains. The minimum search (on ``f``) and the maximum search
    (on ``-f``) share one batch, so each round costs one set of numpy calls for both.

    Parameters
    ----------
    coeffs : array_like, shape (P, K)
        Bernstein coefficients of ``f`` on each piece (degree ``K - 1``), ``f >= 0``.
    t_lo, t_hi : array_like, shape (P,)
        Time interval [s] of each piece.
    tol : float
        Tolerance of the results in units of ``sqrt(f)``, > 0.
    find_min, find_max : bool
        Which extrema to compute.

    Returns
    -------
    minimum, maximum : (value, t_at, bound) or None
        ``value = sqrt(f(t_at))`` is attained and within ``tol`` of the extremum; ``bound``
        is rigorous: ``bound <= true min <= value``, ``value <= true max <= bound``.
        ``None`` for an extremum not asked for.

    Notes
    -----
    Every dropped piece had its bound on the far side of the threshold
    ``(sqrt(best) -+ tol)^2``, and that threshold only moves towards the optimum, so the
    final threshold is the rigorous bound: ``value -+ tol`` (clamped at 0).
    """
    if not tol > 0.0:
        raise ValueError(f"tol must be > 0, got {tol}")
    c = np.asarray(coeffs, dtype=float)
    if c.ndim != 2 or c.shape[0] == 0:
        raise ValueError(f"coeffs must have shape (P, K) with P >= 1, got {c.shape}")
    signs = [1.0] * find_min + [-1.0] * find_max
    if not signs:
        return None, None
    # Rows [0, n_min) minimise f, rows [n_min, end) minimise -f.
    g = np.concatenate([sg * c for sg in signs])
    lo = np.tile(np.asarray(t_lo, dtype=float).ravel(), len(signs))
    width = np.tile(np.asarray(t_hi, dtype=float).ravel(), len(signs)) - lo
    n_min = c.shape[0] if find_min else 0
    k = c.shape[1]
    parts = REFINE_FANOUT
    sub = _subdivision_matrix(k - 1, parts)
    offsets = np.arange(parts) / parts
    best = [np.inf, np.inf]
    t_best = [float(lo[0]), float(lo[0])]
    leftover = [np.inf, np.inf]
    for _ in range(MAX_REFINE_ROUNDS):
        e0, e1 = g[:, 0], g[:, -1]
        ends = np.minimum(e0, e1)
        g_lo = g.min(axis=1)
        keep = np.zeros(g.shape[0], dtype=bool)
        for grp, (a, b) in enumerate(((0, n_min), (n_min, g.shape[0]))):
            if b <= a:
                continue
            j = a + int(ends[a:b].argmin())
            if ends[j] < best[grp]:
                best[grp] = float(ends[j])
                t_best[grp] = float(lo[j] if e0[j] <= e1[j] else lo[j] + width[j])
            if grp == 0:
                root = sqrt(max(best[0], 0.0)) - tol
                if root <= 0.0:
                    continue  # nothing is below 0, which is within tol of best: done
                thr = root * root
            else:
                thr = -((sqrt(max(-best[1], 0.0)) + tol) ** 2)
            keep[a:b] = g_lo[a:b] < thr
        if not keep.any():
            break
        n_min = int(keep[:n_min].sum()) * parts
        g = (g[keep] @ sub).reshape(-1, k)
        width = width[keep] / parts
        lo = (lo[keep][:, None] + width[:, None] * (offsets * parts)).ravel()
        width = np.repeat(width, parts)
    else:
        # Round cap reached (only for pathological input): keep the remaining hull.
        if n_min:
            leftover[0] = float(g[:n_min].min())
        if g.shape[0] > n_min:
            leftover[1] = float(g[n_min:].min())
    results: list[tuple[float, float, float] | None] = [None, None]
    if find_min:
        value = sqrt(max(best[0], 0.0))
        bound = max(value - tol, 0.0)
        if leftover[0] < np.inf:
            bound = min(bound, sqrt(max(leftover[0], 0.0)))
        results[0] = (value, t_best[0], bound)
    if find_max:
        value = sqrt(max(-best[1], 0.0))
        bound = value + tol
        if leftover[1] < np.inf:
            bound = max(bound, sqrt(max(-leftover[1], 0.0)))
        results[1] = (value, t_best[1], bound)
    return results[0], results[1]


class BezierCurve:
    """A Bézier curve ``w(t) = sum_k b_k B_k^m((t - t0) / (t1 - t0))`` in R^n (2.5).

    Immutable: the control points are copied into a read-only array.

    Parameters
    ----------
    points : array_like, shape (m + 1, n)
        Control points ``b_0..b_m`` [m for positions; the unit of the curve].
    t0, t1 : float
        Time interval [s], ``t0 < t1``.

    Notes
    -----
    :meth:`eval` evaluates the polynomial also outside ``[t0, t1]`` (extrapolation); the
    hold-at-the-ends behaviour of flight trajectories lives in
    :class:`onboard.trajectories.trajectory.Trajectory`.
    """

    __slots__ = ("_points", "_t0", "_t1")

    def __init__(self, points: ArrayLike, t0: float, t1: float) -> None:
        p = np.array(points, dtype=float)
        if p.ndim != 2 or p.shape[0] < 1 or p.shape[1] < 1:
            raise ValueError(f"points must have shape (m + 1, n), m >= 0, n >= 1; got {p.shape}")
        if not np.logical_and.reduce(np.isfinite(p), axis=None):  # .all(), less wrapping
            raise ValueError("points must be finite (no NaN/inf)")
        t0, t1 = float(t0), float(t1)
        if not (isfinite(t0) and isfinite(t1)):
            raise ValueError(f"t0, t1 must be finite, got t0={t0}, t1={t1}")
        if not t1 > t0:
            raise ValueError(f"t1 must be > t0, got t0={t0}, t1={t1}")
        self._points = _readonly(p)
        self._t0 = t0
        self._t1 = t1

    # -- read-only properties ------------------------------------------------------------
    @property
    def points(self) -> FloatArray:
        """Control points, shape ``(m + 1, n)`` (read-only)."""
        return self._points

    @property
    def t0(self) -> float:
        """Start time [s]."""
        return self._t0

    @property
    def t1(self) -> float:
        """End time [s]."""
        return self._t1

    @property
    def duration(self) -> float:
        """``T = t1 - t0`` [s]."""
        return self._t1 - self._t0

    @property
    def degree(self) -> int:
        """Degree ``m``."""
        return self._points.shape[0] - 1

    @property
    def dim(self) -> int:
        """Dimension ``n`` of the space."""
        return self._points.shape[1]

    # -- evaluation ----------------------------------------------------------------------
    def eval(self, t: ArrayLike) -> FloatArray:
        """Curve value at time(s) ``t`` [s].

        Returns shape ``(n,)`` for a scalar ``t`` and ``(len(t), n)`` for an array.
        """
        t_arr = np.asarray(t, dtype=float)
        u = (t_arr.reshape(-1) - self._t0) / self.duration
        out = bernstein_basis(self.degree, u) @ self._points
        return out[0] if t_arr.ndim == 0 else out

    def derivative(self, k: int = 1) -> BezierCurve:
        """k-th time derivative (hodograph) as a curve of degree ``max(m - k, 0)``."""
        return BezierCurve(hodograph_points(self._points, self.duration, k), self._t0, self._t1)

    def split(self, t: float) -> tuple[BezierCurve, BezierCurve]:
        """Subdivide at time ``t`` with ``t0 < t < t1``: curves on ``[t0, t]`` and ``[t, t1]``."""
        t = float(t)
        if not self._t0 < t < self._t1:
            raise ValueError(f"split time t must be in ({self._t0}, {self._t1}), got {t}")
        left, right = split_points(self._points, (t - self._t0) / self.duration)
        return BezierCurve(left, self._t0, t), BezierCurve(right, t, self._t1)

    def restrict(self, t_a: float, t_b: float) -> BezierCurve:
        """The same polynomial on the sub-interval ``[t_a, t_b]`` of ``[t0, t1]``."""
        if not self._t0 <= t_a < t_b <= self._t1:
            raise ValueError(
                f"need t0 <= t_a < t_b <= t1 = [{self._t0}, {self._t1}], got [{t_a}, {t_b}]"
            )
        pts = self._points
        if t_b < self._t1:
            pts = split_points(pts, (t_b - self._t0) / self.duration)[0]
        if t_a > self._t0:
            pts = split_points(pts, (t_a - self._t0) / (t_b - self._t0))[1]
        return BezierCurve(pts, t_a, t_b)

    def elevate(self, r: int = 1) -> BezierCurve:
        """The same curve at degree ``m + r`` (``r >= 0``)."""
        if r < 0:
            raise ValueError(f"elevation r must be >= 0, got {r}")
        return BezierCurve(elevate_points(self._points, r), self._t0, self._t1)

    def norm_bound(self, k: int = 0, tol: float | None = None) -> float:
        """Upper bound of ``max_t ||d^k w / dt^k||`` over ``[t0, t1]`` from control points.

        Parameters
        ----------
        k : int
            Derivative order (0 position, 1 velocity, 2 acceleration, ...).
        tol : float or None
            ``None``: the convex-hull bound ``min(max_i ||h_i||, sqrt(max_l c_l))`` of the
            hodograph ``h`` and of the Bernstein coefficients ``c`` of ``||h||^2``.
            A float: tightened by subdivision until the bound exceeds the true maximum by
            at most ``tol`` (same unit as the derivative).

        Returns
        -------
        float
            A guaranteed upper bound (never below the true maximum).
        """
        h = hodograph_points(self._points, self.duration, k)
        sq = bernstein_product(h, h)
        hull = min(float(np.sqrt((h * h).sum(axis=1)).max()), sqrt(max(float(sq.max()), 0.0)))
        if tol is None:
            return hull
        _, _, bound = refine_extremum(sq[None], [self._t0], [self._t1], tol, maximize=True)
        return min(hull, bound)

    # -- misc ----------------------------------------------------------------------------
    def __repr__(self) -> str:
        return f"BezierCurve(degree={self.degree}, dim={self.dim}, t=[{self._t0}, {self._t1}])"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, BezierCurve):
            return NotImplemented
        return (
            self._t0 == other._t0
            and self._t1 == other._t1
            and np.array_equal(self._points, other._points)
        )

    __hash__ = None  # type: ignore[assignment]  # value equality over an array: unhashable


def restrict_points_batch(points: FloatArray, u_a: FloatArray, u_b: FloatArray) -> FloatArray:
    """Control points of many curves restricted to parameter intervals ``[u_a, u_b]``.

    Batched de Casteljau: split each curve at ``u_b`` and keep the left part, then split that
    at ``u_a / u_b`` and keep the right part. Splitting at ``u = 1`` (or ``0``) returns the
    input points exactly, so whole segments pass through unchanged.

    Parameters
    ----------
    points : ndarray, shape (P, m + 1, n)
    u_a, u_b : ndarray, shape (P,)
        ``0 <= u_a < u_b <= 1``.

    Returns
    -------
    ndarray, shape (P, m + 1, n)
    """
    b = points
    m = b.shape[1] - 1
    ub = u_b[:, None, None]
    left = np.empty_like(b)
    left[:, 0] = b[:, 0]
    for r in range(1, m + 1):
        b = (1.0 - ub) * b[:, :-1] + ub * b[:, 1:]
        left[:, r] = b[:, 0]
    # u_b == 0 only for empty (held) pieces whose result the caller overwrites.
    v = (u_a / np.where(u_b > 0.0, u_b, 1.0))[:, None, None]
    b = left
    right = np.empty_like(b)
    right[:, m] = b[:, m]
    for r in range(1, m + 1):
        b = (1.0 - v) * b[:, :-1] + v * b[:, 1:]
        right[:, m - r] = b[:, -1]
    return right
