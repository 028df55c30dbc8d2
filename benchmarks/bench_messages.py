"""Encode+authenticate and verify+decode of an S_S with 5 degree-9 segments.

Run: ``.venv/bin/python -m pytest benchmarks/bench_messages.py --benchmark-enable``
(median in the table; bytes on the wire printed), or ``.venv/bin/python
benchmarks/bench_messages.py`` for a plain median table without pytest.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from onboard.link.crypto import LinkKeys
from onboard.link.messages import (
    Codec,
    StandOnData,
    TrajectorySegment,
    decode_payload,
    encode_payload,
)

PSK = bytes(range(100, 132))


def _ssd() -> StandOnData:
    rng = np.random.default_rng(0)
    segs = tuple(TrajectorySegment(10.0 + 2 * i, 12.0 + 2 * i, rng.uniform(-200, 200, (10, 3)))
                 for i in range(5))
    return StandOnData(1, 17, 10.0, [5.0, 6.0, 30.0], [3.0, 0.0, 0.0], [0.0, 0.1, 0.0], segs, 3)


def _codecs() -> tuple[Codec, Codec]:
    tx = Codec(LinkKeys.from_psk(PSK, 1, 2), session_id=1)
    rx = Codec(LinkKeys.from_psk(PSK, 2, 1), session_id=2)
    tx.trust_peer_session(2)
    rx.trust_peer_session(1)
    return tx, rx


def test_encode_authenticate(benchmark):
    tx, _ = _codecs()
    msg = _ssd()
    data = benchmark(tx.encode, msg, ack_requested=True)
    benchmark.extra_info["bytes_on_wire"] = len(data)
    print(f"\nS_S with 5 degree-9 segments: {len(data)} bytes on the wire")


def test_verify_decode(benchmark):
    tx, rx = _codecs()
    # One datagram per round (each with its own counter), else the second is a replay.
    stream = iter([tx.encode(_ssd(), ack_requested=True) for _ in range(5100)])

    def next_datagram():
        return (next(stream), 0.0), {}

    res = benchmark.pedantic(rx.decode, setup=next_datagram, rounds=5000, warmup_rounds=100)
    assert res.ok


def _median_us(fn, n: int = 5000) -> float:
    samples = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        fn()
        samples.append(time.perf_counter_ns() - t0)
    return statistics.median(samples) / 1e3


def main() -> None:
    tx, rx = _codecs()
    msg = _ssd()
    data = tx.encode(msg)
    payload = encode_payload(msg)

    stream = iter([tx.encode(msg) for _ in range(5000)])

    def decode_fresh():
        rx.decode(next(stream), 0.0)

    rows = [
        ("encode_payload (struct/numpy only)", _median_us(lambda: encode_payload(msg))),
        ("decode_payload (struct/numpy only)",
         _median_us(lambda: decode_payload(msg.kind, 1, 17, 10.0, payload))),
        ("encode + authenticate", _median_us(lambda: tx.encode(msg))),
        ("verify + decode (a fresh counter each)", _median_us(decode_fresh)),
    ]
    print(f"S_S, 5 degree-9 segments, {len(data)} bytes on the wire")
    for name, us in rows:
        print(f"{name:40s} {us:8.1f} us (median)")


if __name__ == "__main__":
    main()
