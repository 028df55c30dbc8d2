"""Static obstacles and the flight volume (issue 19): schema, hull checks, escapes, counts."""

from __future__ import annotations

import copy
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from onboard.config.scenarios import ScenarioError, load_scenario, scenario_from_dict
from onboard.planning.airspace import (
    Airspace,
    Box,
    Cylinder,
    airspace_from_record,
    airspace_record,
    airspace_violation,
    free_distance_m,
    obstacle_distance_m,
    violation_counts,
    volume_distance_m,
)
from onboard.planning.limits import Limits, check_limits
from onboard.planning.planner import GoTo, plan
from onboard.trajectories.trajectory import Trajectory
from onboard.units.events import EventConfig, answer_time, schedule_next
from onboard.units.planning_unit import PlanningT
from onboard.units.prediction import MotionLimits, StandOnSample

GOLDENS = Path(__file__).resolve().parent / "goldens" / "summaries"
WALL = Box((-50.0, 2.0, 0.0), (50.0, 2.5, 10.0))  # a wall 2 m north of the origin
SPACE = Airspace((-60.0, -20.0, 0.0), (60.0, 20.0, 10.0), (WALL,), 0.5)
LIMITS = Limits(2.1, 30.0, 5.8, 13.8, 1.5)


def _hover(p, t0=0.0, t1=20.0) -> Trajectory:
    return Trajectory.hover(np.asarray(p, dtype=float), t0, t1)


def _relay_raw() -> dict:
    return copy.deepcopy(dict(load_scenario("relay").raw))


# ------------------------------------------------------------------ schema


def test_shipped_obstacle_scenarios_load_with_their_airspace():
    ro = load_scenario("relay_obstacles").airspace
    assert [type(o) for o in ro.obstacles] == [Cylinder, Box]
    assert ro.volume_max_m[2] == 6.0 and ro.clearance_m == 0.5
    assert len(load_scenario("corridor").airspace.obstacles) == 2


def test_default_volume_is_generous_but_finite_and_holds_every_waypoint():
    scen = load_scenario("relay")
    lo, hi = np.array(scen.airspace.volume_min_m), np.array(scen.airspace.volume_max_m)
    assert np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))
    pts = np.vstack([scen.standon.path.points_m, scen.giveway.path.points_m])
    # 100 m beyond the waypoints: a 10-s escape at 1.5 v_max (~50 m) stays inside.
    assert np.all(pts[:, :2] - lo[:2] >= 100.0 - 1e-9)
    assert np.all(hi - pts >= 100.0 - 1e-9)


@pytest.mark.parametrize("patch, field, words", [
    ({"obstacles": [{"kind": "box", "min_m": [0, 0, 0], "max_m": [1, -1, 1]}]},
     "obstacles.0.max_m", "must exceed min_m"),
    ({"obstacles": [{"kind": "sphere"}]}, "obstacles.0.kind", "must be one of"),
    ({"obstacles": [{"kind": "cylinder", "center_m": [5, 5], "radius_m": 0.0,
                     "z_min_m": 0, "z_max_m": 3}]}, "obstacles.0.radius_m", "must be in"),
    ({"obstacles": [{"kind": "cylinder", "center_m": [0, 0], "radius_m": 0.5,
                     "z_min_m": 0, "z_max_m": 3}]}, "standon.waypoints", "inside obstacles.0"),
    ({"flight_volume": {"min_m": [-5, -5, 0], "max_m": [60, 5, 5]}}, "giveway.waypoints",
     "outside the flight volume"),
    ({"flight_volume": {"clearance_m": 0.1}}, "flight_volume.clearance_m",
     "tracking-error bound"),
    ({"flight_volume": {"bogus": 1}}, "flight_volume.bogus", "unknown field"),
    # The stand-on's first swerve passes (22.5..27.5, 5): a box there is refused up front.
    ({"obstacles": [{"kind": "box", "min_m": [23, 4, 0], "max_m": [27, 6, 5]}]},
     "standon.changes.0", "obstacle 0"),
])
def test_bad_airspace_is_refused_naming_the_field(patch, field, words):
    raw = _relay_raw() | patch
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict(raw)
    assert err.value.field.startswith(field), err.value
    assert words in str(err.value)


