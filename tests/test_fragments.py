"""Fragmentation under the codec (issue 15): split/reassemble, bad fragments, the radio over
SiK's 252-B MTU in process and through the bench's radio emulator."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.config.channels import load_channel
from onboard.link.crypto import LinkKeys
from onboard.link.fragments import (
    FRAGMENT_HEADER_BYTES,
    FragmentError,
    Reassembler,
    is_fragment,
    split,
)
from onboard.link.messages import Codec, StandOnData, TrajectorySegment
from onboard.runtime.radio import RadioCore, RetryPolicy

PSK = bytes(range(7, 39))
SIK_MTU = load_channel("sik433").mtu_bytes


def five_segment_ssd(seq: int = 1, t: float = 0.0) -> StandOnData:
    segs = tuple(TrajectorySegment(float(i), float(i + 1), np.zeros((10, 3)) + i)
                 for i in range(5))
    return StandOnData(1, seq, t, [0, 0, 2], [1, 0, 0], [0, 0, 0], segs)


def codec(local: int, peer: int) -> Codec:
    c = Codec(LinkKeys.from_psk(PSK, local, peer), session_id=local)
    c.trust_peer_session(peer)
    return c


# ------------------------------------------------------------------ split / reassemble

@settings(max_examples=200, deadline=None)
@given(data=st.binary(min_size=1, max_size=1472), mtu=st.integers(12, 1472),
       order=st.randoms(use_true_random=False))
def test_any_datagram_comes_back_whole_in_any_order(data, mtu, order):
    wire = split(data, mtu, 3, 77)
    assert all(len(w) <= mtu for w in wire)
    if len(data) <= mtu:
        assert wire == [data]
        return
    assert all(is_fragment(w) for w in wire)
    order.shuffle(wire)
    r = Reassembler()
    got = [r.accept(1.0, w) for w in wire]
    assert all(g.data is None and g.error is None for g in got[:-1])
    assert got[-1].data == data and r.partial == 0


@settings(max_examples=300, deadline=None)
@given(junk=st.lists(st.binary(max_size=300), max_size=20))
def test_arbitrary_bytes_never_raise(junk):
    r = Reassembler()
    for i, d in enumerate(junk):
        got = r.accept(0.1 * i, b"\xf7" + d)
        assert got.data is None or isinstance(got.data, bytes)
        assert got.error is None or isinstance(got.error, FragmentError)


@settings(max_examples=100, deadline=None)
@given(data=st.binary(min_size=300, max_size=1000), seed=st.integers(0, 2**32 - 1))
def test_duplicated_and_shuffled_fragments_give_the_datagram_once(data, seed):
    rng = np.random.default_rng(seed)
    wire = split(data, 100, 1, 5)
    stream = [wire[i] for i in rng.integers(0, len(wire), 3 * len(wire))] + wire
    r = Reassembler()
    whole = [g.data for g in (r.accept(0.0, w) for w in stream) if g.data is not None]
    assert whole == [data]
    # every copy after the first of a piece is named: a duplicate, or late once complete
    assert r.counts["fragment_duplicate"] + r.counts["fragment_late"] == len(stream) - len(wire)


def test_bad_fragments_are_named():
    data = bytes(range(250)) * 2
    a, b, c = split(data, 200, 1, 9)
    r = Reassembler(timeout_s=1.0)
    assert r.accept(0.0, a[:FRAGMENT_HEADER_BYTES]).error is FragmentError.MALFORMED
    bad_index = a[:7] + bytes([3, 3]) + a[9:]
    assert r.accept(0.0, bad_index).error is FragmentError.MALFORMED
    assert r.accept(0.0, a).error is None
    assert r.accept(0.0, a).error is FragmentError.DUPLICATE
    assert r.accept(0.0, b[:8] + bytes([4]) + b[9:]).error is FragmentError.COUNT_MISMATCH
    # another piece under a seen index: the group goes, its last pieces are late
    assert r.accept(0.0, a[:-1] + b"\x00").error is FragmentError.CONFLICT
    assert r.accept(0.0, b).error is FragmentError.LATE
    # a lost piece: the group times out and its message is lost
    x, y, _ = split(data, 200, 1, 10)
    r.accept(0.0, x)
    r.accept(0.5, y)
    assert r.expire(1.5) == (FragmentError.TIMEOUT,)
    assert r.partial == 0 and r.counts["fragment_timeout"] == 1


def test_too_small_an_mtu_or_too_many_fragments_is_refused():
    with pytest.raises(ValueError, match="no room"):
        split(b"x" * 20, FRAGMENT_HEADER_BYTES, 1, 0)
    with pytest.raises(ValueError, match="more than 255"):
        split(b"x" * 1000, FRAGMENT_HEADER_BYTES + 3, 1, 0)


# ------------------------------------------------------------- the radio over SiK's MTU

def test_an_s_s_over_sik_goes_in_fragments_and_is_acked():
    """The 834-B S_S of issue 15 over 252-B packets: four fragments, one message delivered,
    its ACK back, and /radio says how many fragments it took."""
    tx_rec: list[dict] = []
    rx_rec: list[dict] = []
    so = RadioCore(codec(1, 2), RetryPolicy(jitter_frac=0.0), on_packet=tx_rec.append,
                   mtu_bytes=SIK_MTU)
    gw = RadioCore(codec(2, 1), RetryPolicy(jitter_frac=0.0), on_packet=rx_rec.append,
                   mtu_bytes=SIK_MTU)
    wire = so.send(0.0, five_segment_ssd())
    assert len(wire) == 4 and all(len(w) <= SIK_MTU for w in wire)
    got, acks = [], []
    for w in reversed(wire):  # out of order
        msgs, a = gw.receive(0.01, w)
        got += msgs
        acks += a
    assert [r.msg.seq for r in got] == [1]
    assert [seg.t1_s for seg in got[0].msg.segments] == [1.0, 2.0, 3.0, 4.0, 5.0]
    assert np.array_equal(got[0].msg.segments[4].points_m, np.full((10, 3), 4.0))
    for a in acks:
        so.receive(0.02, a)
    assert so.pending == 0 and so.stats().acked == 1
    assert so.stats().fragments_sent == 4 and gw.stats().fragments_received == 4
    assert gw.stats().reassembled == 1
    (tx,) = [r for r in tx_rec if r["direction"] == "tx" and r["kind"] == "stand_on_data"]
    assert tx["fragments"] == 4 and tx["delivered"] is True
    assert any(r.get("reassembled") for r in rx_rec if r["kind"] == "stand_on_data")


def test_a_lost_fragment_loses_the_attempt_and_the_retry_delivers():
    so = RadioCore(codec(1, 2), RetryPolicy(spacing_s=0.5, jitter_frac=0.0),
                   mtu_bytes=SIK_MTU)
    rec: list[dict] = []
    gw = RadioCore(codec(2, 1), RetryPolicy(jitter_frac=0.0), on_packet=rec.append,
                   mtu_bytes=SIK_MTU, reassembly_timeout_s=1.0)
    first = so.send(0.0, five_segment_ssd())
    for w in first[:-1]:  # the last fragment is lost
        assert gw.receive(0.05, w) == ([], [])
    retry = so.due(0.5)
    assert len(retry) == 4
    got = []
    for w in retry:
        msgs, acks = gw.receive(0.55, w)
        got += msgs
        for a in acks:
            so.receive(0.6, a)
    assert len(got) == 1 and so.stats().acked == 1
    gw.due(2.0)  # the first attempt's group times out, named in the log
    assert gw.stats().fragment_errors == {"fragment_timeout": 1}
    assert any(r.get("reason") == "fragment_timeout" for r in rec)


def test_a_tampered_fragment_fails_the_whole_message_tag():
    so = RadioCore(codec(1, 2), RetryPolicy(jitter_frac=0.0), mtu_bytes=SIK_MTU)
    gw = RadioCore(codec(2, 1), RetryPolicy(jitter_frac=0.0), mtu_bytes=SIK_MTU)
    wire = so.send(0.0, five_segment_ssd())
    wire[1] = wire[1][:40] + bytes([wire[1][40] ^ 1]) + wire[1][41:]
    out = [gw.receive(0.01, w) for w in wire]
    assert all(msgs == [] and acks == [] for msgs, acks in out)
    assert gw.stats().decode_errors.get("auth_failed") == 1 and gw.stats().received == 0


def test_acks_and_hellos_fit_a_crazyradio_packet():
    """60-B payloads: even the 66-B ACK goes in fragments, and the exchange completes."""
    mtu = load_channel("crazyradio").mtu_bytes
    so = RadioCore(codec(1, 2), RetryPolicy(jitter_frac=0.0), mtu_bytes=mtu)
    gw = RadioCore(codec(2, 1), RetryPolicy(jitter_frac=0.0), mtu_bytes=mtu)
    wire = so.send(0.0, five_segment_ssd())
    assert all(len(w) <= mtu for w in wire)
    acks = []
    for w in wire:
        acks += gw.receive(0.01, w)[1]
    assert len(acks) == 2 and all(len(a) <= mtu for a in acks)
    for a in acks:
        so.receive(0.02, a)
    assert so.stats().acked == 1


def test_udp_radios_over_the_sik_emulator_exchange_large_s_s():
    """On the bench: the emulator carries nothing above SiK's 252 B (counted as oversize),
    the UDP radios fragment, and every S_S arrives whole."""
    from onboard.runtime.radio import UdpRadio
    from sim_bridge.radio.emulator import AgentPort, EmulatorConfig
    from tests.test_radio_emulator import emulator

    policy = RetryPolicy(spacing_s=0.8, max_attempts=6, jitter_frac=0.0)
    radios = {}
    for name, (a, b) in (("so", (1, 2)), ("gw", (2, 1))):
        radios[name] = UdpRadio(("127.0.0.1", 0), ("127.0.0.1", 9), codec(a, b),
                                policy=policy, mtu_bytes=SIK_MTU)
    so, gw = radios["so"], radios["gw"]
    cfg = EmulatorConfig(agents=(AgentPort("stand_on", 1, 0, so.local_addr),
                                 AgentPort("give_way", 2, 0, gw.local_addr)),
                         truth_port=0, channel="sik433", default_distance_m=20.0)
    n = 3
    with so, gw, emulator(cfg) as (ports, result):
        so.peer_addr = ("127.0.0.1", ports["stand_on"])
        gw.peer_addr = ("127.0.0.1", ports["give_way"])
        got: list[int] = []
        start = time.monotonic()
        for k in range(n):
            so.send(five_segment_ssd(k + 1, time.monotonic() - start))
        while time.monotonic() - start < 20.0 and (len(got) < n or so.core.pending):
            so.poll()
            got.extend(r.msg.seq for r in gw.poll())
            time.sleep(0.002)
        stats = so.stats()
    assert sorted(got) == [1, 2, 3]
    assert stats.fragments_sent >= 4 * n and gw.stats().reassembled >= n
    d = result["stats"]["directions"]
    assert sum(x["oversize"] for x in d.values()) == 0

    # the same radios without fragmenting: the emulator drops every S_S as oversize
    plain = UdpRadio(("127.0.0.1", 0), ("127.0.0.1", 9), codec(1, 2), policy=policy)
    peer = UdpRadio(("127.0.0.1", 0), ("127.0.0.1", 9), codec(2, 1), policy=policy)
    cfg = EmulatorConfig(agents=(AgentPort("stand_on", 1, 0, plain.local_addr),
                                 AgentPort("give_way", 2, 0, peer.local_addr)),
                         truth_port=0, channel="sik433", default_distance_m=20.0)
    with plain, peer, emulator(cfg) as (ports, result):
        plain.peer_addr = ("127.0.0.1", ports["stand_on"])
        plain.send(five_segment_ssd())
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            plain.poll()
            assert peer.poll() == []
            time.sleep(0.005)
    assert result["stats"]["directions"]["stand_on->give_way"]["oversize"] >= 1


def test_the_relay_over_sik_flies_end_to_end_in_the_lockstep():
    """The relay on SiK 433 (252-B packets): every S_S goes in fragments and arrives, s_min
    holds. (s_max does not hold at SiK's 0.3-0.6 s delays: docs/channel.md section 9.)"""
    import dataclasses

    from sim_bridge.lockstep import load_scenario, run

    sc = load_scenario("relay")
    sc = dataclasses.replace(sc, duration_s=30.0,
                             channel=dataclasses.replace(sc.channel, file="sik433"))
    s = run(sc, vehicle_model="kinematic")
    tx, rx = s["messages"]["tx"], s["messages"]["rx"]
    assert tx["stand_on_data"] >= 20 and rx["stand_on_data"] == tx["stand_on_data"]
    assert s["fragments_sent"]["stand_on"] >= 4 * tx["stand_on_data"]
    assert s["fragment_errors"] == {"stand_on": {}, "give_way": {}}
    assert s["violations_min"] == 0 and s["min_separation_m"] > sc.separation.s_min_m
