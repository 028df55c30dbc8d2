"""FlatnessController and the flat map: finite differences, equilibria, limits, purity."""

import math

import numpy as np
import pytest

from onboard.config.vehicles import load_vehicle
from onboard.control.controller import (
    ControllerGains,
    ControllerState,
    FlatnessController,
    VehicleEstimate,
    alpha_available_radps2,
    gains_for,
)
from onboard.control.flatness import flat_map
from onboard.control.frames import quat_from_rotmat, quat_to_rotmat
from onboard.control.vehicle import GRAVITY_MPS2, allocate
from onboard.trajectories.bezier import BezierCurve
from onboard.trajectories.trajectory import Trajectory

CF = load_vehicle("crazyflie")
SIH = load_vehicle("px4_sih_quad")

# Central differences with step H: truncation ~H^2 |f'''| / 6 ~ 1e-8 for these O(10)
# derivatives, round-off ~1e-13 / H; 1e-6 bounds both with margin.
H = 1e-4
FD_TOL = 1e-6
YAW_AMP, YAW_W = 0.8, 0.9  # yaw(t) = YAW_AMP sin(YAW_W t) [rad]


def yaw_ref(t: float) -> tuple[float, float, float]:
    return (YAW_AMP * math.sin(YAW_W * t), YAW_AMP * YAW_W * math.cos(YAW_W * t),
            -YAW_AMP * YAW_W**2 * math.sin(YAW_W * t))


def random_c4_trajectory(rng: np.random.Generator, n_seg: int = 3) -> Trajectory:
    """Random degree-9 Bézier segments joined C4 (position, velocity match; a, j, s = 0)."""
    wps = rng.uniform(-2.0, 2.0, size=(n_seg + 1, 3)) + [0, 0, 3.0]
    vel = rng.uniform(-1.0, 1.0, size=(n_seg + 1, 3))
    times = np.concatenate([[0.0], np.cumsum(rng.uniform(2.0, 3.0, n_seg))])
    segs = []
    for i in range(n_seg):
        T = times[i + 1] - times[i]
        k = np.arange(5)[:, None]
        head = wps[i] + k * vel[i] * T / 9.0  # zero a, j, s at the start (Delta^2..4 = 0)
        tail = wps[i + 1] - (4 - k) * vel[i + 1] * T / 9.0
        segs.append(BezierCurve(np.vstack([head, tail]), times[i], times[i + 1]))
    return Trajectory(segs)


def _vee(m):
    return np.array([m[2, 1], m[0, 2], m[1, 0]])


def test_flat_map_rates_and_angular_accelerations_match_finite_differences():
    rng = np.random.default_rng(0)
    worst_simplified = 0.0
    for _ in range(4):
        traj = random_c4_trajectory(rng)
        def fs(s, traj=traj):
            out = traj.flat_outputs(s)
            return flat_map(out[2], out[3], out[4], *yaw_ref(s))

        for t in rng.uniform(traj.t0 + 0.01, traj.t1 - 0.01, 25):
            now, plus, minus = fs(t), fs(t + H), fs(t - H)
            assert now.defined
            w_fd = _vee(now.R.T @ (plus.R - minus.R) / (2 * H))
            dw_fd = (plus.w_radps - minus.w_radps) / (2 * H)
            assert now.w_radps == pytest.approx(w_fd, abs=FD_TOL)
            assert now.dw_radps2 == pytest.approx(dw_fd, abs=100 * FD_TOL)
            # R is a rotation and y_B is normal to the heading x_C (Mellinger's yaw).
            assert now.R.T @ now.R == pytest.approx(np.eye(3), abs=1e-12)
            psi = yaw_ref(t)[0]
            assert now.R[:, 1] @ [math.cos(psi), math.sin(psi), 0.0] == pytest.approx(0, abs=1e-12)
            r_simplified = yaw_ref(t)[1] * now.R[2, 2]  # Mellinger's psi_dot z_W . z_B
            worst_simplified = max(worst_simplified, abs(r_simplified - w_fd[2]))
    # The test discriminates: the simplified yaw rate would fail it by orders of magnitude.
    assert worst_simplified > 1000 * FD_TOL


