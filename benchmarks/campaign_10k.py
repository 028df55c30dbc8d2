"""A 10,000-run campaign and its Clopper-Pearson bound on the rate of s < s_min.

    .venv/bin/python benchmarks/campaign_10k.py [--runs 10000] [--jobs 2]
        [--vehicle-model quadrotor|kinematic] [--scenario relay] [--out DIR]
        [--engine local|ray] [--address HOST:PORT]

The scenario's own ``[campaign]`` ranges (for ``relay``: loss, bursts, extra delay, the
first swerve's time and the steady wind), every run full length, summaries only (no run
folders). The campaign folder (default ``flight_logs/campaign_10k_<scenario>_<model>``) is
resumable: run the same command again after a stop and only the missing indices run, so
the 10,000 runs can be spread over several sittings or machines (docs/campaigns.md). Before
resuming, ``--recheck N`` (default 8) finished runs drawn at random fly again: a folder begun
by code that flies differently is refused (``offboard.campaign.recheck``).

Prints the throughput of this sitting (runs per minute of wall time), the runs with
``s < s_min`` and ``s > s_max``, and the exact one-sided 95 % Clopper-Pearson upper bound on
the rate of ``s < s_min`` (``offboard.campaign.aggregate``: ``1 - 0.05^(1/N)``, about
``3/N``, when none is seen). A failed run fails the benchmark (exit 1): a bound over runs
that did not fly is no evidence.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from offboard.campaign import (
    CampaignConfig,
    aggregate,
    read_results,
    recheck,
    run_campaign,
)
from onboard.config.scenarios import campaign_ranges, load_scenario


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="relay")
    ap.add_argument("--runs", type=int, default=10_000)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--vehicle-model", default="quadrotor", choices=("quadrotor", "kinematic"))
    ap.add_argument("--engine", default="local", choices=("local", "ray"))
    ap.add_argument("--address", default=None)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--recheck", type=int, default=8,
                    help="finished runs to fly again before resuming (0: none)")
    args = ap.parse_args(argv)
    scen = load_scenario(args.scenario)
    ranges = {k: list(v) for k, v in campaign_ranges(scen).items()}
    config = CampaignConfig(args.scenario, scen.seed, ranges,
                            runner_kwargs={"vehicle_model": args.vehicle_model})
    out = args.out or Path("flight_logs") / f"campaign_10k_{args.scenario}_{args.vehicle_model}"
    before = len(read_results(out))
    if before and args.recheck > 0:
        n, differ, rel = found = recheck(config, out, args.recheck, seed=before)
        print(f"recheck: {n - len(differ)} of {n} finished runs flown again identically")
        if differ:
            why = (f"they differ by at most {rel:.1e} (relative): rounding, as the same code "
                   "rounds on another CPU's SIMD paths; docs/campaigns.md says how to resume "
                   "bit for bit" if found.rounding_only else
                   f"they differ by up to {rel:.3g} (relative): this code behaves otherwise")
            print(f"REFUSED: this code flies runs {differ} of {out} differently; {why}. "
                  "Their results are not this code's (start a new folder)", file=sys.stderr)
            return 1
    load0 = os.getloadavg()[0]
    w0 = time.perf_counter()
    records = run_campaign(config, args.runs, out, jobs=args.jobs, engine=args.engine,
                           address=args.address, progress=True)
    wall = time.perf_counter() - w0
    agg = aggregate(records)
    flown = len(read_results(out)) - before
    print(f"{args.scenario} ({scen.duration_s:g} s), {args.vehicle_model}, ranges "
          f"{sorted(ranges)}, {args.jobs} jobs ({args.engine}), {os.cpu_count()} cpus, "
          f"load average {load0:.1f} -> {os.getloadavg()[0]:.1f}")
    print(f"this sitting: {flown} runs in {wall:.0f} s = "
          f"{60.0 * flown / wall if wall > 0 else float('nan'):.2f} runs/min")
    print(f"campaign: {agg.runs} runs ({agg.failed} failed) in {out}")
    print(f"runs with s < s_min: {agg.runs_violating_min}; with s > s_max: "
          f"{agg.runs_violating_max}")
    print(f"95 % Clopper-Pearson upper bound on the rate of s < s_min: "
          f"{agg.failure_rate_upper_95:.3g}")
    if agg.min_separation_m:
        print("min separation [m]: " + ", ".join(f"{k} {v:.3f}"
                                                for k, v in agg.min_separation_m.items()))
    if agg.failed:
        errors = sorted({r["error"] for r in records if r.get("error")})
        for e in errors:
            print(f"FAILED RUNS: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
