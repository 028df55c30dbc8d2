"""Software quadrotor, vehicle parameter files and rotor allocation, against closed forms."""

import math

import numpy as np
import pytest

from onboard.config.vehicles import load_vehicle, vehicle_names
from onboard.control.frames import (
    quat_from_axis_angle,
    quat_from_euler_zyx,
    quat_to_rotmat,
    tilt_angle_rad,
)
from onboard.control.vehicle import GRAVITY_MPS2, VehicleParams, VehicleParamsError, allocate
from sim_bridge.physics.quadrotor import (
    AttitudeCommand,
    AttitudeGains,
    Quadrotor,
    QuadState,
    RotorCommand,
    SensorNoise,
)
from sim_bridge.physics.wind import ConstantWind, GustWind, TurbulentWind

# RK4 at 1 ms on these dynamics (time constants >= 50 ms): local error ~ (dt/tau)^5, so
# closed-form comparisons over ~1 s hold to well below 1e-8 relative; 1e-7 leaves margin.
RK4_REL_TOL = 1e-7
# Allocation is a 4x4 linear solve of O(1) numbers: round-off ~1e-15 relative.
ALLOC_REL_TOL = 1e-9
VEHICLES = ("crazyflie", "px4_sih_quad")

CF = load_vehicle("crazyflie")
SIH = load_vehicle("px4_sih_quad")


# ---- vehicle files ----------------------------------------------------------------------
def test_shipped_vehicles_load_with_documented_figures():
    assert set(VEHICLES) <= set(vehicle_names())
    # quadrotor.md: Crazyflie thrust-to-weight ~1.95; SIH 4 x 5 N rotors.
    assert CF.thrust_to_weight == pytest.approx(1.95, abs=0.01)
    assert SIH.thrust_max_n == pytest.approx(20.0)
    for p in (CF, SIH):
        assert 4 * p.k_eta * p.hover_rotor_radps**2 == pytest.approx(p.mass_kg * GRAVITY_MPS2)
        assert p.hover_thrust_norm == pytest.approx(1.0 / p.thrust_to_weight)
        assert p.thrust_min_n == pytest.approx(4 * p.k_eta * p.rotor_min_radps**2)
        assert VehicleParams(**p.to_dict()).to_dict() == p.to_dict()


def _write(tmp_path, body: str):
    f = tmp_path / "v.toml"
    f.write_text("[vehicle]\n" + body)
    return f


GOOD = """name = "t"
mass_kg = 1.0
inertia_kgm2 = [0.01, 0.01, 0.02]
arm_m = 0.2
k_eta = 5e-6
k_m = 1e-7
tau_m_s = 0.05
rotor_min_radps = 0.0
rotor_max_radps = 1000.0
tracking_bound_m = 0.2
"""


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (("mass_kg = 1.0", "mass_kg = -1.0"), "mass_kg"),
        (("mass_kg = 1.0", 'mass_kg = "heavy"'), "mass_kg"),
        (("inertia_kgm2 = [0.01, 0.01, 0.02]", "inertia_kgm2 = [0.01, 0.02]"), "inertia_kgm2"),
        (("tau_m_s = 0.05", "tau_m_s = 5.0"), "tau_m_s"),
        (("rotor_min_radps = 0.0", "rotor_min_radps = 2000.0"), "rotor_min_radps"),
        (("rotor_max_radps = 1000.0", "rotor_max_radps = 500.0"), "rotor_max_radps"),
        (("arm_m = 0.2", "arm_m = 0.2\nspeed_mps = 3"), "speed_mps"),
        (("k_m = 1e-7\n", ""), "k_m"),
        (("tracking_bound_m = 0.2\n", ""), "tracking_bound_m"),
        (("tracking_bound_m = 0.2", "tracking_bound_m = 200.0"), "tracking_bound_m"),
    ],
)
def test_bad_vehicle_file_names_the_field(tmp_path, change, field):
    f = _write(tmp_path, GOOD.replace(*change))
    with pytest.raises(VehicleParamsError) as err:
        load_vehicle(f)
    assert err.value.field == field
    assert field in str(err.value) and str(f) in str(err.value)


