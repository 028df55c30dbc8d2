"""Piecewise trajectories, distance extrema and cylindrical trajectories.

References: per-segment de Casteljau on the hodograph (onboard.trajectories.bezier, itself checked
against naive sums in test_bezier.py), dense sampling, closed forms (straight-line passes,
uniform circular motion) and central differences.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.trajectories.bezier import BezierCurve, de_casteljau, hodograph_points
from onboard.trajectories.cylindrical import CylindricalTrajectory, phase_difference_deg, phase_of
from onboard.trajectories.trajectory import Trajectory, distance_extrema, distance_extrema_bounds

# Midpoint-Taylor evaluation vs de Casteljau, degree 9, points ~100 m: measured agreement
# ~1e-15 relative to the derivative's magnitude; 1e-11 relative leaves a wide margin while
# still catching any wrong coefficient (those show up at 1e-3 or worse).
EVAL_RTOL = 1e-11
# Distance tolerance handed to distance_extrema [m], the benchmark's value.
DIST_TOL = 1e-6
SETTINGS = settings(max_examples=25, deadline=None)


def random_trajectory(rng, segments=5, t0=0.0, t1=10.0, degree=9, scale=3.0, offset=0.0):
    times = np.linspace(t0, t1, segments + 1)
    pts = [rng.normal(size=(degree + 1, 3)) * scale + offset for _ in range(segments)]
    for i in range(1, segments):
        pts[i][0] = pts[i - 1][-1]
    return Trajectory.from_points(pts, times)


def reference_eval(traj, t, k):
    """Hold semantics + de Casteljau on the k-th hodograph of the containing segment."""
    if t < traj.t0:
        return np.zeros(traj.dim) if k else traj.segments[0].points[0]
    if t > traj.t1:
        return np.zeros(traj.dim) if k else traj.segments[-1].points[-1]
    seg = traj.segments[traj.segment_index(t)]
    return de_casteljau(hodograph_points(seg.points, seg.duration, k), (t - seg.t0) / seg.duration)


@SETTINGS
@given(st.integers(0, 2**32 - 1), st.integers(1, 6), st.integers(1, 11))
def test_eval_and_flat_outputs_match_de_casteljau(seed, segments, degree):
    rng = np.random.default_rng(seed)
    traj = random_trajectory(rng, segments, degree=degree, offset=100.0)
    t = np.concatenate([[-1.0, 0.0, 10.0, 11.0], traj.breakpoints, rng.uniform(-1, 11, 40)])
    for k in range(6):
        ref = np.array([reference_eval(traj, x, k) for x in t])
        scale = max(1.0, float(np.abs(ref).max()))
        np.testing.assert_allclose(traj.eval(t, k), ref, rtol=0, atol=EVAL_RTOL * scale)
        for x, r in zip(t[:10], ref[:10], strict=True):
            np.testing.assert_allclose(traj.eval(x, k), r, rtol=0, atol=EVAL_RTOL * scale)
            if k <= 4:
                np.testing.assert_allclose(traj.flat_outputs(x)[k], r, rtol=0,
                                           atol=EVAL_RTOL * scale)


def test_shapes_and_hold_outside_the_interval():
    rng = np.random.default_rng(1)
    traj = random_trajectory(rng, 3, t0=2.0, t1=5.0)
    assert traj.eval(3.0).shape == (3,)
    assert traj.eval([3.0, 4.0], 1).shape == (2, 3)
    assert traj.eval(np.array([])).shape == (0, 3)
    assert traj.flat_outputs(3.0).shape == (5, 3)
    np.testing.assert_array_equal(traj.eval(0.0), traj.segments[0].points[0])
    np.testing.assert_array_equal(traj.eval(9.0), traj.segments[-1].points[-1])
    before = traj.flat_outputs(1.0)
    after = traj.flat_outputs(6.0)
    np.testing.assert_array_equal(before[0], traj.segments[0].points[0])
    np.testing.assert_array_equal(after[0], traj.segments[-1].points[-1])
    assert np.all(before[1:] == 0.0) and np.all(after[1:] == 0.0)
    # unsorted times evaluate the same as sorted ones
    t = rng.uniform(1.0, 6.0, 50)
    order = np.argsort(t)
    np.testing.assert_array_equal(traj.eval(t)[order], traj.eval(t[order]))


def test_split_join_splice_round_trip():
    rng = np.random.default_rng(2)
    traj = random_trajectory(rng, 4, t0=0.0, t1=8.0)
    head, tail = traj.split(3.3)
    assert (head.t0, head.t1, tail.t0, tail.t1) == (0.0, 3.3, 3.3, 8.0)
    joined = head.join(tail)
    t = np.linspace(0.0, 8.0, 301)
    np.testing.assert_allclose(joined.eval(t), traj.eval(t), atol=1e-9)
    # the new join at 3.3 (between segments 1 and 2) is C-infinity; the random ones are C0
    assert np.all(joined.join_mismatch()[1] < 1e-9) and not joined.is_c4(1e-6)
    # split exactly at a breakpoint does not subdivide
    h2, t2 = traj.split(4.0)
    assert len(h2.segments) == 2 and len(t2.segments) == 2
    # splice a replanned tail
    new = Trajectory.hover(traj.eval(5.0), 5.0, 9.0)
    spliced = traj.splice(new)
    assert spliced.t0 == 0.0 and spliced.t1 == 9.0
    np.testing.assert_allclose(spliced.eval(2.0), traj.eval(2.0), atol=1e-12)
    np.testing.assert_allclose(spliced.eval(7.0), new.eval(7.0), atol=1e-12)
    gap = traj.splice(Trajectory.hover([0.0, 0.0, 0.0], 9.0, 10.0))
    np.testing.assert_allclose(gap.eval(8.5), traj.eval(8.0), atol=1e-12)
    with pytest.raises(ValueError, match="join"):
        head.join(Trajectory.hover([0, 0, 0], 4.0, 5.0))


def test_pieces_are_the_segments_of_split_and_array_eval_matches_scalar_eval():
    rng = np.random.default_rng(5)
    traj = random_trajectory(rng, 14, t0=0.0, t1=14.0)
    for t in (0.5, 3.0, 9.25, 13.999):
        head, tail = traj.pieces(t)
        h, tl = traj.split(t)
        for mine, theirs in ((head, h.segments), (tail, tl.segments)):
            assert len(mine) == len(theirs)
            for a, b in zip(mine, theirs, strict=True):
                assert (a.t0, a.t1) == (b.t0, b.t1)
                assert np.array_equal(a.points, b.points)
    with pytest.raises(ValueError, match="split time"):
        traj.pieces(14.0)
    # A few unsorted times in a long trajectory (the planner's shadows), each segment's
    # run of times one product: every time as its own scalar evaluation gives.
    ts = np.array([9.3, 0.2, 9.31, 13.9, 0.2, -1.0, 15.0, 4.0])
    for order in (0, 1, 2):
        got = traj.eval(ts, order)
        want = np.array([traj.eval(float(t), order) for t in ts])
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_is_c4_detects_a_kink_in_each_order():
    rng = np.random.default_rng(4)
    traj = random_trajectory(rng, 1, t0=0.0, t1=2.0)
    left, right = traj.split(1.0)
    assert left.join(right).is_c4(1e-9)
    for k in range(5):
        pts = right.segments[0].points.copy()
        pts[k] += 1e-3  # moves the k-th end derivative and no lower one
        kinked = left.join(Trajectory([BezierCurve(pts, 1.0, 2.0)]))
        mismatch = kinked.join_mismatch()[0]
        assert not kinked.is_c4(1e-6)
        assert np.all(mismatch[:k] < 1e-9) and mismatch[k] > 1e-6


def test_dict_round_trip_through_json():
    rng = np.random.default_rng(5)
    traj = random_trajectory(rng, 3)
    back = Trajectory.from_dict(json.loads(json.dumps(traj.to_dict())))
    assert back == traj
    cyl = CylindricalTrajectory(Trajectory.hover([0.1, 2.0], 0.0, 1.0), 3.0, [1.0, 2.0, 0.0])
    back_cyl = CylindricalTrajectory.from_dict(json.loads(json.dumps(cyl.to_dict())))
    np.testing.assert_array_equal(back_cyl.flat_outputs(0.5), cyl.flat_outputs(0.5))
    with pytest.raises(ValueError, match="malformed"):
        Trajectory.from_dict({"segments": [{"t0": 0.0}]})


def test_bad_input_raises():
    c = BezierCurve([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], 0.0, 1.0)
    with pytest.raises(ValueError, match="contiguous"):
        Trajectory([c, BezierCurve([[1.0, 0.0, 0.0]] * 2, 1.5, 2.0)])
    with pytest.raises(ValueError, match="dimension"):
        Trajectory([c, BezierCurve([[1.0, 0.0]] * 2, 1.0, 2.0)])
    with pytest.raises(ValueError, match="at least one"):
        Trajectory([])
    traj = Trajectory([c])
    with pytest.raises(ValueError, match="finite"):
        traj.eval(np.nan)
    with pytest.raises(ValueError, match="finite"):
        traj.eval([0.0, np.nan])
    with pytest.raises(ValueError, match="finite"):
        traj.flat_outputs(np.nan)
    with pytest.raises(ValueError, match="times"):
        Trajectory.from_points([c.points], [0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="t1 >= t0"):
        distance_extrema(traj, traj, 1.0, 0.0)
    with pytest.raises(ValueError, match="tol"):
        distance_extrema(traj, traj, 0.0, 1.0, tol=0.0)


def _line(p0, v, t0, t1, degree=9):
    """Straight line p0 + v (t - t0) as a degree-9 segment (evenly spaced points)."""
    k = np.arange(degree + 1)[:, None] / degree
    return Trajectory([BezierCurve(np.asarray(p0) + k * np.asarray(v) * (t1 - t0), t0, t1)])


def test_distance_extrema_closed_form_pass():
    # a(t) = (t, 0, 0), b(t) = (0, 1, 0): s(t) = sqrt(t^2 + 1), min 1 at t = 0,
    # max sqrt(1 + 4) at t = -2 on the window [-2, 1].
    a = _line([-3.0, 0.0, 0.0], [1.0, 0.0, 0.0], -3.0, 3.0)
    b = Trajectory.hover([0.0, 1.0, 0.0], -3.0, 3.0, degree=3)
    d_min, t_min, d_max, t_max = distance_extrema(a, b, -2.0, 1.0, DIST_TOL)
    assert d_min == pytest.approx(1.0, abs=DIST_TOL)
    assert t_min == pytest.approx(0.0, abs=2e-3)  # s - 1 ~ t^2/2 <= tol  =>  |t| <~ 1.4e-3
    assert d_max == pytest.approx(math.sqrt(5.0), abs=1e-12) and t_max == -2.0


def test_distance_extrema_outside_trajectory_range_uses_hold():
    # b ends at t = 1 at (1, 0, 0) and holds; a passes through (1, 0, 0) at t = 2.
    a = _line([0.0, 0.0, 0.0], [0.5, 0.0, 0.0], 0.0, 4.0)
    b = _line([0.0, 1.0, 0.0], [1.0, -1.0, 0.0], 0.0, 1.0)
    d_min, t_min, _, _ = distance_extrema(a, b, 0.0, 4.0, DIST_TOL)
    assert d_min == pytest.approx(0.0, abs=DIST_TOL) and t_min == pytest.approx(2.0, abs=2e-3)


@SETTINGS
@given(st.integers(0, 2**32 - 1), st.integers(1, 5), st.integers(1, 5), st.integers(3, 9))
def test_distance_extrema_against_dense_sampling(seed, sa, sb, degree):
    rng = np.random.default_rng(seed)
    a = random_trajectory(rng, sa, 0.0, 10.0)
    b = random_trajectory(rng, sb, 0.4, 10.4, degree=degree, offset=4.0)
    t0, t1 = rng.uniform(-1.0, 2.0), rng.uniform(8.0, 11.0)
    r = distance_extrema_bounds(a, b, t0, t1, DIST_TOL)
    t = np.linspace(t0, t1, 20001)
    s = np.linalg.norm(a.eval(t) - b.eval(t), axis=1)
    # Sampling misses an extremum by at most max|s'| * dt / 2 <= max||a' - b'|| * dt / 2.
    gap = (a.max_norm_bound(1) + b.max_norm_bound(1)) * (t[1] - t[0]) / 2
    assert r.d_min_lower_m <= s.min() + 1e-12
    # attained values: within tol of the true extremum, which dense sampling brackets
    assert s.min() - gap <= r.d_min_m <= s.min() + DIST_TOL
    assert r.d_max_upper_m >= s.max() - 1e-12
    assert s.max() - DIST_TOL <= r.d_max_m <= s.max() + gap
    assert r.d_min_m - r.d_min_lower_m <= DIST_TOL * (1 + 1e-9)
    # the reported times are where the reported values are attained
    assert np.linalg.norm(a.eval(r.t_min) - b.eval(r.t_min)) == pytest.approx(r.d_min_m, abs=1e-9)
    assert np.linalg.norm(a.eval(r.t_max) - b.eval(r.t_max)) == pytest.approx(r.d_max_m, abs=1e-9)


def test_max_norm_bound_bounds_sampled_speed():
    rng = np.random.default_rng(6)
    traj = random_trajectory(rng, 4)
    t = np.linspace(0.0, 10.0, 5001)
    for k in range(3):
        dense = np.linalg.norm(traj.eval(t, k), axis=1).max()
        assert traj.max_norm_bound(k) >= dense - 1e-9
        tight = traj.max_norm_bound(k, tol=1e-3)
        assert dense - 1e-9 <= tight <= traj.max_norm_bound(k) + 1e-12
    window = traj.max_norm_bound(1, 2.5, 3.5)
    sampled = np.linalg.norm(traj.eval(np.linspace(2.5, 3.5, 501), 1), axis=1).max()
    assert window >= sampled - 1e-9  # the window edge is a control point: equal up to rounding


def test_cylindrical_uniform_circle_closed_form():
    # phi = omega t, z const: |v| = r w, |a| = r w^2, |j| = r w^3, |s| = r w^4, the
    # k-th derivative is the position offset rotated by k * 90 degrees.
    r, omega, z = 2.0, 0.7, 5.0
    pz = _line([0.0, z], [omega, 0.0], 0.0, 10.0)
    cyl = CylindricalTrajectory(pz, r, [1.0, -1.0])
    for t in (0.0, 1.3, 7.7):
        f = cyl.flat_outputs(t)
        phi = omega * t
        for k in range(5):
            ang = phi + k * math.pi / 2
            ref = r * omega**k * np.array([math.cos(ang), math.sin(ang), 0.0])
            if k == 0:
                ref += [1.0, -1.0, z]
            np.testing.assert_allclose(f[k], ref, atol=1e-12)
        np.testing.assert_allclose(cyl.eval([t], 2)[0], f[2], atol=1e-12)


def test_cylindrical_chain_rule_matches_central_differences():
    rng = np.random.default_rng(7)
    pts = np.column_stack([np.cumsum(rng.uniform(0.0, 0.4, 10)), rng.uniform(1.0, 3.0, 10)])
    cyl = CylindricalTrajectory(Trajectory([BezierCurve(pts, 0.0, 4.0)]), 1.5, [0.0, 0.0, 9.0])
    h = 1e-5
    for t in (0.5, 2.0, 3.3):
        for k in range(1, 5):
            fd = (cyl.eval(t + h, k - 1) - cyl.eval(t - h, k - 1)) / (2 * h)
            # truncation ~ h^2/6 |p^(k+2)| with |p^(k+2)| < 1e3 here; rounding ~ 1e-16 |p| / h
            np.testing.assert_allclose(cyl.eval(t, k), fd, rtol=0, atol=1e-6)


def test_cylindrical_flat_outputs_at_one_time_are_the_array_path_to_the_bit():
    """flat_outputs(t) runs the circle's chain rule on floats (the lockstep's hot path) and
    eval(t, k) only the orders up to k: both must give the numbers of the array path (every
    order at once) on the same phase rows, bit for bit, in and outside the span and on a
    memoised repeat. (The phase rows themselves differ in the last bit between
    Trajectory.flat_outputs and Trajectory.eval on arrays: x**j against repeated products.)"""
    rng = np.random.default_rng(11)
    pts = np.column_stack([np.cumsum(rng.uniform(-0.6, 0.9, 12)), rng.uniform(1.0, 3.0, 12)])
    cyl = CylindricalTrajectory(Trajectory([BezierCurve(pts, 0.0, 4.0)]), 1.7, [0.3, -2.0])
    ts = np.concatenate([rng.uniform(-1.0, 5.0, 400), [0.0, 4.0]])
    for t in ts.tolist():
        # Per time: a batched matrix product's sums need not be a single one's.
        full = cyl._cartesian(np.stack([cyl.phase_z.eval([t], k) for k in range(5)]))
        rows = cyl._cartesian(cyl.phase_z.flat_outputs(t)[:, None, :])[:, 0, :]
        for _ in range(2):  # the second call is the memo's
            assert np.array_equal(cyl.flat_outputs(t), rows), t
        for k in range(5):
            assert np.array_equal(cyl.eval(t, k), full[k, 0]), (t, k)


def test_phase_of_follows_the_cases_of_2_3():
    c = [1.0, 1.0, 0.0]
    assert phase_of([2.0, 1.0, 0.0], c) == 0.0
    assert phase_of([1.0, 2.0, 5.0], c) == pytest.approx(math.pi / 2)
    assert phase_of([1.0, 0.0, 0.0], c) == pytest.approx(-math.pi / 2)
    assert phase_of([0.0, 1.0, 0.0], c) == pytest.approx(math.pi)  # x' < 0, y' = 0: +180 deg
    assert phase_of([0.0, 2.0, 0.0], c) == pytest.approx(3 * math.pi / 4)
    assert phase_of([0.0, 0.0, 0.0], c) == pytest.approx(-3 * math.pi / 4)
    np.testing.assert_allclose(phase_of(np.array([[2.0, 1.0], [1.0, 2.0]]), c), [0, math.pi / 2])
    with pytest.raises(ValueError, match="undefined"):
        phase_of([1.0, 1.0, 3.0], c)


def test_phase_difference_is_mod_360():
    assert phase_difference_deg(math.pi, 0.0) == pytest.approx(180.0)
    assert phase_difference_deg(0.0, math.pi / 2) == pytest.approx(270.0)
    assert phase_difference_deg(-math.pi / 2, math.pi / 2) == pytest.approx(180.0)
    assert phase_difference_deg(4 * math.pi + 0.1, 0.0) == pytest.approx(math.degrees(0.1))
    assert phase_difference_deg(-1e-18, 0.0) < 360.0
    np.testing.assert_allclose(phase_difference_deg(np.array([0.0, 1.0]), 0.0),
                               [0.0, math.degrees(1.0)])


def test_hodograph_pieces_cover_exactly_the_window():
    rng = np.random.default_rng(8)
    traj = random_trajectory(rng, 4, t0=0.0, t1=8.0)
    for t_a, t_b in ((0.0, 8.0), (1.0, 1.5), (1.0, 5.0), (2.0, 5.5), (-1.0, 3.0), (7.5, 9.0)):
        for k in (0, 1, 2):
            pieces = traj.hodograph_pieces(k, t_a, t_b)
            lo, hi = max(t_a, 0.0), min(t_b, 8.0)
            # first/last control points are the derivative at the window edges (hull is tight)
            np.testing.assert_allclose(pieces[0, 0], traj.eval(lo, k), atol=1e-9)
            np.testing.assert_allclose(pieces[-1, -1], traj.eval(hi, k), atol=1e-9)
            # every sampled value lies in the box of the control points (a necessary hull test)
            v = traj.eval(np.linspace(lo, hi, 301), k)
            box_lo, box_hi = pieces.min(axis=(0, 1)), pieces.max(axis=(0, 1))
            assert np.all(v >= box_lo - 1e-9) and np.all(v <= box_hi + 1e-9)
    assert traj.hodograph_pieces(1, 9.0, 10.0).shape[0] == 0
    # a window ending on a breakpoint takes the left segment only (its left limit)
    assert traj.hodograph_pieces(1, 2.0, 6.0).shape[0] == 2
    np.testing.assert_allclose(traj.start_flat_outputs(), traj.flat_outputs(0.0), atol=1e-9)


def test_flat_outputs_many_is_flat_outputs_at_each_time():
    """The many-times form gives each time's flat outputs to the bit, holds included."""
    rng = np.random.default_rng(3)
    bp = np.cumsum(rng.uniform(0.5, 2.0, size=7)) - 1.0
    traj = Trajectory([BezierCurve(rng.normal(size=(10, 3)) * 4.0, a, b)
                       for a, b in zip(bp[:-1], bp[1:], strict=True)])
    ts = np.concatenate([[traj.t0 - 1.0, traj.t0, traj.t1, traj.t1 + 2.0],
                         rng.uniform(traj.t0, traj.t1, size=300), traj.breakpoints]).tolist()
    got = traj.flat_outputs_many(ts, np.empty((len(ts), 5, 3)))
    for t, g in zip(ts, got, strict=True):
        assert np.array_equal(g, traj.flat_outputs(t)), t
    # Into a strided view (the spans' per-agent slice) and into rows that reshape only as
    # a copy (time-major transposed): the same bits, written where they were asked for.
    for out in (np.full((len(ts), 2, 5, 3), np.nan)[:, 1],
                np.full((3, 5, len(ts)), np.nan).transpose(2, 1, 0)):
        assert np.array_equal(traj.flat_outputs_many(ts, out), got)
        assert np.array_equal(out, got)
    with pytest.raises(ValueError, match="finite"):
        traj.flat_outputs_many([0.0, math.nan], np.empty((2, 5, 3)))
