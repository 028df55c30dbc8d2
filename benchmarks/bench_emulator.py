"""Radio emulator throughput on loopback (packets/s relayed), as a separate process.

Run: ``.venv/bin/python benchmarks/bench_emulator.py [--packets N]``. The emulator runs as
``python -m sim_bridge.radio.emulator`` (as the bench launcher starts it); a sender blasts
782-byte datagrams (the size of an S_S with 5 degree-9 segments) at it in paced bursts and
a receiver thread counts arrivals. Throughput = arrivals / (last - first arrival). Two
channels: ``ideal`` (the relay alone) and ``default`` (the Gilbert-Elliott link at 100 m,
where nothing is lost, so arrivals measure the per-packet cost of the link model too).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from sim_bridge.radio.emulator import AgentPort, EmulatorConfig, RadioEmulator, pack_truth

REPO = Path(__file__).resolve().parents[1]
PAYLOAD = bytes(782)


def run(channel: str, n: int) -> dict:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    rx.settimeout(0.5)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    arrivals: list[float] = []

    def receive() -> None:
        while True:
            try:
                rx.recv(2048)
            except TimeoutError:
                return
            arrivals.append(time.perf_counter())

    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "emu.toml"
        cfg.write_text(f"""
channel = "{channel}"
truth_port = 0
[[agents]]
name = "a"
sysid = 1
listen_port = 0
forward_to = "127.0.0.1:{tx.getsockname()[1]}"
[[agents]]
name = "b"
sysid = 2
listen_port = 0
forward_to = "127.0.0.1:{rx.getsockname()[1]}"
""")
        proc = subprocess.Popen([sys.executable, "-m", "sim_bridge.radio.emulator", "--config",
                                 str(cfg), "--out", tmp], cwd=REPO, stdout=subprocess.PIPE,
                                text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
        ports = json.loads(proc.stdout.readline().split("ready", 1)[1])
        dst = ("127.0.0.1", ports["a"])
        tx.sendto(pack_truth(1, 0.0, [0, 0, 10], [0, 0, 0]), ("127.0.0.1", ports["truth"]))
        tx.sendto(pack_truth(2, 0.0, [100, 0, 10], [5, 0, 0]), ("127.0.0.1", ports["truth"]))
        time.sleep(0.2)
        th = threading.Thread(target=receive)
        th.start()
        t0 = time.perf_counter()
        for i in range(n):
            tx.sendto(PAYLOAD, dst)
            if i % 50 == 49:
                time.sleep(0.0005)  # pacing: keep the emulator's socket buffer from overflowing
        send_s = time.perf_counter() - t0
        th.join()
        died = proc.poll()
        proc.terminate()
        proc.wait(5)
        # No throughput of an emulator that stopped, or of a relay nothing came through.
        if died is not None or len(arrivals) < 2:
            raise SystemExit(f"FAILED RUN ({channel}): emulator exit code {died} during the "
                             f"run, {len(arrivals)} of {n} datagrams arrived")
        stats = json.loads((Path(tmp) / "emulator_stats.json").read_text())
    rx.close()
    tx.close()
    span = arrivals[-1] - arrivals[0] if len(arrivals) > 1 else float("nan")
    return {"channel": channel, "sent": n, "relayed": stats["directions"]["a->b"]["sent"],
            "arrived": len(arrivals), "send_rate_pps": n / send_s,
            "throughput_pps": (len(arrivals) - 1) / span,
            "forward_late_p99_ms": 1e3 * stats["directions"]["a->b"]["forward_late_s"]["p99"]}


def per_datagram_us(channel: str, n: int = 20000) -> float:
    """CPU cost of relaying one datagram in process (link decision, trace line, heap, send),
    without the socket reads: median over batches of 1000."""
    with tempfile.TemporaryDirectory() as tmp, socket.socket(socket.AF_INET,
                                                              socket.SOCK_DGRAM) as sink:
        sink.bind(("127.0.0.1", 0))
        cfg = EmulatorConfig(agents=(AgentPort("a", 1, 0, sink.getsockname()),
                                     AgentPort("b", 2, 0, sink.getsockname())),
                             truth_port=0, channel=channel, out_dir=Path(tmp))
        emu = RadioEmulator(cfg)
        emu._on_truth(pack_truth(1, 0.0, [0, 0, 10], [0, 0, 0]))
        emu._on_truth(pack_truth(2, 0.0, [100, 0, 10], [5, 0, 0]))
        emu._trace = open(Path(tmp) / "packets.jsonl", "w")
        batches = []
        for _ in range(n // 1000):
            t0 = time.perf_counter()
            for _ in range(1000):
                emu._on_packet(0, PAYLOAD)
            emu._forward_due(float("inf"))
            batches.append((time.perf_counter() - t0) / 1000)
        emu._trace.close()
        emu.close()
    return 1e6 * statistics.median(batches)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--packets", type=int, default=20000)
    args = parser.parse_args()
    print(f"{'channel':8s} {'sent':>7s} {'relayed':>8s} {'arrived':>8s} {'offered/s':>10s} "
          f"{'throughput/s':>13s} {'late p99 ms':>12s}")
    for channel in ("ideal", "default"):
        r = run(channel, args.packets)
        print(f"{r['channel']:8s} {r['sent']:7d} {r['relayed']:8d} {r['arrived']:8d} "
              f"{r['send_rate_pps']:10.0f} {r['throughput_pps']:13.0f} "
              f"{r['forward_late_p99_ms']:12.2f}")
    for channel in ("ideal", "default"):
        print(f"per-datagram relay cost, {channel}: {per_datagram_us(channel):.1f} us (median)")


if __name__ == "__main__":
    main()
