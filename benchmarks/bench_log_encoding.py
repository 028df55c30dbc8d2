"""Benchmark: what the flight log's encoding costs, against the alternatives README.md names
(its "Why each dependency" figures).

    .venv/bin/python benchmarks/bench_log_encoding.py [--messages 20000] [--repeats 3]

Prints the cost per message [us], best of ``--repeats`` (the machine is shared) of
- encoding a ``/state`` record (positions, velocities, a quaternion: float-heavy) with the
  standard ``json`` module and with ``orjson``;
- the whole path to a file: the ``mcap`` package's ``Writer`` with ``json`` (schema and
  channel registered once) against ``onboard.logs.flightlog.RunLogger.state``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import orjson

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from onboard.logs.flightlog import RunLogger  # noqa: E402


def _records(n: int) -> list[dict]:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(n, 16))
    return [{"t": 0.004 * k, "p": x[k, :3].tolist(), "v": x[k, 3:6].tolist(),
             "p_est": x[k, 6:9].tolist(), "v_est": x[k, 9:12].tolist(),
             "q": x[k, 12:16].tolist()} for k in range(n)]


def _best_us(fn, n: int, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return 1e6 * best / n


def _mcap_json(records: list[dict], path: Path) -> None:
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("giveway.State", "jsonschema", b"{}")
        channel = w.register_channel("/state", "json", schema)
        for r in records:
            ns = round(r["t"] * 1e9)
            w.add_message(channel, log_time=ns, data=json.dumps(r).encode(), publish_time=ns)
        w.finish()


def _ours(records: list[dict], run_dir: Path) -> None:
    with RunLogger(run_dir, "bench") as log:
        for r in records:
            log.state(r["t"], r["p"], r["v"], r["p_est"], r["v_est"], q=r["q"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=20_000)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    recs = _records(a.messages)
    n, k = a.messages, a.repeats
    rows = {"json.dumps": _best_us(lambda: [json.dumps(r) for r in recs], n, k),
            "orjson.dumps": _best_us(lambda: [orjson.dumps(r) for r in recs], n, k)}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        runs = iter(range(10 * k))
        rows["mcap Writer + json, to a file"] = _best_us(
            lambda: _mcap_json(recs, tmp / f"m{next(runs)}.mcap"), n, k)
        rows["RunLogger.state (ours), to a file"] = _best_us(
            lambda: _ours(recs, tmp / f"r{next(runs)}"), n, k)
    width = max(map(len, rows))
    print(f"{n} /state messages, best of {k}; per message:")
    for name, us in rows.items():
        print(f"{name:<{width}}  {us:7.2f} us")
    print(f"orjson against json: {rows['json.dumps'] / rows['orjson.dumps']:.1f}x faster; "
          f"mcap + json against ours: "
          f"{rows['mcap Writer + json, to a file'] / rows['RunLogger.state (ours), to a file']:.1f}"
          f"x the cost")
    return 0


if __name__ == "__main__":
    sys.exit(main())
