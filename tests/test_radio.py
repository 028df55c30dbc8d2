"""Radio: the ACK/retry state machine in process, and the UDP shell on loopback."""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest
from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule

from onboard.link.crypto import LinkKeys
from onboard.link.messages import Ack, Codec, Heartbeat, MessageKind, Request, StandOnData
from onboard.runtime.radio import RadioCore, Received, RetryPolicy, UdpRadio, advised_spacing_s

PSK = bytes(range(40, 72))
SO, GW = 1, 2
SPACING_S = 0.05
# Per-message failure probability with iid loss q per datagram and M attempts is q**M for
# the data itself; with q = 0.5 and M = 15 that is 3e-5, so 300 messages fail with
# probability < 1 % even before fixing the seed (and the seed fixes it).
LOSS = 0.5
BUDGET = 15


def cores(policy: RetryPolicy | None = None, seed: int = 0, records: list | None = None):
    rng = np.random.default_rng(seed)
    cb = records.append if records is not None else None
    a = RadioCore(trusting_codec(SO, GW), policy, rng, cb)
    b = RadioCore(trusting_codec(GW, SO), policy, rng)
    return a, b


def trusting_codec(local: int, peer: int) -> Codec:
    """A codec whose session is its id and which trusts the peer's (no handshake: that has
    its own tests in test_link_sessions.py)."""
    codec = Codec(LinkKeys.from_psk(PSK, local, peer), session_id=local)
    codec.trust_peer_session(peer)
    return codec


def ssd(seq: int, t: float = 0.0) -> StandOnData:
    return StandOnData(SO, seq, t, [seq, 0, 10], [1, 0, 0], [0, 0, 0])


class LossyWire:
    """Seeded iid loss between two cores with a fixed one-way delay (discrete events)."""

    def __init__(self, a: RadioCore, b: RadioCore, loss: float, delay_s: float, seed: int):
        self.ends = {"a": a, "b": b}
        self.loss, self.delay_s = loss, delay_s
        self.rng = np.random.default_rng(seed)
        self.in_flight: list[tuple[float, str, bytes]] = []
        self.inbox: dict[str, list[Received]] = {"a": [], "b": []}
        self.t = 0.0

    def put(self, t: float, to: str, datagrams: list[bytes]) -> None:
        for d in datagrams:
            if self.rng.random() >= self.loss:
                self.in_flight.append((t + self.delay_s, to, d))

    def run_until(self, t_end: float, dt: float = 1e-3) -> None:
        t = self.t
        while t < t_end:
            t += dt
            arrived = [x for x in self.in_flight if x[0] <= t]
            self.in_flight = [x for x in self.in_flight if x[0] > t]
            for _, to, d in arrived:
                msgs, acks = self.ends[to].receive(t, d)
                self.inbox[to].extend(msgs)
                self.put(t, "b" if to == "a" else "a", acks)
            for name, core in self.ends.items():
                self.put(t, "b" if name == "a" else "a", core.due(t))
        self.t = t


def test_lossless_message_is_acked_once_with_exact_rtt():
    records: list = []
    a, b = cores(RetryPolicy(spacing_s=SPACING_S, jitter_frac=0.0), records=records)
    wire = LossyWire(a, b, loss=0.0, delay_s=0.004, seed=1)
    wire.put(0.0, "b", a.send(0.0, ssd(1)))
    wire.run_until(0.5)
    assert [r.msg.seq for r in wire.inbox["b"]] == [1]
    assert isinstance(wire.inbox["a"][0].msg, Ack)
    s = a.stats()
    assert (s.acked, s.retries, a.pending) == (1, 0, 0)
    # two one-way delays, each rounded up to the 1 ms stepping of the wire
    assert s.rtt_samples_s[0] == pytest.approx(0.008, abs=2e-3)
    tx = [r for r in records if r["direction"] == "tx" and r["kind"] == "stand_on_data"]
    assert len(tx) == 1 and tx[0]["delivered"] is True and tx[0]["outcome"] == "acked"