def test_good_file_and_missing_vehicle(tmp_path):
    assert load_vehicle(_write(tmp_path, GOOD)).mass_kg == 1.0
    with pytest.raises(FileNotFoundError, match="crazyflie"):
        load_vehicle("no_such_vehicle")


# ---- allocation -------------------------------------------------------------------------
@pytest.mark.parametrize("name", VEHICLES)
def test_allocation_inverts_reachable_wrenches(name):
    p = load_vehicle(name)
    rng = np.random.default_rng(1)
    A = p.allocation_matrix
    for _ in range(200):
        f = rng.uniform(0.2, 0.8, 4) * p.rotor_thrust_max_n  # a reachable rotor thrust set
        wrench = A @ f
        out = allocate(p, wrench[0], wrench[1:])
        assert not out.saturated
        assert np.allclose(A @ (p.k_eta * out.rotor_radps**2), wrench, rtol=ALLOC_REL_TOL,
                           atol=ALLOC_REL_TOL * p.thrust_max_n)


def _wrench(p, rotor):
    return p.allocation_matrix @ (p.k_eta * np.asarray(rotor) ** 2)


def test_allocation_keeps_roll_pitch_and_sacrifices_yaw_then_collective():
    p = CF
    hover = p.mass_kg * GRAVITY_MPS2
    tau_rp = 0.2 * p.rotor_thrust_max_n * p.lever_m
    # Huge yaw demand: roll/pitch and thrust exact, yaw reduced but same sign.
    out = allocate(p, hover, [tau_rp, -tau_rp, 1.0])
    w = _wrench(p, out.rotor_radps)
    assert out.saturated
    assert w[0] == pytest.approx(hover) and w[1] == pytest.approx(tau_rp)
    assert w[2] == pytest.approx(-tau_rp) and 0 < w[3] < 1.0
    # Full thrust plus roll: roll kept, collective reduced to make room.
    out = allocate(p, p.thrust_max_n, [tau_rp, 0.0, 0.0])
    w = _wrench(p, out.rotor_radps)
    assert out.saturated and w[1] == pytest.approx(tau_rp) and w[0] < p.thrust_max_n
    # Impossible roll: rotors at the limits, roll reduced but as large as the rotors allow.
    out = allocate(p, hover, [100.0, 0.0, 0.0])
    assert out.saturated
    assert np.all(out.rotor_radps <= p.rotor_max_radps)
    assert np.all(out.rotor_radps >= p.rotor_min_radps)
    assert _wrench(p, out.rotor_radps)[1] == pytest.approx(2 * p.lever_m * p.rotor_thrust_max_n)


# ---- free dynamics against closed forms -------------------------------------------------
def test_hover_is_an_equilibrium():
    for p in (CF, SIH):
        s = QuadState.hover_at([1.0, 2.0, 3.0], p, yaw_rad=0.7)
        out = Quadrotor(p).advance(s, RotorCommand(s.rotor_radps), 0.0, 2.0)
        assert np.allclose(out.p_m, s.p_m, atol=1e-9)
        assert np.allclose(out.q_wxyz, s.q_wxyz, atol=1e-12)


def test_free_fall_and_rotor_lag_closed_forms():
    p = SIH
    n1 = 800.0
    s = QuadState(np.array([0.0, 0.0, 100.0]), np.zeros(3), np.array([1.0, 0, 0, 0]),
                  np.zeros(3), np.zeros(4))
    t = 0.5
    out = Quadrotor(p).advance(s, RotorCommand(np.full(4, n1)), 0.0, t)
    # n(t) = n1 (1 - exp(-t / tau_m)) for a step from rest.
    assert out.rotor_radps == pytest.approx(np.full(4, n1 * (1 - math.exp(-t / p.tau_m_s))),
                                            rel=RK4_REL_TOL)
    # Free fall with no thrust at all: z = z0 - g t^2 / 2 (RK4 is exact on polynomials).
    out = Quadrotor(p).advance(s, RotorCommand(np.zeros(4)), 0.0, 1.0)
    assert out.p_m[2] == pytest.approx(100.0 - 0.5 * GRAVITY_MPS2, rel=1e-12)
    assert out.v_mps[2] == pytest.approx(-GRAVITY_MPS2, rel=1e-12)


