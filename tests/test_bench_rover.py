"""`giveway bench` flies a robot pair through PX4 rovers, and `giveway accept` passes it.

The scenario is tests/scenarios/robots_bench.toml (two TurtleBot3 Burger class robots side
by side; the stand-on edges towards the give-way and back), flown shortened. Its robots are
the shipped ``turtlebot3_burger`` file with one change, written here: the tracking bound
declared for a TurtleBot3 *behind PX4 rover offboard*. PX4's differential rover turns on
the spot before it drives in a new direction (RD_TRANS_DRV_TRN) and never reverses in
velocity mode, so a plan that sets off perpendicular to the robot's heading at full speed
lags ~0.12 m on the bench (0.108-0.121 m measured, 3 runs, robots_bench and relay_robots;
docs/bench.md), where the lockstep's model, which may reverse, keeps 0.04 m. s_max is 4 m
because the give-way's planner moves 2 m out at the start (so does the lockstep, issue 16's
relay_robots tuning is open), which is not what this test is about.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from test_bench import PREFLIGHT_S, _free_base, _no_children_left

REPO = Path(__file__).resolve().parent.parent
SCENARIO = REPO / "tests" / "scenarios" / "robots_bench.toml"
MISSION_S = 20.0  # the stand-on's edge towards the give-way is 10-18 s
PX4_ROVER_TRACKING_BOUND_M = 0.15


def _scenario(tmp_path: Path) -> Path:
    robot = (REPO / "onboard" / "data" / "vehicles" / "turtlebot3_burger.toml").read_text()
    lines = [("tracking_bound_m = " + repr(PX4_ROVER_TRACKING_BOUND_M))
             if line.startswith("tracking_bound_m") else
             'name = "turtlebot3_burger_px4"' if line.startswith("name =") else line
             for line in robot.splitlines()]
    assert any(line.startswith("tracking_bound_m = 0.15") for line in lines)
    vehicle = tmp_path / "turtlebot3_burger_px4.toml"
    vehicle.write_text("\n".join(lines) + "\n")
    text = SCENARIO.read_text().replace('vehicle = "turtlebot3_burger"',
                                        f'vehicle = "{vehicle}"')
    text = text.replace("s_max_m = 1.3", "s_max_m = 4.0")
    assert text.count(str(vehicle)) == 2 and "s_max_m = 4.0" in text
    path = tmp_path / "robots_bench.toml"
    path.write_text(text)
    return path


@pytest.mark.slow
@pytest.mark.bench
def test_bench_flies_a_robot_pair_through_px4_rovers_and_accept_passes(tmp_path):
    from onboard.logs.flightlog import read_run

    scenario = _scenario(tmp_path)
    base = _free_base()
    run_dir = tmp_path / "run"
    res = subprocess.run(
        [sys.executable, "-m", "offboard.cli", "bench", str(scenario), "--out", str(run_dir),
         "--duration", str(MISSION_S), "--preflight", str(PREFLIGHT_S), "--no-plots",
         "--mavlink-base-port", str(base), "--radio-base-port", str(base + 2)],
        capture_output=True, text=True, cwd=REPO, timeout=PREFLIGHT_S + MISSION_S + 120)
    assert res.stdout.strip().splitlines()[-1] == "verdict: PASS", res.stdout + res.stderr
    acc = subprocess.run([sys.executable, "-m", "offboard.cli", "accept", str(run_dir)],
                         capture_output=True, text=True, cwd=REPO, timeout=120)
    assert acc.returncode == 0 and "verdict: PASS" in acc.stdout, acc.stdout + acc.stderr
    _no_children_left(run_dir, base)

    # The vehicles were PX4 rovers with the rover deploy parameters, facing along the plan.
    for role in ("stand_on", "give_way"):
        log = (run_dir / "bench" / f"vehicle_{role}.log").read_text()
        assert "personality=px4_rover" in log and "vehicle=turtlebot3_burger_px4" in log
        assert "rx_bad_setpoints=0" in log
    run = read_run(run_dir)
    stand_on = run.agents["stand_on"]
    p = [r["p"] for r in stand_on.topics["/state"]]
    assert p[-1][0] - p[0][0] > 0.8  # it drove its plan east (a rover deaf to setpoints: 0)
    for name, log in run.agents.items():
        assert all(r["p"][2] == 0.0 for r in log.topics["/state"]), name  # on the ground
        sp = log.topics["/setpoint"]
        assert sp and all("v_sp_mps" in r and "q_sp" not in r for r in sp), name
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["violations_min"] == 0
