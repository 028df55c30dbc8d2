"""The article's message flow (issue 15, method.md section 8) against the thesis' flow.

A request carries the next communication times; the stand-on sends ``S_S`` at them unasked;
the give-way asks again only when the next time is too late for its schedule or its
``S_S`` is overdue by one answer bound. Driven in process (tests/test_control_unit.py's
exchange) and in the lockstep, where the two flows are compared on the same run.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from test_control_unit import DT_S, _exchange, _units

from onboard.config.scenarios import ScenarioError, apply_overrides, load_scenario
from onboard.link.messages import Request, StandOnData
from onboard.units.events import EventType
from onboard.units.giveway import GiveWayUnit, giveway_step
from onboard.units.interfaces import ClockStep, LinkAttempt, LocalState
from onboard.units.standon import SCHEDULE_CLOCK_STEP_S, standon_init, standon_step


def _recorded(units, t_end, drop=lambda t, msg: False):
    """``_exchange`` with every message sent kept as ``(t_send, msg, dropped)``."""
    sent = []

    def keep(t, msg):
        lost = drop(t, msg)
        sent.append((t, msg, lost))
        return lost

    outs, _ = _exchange(units, t_end, drop=keep)
    return outs, sent


def _requests(sent):
    return [m for _, m, _ in sent if isinstance(m, Request)]


def _schedule_units(**over):
    return _units(**{"messages.flow": "schedule", **over})


def test_a_request_schedules_the_times_the_stand_on_then_sends_at_unasked():
    units = _schedule_units()
    n = units["give_way"].cfg.schedule_entries
    assert n == 4
    _, sent = _recorded(units, 30.0)
    scheduled = [r for r in _requests(sent) if r.schedule_s]
    assert scheduled, "no request carried a schedule"
    for r in scheduled:
        assert 1 <= len(r.schedule_s) <= n
        assert all(b > a for a, b in itertools.pairwise((r.t_send_s, *r.schedule_s)))
    # Every scheduled S_S answers one time of one request (reply_to = seq + j) and leaves
    # once that time has come: here both units share a clock and the request takes a step.
    times = {r.seq + j: (t_c, r.t_send_s) for r in scheduled
             for j, t_c in enumerate(r.schedule_s, start=1)}
    unasked = [(t, m) for t, m, _ in sent if isinstance(m, StandOnData) and m.reply_to in times]
    assert len(unasked) >= 5
    for t, m in unasked:
        t_c, _ = times[m.reply_to]
        assert t_c + DT_S - 1e-9 <= t <= t_c + 2 * DT_S + 1e-9, (t, t_c)
    # ... and the give-way builds its set from them: [t_c, t_rx] like a reply's.
    assert len(_requests(sent)) < len([m for _, m, _ in sent if isinstance(m, StandOnData)])


def test_the_request_flow_schedules_nothing_and_asks_for_every_answer():
    units = _units(**{"messages.flow": "request"})
    assert units["give_way"].cfg.schedule_entries == 0
    _, sent = _recorded(units, 30.0)
    reqs = _requests(sent)
    assert reqs and all(r.schedule_s == () for r in reqs)
    answers = [m for _, m, _ in sent if isinstance(m, StandOnData) and m.reply_to]
    assert {m.reply_to for m in answers} <= {r.seq for r in reqs}


def test_fewer_datagrams_with_the_schedule_on_the_same_encounter():
    counts = {}
    for flow in ("schedule", "request"):
        _, sent = _recorded(_units(**{"messages.flow": flow}), 30.0)
        counts[flow] = len(sent)
    assert counts["schedule"] < counts["request"], counts


def test_a_lost_scheduled_answer_is_asked_for_once_it_is_overdue():
    units = _schedule_units()
    asked = set()

    def drop(t, msg):
        if isinstance(msg, Request):
            asked.add(msg.seq)
            return False
        # every unasked S_S is lost (replies to requests and pushes get through)
        return isinstance(msg, StandOnData) and msg.reply_to not in asked and msg.reply_to != 0

    gw, due_at = units["give_way"], {}
    step = gw.step

    def recording(t, local, inbox):
        before = gw.state.schedule  # the schedule the step's request decision starts from
        out = step(t, local, inbox)
        due_at[round(t / DT_S)] = (before, gw.state.schedule)
        return out

    gw.step = recording
    outs, sent = _recorded(units, 20.0, drop)
    reqs = [(t, e.details) for t, o in outs for e in o.events if e.type == EventType.REQUEST]
    lost = [(t, d) for t, d in reqs if d["cause"] == "schedule_lost"]
    assert lost, "no request for a lost scheduled answer"
    sched = {r.seq + j: t_c for r in _requests(sent) for j, t_c in enumerate(r.schedule_s, 1)}
    dropped = sorted(sched[m.reply_to] for _, m, gone in sent
                     if gone and isinstance(m, StandOnData) and m.reply_to in sched)
    for t, d in lost:
        assert d["retry"] is True
        # The newest scheduled time before it passed at least one answer bound ago.
        t_c = max(x for x in dropped if x <= t)
        assert t >= t_c + d["answer_s"] - 1e-9, (t, t_c, d["answer_s"])
        # ... and no later than the request flow would have asked: at the schedule's own
        # request time, once the answer is overdue (one step of slack for the step grid).
        k = round(t / DT_S)
        prev = due_at[k - 1][1]
        assert t - DT_S < max(t_c + d["answer_s"], prev.t_request_s) + 1e-9, (t, t_c)
    # Safety never rested on the lost answers: no t_k without a verified contingency.
    assert not any(e.type == EventType.NO_VERIFIED_CONTINGENCY for _, o in outs
                   for e in o.events)


def _armed_state(units, t_c, t_req):
    """The give-way's state at its start with one scheduled time ``t_c`` (reply_to 9)."""
    import dataclasses

    gw: GiveWayUnit = units["give_way"]
    return dataclasses.replace(gw.state, armed=((9, t_c, t_req),), seq=9,
                               requests=((8, t_req),), outstanding=False)


