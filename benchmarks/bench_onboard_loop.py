"""Onboard loop timing on this machine: period jitter, overruns and CPU share per process.

Runs ``giveway onboard`` (role solo, hovering) against a ``giveway sim-bridge`` vehicle on
loopback at each loop rate for ``--seconds`` of mission time, then reads the run's
``/loop`` records (jitter = tick time - deadline, measured by the runtime itself with the
monotonic clock) and the processes' CPU time from ``/proc/<pid>/stat`` (utime + stime over
the wall time of the mission). Optionally (``--bench``) one ``giveway bench`` relay run:
wall time against mission duration, separation and tracking, and per agent the jitter,
overruns and CPU share from its ``/loop`` and ``/loop_stats``. A run that did not fly
(a process that stopped, a log that does not span the window) fails loudly, exit 1.

    .venv/bin/python benchmarks/bench_onboard_loop.py --seconds 20 --bench 20

Prints one table row per rate. Not run by CI (timing depends on the machine).
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from offboard import bench  # noqa: E402
from onboard.config.agent import dump_agent_config  # noqa: E402
from onboard.logs.flightlog import read_agent_log  # noqa: E402

CLK_TCK = os.sysconf("SC_CLK_TCK")
PREFLIGHT_S = 8.0
#: A /loop log starting later or ending earlier than this within the measured window did
#: not fly it (a late start, a crash): its statistics would describe another run [s].
SPAN_SLACK_S = 0.5


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def measure(rate_hz: float, seconds: float, tmp: Path) -> dict:
    port = _free_port()
    cfg = tmp / f"solo_{rate_hz:g}.toml"
    cfg.write_text(dump_agent_config({
        "role": "solo", "sysid": 1, "scenario": "relay", "vehicle": "crazyflie",
        "loop_rate_hz": float(rate_hz), "log_dir": str(tmp), "duration_s": 3600.0,
        "autopilot": {"url": f"udp://127.0.0.1:{port}", "insecure": True}}))  # unsigned
    cli = [sys.executable, "-m", "offboard.cli"]
    veh = subprocess.Popen(cli + ["sim-bridge", "--sysid", "1", "--mavlink",
                                  f"udpout:127.0.0.1:{port}"], stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, start_new_session=True, cwd=REPO)
    epoch = time.time() + PREFLIGHT_S
    run_dir = tmp / f"run_{rate_hz:g}"
    onb_log = tmp / f"onboard_{rate_hz:g}.log"
    onb = subprocess.Popen(cli + ["onboard", "--config", str(cfg), "--epoch", repr(epoch),
                                  "--run-dir", str(run_dir)], stdout=subprocess.DEVNULL,
                           stderr=open(onb_log, "wb"), start_new_session=True, cwd=REPO)
    try:
        time.sleep(max(epoch - time.time(), 0.0) + 1.0)  # skip take-off transients
        c0 = {p.pid: _cpu_s(p.pid) for p in (onb, veh)}
        w0 = time.monotonic()
        time.sleep(seconds)
        wall = time.monotonic() - w0
        share = {p.pid: (_cpu_s(p.pid) - c0[p.pid]) / wall for p in (onb, veh)}
        died = {name: p.poll() for name, p in (("onboard", onb), ("sim-bridge", veh))
                if p.poll() is not None}
    finally:
        for proc in (onb, veh):
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        code = onb.wait(timeout=20)
        veh.wait(timeout=20)
    # Timing of a process that stopped flying is no loop timing: fail loudly instead.
    if died or code != 0:
        raise SystemExit(f"FAILED RUN at {rate_hz:g} Hz: exited during the measurement "
                         f"{died or {}}, onboard exit code {code}; onboard said: "
                         + onb_log.read_text(errors="replace").strip()[-500:])
    log = read_agent_log(run_dir / "solo.mcap")
    loop = [r for r in log.topics.get("/loop", []) if 1.0 <= r["t"] <= 1.0 + seconds]
    # Ticks skipped after overruns are a result (the ticks column against expected); a log
    # that does not span the window is a run that did not fly it.
    t_lo, t_hi = 1.0 + SPAN_SLACK_S, 1.0 + seconds - SPAN_SLACK_S
    if not loop or loop[0]["t"] > t_lo or loop[-1]["t"] < t_hi:
        span = f"{loop[0]['t']:.2f}-{loop[-1]['t']:.2f} s" if loop else "nothing"
        raise SystemExit(f"FAILED RUN at {rate_hz:g} Hz: /loop spans {span} of the "
                         f"{1.0:g}-{1.0 + seconds:g} s window")
    jit = np.abs([r["jitter_s"] for r in loop])
    dt = np.array([r["dt_s"] for r in loop])
    comp = np.array([r["compute_s"] for r in loop])
    return {"rate_hz": rate_hz, "ticks": len(loop), "expected": round(rate_hz * seconds),
            "jitter_p50_ms": 1e3 * np.percentile(jit, 50),
            "jitter_p99_ms": 1e3 * np.percentile(jit, 99),
            "period_p99_ms": 1e3 * np.percentile(dt, 99),
            "compute_p50_ms": 1e3 * np.percentile(comp, 50),
            "compute_p99_ms": 1e3 * np.percentile(comp, 99),
            "overruns": int(sum(r["overrun"] for r in loop)),
            "cpu_onboard": share[onb.pid], "cpu_vehicle": share[veh.pid]}


def _agent_row(log) -> str:
    """One agent of a bench run: jitter and overruns from its ``/loop``, CPU share from
    its ``/loop_stats`` (the mean of the per-second shares)."""
    loop = log.topics.get("/loop", [])
    if not loop:
        raise SystemExit(f"FAILED RUN: {log.agent} logged no /loop")
    jit = np.abs([r["jitter_s"] for r in loop])
    cpu = [r["cpu_share"] for r in log.topics.get("/loop_stats", []) if "cpu_share" in r]
    return (f"  {log.agent}: jitter p50 {1e3 * np.percentile(jit, 50):.2f} ms, p99 "
            f"{1e3 * np.percentile(jit, 99):.2f} ms, overruns "
            f"{sum(r['overrun'] for r in loop)} / {len(loop)} ticks, CPU "
            + (f"{100 * np.mean(cpu):.0f} %" if cpu else "n/a"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rates", type=float, nargs="+", default=[100.0, 250.0])
    ap.add_argument("--bench", type=float, default=0.0,
                    help="also time a bench relay run of this mission duration [s]")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        cols = ("rate_hz", "ticks", "expected", "jitter_p50_ms", "jitter_p99_ms", "period_p99_ms",
                "compute_p50_ms", "compute_p99_ms", "overruns", "cpu_onboard", "cpu_vehicle")
        print(" | ".join(cols))
        for rate in args.rates:
            row = measure(rate, args.seconds, tmp)
            print(" | ".join(f"{row[c]:.3f}" if isinstance(row[c], float) else str(row[c])
                             for c in cols), flush=True)
        if args.bench > 0:
            w0 = time.monotonic()
            s = bench.run_bench("relay", tmp / "bench", duration_s=args.bench,
                                echo=lambda *_: None)
            wall = time.monotonic() - w0
            cov = s.get("coverage") or {}
            if cov.get("complete") is False:  # an agent stopped early: not the run asked for
                raise SystemExit(f"FAILED RUN: bench relay logs incomplete: {cov}")
            print(f"bench relay: mission {args.bench:g} s, wall {wall:.1f} s "
                  f"(pre-flight {bench.PREFLIGHT_S:g} s + shutdown), separation "
                  f"{s['min_separation_m']:.2f}..{s['max_separation_m']:.2f} m, violations "
                  f"min/max {s['violations_min']}/{s['violations_max']}, max tracking error "
                  f"{s['max_tracking_error_m']:.3f} m")
            for path in sorted((tmp / "bench").glob("*.mcap")):
                print(_agent_row(read_agent_log(path)))


if __name__ == "__main__":
    main()
