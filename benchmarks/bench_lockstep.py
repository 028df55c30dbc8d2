"""Lockstep benchmarks (a script; prints a table). Run: ``python benchmarks/bench_lockstep.py``.

1. Real-time factor of the 60-s ``relay`` (full quadrotor physics, and kinematic).
2. Messages of the event-based give-way against the 10 Hz periodic baseline (same safety).
3. Mean volume ratio ``P_S`` / ball baseline over the prediction horizon (the acceleration
   ellipsoid alone in closed form; the intersection by seeded Monte Carlo).
4. Distribution of the minimum separation over N random encounters (the safety campaign's
   generator, kinematic model), ``--runs`` (default 1000).
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from onboard.config.scenarios import load_scenario
from onboard.units.prediction import (
    MotionLimits,
    StandOnSample,
    acceleration_ellipsoid,
    predict,
    speed_ball,
)
from sim_bridge.lockstep import run


def real_time_factor() -> list[tuple[str, str]]:
    rows = []
    for model in ("quadrotor", "kinematic"):
        t0 = time.perf_counter()
        s = run("relay", 1, vehicle_model=model)
        wall = time.perf_counter() - t0
        rows.append((f"relay 60 s, {model}: real-time factor",
                     f"{s['duration_s'] / wall:.1f}x ({wall:.1f} s wall, "
                     f"min sep {s['min_separation_m']:.2f} m, violations "
                     f"{s['violations_min']}/{s['violations_max']})"))
    return rows


def messages_vs_periodic() -> list[tuple[str, str]]:
    ev = run("relay", 1, vehicle_model="kinematic")
    per = run("relay", 1, vehicle_model="kinematic", baseline="periodic")
    ratio = ev["messages_total"] / per["messages_total"]
    req = ev["messages"]["tx"].get("request", 0) / per["messages"]["tx"].get("request", 1)
    return [("relay messages event / periodic 10 Hz (all datagrams)",
             f"{ev['messages_total']} / {per['messages_total']} = {100 * ratio:.1f} %"),
            ("relay requests event / periodic", f"{100 * req:.1f} %"),
            ("violations s_min, s_max (event | periodic)",
             f"{ev['violations_min']}, {ev['violations_max']} | "
             f"{per['violations_min']}, {per['violations_max']}")]


def volume_ratio(n_mc: int = 200_000) -> list[tuple[str, str]]:
    """Relay stand-on limits, sample at cruise (1.25 m/s), clock-free interval 12 ms."""
    from onboard.units.build import motion_limits, planning_limits

    lim: MotionLimits = motion_limits(planning_limits(load_scenario("relay").standon.limits))
    sample = StandOnSample([0, 0, 2], [1.25, 0, 0], 0.0, 0.012, 0.15, 0.0)
    rng = np.random.default_rng(1)
    taus = np.linspace(0.1, 2.0, 20)
    member, inter = [], []
    for tau in taus:
        t = 0.012 + tau
        ball = speed_ball(sample, lim, t)
        e = acceleration_ellipsoid(sample, lim, t)
        member.append(min(e.volume_m3() / ball.volume_m3(), 1.0))
        # Intersection volume: uniform points in the ball, share inside every member.
        r = math.sqrt(ball.shape[0, 0])
        u = rng.normal(size=(n_mc // 20, 3))
        u *= (rng.uniform(size=(len(u), 1)) ** (1 / 3)) * r / np.linalg.norm(u, axis=1,
                                                                          keepdims=True)
        pts = ball.center + u
        s = predict(sample, lim, t)
        inside = np.ones(len(pts), bool)
        for m in s.ellipsoids:
            d = pts - m.center
            inside &= np.einsum("ij,ij->i", d, np.linalg.solve(m.shape, d.T).T) <= 1.0
        inter.append(inside.mean())
    return [("volume ratio min-volume ellipsoid / ball, tau 0.1-2 s (mean)",
             f"{np.mean(member):.3f} (at 0.5 s: {member[4]:.3f}, 2 s: {member[-1]:.3f})"),
            ("volume ratio P_S (intersection) / ball, tau 0.1-2 s (mean, Monte Carlo)",
             f"{np.mean(inter):.3f} (at 0.5 s: {inter[4]:.3f}, 2 s: {inter[-1]:.3f})")]


def _one(job):
    from tests.test_safety_campaign import _one as one

    return one((*job, None, (), "kinematic"))  # the encounters without faults


def min_separation_distribution(n_runs: int) -> list[tuple[str, str]]:
    from tests.test_safety_campaign import campaign

    jobs = campaign(n_runs, 777)
    t0 = time.perf_counter()
    with multiprocessing.get_context("fork").Pool(2) as pool:
        res = pool.map(_one, jobs, chunksize=8)
    wall = time.perf_counter() - t0
    seps = np.array([r[3] for r in res])
    viol = sum(r[2] > 0 for r in res)
    q = np.quantile(seps, [0.0, 0.01, 0.05, 0.5, 0.95])
    s_min = jobs[0][0].separation.s_min_m
    return [(f"{n_runs} random encounters (kinematic, 10 s, loss 0-50 %, blackouts)",
             f"{wall:.0f} s wall on 2 workers"),
            ("runs with s < s_min", f"{viol} of {n_runs} (95 % upper bound on the rate: "
                                    f"{3.0 / n_runs if viol == 0 else float('nan'):.4f})"),
            ("min separation [m]: min, 1 %, 5 %, median, 95 %",
             ", ".join(f"{x:.2f}" for x in q) + f" (s_min = {s_min})")]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--skip", nargs="*", default=(), choices=("rtf", "msg", "vol", "dist"))
    a = ap.parse_args(argv)
    rows = []
    for key, fn in (("rtf", real_time_factor), ("msg", messages_vs_periodic),
                    ("vol", volume_ratio), ("dist", lambda: min_separation_distribution(a.runs))):
        if key not in a.skip:
            rows += fn()
    width = max(len(r[0]) for r in rows)
    for name, val in rows:
        print(f"{name:<{width}}  {val}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
