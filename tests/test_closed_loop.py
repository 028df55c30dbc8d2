"""Closed loop: physics (1 kHz) + filter + flatness controller (250 Hz) on 3-D Bézier flights.

Each flight reports RMS and max tracking error ``||p - p_ref||`` (run with ``-s`` to see the
figures; docs/vehicle.md quotes them) and asserts it against
``onboard.control.controller.TRACKING_ERROR_BOUND_M``, the bound the prediction unit uses.
"""

from dataclasses import dataclass

import numpy as np
import pytest

from onboard.config.vehicles import load_vehicle
from onboard.control.controller import (
    TRACKING_ERROR_BOUND_M,
    ControllerGains,
    FlatnessController,
    VehicleEstimate,
)
from onboard.control.estimation import PositionFilter
from onboard.control.frames import tilt_angle_rad
from onboard.trajectories.bezier import BezierCurve
from onboard.trajectories.trajectory import Trajectory
from sim_bridge.physics.quadrotor import (
    AttitudeCommand,
    Quadrotor,
    QuadState,
    RotorCommand,
    SensorNoise,
)
from sim_bridge.physics.wind import ConstantWind, GustWind

CONTROL_DT = 0.004  # 250 Hz
TILT_MAX_DEG = 35.0
V_MAX_MPS = 3.0  # the fastest trajectories flown here (thesis v_max class for these vehicles)
# Position fixes only, 1 cm (1 sigma) at 250 Hz: UWB / RTK class, coarser than motion
# capture; the filter supplies the velocity. docs/vehicle.md has the figures for other cases.
NOISE = SensorNoise(pos_sigma_m=0.01, vel_sigma_mps=0.05)
ACCEL_NOISE = 3.0  # filter tuning [m/s^2/sqrt(s)], docs/vehicle.md
# Wind drag coefficient per unit mass [1/s]: Crazyflie rotor drag 7.3e-3 N/(m/s) / 0.03 kg;
# applied to both vehicles so a 3 m/s wind is a 0.73 m/s^2 push (4 degrees of tilt).
WIND_DRAG_PER_KG = 0.24
VEHICLES = ("crazyflie", "px4_sih_quad")


@dataclass(frozen=True)
class Flight:
    rms_m: float
    max_m: float
    final_m: float
    max_rotor_radps: float
    min_rotor_radps: float
    max_cmd_tilt_deg: float
    max_tilt_deg: float
    all_feasible: bool
    any_infeasible: bool
    crashed: bool


def waypoint_trajectory(wps, vels, durations) -> Trajectory:
    """Degree-9 Bézier segments through waypoints with given velocities, a = j = s = 0 there."""
    wps, vels = np.asarray(wps, float), np.asarray(vels, float)
    times = np.concatenate([[0.0], np.cumsum(durations)])
    k = np.arange(5)[:, None]
    segs = []
    for i in range(len(durations)):
        T = durations[i]
        head = wps[i] + k * vels[i] * T / 9.0
        tail = wps[i + 1] - (4 - k) * vels[i + 1] * T / 9.0
        segs.append(BezierCurve(np.vstack([head, tail]), times[i], times[i + 1]))
    return Trajectory(segs)


def loop_3d(peak_speed_mps: float, size_m: float = 1.0) -> Trajectory:
    """A closed 3-D loop (climbing figure), time-scaled so the peak speed is as given.

    At ``size_m = 1`` (4 m x 2 m x 1 m) and 1 m/s the reference needs 0.74 m/s^2 and tilts
    4.3 degrees; accelerations scale with speed^2 / size: at ``size_m = 0.5`` and 1 m/s
    1.5 m/s^2 (8.5 degrees), at ``size_m = 2`` and 3 m/s 3.3 m/s^2 (19 degrees).
    """
    wps = (np.array([[0, 0, 0], [2, 1, 0.5], [0, 2, 1.0], [-2, 1, 0.5], [0, 0, 0]]) * size_m
           + [0.0, 0.0, 1.0])
    vels = np.array([[0, 0, 0], [0, 1, 0.2], [-1, 0, 0], [0, -1, -0.2], [0, 0, 0]]) * size_m
    base = waypoint_trajectory(wps, vels, [2.0, 2.0, 2.0, 2.0])
    ts = np.linspace(base.t0, base.t1, 2001)
    peak = np.max(np.linalg.norm(base.eval(ts, order=1), axis=1))
    # Stretching time by s scales velocity by 1/s; the waypoint velocities scale with it.
    s = peak / peak_speed_mps
    return waypoint_trajectory(wps, np.asarray(vels) / s, [2.0 * s] * 4)