def test_rotor_speed_never_leaves_its_limits():
    p = CF
    quad = Quadrotor(p)
    s = QuadState.hover_at([0, 0, 5.0], p)
    for cmd in (np.full(4, 1e5), np.array([3000.0, 0.0, 2600.0, -5.0])):
        x = s
        for k in range(100):
            x = quad.step(x, RotorCommand(cmd), 1e-3 * k)
            assert np.all(x.rotor_radps <= p.rotor_max_radps)
            assert np.all(x.rotor_radps >= p.rotor_min_radps)


def test_torque_free_rotation_conserves_angular_momentum_and_energy():
    """Equal rotors give zero torque: L = R J w (world) and w.Jw/2 are invariants."""
    p = SIH
    J = np.diag(p.inertia_kgm2)
    s = QuadState(np.array([0, 0, 50.0]), np.zeros(3), quat_from_axis_angle([1, 2, 3], 0.4),
                  np.array([2.0, -1.0, 3.0]), np.zeros(4))
    out = Quadrotor(p).advance(s, RotorCommand(np.zeros(4)), 0.0, 1.0)
    L0 = quat_to_rotmat(s.q_wxyz) @ J @ s.w_radps
    L1 = quat_to_rotmat(out.q_wxyz) @ J @ out.w_radps
    assert np.allclose(L1, L0, rtol=RK4_REL_TOL, atol=RK4_REL_TOL * np.linalg.norm(L0))
    e0, e1 = s.w_radps @ J @ s.w_radps, out.w_radps @ J @ out.w_radps
    assert e1 == pytest.approx(e0, rel=RK4_REL_TOL)


def test_single_rotor_torque_directions_match_the_layout():
    """Rotors 2, 3 (left) speed up -> +x roll rate; rotors 2, 4 (rear) -> +y (nose down)."""
    p = CF
    quad = Quadrotor(p)
    s = QuadState.hover_at([0, 0, 5], p)
    n = p.hover_rotor_radps
    for idx, axis, sign in (((1, 2), 0, 1), ((1, 3), 1, 1), ((2, 3), 2, 1), ((0, 1), 2, -1)):
        rot = np.full(4, n)
        rot[list(idx)] *= 1.05
        spun = QuadState(s.p_m, s.v_mps, s.q_wxyz, s.w_radps, rot)
        d = quad.derivative(spun, RotorCommand(rot), 0.0)
        assert np.sign(d[10 + axis]) == sign
        others = [a for a in range(3) if a != axis]
        assert np.allclose(d[10 + np.array(others)], 0.0, atol=1e-9)


def test_step_and_advance_agree_exactly():
    p = CF
    quad = Quadrotor(p, wind=TurbulentWind(seed=3, drag_n_per_mps=0.01), drag=True)
    s = QuadState.hover_at([0, 0, 1.0], p)
    cmd = AttitudeCommand(quat_from_euler_zyx(0.1, -0.05, 0.2), 0.55)
    x = s
    for k in range(40):
        x = quad.step(x, cmd, 0.3 + k * quad.dt_s)
    y = quad.advance(s, cmd, 0.3, 40 * quad.dt_s)
    assert np.array_equal(x.p_m, y.p_m) and np.array_equal(x.rotor_radps, y.rotor_radps)


