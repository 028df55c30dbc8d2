"""Planar inclusions of a ground robot: containment under adversarial manoeuvres, and the
heading set is tighter than the speed + acceleration set (area ratio)."""

import math

import numpy as np
import pytest

from onboard.units.planar_sets import (
    PlanarSample,
    heading_set,
    reach_radius_m,
    speed_accel_set,
)
from onboard.units.prediction import MotionLimits, StandOnSample, predict

V_MAX, A_MAX, W_MAX = 0.2, 0.5, 1.0
DT = 0.002


def _forward_unicycle(rng, v0, tau, policy):
    """A forward-driving robot (v in [0, v_max], |omega| <= omega_max, |p''| <= a_max)."""
    x = y = 0.0
    th, v = 0.3, v0
    k_switch = max(int(rng.integers(20, 400)), 1)
    a_t, w = 0.0, 0.0
    for k in range(int(round(tau / DT))):
        if k % k_switch == 0:
            if policy == "bang":
                w = W_MAX * rng.choice([-1.0, 1.0])
                a_t = A_MAX * rng.choice([-1.0, 1.0])
            else:
                w, a_t = rng.uniform(-W_MAX, W_MAX), rng.uniform(-A_MAX, A_MAX)
        w_k = min(abs(w), A_MAX / max(v, 1e-9)) * math.copysign(1.0, w)
        a_k = math.copysign(min(abs(a_t), math.sqrt(max(A_MAX**2 - (v * w_k) ** 2, 0.0))), a_t)
        v_next = min(max(v + a_k * DT, 0.0), V_MAX)
        vm = 0.5 * (v + v_next)
        x += vm * DT * math.cos(th + 0.5 * w_k * DT)
        y += vm * DT * math.sin(th + 0.5 * w_k * DT)
        th += w_k * DT
        v = v_next
    return x, y


def _point_mass(rng, v0_xy, tau):
    """Any motion with |a| <= a_max and |v| <= v_max (reversals and spins allowed)."""
    p, v = np.zeros(2), np.array(v0_xy, float)
    a = np.zeros(2)
    for k in range(int(round(tau / DT))):
        if k % 50 == 0:
            ang = rng.uniform(0, 2 * math.pi)
            a = A_MAX * np.array([math.cos(ang), math.sin(ang)])
        v_next = v + a * DT
        n = float(np.linalg.norm(v_next))
        if n > V_MAX:
            v_next *= V_MAX / n
        p += 0.5 * (v + v_next) * DT
        v = v_next
    return p


@pytest.mark.parametrize("policy", ["bang", "random"])
def test_heading_set_contains_forward_manoeuvres(policy):
    rng = np.random.default_rng(4)
    v0 = 0.12
    s = PlanarSample(0.0, 0.0, v0 * math.cos(0.3), v0 * math.sin(0.3), 0.0, 0.0)
    for tau in (0.3, 0.8, 1.4):
        hs = heading_set(s, V_MAX, A_MAX, W_MAX, tau)
        assert hs.beta_rad < math.pi  # the sector is in use at these horizons
        for _ in range(40):
            x, y = _forward_unicycle(rng, v0, tau, policy)
            assert hs.contains(np.array([x]), np.array([y]))[0], (tau, x, y)


def test_speed_accel_set_and_the_planner_set_contain_any_bounded_motion():
    rng = np.random.default_rng(5)
    v0 = np.array([0.1, -0.05])
    for tau in (0.5, 2.0, 5.0):
        sa = speed_accel_set(PlanarSample(0.0, 0.0, *v0), V_MAX, A_MAX, tau)
        p3 = predict(StandOnSample(np.zeros(3), np.r_[v0, 0.0], 0.0, 0.0, 0.0, 0.0),
                     MotionLimits.planar(V_MAX, A_MAX), tau)
        for _ in range(60):
            p = _point_mass(rng, v0, tau)
            assert sa.contains(np.array([p[0]]), np.array([p[1]]))[0]
            assert p3.contains(np.r_[p, 0.0], tol_m=1e-9)
        # flat: 1 mm above the plane is outside the planner's set at short horizons
        if tau <= 2.0:
            assert not p3.contains(np.array([v0[0] * tau, v0[1] * tau, 1e-3]))


def test_a_reversing_robot_leaves_the_heading_set_so_it_is_not_flown():
    s = PlanarSample(0.0, 0.0, 0.1, 0.0)
    hs = heading_set(s, V_MAX, A_MAX, W_MAX, 1.0)
    # brake hard and back up: behind the start, outside a forward sector
    assert not hs.contains(np.array([-0.01]), np.array([0.0]))[0]
    assert speed_accel_set(s, V_MAX, A_MAX, 1.0).contains(np.array([-0.01]),
                                                         np.array([0.0]))[0]


def _area(ps, n=801):
    r = ps.reach_m + ps.grow_m
    g = np.linspace(-r, r, n)
    x, y = np.meshgrid(g + ps.cx_m, g + ps.cy_m)
    return float(ps.contains(x, y).mean()) * (2 * r) ** 2


def test_heading_set_is_tighter():
    s = PlanarSample(0.0, 0.0, 0.15, 0.0, 0.005, 0.005)
    ratios = [_area(heading_set(s, V_MAX, A_MAX, W_MAX, tau))
              / _area(speed_accel_set(s, V_MAX, A_MAX, tau)) for tau in (0.5, 1.0)]
    assert all(r < 1.0 for r in ratios)


def test_reach_radius_saturates_at_the_speed_cap():
    assert reach_radius_m(0.0, 0.2, 0.5, 0.4) == pytest.approx(0.04)
    assert reach_radius_m(0.2, 0.2, 0.5, 3.0) == pytest.approx(0.6)
    assert reach_radius_m(0.0, 0.2, 0.5, 1.4) == pytest.approx(0.04 + 0.2)
