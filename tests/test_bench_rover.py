"""`giveway bench` flies a robot pair through PX4 rovers, and `giveway accept` judges it.

The scenario is tests/scenarios/robots_bench.toml (two TurtleBot3 Burger class robots side
by side; the stand-on edges towards the give-way and back), flown shortened. Every
acceptance criterion must pass but two, which belong to the give-way's planar planning
(issue 16, still being tuned) and not to the MAVLink shell, and which the lockstep shows
too: ``s_max_kept`` (the give-way moves about 2 m out at the start: max separation
1.81 m in `giveway sim`, 2.98 m on the bench, against s_max 1.3 m) and the give-way's
``tracking_within_bound`` (its plans restart up to 0.2 m from the robot and head back the
way it came; PX4's differential rover spot-turns before it drives in a new direction and
never reverses in velocity mode, so it lags 0.11-0.96 m where the lockstep's model, which
reverses, keeps 0.04 m). The stand-on, whose plan is its desired trajectory, must track
within its declared bound: a rover deaf to its setpoints fails that at once.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_bench import _free_base, _no_children_left

REPO = Path(__file__).resolve().parent.parent
SCENARIO = REPO / "tests" / "scenarios" / "robots_bench.toml"
MISSION_S = 20.0  # the stand-on's edge towards the give-way is 10-18 s
# Process start takes 5-15 s with this machine's load (average 10-20 while six helpers'
# suites run): test_bench's 15 s left the stand-on starting after the give-way's start check.
PREFLIGHT_S = 30.0
KNOWN_PLANNER_LIMITS = {"s_max_kept", "tracking_within_bound"}


@pytest.mark.slow
@pytest.mark.bench
def test_bench_flies_a_robot_pair_through_px4_rovers_and_only_planner_limits_fail(tmp_path):
    from onboard.config.vehicles import load_vehicle
    from onboard.logs.flightlog import read_run

    base = _free_base()
    run_dir = tmp_path / "run"
    res = subprocess.run(
        [sys.executable, "-m", "offboard.cli", "bench", str(SCENARIO), "--out", str(run_dir),
         "--duration", str(MISSION_S), "--preflight", str(PREFLIGHT_S), "--no-plots",
         "--mavlink-base-port", str(base), "--radio-base-port", str(base + 2)],
        capture_output=True, text=True, cwd=REPO, timeout=PREFLIGHT_S + MISSION_S + 120)
    acc = subprocess.run([sys.executable, "-m", "offboard.cli", "accept", str(run_dir)],
                         capture_output=True, text=True, cwd=REPO, timeout=120)
    rows = [row.split() for row in acc.stdout.splitlines()]
    passed = {r[0] for r in rows if len(r) > 1 and r[1] == "yes"}
    failed = {r[0] for r in rows if len(r) > 1 and r[1] == "NO"}
    assert passed and failed <= KNOWN_PLANNER_LIMITS, acc.stdout + res.stdout + res.stderr
    assert {"logs_complete", "summary_consistent", "s_min_kept", "method_exercised",
            "few_messages"} <= passed, acc.stdout
    assert acc.returncode == (1 if failed else 0)
    _no_children_left(run_dir, base)

    # The vehicles were PX4 rovers with the rover deploy parameters, facing along the plan.
    for role in ("stand_on", "give_way"):
        log = (run_dir / "bench" / f"vehicle_{role}.log").read_text()
        assert "personality=px4_rover" in log and "vehicle=turtlebot3_burger" in log
        assert "rx_bad_setpoints=0" in log
    run = read_run(run_dir)
    stand_on = run.agents["stand_on"]
    p = np.array([r["p"] for r in stand_on.topics["/state"]])
    assert p[-1][0] - p[0][0] > 0.8  # it drove its plan east (a rover deaf to setpoints: 0)
    # Tracking of the stand-on's plan: /state p (measured) against /setpoint p_ref, step by
    # step, against the robot file's declared bound.
    refs = {r["t"]: r["p_ref"] for r in stand_on.topics["/setpoint"]}
    err = [float(np.hypot(*(np.asarray(r["p"][:2]) - np.asarray(refs[r["t"]][:2]))))
           for r in stand_on.topics["/state"] if r["t"] in refs]
    assert len(err) > 100 and max(err) < load_vehicle("turtlebot3_burger").tracking_bound_m
    for name, log in run.agents.items():
        assert all(r["p"][2] == 0.0 for r in log.topics["/state"]), name  # on the ground
        sp = log.topics["/setpoint"]
        assert sp and all("v_sp_mps" in r and "q_sp" not in r for r in sp), name
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["violations_min"] == 0