# ---- ground -----------------------------------------------------------------------------
def test_ground_holds_a_landed_vehicle_and_lets_it_take_off():
    p = CF
    quad = Quadrotor(p)
    s = QuadState.landed_at([1.0, 1.0, 0.3], p)
    idle = quad.advance(s, RotorCommand(np.full(4, 0.9 * p.hover_rotor_radps)), 0.0, 1.0)
    assert idle.on_ground and not idle.crashed and idle.p_m[2] == 0.0
    up = quad.advance(s, RotorCommand(np.full(4, 1.1 * p.hover_rotor_radps)), 0.0, 1.0)
    assert not up.on_ground and up.p_m[2] > 0.1


def test_hard_or_tilted_touchdown_is_a_crash_and_gentle_is_not():
    p = CF
    quad = Quadrotor(p)
    fall = QuadState(np.array([0, 0, 0.5]), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3),
                     np.zeros(4))
    hit = quad.advance(fall, RotorCommand(np.zeros(4)), 0.0, 1.0)  # sqrt(2 g 0.5) = 3.1 m/s
    assert hit.crashed and hit.p_m[2] == 0.0
    assert quad.advance(hit, RotorCommand(np.full(4, 2500.0)), 1.0, 0.5) == hit  # sticky
    gentle = QuadState(np.array([0, 0, 0.01]), np.array([0, 0, -0.3]), np.array([1.0, 0, 0, 0]),
                       np.zeros(3), np.full(4, p.hover_rotor_radps))
    down = quad.advance(gentle, RotorCommand(np.full(4, p.hover_rotor_radps)), 0.0, 0.2)
    assert down.on_ground and not down.crashed
    tilted = QuadState(gentle.p_m, gentle.v_mps, quat_from_euler_zyx(0.8, 0, 0), np.zeros(3),
                       gentle.rotor_radps)
    assert quad.advance(tilted, RotorCommand(np.zeros(4)), 0.0, 0.2).crashed


# ---- wind and drag ----------------------------------------------------------------------
def test_wind_and_drag_forces_in_the_derivative():
    p = CF
    s = QuadState.hover_at([0, 0, 1.0], p, yaw_rad=0.3)
    wind = ConstantWind([3.0, 0.0, 0.0], drag_n_per_mps=0.01)
    d = Quadrotor(p, wind=wind).derivative(s, RotorCommand(s.rotor_radps), 0.0)
    assert d[3:6] == pytest.approx([0.01 * 3.0 / p.mass_kg, 0.0, 0.0], abs=1e-12)
    moving = QuadState(s.p_m, np.array([1.0, -2.0, 0.5]), quat_from_euler_zyx(0.2, 0.1, 0.3),
                       np.zeros(3), s.rotor_radps)
    R = quat_to_rotmat(moving.q_wxyz)
    base = Quadrotor(p).derivative(moving, RotorCommand(s.rotor_radps), 0.0)[3:6]
    dragged = Quadrotor(p, drag=True).derivative(moving, RotorCommand(s.rotor_radps), 0.0)[3:6]
    expected = -R @ np.diag(p.drag_n_per_mps) @ R.T @ moving.v_mps / p.mass_kg
    assert dragged - base == pytest.approx(expected, abs=1e-12)


def test_turbulence_is_deterministic_by_seed_with_the_stated_variance():
    a, b, c = (TurbulentWind(seed=s, drag_n_per_mps=0.01, sigma_mps=[1.0, 0.5, 0.2])
               for s in (7, 7, 8))
    t = np.arange(0.0, 4000.0, 0.1)
    va = np.array([a.air_velocity_mps(x, None) for x in t])
    vb = np.array([b.air_velocity_mps(x, None) for x in t[:50]])
    assert np.array_equal(va[:50], vb)
    assert not np.allclose(va[:50], [c.air_velocity_mps(x, None) for x in t[:50]])
    # 4000 s is 2000 correlation times: the sample std of one realisation is within a few %
    # of sigma (std error ~ sigma / sqrt(2 * 1000)); 6 % covers 3+ standard errors.
    assert va.std(axis=0) == pytest.approx([1.0, 0.5, 0.2], rel=0.06)


