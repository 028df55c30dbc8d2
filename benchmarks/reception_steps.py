"""CPU time of the give-way's reception steps (issue 14), against a recorded baseline.

    .venv/bin/python benchmarks/reception_steps.py [--scenarios relay acceptance]
        [--seed 7] [--baseline benchmarks/reception_steps_baseline.json]
        [--write-baseline FILE]

A reception step is a call of ``onboard.units.giveway.giveway_step`` whose inbox holds a
stand-on message (new schedule, maybe a new plan): the steps that made late plans on the
bench. Each scenario is run once cold (imports, numba kernels), then once more in the
lockstep simulator with every reception step timed by ``time.process_time`` (the machine
is shared: CPU time, not wall time). Printed per scenario: number of steps, p50, p99, max
and total [ms], and with ``--baseline`` the ratio baseline / now of the total and p50.
``--write-baseline`` records this run's figures (the committed baseline is of b4d7688).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BASELINE = ROOT / "benchmarks" / "reception_steps_baseline.json"


def _is_reception(inbox) -> bool:
    return any(getattr(i, "msg", None) is not None for i in inbox)


def time_reception_steps(scenario: str, seed: int) -> list[float]:
    """Process-CPU seconds of each reception step of one lockstep run of ``scenario``."""
    from onboard.units import giveway as gw
    from sim_bridge.lockstep import run

    path = str(ROOT / "scenarios" / f"{scenario}.toml")
    run(path, seed=seed)  # cold run: imports and kernels stay out of the figures
    orig, steps = gw.giveway_step, []

    def timed(cfg, st, t, local, inbox):
        if not _is_reception(inbox):
            return orig(cfg, st, t, local, inbox)
        c0 = time.process_time()
        try:
            return orig(cfg, st, t, local, inbox)
        finally:
            steps.append(time.process_time() - c0)

    gw.giveway_step = timed
    try:
        run(path, seed=seed)
    finally:
        gw.giveway_step = orig
    return steps


def summarise(steps: list[float]) -> dict[str, float]:
    a = np.asarray(steps, dtype=float) * 1e3
    if a.size == 0:
        raise SystemExit("no reception step was timed: did the scenario's radio never deliver?")
    return {"steps": int(a.size), "p50_ms": float(np.percentile(a, 50)),
            "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max()),
            "total_ms": float(a.sum())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["relay", "acceptance"])
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--baseline", type=Path, default=DEFAULT_BASELINE,
                    help="JSON written by --write-baseline (ratios are skipped if absent)")
    ap.add_argument("--write-baseline", type=Path, default=None)
    args = ap.parse_args(argv)
    base = json.loads(args.baseline.read_text()) if args.baseline.is_file() else {}
    results = {}
    for name in args.scenarios:
        s = results[name] = summarise(time_reception_steps(name, args.seed))
        line = (f"{name:12s} steps {s['steps']:4d}  p50 {s['p50_ms']:7.2f} ms  "
                f"p99 {s['p99_ms']:7.2f} ms  max {s['max_ms']:7.2f} ms  "
                f"total {s['total_ms']:8.1f} ms")
        b = base.get("scenarios", {}).get(name)
        if b:
            line += (f"  | baseline/now: total {b['total_ms'] / s['total_ms']:.2f}x, "
                     f"p50 {b['p50_ms'] / s['p50_ms']:.2f}x")
        print(line, flush=True)
    if args.write_baseline is not None:
        args.write_baseline.write_text(json.dumps(
            {"seed": args.seed, "note": "process CPU time of reception steps, lockstep",
             "scenarios": results}, indent=2) + "\n")
        print(f"wrote {args.write_baseline}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
