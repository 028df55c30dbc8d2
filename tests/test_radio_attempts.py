"""The bench radio reports each of its own attempts (issue 15): the give-way's estimator D
learns from every request and reliable datagram, not from round trips only."""

from __future__ import annotations

import numpy as np

from onboard.config.channels import load_channel
from onboard.link.crypto import LinkKeys
from onboard.link.messages import Codec, Request, StandOnData
from onboard.runtime.radio import RadioCore, RetryPolicy
from onboard.units.delay import DelayEstimator
from onboard.units.interfaces import LinkAttempt

PSK = bytes(range(3, 35))


def pair() -> tuple[RadioCore, RadioCore]:
    out = []
    for a, b in ((1, 2), (2, 1)):
        c = Codec(LinkKeys.from_psk(PSK, a, b), session_id=a)
        c.trust_peer_session(b)
        out.append(RadioCore(c, RetryPolicy(spacing_s=0.05, jitter_frac=0.0)))
    return out[0], out[1]


def exchange(so: RadioCore, gw: RadioCore, t: float, seq: int, lost: bool, d_s: float = 0.01):
    """One give-way request at ``t`` (lost, or answered by an S_S after ``2 d_s``)."""
    req = gw.send(t, Request(2, seq, t, [t + 1.0]), reliable=False)
    if lost:
        return
    for d in req:
        for r in so.receive(t + d_s, d)[0]:
            reply = StandOnData(1, seq, t + d_s, [0, 0, 5], [0, 0, 0], [0, 0, 0],
                                reply_to=r.msg.seq)
            for x in so.send(t + d_s, reply):
                for a in gw.receive(t + 2 * d_s, x)[1]:
                    so.receive(t + 3 * d_s, a)


def test_requests_and_reliable_attempts_are_reported():
    so, gw = pair()
    exchange(so, gw, 0.0, 1, lost=False)
    exchange(so, gw, 1.0, 2, lost=True)
    exchange(so, gw, 2.0, 3, lost=False)  # request 2 went out unanswered: lost
    got = gw.take_attempts()
    assert [(a.t_s, a.lost) for a in got] == [(0.0, False), (1.0, True), (2.0, False)]
    assert got[1].delay_s is None
    assert [round(a.delay_s, 12) for a in (got[0], got[2])] == [0.01, 0.01]
    assert gw.take_attempts() == []
    # the stand-on's S_S were ACKed: each its own attempt, delivered, half the round trip
    got = so.take_attempts()
    assert [(a.t_s, a.lost) for a in got] == [(0.01, False), (2.01, False)]
    assert all(abs(a.delay_s - 0.01) < 1e-12 for a in got)


def test_an_unanswered_request_times_out_as_lost():
    so, gw = pair()
    exchange(so, gw, 0.0, 1, lost=True)
    gw.due(4.0)
    assert gw.take_attempts() == []
    gw.due(5.5)
    assert gw.take_attempts() == [LinkAttempt(0.0, True)]


def test_the_bench_estimator_follows_a_link_that_degrades_and_recovers():
    """Requests through a wire whose loss rises to 30 % and falls back: D's bound grows
    from the attempts the radio reports alone, and comes back once the losses are
    forgotten (without the reports it would stay at the file's value)."""
    params = load_channel("default")
    est = DelayEstimator(params)
    so, gw = pair()
    rng = np.random.default_rng(5)
    taus = {}
    for k in range(840):  # a request every 0.5 s for 420 s
        t = 0.5 * k
        loss = 0.3 if 60.0 <= t < 120.0 else 0.0
        exchange(so, gw, t, k + 1, lost=bool(rng.random() < loss))
        for a in gw.take_attempts():
            est.observe_attempt(a.t_s, a.lost, 50.0)
        tau = est.estimate(t, 50.0, 5.0).tau_max_s
        taus[t] = tau
    base = taus[50.0]
    assert base < 0.005  # the file's 4.4 ms at 50 m
    assert taus[119.5] >= 3.0 * base
    # forget_s 60 s: the 60 s of losses fade below the prior's weight within 4 minutes
    assert taus[419.5] <= 1.5 * base