def test_retry_budget_is_spent_then_given_up_with_records():
    records: list = []
    policy = RetryPolicy(spacing_s=SPACING_S, max_attempts=4, jitter_frac=0.0)
    a, b = cores(policy, records=records)
    wire = LossyWire(a, b, loss=1.0, delay_s=0.004, seed=1)
    wire.put(0.0, "b", a.send(0.0, ssd(1)))
    wire.run_until(1.0)
    s = a.stats()
    assert (s.retries, s.gave_up, s.acked, a.pending) == (3, 1, 0, 0)
    tx = [r for r in records if r["kind"] == "stand_on_data"]
    assert [r["attempt"] for r in tx] == [0, 1, 2, 3]
    assert all(r["delivered"] is False and r["outcome"] == "gave_up" for r in tx)
    # attempts exactly one spacing apart (no jitter), rounded to the 1 ms wire steps
    gaps = np.diff([r["t"] for r in tx])
    np.testing.assert_allclose(gaps, SPACING_S, atol=1.5e-3)


def test_an_ack_after_giving_up_still_gives_a_round_trip():
    """A link slower than the retries' span: every message is given up before its ACK
    comes. The late ACK is still a round trip (before, none was ever recorded, so a
    spacing set from the observed round trips never grew and every S_S went out
    max_attempts times)."""
    policy = RetryPolicy(spacing_s=SPACING_S, max_attempts=2, jitter_frac=0.0)
    a, b = cores(policy)
    one_way = 2.0 * SPACING_S + 0.05  # the ACK of the first attempt comes after the last
    wire = LossyWire(a, b, loss=0.0, delay_s=one_way, seed=1)
    wire.put(0.0, "b", a.send(0.0, ssd(1)))
    wire.run_until(1.0)
    s = a.stats()
    assert s.gave_up == 1 and s.acked == 0 and s.late_acks >= 1
    # the first attempt's ACK: two one-way delays (1 ms wire steps)
    assert min(s.rtt_samples_s) == pytest.approx(2.0 * one_way, abs=3e-3)


def test_jittered_spacing_stays_within_its_band():
    policy = RetryPolicy(spacing_s=0.1, max_attempts=15, jitter_frac=0.2)
    a, _ = cores(policy, seed=3)
    a.send(0.0, ssd(1))
    t, times = 0.0, []
    while a.pending:
        t = a.next_due_s()
        if a.due(t):
            times.append(t)
    gaps = np.diff([0.0, *times])
    assert len(gaps) == 14
    assert np.all(gaps >= 0.1 * 0.8 - 1e-12) and np.all(gaps <= 0.1 * 1.2 + 1e-12)
    assert np.std(gaps) > 0  # the jitter is there


def test_half_loss_both_ways_still_delivers_every_message_exactly_once():
    policy = RetryPolicy(spacing_s=SPACING_S, max_attempts=BUDGET, max_pending=64,
                         supersede=False)
    a, b = cores(policy, seed=5)
    wire = LossyWire(a, b, loss=LOSS, delay_s=0.005, seed=6)
    n = 300
    for i in range(n):  # one new message every 10 ms, interleaved with the retries
        wire.put(wire.t, "b", a.send(wire.t, ssd(i)))
        wire.run_until(0.01 * (i + 1))
    wire.run_until(0.01 * n + BUDGET * SPACING_S * 1.3)
    got = [r.msg.seq for r in wire.inbox["b"]]
    assert sorted(got) == list(range(n))  # all delivered, none twice
    s, r = a.stats(), b.stats()
    assert s.retries > 0 and r.duplicates > 0  # lost ACKs made real duplicates, suppressed
    assert s.acked + s.gave_up == n and a.pending == 0
    # a message is given up only when all 15 ACKs failed: (1 - 0.25)**15 = 1.3 % per message
    assert s.gave_up <= 0.05 * n


