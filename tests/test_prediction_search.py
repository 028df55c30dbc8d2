"""The crossing search's plain-float sets: the same numbers as predict's, built only when used.

first_crossing decides its windows from centres and semi-axis bounds held as floats and
builds an Ellipsoid only where Newton's distance is needed (issue 14, reception steps).
These tests pin that its sets are predict's bit for bit, that its answers are those of the
search written with predict/predict_over, and that far windows build no ellipsoid at all.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from onboard.units import prediction as pred
from onboard.units.prediction import (
    MotionLimits,
    StandOnSample,
    first_crossing,
    predict,
    predict_over,
)


def _cases(n: int, seed: int = 3):
    rng = np.random.default_rng(seed)
    for k in range(n):
        if k % 7 == 0:
            limits = MotionLimits.planar(2.0, 1.5)
        else:
            limits = MotionLimits(rng.uniform(1, 5), rng.uniform(1, 6), -rng.uniform(0.5, 4),
                                  rng.uniform(0.5, 4))
        t_lo, t_hi = sorted(rng.uniform(0.0, 0.5, 2))
        sample = StandOnSample(rng.normal(0, 5, 3), rng.normal(0, 2, 3), t_lo, t_hi,
                               rng.uniform(0, 0.3) * (k % 3 > 0), rng.uniform(0, 0.3) * (k % 5 > 0))
        yield k, rng, limits, sample


def _light_set(sample, limits, tau_lo, tau_hi) -> list[tuple]:
    """The crossing search's members as ``(centre, a_lo, a_hi, terms)``, predict's order."""
    k = pred._light_consts(sample, limits)
    c, m0, m1, ball = pred._light_members(k, tau_lo, tau_hi)
    return [(c, m0[6], m0[7], m0), (c, m1[6], m1[7], m1), (k[0:3], ball[6], ball[7], ball)]


def test_light_sets_are_predicts_bit_for_bit():
    for _, rng, limits, sample in _cases(300):
        t = sample.t_hi_s + rng.uniform(0.0, 5.0)
        for light, ref in ((_light_set(sample, limits, *pred._elapsed(sample, t)),
                            predict(sample, limits, t)),
                           (_light_set(sample, limits, *pred._elapsed_over(sample, t, t + 0.3)),
                            predict_over(sample, limits, t, t + 0.3))):
            assert len(light) == len(ref.ellipsoids)
            for (c, lo, hi, terms), e in zip(light, ref.ellipsoids, strict=True):
                built = pred._member_ellipsoid(np.array(c), terms)
                assert np.array_equal(built.center, e.center)
                assert np.array_equal(built.shape, e.shape)
                assert (lo, hi) == e._bounds()


def _reference_first_crossing(sample, limits, path, t0, t1, dt_s, lower_m, upper_m, dt_max_s):
    """The search on predict/predict_over's InclusionSets (as first written)."""
    dt_max = max(dt_max_s, dt_s)
    v0 = float(np.linalg.norm(sample.velocity_mps))
    check_lo, check_hi = math.isfinite(lower_m), math.isfinite(upper_m)
    t = t0
    while t < t1 - 1e-12:
        w, v_path, err = path(t)
        s = predict(sample, limits, t)
        margin = math.inf
        if check_lo:
            margin = max(e.min_distance_lower(w) for e in s.ellipsoids) - lower_m
        if check_hi:
            margin = min(margin, upper_m - s.max_distance(w))
        rate = limits.v_max_mps + v0 + limits.a_norm_max_mps2 * (t - sample.t_lo_s)
        length = min(max(margin / (rate + v_path), dt_s), dt_max, t1 - t)
        while True:
            tb = t + length
            w, v_path, err = path(0.5 * (t + tb))
            sw = predict_over(sample, limits, t, tb)
            slack = 0.5 * length * v_path + err
            if ((not check_lo or sw.min_distance_exceeds(w, lower_m + slack))
                    and (not check_hi or sw.max_distance(w) + slack < upper_m)):
                break
            if length <= dt_s * (1.0 + 1e-9):
                return t
            length = max(0.5 * length, dt_s)
        t = tb
    return None


def test_first_crossing_answers_are_the_reference_searchs():
    found = 0
    for k, rng, limits, sample in _cases(400, seed=11):
        p0, v = rng.normal(0, 6, 3), rng.normal(0, 1, 3)

        def path(t, p0=p0, v=v):
            return p0 + v * t, float(np.linalg.norm(v)), 0.01

        lower = rng.uniform(0.5, 4.0) if k % 4 != 1 else -math.inf
        upper = rng.uniform(6.0, 30.0) if k % 4 != 0 else math.inf
        dt_max = float(rng.choice([0.05, 0.5, 2.0]))
        t0 = sample.t_hi_s
        got = first_crossing(sample, limits, path, t0, t0 + 10.0, 0.05, lower, upper, dt_max)
        ref = _reference_first_crossing(sample, limits, path, t0, t0 + 10.0, 0.05, lower,
                                        upper, dt_max)
        assert got == ref, k
        found += got is not None
    assert 0 < found < 400  # both outcomes are exercised