def test_gust_is_a_smooth_one_minus_cosine():
    g = GustWind([1.0, 0, 0], [2.0, 0, 0], t_start_s=1.0, duration_s=2.0, drag_n_per_mps=0.01,
                 period_s=10.0)
    vals = [g.air_velocity_mps(t, None)[0] for t in (0.5, 1.0, 1.5, 2.0, 3.0, 12.0)]
    assert vals == pytest.approx([1.0, 1.0, 2.0, 3.0, 1.0, 3.0])


# ---- built-in attitude controller -------------------------------------------------------
@pytest.mark.parametrize("name", VEHICLES)
def test_attitude_command_settles_to_the_setpoint(name):
    p = load_vehicle(name)
    quad = Quadrotor(p)
    q_sp = quat_from_euler_zyx(0.2, -0.15, 0.5)
    cmd = AttitudeCommand(q_sp, p.hover_thrust_norm)
    out = quad.advance(QuadState.hover_at([0, 0, 20.0], p), cmd, 0.0, 1.5)
    err = quat_to_rotmat(q_sp).T @ quat_to_rotmat(out.q_wxyz)
    assert math.degrees(math.acos(min(1.0, (np.trace(err) - 1) / 2))) < 0.5
    assert np.linalg.norm(out.w_radps) < 0.05


def test_rate_command_holds_the_body_rate():
    p = SIH
    cmd = AttitudeCommand(np.array([1.0, 0, 0, 0]), p.hover_thrust_norm,
                          body_rates_ff_radps=np.array([0.0, 0.0, 1.0]), ignore_attitude=True)
    out = Quadrotor(p).advance(QuadState.hover_at([0, 0, 20.0], p), cmd, 0.0, 1.0)
    assert out.w_radps == pytest.approx([0.0, 0.0, 1.0], abs=0.02)
    assert tilt_angle_rad(out.q_wxyz) < 1e-6


def test_attitude_gains_are_validated():
    with pytest.raises(ValueError, match="att_p"):
        AttitudeGains(att_p=(1.0, -1.0, 1.0))


# ---- measurement and input checks -------------------------------------------------------
def test_sensor_noise_has_the_stated_sigma_and_is_seeded():
    noise = SensorNoise(pos_sigma_m=0.05, vel_sigma_mps=0.1)
    s = QuadState.hover_at([1.0, 2.0, 3.0], CF)
    rng = np.random.default_rng(11)
    samples = [noise.measure(s, rng) for _ in range(3000)]
    p = np.array([a for a, _ in samples]) - s.p_m
    v = np.array([b for _, b in samples])
    # std of a 3000-sample std estimate is sigma/sqrt(6000) = 1.3 %; 5 % is > 3 of those.
    assert p.std(axis=0) == pytest.approx([0.05] * 3, rel=0.05)
    assert v.std(axis=0) == pytest.approx([0.1] * 3, rel=0.05)
    again = noise.measure(s, np.random.default_rng(11))
    assert np.array_equal(again[0], samples[0][0])


@pytest.mark.parametrize(
    "call",
    [
        lambda: QuadState(np.zeros(2), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3),
                          np.zeros(4)),
        lambda: QuadState(np.zeros(3), np.zeros(3), np.zeros(4), np.zeros(3), np.zeros(4)),
        lambda: AttitudeCommand(np.array([1.0, 0, 0, 0]), 1.5),
        lambda: Quadrotor(CF, dt_s=0.1),
        lambda: Quadrotor(CF).advance(QuadState.hover_at([0, 0, 1], CF),
                                      RotorCommand(np.zeros(4)), 0.0, 0.0105),
        lambda: ConstantWind([1.0, 2.0], drag_n_per_mps=0.1),
        lambda: TurbulentWind(seed=1, drag_n_per_mps=-1.0),
        lambda: SensorNoise(-1.0, 0.0),
    ],
)
def test_bad_input_raises_value_error(call):
    with pytest.raises(ValueError):
        call()