def test_new_message_supersedes_pending_of_its_kind():
    a, _ = cores(RetryPolicy(jitter_frac=0.0))
    a.send(0.0, ssd(1))
    a.send(0.0, Request(SO, 1, 0.0, ()))
    a.send(0.01, ssd(2))
    s = a.stats()
    assert (a.pending, s.superseded) == (2, 1)


def test_pending_queue_is_bounded_dropping_the_oldest():
    policy = RetryPolicy(jitter_frac=0.0, max_pending=3, supersede=False)
    records: list = []
    a, _ = cores(policy, records=records)
    for i in range(5):
        a.send(0.001 * i, ssd(i))
    assert a.pending == 3 and a.stats().queue_drops == 2
    dropped = [r["seq"] for r in records if r.get("outcome") == "dropped"]
    assert dropped == [0, 1]


def test_duplicate_is_acked_again_but_delivered_once():
    a, b = cores(RetryPolicy(jitter_frac=0.0))
    first = a.send(0.0, ssd(7))[0]
    retry = a.due(1.0)[0]  # the ACK of the first copy "was lost"
    msgs1, acks1 = b.receive(0.01, first)
    msgs2, acks2 = b.receive(1.01, retry)
    assert len(msgs1) == 1 and msgs2 == [] and len(acks1) == len(acks2) == 1
    assert b.stats().duplicates == 1
    # the sender learns from the ACK of the second copy and measures its own round trip
    a.receive(1.02, acks2[0])
    assert a.pending == 0 and a.stats().rtt_samples_s == pytest.approx((0.02,))


def test_heartbeats_and_acks_are_not_retried():
    a, _ = cores(RetryPolicy(jitter_frac=0.0))
    a.send(0.0, Heartbeat(SO, 1, 0.0))
    assert a.pending == 0 and a.due(10.0) == []
    with pytest.raises(ValueError, match="Ack cannot be sent reliably"):
        a.send(0.0, Ack(SO, 1, 0.0, MessageKind.REQUEST, 1), reliable=True)


def test_rejected_datagrams_are_counted_and_reported():
    records: list = []
    a, _ = cores(records=records)
    assert a.receive(0.0, b"\x00" * 10) == ([], [])
    assert a.stats().decode_errors == {"too_short": 1}
    assert records[-1]["kind"] == "rejected" and records[-1]["reason"] == "too_short"


def test_same_seed_same_retry_times():
    def run(seed: int) -> list[float]:
        a, _ = cores(RetryPolicy(max_attempts=6), seed=seed)
        a.send(0.0, ssd(1))
        times = []
        while a.pending:
            t = a.next_due_s()
            a.due(t)
            times.append(t)
        return times
    assert run(11) == run(11) and run(11) != run(12)


@pytest.mark.parametrize("kw, match", [
    ({"spacing_s": 0.0}, "spacing_s"), ({"max_attempts": 0}, "max_attempts"),
    ({"jitter_frac": 0.9}, "jitter_frac"), ({"max_pending": 0}, "max_pending"),
])
def test_bad_policy_is_named(kw, match):
    with pytest.raises(ValueError, match=match):
        RetryPolicy(**kw)


def test_advised_spacing_follows_tau_max_and_coherence():
    # 2 tau_max dominates at speed: f_D = 10 m/s / 0.125 m = 80 Hz, coherence 3.75 ms
    assert advised_spacing_s(0.03, 10.0) == pytest.approx(0.06)
    # slow: coherence 0.3 / f_D with f_D = 0.5 / 0.1249 = 4.0 Hz -> 75 ms
    lam = 299_792_458.0 / 2.4e9
    assert advised_spacing_s(0.01, 0.5) == pytest.approx(0.3 * lam / 0.5)
    assert advised_spacing_s(0.01, 0.0) == 1.0  # static channel: the cap
    with pytest.raises(ValueError, match="tau_max_s"):
        advised_spacing_s(math.nan, 1.0)


