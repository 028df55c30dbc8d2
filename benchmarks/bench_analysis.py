"""Benchmark: write, read and analyse a 10-minute two-agent run at the real topic rates.

Rates (issue 5, lockstep at 250 Hz control): ``/state`` and ``/setpoint`` every control step
on both agents, ``/prediction`` every step on the give-way, a request/data exchange and its
events about once a second, ``/delay`` on each exchange.

    .venv/bin/python benchmarks/bench_analysis.py [--minutes 10] [--keep DIR]

Prints the writer's cost per message, the file sizes, and the time of ``read_run`` and of
``analyze`` (+ report without and with figures), as wall time and as this process's CPU
time (the machine is shared: CPU time is the steadier figure).
"""

from __future__ import annotations

import argparse
import math
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from offboard.analysis.metrics import analyze
from offboard.analysis.report import write_outputs
from onboard.logs.flightlog import RunLogger, read_run, write_summary

CONTROL_HZ = 250.0


def write_run(run_dir: Path, minutes: float, seed: int = 0) -> tuple[float, int]:
    """Write the run; returns (seconds spent in the logger, messages written)."""
    rng = np.random.default_rng(seed)
    n = round(minutes * 60 * CONTROL_HZ)
    dt = 1.0 / CONTROL_HZ
    spent = 0.0
    count = 0
    q = np.array([1.0, 0.0, 0.0, 0.0])
    with RunLogger(run_dir, "standon") as so, RunLogger(run_dir, "giveway") as gw:
        for k in range(n):
            t = k * dt
            p_s = np.array([math.cos(0.05 * t) * 20, math.sin(0.05 * t) * 20, 2.0])
            p_g = p_s + [0.0, 5.0 + math.sin(0.3 * t), 0.5]
            noise = rng.normal(scale=0.01, size=3)
            w0 = time.perf_counter()
            so.state(t, p_s, [1.0, 0, 0], p_s + noise, [1.0, 0, 0], q=q)
            so.setpoint(t, thrust_norm=0.51, q_sp=q, p_ref=p_s)
            gw.state(t, p_g, [1.0, 0, 0], p_g + noise, [1.0, 0, 0], q=q)
            gw.setpoint(t, thrust_norm=0.51, q_sp=q, p_ref=p_g)
            gw.prediction(t, [{"center": p_s, "shape": np.eye(3) * (0.1 + (k % 250) * 0.01)}])
            count += 5
            if k % 250 == 0:
                seq = k // 250
                gw.radio(t, "tx", "request", seq, 48, delivered=True)
                so.radio(t + 0.01, "rx", "request", seq, 48, delay_s=0.01)
                so.radio(t + 0.01, "tx", "stand_on_data", seq, 220, delivered=True)
                gw.radio(t + 0.02, "rx", "stand_on_data", seq, 220, delay_s=0.01)
                gw.event(t, "request", seq=seq)
                gw.event(t + 0.02, "reception", seq=seq)
                gw.log("/delay", t, {"tau_max_s": 0.1})
                count += 7
            spent += time.perf_counter() - w0
    write_summary(run_dir, {"scenario": "bench", "seed": seed, "duration_s": n * dt,
                            "s_min_m": 1.5, "s_max_m": 10.0})
    return spent, count


def _timed(fn, *args, **kwargs):
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - w0, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--keep", type=Path, default=None, help="keep the run in this folder")
    args = ap.parse_args()
    run_dir = args.keep or Path(tempfile.mkdtemp(prefix="bench_analysis_"))
    try:
        (spent, count), write_wall, _ = _timed(write_run, run_dir, args.minutes)
        sizes = {p.name: p.stat().st_size for p in run_dir.glob("*.mcap")}
        run, read_wall, read_cpu = _timed(read_run, run_dir)
        n_read = sum(len(v) for log in run.agents.values() for v in log.topics.values())
        del run  # a second copy of every record alive would slow the garbage collector
        m, an_wall, an_cpu = _timed(analyze, run_dir)
        _, rep_wall, rep_cpu = _timed(write_outputs, m, run_dir / "analysis_noplots", plots=False)
        _, fig_wall, fig_cpu = _timed(write_outputs, m, run_dir / "analysis")
        rows = [
            ("log length", f"{args.minutes:g} min, 2 agents, {count} messages"),
            ("writer, wall per message", f"{spent / count * 1e6:.1f} us "
                                         f"({spent:.1f} s in the logger, "
                                         f"{write_wall:.1f} s total)"),
            ("file sizes", ", ".join(f"{k} {v / 2**20:.1f} MiB" for k, v in sizes.items())),
            ("read_run, wall / cpu", f"{read_wall:.2f} / {read_cpu:.2f} s "
                                     f"({n_read / read_cpu / 1e3:.0f} k messages per cpu-s)"),
            ("analyze (read + metrics), wall / cpu", f"{an_wall:.2f} / {an_cpu:.2f} s"),
            ("metrics.json + report, no figures", f"{rep_wall:.2f} / {rep_cpu:.2f} s"),
            ("metrics.json + report + figures", f"{fig_wall:.2f} / {fig_cpu:.2f} s"),
            ("total analysis with figures", f"{an_wall + fig_wall:.2f} / {an_cpu + fig_cpu:.2f} s"),
        ]
        width = max(len(r[0]) for r in rows)
        for name, value in rows:
            print(f"{name:<{width}}  {value}")
    finally:
        if args.keep is None:
            shutil.rmtree(run_dir, ignore_errors=True)


if __name__ == "__main__":
    main()
