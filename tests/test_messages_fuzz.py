"""Fuzzing the inter-agent decoder: 100,000+ random and mutated datagrams, no exception.

Two stages, because authentication stops mutated datagrams before the payload parser:
1. mutations of valid datagrams (bit flips, truncation, extension, splicing, header
   rewrites, random bytes) hit the framing and AEAD checks; none may be accepted;
2. random and mutated *payloads* sealed with the real key (``Codec.seal``) reach the
   parser; it must refuse or build a valid message, never raise.
"""

from __future__ import annotations

import struct
from collections import Counter

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.link.crypto import LinkKeys
from onboard.link.messages import (
    HEADER_BYTES,
    MAX_DATAGRAM_BYTES,
    Ack,
    Codec,
    DecodeError,
    Heartbeat,
    MessageKind,
    Request,
    StandOnData,
    TrajectorySegment,
    encode_payload,
)

PSK = bytes(range(7, 39))
SO, GW = 1, 2
N_FRAMING = 60_000
N_PAYLOAD = 45_000
SPECIAL_F64 = (np.nan, np.inf, -np.inf, 1e300)
SPECIAL_F32 = (np.nan, np.inf, -np.inf, 3.4e38)


def seeds(rng: np.random.Generator) -> list:
    segs = tuple(TrajectorySegment(float(i), i + 1.0, rng.normal(size=(10, 3)) * 50)
                 for i in range(5))
    return [
        StandOnData(SO, 1, 3.0, [1, 2, 3], [0, 1, 0], [0, 0, 1], segs, 4, True,
                    p_meas_m=[1.5, 2, 3], v_meas_mps=[0, 1.2, 0], t_meas_s=2.99,
                    tracking_bound_m=0.3),
        StandOnData(SO, 2, 3.0, [1, 2, 3], [0, 1, 0], [0, 0, 1]),
        Request(SO, 3, 3.0, (4.0, 5.0, 6.0)),
        Ack(SO, 4, 3.0, MessageKind.STAND_ON_DATA, 9, 12345),
        Heartbeat(SO, 5, 3.0, 1),
    ]