def test_flat_map_hover_and_free_fall():
    hover = flat_map(np.zeros(3), np.zeros(3), np.zeros(3), 0.3, 0.0, 0.0)
    assert hover.defined and hover.c_mps2 == pytest.approx(GRAVITY_MPS2)
    assert hover.R[:, 2] == pytest.approx([0, 0, 1])
    fall = flat_map(np.array([0, 0, -GRAVITY_MPS2]), np.ones(3), np.ones(3), 0.3, 1.0, 0.0)
    assert not fall.defined
    assert np.all(np.isfinite(fall.R)) and np.all(np.isfinite(fall.w_radps))
    assert np.all(np.isfinite(fall.dw_radps2))


def _on_reference_estimate(traj, t, yaw):
    out = traj.flat_outputs(t)
    fs = flat_map(out[2], out[3], out[4], *yaw)
    return out, fs, VehicleEstimate(out[0], out[1], quat_from_rotmat(fs.R), fs.w_radps)


@pytest.mark.parametrize("params", [CF, SIH], ids=["crazyflie", "px4_sih_quad"])
def test_on_the_reference_the_output_is_the_feedforward(params):
    """Estimate exactly on the flat state: zero feedback, wrench = m c, J dw + w x J w."""
    gains = ControllerGains(rotor_lag_target_s=None)
    ctrl = FlatnessController(params, gains, tilt_max_deg=40)
    rng = np.random.default_rng(1)
    traj = random_c4_trajectory(rng)
    for t in np.linspace(0.5, traj.t1 - 0.5, 9):
        yaw = yaw_ref(t)
        ref, fs, est = _on_reference_estimate(traj, t, yaw)
        _, out = ctrl.step(t, ref, est, ControllerState(), *yaw)
        J = np.diag(params.inertia_kgm2)
        w = fs.w_radps
        torque = J @ fs.dw_radps2 + np.cross(w, J @ w)
        assert out.thrust_n == pytest.approx(params.mass_kg * fs.c_mps2, rel=1e-9)
        assert quat_to_rotmat(out.q_sp_wxyz) == pytest.approx(fs.R, abs=1e-9)
        expected = allocate(params, params.mass_kg * fs.c_mps2, torque)
        assert out.rotor_radps == pytest.approx(expected.rotor_radps, rel=1e-9)
        assert out.body_rates_ff_radps == pytest.approx(w, abs=1e-12)
        assert out.feasible and not out.saturated and not out.tilt_limited


