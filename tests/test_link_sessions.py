"""Inter-agent sessions (wire version 2): per-boot session keys, the handshake that admits a
new session of the peer, one replay window per session, monotone S_S, the Degraded message.

The attacks of issue 13 on the pure codec and radio core; the same attacks against real
processes are in test_link_attacks.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from onboard.link.crypto import LinkKeys
from onboard.link.messages import (
    Codec,
    DecodeError,
    Degraded,
    Heartbeat,
    StandOnData,
)
from onboard.runtime.radio import RadioCore, RetryPolicy, new_session_id

PSK = bytes(range(3, 35))
SO, GW = 1, 2
MISSION = "relay@1765630000.0"


def codec(local: int, peer: int, session: int, seed: int, mission: str = MISSION,
          **kw) -> Codec:
    return Codec(LinkKeys.from_psk(PSK, local, peer, mission), session_id=session,
                 rng=np.random.default_rng(seed), **kw)


def exchange(a: Codec, b: Codec, t0: float = 0.0, rounds: int = 10) -> float:
    """Let the two codecs trade their Hellos (lossless, in order); returns the time."""
    t = t0
    for _ in range(rounds):
        for src, dst in ((a, b), (b, a)):
            for data in src.hellos(t):
                dst.decode(data, t)
        t += 0.25
    return t


def test_handshake_confirms_both_sessions_and_then_data_flows():
    a, b = codec(SO, GW, 0xA1, 1), codec(GW, SO, 0xB2, 2)
    assert not b.decode(a.encode(Heartbeat(SO, 1, 0.0)), 0.0).ok  # no handshake yet
    assert b.error_counts["unverified_session"] == 1
    exchange(a, b)
    assert a.peer_session == 0xB2 and b.peer_session == 0xA1
    res = b.decode(a.encode(Heartbeat(SO, 2, 3.0)), 3.0)
    assert res.ok and res.session == 0xA1 and res.msg.seq == 2


def test_restart_with_the_clock_one_hour_back_reuses_no_nonce_and_is_not_locked_out():
    """Issue 13, items 2 and 3: the second boot's clock is 1 h behind the first's."""
    rx = codec(GW, SO, new_session_id(), 3)
    seen: set[tuple[int, int]] = set()  # (session, counter): the session picks the key
    for boot, t0 in ((1, 3600.0), (2, 0.0)):  # t0: the sender's clock at boot
        tx = codec(SO, GW, new_session_id(), 10 + boot)
        t = exchange(tx, rx, t0)
        assert rx.peer_session == tx.session_id
        for k in range(500):
            data = tx.encode(Heartbeat(SO, k, t + 0.01 * k))
            res = rx.decode(data, t + 0.01 * k)
            assert res.ok, (boot, k, res.error)  # 500 of 500 accepted: no lock-out
            pair = (res.session, res.counter)
            assert pair not in seen  # no (key, nonce) pair of boot 1 again in boot 2
            seen.add(pair)
    assert rx.error_counts["replay"] == 0


def test_datagram_recorded_in_an_earlier_session_is_rejected():
    rx = codec(GW, SO, 0xB2, 4)
    boot1 = codec(SO, GW, 0x1001, 5)
    exchange(boot1, rx)
    recorded = [boot1.encode(Heartbeat(SO, k, 1.0 + k)) for k in range(5)]
    assert all(rx.decode(d, 1.0).ok for d in recorded[:2])
    boot2 = codec(SO, GW, 0x2002, 6)
    t = exchange(boot2, rx, 10.0)
    assert rx.peer_session == 0x2002
    # The last three were never delivered (fresh counters for the old session's window),
    # the first two are replays: none of them gets through, and the genuine sender does.
    results = [rx.decode(d, t) for d in recorded]
    assert [r.ok for r in results] == [False] * 5
    assert {r.error for r in results} == {DecodeError.UNVERIFIED_SESSION}
    exchange(boot2, rx, t)  # the challenges the replays caused go unanswered
    assert rx.peer_session == 0x2002
    assert rx.decode(boot2.encode(Heartbeat(SO, 9, t)), t).ok


def test_a_restarted_receiver_does_not_take_a_recording_of_the_previous_flight():
    """Both restarted: a recording of the sender's old boot reaches the new receiver first.
    The old session cannot answer the challenge, the genuine new one can."""
    old_tx, old_rx = codec(SO, GW, 0x1001, 7), codec(GW, SO, 0xB1, 8)
    exchange(old_tx, old_rx)
    recorded = [old_tx.encode(Heartbeat(SO, k, float(k))) for k in range(20)]
    new_rx, new_tx = codec(GW, SO, 0xB2, 9), codec(SO, GW, 0x2002, 10)
    assert not any(new_rx.decode(d, 0.0).ok for d in recorded)
    for data in new_rx.hellos(0.0):  # its challenge to the old session: nobody answers
        assert data
    t = exchange(new_tx, new_rx, 1.0)
    assert new_rx.peer_session == 0x2002
    assert new_rx.decode(new_tx.encode(Heartbeat(SO, 1, t)), t).ok
    assert not any(new_rx.decode(d, t).ok for d in recorded)


def test_datagrams_of_another_mission_fail_authentication():
    rx = codec(GW, SO, 0xB2, 11)
    other = codec(SO, GW, 0xA1, 12, mission="relay@1765000000.0")
    for data in other.hellos(0.0):
        assert rx.decode(data, 0.0).error is DecodeError.AUTH_FAILED
    assert rx.decode(other.encode(Heartbeat(SO, 1, 0.0)), 0.0).error is DecodeError.AUTH_FAILED
    exchange(other, rx)
    assert rx.peer_session is None


def test_a_forger_without_the_key_cannot_open_a_session():
    rx = codec(GW, SO, 0xB2, 13)
    forger = Codec(LinkKeys.from_psk(bytes(range(9, 41)), SO, GW, MISSION), session_id=0xA1,
                   rng=np.random.default_rng(14))
    exchange(forger, rx)
    assert rx.peer_session is None and rx.error_counts["auth_failed"] > 0


def test_each_session_has_its_own_replay_window():
    """A counter used in one session is fresh in another (the session keys differ), and a
    replay stays a replay in its own session."""
    rx = codec(GW, SO, 0xB2, 15)
    s1, s2 = codec(SO, GW, 0x11, 16), codec(SO, GW, 0x22, 17)
    exchange(s1, rx)
    d1 = s1.encode(Heartbeat(SO, 1, 0.0))
    assert rx.decode(d1, 0.0).ok and rx.decode(d1, 0.0).error is DecodeError.REPLAY
    exchange(s2, rx, 1.0)
    d2 = s2.encode(Heartbeat(SO, 1, 0.0))
    assert s1.next_counter >= 1 and rx.decode(d2, 3.0).ok
    assert rx.decode(d2, 3.0).error is DecodeError.REPLAY


def test_stale_send_times_are_refused_with_max_clock_offset():
    a = codec(SO, GW, 0xA1, 18, max_clock_offset_s=0.5)
    b = codec(GW, SO, 0xB2, 19, max_clock_offset_s=0.5)
    t = exchange(a, b, 100.0)
    assert b.decode(a.encode(Heartbeat(SO, 1, t - 0.4)), t).ok
    assert b.decode(a.encode(Heartbeat(SO, 2, t - 0.6)), t).error is DecodeError.STALE


def test_session_ids_are_random_64_bit_and_never_zero():
    ids = {new_session_id() for _ in range(1000)}
    assert len(ids) == 1000 and 0 not in ids and max(ids) < 2**64
    assert max(ids) > 2**60  # 64 bits drawn, not a small counter
    with pytest.raises(ValueError, match="session_id"):
        codec(SO, GW, 0, 1)


# ---------------------------------------------------------------- monotone data, Degraded


def radio_pair(records: list | None = None) -> tuple[RadioCore, RadioCore]:
    a, b = codec(SO, GW, 0xA1, 20), codec(GW, SO, 0xB2, 21)
    exchange(a, b)
    policy = RetryPolicy(jitter_frac=0.0)
    return RadioCore(a, policy), RadioCore(b, policy, on_packet=records.append
                                            if records is not None else None)


def ssd(seq: int, t: float, x_m: float) -> StandOnData:
    return StandOnData(SO, seq, t, [x_m, 0.0, 2.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0])


def test_a_delayed_older_stand_on_data_is_not_applied():
    """Issue 13, item 4: an S_S withheld 1.5 s arrives after its successor was applied."""
    records: list = []
    so, gw = radio_pair(records)
    older = so.send(10.0, ssd(7, 10.0, 1.0))[0]
    newer = so.send(11.0, ssd(8, 11.0, 2.0))[0]
    got, acks = gw.receive(11.05, newer)
    assert [r.msg.seq for r in got] == [8] and len(acks) == 1
    got, acks = gw.receive(11.5, older)  # 1.5 s late
    assert got == [] and len(acks) == 1  # ACKed (the sender stops retrying), not applied
    assert gw.stats().older_data == 1
    assert any(r.get("older_than_applied") for r in records if r["direction"] == "rx")
    got, _ = gw.receive(12.0, so.send(12.0, ssd(9, 12.0, 3.0))[0])
    assert [r.msg.seq for r in got] == [9]  # newer data still flows


def test_degraded_peer_is_a_blackout_from_then_on():
    so, gw = radio_pair()
    for data in so.send(5.0, Degraded(SO, 0, 5.0, reason=4)):
        assert gw.receive(5.0, data) == ([], [])
    assert gw.peer_degraded and gw.stats().peer_degraded
    for k, data in enumerate([so.send(6.0, ssd(1, 6.0, 0.0))[0],
                              so.send(6.1, Heartbeat(SO, 2, 6.1))[0]]):
        got, acks = gw.receive(6.2 + k, data)
        assert got == [] and acks == []  # neither delivered nor ACKed
    assert gw.codec.error_counts["peer_degraded"] == 2


def test_a_codec_without_rng_admits_no_new_session_and_does_not_raise():
    rx = Codec(LinkKeys.from_psk(PSK, GW, SO, MISSION), session_id=0xB2)
    tx = codec(SO, GW, 0xA1, 22)
    exchange(tx, rx)
    assert rx.peer_session is None and rx.error_counts["unverified_session"] > 0
