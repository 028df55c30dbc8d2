"""Benchmark: planning wall time per task (issue 2).

    .venv/bin/python benchmarks/bench_planning.py [--cases 200] [--seed 0]

Each case draws a fresh seeded task, so the figures cover the spread of start states:
- reactive avoidance (``Evade``): the give-way at up to v_max in any direction, a threat
  1-4 m away moving at up to v_max (the target is median < 5 ms);
- ``BrakeToHover`` and ``GoTo`` from random moving states;
- proactive ``KeepSeparation`` in the relay scene of ``giveway plan`` with a random swerve.
Prints median / p99 [ms], the mean number of candidates and the share found feasible.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from offboard.plan_cli import relay_scene
from onboard.planning.limits import Limits
from onboard.planning.planner import BrakeToHover, Evade, GoTo, KeepSeparation, plan

LIMITS = Limits(v_max_mps=3.0, tilt_max_deg=25.0, thrust_min_mps2=2.0, thrust_max_mps2=18.0)


def moving_state(rng: np.random.Generator) -> np.ndarray:
    s = np.zeros((5, 3))
    s[0] = rng.uniform(-5.0, 5.0, 3) + [0.0, 0.0, 5.0]
    d = rng.normal(size=3) * [1.0, 1.0, 0.3]
    s[1] = d / np.linalg.norm(d) * rng.uniform(0.0, LIMITS.v_max_mps)
    s[2] = rng.normal(size=3) * 0.5
    return s


def evade_task(rng):
    s = moving_state(rng)
    away = rng.normal(size=3) * [1.0, 1.0, 0.2]
    center = s[0] + away / np.linalg.norm(away) * rng.uniform(1.0, 4.0)
    vel = rng.normal(size=3) * [1.0, 1.0, 0.0]
    vel *= rng.uniform(0.0, LIMITS.v_max_mps) / np.linalg.norm(vel)
    return Evade(s, 0.0, center, vel)


def brake_task(rng):
    return BrakeToHover(moving_state(rng), 0.0)


def goto_task(rng):
    s = moving_state(rng)
    return GoTo(s, 0.0, s[0] + rng.uniform(-10.0, 10.0, 3) * [1.0, 1.0, 0.2])


def keep_task(rng):
    desired, other = relay_scene(20.0, 1.0, 3.0, rng.uniform(1.5, 3.5))
    return KeepSeparation(desired.flat_outputs(0.0), 0.0, desired, other, 2.0, 5.0, 20.0)


def run_cases(make, cases: int, rng: np.random.Generator):
    times, iters, ok = [], [], 0
    for _ in range(cases):
        task = make(rng)
        t = time.perf_counter()
        r = plan(task, LIMITS)
        times.append(time.perf_counter() - t)
        iters.append(r.iterations)
        ok += r.feasible
    a = np.sort(np.asarray(times)) * 1e3
    return (float(np.median(a)), float(a[min(len(a) - 1, int(0.99 * len(a)))]),
            float(np.mean(iters)), ok / cases)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print(f"{'task':36s} {'median ms':>10s} {'p99 ms':>9s} {'cands':>6s} {'feasible':>9s}")
    rows = (("Evade (reactive avoidance)", evade_task, args.cases),
            ("BrakeToHover", brake_task, args.cases),
            ("GoTo", goto_task, args.cases),
            ("KeepSeparation (relay, 20 s)", keep_task, max(10, args.cases // 10)))
    for name, make, cases in rows:
        med, p99, it, share = run_cases(make, cases, np.random.default_rng(args.seed))
        print(f"{name:36s} {med:10.2f} {p99:9.2f} {it:6.1f} {share:9.0%}")


if __name__ == "__main__":
    main()
