"""Prediction unit G: containment of the true stand-on position, set geometry, queries."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.units.prediction import (
    CircularLimits,
    CircularSample,
    Ellipsoid,
    InclusionSet,
    MotionLimits,
    StandOnSample,
    acceleration_ellipsoid,
    distance_extrema_over,
    first_crossing,
    minkowski_ball,
    minkowski_outer,
    predict,
    predict_circular,
    predict_over,
    speed_ball,
)

# Containment is an exact geometric inclusion; 1e-9 m only absorbs floating-point rounding
# of the quadratic form at metre scale (double precision, ~1e-15 relative, times ~1e3 steps).
CONTAIN_TOL_M = 1e-9
# Integration step of the adversarial motions: exact for piecewise-constant acceleration
# (the update below is the closed-form double integral), so only sampling density matters.
DT_S = 0.01

LIMITS = MotionLimits.from_tilt(v_max_mps=3.0, tilt_max_deg=25.0, a_z_min_mps2=-3.0,
                                a_z_max_mps2=4.0)


def _in_cylinder(a: np.ndarray, lim: MotionLimits) -> bool:
    return (math.hypot(a[0], a[1]) <= lim.a_h_max_mps2 + 1e-12
            and lim.a_z_min_mps2 - 1e-12 <= a[2] <= lim.a_z_max_mps2 + 1e-12)


def _random_acc(rng: np.random.Generator, lim: MotionLimits, extreme: bool) -> np.ndarray:
    ang = rng.uniform(0, 2 * math.pi)
    rad = lim.a_h_max_mps2 * (1.0 if extreme else math.sqrt(rng.uniform()))
    if extreme:
        az = lim.a_z_max_mps2 if rng.uniform() < 0.5 else lim.a_z_min_mps2
    else:
        az = rng.uniform(lim.a_z_min_mps2, lim.a_z_max_mps2)
    return np.array([rad * math.cos(ang), rad * math.sin(ang), az])


def _speed_safe(a: np.ndarray, v: np.ndarray, lim: MotionLimits) -> np.ndarray:
    """Keep ``||v|| <= v_max`` with an acceleration still inside A (0 is inside A)."""
    v_next = v + a * DT_S
    if np.linalg.norm(v_next) <= lim.v_max_mps:
        return a
    # Remove the component that speeds up; if that leaves A, coast (a = 0 keeps the speed).
    vh = v / max(np.linalg.norm(v), 1e-12)
    a2 = a - max(float(a @ vh), 0.0) * vh
    if _in_cylinder(a2, lim) and np.linalg.norm(v + a2 * DT_S) <= lim.v_max_mps:
        return a2
    return np.zeros(3)


def _motion(rng, lim, n, v0, mode):
    """Positions/velocities of a point mass with a(t) in A and ||v|| <= v_max, exact steps."""
    p, v = np.zeros(3), np.array(v0, float)
    ps, vs = [p.copy()], [v.copy()]
    a = _random_acc(rng, lim, extreme=mode != "random")
    direction = rng.normal(size=3)
    for k in range(n):
        if mode == "random" and k % 20 == 0:
            a = _random_acc(rng, lim, extreme=False)
        elif mode == "bangbang" and k % 50 == 0:
            a = _random_acc(rng, lim, extreme=True)
        elif mode == "push":
            # Adversary: extreme acceleration along one fixed direction (reaches the
            # acceleration ellipsoid's rim, then the speed cap).
            d = direction / np.linalg.norm(direction)
            a = np.zeros(3)
            a[:2] = lim.a_h_max_mps2 * d[:2] / max(math.hypot(d[0], d[1]), 1e-9)
            a[2] = lim.a_z_max_mps2 if d[2] > 0 else lim.a_z_min_mps2
        a_used = _speed_safe(a, v, lim)
        p = p + v * DT_S + 0.5 * a_used * DT_S * DT_S
        v = v + a_used * DT_S
        ps.append(p.copy())
        vs.append(v.copy())
    return np.array(ps), np.array(vs)


@pytest.mark.parametrize("mode", ["random", "bangbang", "push"])
def test_true_position_inside_set_at_every_step(mode):
    rng = np.random.default_rng({"random": 1, "bangbang": 2, "push": 3}[mode])
    n_steps = 300  # 3 s of prediction horizon per trial
    for _trial in range(12):
        v0 = rng.normal(size=3)
        v0 *= rng.uniform(0, LIMITS.v_max_mps) / np.linalg.norm(v0)
        ps, vs = _motion(rng, LIMITS, n_steps + 40, v0, mode)
        # The sample is taken at an unknown step k_s inside [k_req, k_rx] (clock-free timing);
        # the give-way only knows its own request and reception times.
        k_req = int(rng.integers(0, 10))
        k_rx = k_req + int(rng.integers(0, 30))
        k_s = int(rng.integers(k_req, k_rx + 1))
        e_p, e_v = rng.uniform(0, 0.2), rng.uniform(0, 0.1)
        meas_p = ps[k_s] + e_p * _unit(rng)
        meas_v = vs[k_s] + e_v * _unit(rng)
        sample = StandOnSample.clock_free(meas_p, meas_v, k_req * DT_S, k_rx * DT_S, e_p, e_v)
        for k in range(k_rx, n_steps):
            s = predict(sample, LIMITS, k * DT_S)
            assert s.contains(ps[k], CONTAIN_TOL_M), (mode, k, k_s, k_req, k_rx)


def _unit(rng):
    u = rng.normal(size=3)
    return u / np.linalg.norm(u) * rng.uniform() ** (1 / 3)


def test_synced_clock_mode_is_tighter_and_still_contains():
    rng = np.random.default_rng(7)
    ps, vs = _motion(rng, LIMITS, 250, [1.0, 0.5, 0.0], "bangbang")
    k_s = 20
    free = StandOnSample.clock_free(ps[k_s], vs[k_s], 0.0, 0.4)
    synced = StandOnSample.synced(ps[k_s], vs[k_s], k_s * DT_S, 0.005, 0.4)
    for k in range(40, 250):
        t = k * DT_S
        s_sync, s_free = predict(synced, LIMITS, t), predict(free, LIMITS, t)
        assert s_sync.contains(ps[k], CONTAIN_TOL_M)
        assert s_free.contains(ps[k], CONTAIN_TOL_M)
        assert s_sync.ellipsoids[0].volume_m3() <= s_free.ellipsoids[0].volume_m3()


def test_predict_over_contains_every_position_in_window():
    rng = np.random.default_rng(11)
    ps, vs = _motion(rng, LIMITS, 300, [2.0, 0.0, 0.0], "bangbang")
    sample = StandOnSample.clock_free(ps[5], vs[5], 0.0, 0.1)
    for k0 in range(10, 280, 15):
        s = predict_over(sample, LIMITS, k0 * DT_S, (k0 + 15) * DT_S)
        for k in range(k0, k0 + 16):
            assert s.contains(ps[k], CONTAIN_TOL_M)


def test_ellipsoid_smaller_than_ball_baseline_on_horizon():
    sample = StandOnSample.clock_free([0, 0, 10], [2.0, 0, 0], 0.0, 0.05, 0.05, 0.02)
    ratios = []
    for t in np.linspace(0.1, 1.0, 10):
        e = acceleration_ellipsoid(sample, LIMITS, t)
        b = speed_ball(sample, LIMITS, t)
        ratios.append(e.volume_m3() / b.volume_m3())
    # Short horizons are where the inclusion matters (it grows ~tau^2 vs the ball's ~tau),
    # so every ratio up to one second must be below 1, and the first well below.
    assert max(ratios) < 1.0
    assert ratios[0] < 0.1


def test_min_distance_matches_dense_surface_sampling():
    rng = np.random.default_rng(5)
    for _ in range(20):
        a = rng.normal(size=(3, 3))
        q = a @ a.T + 0.1 * np.eye(3)
        e = Ellipsoid(rng.normal(size=3), q)
        x = rng.normal(size=3) * 6
        # Slow reference: the surface points c + L u over a dense sphere of u.
        lvec = np.linalg.cholesky(q)
        u = rng.normal(size=(200_000, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        ref = np.min(np.linalg.norm(e.center + u @ lvec.T - x, axis=1))
        inside = e.contains(x)
        d = e.min_distance(x)
        if inside:
            assert d == 0.0
        else:
            # Never above the true distance (sound); dense sampling overestimates the
            # minimum by <= ~1e-2 m for these sizes (angular spacing ~5e-3 rad, axes <= 5 m).
            assert d <= ref + 1e-9
            assert d >= ref - 2e-2
        far = np.max(np.linalg.norm(e.center + u @ lvec.T - x, axis=1))
        assert e.max_distance_bound(x) >= far - 1e-9


def test_minkowski_outer_contains_sums():
    rng = np.random.default_rng(9)
    for _ in range(10):
        a1, a2 = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
        q1, q2 = a1 @ a1.T, a2 @ a2.T
        qs = minkowski_outer(q1, q2)
        l1, l2 = np.linalg.cholesky(q1 + 1e-12 * np.eye(3)), np.linalg.cholesky(q2)
        u1, u2 = rng.normal(size=(2, 5000, 3))
        u1 /= np.linalg.norm(u1, axis=1, keepdims=True)
        u2 /= np.linalg.norm(u2, axis=1, keepdims=True)
        pts = u1 @ l1.T + u2 @ l2.T
        vals = np.einsum("ij,ij->i", pts, np.linalg.solve(qs, pts.T).T)
        assert np.all(vals <= 1.0 + 1e-9)
    qb = minkowski_ball(np.diag([4.0, 1.0, 0.25]), 0.5)
    # The sum's support along axis i is a_i + r (closed form); an outer ellipsoid's support
    # sqrt(Q_ii) can only be larger.
    for i, a in enumerate([2.0, 1.0, 0.5]):
        assert math.sqrt(qb[i, i]) >= a + 0.5 - 1e-12


def test_first_crossing_is_never_late():
    sample = StandOnSample.clock_free([0, 0, 10], [0.0, 0, 0], 0.0, 0.1)

    def path(t):  # give-way hovering 6 m east
        return np.array([6.0, 0, 10]), 0.0

    t_cross = first_crossing(sample, LIMITS, path, 0.2, 5.0, 0.05, lower_m=2.0, upper_m=50.0)
    assert t_cross is not None
    # Slow reference: dense evaluation of the exact set bound at 1 ms.
    ts = np.arange(0.2, 5.0, 0.001)
    first = next(t for t in ts if predict(sample, LIMITS, t).min_distance([6.0, 0, 10]) <= 2.0)
    assert t_cross <= first
    assert t_cross >= first - 0.2  # one window plus the slack, not wildly early
    d_lo, _, d_hi, _ = distance_extrema_over(sample, LIMITS, path, 0.2, 1.0, 0.05)
    assert d_lo <= predict(sample, LIMITS, 1.0).min_distance([6.0, 0, 10])
    assert d_hi >= 6.0


def test_bad_inputs_raise_with_field_names():
    with pytest.raises(ValueError, match="v_max_mps"):
        MotionLimits(0.0, 1.0, -1.0, 1.0)
    with pytest.raises(ValueError, match="a_z_min_mps2"):
        MotionLimits(1.0, 1.0, 2.0, 1.0)
    with pytest.raises(ValueError, match="t_lo_s"):
        StandOnSample([0, 0, 0], [0, 0, 0], 2.0, 1.0)
    with pytest.raises(ValueError, match="position_m"):
        StandOnSample([0, 0], [0, 0, 0], 0.0, 1.0)
    with pytest.raises(ValueError, match="precedes"):
        predict(StandOnSample([0, 0, 0], [0, 0, 0], 1.0, 2.0), LIMITS, 0.5)


def test_log_form_round_trips():
    s = predict(StandOnSample([1, 2, 3], [0.5, 0, 0], 0.0, 0.1, 0.1), LIMITS, 0.7)
    logged = s.to_log()
    back = InclusionSet(0.7, tuple(Ellipsoid.from_dict(d) for d in logged))
    x = np.array([1.3, 2.0, 3.0])
    assert back.contains(x) == s.contains(x)
    assert all(len(d["shape"]) == 3 and len(d["center"]) == 3 for d in logged)


def test_circular_phase_and_height_contain_adversarial_speed_changes():
    lim = CircularLimits(radius_m=2.0, v_min_mps=0.3, v_max_mps=1.0, a_t_max_mps2=0.5,
                         v_z_max_mps=0.5, a_z_max_mps2=1.0, z_l_m=1.0, z_h_m=2.0)
    rng = np.random.default_rng(13)
    for _ in range(30):
        v = rng.uniform(lim.v_min_mps, lim.v_max_mps)
        phi, z, vz = rng.uniform(0, 6), rng.choice([1.0, 2.0]), 0.0
        k_rx = int(rng.integers(0, 20))
        sample = CircularSample(phi, v, z, vz, 0.0, k_rx * DT_S)
        # True sample instant is 0 (worst case for the lower end); adversarial bang-bang.
        acc = rng.choice([-1.0, 1.0]) * lim.a_t_max_mps2
        az = rng.choice([-1.0, 1.0]) * lim.a_z_max_mps2
        for k in range(1, 400):
            if k % 60 == 0:
                acc, az = -acc, -az
            v = min(max(v + acc * DT_S, lim.v_min_mps), lim.v_max_mps)
            phi += v / lim.radius_m * DT_S
            vz_new = min(max(vz + az * DT_S, -lim.v_z_max_mps), lim.v_z_max_mps)
            z_new = z + 0.5 * (vz + vz_new) * DT_S
            if not (lim.z_l_m <= z_new <= lim.z_h_m):
                vz_new, z_new = 0.0, min(max(z_new, lim.z_l_m), lim.z_h_m)
            vz, z = vz_new, z_new
            if k >= k_rx:
                inc = predict_circular(sample, lim, k * DT_S)
                # Euler-in-speed integration (1st order) errs by <= a dt^2/r per step.
                assert inc.contains(phi, z, tol=1e-3), (k, phi, inc)