def _answer_to_armed(reply_to, t_rx):
    """The give-way armed for 5.0 by request 8 (sent at 4.0), stepped at ``t_rx`` with
    an ``S_S`` for ``reply_to`` received then: (gw unit, state before, state, output)."""
    from types import SimpleNamespace

    units = _schedule_units()
    gw, so = units["give_way"], units["stand_on"]
    st = _armed_state(units, 5.0, 4.0)
    w_s = so.cfg.desired
    msg = StandOnData(sender_id=so.cfg.agent_id, seq=3, t_send_s=t_rx - 0.01,
                      p_m=w_s.eval(t_rx), v_mps=w_s.eval(t_rx, 1), a_mps2=[0, 0, 0],
                      reply_to=reply_to)
    local = LocalState(gw.cfg.desired.eval(t_rx), gw.cfg.desired.eval(t_rx, 1))
    new, out = giveway_step(gw.cfg, st, t_rx, local, [SimpleNamespace(msg=msg, t_rx_s=t_rx)])
    return gw, st, new, out


@pytest.mark.parametrize("t_rx, used", [(4.5, False), (5.02, True)])
def test_an_unasked_answer_counts_from_its_scheduled_time_and_not_before_it(t_rx, used):
    gw, _, new, out = _answer_to_armed(9, t_rx)
    rec = [e for e in out.events if e.type == EventType.RECEPTION]
    assert rec and rec[0].details["used_for_set"] is used
    if used:
        # The set grows from the scheduled time less the clocks' drift over the 1 s the
        # stand-on counted and a clock step too small for it to see.
        drift, step = gw.cfg.clock.drift_max, gw.cfg.schedule_clock_step_s
        assert step == SCHEDULE_CLOCK_STEP_S
        assert new.sample.t_lo_s == pytest.approx(5.0 - drift * 1.0 - step, abs=1e-12)
        assert new.sample.t_hi_s == t_rx
    else:
        # A stand-on clock running fast sent it early: its data may be older than 5.0.
        assert new.sample.t_lo_s < 4.0


@pytest.mark.parametrize("reply_to, t_rx, rtt", [(9, 5.02, None), (8, 4.09, 0.09)])
def test_only_an_asked_for_answer_is_a_round_trip(reply_to, t_rx, rtt):
    """A scheduled S_S (reply_to 9, due at 5.0) left at its time, not at the request's:
    counted as a round trip from 5.0 it said 20 ms, and the answer bound of the next real
    request stayed under the bench's 40-120-ms round trips (false reactive changes). The
    answer to request 8, sent at 4.0, is one."""
    _, st, new, out = _answer_to_armed(reply_to, t_rx)
    assert [e.details["used_for_set"] for e in out.events
            if e.type == EventType.RECEPTION] == [True]
    if rtt is None:
        assert new.rtts_s == st.rtts_s == ()
    else:
        assert new.rtts_s == pytest.approx((rtt,), abs=1e-9)


def _req(seq, t_send, schedule):
    return Request(sender_id=2, seq=seq, t_send_s=t_send, schedule_s=schedule)


def _standon_run(units, inbox_at, t_end):
    so = units["stand_on"]
    st = standon_init(so.cfg)
    sent = []
    for k in range(int(round(t_end / DT_S)) + 1):
        t = k * DT_S
        p = so.cfg.desired.eval(t)
        st, out = standon_step(so.cfg, st, t, LocalState(p, so.cfg.desired.eval(t, 1)),
                               inbox_at.get(k, []))
        sent += [(t, m) for m in out.outbox]
    return st, sent


