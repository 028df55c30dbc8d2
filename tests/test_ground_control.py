"""Ground robot tracking: the flatness + dynamic-feedback-linearisation controller closed
around the differential-drive model (sim_bridge.physics.diffdrive) with the Burger's limits."""

import math

import numpy as np
import pytest

from onboard.config.vehicles import load_vehicle
from onboard.control.ground import (
    GroundControllerState,
    GroundEstimate,
    GroundGains,
    flat_feedforward,
    ground_update,
    velocity_setpoint,
)
from sim_bridge.physics.diffdrive import DiffDriveParams, DiffDriveState, step

ROBOT = load_vehicle("turtlebot3_burger")
PARAMS = DiffDriveParams(ROBOT.track_width_m, ROBOT.wheel_speed_max_mps,
                         ROBOT.wheel_accel_max_mps2, ROBOT.wheel_time_constant_s,
                         ROBOT.slip, ROBOT.noise_mps)
V_MAX, W_MAX = ROBOT.body_limits()
GAINS = GroundGains(v_max_mps=V_MAX, omega_max_radps=W_MAX, a_max_mps2=2.0)
DT = 1.0 / 50.0


def _circle(t, r=0.6, v=0.15):
    w = v / r
    c, s = math.cos(w * t), math.sin(w * t)
    return ((r * c, r * s), (-v * s, v * c), (-v * w * c, -v * w * s))


def _rest_to_rest(t, d=1.0, T=12.0):
    """Straight move east by d in T (quintic), then at rest."""
    x = min(max(t / T, 0.0), 1.0)
    s = 10 * x**3 - 15 * x**4 + 6 * x**5
    ds = (30 * x**2 - 60 * x**3 + 30 * x**4) / T
    dds = (60 * x - 180 * x**2 + 120 * x**3) / T**2
    return ((d * s, 0.0), (d * ds, 0.0), (d * dds, 0.0))


def _fly(ref, s, t_end, rng=None):
    ctrl = GroundControllerState()
    rng = np.random.default_rng(0) if rng is None else rng
    errs = []
    for k in range(int(round(t_end / DT))):
        t = k * DT
        r = ref(t)
        v, _ = s.body_speeds(PARAMS)
        est = GroundEstimate(s.x_m, s.y_m, v * math.cos(s.yaw_rad), v * math.sin(s.yaw_rad),
                             s.yaw_rad)
        ctrl, cmd = ground_update(ctrl, r, est, DT, GAINS)
        for _ in range(10):
            s = step(s, cmd.v_cmd_mps, cmd.omega_cmd_radps, DT / 10, rng, PARAMS)
        errs.append(math.hypot(s.x_m - ref(t + DT)[0][0], s.y_m - ref(t + DT)[0][1]))
        assert s.z_m == 0.0
    return s, np.array(errs)


def test_flat_feedforward_of_a_circle_and_at_rest():
    th, v, w = flat_feedforward(0.0, 0.15, -0.0375, 0.0)
    assert (th, v, w) == pytest.approx((math.pi / 2, 0.15, 0.25))
    assert flat_feedforward(0.0, 0.0, 0.0, 1.0) == (pytest.approx(math.pi / 2), 0.0, 0.0)


def test_tracks_a_circle_from_rest_within_the_declared_bound():
    s0 = DiffDriveState(0.6, 0.0, math.pi / 2)
    _, err = _fly(_circle, s0, 40.0, np.random.default_rng(1))
    assert err[int(5.0 / DT):].max() < ROBOT.tracking_bound_m


def test_start_off_heading_turns_on_the_spot_and_a_stop_is_not_singular():
    # facing north while the path leaves east: the robot must turn first, then catch up
    s, err = _fly(_rest_to_rest, DiffDriveState(0.0, 0.0, math.pi / 2), 20.0)
    assert err.max() < ROBOT.tracking_bound_m
    assert math.hypot(s.x_m - 1.0, s.y_m) < 0.01
    # aligned with the path (forwards or, signed xi, backwards): it turned off north
    assert abs(math.sin(s.yaw_rad)) < 0.05


def test_reversal_through_rest_is_flown_backwards_not_turned():
    def back_and_forth(t):
        (x, _), (v, _), (a, _) = _rest_to_rest(t, d=0.5, T=8.0)
        if t < 8.0:
            return ((x, 0.0), (v, 0.0), (a, 0.0))
        (x2, _), (v2, _), (a2, _) = _rest_to_rest(t - 8.0, d=-0.5, T=8.0)
        return ((0.5 + x2, 0.0), (v2, 0.0), (a2, 0.0))

    s, err = _fly(back_and_forth, DiffDriveState(0.0, 0.0, 0.0), 18.0)
    assert err.max() < ROBOT.tracking_bound_m
    assert abs(s.yaw_rad) < 0.1  # still facing east: it reversed


def test_velocity_setpoint_follows_the_path_and_holds_heading_at_rest():
    est = GroundEstimate(0.6, 0.0, 0.0, 0.15, math.pi / 2)
    sp = velocity_setpoint(_circle(0.0), est, GAINS)
    assert (sp.vx_enu_mps, sp.vy_enu_mps) == pytest.approx((0.0, 0.15))
    assert sp.yaw_enu_rad == pytest.approx(math.pi / 2)
    far = GroundEstimate(-3.0, 0.0, 0.0, 0.0, 0.0)
    sp = velocity_setpoint(_circle(0.0), far, GAINS)
    assert math.hypot(sp.vx_enu_mps, sp.vy_enu_mps) == pytest.approx(V_MAX)
    still = GroundEstimate(0.0, 0.0, 0.0, 0.0, 1.0)
    rest = ((0.0, 0.0), (0.0, 0.0), (0.0, 0.0))
    assert velocity_setpoint(rest, still, GAINS).yaw_enu_rad == 1.0
