"""Benchmark: the position filter against filterpy's ``KalmanFilter`` (docs/vehicle.md's
"cheaper than the filterpy object" figure).

    .venv/bin/python benchmarks/bench_filterpy_ratio.py [--steps 5000] [--repeats 3]

Times one 250-Hz step of predict + position update, per step [us], best of ``--repeats``
(the machine is shared): ``PositionFilter.update`` (the whole call: prediction, gating, the
returned estimate) and the bare 9-state filterpy filter doing the same equations
(``predict(F, Q)`` + ``update(z, R, H)``, F and Q built once as the filter caches them).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from filterpy.kalman import KalmanFilter

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from onboard.control.estimation import PositionFilter, process_noise, transition  # noqa: E402

DT_S, ACCEL_NOISE, POS_SIGMA_M = 0.004, 3.0, 0.02  # docs/vehicle.md's tuning at 250 Hz


def _ours(z: np.ndarray) -> None:
    f = PositionFilter(DT_S, accel_noise=ACCEL_NOISE, pos_sigma_m=POS_SIGMA_M)
    for k, zk in enumerate(z):
        f.update(k * DT_S, zk)


def _filterpy(z: np.ndarray) -> None:
    kf = KalmanFilter(dim_x=9, dim_z=3)
    f, q = transition(DT_S), process_noise(DT_S, ACCEL_NOISE)
    h = np.hstack([np.eye(3), np.zeros((3, 6))])
    r = np.eye(3) * POS_SIGMA_M**2
    for zk in z:
        kf.predict(F=f, Q=q)
        kf.update(zk.reshape(3, 1), R=r, H=h)


def _best_us(fn, z: np.ndarray, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(z)
        best = min(best, time.perf_counter() - t0)
    return 1e6 * best / len(z)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    z = np.random.default_rng(0).normal(scale=POS_SIGMA_M, size=(a.steps, 3))
    ours, ref = _best_us(_ours, z, a.repeats), _best_us(_filterpy, z, a.repeats)
    print(f"{a.steps} steps of predict + position update, best of {a.repeats}, per step:")
    print(f"PositionFilter.update (ours, whole call)  {ours:7.1f} us")
    print(f"filterpy KalmanFilter predict + update    {ref:7.1f} us")
    print(f"ours {ref / ours:.1f}x cheaper")
    return 0


if __name__ == "__main__":
    sys.exit(main())
