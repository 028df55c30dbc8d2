"""Bézier maths against slow, independent references (thesis Section 2.3).

References used here share no code with onboard.trajectories.bezier:
- ``_naive_point``: the Bernstein sum (2.5)-(2.6) in plain Python floats with math.comb;
- ``_slow_casteljau``: textbook recursive de Casteljau on Python lists;
- central finite differences for derivatives;
- closed forms (u^3, (u - c)^2 + r^2).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.trajectories.bezier import (
    BezierCurve,
    bernstein_basis,
    bernstein_product,
    de_casteljau,
    elevate_points,
    hodograph_points,
    refine_extrema,
    refine_extremum,
    restrict_points_batch,
    split_points,
)

# Evaluation of a degree <= 12 curve with control points of magnitude <= 100: the two
# algorithms differ by rounding only; 1e-12 relative to the point scale leaves ~100 ulps.
EVAL_RTOL = 1e-12
# Central differences with step H have truncation error ~ H^2/6 |w'''|; with H = 1e-5 on
# curves of unit duration and points <= 100 that is < 1e-6, rounding ~ eps*100/H ~ 1e-9.
FD_STEP = 1e-5
FD_ATOL = 1e-5

SETTINGS = settings(max_examples=60, deadline=None)


def _naive_point(points, u):
    m = len(points) - 1
    return [
        sum(math.comb(m, k) * u**k * (1 - u) ** (m - k) * points[k][d] for k in range(m + 1))
        for d in range(len(points[0]))
    ]


def _slow_casteljau(points, u):
    if len(points) == 1:
        return list(points[0])
    inner = [[(1 - u) * a + u * b for a, b in zip(p, q, strict=True)]
             for p, q in zip(points[:-1], points[1:], strict=True)]
    return _slow_casteljau(inner, u)


@st.composite
def curves(draw, max_degree=12, max_dim=3):
    m = draw(st.integers(0, max_degree))
    n = draw(st.integers(1, max_dim))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    t0 = draw(st.floats(-100.0, 100.0))
    duration = draw(st.floats(0.05, 20.0))
    return BezierCurve(rng.uniform(-100.0, 100.0, size=(m + 1, n)), t0, t0 + duration)


@SETTINGS
@given(curves(), st.floats(0.0, 1.0))
def test_eval_matches_naive_bernstein_sum_and_de_casteljau(c, u):
    t = c.t0 + u * c.duration
    scale = 100.0
    got = c.eval(t)
    ref_sum = np.array(_naive_point(c.points.tolist(), u))
    ref_dc = np.array(_slow_casteljau(c.points.tolist(), u))
    np.testing.assert_allclose(got, ref_sum, rtol=0, atol=EVAL_RTOL * scale * 2 ** c.degree)
    np.testing.assert_allclose(got, ref_dc, rtol=0, atol=EVAL_RTOL * scale)
    np.testing.assert_allclose(de_casteljau(c.points, u), ref_dc, rtol=0, atol=EVAL_RTOL * scale)


def test_eval_shapes_and_end_interpolation():
    c = BezierCurve([[0.0, 1.0], [2.0, 3.0], [4.0, -1.0]], 1.0, 3.0)
    assert c.eval(2.0).shape == (2,)
    assert c.eval([1.0, 2.0, 3.0]).shape == (3, 2)
    np.testing.assert_array_equal(c.eval(1.0), [0.0, 1.0])
    np.testing.assert_array_equal(c.eval(3.0), [4.0, -1.0])
    assert (c.degree, c.dim, c.duration) == (2, 2, 2.0)


def test_basis_is_a_partition_of_unity():
    u = np.linspace(0.0, 1.0, 101)
    for m in (0, 1, 5, 9, 18):
        b = bernstein_basis(m, u)
        assert np.all(b >= 0.0)
        np.testing.assert_allclose(b.sum(axis=1), 1.0, rtol=0, atol=1e-14)


def test_derivative_closed_form_cubic():
    # u^3 on [0, 2] (t = 2u): control points (0, 0, 0, 1); d/dt (t/2)^3 = 3 t^2 / 8.
    c = BezierCurve([[0.0], [0.0], [0.0], [1.0]], 0.0, 2.0)
    t = np.linspace(0.0, 2.0, 7)
    np.testing.assert_allclose(c.derivative(1).eval(t)[:, 0], 3 * t**2 / 8, atol=1e-14)
    np.testing.assert_allclose(c.derivative(2).eval(t)[:, 0], 6 * t / 8, atol=1e-14)
    np.testing.assert_allclose(c.derivative(3).eval(t)[:, 0], 6 / 8, atol=1e-14)
    zero = c.derivative(4)
    assert zero.degree == 0 and np.all(zero.points == 0.0)


@SETTINGS
@given(curves(max_degree=9), st.floats(0.05, 0.95), st.integers(1, 3))
def test_derivative_matches_central_differences(c, u, k):
    t = c.t0 + u * c.duration
    lower = c.derivative(k - 1)
    h = FD_STEP * c.duration
    fd = (lower.eval(t + h) - lower.eval(t - h)) / (2 * h)
    # Scale the tolerance by the size of the next derivative (truncation) and of the lower one
    # (rounding), both from the convex hull so the test cannot silently pass.
    trunc = c.derivative(k + 2).norm_bound() * h * h / 6
    # rounding: of the values (eps |w^(k-1)|) and of the abscissae t +- h (eps |t| |w^(k)|)
    eps = np.finfo(float).eps
    rnd = 10 * eps * (lower.norm_bound() + c.derivative(k).norm_bound() * (abs(t) + 1)) / h
    np.testing.assert_allclose(c.derivative(k).eval(t), fd, rtol=0, atol=FD_ATOL + trunc + rnd)


@SETTINGS
@given(curves(), st.floats(0.01, 0.99), st.floats(0.0, 1.0))
def test_split_reproduces_the_curve(c, us, u):
    t_split = c.t0 + us * c.duration
    left, right = c.split(t_split)
    assert left.t1 == right.t0 == t_split
    np.testing.assert_allclose(left.eval(c.t0 + u * (t_split - c.t0)),
                               c.eval(c.t0 + u * (t_split - c.t0)), atol=1e-9)
    np.testing.assert_allclose(right.eval(t_split + u * (c.t1 - t_split)),
                               c.eval(t_split + u * (c.t1 - t_split)), atol=1e-9)
    np.testing.assert_array_equal(left.points[-1], right.points[0])


@SETTINGS
@given(curves(max_degree=9), st.integers(0, 4), st.floats(0.0, 1.0))
def test_elevate_keeps_the_curve(c, r, u):
    e = c.elevate(r)
    t = c.t0 + u * c.duration
    assert e.degree == c.degree + r
    np.testing.assert_allclose(e.eval(t), c.eval(t), rtol=0, atol=EVAL_RTOL * 100 * 8)
    np.testing.assert_array_equal(elevate_points(c.points, 0), c.points)


@SETTINGS
@given(curves(max_degree=9), st.floats(0.0, 0.9), st.floats(0.05, 1.0), st.floats(0.0, 1.0))
def test_restrict_single_and_batched(c, a, w, u):
    ua = a
    ub = min(1.0, a + w)
    ta, tb = c.t0 + ua * c.duration, c.t0 + ub * c.duration
    if not tb > ta:
        return
    r = c.restrict(ta, tb)
    np.testing.assert_allclose(r.eval(ta + u * (tb - ta)), c.eval(ta + u * (tb - ta)), atol=1e-9)
    batched = restrict_points_batch(c.points[None], np.array([ua]), np.array([ub]))[0]
    np.testing.assert_allclose(batched, r.points, atol=1e-9)


def test_split_at_one_returns_the_points_exactly():
    rng = np.random.default_rng(3)
    p = rng.normal(size=(10, 3))
    left, right = split_points(p, 1.0)
    np.testing.assert_array_equal(left, p)
    np.testing.assert_array_equal(
        restrict_points_batch(p[None], np.array([0.0]), np.array([1.0]))[0], p
    )


@SETTINGS
@given(curves(max_degree=9), st.floats(0.0, 1.0))
def test_bernstein_product_is_inner_product(c, u):
    other = BezierCurve(np.flip(c.points, axis=0) + 1.0, c.t0, c.t1).elevate(2)
    prod = bernstein_product(c.points, other.points)
    t = c.t0 + u * c.duration
    ref = float(np.dot(c.eval(t), other.eval(t)))
    got = float(bernstein_basis(len(prod) - 1, [u])[0] @ prod)
    assert got == pytest.approx(ref, abs=1e-7 * (1 + abs(ref)))


def test_bernstein_product_scalar_closed_form():
    # (1 - u) * u = u - u^2: degree-2 coefficients (0, 1/2, 0).
    np.testing.assert_allclose(bernstein_product([1.0, 0.0], [0.0, 1.0]), [0.0, 0.5, 0.0])


@SETTINGS
@given(curves(max_degree=9), st.integers(0, 3))
def test_norm_bound_is_an_upper_bound_and_tightens(c, k):
    t = np.linspace(c.t0, c.t1, 4001)
    deriv = c.derivative(k)
    dense = float(np.linalg.norm(deriv.eval(t), axis=1).max())
    hull = c.norm_bound(k)
    assert hull >= dense - 1e-9 * max(1.0, dense)
    tol = 1e-3 * max(1.0, dense)
    tight = c.norm_bound(k, tol=tol)
    # Dense sampling misses the true max by at most max||w^(k+1)|| * spacing / 2.
    sampling_gap = c.norm_bound(k + 1) * (t[1] - t[0]) / 2
    assert dense - 1e-9 * max(1.0, dense) <= tight <= hull + 1e-12
    assert tight <= dense + tol + sampling_gap + 1e-9 * max(1.0, dense)


def test_refine_extremum_closed_form():
    # f(u) = (u - 0.3)^2 + 0.25 on [0, 1], as a quadratic in Bernstein form:
    # f(0) = 0.34, f(1) = 0.74, middle coefficient f(0) + f'(0)/2 = 0.34 - 0.3 = 0.04.
    coeffs = np.array([[0.34, 0.04, 0.74]])
    value, t_at, bound = refine_extremum(coeffs, [0.0], [1.0], 1e-9)
    assert value == pytest.approx(0.5, abs=1e-9)
    assert t_at == pytest.approx(0.3, abs=1e-4)
    assert bound <= 0.5 <= value
    value, t_at, bound = refine_extremum(coeffs, [0.0], [1.0], 1e-9, maximize=True)
    assert value == pytest.approx(math.sqrt(0.74)) and t_at == 1.0 and bound >= value


@pytest.mark.parametrize(
    "points, t0, t1, match",
    [
        ([[np.nan, 0.0]], 0.0, 1.0, "finite"),
        ([1.0, 2.0], 0.0, 1.0, "shape"),
        ([[0.0], [1.0]], 1.0, 1.0, "t1 must be > t0"),
        ([[0.0], [1.0]], 0.0, np.inf, "finite"),
    ],
)
def test_bad_input_raises(points, t0, t1, match):
    with pytest.raises(ValueError, match=match):
        BezierCurve(points, t0, t1)


def test_bad_operations_raise():
    c = BezierCurve([[0.0], [1.0]], 0.0, 1.0)
    with pytest.raises(ValueError, match="split time"):
        c.split(1.0)
    with pytest.raises(ValueError, match="elevation"):
        c.elevate(-1)
    with pytest.raises(ValueError, match="order"):
        hodograph_points(c.points, 1.0, -1)
    with pytest.raises(ValueError, match="tol"):
        refine_extremum([[1.0, 1.0]], [0.0], [1.0], 0.0)


def test_curve_is_immutable():
    c = BezierCurve([[0.0], [1.0]], 0.0, 1.0)
    with pytest.raises(ValueError):
        c.points[0, 0] = 5.0


def test_refine_extrema_both_and_neither():
    coeffs = np.array([[0.34, 0.04, 0.74]])  # (u - 0.3)^2 + 0.25, see the closed form above
    lo, hi = refine_extrema(coeffs, [0.0], [1.0], 1e-9)
    assert lo[0] == pytest.approx(0.5, abs=1e-9) and hi[0] == pytest.approx(math.sqrt(0.74))
    assert refine_extrema(coeffs, [0.0], [1.0], 1e-9, find_min=False, find_max=False) == (
        None, None)
    only_max = refine_extrema(coeffs, [0.0], [1.0], 1e-9, find_min=False)
    assert only_max[0] is None and only_max[1] == hi
