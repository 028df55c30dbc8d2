"""The planning of relay-campaign runs, replayed: CPU time per plan kind, and a digest.

    .venv/bin/python benchmarks/bench_campaign_plans.py [--runs 3] [--repeats 3]
        [--compare-src DIR]

Flies the first ``--runs`` runs of the relay campaign (the scenario's own ranges, full
physics, as ``benchmarks/bench_campaign.py``) and records every ``plan(task, limits)`` the
units make (escapes, band plans, brakes). Then replays those tasks ``--repeats`` times and
prints the best CPU time, per task kind the plans, candidates and seconds, and a digest of
the results (feasibility, stretch, rejoin time, every accepted trajectory's control
points): two trees whose digests agree planned the same. ``--compare-src DIR`` replays the
same tasks with the planner of another checkout (``git archive COMMIT | tar -x -C DIR``),
alternating with this tree, so that the machine's load hits both alike.
"""

from __future__ import annotations

import argparse
import os
import pickle
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

_REPLAY = r"""
import hashlib, pickle, sys, time
from collections import Counter
import numpy as np
import onboard.planning.planner as P
calls = pickle.load(open(sys.argv[1], "rb"))
res = [P.plan(t, l, **kw) for t, l, kw in calls]
h = hashlib.sha256()
for r in res:
    h.update(repr((r.feasible, r.t_rejoin, r.stretch)).encode())
    if r.feasible:
        for s in r.trajectory.segments:
            h.update(np.ascontiguousarray(s.points).tobytes())
best, per = float("inf"), Counter()
for _ in range(int(sys.argv[2])):
    c0, kinds = time.process_time(), Counter()
    for t, l, kw in calls:
        c = time.process_time()
        P.plan(t, l, **kw)
        kinds[type(t).__name__] += time.process_time() - c
    if time.process_time() - c0 < best:
        best, per = time.process_time() - c0, kinds
cands = Counter()
for (t, _, _), r in zip(calls, res):
    cands[type(t).__name__] += r.iterations
print(repr((best, dict(per), dict(cands), h.hexdigest()[:16])))
"""


def record(runs: int, path: Path) -> Counter:
    """Fly ``runs`` campaign runs, pickling every plan call to ``path``; plans per kind."""
    import onboard.planning.planner as planner
    from offboard.campaign import CampaignConfig, execute, plan_runs
    from onboard.config.scenarios import campaign_ranges, load_scenario

    calls = []
    original = planner.plan

    def recording(task, limits, **kw):
        calls.append((task, limits, kw))
        return original(task, limits, **kw)

    scen = load_scenario("relay")
    config = CampaignConfig("relay", scen.seed,
                            {k: list(v) for k, v in campaign_ranges(scen).items()},
                            runner_kwargs={"vehicle_model": "quadrotor"})
    planner.plan = recording
    try:
        for spec in plan_runs(config, runs):
            rec = execute(config, spec)
            if rec["error"]:
                raise SystemExit(f"FAILED RUN {spec.index}: {rec['error']}")
    finally:
        planner.plan = original
    path.write_bytes(pickle.dumps(calls))
    return Counter(type(t).__name__ for t, _, _ in calls)


def replay(src: Path, tasks: Path, repeats: int) -> tuple:
    env = {**os.environ, "PYTHONPATH": str(src)}
    out = subprocess.run([sys.executable, "-c", _REPLAY, str(tasks), str(repeats)],
                         capture_output=True, text=True, env=env, cwd=src, check=False)
    if out.returncode != 0:
        raise SystemExit(f"FAILED REPLAY in {src}: {out.stderr.strip().splitlines()[-1:]}")
    return eval(out.stdout.strip().splitlines()[-1])  # noqa: S307 - our own repr above


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--compare-src", type=Path, default=None)
    args = ap.parse_args(argv)
    here = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory(prefix="campaign_plans_") as tmp:
        tasks = Path(tmp) / "plans.pkl"
        kinds = record(args.runs, tasks)
        trees = [here] + ([args.compare_src] if args.compare_src else [])
        results: dict[Path, list[tuple]] = {t: [] for t in trees}
        load0 = os.getloadavg()[0]
        for _ in range(2):  # alternating rounds; best of all
            for t in trees:
                results[t].append(replay(t, tasks, args.repeats))
    print(f"{sum(kinds.values())} plans of {args.runs} relay-campaign runs "
          f"({dict(kinds)}), best of {2 * args.repeats} replays, CPU time, load average "
          f"{load0:.1f} -> {os.getloadavg()[0]:.1f}")
    base = None
    for t, rs in results.items():
        best, per, cands, digest = min(rs, key=lambda r: r[0])
        base = base or best
        kinds_s = ", ".join(f"{k} {per[k]:.2f} s / {cands[k]} candidates" for k in sorted(per))
        print(f"{str(t):40s} {best:6.2f} s  (it / this tree {best / base:.2f}) "
              f"digest {digest}  [{kinds_s}]")
    digests = {min(rs, key=lambda r: r[0])[3] for rs in results.values()}
    if len(digests) > 1:
        print("the trees planned differently (digests differ)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
