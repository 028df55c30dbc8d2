"""The differential-drive model: limits, lag, exact arcs, slip, noise, ground plane."""

import math

import numpy as np
import pytest

from sim_bridge.physics.diffdrive import (
    DiffDriveParams,
    DiffDriveState,
    body_limits,
    step,
    wheel_commands,
)

BURGER = DiffDriveParams(track_width_m=0.160, wheel_speed_max_mps=0.22,
                         wheel_accel_max_mps2=1.0, wheel_time_constant_s=0.05)


def _run(state, v, w, dt, n, params=BURGER, rng=None):
    for _ in range(n):
        state = step(state, v, w, dt, rng, params)
    return state


def test_constant_command_drives_the_exact_circle_whatever_the_step():
    ideal = DiffDriveParams(track_width_m=0.2, wheel_speed_max_mps=1.0,
                            wheel_accel_max_mps2=1e6)
    v, w = 0.2, 0.5  # radius 0.4 m
    for dt in (0.01, 0.25):
        s = DiffDriveState(0.0, 0.0, 0.0, v - 0.5 * w * 0.2, v + 0.5 * w * 0.2)
        s = _run(s, v, w, dt, int(round(2.0 / dt)), params=ideal)
        yaw = w * 2.0
        assert s.x_m == pytest.approx(0.4 * math.sin(yaw), abs=1e-9)
        assert s.y_m == pytest.approx(0.4 * (1 - math.cos(yaw)), abs=1e-9)


def test_saturation_keeps_the_curvature_and_the_wheel_limit():
    left, right = wheel_commands(BURGER, 0.5, 2.0)
    assert max(abs(left), abs(right)) == pytest.approx(0.22)
    v, w = 0.5 * (left + right), (right - left) / BURGER.track_width_m
    assert w / v == pytest.approx(2.0 / 0.5)
    assert body_limits(BURGER) == pytest.approx((0.22, 2.75))


def test_wheel_acceleration_and_lag_limit_the_spin_up():
    s = _run(DiffDriveState(0.0, 0.0, 0.0), 0.22, 0.0, 0.01, 5)
    # 1 m/s^2 for 0.05 s: the rate limit binds before the 0.05 s lag would
    assert s.v_left_mps == pytest.approx(0.05)
    s = _run(s, 0.22, 0.0, 0.01, 300)
    assert s.v_left_mps == pytest.approx(0.22, abs=1e-6)
    slow = DiffDriveParams(0.16, 0.22, 100.0, wheel_time_constant_s=0.5)
    s = _run(DiffDriveState(0.0, 0.0, 0.0), 0.2, 0.0, 0.01, 50, params=slow)
    assert s.v_right_mps == pytest.approx(0.2 * (1 - math.exp(-1.0)), rel=1e-9)


def test_turn_on_the_spot_and_ground_plane():
    p = DiffDriveParams(0.16, 0.22, 1.0, ground_z_m=0.3)
    s = _run(DiffDriveState(1.0, 2.0, 0.0, z_m=0.3), 0.0, 1.0, 0.01, 400, params=p)
    assert (s.x_m, s.y_m, s.z_m) == pytest.approx((1.0, 2.0, 0.3), abs=1e-12)
    assert abs(s.yaw_rad) > 1.0  # turned, in (-pi, pi]
    assert -math.pi <= s.yaw_rad <= math.pi


def test_slip_shortens_the_path_and_noise_is_reproducible():
    slip = DiffDriveParams(0.16, 0.22, 1e6, slip=0.25)
    s = _run(DiffDriveState(0.0, 0.0, 0.0, 0.2, 0.2), 0.2, 0.0, 0.1, 10, params=slip)
    assert s.x_m == pytest.approx(0.75 * 0.2)
    noisy = DiffDriveParams(0.16, 0.22, 1.0, noise_mps=0.01)
    a = _run(DiffDriveState(0.0, 0.0, 0.0), 0.2, 0.0, 0.01, 100, noisy,
             np.random.default_rng(3))
    b = _run(DiffDriveState(0.0, 0.0, 0.0), 0.2, 0.0, 0.01, 100, noisy,
             np.random.default_rng(3))
    clean = _run(DiffDriveState(0.0, 0.0, 0.0), 0.2, 0.0, 0.01, 100)
    assert (a.x_m, a.y_m) == (b.x_m, b.y_m)
    assert abs(a.y_m - clean.y_m) > 1e-6
    with pytest.raises(ValueError, match="rng"):
        step(DiffDriveState(0.0, 0.0, 0.0), 0.1, 0.0, 0.01, None, noisy)


@pytest.mark.parametrize("field,value", [("track_width_m", 0.0), ("wheel_speed_max_mps", -1.0),
                                         ("slip", 1.0), ("noise_mps", float("nan"))])
def test_bad_params_name_the_field(field, value):
    kw = dict(track_width_m=0.16, wheel_speed_max_mps=0.22, wheel_accel_max_mps2=1.0)
    kw[field] = value
    with pytest.raises(ValueError, match=field):
        DiffDriveParams(**kw)
