"""Issue 12's overtaking encounter (tests/scenarios/overtake.toml): s_min holds on every seed
tried, no verified contingency is ever missing, and no adopted trajectory exceeds its limits.

The limit check is independent of the planner: it reads the ``/trajectory`` records of the
run folder (Bézier control points as logged), forms the hodographs' control points itself
(``n (P_i+1 - P_i) / T`` and ``n (n-1) (P_i+2 - 2 P_i+1 + P_i) / T^2``) and evaluates them
densely over the part of each record that was in force (from its log time to the next
record's); speed, thrust tilt and thrust per mass must stay within the scenario's limits.
"""

from __future__ import annotations

import math
from math import comb
from pathlib import Path

import numpy as np
import pytest
from _pools import worker_pool

from onboard.config.scenarios import load_scenario
from onboard.logs.flightlog import read_run
from sim_bridge.lockstep import run

SCENARIO = Path(__file__).parent / "scenarios" / "overtake.toml"
G_MPS2 = 9.80665
#: Seeds 4 and 14 lost s_min (1.414 m and 0.865 m) before issue 12 was fixed.
KINEMATIC_SEEDS = tuple(range(1, 17))
QUADROTOR_SEEDS = (4, 14)


def _bernstein(points: np.ndarray, u: np.ndarray) -> np.ndarray:
    n = len(points) - 1
    basis = np.array([comb(n, i) * u**i * (1 - u) ** (n - i) for i in range(n + 1)])
    return basis.T @ points


def _worst(run_dir: Path, agent: str, t_end: float) -> dict[str, float]:
    """Largest speed, tilt and thrust extremes of the trajectories ``agent`` flew."""
    recs = read_run(run_dir).agents[agent].records("/trajectory")
    worst = {"speed_mps": 0.0, "tilt_deg": 0.0, "thrust_min_mps2": math.inf,
             "thrust_max_mps2": 0.0}
    for k, rec in enumerate(recs):
        t_a = rec["t"]
        t_b = recs[k + 1]["t"] if k + 1 < len(recs) else t_end
        for seg in rec["segments"]:
            t0, t1 = seg["t0"], seg["t1"]
            lo, hi = max(t0, t_a), min(t1, t_b)
            if hi <= lo:
                continue
            p = np.asarray(seg["points"], dtype=float)[:, :3]
            n, dur = len(p) - 1, t1 - t0
            vel = n * np.diff(p, axis=0) / dur
            acc = n * (n - 1) * np.diff(p, 2, axis=0) / dur**2
            u = (np.linspace(lo, hi, 400) - t0) / dur
            v, a = _bernstein(vel, u), _bernstein(acc, u)
            lift = a + [0.0, 0.0, G_MPS2]
            c = np.linalg.norm(lift, axis=1)
            tilt = np.degrees(np.arctan2(np.linalg.norm(lift[:, :2], axis=1), lift[:, 2]))
            worst["speed_mps"] = max(worst["speed_mps"], float(np.linalg.norm(v, axis=1).max()))
            worst["tilt_deg"] = max(worst["tilt_deg"], float(tilt.max()))
            worst["thrust_min_mps2"] = min(worst["thrust_min_mps2"], float(c.min()))
            worst["thrust_max_mps2"] = max(worst["thrust_max_mps2"], float(c.max()))
    return worst


def limit_violations(run_dir: Path, scen) -> list[tuple[str, str, float, float]]:
    """Every way the trajectories each agent adopted (its ``/trajectory`` records) exceed
    the planning limits of the scenario: ``(agent, quantity, worst, limit)``."""
    from onboard.units.build import REACTIVE_FACTOR, planning_limits

    tol = 1e-6
    out = []
    for agent, spec, factor in (("give_way", scen.giveway, REACTIVE_FACTOR),
                                ("stand_on", scen.standon, 1.0)):
        lim = planning_limits(spec.limits, factor)
        w = _worst(run_dir, agent, scen.duration_s)
        for name, worst, limit, over in (
                ("speed_mps", w["speed_mps"], lim.speed_cap_mps(factor > 1.0), 1),
                ("tilt_deg", w["tilt_deg"], lim.tilt_max_deg, 1),
                ("thrust_min_mps2", w["thrust_min_mps2"], lim.thrust_min_mps2, -1),
                ("thrust_max_mps2", w["thrust_max_mps2"], lim.thrust_max_mps2, 1)):
            if over * (worst - limit) > tol:
                out.append((agent, name, worst, limit))
    return out


def _one(job: tuple[int, str, Path]) -> tuple[int, str, dict, list]:
    seed, model, out_dir = job
    scen = load_scenario(SCENARIO)
    s = run(scen, seed, out_dir, vehicle_model=model)
    return seed, model, s, limit_violations(out_dir, scen)


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """Every seed tried, with its run folder checked for the adopted trajectories' limits."""
    root = tmp_path_factory.mktemp("overtake")
    jobs = [(s, "kinematic", root / f"k{s}") for s in KINEMATIC_SEEDS] + [
        (s, "quadrotor", root / f"q{s}") for s in QUADROTOR_SEEDS]
    with worker_pool() as pool:
        return list(pool.map(_one, jobs, chunksize=1))


@pytest.mark.slow
def test_overtake_keeps_s_min_on_every_seed(flown):
    s_min = load_scenario(SCENARIO).separation.s_min_m
    bad = [(seed, m, s["min_separation_m"]) for seed, m, s, _ in flown
           if s["violations_min"] or s["min_separation_m"] < s_min]
    assert not bad, bad
    assert [s["unverified_contingencies"] for _, _, s, _ in flown] == [0] * len(flown)
    # The encounter is a real one: every run needed a reactive change.
    assert all(s["events"].get("reactive_change", 0) > 0 for _, _, s, _ in flown)


@pytest.mark.slow
def test_no_adopted_trajectory_exceeds_its_limits(flown):
    """Every seed of the encounter, both agents (before issue 12: 62.8 deg tilt against
    25.8 deg at seed 14)."""
    bad = [(seed, m, v) for seed, m, _, v in flown if v]
    assert not bad, bad
