"""Speed ratio against rotorpy 3.0: a 10 s Crazyflie circle in each simulator.

rotorpy is a benchmark-only comparison, never a dependency of giveway: it lives in its own
virtual environment. Set it up once::

    python3.11 -m venv /tmp/rotorpy-venv && /tmp/rotorpy-venv/bin/pip install rotorpy==3.0.0

Run (from the repository root, with the project venv)::

    .venv/bin/python benchmarks/rotorpy_ratio.py [--rotorpy-python /tmp/rotorpy-venv/bin/python]

rotorpy runs ``Environment.run`` (Multirotor with its default aerodynamics, SE3Control,
ThreeDCircularTraj: a horizontal circle of radius 1 m at 0.2 Hz) at 100 Hz and at 1 kHz;
giveway runs its physics at 1 kHz with the flatness controller and the position filter at
250 Hz on a 10 s 3-D loop.
Runs alternate between the two simulators and the best of ``--repeats`` CPU times is kept,
since the machine is shared (process CPU time is less disturbed by other load than wall
time). The output is a table of seconds per 10 simulated seconds, real-time factors and
ratios.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

ROTORPY_SNIPPET = r"""
import json, sys, time
import numpy as np
from rotorpy.controllers.quadrotor_control import SE3Control
from rotorpy.environments import Environment
from rotorpy.trajectories.circular_traj import ThreeDCircularTraj
from rotorpy.vehicles.crazyflie_params import quad_params
from rotorpy.vehicles.multirotor import Multirotor

rate, seconds = int(sys.argv[1]), float(sys.argv[2])
traj = ThreeDCircularTraj(radius=np.array([1.0, 1.0, 0.0]), freq=np.array([0.2, 0.2, 0.0]))
x0 = {'x': traj.update(0.0)['x'], 'v': np.zeros(3), 'q': np.array([0, 0, 0, 1.0]),
      'w': np.zeros(3), 'wind': np.zeros(3), 'rotor_speeds': np.full(4, 1788.53)}
env = Environment(vehicle=Multirotor(quad_params, initial_state=x0),
                  controller=SE3Control(quad_params), trajectory=traj, sim_rate=rate)
c0, w0 = time.process_time(), time.perf_counter()
env.run(t_final=seconds, use_mocap=False, terminate=False, plot=False, animate_bool=False,
        verbose=False)
print(json.dumps({"cpu_s": time.process_time() - c0, "wall_s": time.perf_counter() - w0}))
"""


def time_rotorpy(python: str, rate_hz: int, seconds: float) -> dict[str, float]:
    out = subprocess.run([python, "-c", ROTORPY_SNIPPET, str(rate_hz), str(seconds)],
                         check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def time_giveway(seconds: float) -> dict[str, float]:
    from bench_quadrotor import closed_loop_rtf

    cpu_rtf, wall_rtf = closed_loop_rtf("crazyflie", seconds)
    return {"cpu_s": seconds / cpu_rtf, "wall_s": seconds / wall_rtf}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rotorpy-python", default="/tmp/rotorpy-venv/bin/python")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    if not Path(args.rotorpy_python).exists():
        print(f"no rotorpy interpreter at {args.rotorpy_python}: see the module docstring")
        return 2
    runs: dict[str, list[dict[str, float]]] = {"rotorpy 100 Hz": [], "rotorpy 1 kHz": [],
                                               "giveway 1 kHz + 250 Hz ctrl/filter": []}
    for _ in range(args.repeats):
        runs["rotorpy 100 Hz"].append(time_rotorpy(args.rotorpy_python, 100, args.seconds))
        runs["giveway 1 kHz + 250 Hz ctrl/filter"].append(time_giveway(args.seconds))
        runs["rotorpy 1 kHz"].append(time_rotorpy(args.rotorpy_python, 1000, args.seconds))
    best = {k: {m: min(r[m] for r in v) for m in ("cpu_s", "wall_s")} for k, v in runs.items()}
    ours = best["giveway 1 kHz + 250 Hz ctrl/filter"]["cpu_s"]
    print(f"{args.seconds:g} simulated seconds, best of {args.repeats} (CPU time)")
    print(f"{'simulator':38s} {'cpu s':>8s} {'wall s':>8s} {'RTF':>8s} {'giveway x':>10s}")
    for name, b in best.items():
        print(f"{name:38s} {b['cpu_s']:8.2f} {b['wall_s']:8.2f} "
              f"{args.seconds / b['cpu_s']:8.1f} {b['cpu_s'] / ours:10.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
