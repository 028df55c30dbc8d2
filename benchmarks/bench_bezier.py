"""Benchmark: trajectory evaluation, flat outputs and distance_extrema (issue 2).

    .venv/bin/python benchmarks/bench_bezier.py [--pairs 200] [--seed 0]

Prints median and p99 over cases of the wall time (each case: the best of 3 calls, which
strips preemption by other processes on a shared machine) of
- ``distance_extrema`` between two 5-segment degree-9 C4 trajectories over 10 s at 1e-6 m
  (a fresh random pair per call, so no cache helps), and of dense sampling at *equal
  accuracy*: for each pair the smallest uniform grid (doubling from 1,000 points) whose
  sampled min and max are within 1e-6 m of a 1e-9 m branch-and-bound reference;
- ``Trajectory.eval`` at 1,000 sorted times; ``flat_outputs`` at one time;
- construction of a 5-segment trajectory.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from onboard.trajectories.segments import segment_from_derivatives
from onboard.trajectories.trajectory import Trajectory, distance_extrema

TOL_M = 1e-6
#: Largest sampling grid tried (about 4 s per evaluation pair on this machine); a pair that
#: needs more is reported at this size, which favours sampling.
MAX_GRID = 2**22


def random_trajectory(rng: np.random.Generator, times, offset) -> Trajectory:
    """C4 random trajectory: random position..snap at the breakpoints, degree-9 segments
    between them (the planner's construction), as flown trajectories are."""
    states = rng.normal(size=(len(times), 5, 3)) * [[3.0], [1.5], [1.0], [1.0], [1.0]]
    states[:, 0] += offset
    return Trajectory([segment_from_derivatives(states[i], states[i + 1], times[i], times[i + 1])
                       for i in range(len(times) - 1)])


def stats_us(samples: list[float]) -> tuple[float, float]:
    a = np.sort(np.asarray(samples)) * 1e6
    return float(np.median(a)), float(a[min(len(a) - 1, int(0.99 * len(a)))])


def timed(fn, repeat: int) -> list[float]:
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def sampled_extrema(a: Trajectory, b: Trajectory, n: int) -> tuple[float, float]:
    t = np.linspace(0.0, 10.0, n)
    d = a.eval(t) - b.eval(t)
    s = np.sqrt((d * d).sum(axis=1))
    return float(s.min()), float(s.max())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    pairs = [(random_trajectory(rng, np.linspace(0.0, 10.0, 6), 0.0),
              random_trajectory(rng, [0.0, 1.7, 3.9, 6.1, 8.3, 10.0], [5.0, 0.0, 0.0]))
             for _ in range(args.pairs)]
    for a, b in pairs:  # build the evaluation caches outside the timed region
        a.eval(0.0), b.eval(0.0)

    de, samp, grid = [], [], []
    for a, b in pairs:
        de.append(min(timed(lambda a=a, b=b: distance_extrema(a, b, 0.0, 10.0, TOL_M), 3)))
        # Reference 1000x tighter than the tolerance, so "within 1e-6 m" is decidable.
        ref_min, _, ref_max, _ = distance_extrema(a, b, 0.0, 10.0, TOL_M * 1e-3)
        n = 1000
        while n < MAX_GRID:
            s_min, s_max = sampled_extrema(a, b, n)
            if abs(s_min - ref_min) <= TOL_M and abs(s_max - ref_max) <= TOL_M:
                break
            n *= 2
        grid.append(n)
        samp.append(min(timed(lambda a=a, b=b, n=n: sampled_extrema(a, b, n), 3)))
    # A grid that *guarantees* 1e-6 m needs dt <= 2 tol / L with L >= max |s'| (Lipschitz),
    # L bounded by the hull speeds of both trajectories; its time is extrapolated linearly
    # from the measured cost per grid point.
    certified = [(a.max_norm_bound(1) + b.max_norm_bound(1)) * 10.0 / (2 * TOL_M)
                 for a, b in pairs]
    per_point = np.asarray(samp) / np.asarray(grid)
    cert_ratio = np.asarray(certified) * per_point / np.asarray(de)
    de_med, de_p99 = stats_us(de)
    sa_med, sa_p99 = stats_us(samp)
    ratio = np.asarray(samp) / np.asarray(de)

    a = pairs[0][0]
    t1000 = np.linspace(0.0, 10.0, 1000)
    ev_med, ev_p99 = stats_us(timed(lambda: a.eval(t1000), 2000))
    fo_med, fo_p99 = stats_us(timed(lambda: a.flat_outputs(3.3), 20000))
    segs = a.segments
    co_med, co_p99 = stats_us(timed(lambda: Trajectory(segs), 2000))

    print(f"{'operation':58s} {'median us':>10s} {'p99 us':>10s}")
    print(f"{'distance_extrema, 5+5 deg-9 segments, 10 s, tol 1e-6 m (best of 3)':58s} "
          f"{de_med:10.1f} {de_p99:10.1f}")
    print(f"{'dense sampling at equal accuracy (min of 3 runs)':58s} "
          f"{sa_med:10.1f} {sa_p99:10.1f}")
    print(f"{'  grid points needed (median / max)':58s} {np.median(grid):10.0f} "
          f"{max(grid):10.0f}")
    print(f"{'  speed-up sampling/extrema (median / min over pairs)':58s} "
          f"{np.median(ratio):10.1f} {ratio.min():10.1f}")
    print(f"{'  certified grid (Lipschitz, 1e-6 m) points, median':58s} "
          f"{np.median(certified):10.3g}")
    print(f"{'  speed-up vs certified grid (extrapolated), median':58s} "
          f"{np.median(cert_ratio):10.3g}")
    print(f"{'Trajectory.eval at 1,000 times (5 segments)':58s} {ev_med:10.1f} {ev_p99:10.1f}")
    print(f"{'Trajectory.flat_outputs at one time':58s} {fo_med:10.2f} {fo_p99:10.2f}")
    print(f"{'Trajectory(5 segments) construction':58s} {co_med:10.1f} {co_p99:10.1f}")


if __name__ == "__main__":
    main()