def test_hover_output_is_the_hover_point():
    ctrl = FlatnessController(CF)
    ref = np.zeros((5, 3))
    ref[0] = [1.0, 2.0, 3.0]
    est = VehicleEstimate(ref[0], np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    _, out = ctrl.step(0.0, ref, est, ControllerState())
    assert out.rotor_radps == pytest.approx(np.full(4, CF.hover_rotor_radps), rel=1e-12)
    assert out.thrust_norm == pytest.approx(CF.hover_thrust_norm)
    assert out.q_sp_wxyz == pytest.approx([1, 0, 0, 0]) and out.tilt_deg == pytest.approx(0.0)


def test_step_and_update_are_the_same_function():
    rng = np.random.default_rng(2)
    traj = random_c4_trajectory(rng)
    a, b = FlatnessController(SIH), FlatnessController(SIH)
    state = ControllerState()
    for k in range(200):
        t = 0.004 * k
        est = VehicleEstimate(rng.normal(size=3), rng.normal(size=3), [1.0, 0.1, 0.0, 0.0],
                              rng.normal(size=3) * 0.1)
        state, out_pure = a.step(t, traj.flat_outputs(t), est, state, *yaw_ref(t))
        out_held = b.update(t, traj.flat_outputs(t), est, *yaw_ref(t))
        assert np.array_equal(out_pure.rotor_radps, out_held.rotor_radps)
        assert np.array_equal(out_pure.q_sp_wxyz, out_held.q_sp_wxyz)
    assert np.array_equal(state.int_e_p_ms, b.state.int_e_p_ms)
    b.reset()
    assert b.state.t_s is None


@pytest.mark.parametrize("params", [CF, SIH], ids=["crazyflie", "px4_sih_quad"])
def test_random_states_never_break_limits_or_produce_nan(params):
    """Fuzz: wild estimates and references; rotors within (1.9), tilt within (1.8)."""
    rng = np.random.default_rng(3)
    tilt_max = 30.0
    ctrl = FlatnessController(params, tilt_max_deg=tilt_max)
    state = ControllerState()
    for k in range(2000):
        ref = rng.normal(size=(5, 3)) * [[5], [5], [20], [100], [1000]]
        if k % 10 == 0:
            ref[2] = [0.0, 0.0, -GRAVITY_MPS2]  # free fall reference
        q = rng.normal(size=4)
        est = VehicleEstimate(rng.normal(size=3) * 10, rng.normal(size=3) * 5,
                              q / np.linalg.norm(q), rng.normal(size=3) * 10)
        state, out = ctrl.step(0.004 * k, ref, est, state, *rng.normal(size=3))
        assert np.all(np.isfinite(out.rotor_radps)) and np.all(np.isfinite(out.q_sp_wxyz))
        assert np.all(out.rotor_radps <= params.rotor_max_radps)
        assert np.all(out.rotor_radps >= params.rotor_min_radps)
        assert out.tilt_deg <= tilt_max + 1e-9
        assert 0.0 <= out.thrust_norm <= 1.0
        assert np.linalg.norm(out.q_sp_wxyz) == pytest.approx(1.0)
        if k % 10 == 0:
            assert not out.feasible


def test_infeasible_reference_is_flagged_and_tilt_limited():
    ctrl = FlatnessController(SIH, tilt_max_deg=30)
    ref = np.zeros((5, 3))
    ref[0] = [0.0, 0.0, 2.0]
    ref[2] = [15.0, 0.0, 0.0]  # 57 degrees of tilt
    est = VehicleEstimate(ref[0], np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    _, out = ctrl.step(0.0, ref, est, ControllerState())
    assert not out.feasible and out.tilt_limited
    assert out.tilt_deg == pytest.approx(30.0)


def test_integral_is_bounded_and_frozen_while_limited():
    gains = ControllerGains()
    ctrl = FlatnessController(SIH, gains)
    ref = np.zeros((5, 3))
    ref[0] = [0.2, 0.0, 1.0]
    p = np.array([0.0, 0.0, 1.0])
    level = VehicleEstimate(p, np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    # A 0.5 degree tilt cone cannot hold the 7.5 degrees the error asks for: the output is
    # tilt-limited, so the integral stops growing after the first step (conditional
    # integration).
    tight = FlatnessController(SIH, gains, tilt_max_deg=0.5)
    state = ControllerState()
    for k in range(100):
        state, out = tight.step(0.004 * k, ref, level, state)
    assert out.tilt_limited and state.int_e_p_ms[0] == pytest.approx(0.2 * 0.004)
    # With the attitude following the setpoint the integral winds up to its clamp.
    state, est = ControllerState(), level
    for k in range(5000):
        state, out = ctrl.step(0.004 * k, ref, est, state)
        est = VehicleEstimate(p, np.zeros(3), out.q_sp_wxyz, np.zeros(3))
    assert gains.ki_xy * state.int_e_p_ms[0] == pytest.approx(gains.int_max_mps2)
    # A gap longer than dt_max_s is not integrated.
    fresh = ControllerState(state.t_s, (0.0, 0.0, 0.0), state.rotor_model_radps,
                            state.rotor_cmd_radps, False)
    gap, _ = ctrl.step(state.t_s + 1.0, ref, est, fresh)
    assert gap.int_e_p_ms == (0.0, 0.0, 0.0)
    step, _ = ctrl.step(state.t_s + 0.004, ref, est, fresh)
    assert step.int_e_p_ms[0] == pytest.approx(0.2 * 0.004)


def test_bad_input_raises():
    ctrl = FlatnessController(CF)
    est = VehicleEstimate(np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    with pytest.raises(ValueError, match="ref"):
        ctrl.step(0.0, np.zeros((4, 3)), est, ControllerState())
    state, _ = ctrl.step(1.0, np.zeros((5, 3)), est, ControllerState())
    with pytest.raises(ValueError, match="before"):
        ctrl.step(0.5, np.zeros((5, 3)), est, state)
    with pytest.raises(ValueError, match="ki_xy"):
        ControllerGains(ki_xy=100.0)
    with pytest.raises(ValueError, match="tilt_max_deg"):
        FlatnessController(CF, tilt_max_deg=95.0)
    with pytest.raises(ValueError, match="p_m"):
        VehicleEstimate(np.zeros(2), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))


def test_attitude_gains_are_placed_for_the_vehicle():
    # The rule of gains_for, computed here from the vehicle files: omega = min(0.3 / 15 ms,
    # sqrt(alpha / 20 deg)). The Crazyflie keeps the defaults (the rotor term binds); the
    # 1-kg quad, with a seventh of the roll authority, gets a slower attitude loop.
    assert gains_for(CF) == ControllerGains()
    alpha = alpha_available_radps2(SIH)
    # two rotors up, two down by the hover thrust (2.45 N, the smaller margin to 0 and 5 N)
    assert alpha == pytest.approx(4 * 0.2 * (9.80665 / 4) / 0.025)
    omega = math.sqrt(alpha / math.radians(20.0))
    g = gains_for(SIH)
    assert (g.k_att_rp, g.k_rate_rp) == pytest.approx((omega**2, 1.8 * omega))
    assert 14.0 < omega < 16.0
    assert gains_for(SIH, control_period_s=0.01).control_period_s == 0.01
    assert gains_for(SIH, k_att_rp=300.0).k_att_rp == 300.0
    assert FlatnessController(SIH).gains == g  # the default of a controller


@pytest.mark.parametrize("tilt_deg", [15.0, 20.0])
def test_a_20_degree_attitude_step_stays_within_the_1kg_quads_rotor_authority(tilt_deg):
    # From level, a reference asking for tilt_deg of horizontal thrust: with the placed
    # gains the attitude law asks for no more angular acceleration than the rotors give, so
    # the allocation is not saturated; the vehicle-independent defaults saturate it.
    ref = np.zeros((5, 3))
    ref[0] = [0.0, 0.0, 2.0]
    ref[2] = [GRAVITY_MPS2 * math.tan(math.radians(tilt_deg)), 0.0, 0.0]
    est = VehicleEstimate(ref[0], np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    _, placed = FlatnessController(SIH, tilt_max_deg=35.0).step(0.0, ref, est, ControllerState())
    _, default = FlatnessController(SIH, ControllerGains(), tilt_max_deg=35.0).step(
        0.0, ref, est, ControllerState())
    assert placed.feasible and not placed.saturated
    assert default.saturated


def test_the_simulators_unchecked_estimate_is_the_checked_one_bit_for_bit():
    """``VehicleEstimate.of_simulator`` (the lockstep's, unchecked) builds the very numbers
    of the checked constructor, the quaternion normalised alike."""
    rng = np.random.default_rng(5)
    for _ in range(200):
        p, v, w = rng.normal(size=3) * 50, rng.normal(size=3) * 5, rng.normal(size=3)
        q = rng.normal(size=4)
        q = q / np.linalg.norm(q) * (1.0 + 1e-9 * rng.normal())  # unit to integrator drift
        a, b = VehicleEstimate(p, v, q, w), VehicleEstimate.of_simulator(p, v, q, w)
        for name in ("p_m", "v_mps", "q_wxyz", "w_radps"):
            x, y = getattr(a, name), getattr(b, name)
            assert x.tobytes() == y.tobytes() and not y.flags.writeable
