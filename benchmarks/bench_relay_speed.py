"""Real-time factor of the full-physics 60-s relay with the whole stack, beside rotorpy.

    .venv/bin/python benchmarks/bench_relay_speed.py [--repeats 3] [--scenario relay]
        [--compare-src DIR] [--rotorpy-python /tmp/rotorpy-venv/bin/python]

One ``sim_bridge.lockstep.run`` of the scenario (quadrotor physics at its physics rate,
estimator, controller, radio, channel, both control units; no run folder, as a campaign
without --keep-runs) is timed ``--repeats`` times after a first, cold run (that one includes
the kernels' numba compilation, or loading them from the cache). In the same run, and
alternating with it so that the machine's load hits both alike:

* ``--compare-src DIR``: the same measurement in a subprocess importing giveway from another
  checkout (``git archive COMMIT | tar -x -C DIR``), e.g. the commit before a change, its
  timed run after an untimed one (kernels loaded);
* rotorpy 3.0's own circle example at 100 Hz (benchmarks/rotorpy_ratio.py has the set-up),
  if its interpreter exists.

The machine is shared: figures are process CPU time, best of the repeats (wall time and the
load average are printed too). A run that raises fails the benchmark (exit 1).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

# The other tree's run is timed after one untimed run in the same process, as this tree's
# repeats are: the first call of each kernel loads its machine code from the cache.
_ONE = r"""
import json, sys, time
from sim_bridge.lockstep import run
run(sys.argv[1], 1)
c0, w0 = time.process_time(), time.perf_counter()
s = run(sys.argv[1], 1)
print(json.dumps({"cpu_s": time.process_time() - c0, "wall_s": time.perf_counter() - w0,
                  "duration_s": s["duration_s"], "min_sep": s["min_separation_m"]}))
"""


def time_here(scenario: str) -> dict[str, float]:
    from sim_bridge.lockstep import run

    c0, w0 = time.process_time(), time.perf_counter()
    s = run(scenario, 1)
    return {"cpu_s": time.process_time() - c0, "wall_s": time.perf_counter() - w0,
            "duration_s": s["duration_s"], "min_sep": s["min_separation_m"]}


def time_elsewhere(src: Path, scenario: str) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(src)}
    out = subprocess.run([sys.executable, "-c", _ONE, scenario], capture_output=True,
                         text=True, env=env, cwd=src, check=False)
    if out.returncode != 0:
        raise SystemExit(f"FAILED RUN in {src}: {out.stderr.strip().splitlines()[-1:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    from rotorpy_ratio import time_rotorpy

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="relay")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--compare-src", type=Path, default=None)
    ap.add_argument("--rotorpy-python", default="/tmp/rotorpy-venv/bin/python")
    args = ap.parse_args(argv)
    from onboard.control import jit

    rotorpy = Path(args.rotorpy_python).exists()
    load0 = os.getloadavg()[0]
    try:
        cold = time_here(args.scenario)
        runs: dict[str, list[dict[str, float]]] = {"this tree": []}
        if args.compare_src:
            runs[f"{args.compare_src}"] = []
        if rotorpy:
            runs["rotorpy 100 Hz circle, 10 s"] = []
        for _ in range(args.repeats):
            runs["this tree"].append(time_here(args.scenario))
            if args.compare_src:
                runs[f"{args.compare_src}"].append(time_elsewhere(args.compare_src,
                                                                  args.scenario))
            if rotorpy:
                r = time_rotorpy(args.rotorpy_python, 100, 10.0)
                runs["rotorpy 100 Hz circle, 10 s"].append({**r, "duration_s": 10.0})
    except Exception as exc:  # a failed run has no speed: say so and fail
        print(f"FAILED RUN: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    print(f"{args.scenario}, kernels {'compiled (numba)' if jit.COMPILED else 'interpreted'}, "
          f"best of {args.repeats} (CPU time), load average {load0:.1f} -> "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cpus")
    print(f"cold first run: {cold['cpu_s']:.2f} s CPU, {cold['wall_s']:.2f} s wall "
          f"(includes compiling or loading the kernels)")
    best = {k: min(v, key=lambda r: r["cpu_s"]) for k, v in runs.items()}
    ours = best["this tree"]["duration_s"] / best["this tree"]["cpu_s"]
    print(f"{'what':44s} {'cpu s':>7s} {'wall s':>7s} {'RTF cpu':>8s} {'RTF wall':>9s} "
          f"{'this tree / it':>15s}")
    for name, b in best.items():
        rtf = b["duration_s"] / b["cpu_s"]
        print(f"{name:44s} {b['cpu_s']:7.2f} {b['wall_s']:7.2f} {rtf:8.1f} "
              f"{b['duration_s'] / b['wall_s']:9.1f} {ours / rtf:15.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