# ------------------------------------------------------------- UDP on loopback


def udp_pair(policy: RetryPolicy, peer_of_a=None, peer_of_b=None):
    """Two radios on ephemeral loopback ports; peers default to each other."""
    clock = time.monotonic
    a = UdpRadio(("127.0.0.1", 0), ("127.0.0.1", 9), trusting_codec(SO, GW),
                 clock, np.random.default_rng(1), policy)
    b = UdpRadio(("127.0.0.1", 0), ("127.0.0.1", 9), trusting_codec(GW, SO),
                 clock, np.random.default_rng(2), policy)
    a.peer_addr = peer_of_a or b.local_addr
    b.peer_addr = peer_of_b or a.local_addr
    return a, b


class LossyRelay:
    """Test relay on loopback that drops each datagram with probability ``loss`` (seeded)."""

    def __init__(self, loss: float, seed: int):
        self.rng = np.random.default_rng(seed)
        self.loss = loss
        self.socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
        for s in self.socks:
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
        self.targets: list[tuple[str, int]] = []  # socket i forwards to targets[i]

    def addr(self, i: int) -> tuple[str, int]:
        return self.socks[i].getsockname()

    def pump(self) -> None:
        for i, s in enumerate(self.socks):
            while True:
                try:
                    data = s.recv(4096)
                except BlockingIOError:
                    break
                if self.rng.random() >= self.loss:
                    s.sendto(data, self.targets[i])

    def close(self) -> None:
        for s in self.socks:
            s.close()


def test_udp_radios_exchange_request_and_answer():
    a, b = udp_pair(RetryPolicy(spacing_s=0.05))
    with a, b:
        b.send(Request(GW, 1, 0.0, (1.0, 2.0)))
        deadline = time.monotonic() + 2.0
        got_a: list[Received] = []
        got_b: list[Received] = []
        while time.monotonic() < deadline and not (
                got_a and a.core.pending == 0 and b.core.pending == 0):
            for r in a.poll():
                got_a.append(r)
                if isinstance(r.msg, Request):
                    a.send(ssd(1, 0.0))
            got_b.extend(b.poll())
            time.sleep(0.001)
        kinds_b = {type(r.msg) for r in got_b}
        assert isinstance(got_a[0].msg, Request) and got_a[0].msg.schedule_s == (1.0, 2.0)
        assert StandOnData in kinds_b and Ack in kinds_b
        assert a.stats().acked == 1 and b.stats().acked == 1
        assert got_a[0].addr == b.local_addr


def test_udp_radio_under_half_loss_delivers_within_budget():
    relay = LossyRelay(LOSS, seed=9)
    policy = RetryPolicy(spacing_s=0.02, max_attempts=BUDGET, max_pending=64, supersede=False)
    a, b = udp_pair(policy, peer_of_a=relay.addr(0), peer_of_b=relay.addr(1))
    relay.targets = [b.local_addr, a.local_addr]
    n = 60
    try:
        seqs: list[int] = []
        start = time.monotonic()
        sent = 0
        while time.monotonic() - start < 10.0:
            if sent < n and time.monotonic() - start > 0.005 * sent:
                a.send(ssd(sent))
                sent += 1
            a.poll()
            relay.pump()
            seqs.extend(r.msg.seq for r in b.poll())
            relay.pump()
            if sent == n and a.core.pending == 0:
                break
            time.sleep(0.0005)
        assert sorted(seqs) == list(range(n))
        s = a.stats()
        assert s.retries > 0 and s.acked + s.gave_up == n
    finally:
        relay.close()
        a.close()
        b.close()


def test_udp_poll_survives_garbage_and_oversized_datagrams():
    a, b = udp_pair(RetryPolicy())
    with a, b, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as junk:
        for payload in (b"", b"x" * 5, bytes(2000), b"\xff" * 1472):
            junk.sendto(payload, a.local_addr)
        time.sleep(0.05)
        assert a.poll() == []
        errors = a.stats().decode_errors
        assert sum(errors.values()) == 4 and errors["too_long"] == 1