# ---- contract: every wind model --------------------------------------------------------
WIND_MODELS = [
    ConstantWind([3.0, -1.0, 0.2], drag_n_per_mps=0.01),
    GustWind([1.0, 0, 0], [0.0, 3.0, 0.5], t_start_s=0.5, duration_s=1.0, drag_n_per_mps=0.02),
    TurbulentWind(seed=5, drag_n_per_mps=0.03, mean_mps=[2.0, 0.0, 0.0]),
]


@pytest.mark.parametrize("wind", WIND_MODELS, ids=lambda w: type(w).__name__)
def test_every_wind_model_honours_the_protocol(wind):
    from sim_bridge.physics.wind import Wind

    assert isinstance(wind, Wind)
    p, v = np.array([1.0, 2.0, 3.0]), np.array([0.5, -0.2, 0.1])
    for t in (0.0, 0.7, 3.3):
        w = wind.air_velocity_mps(t, p)
        assert w.shape == (3,) and np.all(np.isfinite(w))
        assert np.array_equal(w, wind.air_velocity_mps(t, p))  # pure in t
        assert wind.force_n(t, p, v) == pytest.approx(wind.drag_n_per_mps * (w - v))
    # The simulator applies the same force: derivative of velocity = thrust + wind - g.
    s = QuadState.hover_at(p, CF)
    d = Quadrotor(CF, wind=wind).derivative(s, RotorCommand(s.rotor_radps), 0.7)
    assert d[3:6] == pytest.approx(wind.force_n(0.7, p, s.v_mps) / CF.mass_kg, abs=1e-12)


@pytest.mark.parametrize("wind", [TurbulentWind(5, 0.01, np.array([1.0, -0.5, 0.0])),
                                  ConstantWind(np.array([2.0, 0.0, 0.5]), 0.01)])
def test_a_wind_at_many_times_is_the_same_as_at_each(wind):
    """The physics asks for a control period's air velocities in one call: they must be the
    per-time numbers to the bit (a run's summary is pinned to them), at any time."""
    rng = np.random.default_rng(3)
    quad = Quadrotor(load_vehicle("crazyflie"), wind=wind, dt_s=1e-3)
    for t0 in rng.uniform(0.0, 600.0, 200):
        many = quad.air_steps(float(t0), (0.0, 0.0, 1.0), 4)
        each = np.array([wind.air_velocity_mps(float(t0) + k * 1e-3, np.zeros(3))
                         for k in range(4)])
        assert many.shape == (4, 3) and np.array_equal(many, each), t0


def test_winds_of_one_air_share_a_batch_and_others_do_not():
    """The batched turbulence is remembered for the next model of the same air (the other
    vehicle): what it returns must be that model's own numbers, and a model of other air
    (seed, sigma, modes) or other times must not be handed the remembered batch."""
    t = 12.0 + np.arange(4) * 1e-3
    a = TurbulentWind(5, 0.01, np.array([1.0, 0.0, 0.0]))
    same_air = TurbulentWind(5, 0.03, np.array([-1.0, 2.0, 0.0]))  # other drag, other mean
    others = [TurbulentWind(6, 0.01), TurbulentWind(5, 0.01, sigma_mps=np.array([2.0, 1.0, 0.5])),
              TurbulentWind(5, 0.01, n_modes=32), TurbulentWind(5, 0.01, correlation_time_s=1.0)]
    for w in [same_air, *others]:
        a.air_velocities_mps(t)  # remembered
        each = np.array([w.air_velocity_mps(float(x), np.zeros(3)) for x in t])
        assert np.array_equal(w.air_velocities_mps(t), each)
    a.air_velocities_mps(t)
    later = t + 1e-3
    assert np.array_equal(a.air_velocities_mps(later),
                          [a.air_velocity_mps(float(x), np.zeros(3)) for x in later])