def test_the_stand_on_sends_at_delays_after_the_request_and_ignores_an_older_one():
    from types import SimpleNamespace

    units = _schedule_units()
    # A request sent at 1.0 (give-way clock) that arrives at 1.2 (own clock, 0.2 s ahead
    # plus its delay): its times 2.0 and 3.0 are 1.0 and 2.0 s after it, so 2.2 and 3.2 here.
    new = SimpleNamespace(msg=_req(10, 1.0, (2.0, 3.0)), t_rx_s=1.2)
    old = SimpleNamespace(msg=_req(4, 0.5, (1.5,)), t_rx_s=1.4)  # reordered: arrives later
    _, sent = _standon_run(units, {60: [new], 70: [old]}, 4.0)
    unasked = [(t, m.reply_to) for t, m in sent if m.reply_to in (11, 12, 5)]
    assert [r for _, r in unasked] == [11, 12]
    assert [t for t, _ in unasked] == pytest.approx([2.2, 3.2], abs=1e-9)
    # the older request is still answered at once
    assert [m.reply_to for _, m in sent].count(4) == 1


def test_times_due_together_send_one_answer_the_newest():
    from types import SimpleNamespace

    units = _schedule_units()
    # Three times already past on arrival (a stalled step): one S_S, for the newest.
    late = SimpleNamespace(msg=_req(20, 1.0, (1.02, 1.04, 1.06, 3.0)), t_rx_s=1.0)
    st, sent = _standon_run(units, {55: [late]}, 2.0)
    unasked = [m.reply_to for _, m in sent if m.reply_to in (21, 22, 23, 24)]
    assert unasked == [23]
    assert [e[0] for e in st.armed] == [24]


@pytest.mark.parametrize("jump_s", [0.5, -0.5, 0.003])
def test_a_reported_step_of_the_stand_on_clock_cancels_its_schedule_and_says_so(jump_s):
    from types import SimpleNamespace

    units = _schedule_units()
    so = units["stand_on"]
    st = standon_init(so.cfg)
    req = SimpleNamespace(msg=_req(30, 1.0, (2.0, 3.0)), t_rx_s=1.0)
    sent, events = [], []
    for k in range(200):
        # The stand-on's clock steps at step 75 (a clock_offset fault); its shell says so.
        t = k * DT_S + (jump_s if k >= 75 else 0.0)
        inbox = [req] if k == 50 else [ClockStep(t, jump_s)] if k == 75 else []
        p = so.cfg.desired.eval(t)
        st, out = standon_step(so.cfg, st, t, LocalState(p, so.cfg.desired.eval(t, 1)), inbox)
        sent += [m.reply_to for m in out.outbox]
        events += [e for e in out.events if e.type == EventType.CLOCK_STEP]
    assert 31 not in sent and 32 not in sent  # neither time is served on the stepped clock
    assert len(events) == 1 and events[0].details["schedule_cancelled"] == 2
    assert events[0].details["jump_s"] == pytest.approx(jump_s)


def test_late_steps_are_not_clock_steps_the_schedule_is_served():
    """A loaded companion's loop runs late (0.05-0.3 s between steps): both clocks moved
    alike, so the schedule stands (on the bench, every overrun used to cancel it)."""
    from types import SimpleNamespace

    units = _schedule_units()
    so = units["stand_on"]
    st = standon_init(so.cfg)
    req = SimpleNamespace(msg=_req(40, 1.0, (2.0, 3.0)), t_rx_s=1.0)
    times = [k * DT_S for k in range(51)] + [1.05, 1.35, 1.4, 1.9, 2.25, 2.3, 3.1, 3.2]
    sent, events = [], []
    for t in times:
        p = so.cfg.desired.eval(t)
        st, out = standon_step(so.cfg, st, t, LocalState(p, so.cfg.desired.eval(t, 1)),
                               [req] if t == 1.0 else [])
        sent += [(t, m.reply_to) for m in out.outbox]
        events += [e for e in out.events if e.type == EventType.CLOCK_STEP]
    assert not events
    assert [(t, r) for t, r in sent if r in (41, 42)] == [(2.25, 41), (3.1, 42)]


def test_the_stand_on_estimator_learns_lost_attempts_and_spaces_its_resends():
    units = _schedule_units()
    cfg = units["stand_on"].cfg
    assert cfg.delay is not None and cfg.delay_distance_m == pytest.approx(
        load_scenario("relay").separation.s_max_m)

    def tau_after(lost_share):
        st = standon_init(cfg)
        rng = np.random.default_rng(3)
        out = None
        for k in range(400):
            t = 0.05 * k
            reps = [LinkAttempt(t, bool(rng.uniform() < lost_share))]
            p = cfg.desired.eval(t)
            st, out = standon_step(cfg, st, t, LocalState(p, cfg.desired.eval(t, 1)), reps)
        return out.delay_estimate.tau_max_s

    clean, lossy = tau_after(0.0), tau_after(0.6)
    assert math.isfinite(clean) and clean > 0.0
    assert lossy > 2.0 * clean


def test_a_bad_messages_table_is_refused_naming_the_field():
    base = load_scenario("relay")
    with pytest.raises(ScenarioError, match="messages.flow"):
        apply_overrides(base, {"messages.flow": "broadcast"})
    with pytest.raises(ScenarioError, match="messages.schedule_entries"):
        apply_overrides(base, {"messages.schedule_entries": 0})
    with pytest.raises(ScenarioError, match="messages"):
        apply_overrides(base, {"messages.period_s": 1.0})
    assert base.messages.flow == "schedule"