def test_udp_send_to_a_closed_port_does_not_raise():
    a, _b = udp_pair(RetryPolicy(spacing_s=0.01, max_attempts=3), peer_of_a=("127.0.0.1", 9))
    with a, _b:
        a.send(ssd(1))
        for _ in range(10):
            a.poll()
            time.sleep(0.01)
        assert a.stats().datagrams_sent >= 3


# ----------------------------------------- stateful: an adversarial network in between


class RadioPairMachine(RuleBasedStateMachine):
    """A network that drops, duplicates, reorders and replays datagrams at will.

    Invariants: the application never sees a message twice; an acknowledged message was
    delivered or superseded by a newer one applied; the sender's memory stays bounded.
    """

    def __init__(self) -> None:
        super().__init__()
        policy = RetryPolicy(spacing_s=0.05, max_attempts=5, max_pending=4, supersede=False,
                             dedup_memory=64)
        self.a, self.b = cores(policy, seed=0)
        self.t = 0.0
        self.to_b: list[bytes] = []
        self.to_a: list[bytes] = []
        self.history: list[bytes] = []
        self.next_seq = 0
        self.delivered: list[int] = []

    @rule()
    def send(self) -> None:
        self.to_b += self.a.send(self.t, ssd(self.next_seq, self.t))
        self.next_seq += 1

    @rule(dt=st.floats(0.0, 0.2))
    def advance(self, dt: float) -> None:
        self.t += dt
        self.to_b += self.a.due(self.t)

    @rule(data=st.data())
    def deliver_to_b(self, data) -> None:
        if self.to_b:
            i = data.draw(st.integers(0, len(self.to_b) - 1))  # any order
            d = self.to_b.pop(i)
            self.history.append(d)
            msgs, acks = self.b.receive(self.t, d)
            self.delivered += [r.msg.seq for r in msgs]
            self.to_a += acks

    @rule(data=st.data())
    def deliver_to_a(self, data) -> None:
        if self.to_a:
            i = data.draw(st.integers(0, len(self.to_a) - 1))
            self.a.receive(self.t, self.to_a.pop(i))

    @rule(data=st.data())
    def drop(self, data) -> None:
        queue = data.draw(st.sampled_from([self.to_a, self.to_b]))
        if queue:
            queue.pop(data.draw(st.integers(0, len(queue) - 1)))

    @rule(data=st.data())
    def replay_old(self, data) -> None:
        if self.history:
            d = data.draw(st.sampled_from(self.history))
            msgs, _ = self.b.receive(self.t, d)
            self.delivered += [r.msg.seq for r in msgs]

    @invariant()
    def never_twice(self) -> None:
        assert len(self.delivered) == len(set(self.delivered))

    @invariant()
    def acked_were_delivered(self) -> None:
        # An ACK answers a delivered message, or an S_S older than one already applied,
        # which is acknowledged (so the sender stops) but never applied (monotone data).
        assert self.a.stats().acked <= len(self.delivered) + self.b.stats().older_data

    @invariant()
    def bounded(self) -> None:
        assert self.a.pending <= 4


TestRadioPair = RadioPairMachine.TestCase
TestRadioPair.settings = settings(max_examples=100, stateful_step_count=50, deadline=None)


def test_abandon_pending_reports_every_transmission():
    records: list = []
    a, _ = cores(RetryPolicy(jitter_frac=0.0), records=records)
    a.send(0.0, ssd(1))
    a.due(1.0)
    assert a.abandon_pending() == 1 and a.pending == 0
    tx = [r for r in records if r["kind"] == "stand_on_data"]
    assert [(r["attempt"], r["outcome"], r["delivered"]) for r in tx] == [
        (0, "unresolved", None), (1, "unresolved", None)]
