"""Fault campaign (issue 12): the safety campaign's random encounters, each with one
sampled fault of every kind in turn, and the s_min losses per kind with their exact 95 %
Clopper-Pearson upper bound. A script; prints a table::

    .venv/bin/python benchmarks/bench_fault_campaign.py --runs 1000 --quadrotor-runs 40 \\
        --out flight_logs/fault_campaign [--jobs 1] [--disable-monitor NAME]

Run ``i`` is the encounter ``i`` of ``tests/test_safety_campaign.campaign`` (kinematic
model, 10 s at 25 Hz) with the fault ``tests/test_safety_campaign.fault_of(i)``; the
quadrotor runs are the first ``--quadrotor-runs`` of them again on the full physics.
Results are appended to ``OUT/results.jsonl`` as runs end (a rerun resumes), the table
goes to ``OUT/aggregate.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from offboard.campaign import clopper_pearson_upper, fault_kind_table  # noqa: E402


def _one(job: tuple) -> dict:
    from onboard.config.faults import parse_faults
    from sim_bridge.lockstep import run

    index, model, scen, seed, spec, off = job
    t0 = time.perf_counter()
    try:
        s = run(scen, seed, vehicle_model=model, faults=parse_faults([spec]),
                disable_monitors=off)
        summary = {k: s[k] for k in ("min_separation_m", "violations_min", "violations_max",
                                     "unverified_contingencies", "max_tracking_error_m",
                                     "min_altitude_m", "events")}
        # A mission the start gate refused flew nothing (a safe outcome, counted apart).
        summary["mission_refused"] = s.get("mission_refused")
        error = None
    except Exception as exc:  # noqa: BLE001 - counted, the campaign goes on
        summary, error = None, f"{type(exc).__name__}: {exc}"
    return {"index": index, "model": model, "seed": seed, "faults": [spec],
            "summary": summary, "error": error, "wall_s": time.perf_counter() - t0}


def _encounters(out: Path, n: int) -> list:
    """The first ``n`` encounters of the safety campaign, cached in ``OUT/encounters.pkl``
    (drawing them costs ~0.2 s each: the loader checks every swerve), so a resumed
    campaign does not draw them again."""
    import pickle

    from test_safety_campaign import MASTER_SEED, campaign

    cache = out / "encounters.pkl"
    if cache.exists():
        cached = pickle.loads(cache.read_bytes())
        if len(cached) >= n:
            return cached[:n]
    encounters = campaign(n, MASTER_SEED)
    cache.write_bytes(pickle.dumps(encounters))
    return encounters


def main() -> int:
    from test_safety_campaign import fault_of

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=1000, help="kinematic runs")
    ap.add_argument("--quadrotor-runs", type=int, default=40, help="full-physics runs")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("flight_logs/fault_campaign"))
    ap.add_argument("--disable-monitor", action="append", default=[], metavar="NAME")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "results.jsonl"
    done = set()
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                r = json.loads(line)
            except ValueError:
                continue
            if r.get("error") is None:
                done.add((r["index"], r["model"]))
    off = tuple(sorted(set(args.disable_monitor)))
    encounters = _encounters(args.out, max(args.runs, args.quadrotor_runs))
    jobs = [(i, m, *encounters[i], fault_of(i), off)
            for m, n in (("kinematic", args.runs), ("quadrotor", args.quadrotor_runs))
            for i in range(n) if (i, m) not in done]
    wall0 = time.perf_counter()
    with open(path, "a", encoding="utf-8") as f:
        if args.jobs == 1:
            results = map(_one, jobs)
        else:
            pool = ProcessPoolExecutor(args.jobs)
            results = pool.map(_one, jobs, chunksize=8)
        for k, rec in enumerate(results, 1):
            f.write(json.dumps(rec) + "\n")
            f.flush()
            if k % 50 == 0:
                print(f"{k}/{len(jobs)} runs, {time.perf_counter() - wall0:.0f} s",
                      file=sys.stderr, flush=True)
    records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    lines = [f"# Fault campaign ({', '.join(off) or 'all monitors on'})", "",
             "Runs, losses and bounds count the missions that flew; `refused`: missions the "
             "start gate refused before take-off (no verified contingency at t = 0).", "",
             "| model | fault kind | runs | runs with s < s_min | 95 % upper bound (CP) "
             "| min separation [m] | unverified contingencies | refused |",
             "|---|---|---|---|---|---|---|---|"]
    for model in ("kinematic", "quadrotor"):
        every = [r for r in records if r["model"] == model]
        refused = [r for r in every if r["error"] is None
                   and r["summary"].get("mission_refused") is not None]
        recs = [r for r in every if r not in refused]
        ok = [r for r in recs if r["error"] is None]
        for kind, row in fault_kind_table(recs).items():
            mine = [r for r in ok if r["faults"][0].startswith(kind + ":")]
            n_ref = sum(r["faults"][0].startswith(kind + ":") for r in refused)
            lines.append(f"| {model} | {kind} | {row['runs']} | {row['runs_violating_min']} | "
                         f"{row['failure_rate_upper_95']:.4f} | "
                         f"{min(r['summary']['min_separation_m'] for r in mine):.3f} | "
                         f"{sum(r['summary']['unverified_contingencies'] for r in mine)} | "
                         f"{n_ref} |")
        lost = sum((r["summary"]["violations_min"] or 0) > 0 for r in ok)
        if ok:
            up = clopper_pearson_upper(lost, len(ok))
            lines.append(f"| {model} | all | {len(ok)} | {lost} | {up:.4f} | "
                         f"{min(r['summary']['min_separation_m'] for r in ok):.3f} | "
                         f"{sum(r['summary']['unverified_contingencies'] for r in ok)} | "
                         f"{len(refused)} |")
        errors = [r for r in recs if r["error"] is not None]
        if errors:
            lines.append(f"| {model} | errors | {len(errors)} | | | | | |")
    table = "\n".join(lines) + "\n"
    (args.out / "aggregate.md").write_text(table)
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
