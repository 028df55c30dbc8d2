"""Ground robots in planning and in the lockstep: planar hull checks, and robots that stay on
their ground plane in the logs under both vehicle models."""

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from onboard.config.scenarios import ScenarioError, load_scenario, scenario_from_dict
from onboard.logs.flightlog import read_run
from onboard.planning.limits import Limits, check_limits, check_limits_cylindrical
from onboard.planning.planar import PlanarLimits
from onboard.trajectories.segments import rest_segment
from onboard.trajectories.trajectory import Trajectory
from onboard.units.build import _circle
from sim_bridge.lockstep import run

ROBOT = Limits(0.3, 2.0, 9.3, 10.3, 1.5, planar=PlanarLimits(0.5, 1.0))


def _traj(p0, v0, p1, v1, t1=10.0):
    return Trajectory([rest_segment(np.array(p0, float), np.array(v0, float),
                                    np.array(p1, float), np.array(v1, float), 0.0, t1)])


def test_planar_checks_on_hulls():
    assert check_limits(_traj([0, 0, 0], [0, 0, 0], [1, 0, 0], [0, 0, 0]), ROBOT).ok
    # a reversal through rest on a straight line is flown backwards: allowed
    assert check_limits(_traj([0, 0, 0], [0.1, 0, 0], [0, 0, 0], [-0.1, 0, 0]), ROBOT).ok
    rep = check_limits(_traj([0, 0, 0], [0, 0, 0], [1, 0, 0.2], [0, 0, 0]), ROBOT)
    assert not rep.ok and "ground plane" in rep.reason
    # a curve out of rest is a turn on the spot first: no turn-rate bound through rest
    assert check_limits(_traj([0, 0, 0], [0, 0, 0], [0.5, 0.5, 0], [0.1, 0, 0]), ROBOT).ok
    rep = check_limits(_traj([0, 0, 0], [0.1, 0, 0], [0.3, 0.3, 0], [0, 0.1, 0], 3.0), ROBOT)
    assert not rep.ok and "turn rate" in rep.reason
    gentle = _traj([0, 0, 0], [0.1, 0, 0], [2.0, 1.0, 0], [0, 0.1, 0], 20.0)
    assert check_limits(gentle, ROBOT).ok
    # the same check without planar limits: an aircraft may climb
    air = dataclasses.replace(ROBOT, planar=None)
    assert check_limits(_traj([0, 0, 0], [0, 0, 0], [1, 0, 0.2], [0, 0, 0]), air).ok


def test_circle_turn_rate_is_phi_rate():
    class Circ:
        phase0_deg, speed_mps, z_m = 0.0, 0.15, 0.0

    class Form:
        direction, radius_m, center_m = 1, 0.5, np.zeros(2)

    circle = _circle(Circ, Form, 30.0)  # omega = 0.3 rad/s
    assert check_limits_cylindrical(circle, ROBOT, 0.0, 10.0).ok
    tight = dataclasses.replace(ROBOT, planar=PlanarLimits(0.5, 0.25))
    assert "turn rate" in check_limits_cylindrical(circle, tight, 0.0, 10.0).reason


def test_robot_scenario_fields_are_checked():
    root = Path(__file__).resolve().parent.parent
    d = tomllib.loads((root / "scenarios" / "relay_robots.toml").read_text())
    bad = dict(d, standon=dict(d["standon"], limits=dict(d["standon"]["limits"],
                                                         tilt_max_deg=30.0)))
    with pytest.raises(ScenarioError, match="standon.limits"):
        scenario_from_dict(bad)
    fast = dict(d, giveway=dict(d["giveway"], limits=dict(d["giveway"]["limits"],
                                                          v_max_mps=0.3)))
    with pytest.raises(ScenarioError, match="giveway.limits.v_max_mps"):
        scenario_from_dict(fast)
    wp = [list(r) for r in d["giveway"]["waypoints"]]
    wp[3][3] = 0.5
    with pytest.raises(ScenarioError, match="giveway.waypoints"):
        scenario_from_dict(dict(d, giveway=dict(d["giveway"], waypoints=wp)))


@pytest.mark.slow
@pytest.mark.parametrize("model", ["kinematic", "quadrotor"])
def test_robots_stay_on_the_ground_plane_in_the_logs(model, tmp_path):
    scen = dataclasses.replace(load_scenario("relay_robots"), duration_s=6.0)
    summary = run(scen, out_dir=tmp_path, vehicle_model=model)
    assert summary["violations_min"] == 0
    assert summary["max_tracking_error_m"] < 0.05
    logs = read_run(tmp_path)
    for agent in ("stand_on", "give_way"):
        z = [r["p"][2] for r in logs.agents[agent].records("/state")]
        assert len(z) == summary["steps"] and set(z) == {0.0}
    if model == "quadrotor":
        yaw = [r["yaw_rad"] for r in logs.agents["give_way"].records("/state")]
        assert all(math.isfinite(y) for y in yaw)