def test_far_windows_build_no_ellipsoid(monkeypatch):
    built = []

    class Counting(pred.Ellipsoid):
        __slots__ = ()

        def __init__(self, *a, **kw):
            built.append(1)
            super().__init__(*a, **kw)

    monkeypatch.setattr(pred, "Ellipsoid", Counting)
    sample = StandOnSample.clock_free([0, 0, 10], [0.5, 0, 0], 0.0, 0.1)
    limits = MotionLimits.from_tilt(3.0, 25.0, -3.0, 4.0)

    def path(t):  # give-way hovering 60 m away: every window is decided by the radii
        return np.array([60.0, 0, 10]), 0.0

    assert first_crossing(sample, limits, path, 0.2, 5.0, 0.05, lower_m=2.0,
                          upper_m=200.0, dt_max_s=1.0) is None
    assert built == []


@pytest.mark.parametrize("t_b", [-1.0])
def test_window_before_the_sample_is_refused(t_b):
    sample = StandOnSample.clock_free([0, 0, 10], [0, 0, 0], 0.0, 0.1)
    with pytest.raises(ValueError, match="precedes the sample"):
        pred._elapsed_over(sample, -2.0, t_b)


def _grid_cases(n: int, seed: int = 5):
    """Searches on GridPaths of rest-to-rest moves: ``(args, grid points, grid)``."""
    from onboard.trajectories.segments import rest_segment
    from onboard.trajectories.trajectory import Trajectory

    for k, rng, limits, sample in _cases(n, seed):
        t0 = sample.t_hi_s
        p0, p1 = rng.normal(0, 6, (2, 3))
        traj = Trajectory([rest_segment(p0, rng.normal(0, 1, 3), p1, np.zeros(3), t0,
                                        t0 + rng.uniform(3.0, 12.0))])
        step, v_bound = 0.02, float(traj.max_norm_bound(1))
        t_grid = t0 + (10.0 if k % 3 else 6.0)  # a third end before the search does
        n_pts = int(math.ceil((t_grid - t0) / step))
        points = traj.eval(t0 + step * np.arange(n_pts + 1))
        grid = pred.GridPath(traj, points, t0, t_grid, step, v_bound)
        lower = rng.uniform(0.5, 4.0) if k % 4 != 1 else -math.inf
        upper = rng.uniform(6.0, 30.0) if k % 4 != 0 else math.inf
        dt_max = float(rng.choice([0.05, 0.5, 2.0]))
        yield k, rng, (sample, limits, grid, t0, t0 + 10.0, 0.04, lower, upper, dt_max), points


def _grid_answers() -> list:
    """The answers of the grid searches, as hex floats (for a run without compilation)."""
    return [None if t is None else float(t).hex() for t in (
        first_crossing(*args) for _, _, args, _ in _grid_cases(120))]


def test_grid_paths_are_read_in_the_kernel_as_the_path_reads_them():
    """A GridPath's positions are read inside the search's kernel (nearest point, ties to
    even); off its grid the kernel asks the path. The answers equal the reference search
    calling the same path, on and off the grid."""
    found = 0
    for k, rng, args, points in _grid_cases(200):
        sample, limits, grid, t0, t1 = args[:5]
        n = points.shape[0] - 1
        for t in t0 + rng.uniform(-0.01, 0.02 * n + 0.01, 20):  # the nearest grid point
            i = min(max(int(round((t - t0) / 0.02)), 0), n)
            assert np.array_equal(grid(t)[0], points[i])
        got = first_crossing(*args)
        ref = _reference_first_crossing(sample, limits, grid.__call__, *args[3:])
        assert got == ref, k
        found += got is not None
    assert 0 < found < 200


def test_the_search_kernel_answers_alike_compiled_and_interpreted():
    """The search's kernel run by numba and by the interpreter (NUMBA_DISABLE_JIT=1, what a
    companion computer without numba runs) gives the same answers, bit for bit."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    from onboard.control import jit

    assert jit.COMPILED
    code = (f"import json, sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
            "from test_prediction_search import _grid_answers; print(json.dumps(_grid_answers()))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "NUMBA_DISABLE_JIT": "1"}, timeout=600)
    assert res.returncode == 0, res.stderr
    compiled = _grid_answers()
    assert json.loads(res.stdout.strip().splitlines()[-1]) == compiled
    assert 0 < sum(a is None for a in compiled) < len(compiled)


@given(st.integers(-10**6, 10**6), st.sampled_from([0.0, 0.5, 0.25, 0.75, 0.4999999999,
                                                     0.5000000001]))
def test_round_half_even_is_pythons_round(i, frac):
    x = i + frac
    assert pred._round_half_even(x) == round(x)
    assert pred._round_half_even.py_func(x) == round(x)