def fly(name, traj, mode="rotor", wind=None, seconds_after=2.0, seed=0, ctrl=None,
        noise=NOISE, use_velocity=False) -> Flight:
    """Fly ``traj`` (then hover ``seconds_after``); errors after a 0.5 s filter start-up."""
    params = load_vehicle(name)
    quad = Quadrotor(params, wind=wind, dt_s=1e-3)
    ctrl = ctrl or FlatnessController(params, tilt_max_deg=TILT_MAX_DEG)
    filt = PositionFilter(CONTROL_DT, ACCEL_NOISE, noise.pos_sigma_m, noise.vel_sigma_mps)
    rng = np.random.default_rng(seed)
    x = QuadState.hover_at(traj.eval(traj.t0), params)
    filt.reset(0.0, x.p_m, x.v_mps)
    n = int(round((traj.t1 - traj.t0 + seconds_after) / CONTROL_DT))
    errs = np.empty(n)
    rot_max, rot_min, cmd_tilt, tilt, feas, infeas = 0.0, np.inf, 0.0, 0.0, True, False
    for k in range(n):
        t = k * CONTROL_DT
        p_meas, v_meas = noise.measure(x, rng)
        est, _ = filt.update(t, p_meas, v_meas if use_velocity else None)
        # Attitude and rates come from the autopilot's IMU estimate, far better than position.
        out = ctrl.update(t, traj.flat_outputs(t),
                          VehicleEstimate(est.p_m, est.v_mps, x.q_wxyz, x.w_radps))
        assert np.all(np.isfinite(out.rotor_radps)) and np.isfinite(out.thrust_norm)
        if mode == "rotor":
            cmd = RotorCommand(out.rotor_radps)
        else:
            cmd = AttitudeCommand(out.q_sp_wxyz, out.thrust_norm, out.body_rates_ff_radps)
        x = quad.advance(x, cmd, t, CONTROL_DT)
        errs[k] = np.linalg.norm(x.p_m - traj.eval(t + CONTROL_DT))
        rot_max = max(rot_max, out.rotor_radps.max(), x.rotor_radps.max())
        rot_min = min(rot_min, out.rotor_radps.min(), x.rotor_radps.min())
        cmd_tilt = max(cmd_tilt, out.tilt_deg)
        tilt = max(tilt, np.degrees(tilt_angle_rad(x.q_wxyz)))
        feas &= out.feasible
        infeas |= not out.feasible
    skip = int(0.5 / CONTROL_DT)  # the filter's start-up transient
    return Flight(float(np.sqrt(np.mean(errs[skip:] ** 2))), float(errs[skip:].max()),
                  float(errs[-1]), rot_max, rot_min, cmd_tilt, tilt, feas, infeas, x.crashed)


def _report(label: str, f: Flight) -> None:
    print(f"\n{label}: RMS {f.rms_m * 100:.2f} cm, max {f.max_m * 100:.2f} cm, final "
          f"{f.final_m * 100:.2f} cm, tilt cmd/actual {f.max_cmd_tilt_deg:.1f}/"
          f"{f.max_tilt_deg:.1f} deg, rotors {f.min_rotor_radps:.0f}..{f.max_rotor_radps:.0f}")


def _assert_limits(name: str, f: Flight) -> None:
    p = load_vehicle(name)
    assert not f.crashed
    assert p.rotor_min_radps <= f.min_rotor_radps and f.max_rotor_radps <= p.rotor_max_radps
    assert f.max_cmd_tilt_deg <= TILT_MAX_DEG + 1e-9


@pytest.mark.parametrize("name", VEHICLES)
@pytest.mark.parametrize("mode", ["rotor", "attitude"])
@pytest.mark.parametrize("speed", [1.0, V_MAX_MPS])
def test_tracking_error_within_the_stated_bound(name, mode, speed):
    traj = loop_3d(speed, size_m=0.5 if speed < V_MAX_MPS else 2.0)
    f = fly(name, traj, mode)
    _report(f"{name} {mode} {speed} m/s", f)
    _assert_limits(name, f)
    assert f.all_feasible
    assert f.max_m < TRACKING_ERROR_BOUND_M


def _hover(seconds: float) -> Trajectory:
    return Trajectory.hover([0.0, 0.0, 1.5], 0.0, seconds)


@pytest.mark.parametrize("name", VEHICLES)
def test_constant_wind_error_converges_by_integral_action(name):
    p = load_vehicle(name)
    wind = ConstantWind([3.0, 0.0, 0.0], drag_n_per_mps=WIND_DRAG_PER_KG * p.mass_kg)
    f = fly(name, _hover(8.0), wind=wind, seconds_after=0.0)
    _report(f"{name} hover in 3 m/s wind", f)
    _assert_limits(name, f)
    assert f.max_m < TRACKING_ERROR_BOUND_M
    assert f.final_m < 0.02  # filter-noise level: no steady offset left
    no_i = FlatnessController(p, ControllerGains(ki_xy=0.0, ki_z=0.0), TILT_MAX_DEG)
    g = fly(name, _hover(8.0), wind=wind, seconds_after=0.0, ctrl=no_i)
    # Without integral action the wind leaves a steady error k w / (m kp) = 0.72/6.5 = 11 cm.
    assert g.final_m > 0.08


@pytest.mark.parametrize("name", VEHICLES)
def test_gusts_while_flying_stay_bounded(name):
    p = load_vehicle(name)
    wind = GustWind([1.0, 0.0, 0.0], [0.0, 3.0, 0.5], t_start_s=2.0, duration_s=2.0,
                    drag_n_per_mps=WIND_DRAG_PER_KG * p.mass_kg, period_s=4.0)
    f = fly(name, loop_3d(1.0, size_m=0.5), wind=wind)
    _report(f"{name} loop at 1 m/s in gusts", f)
    _assert_limits(name, f)
    assert f.max_m < TRACKING_ERROR_BOUND_M


def test_infeasible_trajectory_is_flagged_and_flown_within_limits():
    """2.5 v_max on the small loop (41 m/s^2 asked): flown as the limits allow, never NaN."""
    name = "crazyflie"
    f = fly(name, loop_3d(2.5 * V_MAX_MPS), seconds_after=4.0)
    _report(f"{name} infeasible loop at {2.5 * V_MAX_MPS} m/s", f)
    _assert_limits(name, f)
    assert f.any_infeasible
    assert f.final_m < 0.05  # it recovers onto the end hover once the demand is feasible


def test_closed_loop_is_deterministic_by_seed():
    traj = loop_3d(1.0, size_m=0.5).split(2.0)[0]
    a, b = fly("px4_sih_quad", traj, seed=4), fly("px4_sih_quad", traj, seed=4)
    c = fly("px4_sih_quad", traj, seed=5)
    assert a == b
    assert a.rms_m != c.rms_m
