"""The two message flows side by side: datagrams sent, and safety, on the same runs.

    .venv/bin/python benchmarks/bench_message_flow.py [--scenarios relay acceptance]
        [--runs 60] [--jobs 2] [--vehicle-model kinematic] [--out DIR]

Issue 15: the article's flow (``[messages] flow = "schedule"``: each request carries the
next communication times and the stand-on sends ``S_S`` at them unasked) against the
thesis' (``"request"``: one request per ``S_S``). Per scenario and flow, one campaign over
the scenario's own ``[campaign]`` ranges (loss, bursts, delays the model does not know,
wind; relay's link ranges for a scenario without, as acceptance; the same seeds and
sampled values for both flows), and the seed-1 run on both
vehicle models. Printed per flow: datagrams per run (all kinds, and requests, ``S_S``,
ACKs), runs with ``s < s_min`` and the 95 % Clopper-Pearson bound on that rate, runs and
steps beyond ``s_max``, unverified contingencies, the smallest separation and the late
share of exchanges against epsilon (``offboard.analysis.late_share``).

A flow is the better one when it sends fewer datagrams with no run below ``s_min``, no
unverified contingency and no more runs beyond ``s_max``; docs/messages.md keeps the
figures and names the default. A failed run fails the benchmark (exit 1).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from offboard.campaign import CampaignConfig, aggregate, run_campaign
from onboard.config.scenarios import MESSAGE_FLOWS, apply_overrides, campaign_ranges, load_scenario
from sim_bridge.lockstep import run

#: Ranges of a scenario without ``[campaign]`` (acceptance): relay's link ranges.
LINK_RANGES = {"channel.loss": [0.0, 0.5], "channel.burst_len_mean": [1.0, 10.0],
               "channel.extra_delay_s": [0.0, 0.3]}


def _late(bands: dict | list | None) -> str:
    """``late/exchanges`` over every distance band (a summary's list or an aggregate's)."""
    rows = bands.get("bands", []) if isinstance(bands, dict) else (bands or [])
    n, late = sum(b["exchanges"] for b in rows), sum(b["late"] for b in rows)
    return f"{late}/{n}" if n else "n/a"


def campaign_row(scenario: str, flow: str, runs: int, jobs: int, model: str,
                 out: Path) -> dict:
    scen = load_scenario(scenario)
    ranges = {k: list(v) for k, v in campaign_ranges(scen).items()} or dict(LINK_RANGES)
    config = CampaignConfig(scenario, scen.seed, ranges, fixed={"messages.flow": flow},
                            runner_kwargs={"vehicle_model": model})
    w0 = time.perf_counter()
    records = run_campaign(config, runs, out, jobs=jobs, progress=False)
    wall = time.perf_counter() - w0
    failed = [r["error"] for r in records if r["error"]]
    if failed:
        raise SystemExit(f"FAILED RUNS ({scenario}, {flow}): {failed[0]}")
    agg = aggregate(records)
    sums = [r["summary"] for r in records]
    tx = [s["messages"]["tx"] for s in sums]
    return {
        "flow": flow, "runs": len(sums), "wall_s": wall,
        "datagrams": sum(s["messages_total"] for s in sums) / len(sums),
        "requests": sum(m.get("request", 0) for m in tx) / len(sums),
        "standon_data": sum(m.get("stand_on_data", 0) for m in tx) / len(sums),
        "acks": sum(m.get("ack", 0) for m in tx) / len(sums),
        "below_s_min": agg.runs_violating_min, "cp95": agg.failure_rate_upper_95,
        "beyond_s_max": agg.runs_violating_max,
        "steps_beyond": sum(s["violations_max"] for s in sums),
        "unverified": sum(s["unverified_contingencies"] for s in sums),
        "min_sep": min(s["min_separation_m"] for s in sums),
        "late": _late(agg.answers_by_distance),
    }


def seed_row(scenario: str, flow: str, model: str) -> dict:
    s = run(apply_overrides(load_scenario(scenario), {"messages.flow": flow}), 1,
            vehicle_model=model)
    tx = s["messages"]["tx"]
    return {"flow": flow, "model": model, "datagrams": s["messages_total"],
            "requests": tx.get("request", 0), "standon_data": tx.get("stand_on_data", 0),
            "acks": tx.get("ack", 0), "min_sep": s["min_separation_m"],
            "steps_beyond": s["violations_max"], "below": s["violations_min"],
            "unverified": s["unverified_contingencies"],
            "late": _late(s.get("answers_by_distance"))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["relay", "acceptance"])
    ap.add_argument("--runs", type=int, default=60)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--vehicle-model", default="kinematic", choices=("kinematic", "quadrotor"))
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    root = args.out or Path(tempfile.mkdtemp(prefix="bench_message_flow_"))
    print(f"{os.cpu_count()} cpus, load {os.getloadavg()[0]:.1f}; campaign folders in {root}")
    for scenario in args.scenarios:
        print(f"\n## {scenario}: seed 1")
        print("| flow | model | datagrams | requests | S_S | ACKs | min sep [m] | steps > s_max "
              "| steps < s_min | unverified | late |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for model in ("kinematic", "quadrotor"):
            for flow in MESSAGE_FLOWS:
                r = seed_row(scenario, flow, model)
                print(f"| {flow} | {model} | {r['datagrams']} | {r['requests']} | "
                      f"{r['standon_data']} | {r['acks']} | {r['min_sep']:.3f} | "
                      f"{r['steps_beyond']} | {r['below']} | {r['unverified']} | {r['late']} |")
        own = bool(campaign_ranges(load_scenario(scenario)))
        print(f"\n## {scenario}: campaign, {args.runs} runs, {args.vehicle_model}, "
              f"{'the scenario' if own else 'relay'}'s ranges")
        print("| flow | datagrams/run | requests | S_S | ACKs | runs < s_min (CP 95 %) | "
              "runs > s_max | steps > s_max | unverified | min sep [m] | late | wall [s] |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|")
        for flow in MESSAGE_FLOWS:
            r = campaign_row(scenario, flow, args.runs, args.jobs, args.vehicle_model,
                             root / f"{scenario}_{flow}")
            cp = "n/a" if r["cp95"] is None else f"{r['cp95']:.3f}"
            print(f"| {flow} | {r['datagrams']:.1f} | {r['requests']:.1f} | "
                  f"{r['standon_data']:.1f} | {r['acks']:.1f} | {r['below_s_min']} ({cp}) | "
                  f"{r['beyond_s_max']} | {r['steps_beyond']} | {r['unverified']} | "
                  f"{r['min_sep']:.3f} | {r['late']} | {r['wall_s']:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
