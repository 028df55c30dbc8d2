"""Benchmark: campaign throughput (runs per minute of the 60-s relay) and 1 -> 2 jobs scaling.

    .venv/bin/python benchmarks/bench_campaign.py [--runs 4] [--vehicle-model quadrotor]
                                                  [--jobs 1 2] [--scenario relay]

Runs the same campaign (same seeds and sampled parameters) once per jobs count in a fresh
folder, and prints wall time, runs per minute, the speed-up over one job, and the mean
per-run wall time the workers measured. The machine is shared: note the load average
printed with the table (a speed-up below 2 on 2 cores is expected when others are busy).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from offboard.campaign import CampaignConfig, run_campaign
from onboard.config.scenarios import campaign_ranges, load_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="relay")
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--jobs", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--vehicle-model", default="quadrotor")
    args = ap.parse_args()
    scen = load_scenario(args.scenario)
    # The scenario's own ranges, all of them: a benchmark that leaves out the ranges that fail
    # measures a campaign nobody runs.
    ranges = {k: list(v) for k, v in campaign_ranges(scen).items()}
    config = CampaignConfig(args.scenario, scen.seed, ranges,
                            runner_kwargs={"vehicle_model": args.vehicle_model})
    root = Path(tempfile.mkdtemp(prefix="bench_campaign_"))
    rows = []
    errors: set[str] = set()
    try:
        base = None
        for jobs in args.jobs:
            load0 = os.getloadavg()[0]
            w0 = time.perf_counter()
            records = run_campaign(config, args.runs, root / f"jobs{jobs}", jobs=jobs,
                                   progress=False)
            wall = time.perf_counter() - w0
            failed = sum(1 for r in records if r["error"])
            if failed:
                errors.add(next(r["error"] for r in records if r["error"]))
            per_run = sum(r["wall_s"] for r in records) / len(records)
            base = base or wall
            rows.append((jobs, wall, 60.0 * args.runs / wall, base / wall, per_run, failed,
                         load0))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print(f"{args.scenario} ({scen.duration_s:g} s), vehicle model {args.vehicle_model}, "
          f"{args.runs} runs per jobs count, {os.cpu_count()} cpus, ranges {sorted(ranges)}")
    print(f"{'jobs':>4} {'wall [s]':>9} {'runs/min':>9} {'speed-up':>9} {'s/run':>7} "
          f"{'failed':>6} {'load':>5}")
    for jobs, wall, rpm, speed, per_run, failed, load in rows:
        if failed:  # no rate over runs that failed: a crash is quicker than a flight
            print(f"{jobs:>4} {wall:>9.1f} {'n/a':>9} {'n/a':>9} {'n/a':>7} {failed:>6} "
                  f"{load:>5.1f}")
            continue
        print(f"{jobs:>4} {wall:>9.1f} {rpm:>9.2f} {speed:>9.2f} {per_run:>7.2f} {failed:>6} "
              f"{load:>5.1f}")
    if errors:
        # A rate over runs that failed is not a throughput: say so and exit non-zero.
        for e in sorted(errors):
            print(f"FAILED RUNS: {e}", file=sys.stderr)
        raise SystemExit(1)


if __name__ == "__main__":
    main()