def test_formation_refuses_obstacles():
    raw = copy.deepcopy(dict(load_scenario("formation").raw))
    raw["obstacles"] = [{"kind": "box", "min_m": [10, 10, 0], "max_m": [11, 11, 3]}]
    with pytest.raises(ScenarioError, match="only for kind='relay'"):
        scenario_from_dict(raw)


def test_record_round_trip():
    space = load_scenario("relay_obstacles").airspace
    rec = json.loads(json.dumps(airspace_record(space)))
    assert airspace_from_record(rec) == space


# ------------------------------------------------------------------ geometry


def test_point_distances():
    cyl = Cylinder((0.0, 0.0), 1.0, 0.0, 2.0)
    d = obstacle_distance_m(cyl, np.array([[3.0, 0, 1], [0.5, 0, 1], [0, 0, 3.0]]))
    assert d == pytest.approx([2.0, -0.5, 1.0])
    box = Box((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    d = obstacle_distance_m(box, np.array([[2.0, 2.0, 0.5], [0.5, 0.5, 0.9]]))
    assert d == pytest.approx([math.sqrt(2.0), -0.1])
    assert volume_distance_m(SPACE, np.array([[0, 0, 5.0], [0, 0, -1.0]])) == pytest.approx(
        [5.0, -1.0])
    assert violation_counts(SPACE, np.array([[0, 2.2, 1.0], [0, 0, -1.0], [0, 0, 1]])) == (1, 1)


def test_free_distance_ray_casts():
    p = np.array([0.0, 0.0, 1.0])
    assert free_distance_m(SPACE, p, [0, 1, 0]) == pytest.approx(1.5)  # wall 2 m, clearance 0.5
    assert free_distance_m(SPACE, p, [0, 0, -1]) == pytest.approx(0.5)  # the floor
    assert free_distance_m(SPACE, p, [1, 0, 0]) == pytest.approx(59.5)
    cyl = Airspace((-60, -60, 0), (60, 60, 10), (Cylinder((5.0, 0.0), 1.0, 0.0, 5.0),), 0.5)
    assert free_distance_m(cyl, p, [1, 0, 0]) == pytest.approx(3.5)
    assert free_distance_m(cyl, np.array([0, 0, 7.0]), [1, 0, 0]) == pytest.approx(59.5)


def test_hull_check_is_sound_on_random_curves():
    """Whatever the hull check passes keeps the clearance at every sampled point; a curve
    whose samples come nearer is always reported (it may report a few that do not)."""
    rng = np.random.default_rng(19)
    space = Airspace((-10, -10, 0), (10, 10, 6), (Box((-1, -1, 0), (1, 1, 3)),
                                                 Cylinder((4.0, 4.0), 1.0, 0.0, 4.0)), 0.5)
    u = np.linspace(0.0, 1.0, 201)
    from onboard.trajectories.bezier import bernstein_basis

    basis = bernstein_basis(9, u)
    passed = reported = 0
    for _ in range(400):
        pts = rng.uniform([-8, -8, 0.6], [8, 8, 5.4]) + rng.normal(0, 1.5, (1, 10, 3))
        curve = basis @ pts[0]
        near = min(min(obstacle_distance_m(o, curve).min() for o in space.obstacles),
                   volume_distance_m(space, curve).min())
        why = airspace_violation(space, pts)
        if why is None:
            passed += 1
            assert near >= space.clearance_m - 1e-9
        elif near < space.clearance_m:
            reported += 1
    assert passed > 50 and reported > 50  # both outcomes exercised


def test_check_limits_reports_the_obstacle_and_plan_says_infeasible():
    lim = Limits(2.1, 30.0, 5.8, 13.8, 1.5, airspace=SPACE)
    start = _hover([0.0, 0.0, 1.0]).flat_outputs(0.0)
    # Through the wall: infeasible for every stretch, with the airspace as the reason.
    res = plan(GoTo(start, 0.0, [0.0, 5.0, 1.0]), lim)
    assert not res.feasible and "obstacle 0" in res.reason
    assert plan(GoTo(start, 0.0, [0.0, 5.0, 1.0]), LIMITS).feasible  # the wall is the cause
    ok = plan(GoTo(start, 0.0, [5.0, -3.0, 2.0]), lim)
    assert ok.feasible and check_limits(ok.trajectory, lim).ok


# ------------------------------------------------------------------ escapes


def test_escape_blocked_by_a_wall_goes_along_it():
    """The stand-on comes from the south; away from it is the wall 1.5 m north."""
    traj = _hover([0.0, 0.0, 2.0])
    threat, v = np.array([0.0, -4.0, 2.0]), np.zeros(3)
    open_escape = PlanningT(LIMITS).evade(1.0, traj, threat, v)
    assert open_escape is not None
    path = open_escape.eval(np.linspace(1.0, open_escape.t1, 400))
    assert violation_counts(SPACE, path)[0] > 0  # without the airspace: into the wall
    planner = PlanningT(dataclasses_replace(LIMITS, airspace=SPACE))
    escapes = list(planner.escapes(1.0, traj, threat, v))
    assert escapes, "no escape along the wall"
    for esc in escapes:
        pts = esc.eval(np.linspace(1.0, esc.t1, 400))
        assert min(obstacle_distance_m(WALL, pts).min(),
                   volume_distance_m(SPACE, pts).min()) >= SPACE.clearance_m - 1e-9
    # First the short way north (up to the clearance), then along the wall, east or west.
    moved = [esc.eval(esc.t1) - traj.eval(1.0) for esc in escapes]
    assert moved[0][1] > 0.0 and abs(moved[0][0]) < 1e-6
    assert any(abs(d[0]) > 5.0 and abs(d[0]) > 2.0 * abs(d[1]) for d in moved)
    assert planner.escape_room(1.0, traj, threat) < 1.0
    assert PlanningT(LIMITS).escape_room(1.0, traj, threat) == 1.0


def dataclasses_replace(obj, **kw):
    import dataclasses

    return dataclasses.replace(obj, **kw)


def _closing_encounter():
    """The stand-on 15 m away flying at a give-way hovering at the origin."""
    cfg = EventConfig(s_min_m=1.5, s_max_m=30.0, own_error_m=0.2, v_own_max_mps=3.15)
    lim = MotionLimits(2.1, 1.0, -1.0, 1.0)
    sample = StandOnSample(np.array([15.0, 0.0, 2.0]), np.array([-2.0, 0.0, 0.0]), 0.0, 0.0,
                           0.2, 0.0)
    return cfg, lim, sample, _hover([0.0, 0.0, 2.0], 0.0, 60.0)


def _counted(verifies_until_s: float):
    """A contingency planner whose escape verifies when it leaves by ``verifies_until_s``
    (it is far away) and not later (it stays where the set arrives), counting its calls."""
    calls = []

    def plan(t, tr):
        calls.append(t)
        if t <= verifies_until_s:
            return _hover([-80.0, 0.0, 2.0], t, t + 30.0)
        return _hover([0.0, 0.0, 2.0], t, t + 30.0)

    return plan, calls


def test_cornered_request_leads_by_the_closed_share():
    """No escape at all (boxed in): the request leads by two answer bounds, not one."""
    cfg, lim, sample, traj = _closing_encounter()
    tau = 0.3
    far, _ = _counted(math.inf)  # a contingency the set cannot reach: t_k is the crossing

    open_ = schedule_next(sample, lim, traj, 0.1, tau, -math.inf, cfg, far)
    cornered = schedule_next(sample, lim, traj, 0.1, tau, -math.inf, cfg, far,
                             lambda t, tr: 0.25)
    assert open_.verified and cornered.verified and open_.t_event_s > 1.0
    assert cornered.t_event_s == open_.t_event_s and cornered.escape_room == 0.25
    assert open_.t_request_s - cornered.t_request_s == pytest.approx(
        0.75 * answer_time(cfg, tau))
    # No verified escape and the airspace closed directions: boxed in (the event's cause).
    boxed = schedule_next(sample, lim, traj, 0.1, tau, -math.inf, cfg, lambda t, tr: None,
                          lambda t, tr: 0.0)
    none = schedule_next(sample, lim, traj, 0.1, tau, -math.inf, cfg, lambda t, tr: None)
    assert boxed.boxed_in and not none.boxed_in and not cornered.boxed_in


def test_a_cornered_give_way_without_any_escape_flies_its_plan_until_it_is_due():
    """Nothing verifies, not even leaving now, and the airspace closed directions: t_k is
    the plan's own crossing (what a verified escape would give), found in two switch times;
    in open space the unverified escape stays due at once, as before."""
    cfg, lim, sample, traj = _closing_encounter()
    crossing = schedule_next(sample, lim, traj, 0.1, 0.3, -math.inf, cfg,
                             _counted(math.inf)[0]).t_event_s
    never, calls = _counted(-math.inf)
    boxed = schedule_next(sample, lim, traj, 0.1, 0.3, -math.inf, cfg, never,
                          lambda t, tr: 0.25)
    assert boxed.boxed_in and not boxed.verified and boxed.contingency is not None
    assert boxed.t_event_s == crossing > 1.0
    assert sorted(set(calls)) == [0.1, crossing]
    never, calls = _counted(-math.inf)
    open_ = schedule_next(sample, lim, traj, 0.1, 0.3, -math.inf, cfg, never)
    assert not open_.verified and open_.t_event_s == 0.1 and len(calls) > 2


@pytest.mark.parametrize("until_s", [0.1, 0.35, 0.6, 0.97])
def test_a_cornered_give_way_finds_the_latest_verified_switch_by_bisection(until_s):
    cfg, lim, sample, traj = _closing_encounter()
    plan, calls = _counted(until_s)
    sched = schedule_next(sample, lim, traj, 0.1, 0.3, -math.inf, cfg, plan,
                          lambda t, tr: 0.5)
    assert sched.verified and until_s - cfg.backoff_s <= sched.t_event_s <= until_s
    crossing = schedule_next(sample, lim, traj, 0.1, 0.3, -math.inf, cfg,
                             _counted(math.inf)[0]).t_event_s
    # The crossing, now, and halvings of the span between them to backoff_s.
    assert len(set(calls)) <= 2 + math.ceil(math.log2((crossing - 0.1) / cfg.backoff_s))
    linear, _ = _counted(until_s)
    open_ = schedule_next(sample, lim, traj, 0.1, 0.3, -math.inf, cfg, linear)
    assert until_s - cfg.backoff_s <= open_.t_event_s <= until_s  # the same switch, linearly


LIM_S = {"v_max_mps": 2.1, "a_h_max_mps2": 2.0, "a_z_min_mps2": -1.5, "a_z_max_mps2": 1.5,
         "tilt_max_deg": 30.0}
LIM_G = {"v_max_mps": 3.15, "a_h_max_mps2": 6.0, "a_z_min_mps2": -4.0, "a_z_max_mps2": 4.0,
         "tilt_max_deg": 30.0}
#: A give-way hovering at the closed end of a 2-m dead-end corridor (0.5 m clearance each
#: side, floor and ceiling 1 m away), the stand-on flying in towards it.
BOXED = {"name": "boxed", "kind": "relay", "duration_s": 3.0, "seed": 1,
         "separation": {"s_min_m": 1.5, "s_max_m": 30.0},
         "standon": {"limits": LIM_S, "waypoints": [[0, 7, 0, 2], [1, 7, 0, 2],
                                                    [6, 3.5, 0, 2], [8, 3.5, 0, 2]]},
         "giveway": {"limits": LIM_G, "waypoints": [[0, 0, 0, 2], [8, 0, 0, 2]]},
         "flight_volume": {"min_m": [-1.0, -1.0, 1.0], "max_m": [30.0, 1.0, 3.0]},
         "obstacles": [{"kind": "box", "min_m": [20, -1, 1], "max_m": [21, 1, 3]}]}


@pytest.mark.slow  # a few seconds of lockstep
def test_boxed_in_give_way_says_so_and_stays_inside(tmp_path):
    from offboard.analysis.metrics import analyze
    from sim_bridge.lockstep import run

    out = tmp_path / "run"
    summary = run(scenario_from_dict(BOXED), out_dir=out, vehicle_model="kinematic")
    assert summary["events"].get("boxed_in", 0) >= 1
    assert summary["obstacle_violations"] == 0 and summary["volume_violations"] == 0
    events = [json.loads(json.dumps(r)) for r in _events(out)]
    boxed = [e for e in events if e["type"] == "boxed_in"]
    assert boxed and boxed[0]["details"]["escape_room"] < 1.0
    m = analyze(out)
    assert m.summary_consistent and m.airspace["obstacle_violations"] == 0
    assert m.airspace["min_volume_distance_m"] > 0.0


def _events(run_dir: Path) -> list[dict]:
    from onboard.logs.flightlog import read_run

    log = next(lg for lg in read_run(run_dir).agents.values() if lg.has("/prediction"))
    return log.topics["/events"]


@pytest.mark.parametrize("name", ["relay_obstacles", "corridor"])
def test_obstacle_scenarios_keep_clear_and_s_min(name):
    """The goldens (pinned to the lockstep by tests/test_golden_summaries.py) of the
    scenarios with obstacles: no flown position in an obstacle or out of the volume, and
    no step below s_min, for both vehicle models."""
    for model in ("kinematic", "quadrotor"):
        g = json.loads((GOLDENS / f"{name}__{model}.json").read_text())
        assert g["obstacle_violations"] == 0 and g["volume_violations"] == 0, model
        assert g["violations_min"] == 0, model


def test_band_projection_goes_along_the_wall_where_the_radial_one_is_blocked():
    """corridor at 16 s: the stand-on's swerve leaves no room beside the give-way (the
    radial band projection lies in the north wall and above the ceiling); the projection
    turns ahead of or behind the stand-on instead, clear of the airspace, and a
    KeepSeparation plan follows it (before: no shadow and no plan, so the give-way waited
    for its t_k and escaped)."""
    from onboard.config.channels import load_channel
    from onboard.planning.airspace import points_clear
    from onboard.planning.planner import shadow_distance_m
    from onboard.units.build import build_units
    from onboard.units.giveway import standon_margin_m
    from onboard.units.planning_unit import SHADOW_MARGIN

    scen = load_scenario("corridor")
    units = build_units(scen, "event", load_channel(scen.channel.file), (0.2, 0.2))
    cfg = units["give_way"].cfg
    w_s = units["stand_on"].cfg.changes[0][1]
    e = standon_margin_m(cfg, 0.0)
    lo, hi = cfg.events.s_min_m + e, cfg.events.s_max_m - e
    t, h = 16.0, 25.0
    space = cfg.planner.limits.airspace
    times = np.linspace(t, t + h, 200)
    rel = cfg.desired.eval(times) - w_s.eval(times)
    dist = np.linalg.norm(rel, axis=1)
    radial = w_s.eval(times) + rel * (shadow_distance_m(dist, lo, hi, SHADOW_MARGIN)
                                      / dist)[:, None]
    assert not points_clear(space, radial).all()  # the radial projection is not clear
    shadow = cfg.planner.band_shadow(t, cfg.desired, w_s, lo, hi, h, cfg.desired.eval(t))
    assert shadow is not None and check_limits(shadow, cfg.planner.limits).ok
    assert points_clear(space, shadow.eval(times)).all()
    d = np.linalg.norm(shadow.eval(times) - w_s.eval(times), axis=1)
    assert d.min() >= lo and d.max() <= hi
    plan_ = cfg.planner.keep_separation(t, cfg.desired, cfg.desired, w_s, lo, hi, h)
    assert plan_ is not None
    assert check_limits(plan_, cfg.planner.limits, t, t + h).ok


#: Runs of each obstacle scenario's [campaign] ranges (kinematic, 25 Hz, 20 s: the swerve
#: at 12-16 s and what follows); GIVEWAY_OBSTACLE_CAMPAIGN_RUNS overrides.
OBSTACLE_CAMPAIGN_RUNS = int(os.environ.get("GIVEWAY_OBSTACLE_CAMPAIGN_RUNS", "1"))


@pytest.mark.slow  # minutes of lockstep
@pytest.mark.parametrize("name", ["relay_obstacles", "corridor"])
def test_obstacle_campaigns_keep_zero_obstacle_and_volume_violations(name):
    from offboard.campaign import CampaignConfig, execute, plan_runs

    scen = load_scenario(name)
    assert scen.campaign, f"{name} has no [campaign] ranges"
    cfg = CampaignConfig(name, 19, {k: list(v) for k, v in scen.campaign.items()},
                         fixed={"duration_s": 20.0, "control_hz": 25},
                         runner_kwargs={"vehicle_model": "kinematic"})
    for spec in plan_runs(cfg, OBSTACLE_CAMPAIGN_RUNS):
        rec = execute(cfg, spec)
        assert rec["error"] is None, rec["error"]
        s = rec["summary"]
        assert s["obstacle_violations"] == 0 and s["volume_violations"] == 0, spec.overrides
        assert s["violations_min"] == 0, spec.overrides


#: The stand-on flies north at a give-way hovering 1.5 m south of a long wall (1 m of room
#: with the clearance) under a 3-m ceiling, and stops 1.2 m from it: straight away is the
#: wall, the escapes go along it (east, west) or nowhere.
WALL_ENCOUNTER = {
    "name": "wall_escape", "kind": "relay", "duration_s": 18.0, "seed": 1,
    "separation": {"s_min_m": 1.5, "s_max_m": 30.0},
    "standon": {"limits": LIM_S, "waypoints": [[0, 0, -10, 2], [1, 0, -10, 2], [5, 0, -8, 2],
                                               [9, 0, -5, 2], [13, 0, -2.5, 2],
                                               [16, 0, -1.2, 2], [18, 0, -1.2, 2]]},
    "giveway": {"limits": LIM_G, "waypoints": [[0, 0, 0, 2], [18, 0, 0, 2]]},
    "flight_volume": {"min_m": [-30.0, -20.0, 0.0], "max_m": [30.0, 5.0, 3.0]},
    "obstacles": [{"kind": "box", "min_m": [-25, 1.5, 0], "max_m": [25, 2.0, 3]}]}


@pytest.mark.slow  # ~70 s of lockstep
def test_a_wall_beside_the_give_way_limits_its_escape_and_it_stays_clear():
    from sim_bridge.lockstep import run

    s = run(scenario_from_dict(WALL_ENCOUNTER), vehicle_model="kinematic")
    assert s["obstacle_violations"] == 0 and s["volume_violations"] == 0
    assert s["violations_min"] == 0 and s["min_separation_m"] >= 1.5
    assert s["events"].get("boxed_in", 0) >= 1  # the wall closed the way away


def test_a_schedules_escape_room_is_each_plans_own():
    """The contingency planner of one schedule keeps the room it found per switch time
    and plan: asked again, or for another plan at the same time, it answers as a fresh
    one does (a room kept per time alone would give the wall's plan the open one's)."""
    from types import SimpleNamespace

    from onboard.units.giveway import _contingency_planner

    planner = PlanningT(dataclasses_replace(LIMITS, airspace=SPACE))
    cfg = SimpleNamespace(standon_limits=MotionLimits(2.1, 1.0, -1.0, 1.0), planner=planner)
    sample = StandOnSample(np.array([0.0, -4.0, 2.0]), np.zeros(3), 0.0, 0.0, 0.2, 0.0)
    walled, open_ = _hover([0.0, 0.0, 2.0]), _hover([0.0, -10.0, 2.0])
    _, room = _contingency_planner(cfg, sample)
    asks = [(1.0, walled), (1.0, open_), (1.0, walled), (2.0, open_), (1.0, open_)]
    got = [room(t, tr) for t, tr in asks]
    assert got == [_contingency_planner(cfg, sample)[1](t, tr) for t, tr in asks]
    assert got[0] < got[1]