def mutate(rng: np.random.Generator, data: bytes, others: list[bytes]) -> bytes:
    """One random mutation of ``data`` (the classic fuzzer operators)."""
    b = bytearray(data)
    op = rng.integers(8)
    if op == 0:  # a few bit flips
        for _ in range(rng.integers(1, 4)):
            i = rng.integers(len(b) * 8)
            b[i // 8] ^= 1 << (i % 8)
    elif op == 1:  # truncation
        b = b[: rng.integers(len(b))]
    elif op == 2:  # extension with random bytes, sometimes past the size limit
        b += rng.bytes(int(rng.integers(1, MAX_DATAGRAM_BYTES)))
    elif op == 3:  # splice the head of one datagram onto the tail of another
        other = others[rng.integers(len(others))]
        cut = rng.integers(1, min(len(b), len(other)))
        b = b[:cut] + bytearray(other[cut:])
    elif op == 4:  # rewrite one header field with an interesting value
        off, fmt = [(0, "<B"), (1, "<B"), (2, "<B"), (3, "<H"), (5, "<H"), (7, "<I"),
                    (11, "<Q"), (19, "<d")][rng.integers(8)]
        size = struct.calcsize(fmt)
        b[off: off + size] = rng.bytes(size)
    elif op == 5:  # random bytes of a random length
        b = bytearray(rng.bytes(int(rng.integers(0, 1600))))
    elif op == 6:  # byte overwrite in the ciphertext / tag
        i = rng.integers(HEADER_BYTES, len(b))
        b[i] = (b[i] + int(rng.integers(1, 256))) % 256
    else:  # header kept, body swapped for another datagram's body
        other = others[rng.integers(len(others))]
        b = b[:HEADER_BYTES] + bytearray(other[HEADER_BYTES:])
    return bytes(b)


def codecs() -> tuple[Codec, Codec]:
    """Sender and receiver that trust each other's session (ids as session ids)."""
    tx = Codec(LinkKeys.from_psk(PSK, SO, GW), session_id=SO)
    rx = Codec(LinkKeys.from_psk(PSK, GW, SO), session_id=GW)
    tx.trust_peer_session(GW)
    rx.trust_peer_session(SO)
    return tx, rx


def test_mutated_datagrams_never_raise_and_never_pass():
    rng = np.random.default_rng(2024)
    tx, rx = codecs()
    originals = [tx.encode(m, ack_requested=bool(i % 2)) for i, m in enumerate(seeds(rng) * 4)]
    valid = set(originals)
    accepted_forgeries = 0
    for i in range(N_FRAMING):
        data = mutate(rng, originals[i % len(originals)], originals)
        res = rx.decode(data, 3.0)  # an exception here fails the test with its input
        if res.ok and data not in valid:
            accepted_forgeries += 1
    assert accepted_forgeries == 0
    assert "internal_error" not in rx.error_counts
    assert sum(rx.error_counts.values()) + rx.accepted == N_FRAMING
    # the mutations reached every pre-payload check
    for reason in ("too_short", "too_long", "bad_version", "bad_type", "wrong_destination",
                   "unknown_source", "auth_failed"):
        assert rx.error_counts[reason] > 0, reason


def random_payload(rng: np.random.Generator, valid_payloads: list[bytes]) -> bytes:
    base = valid_payloads[rng.integers(len(valid_payloads))]
    choice = rng.integers(4)
    if choice == 0:
        return rng.bytes(int(rng.integers(0, 900)))
    b = bytearray(base)
    if choice == 1 and b:  # structural bytes: counts and degrees
        for _ in range(rng.integers(1, 4)):
            b[rng.integers(len(b))] = int(rng.integers(256))
    elif choice == 2:  # length damage
        b = b[: rng.integers(len(b) + 1)] + bytearray(rng.bytes(int(rng.integers(0, 40))))
    else:  # NaN/inf/huge floats at random offsets, as float64 or float32
        for _ in range(rng.integers(1, 3)):
            if len(b) >= 8:
                off = int(rng.integers(0, len(b) - 7))
                fmt, specials = [("<d", SPECIAL_F64), ("<f", SPECIAL_F32)][rng.integers(2)]
                struct.pack_into(fmt, b, off, specials[rng.integers(len(specials))])
    return bytes(b)


def test_authenticated_random_payloads_never_raise():
    rng = np.random.default_rng(7)
    tx, rx = codecs()
    msgs = seeds(rng)
    valid_payloads = [encode_payload(m) for m in msgs]
    outcomes: Counter[str] = Counter()
    for i in range(N_PAYLOAD):
        kind = int(msgs[i % len(msgs)].kind)
        payload = random_payload(rng, valid_payloads)
        res = rx.decode(tx.seal(kind, payload[: MAX_DATAGRAM_BYTES - 60], i, 3.0), 3.0)
        if res.ok:
            outcomes["ok"] += 1
            msg = res.msg
            assert msg.kind == kind
            for name in ("p_m", "v_mps", "a_mps2"):
                if hasattr(msg, name):
                    assert np.all(np.isfinite(getattr(msg, name)))
            if not isinstance(msg, StandOnData):
                # the encoding of these kinds is canonical: what was accepted re-encodes
                # to the very bytes that came in
                assert encode_payload(msg) == payload[: MAX_DATAGRAM_BYTES - 60]
        else:
            outcomes[res.error.value] += 1
            assert res.error is DecodeError.MALFORMED_PAYLOAD
    assert outcomes["ok"] > 0 and outcomes["malformed_payload"] > 0
    assert N_FRAMING + N_PAYLOAD >= 100_000


@settings(max_examples=3000, deadline=None)
@given(st.binary(max_size=1600), st.floats(allow_nan=True, allow_infinity=True))
def test_arbitrary_bytes_any_time(data, now_s):
    rx = Codec(LinkKeys.from_psk(PSK, GW, SO), session_id=GW, max_clock_offset_s=1.0)
    rx.trust_peer_session(SO)
    res = rx.decode(data, now_s)
    assert not res.ok and res.error is not DecodeError.INTERNAL
