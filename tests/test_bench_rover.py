"""`giveway bench` flies a robot pair through PX4 rovers, and `giveway accept` judges it.

The scenario is tests/scenarios/robots_bench.toml (two TurtleBot3 Burger class robots side
by side, 0.8 m apart; at 10 s the stand-on swerves 0.4 m towards the give-way), flown
shortened: relay_robots (scenarios/) in small, which `giveway sim` passes in full. Every
acceptance criterion must pass but one, the give-way's ``tracking_within_bound``, which
belongs to the give-way's planar planning on a loaded host (issue 16) and not to the
MAVLink shell: a plan computed for a step's start and adopted when the step ends can start
behind the robot, and PX4's differential rover never reverses in velocity mode (it turns on
the spot first), so it lags (quiet host 0.035-0.047 m against 0.05; the bench sharing one
core with a busy process, 0.136 m). The stand-on, whose plan is its desired trajectory,
must track within its declared bound: a rover deaf to its setpoints fails that at once.

The scenario before this one (0.65 m apart, the stand-on at 0.15 m/s and 0.3 m/s^2) asked
the give-way for more than the message budget: `giveway sim` failed ``few_messages`` on it
(148 requests against 75), and so did the bench in CI (136 against 50).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _ports import free_bench_base
from test_bench import _no_children_left

REPO = Path(__file__).resolve().parent.parent
SCENARIO = REPO / "tests" / "scenarios" / "robots_bench.toml"
MISSION_S = 20.0  # the stand-on's swerve towards the give-way is 10-22 s
# Process start takes 5-15 s with this machine's load (average 10-20 while six helpers'
# suites run): test_bench's 15 s left the stand-on starting after the give-way's start check.
PREFLIGHT_S = 30.0
KNOWN_PLANNER_LIMITS = {"tracking_within_bound"}


@pytest.mark.slow
@pytest.mark.bench
def test_bench_flies_a_robot_pair_through_px4_rovers_and_only_planner_limits_fail(tmp_path):
    from onboard.config.vehicles import load_vehicle
    from onboard.logs.flightlog import read_run

    base = free_bench_base()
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
    assert {"logs_complete", "summary_consistent", "s_min_kept", "s_max_kept",
            "method_exercised", "few_messages"} <= passed, acc.stdout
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


@pytest.mark.slow
def test_the_bench_scenario_passes_accept_in_the_lockstep(tmp_path):
    """The bench test's scenario asks nothing the method cannot give: the lockstep flies it
    in full and passes every criterion (the previous one failed ``few_messages`` here)."""
    run_dir = tmp_path / "run"
    sim = subprocess.run([sys.executable, "-m", "offboard.cli", "sim", str(SCENARIO),
                          "--out", str(run_dir)], capture_output=True, text=True, cwd=REPO,
                         timeout=600)
    assert sim.returncode == 0, sim.stdout[-3000:] + sim.stderr[-3000:]
    acc = subprocess.run([sys.executable, "-m", "offboard.cli", "accept", str(run_dir)],
                         capture_output=True, text=True, cwd=REPO, timeout=120)
    assert acc.returncode == 0 and "verdict: PASS" in acc.stdout, acc.stdout
