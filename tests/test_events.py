"""Event generator E: sound plan checks, t_k and the verified contingency, MIET."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.trajectories.bezier import BezierCurve
from onboard.trajectories.trajectory import Trajectory
from onboard.units.events import (
    EventConfig,
    EventType,
    check_plan,
    margin_time_bound,
    min_inter_event_time,
    schedule_next,
)
from onboard.units.prediction import MotionLimits, StandOnSample, predict

LIM = MotionLimits(v_max_mps=2.0, a_h_max_mps2=2.0, a_z_min_mps2=-1.5, a_z_max_mps2=1.5)
CFG = EventConfig(s_min_m=1.5, s_max_m=10.0, own_error_m=0.15, v_own_max_mps=3.0)
# Adversary integration step: piecewise-constant acceleration integrated in closed form.
DT_S = 0.01


def _hover(p, t0, t1):
    return Trajectory.hover(np.asarray(p, float), t0, t1, degree=1)


def _escape_planner(speed_mps: float, duration_s: float = 30.0):
    """Test planner: from ``traj(t_sw)``, fly straight away from the threat at ``speed_mps``.

    A linear segment (velocity jump at the switch): unrealistic for a quadrotor, but exactly
    what the check must judge, independent of the planning unit.
    """

    def plan(t_sw, traj, center=None):
        p = np.asarray(traj.eval(t_sw), float)
        c = center if center is not None else plan.center
        u = p - c
        u = u / max(np.linalg.norm(u), 1e-9)
        head = traj.split(t_sw)[0] if traj.t0 < t_sw < traj.t1 else None
        tail = Trajectory([BezierCurve(np.array([p, p + u * speed_mps * duration_s]), t_sw,
                                       t_sw + duration_s)])
        return tail if head is None else head.join(tail)

    plan.center = np.zeros(3)
    return plan


def test_check_plan_flags_close_and_passes_far():
    s = StandOnSample.clock_free([0, 0, 2], [0, 0, 0], 0.0, 0.05)
    assert check_plan(s, LIM, _hover([3.0, 0, 2], 0, 10), 0.1, 5.0, CFG) is not None
    # 20 m away, 2 m/s cap: the set needs > 9 s to come within 1.65 m.
    assert check_plan(s, LIM, _hover([20.0, 0, 2], 0, 10), 0.1, 5.0, CFG) is None


def test_check_plan_is_sound_against_dense_reference():
    s = StandOnSample.clock_free([0, 0, 2], [1.0, 0, 0], 0.0, 0.1)
    traj = _hover([6.0, 0, 2], 0, 10)
    t_flag = check_plan(s, LIM, traj, 0.1, 6.0, CFG)
    ts = np.arange(0.1, 6.0, 0.001)
    d = [predict(s, LIM, t).min_distance(traj.eval(t)) for t in ts]
    first = next(t for t, x in zip(ts, d, strict=True) if x <= CFG.safe_lower_m)
    assert t_flag is not None and t_flag <= first


def _adversary_positions(rng, sample, n, mode):
    """True stand-on positions from the sample state under motions within LIM."""
    p, v = np.array(sample.position_m, float), np.array(sample.velocity_mps, float)
    out = []
    a = np.zeros(3)
    target = rng.normal(size=3)
    for k in range(n):
        if mode == "chase" or k % 25 == 0:
            # Chase: accelerate towards a fixed target direction at the limit.
            d = target if mode != "chase" else rng.normal(size=3) * 0.1 + target
            h = d[:2] / max(np.linalg.norm(d[:2]), 1e-9) * LIM.a_h_max_mps2
            a = np.array([h[0], h[1], LIM.a_z_max_mps2 if d[2] > 0 else LIM.a_z_min_mps2])
            if mode == "random":
                a = a * rng.uniform(0, 1)
        vn = v + a * DT_S
        if np.linalg.norm(vn) > LIM.v_max_mps:
            a = np.zeros(3)
        p = p + v * DT_S + 0.5 * a * DT_S**2
        v = v + a * DT_S
        out.append(p.copy())
    return np.array(out)


@pytest.mark.parametrize("tau_max", [0.02, 0.2])
def test_schedule_contingency_keeps_s_min_against_adversaries(tau_max):
    sample = StandOnSample.clock_free([0, 0, 2], [0.5, 0.0, 0], 0.0, 0.05)
    traj = _hover([5.0, 0.5, 2.5], 0.0, 60.0)
    plan = _escape_planner(1.5 * LIM.v_max_mps)
    plan.center = sample.position_m
    sched = schedule_next(sample, LIM, traj, 0.1, tau_max, -math.inf, CFG,
                          lambda t, tr: plan(t, tr, predict(sample, LIM, t).ellipsoids[0].center))
    assert sched.verified
    assert 0.1 < sched.t_event_s < 0.1 + CFG.horizon_s
    assert sched.t_request_s <= sched.t_event_s - 2 * tau_max - CFG.latency_s + 1e-12
    # The guarantee itself: no stand-on motion within the limits comes within s_min of the
    # give-way's reference plus its error bound (switch to the contingency at t_k).
    flown = sched.contingency
    rng = np.random.default_rng(3)
    ts = np.arange(0.0, 0.05 + CFG.verify_horizon_s, DT_S)
    for mode in ("chase", "random", "bangbang"):
        for _ in range(15):
            # The sample instant is unknown inside [0, 0.05]; the worst case is at 0.
            ps = _adversary_positions(rng, sample, len(ts), mode)
            w = flown.eval(ts + 0.05)
            gaps = np.linalg.norm(ps - w, axis=1)
            assert gaps.min() >= CFG.s_min_m + CFG.own_error_m - 1e-9, (mode, gaps.min())


def test_schedule_fires_now_when_no_contingency_verifies():
    sample = StandOnSample.clock_free([0, 0, 2], [0.0, 0, 0], 0.0, 0.05)
    traj = _hover([1.7, 0, 2], 0.0, 60.0)  # already at the threshold
    sched = schedule_next(sample, LIM, traj, 0.1, 0.05, -math.inf, CFG, lambda t, tr: None)
    assert sched.t_event_s == pytest.approx(0.1)
    assert not sched.verified


def test_request_respects_minimum_inter_event_time():
    sample = StandOnSample.clock_free([0, 0, 2], [0.0, 0, 0], 0.0, 0.05)
    traj = _hover([4.0, 0, 2], 0.0, 60.0)
    plan = _escape_planner(3.0)
    sched = schedule_next(sample, LIM, traj, 0.1, 0.3, 0.05, CFG,
                          lambda t, tr: plan(t, tr, sample.position_m))
    assert sched.t_request_s >= 0.05 + min_inter_event_time(CFG, 0.3) - 1e-12
    assert min_inter_event_time(CFG, 0.01) == CFG.t_min_s
    assert min_inter_event_time(CFG, 0.4) == 0.4


def test_margin_time_bound_closed_form():
    assert margin_time_bound(3.0, 1.0, 2.0) == pytest.approx(1.0)
    assert margin_time_bound(-1.0, 1.0, 2.0) == 0.0
    assert margin_time_bound(1.0, 0.0, 0.0) == math.inf


def test_event_type_names_match_run_folder_doc():
    assert {str(e) for e in EventType} == {"request", "reception", "proactive_change",
                                           "reactive_change", "delay_update", "return",
                                           "desired_change", "desired_change_refused",
                                           "no_verified_contingency",
                                           "tracking_bound_exceeded",
                                           "peer_tracking_bound", "clock_step",
                                           "start_confirmed", "start_contradicted",
                                           "mission_refused", "boxed_in"}


def test_bad_config_rejected():
    with pytest.raises(ValueError, match="s_min_m < s_max_m"):
        EventConfig(s_min_m=5.0, s_max_m=2.0, own_error_m=0.1, v_own_max_mps=3.0)
    with pytest.raises(ValueError, match="v_own_max_mps"):
        EventConfig(s_min_m=1.0, s_max_m=2.0, own_error_m=0.1, v_own_max_mps=0.0)


def test_s_max_breached_by_the_plan_itself_does_not_drive_requests():
    # Fresh data (the set is small) and a plan already 15 m off: the nearest position the
    # set allows is beyond s_max, so no data can help; only s_min/horizon may time requests.
    sample = StandOnSample.clock_free([0, 0, 2], [0.0, 0, 0], 0.0, 0.05)
    plan = _escape_planner(3.0)
    far = schedule_next(sample, LIM, _hover([15.0, 0, 2], 0.0, 60.0), 0.1, 0.01, -math.inf,
                        CFG, lambda t, tr: plan(t, tr, sample.position_m))
    assert far.cause != "s_max"
    assert far.t_request_s > 0.1 + 1.0
    # Just inside the band, the set's far side reaches s_max - e_G - delta within a second:
    # then s_max does move the request earlier.
    near = schedule_next(sample, LIM, _hover([9.0, 0, 2], 0.0, 60.0), 0.1, 0.01, -math.inf,
                         CFG, lambda t, tr: plan(t, tr, sample.position_m))
    assert near.cause == "s_max"
    assert near.t_request_s < 0.1 + 1.0
