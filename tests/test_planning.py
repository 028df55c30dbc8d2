"""Planning unit T: segments, limit checks, every task, the algorithm.

Independent references: dense sampling of the planned trajectories (speed, tilt, thrust,
separation computed pointwise from the evaluated derivatives), closed forms (method.md's
rest-segment control points), the task goals themselves.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.config.vehicles import load_vehicle
from onboard.control.vehicle import GRAVITY_MPS2
from onboard.planning.limits import Limits, check_limits, check_limits_cylindrical
from onboard.planning.planner import (
    C4_TOL,
    BrakeToHover,
    CircularSpeedChange,
    Evade,
    GoTo,
    HeightChange,
    Infeasible,
    KeepSeparation,
    ViaPoints,
    _search,
    _verify,
    plan,
)
from onboard.trajectories.bezier import BezierCurve
from onboard.trajectories.cylindrical import CylindricalTrajectory
from onboard.trajectories.segments import rest_segment, segment_from_derivatives
from onboard.trajectories.trajectory import Trajectory, distance_extrema

LIMITS = Limits(v_max_mps=3.0, tilt_max_deg=25.0, thrust_min_mps2=2.0, thrust_max_mps2=18.0)
# Dense sampling step [s] for the independent checks; sampled values may sit below the true
# extremum, never above a sound bound, so comparisons against bounds need no slack beyond
# rounding (1e-9).
SAMPLE_DT = 2e-3
ROUND = 1e-9
SETTINGS = settings(max_examples=30, deadline=None)


def sampled(traj, t0, t1):
    """Pointwise speed, tilt [deg], thrust norm [m/s^2] of a trajectory (cartesian)."""
    t = np.linspace(t0, t1, int(math.ceil((t1 - t0) / SAMPLE_DT)) + 1)  # never past t1
    v = traj.eval(t, 1)
    a = traj.eval(t, 2)
    f = a + [0.0, 0.0, GRAVITY_MPS2]
    tilt = np.degrees(np.arctan2(np.hypot(f[:, 0], f[:, 1]), f[:, 2]))
    return np.linalg.norm(v, axis=1), tilt, np.linalg.norm(f, axis=1)


def assert_within_limits(traj, t0, t1, limits=LIMITS, reactive=False):
    speed, tilt, thrust = sampled(traj, t0, t1)
    assert speed.max() <= limits.speed_cap_mps(reactive) + ROUND
    assert tilt.max() <= limits.tilt_max_deg + ROUND
    assert limits.thrust_min_mps2 - ROUND <= thrust.min()
    assert thrust.max() <= limits.thrust_max_mps2 + ROUND


def state(p, v=(0.0, 0.0, 0.0), a=(0.0, 0.0, 0.0)):
    s = np.zeros((5, 3))
    s[0], s[1], s[2] = p, v, a
    return s


# -- segments ----------------------------------------------------------------------------
@SETTINGS
@given(st.integers(0, 2**32 - 1), st.floats(0.1, 10.0), st.integers(1, 3))
def test_segment_from_derivatives_meets_both_ends(seed, duration, dim):
    rng = np.random.default_rng(seed)
    d0, d1 = rng.normal(size=(5, dim)), rng.normal(size=(5, dim))
    seg = segment_from_derivatives(d0, d1, 2.0, 2.0 + duration)
    traj = Trajectory([seg])
    # The k-th derivative is recovered from k-th differences of the points scaled by
    # 9!/(9-k)!/T^k: rounding of the points (a few eps |b|) is amplified by that factor.
    eps = np.finfo(float).eps
    amp = np.array([math.factorial(9) / math.factorial(9 - k) / duration**k for k in range(5)])
    tol = 1e-9 + 64 * eps * np.abs(seg.points).max() * amp
    for flat, ref in ((traj.flat_outputs(2.0), d0), (traj.flat_outputs(2.0 + duration), d1)):
        assert np.all(np.abs(flat - ref).max(axis=1) <= tol)


def test_rest_segment_matches_the_closed_form_of_method_md():
    p0, v0, p1, v1 = np.array([1.0, 2, 3]), np.array([0.5, 0, -1]), np.array([4.0, 0, 2]), \
        np.array([0.0, 1, 0])
    dur = 2.5
    seg = rest_segment(p0, v0, p1, v1, 0.0, dur)
    for k in range(5):  # b_k = p0 + k v0 T / 9,  b_{9-k} = p1 - k v1 T / 9
        np.testing.assert_allclose(seg.points[k], p0 + k * v0 * dur / 9, atol=1e-12)
        np.testing.assert_allclose(seg.points[9 - k], p1 - k * v1 * dur / 9, atol=1e-12)
    flat = Trajectory([seg]).flat_outputs(0.0)
    assert np.abs(flat[2:]).max() < 1e-9  # (1.12): a = j = s = 0 at the ends


def test_segment_bad_input():
    good = np.zeros((5, 3))
    with pytest.raises(ValueError, match="start_derivs"):
        segment_from_derivatives(np.zeros((4, 3)), good, 0.0, 1.0)
    with pytest.raises(ValueError, match="end_derivs"):
        segment_from_derivatives(good, np.zeros((5, 2)), 0.0, 1.0)
    with pytest.raises(ValueError, match="finite"):
        segment_from_derivatives(good + np.nan, good, 0.0, 1.0)
    with pytest.raises(ValueError, match="t1 must be > t0"):
        segment_from_derivatives(good, good, 1.0, 1.0)


# -- limits ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(v_max_mps=0.0), "v_max_mps"),
        (dict(v_max_mps=float("nan")), "v_max_mps"),
        (dict(tilt_max_deg=90.0), "tilt_max_deg"),
        (dict(thrust_min_mps2=10.0), "hover"),
        (dict(thrust_max_mps2=9.0), "hover"),
        (dict(reactive_speed_factor=0.9), "reactive_speed_factor"),
    ],
)
def test_limits_reject_impossible_values(kwargs, match):
    base = dict(v_max_mps=3.0, tilt_max_deg=25.0, thrust_min_mps2=2.0, thrust_max_mps2=18.0)
    with pytest.raises(ValueError, match=match):
        Limits(**{**base, **kwargs})


def test_limits_from_vehicle_real_and_duck_typed():
    cf = load_vehicle("crazyflie")
    lim = Limits.from_vehicle(cf, 1.0, 20.0, headroom=0.0)
    assert lim.thrust_max_mps2 == pytest.approx(cf.thrust_max_n / cf.mass_kg)
    assert lim.thrust_min_mps2 == pytest.approx(cf.thrust_min_n / cf.mass_kg)
    duck = SimpleNamespace(mass_kg=2.0, thrust_min_n=2.0, thrust_max_n=40.0)
    lim = Limits.from_vehicle(duck, 2.0, 30.0, headroom=0.2)
    assert lim.thrust_max_mps2 == pytest.approx(0.8 * 20.0)
    assert lim.thrust_min_mps2 == pytest.approx(1.0 + 0.2 * 20.0)
    with pytest.raises(ValueError, match="hover"):  # 50 % headroom leaves no hover thrust
        Limits.from_vehicle(SimpleNamespace(mass_kg=1.0, thrust_min_n=0.0, thrust_max_n=15.0),
                            1.0, 20.0, headroom=0.5)


@SETTINGS
@given(st.integers(0, 2**32 - 1))
def test_check_limits_bounds_dominate_sampled_values(seed):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(10, 3)) * rng.uniform(0.1, 3.0)
    traj = Trajectory([BezierCurve(pts, 0.0, rng.uniform(1.0, 6.0))])
    rep = check_limits(traj, LIMITS)
    speed, tilt, thrust = sampled(traj, traj.t0, traj.t1)
    assert rep.speed_max_mps >= speed.max() - ROUND
    assert rep.tilt_max_deg >= tilt.max() - ROUND
    assert rep.thrust_min_mps2 <= thrust.min() + ROUND
    assert rep.thrust_max_mps2 >= thrust.max() - ROUND
    if rep.ok:
        assert_within_limits(traj, traj.t0, traj.t1)


@SETTINGS
@given(st.integers(0, 2**32 - 1))
def test_cylindrical_check_bounds_dominate_sampled_values(seed):
    rng = np.random.default_rng(seed)
    pts = np.column_stack([np.cumsum(rng.uniform(-0.5, 1.0, 10)), rng.uniform(1.0, 3.0, 10)])
    cyl = CylindricalTrajectory(Trajectory([BezierCurve(pts, 0.0, rng.uniform(1.0, 6.0))]),
                                rng.uniform(0.5, 4.0), [0.0, 0.0])
    rep = check_limits_cylindrical(cyl, LIMITS)
    speed, tilt, thrust = sampled(cyl, cyl.t0, cyl.t1)
    assert rep.speed_max_mps >= speed.max() - ROUND
    assert rep.tilt_max_deg >= tilt.max() - ROUND
    assert rep.thrust_min_mps2 <= thrust.min() + ROUND
    assert rep.thrust_max_mps2 >= thrust.max() - ROUND


# -- tasks -------------------------------------------------------------------------------
def assert_c4_start(result, start, t0):
    traj = result.trajectory
    base = traj.phase_z if isinstance(traj, CylindricalTrajectory) else traj
    # The planner verifies the start on the hodographs' first control points (C4_TOL). The
    # Taylor rows that flat_outputs evaluates add rounding of ~2e-12 of each hodograph's
    # size, which a short segment makes large: 5e-7 m/s^4 of snap on a 49-ms brake
    # (hypothesis: seed 104, BrakeToHover). Allowed: 50 times that relative rounding.
    seg = base.segments[base.segment_index(t0)]
    size = np.array([np.abs(seg.derivative(k).points if k else seg.points).max()
                     for k in range(start.shape[0])])
    np.testing.assert_allclose(base.start_flat_outputs() if base.t0 == t0 else
                               base.flat_outputs(t0), start, atol=C4_TOL)
    assert np.all(np.abs(base.flat_outputs(t0) - start) <= C4_TOL + 1e-10 * size[:, None])
    assert base.is_c4(C4_TOL)


def test_goto_reaches_the_goal_within_limits_and_is_nearly_shortest():
    task = GoTo(state([0.0, 0.0, 2.0]), 1.0, [10.0, 5.0, 3.0])
    r = plan(task, LIMITS)
    assert r.feasible and r.reason == "ok"
    assert_c4_start(r, task.start, 1.0)
    np.testing.assert_allclose(r.trajectory.eval(r.trajectory.t1), [10.0, 5.0, 3.0], atol=1e-9)
    np.testing.assert_allclose(r.trajectory.flat_outputs(r.trajectory.t1)[1:], 0.0, atol=1e-9)
    assert_within_limits(r.trajectory, 1.0, r.trajectory.t1)
    # From rest every bound falls with the duration, so feasibility is monotone in the
    # stretch: slightly below the bracket (3 bisections of growth 1.25) must fail.
    shorter = task.candidate(r.stretch / 1.25 ** (1 / 8) * 0.999, LIMITS)
    assert _verify(task, shorter, LIMITS)[0] is not None


@pytest.mark.parametrize("goal, segments", [([-3.0, 4.0, 2.0], 2), ([8.0, 3.0, 2.5], 1)])
def test_goto_from_motion_is_c4_with_the_current_state(goal, segments):
    # away from the goal: brake, then move (2 segments); towards it: one segment
    start = state([0.0, 0.0, 2.0], [2.0, 1.0, 0.0], [0.5, -0.3, 0.2])
    start[3] = [0.1, 0.0, -0.1]
    start[4] = [0.0, 0.2, 0.0]
    r = plan(GoTo(start, 0.0, goal), LIMITS)
    assert r.feasible, r.reason
    assert len(r.trajectory.segments) == segments
    assert_c4_start(r, start, 0.0)
    np.testing.assert_allclose(r.trajectory.eval(r.trajectory.t1), goal, atol=1e-9)
    assert_within_limits(r.trajectory, 0.0, r.trajectory.t1)


def test_via_points_passes_every_point_with_c4_joins():
    pts = [[5.0, 0.0, 2.0], [5.0, 5.0, 2.0], [0.0, 5.0, 3.0]]
    task = ViaPoints(state([0.0, 0.0, 2.0], [1.0, 0.0, 0.0]), 0.0, pts)
    r = plan(task, LIMITS)
    assert r.feasible
    assert_c4_start(r, task.start, 0.0)
    np.testing.assert_allclose(r.trajectory.eval(r.trajectory.breakpoints[1:]), pts, atol=1e-9)
    assert_within_limits(r.trajectory, 0.0, r.trajectory.t1)


def test_brake_to_hover_stops_without_reversing():
    start = state([1.0, 2.0, 3.0], [4.0, -1.0, 0.5])
    r = plan(BrakeToHover(start, 5.0), LIMITS)
    assert r.feasible
    assert_c4_start(r, start, 5.0)
    traj = r.trajectory
    np.testing.assert_allclose(traj.flat_outputs(traj.t1)[1:], 0.0, atol=1e-9)
    t = np.arange(5.0, traj.t1, SAMPLE_DT)
    v = traj.eval(t, 1)
    assert np.all(v @ start[1] >= -ROUND)  # never moves back against the initial velocity
    assert_within_limits(traj, 5.0, traj.t1, reactive=True)


def test_circular_speed_change_reaches_the_rate_within_omega_limits():
    start = np.zeros((5, 2))
    start[0], start[1] = [0.3, 2.0], [0.5, 0.0]
    task = CircularSpeedChange(start, 0.0, 0.8, 2.0, [1.0, 1.0], 0.2, 1.0, hold_s=3.0)
    r = plan(task, LIMITS)
    assert r.feasible
    assert_c4_start(r, start, 0.0)
    cyl = r.trajectory
    t = np.arange(0.0, cyl.t1, SAMPLE_DT)
    omega = cyl.phase_z.eval(t, 1)[:, 0]
    assert omega.min() >= 0.5 - ROUND and omega.max() <= 0.8 + ROUND
    assert cyl.phase_z.eval(cyl.t1 - 1e-3, 1)[0] == pytest.approx(0.8, abs=1e-9)
    radius = np.linalg.norm(cyl.eval(t)[:, :2] - [1.0, 1.0], axis=1)
    np.testing.assert_allclose(radius, 2.0, atol=1e-12)
    assert_within_limits(cyl, 0.0, cyl.t1)
    with pytest.raises(ValueError, match="omega_to_radps"):
        CircularSpeedChange(start, 0.0, 1.5, 2.0, [1.0, 1.0], 0.2, 1.0)


def test_height_change_between_z_l_and_z_h():
    start = np.zeros((5, 2))
    start[0], start[1] = [0.0, 1.0], [0.6, 0.0]
    task = HeightChange(start, 2.0, 2.5, 1.5, [0.0, 0.0, 0.0], hold_s=2.0)
    assert task.z_from_m == 1.0
    r = plan(task, LIMITS)
    assert r.feasible
    assert_c4_start(r, start, 2.0)
    cyl = r.trajectory
    assert cyl.eval(cyl.t1)[2] == pytest.approx(2.5, abs=1e-9)
    z = cyl.eval(np.arange(2.0, cyl.t1, SAMPLE_DT))[:, 2]
    assert z.min() >= 1.0 - ROUND and z.max() <= 2.5 + ROUND  # no overshoot past z_h
    assert_within_limits(cyl, 2.0, cyl.t1)


def _line(p0, v, t0, t1):
    k = np.arange(10)[:, None] / 9
    return Trajectory([BezierCurve(np.asarray(p0) + k * np.asarray(v) * (t1 - t0), t0, t1)])


def _swerving_other():
    """Flies parallel 3 m beside the desired line, swerving onto it mid-way."""
    k = np.arange(10)[:, None] / 9
    pts = np.array([0.0, 3.0, 2.0]) + k * [20.0, 0.0, 0.0]
    pts[3:7, 1] = 0.0
    return Trajectory([BezierCurve(pts, 0.0, 20.0)])


def test_keep_separation_keeps_the_band_and_rejoins():
    desired = _line([0.0, 0.0, 2.0], [1.0, 0.0, 0.0], 0.0, 20.0)
    other = _swerving_other()
    assert distance_extrema(desired, other, 0.0, 20.0)[0] < 2.0  # desired alone violates
    start = desired.flat_outputs(0.0)
    task = KeepSeparation(start, 0.0, desired, other, 2.0, 5.0, horizon_s=20.0)
    r = plan(task, LIMITS)
    assert r.feasible, r.reason
    assert_c4_start(r, start, 0.0)
    traj = r.trajectory
    t = np.arange(0.0, 20.0, SAMPLE_DT)
    s = np.linalg.norm(traj.eval(t) - other.eval(t), axis=1)
    assert s.min() >= 2.0 and s.max() <= 5.0
    assert 0.0 < r.t_rejoin < 20.0
    after = t[t >= r.t_rejoin]
    np.testing.assert_allclose(traj.eval(after), desired.eval(after), atol=1e-9)
    assert traj.is_c4(C4_TOL)
    assert_within_limits(traj, 0.0, r.t_rejoin)


def test_keep_separation_follows_desired_when_it_is_already_fine():
    desired = _line([0.0, 0.0, 2.0], [1.0, 0.0, 0.0], 0.0, 20.0)
    other = _line([0.0, 3.0, 2.0], [1.0, 0.0, 0.0], 0.0, 20.0)
    start = desired.flat_outputs(4.0)
    r = plan(KeepSeparation(start, 4.0, desired, other, 2.0, 5.0, 10.0), LIMITS)
    assert r.feasible and r.t_rejoin == 4.0 and r.iterations == 1
    np.testing.assert_allclose(r.trajectory.eval(9.0), desired.eval(9.0), atol=1e-12)


def test_keep_separation_reports_an_impossible_band():
    # The other comes head-on along the desired line faster than v_max allows to dodge
    # into a 0.2 m band: every candidate fails, with a reason.
    desired = _line([0.0, 0.0, 2.0], [1.0, 0.0, 0.0], 0.0, 10.0)
    other = _line([10.0, 0.0, 2.0], [-1.0, 0.0, 0.0], 0.0, 10.0)
    start = desired.flat_outputs(0.0)
    task = KeepSeparation(start, 0.0, desired, other, 4.0, 4.2, 10.0)
    r = plan(task, LIMITS)
    # 10 m apart at t0, outside [4, 4.2]: said before any candidate is built...
    assert not r.feasible and r.iterations == 0
    assert "infeasible" in r.reason and "outside" in r.reason and "10.000 m" in r.reason
    # ... and the search, asked anyway, finds none either (every candidate fails, with a
    # reason): the shortcut is sound here.
    found, _, reason, _ = _search(task, LIMITS, 0, 1.25, 32, 3, [0])
    assert found is None and ("separation" in reason or "bound" in reason)


@pytest.mark.parametrize("seed", range(40))
def test_keep_separation_futile_only_when_no_candidate_can_pass(seed):
    """futile() is a sound shortcut: whenever it fires, the full search (direct candidate,
    every family, every stretch) finds no plan; it never fires with an entry time."""
    rng = np.random.default_rng(seed)
    desired = _line([0.0, 0.0, 2.0], [rng.uniform(0.5, 1.5), 0.0, 0.0], 0.0, 20.0)
    other = _line([rng.uniform(-2, 8), rng.uniform(-6, 6), 2.0],
                  [rng.uniform(-1, 1), rng.uniform(-1, 1), 0.0], 0.0, 20.0)
    t0 = rng.uniform(0.0, 5.0)
    start = desired.flat_outputs(t0)
    start[0] += rng.normal(size=3) * [2.0, 2.0, 0.2]  # off desired: a plan in force
    lo, hi = sorted(rng.uniform(1.0, 9.0, 2))
    task = KeepSeparation(start, t0, desired, other, lo, hi, 10.0)
    entry = KeepSeparation(start, t0, desired, other, lo, hi, 10.0, enter_by_s=3.0)
    assert entry.futile() is None
    d = float(np.linalg.norm(start[0] - other.eval(t0)))
    assert (task.futile() is not None) == (not lo - 1e-5 <= d <= hi + 1e-5)
    if task.futile() is None:
        return
    assert plan(task, LIMITS).iterations == 0
    direct = task.direct(LIMITS)
    assert direct is None or _verify(task, direct, LIMITS)[0] is not None
    for family in range(task.families()):
        assert _search(task, LIMITS, family, 1.25, 32, 3, [0])[0] is None


def test_keep_separation_far_off_desired_is_reported_not_raised():
    # The start lies far off the desired trajectory: rejoining takes longer than the horizon
    # at every stretch the search tries, shorter ones included. The task raises Infeasible for
    # each; plan() must report that (seen on the 250 Hz bench: it escaped and killed the unit).
    desired = _line([0.0, 0.0, 2.0], [1.0, 0.0, 0.0], 0.0, 20.0)
    other = _line([0.0, 3.0, 2.0], [1.0, 0.0, 0.0], 0.0, 20.0)
    start = state([400.0, 0.0, 2.0], [0.0, 0.0, 0.0])
    task = KeepSeparation(start, 0.0, desired, other, 2.0, 5.0, horizon_s=1.0)
    assert not plan(task, LIMITS).feasible  # 400 m off the band: futile at once
    # The search itself (what plan() runs when futile() cannot decide) reports it too.
    found, _, reason, _ = _search(task, LIMITS, 0, 1.25, 32, 3, [0])
    assert found is None and "no rejoin with desired within horizon_s" in reason


def _escape_outside_the_band(enter_by_s):
    """A give-way 9 m from the other (band [2, 5] m), still flying away at an escape's speed
    (above the nominal cap): the state an escape leaves behind (relay, seed 1)."""
    desired = _line([0.0, 0.0, 2.0], [1.0, 0.0, 0.0], 0.0, 30.0)
    other = _line([0.0, -3.0, 2.0], [1.0, 0.0, 0.0], 0.0, 30.0)
    start = state([0.0, 6.0, 2.0], [1.0, 3.0, 0.0])
    task = KeepSeparation(start, 0.0, desired, other, 2.0, 5.0, horizon_s=25.0,
                          enter_by_s=enter_by_s, reactive=True)
    return task, plan(task, LIMITS), other


def test_keep_separation_returns_into_the_band_by_its_deadline():
    task, r, other = _escape_outside_the_band(10.0)
    assert r.feasible, r.reason
    assert_c4_start(r, task.start, 0.0)
    traj = r.trajectory
    t = np.arange(0.0, 25.0, SAMPLE_DT)
    s = np.linalg.norm(traj.eval(t) - other.eval(t), axis=1)
    assert s.min() >= 2.0  # s_lo holds throughout, also on the way in
    outside = t[s > 5.0]
    assert outside.size and outside.max() <= 10.0  # in the band by the deadline, and stays
    assert traj.is_c4(C4_TOL)
    assert_within_limits(traj, 0.0, r.t_rejoin, reactive=True)
    np.testing.assert_allclose(traj.eval(t[t >= r.t_rejoin]),
                               task.desired.eval(t[t >= r.t_rejoin]), atol=1e-9)


def test_keep_separation_from_outside_the_band_needs_an_entry_deadline():
    # Without enter_by_s the band binds from t0, where the start is outside it: no candidate
    # can pass (the give-way drifted back for ~16 s in relay); a deadline too short for the
    # way in is reported, not raised.
    assert not _escape_outside_the_band(0.0)[1].feasible
    r = _escape_outside_the_band(1.0)[1]
    assert not r.feasible and "no entry into the band by enter_by_s=1.0" in r.reason


def test_keep_separation_rejects_an_entry_deadline_beyond_the_horizon():
    desired = _line([0.0, 0.0, 2.0], [1.0, 0.0, 0.0], 0.0, 20.0)
    with pytest.raises(ValueError, match="enter_by_s must be in"):
        KeepSeparation(desired.flat_outputs(0.0), 0.0, desired, desired, 2.0, 5.0, 10.0,
                       enter_by_s=11.0)


def test_evade_moves_away_within_the_reactive_cap():
    start = state([0.0, 0.0, 2.0], [1.0, 0.0, 0.0])
    center = np.array([1.0, 0.5, 2.0])
    task = Evade(start, 0.0, center, [1.0, 0.0, 0.0])
    r = plan(task, LIMITS)
    assert r.feasible
    assert_c4_start(r, start, 0.0)
    traj = r.trajectory
    assert_within_limits(traj, 0.0, traj.t1, reactive=True)
    v = task.escape_velocity(LIMITS)
    assert np.linalg.norm(v) > LIMITS.v_max_mps  # uses the reactive margin
    # relative to a threat moving at its velocity, the distance grows after the turn
    t = np.arange(0.0, traj.t1, SAMPLE_DT)
    threat = center + np.outer(t, [1.0, 0.0, 0.0])
    d = np.linalg.norm(traj.eval(t) - threat, axis=1)
    assert d[-1] > d[0] + 3.0
    with pytest.raises(ValueError, match="speed_factor"):
        Evade(start, 0.0, center, [0.0, 0.0, 0.0], speed_factor=2.0).escape_velocity(LIMITS)


def test_infeasible_start_is_reported_not_raised():
    start = state([0.0, 0.0, 2.0], [10.0, 0.0, 0.0])  # already above every speed cap
    r = plan(GoTo(start, 0.0, [5.0, 0.0, 2.0]), LIMITS)
    assert not r.feasible and "speed bound" in r.reason
    # The failed candidate is kept for diagnosis only, never where a plan is expected.
    assert r.trajectory is None and r.last_candidate is not None


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: GoTo(np.full((5, 3), np.nan), 0.0, [0, 0, 0]), "start"),
        (lambda: GoTo(np.zeros((5, 2)), 0.0, [0, 0, 0]), "start"),
        (lambda: GoTo(np.zeros((5, 3)), float("nan"), [0, 0, 0]), "t0"),
        (lambda: GoTo(np.zeros((5, 3)), 0.0, [0, 0]), "goal_m"),
        (lambda: ViaPoints(np.zeros((5, 3)), 0.0, [[0, 0, 0]]), "repeat"),
        (lambda: KeepSeparation(np.zeros((5, 3)), 0.0, _line([0, 0, 0], [1, 0, 0], 0, 1),
                                _line([0, 0, 0], [1, 0, 0], 0, 1), 3.0, 2.0, 5.0), "s_lo_m"),
        (lambda: HeightChange(np.zeros((5, 2)), 0.0, 2.0, -1.0, [0, 0]), "radius_m"),
    ],
)
def test_bad_task_input_raises(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_plan_rejects_bad_arguments():
    task = GoTo(np.zeros((5, 3)), 0.0, [1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="limits"):
        plan(task, {"v_max_mps": 1.0})
    with pytest.raises(ValueError, match="growth"):
        plan(task, LIMITS, growth=1.0)


def test_plan_is_deterministic():
    task = ViaPoints(state([0.0, 0.0, 2.0]), 0.0, [[3.0, 1.0, 2.0], [6.0, -1.0, 2.5]])
    assert plan(task, LIMITS).trajectory.to_dict() == plan(task, LIMITS).trajectory.to_dict()


def test_reactive_cap_is_1_5_v_max():
    assert LIMITS.speed_cap_mps(True) == pytest.approx(1.5 * LIMITS.v_max_mps)
    assert math.isclose(LIMITS.a_horizontal_max_mps2, GRAVITY_MPS2 * math.tan(math.radians(25)))


def _circle_start():
    s = np.zeros((5, 2))
    s[0], s[1] = [0.3, 2.0], [0.5, 0.0]
    return s


#: One feasible example per task class; the contract test fails when a task is added
#: to onboard.planning.planner without an entry here.
EXAMPLES = {
    "GoTo": lambda: GoTo(state([0, 0, 2], [1, 0, 0]), 0.0, [4, 2, 2]),
    "ViaPoints": lambda: ViaPoints(state([0, 0, 2]), 0.0, [[2, 0, 2], [2, 2, 2]]),
    "BrakeToHover": lambda: BrakeToHover(state([0, 0, 2], [2, 0, 0]), 0.0),
    "CircularSpeedChange": lambda: CircularSpeedChange(_circle_start(), 0.0, 0.7, 2.0, [0, 0],
                                                       0.2, 1.0, hold_s=2.0),
    "HeightChange": lambda: HeightChange(_circle_start(), 0.0, 3.0, 2.0, [0, 0], hold_s=2.0),
    "KeepSeparation": lambda: KeepSeparation(
        _line([0, 0, 2], [1, 0, 0], 0, 20).flat_outputs(0.0), 0.0,
        _line([0, 0, 2], [1, 0, 0], 0, 20), _swerving_other(), 2.0, 5.0, 20.0),
    "Evade": lambda: Evade(state([0, 0, 2], [1, 0, 0]), 0.0, [1, 0, 2], [0, 0, 0]),
}


def test_every_task_meets_the_planning_contract():
    import onboard.planning.planner as planning

    tasks = {name for name, obj in vars(planning).items()
             if isinstance(obj, type) and issubclass(obj, planning._Task)
             and obj is not planning._Task}
    assert tasks == set(EXAMPLES), "every task needs an example here"
    for name in sorted(tasks):
        task = EXAMPLES[name]()
        for method in ("start_derivatives", "candidate", "constraint", "direct", "futile"):
            assert callable(getattr(task, method))
        r = plan(task, LIMITS)
        assert r.feasible, (name, r.reason)
        assert_c4_start(r, task.start_derivatives(), task.t0)
        reactive = bool(getattr(task, "reactive", False)) or name == "Evade"
        end = r.trajectory.t1
        assert_within_limits(r.trajectory, task.t0, end, reactive=reactive)
        with pytest.raises(AttributeError):  # frozen
            task.t0 = 1.0


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["GoTo", "BrakeToHover", "Evade"]))
def test_feasible_means_within_limits_for_random_starts(seed, kind):
    """Soundness: whatever the start, a plan reported feasible keeps every limit when
    sampled densely, and starts C4 from the given state."""
    rng = np.random.default_rng(seed)
    start = state(rng.uniform(-5, 5, 3) + [0, 0, 5], rng.normal(size=3) * 1.5,
                  rng.normal(size=3) * 0.5)
    start[3], start[4] = rng.normal(size=3) * 0.3, rng.normal(size=3) * 0.3
    if kind == "GoTo":
        task = GoTo(start, 0.0, start[0] + rng.uniform(-8, 8, 3))
    elif kind == "BrakeToHover":
        task = BrakeToHover(start, 0.0)
    else:
        task = Evade(start, 0.0, start[0] + rng.normal(size=3), rng.normal(size=3))
    r = plan(task, LIMITS)
    if r.feasible:
        assert_c4_start(r, start, 0.0)
        reactive = kind != "GoTo"
        assert_within_limits(r.trajectory, 0.0, r.trajectory.t1, reactive=reactive)
    else:
        assert r.reason.startswith("infeasible") and r.iterations > 0


def test_a_task_without_futile_still_plans():
    """``PlanningTask.futile`` is optional: a task class written against the protocol
    before it (no ``_Task`` base) is searched as before."""

    class Hold:
        def __init__(self, start, t0):
            self.start, self.t0 = start, t0

        def start_derivatives(self):
            return self.start

        def families(self):
            return 1

        def candidate(self, stretch, limits, family=0):
            from onboard.planning.planner import Candidate

            return Candidate(Trajectory.hover(self.start[0], self.t0, self.t0 + stretch),
                             self.t0, False)

        def constraint(self, cand):
            return None

        def direct(self, limits):
            return None

    r = plan(Hold(state([0.0, 0.0, 2.0]), 1.0), LIMITS)
    assert r.feasible and r.iterations >= 1


_coord = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=400, deadline=None)
@given(a=st.lists(_coord, min_size=3, max_size=3),
       d=st.lists(st.sampled_from([0.0, 1e-12, -3e-9, 1e-8, 2e-8, 1e-5, -1e-3, 1.0]),
                  min_size=3, max_size=3),
       scale=st.sampled_from([0.0, 1e-9, 1.0, 1e3]))
def test_timed_trajectory_hold_test_is_numpys_allclose(a, d, scale):
    """The waypoint hold test of timed_trajectory is np.allclose, to the bit of each
    comparison (near the tolerance too), non-finite points included."""
    from onboard.units.planning_unit import _allclose

    b = [x + dx * max(abs(x), 1.0) * scale if math.isfinite(x) else x
         for x, dx in zip(a, d, strict=True)]
    assert _allclose(a, b) == bool(np.allclose(a, b))
    assert _allclose(b, a) == bool(np.allclose(b, a))


def _check_every_level(traj, limits, reactive):
    """check_limits judged in full at every hull level (no shortcut): the reference."""
    import onboard.planning.limits as lim
    from onboard.trajectories.bezier import subdivide_points

    vel, acc = traj.hodograph_pieces(1), traj.hodograph_pieces(2)
    for parts in lim.HULL_PARTS:
        v = subdivide_points(vel, parts).reshape(-1, 3)
        a = subdivide_points(acc, parts).reshape(-1, 3)
        lift = a[:, 2] + GRAVITY_MPS2
        a_h2 = a[:, 0] ** 2 + a[:, 1] ** 2
        rep = lim._judge(math.sqrt(float((v * v).sum(axis=1).max())),
                         lim._tilt_bound(np.sqrt(a_h2), lift), float(lift.min()),
                         math.sqrt(float((a_h2 + lift * lift).max())), limits, reactive)
        if rep.ok:
            return rep, parts
    return rep, parts


def test_check_limits_reports_what_every_level_judged_in_full_reports():
    """check_limits skips the rest of a coarse hull once its speed fails, and formats no
    reason for a coarse hull that fails: its report is still the full judgement's, field
    for field, for rest-to-rest moves passing at once, only on the finer hull, or never
    (speed, tilt and thrust violations alike)."""
    rng = np.random.default_rng(3)
    limits = Limits(v_max_mps=2.0, tilt_max_deg=25.0, thrust_min_mps2=8.0,
                    thrust_max_mps2=11.5)
    seen = set()
    for _ in range(300):
        d = rng.uniform(-1.0, 1.0, 3) * rng.uniform(0.2, 6.0)
        v0, v1 = rng.uniform(-1.0, 1.0, (2, 3)) * rng.uniform(0.0, 1.2)
        traj = Trajectory([rest_segment(np.zeros(3), v0, d, v1, 0.0, rng.uniform(0.8, 8.0))])
        reactive = bool(rng.integers(2))
        got = check_limits(traj, limits, reactive=reactive)
        want, parts = _check_every_level(traj, limits, reactive)
        assert got == want
        seen.add(f"ok on {parts}" if got.ok else got.reason.split(" ")[0])
    assert seen == {"ok on 1", "ok on 8", "speed", "tilt", "thrust"}, seen


def _same_candidate(a, b):
    return (a.planned_until == b.planned_until and a.t_enter == b.t_enter
            and np.array_equal(a.trajectory.breakpoints, b.trajectory.breakpoints)
            and all(np.array_equal(x.points, y.points)
                    for x, y in zip(a.trajectory.segments, b.trajectory.segments, strict=True)))


@pytest.mark.parametrize("make", [
    lambda: _escape_outside_the_band(10.0)[0],  # two families, entry from outside the band
    lambda: KeepSeparation(state([0.0, 7.0, 2.0], [1.5, 2.0, 0.5]), 0.0,  # a swerving band
                           _line([0, 0, 2], [1, 0, 0], 0, 20), _swerving_other(), 2.0, 5.0,
                           20.0, enter_by_s=12.0, reactive=True),
    EXAMPLES["KeepSeparation"],
    EXAMPLES["Evade"],
    lambda: Evade(state([0, 0, 2], [1, 2, 0]), 1.0, [1, 0, 2], [0.5, 0, 0],
                  direction=[0.0, 0.0, 1.0], cruise_s=3.0),
])
def test_a_tasks_candidates_do_not_depend_on_what_was_asked_before(make):
    """Tasks keep what candidates of different stretches share: a candidate is the same,
    to the bit, as the one a fresh task builds, whichever stretches, families and limits
    were asked before it (a memo that ignored the limits or the stretch would fail)."""
    other_limits = Limits(v_max_mps=2.0, tilt_max_deg=20.0, thrust_min_mps2=3.0,
                          thrust_max_mps2=16.0)
    shared = make()
    asks = [(x, fam, lim) for lim in (LIMITS, other_limits, LIMITS)
            for fam in range(shared.families()) for x in (1.0, 0.8, 1.25**3, 1.0)]
    for x, fam, lim in asks:
        try:
            want = make().candidate(x, lim, fam)
        except Infeasible:
            with pytest.raises(Infeasible):
                shared.candidate(x, lim, fam)
            continue
        assert _same_candidate(shared.candidate(x, lim, fam), want), (x, fam)
