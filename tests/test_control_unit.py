"""Control units A_S and A_G: the contract over every unit, pure step vs class, event timing.

The units are built from the shipped relay scenario (sim_bridge.lockstep.build_units) and
driven here in process with an explicit, seeded message exchange, so every assertion is on
the units themselves (no simulator loop in between).
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from types import SimpleNamespace

import numpy as np
import pytest

from onboard.config.channels import load_channel
from onboard.config.scenarios import apply_overrides, load_scenario
from onboard.link.messages import Request, StandOnData
from onboard.units.baselines import IdealGiveWayUnit, PeriodicGiveWayUnit
from onboard.units.build import build_units
from onboard.units.events import EventType, min_inter_event_time
from onboard.units.giveway import GiveWayUnit, giveway_init, giveway_step
from onboard.units.interfaces import ControlUnit, FixedDelay, LocalState, StepOutput, _tau
from onboard.units.prediction import predict
from onboard.units.standon import MAX_SEGMENTS_SENT, standon_init, standon_step

TRACK_M = 0.15  # the controller's stated bound (onboard.control.controller.TRACKING_ERROR_BOUND_M)
DT_S = 0.02  # 50 Hz control in these in-process runs


def _units(baseline="event", **over):
    scen = apply_overrides(load_scenario("relay"), {"control_hz": 50, **over})
    return build_units(scen, baseline, load_channel(scen.channel.file), TRACK_M)


def _local(unit_traj, t, peer_traj=None):
    p = unit_traj.eval(t)
    peer = {} if peer_traj is None else {
        "peer_p_m": peer_traj.eval(t), "peer_v_mps": peer_traj.eval(t, 1),
        "peer_trajectory": peer_traj}
    return LocalState(p, unit_traj.eval(t, 1), **peer)


def _exchange(units, t_end, drop=lambda t, msg: False, delay_steps=1):
    """Step both units with a delay of ``delay_steps`` control steps and a drop rule.

    Returns the give-way's outputs (t, StepOutput) and the stand-on's trajectories.
    """
    so, gw = units["stand_on"], units["give_way"]
    in_flight: list[tuple[int, str, object]] = []
    outs = []
    trajs = {"stand_on": so.cfg.desired, "give_way": gw.cfg.desired}
    n = int(round(t_end / DT_S))
    for k in range(n + 1):
        t = k * DT_S
        due = [m for m in in_flight if m[0] <= k]
        in_flight = [m for m in in_flight if m[0] > k]
        box = {"stand_on": [], "give_way": []}
        for _, dst, msg in due:
            box[dst].append(SimpleNamespace(msg=msg, t_rx_s=t))
        o_s = so.step(t, _local(trajs["stand_on"], t), box["stand_on"])
        o_g = gw.step(t, _local(trajs["give_way"], t, trajs["stand_on"]), box["give_way"])
        trajs["stand_on"], trajs["give_way"] = o_s.trajectory, o_g.trajectory
        for msg in o_s.outbox:
            if not drop(t, msg):
                in_flight.append((k + delay_steps, "give_way", msg))
        for msg in o_g.outbox:
            if not drop(t, msg):
                in_flight.append((k + delay_steps, "stand_on", msg))
        outs.append((t, o_g))
    return outs, trajs


# ------------------------------------------------------------------------------ contract


def _all_units():
    """Every ControlUnit class defined in the ``onboard.units`` package (found, not listed)."""
    import importlib
    import pkgutil

    import onboard.units as package

    found = {}
    for info in pkgutil.iter_modules(package.__path__):
        module = importlib.import_module(f"{package.__name__}.{info.name}")
        for _, c in inspect.getmembers(module, inspect.isclass):
            if (c.__module__ == module.__name__ and hasattr(c, "step")
                    and hasattr(c, "role") and not getattr(c, "_is_protocol", False)):
                found[c.__qualname__] = c
    return list(found.values())


def test_every_control_unit_is_found_and_meets_the_contract():
    classes = _all_units()
    names = {c.__name__ for c in classes}
    assert {"StandOnUnit", "GiveWayUnit", "PeriodicGiveWayUnit", "IdealGiveWayUnit"} <= names
    for baseline, cls in (("event", GiveWayUnit), ("periodic", PeriodicGiveWayUnit),
                          ("ideal", IdealGiveWayUnit)):
        units = _units(baseline)
        assert type(units["give_way"]) is cls
        for unit in units.values():
            assert isinstance(unit, ControlUnit)
            assert unit.role in ("stand_on", "give_way")
            traj = unit.cfg.desired
            out = unit.step(0.0, _local(traj, 0.0, units["stand_on"].cfg.desired), [])
            assert isinstance(out, StepOutput)
            assert isinstance(out.outbox, tuple) and isinstance(out.events, tuple)
            assert out.trajectory.eval(0.0).shape == (3,)
            # Frozen state: a step returns a new state, never mutates the old one.
            with pytest.raises(dataclasses.FrozenInstanceError):
                unit.state.seq = 99  # type: ignore[misc]


def test_class_and_pure_function_agree_step_by_step():
    """GiveWayUnit is giveway_step over its state: same inputs, same outputs (filterpy's
    procedure-form test, here over a 6-s exchange with losses)."""
    rng = np.random.default_rng(4)
    drops = set(np.flatnonzero(rng.uniform(size=400) < 0.3).tolist())
    drop = lambda t, msg: int(round(t / DT_S)) in drops  # noqa: E731
    units = _units()
    outs, _ = _exchange(units, 6.0, drop)
    # Replay the recorded inboxes through the pure function from the initial state.
    units2 = _units()
    gw = units2["give_way"]
    state = giveway_init(gw.cfg)
    so = units2["stand_on"]
    s_state = standon_init(so.cfg)
    in_flight, trajs = [], {"stand_on": so.cfg.desired, "give_way": gw.cfg.desired}
    for k, (t, out_ref) in enumerate(outs):
        due = [m for m in in_flight if m[0] <= k]
        in_flight = [m for m in in_flight if m[0] > k]
        box = {"stand_on": [], "give_way": []}
        for _, dst, msg in due:
            box[dst].append(SimpleNamespace(msg=msg, t_rx_s=t))
        s_state, o_s = standon_step(so.cfg, s_state, t, _local(trajs["stand_on"], t),
                                       box["stand_on"])
        state, o_g = giveway_step(gw.cfg, state, t, _local(trajs["give_way"], t,
                                                              trajs["stand_on"]),
                                     box["give_way"])
        trajs["stand_on"], trajs["give_way"] = o_s.trajectory, o_g.trajectory
        assert [e.type for e in o_g.events] == [e.type for e in out_ref.events], t
        assert len(o_g.outbox) == len(out_ref.outbox)
        np.testing.assert_array_equal(o_g.trajectory.eval(t + 0.5),
                                      out_ref.trajectory.eval(t + 0.5))
        for msg in o_s.outbox:
            if not drop(t, msg):
                in_flight.append((k + 1, "give_way", msg))
        for msg in o_g.outbox:
            if not drop(t, msg):
                in_flight.append((k + 1, "stand_on", msg))


# --------------------------------------------------------------------------- stand-on


def test_stand_on_answers_requests_with_its_reference_and_pushes_changes():
    units = _units()
    so = units["stand_on"]
    traj = so.cfg.desired
    req = Request(sender_id=so.cfg.peer_id, seq=7, t_send_s=4.0)
    out = so.step(4.0, _local(traj, 4.0), [SimpleNamespace(msg=req, t_rx_s=4.0)])
    (reply,) = out.outbox
    assert isinstance(reply, StandOnData) and reply.reply_to == 7
    np.testing.assert_allclose(reply.p_m, traj.eval(4.0), atol=1e-6)  # float32 on the wire
    np.testing.assert_allclose(reply.v_mps, traj.eval(4.0, 1), atol=1e-6)
    assert 0 < len(reply.segments) <= MAX_SEGMENTS_SENT
    # At the scenario's change time the stand-on replans and pushes (reply_to 0).
    t_c = so.cfg.changes[0][0]
    out = so.step(t_c, _local(traj, t_c), [])
    assert out.trajectory_changed
    assert [e.type for e in out.events] == [EventType.DESIRED_CHANGE]
    (push,) = out.outbox
    assert push.reply_to == 0 and push.changed
    assert out.trajectory.is_c4(1e-6)


# --------------------------------------------------------------------------- give-way


def test_silent_link_requests_in_time_then_switches_to_the_verified_contingency():
    units = _units()
    outs, _ = _exchange(units, 8.0, drop=lambda t, msg: True)
    events = [(t, e) for t, o in outs for e in o.events]
    reqs = [t for t, e in events if e.type == EventType.REQUEST]
    reacts = [(t, e) for t, e in events if e.type == EventType.REACTIVE]
    assert reqs and reacts
    t_react, ev = reacts[0]
    assert ev.details["verified"]
    # The first request went out before t_k by at least the answer bound it assumed.
    first = next(e for t, e in events if e.type == EventType.REQUEST)
    assert first.details["t_event_s"] - reqs[0] >= first.details["answer_s"] - DT_S - 1e-9
    # Retries never come faster than the answer bound (no request storm).
    gaps = np.diff(reqs)
    assert gaps.min() >= first.details["answer_s"] - 1e-9


def test_reception_resets_the_set_and_uses_clock_free_timing():
    units = _units()
    outs, trajs = _exchange(units, 6.0, delay_steps=2)
    gw = units["give_way"]
    rec = [e for _, o in outs for e in o.events if e.type == EventType.RECEPTION]
    assert rec and all(e.details["used_for_set"] for e in rec)
    s = gw.state.sample
    # The sample interval is [t_req, t_rx] on the give-way's clock: 2 steps each way + 1.
    assert 0.0 < s.t_hi_s - s.t_lo_s <= 5 * DT_S + 1e-9
    # And the true stand-on position is inside the set built from it.
    t = outs[-1][0]
    assert predict(s, gw.cfg.standon_limits, t).contains(trajs["stand_on"].eval(t), 1e-9)


def test_no_zeno_and_minimum_inter_event_time_under_heavy_loss():
    rng = np.random.default_rng(11)
    losses = rng.uniform(size=2000) < 0.5
    units = _units()
    outs, _ = _exchange(units, 20.0, drop=lambda t, m: bool(losses[int(round(t / DT_S))]))
    cfg = units["give_way"].cfg.events
    reqs = [t for t, o in outs for e in o.events if e.type == EventType.REQUEST]
    t_min = min_inter_event_time(cfg, 0.0)
    assert np.diff(reqs).min() >= t_min - 1e-9
    # Bounded event rate: at most one request and one reception per T_min, one reactive
    # change per data (or per half verification horizon), changes only on data.
    per_step = [len(o.events) for _, o in outs]
    assert max(per_step) <= 4
    total = sum(per_step)
    assert total <= 2.5 * 20.0 / t_min
    reacts = [t for t, o in outs for e in o.events if e.type == EventType.REACTIVE]
    assert len(reacts) <= len([1 for _, o in outs for e in o.events
                               if e.type == EventType.RECEPTION]) + 20.0 / (
        0.5 * cfg.verify_horizon_s) + 1


def test_ideal_baseline_sends_nothing_and_periodic_sends_at_its_rate():
    outs, _ = _exchange(_units("ideal"), 5.0)
    assert sum(len(o.outbox) for _, o in outs) == 0
    outs, _ = _exchange(_units("periodic"), 5.0)
    n_req = sum(isinstance(m, Request) for _, o in outs for m in o.outbox)
    assert n_req == pytest.approx(5.0 / 0.1 + 1, abs=1)


def test_event_based_requests_far_less_than_periodic():
    ev, _ = _exchange(_units(), 12.0)
    per, _ = _exchange(_units("periodic"), 12.0)
    count = lambda outs: sum(isinstance(m, Request) for _, o in outs for m in o.outbox)  # noqa: E731
    assert count(ev) <= 0.2 * count(per)


def test_fixed_delay_is_a_null_estimator():
    d = FixedDelay(0.05)
    st, est = d.estimate(d.init(), 0.0, 10.0, 1.0)
    assert est.tau_max_s == 0.05 and not est.recomputed
    assert math.isclose(_tau(est), 0.05)


# ------------------------------------------------------------- acceptance-type conflicts


def _acceptance_units():
    scen = load_scenario("acceptance")
    return scen, build_units(scen, "event", load_channel(scen.channel.file), TRACK_M)


def _band(gw):
    e = gw.cfg.events.own_error_m + gw.cfg.standon_error_m + gw.cfg.proactive_margin_m
    return gw.cfg.events.s_min_m + e, gw.cfg.events.s_max_m - e


def test_keep_separation_follows_the_band_projection_when_desired_conflicts_to_the_end():
    from onboard.planning.planner import C4_TOL, KeepSeparation, plan
    from onboard.trajectories.trajectory import distance_extrema

    scen, units = _acceptance_units()
    gw = units["give_way"]
    t0, other = units["stand_on"].cfg.changes[0]
    w_g, lo, hi = gw.cfg.desired, *_band(gw)
    h = scen.duration_s - t0
    # w_G,d meets the new w_S up to the end: no plan that rejoins it keeps the band ...
    direct = plan(KeepSeparation(w_g.flat_outputs(t0), t0, w_g, other, lo, hi, h),
                  gw.cfg.planner.limits)
    assert not direct.feasible
    # ... but the planning unit keeps the band by following w_G,d's projection into it.
    new = gw.cfg.planner.keep_separation(t0, w_g, w_g, other, lo, hi, h)
    assert new is not None
    d_min, _, d_max, _ = distance_extrema(new, other, t0, t0 + h, 1e-3)
    assert lo <= d_min and d_max <= hi
    # A C4 join, to the planner's own join tolerance.
    assert np.abs(new.flat_outputs(t0) - w_g.flat_outputs(t0)).max() <= C4_TOL


def test_an_escape_ends_on_data_even_while_w_G_d_is_still_in_conflict():
    _, units = _acceptance_units()
    so, gw = units["stand_on"], units["give_way"]
    t_req, t_rx = 8.0, 8.02
    so.step(6.0, _local(so.cfg.desired, 6.0), [])  # the swerve onto the give-way's line
    reply = so.step(t_req, _local(so.state.trajectory, t_req),
                    [SimpleNamespace(msg=Request(sender_id=2, seq=1, t_send_s=t_req),
                                     t_rx_s=t_req)]).outbox[-1]
    assert isinstance(reply, StandOnData) and reply.reply_to == 1
    w_s = so.state.trajectory
    escape = gw.cfg.planner.evade(t_req, gw.cfg.desired, w_s.eval(t_req), w_s.eval(t_req, 1))
    st = dataclasses.replace(giveway_init(gw.cfg), mode="reactive", trajectory=escape,
                             requests=((1, t_req),), outstanding=True)
    st, out = giveway_step(gw.cfg, st, t_rx, _local(escape, t_rx),
                              [SimpleNamespace(msg=reply, t_rx_s=t_rx)])
    ends = [ev for ev in out.events if ev.type is EventType.PROACTIVE]
    assert [ev.details["cause"] for ev in ends] == ["end_escape"]
    assert st.mode == "proactive" and out.trajectory_changed


# ------------------------------------------------- runtime assurance (issue 12, section 6)


def _threat_behind(gw, t, d_m, v_mps=2.1):
    """A stand-on sample ``d_m`` ahead of the give-way's w_G,d at ``t``, coming at it."""
    from onboard.units.prediction import StandOnSample

    p = gw.cfg.desired.eval(t)
    return StandOnSample(p + np.array([d_m, 0.0, 0.0]), np.array([-v_mps, 0.0, 0.0]), t, t,
                         TRACK_M, 0.0)


def test_a_plan_is_adopted_only_with_a_verified_contingency():
    from onboard.units.events import check_plan
    from onboard.units.giveway import _adopt, _answer_bound, _schedule

    gw = _units()["give_way"]
    cfg, t, w = gw.cfg, 8.0, gw.cfg.desired
    ans = _answer_bound(cfg, gw.state.delay, ())
    hold = ans + min_inter_event_time(cfg.events, 0.5 * ans)
    near = _threat_behind(gw, t, 3.0)
    # The set cannot reach the plan before data could come (all the old check asked) ...
    assert check_plan(near, cfg.standon_limits, w, t, t + hold, cfg.events) is None
    # ... but no contingency leaving it verifies: it is not adopted.
    assert not _schedule(cfg, near, (), ans, t, w).verified
    assert _adopt(cfg, near, (), ans, t, w) is None
    # A verified contingency due before data could come is no pair either.
    closer_in_time = _schedule(cfg, _threat_behind(gw, t, 6.0), (), ans, t, w)
    assert closer_in_time.verified and closer_in_time.t_event_s < t + hold
    assert _adopt(cfg, _threat_behind(gw, t, 6.0), (), ans, t, w) is None
    far = _adopt(cfg, _threat_behind(gw, t, 7.0), (), ans, t, w)
    assert far is not None and far.verified and far.t_event_s >= t + hold


def test_new_data_without_a_verified_contingency_keeps_the_previous_one():
    from onboard.units.giveway import _answer_bound, _schedule

    gw = _units()["give_way"]
    cfg, t, w = gw.cfg, 8.0, gw.cfg.desired
    ans = _answer_bound(cfg, gw.state.delay, ())
    prev = _schedule(cfg, _threat_behind(gw, t, 7.0), (), ans, t, w)
    assert prev.verified
    new = _schedule(cfg, _threat_behind(gw, t, 3.0), (), ans, t, w, prev)
    assert new.kept and new.verified
    assert new.contingency is prev.contingency and new.t_event_s == prev.t_event_s
    # Also when its t_k passed since the previous step (the data came in the step that
    # switches) ...
    t_now = prev.t_event_s + 0.01
    due = _schedule(cfg, _threat_behind(gw, t_now, 3.0), (), ans, t_now, w, prev, t)
    assert due.kept and due.contingency is prev.contingency
    # ... but not once it had passed at the previous step (the reactive change acted then).
    late = _schedule(cfg, _threat_behind(gw, t_now, 3.0), (), ans, t_now, w, prev,
                     prev.t_event_s)
    assert not late.kept and not late.verified


def test_an_escape_that_still_verifies_is_kept_not_restarted():
    from onboard.units.giveway import _answer_bound, _react, _schedule

    gw = _units()["give_way"]
    cfg, t = gw.cfg, 8.0
    threat = _threat_behind(gw, t, 6.0)
    escape = cfg.planner.evade(t, cfg.desired, threat.position_m, threat.velocity_mps)
    assert escape is not None
    ans = _answer_bound(cfg, gw.state.delay, ())
    t1 = t + 0.1  # the next reply: the stand-on 0.21 m nearer, as the set allowed
    data = _threat_behind(gw, t1, 6.0 - 2.1 * 0.1 - (cfg.desired.eval(t1)[0]
                                                    - cfg.desired.eval(t)[0]))
    sched = _schedule(cfg, data, (), ans, t1, escape)
    events: list = []
    switch, until = _react(cfg, data, t1, escape, "reactive", sched, t + 8.0, events)
    assert switch is None and until == pytest.approx(t1 + cfg.events.verify_horizon_s)
    assert events == []
    # An escape that no longer verifies is replaced, by a verified contingency only.
    close = _threat_behind(gw, t1, 0.0)
    close = dataclasses.replace(close, position_m=escape.eval(t1) + [1.0, 0.0, 0.0])
    sched = _schedule(cfg, close, (), ans, t1, escape)
    switch, _ = _react(cfg, close, t1, escape, "reactive", sched, t + 8.0, events)
    if sched.verified:
        assert switch is sched.contingency and events[-1].details["replaces_escape"]
    else:  # inside its verified horizon the escape flies on
        assert switch is None and events == []


def test_an_escape_beyond_the_limits_is_no_contingency():
    from onboard.trajectories.bezier import BezierCurve
    from onboard.trajectories.trajectory import Trajectory

    planner = _units()["give_way"].cfg.planner
    # Flying at 10 m/s (far above every cap): no escape from there keeps the limits, and
    # none is returned (before, the last candidate tried was, and flown as if verified).
    p0 = np.array([0.0, 6.5, 2.5])
    traj = Trajectory([BezierCurve(p0 + np.outer(np.linspace(0.0, 10.0, 10), [1, 0, 0]),
                                   0.0, 1.0)])
    assert planner.evade(0.5, traj, traj.eval(0.5) - [3.0, 0.0, 0.0], np.zeros(3)) is None


def test_stand_on_pushes_are_at_least_t_min_apart():
    so = _units()["stand_on"]
    t_c, new = so.cfg.changes[0]
    # A second change 40 ms after the first: its push waits until T_min has passed.
    cfg = dataclasses.replace(so.cfg, changes=((t_c, new), (t_c + 0.04, so.cfg.desired)))
    st = standon_init(cfg)
    pushes = []
    for k in range(10):
        t = t_c + k * DT_S
        st, out = standon_step(cfg, st, t, _local(st.trajectory, t), [])
        pushes += [(t, m, st.trajectory) for m in out.outbox if m.reply_to == 0]
    times = [p[0] for p in pushes]
    assert len(times) == 2 and np.diff(times).min() >= cfg.push_min_interval_s - 1e-9
    # The late push carries the trajectory in force when it is sent (after both changes).
    t2, msg, traj = pushes[1]
    np.testing.assert_allclose(msg.p_m, traj.eval(t2), atol=1e-5)


def test_give_way_acts_on_at_most_one_push_per_t_min():
    from onboard.units.standon import _standon_data

    units = _units()
    so, gw = units["stand_on"], units["give_way"]
    st = giveway_init(gw.cfg)
    used = []
    for k in range(30):  # a push every control step (a misbehaving stand-on)
        t = 4.0 + k * DT_S
        push = _standon_data(so.cfg, so.cfg.desired, t, k + 1, 0, True,
                             _local(so.cfg.desired, t), so.cfg.tracking_bound_m)
        st, out = giveway_step(gw.cfg, st, t, _local(gw.cfg.desired, t),
                               [SimpleNamespace(msg=push, t_rx_s=t)])
        used += [t for e in out.events if e.type == EventType.RECEPTION
                 and not e.details.get("rate_limited")]
    t_min = min_inter_event_time(gw.cfg.events, 0.0)
    assert len(used) >= 2 and np.diff(used).min() >= t_min - 1e-9


def test_tracking_error_is_measured_and_widens_the_give_ways_margin():
    gw = _units()["give_way"]
    cfg, t = gw.cfg, 8.0
    st0 = dataclasses.replace(giveway_init(cfg), sample=_threat_behind(gw, t, 12.0))
    exact = _local(cfg.desired, t)
    off = dataclasses.replace(exact, p_m=exact.p_m + [0.0, 0.0, 0.5])  # 0.5 m off its plan
    st_a, out_a = giveway_step(cfg, st0, t, exact, [])
    st_b, out_b = giveway_step(cfg, st0, t, off, [])
    assert not [e for e in out_a.events if e.type == EventType.TRACKING_BOUND_EXCEEDED]
    (ev,) = [e for e in out_b.events if e.type == EventType.TRACKING_BOUND_EXCEEDED]
    assert ev.details["error_m"] == pytest.approx(0.5) and ev.details["bound_m"] == TRACK_M
    assert st_b.observed_error_m == pytest.approx(0.5)
    # The larger observed error moves t_k earlier: the set is kept 0.5 m away, not 0.15 m.
    assert st_b.schedule.t_event_s < st_a.schedule.t_event_s
    # Raised once per exceedance, not every step.
    _, out_c = giveway_step(cfg, st_b, t + DT_S, off, [])
    assert not [e for e in out_c.events if e.type == EventType.TRACKING_BOUND_EXCEEDED]


def test_stand_on_reports_a_tracking_error_beyond_its_declared_bound():
    so = _units()["stand_on"]
    st = standon_init(so.cfg)
    here = _local(so.cfg.desired, 3.0)
    st, out = standon_step(so.cfg, st, 3.0, here, [])
    assert not out.events
    away = dataclasses.replace(here, p_m=here.p_m + [0.0, 0.3, 0.0])
    st, out = standon_step(so.cfg, st, 3.02, away, [])
    assert [e.type for e in out.events] == [EventType.TRACKING_BOUND_EXCEEDED]
    st, out = standon_step(so.cfg, st, 3.04, away, [])
    assert not out.events


def test_a_new_plans_t_k_is_acted_on_even_after_a_reaction_on_the_same_data():
    _, units = _acceptance_units()
    so, gw = units["stand_on"], units["give_way"]
    t_req, t_rx = 8.0, 8.02
    so.step(6.0, _local(so.cfg.desired, 6.0), [])
    reply = so.step(t_req, _local(so.state.trajectory, t_req),
                    [SimpleNamespace(msg=Request(sender_id=2, seq=1, t_send_s=t_req),
                                     t_rx_s=t_req)]).outbox[-1]
    w_s = so.state.trajectory
    escape = gw.cfg.planner.evade(t_req, gw.cfg.desired, w_s.eval(t_req), w_s.eval(t_req, 1))
    # The give-way already reacted on the data this reply brings (same t_lo).
    st = dataclasses.replace(giveway_init(gw.cfg), mode="reactive", trajectory=escape,
                             requests=((1, t_req),), outstanding=True, reacted_t_s=t_rx,
                             reacted_on_s=t_req)
    st, out = giveway_step(gw.cfg, st, t_rx, _local(escape, t_rx),
                           [SimpleNamespace(msg=reply, t_rx_s=t_rx)])
    assert st.mode == "proactive" and out.trajectory_changed and st.sample.t_lo_s == t_req
    # Silence from here: the new plan's t_k comes, and its contingency is taken then.
    t_k, t = st.schedule.t_event_s, t_rx
    reacted = []
    while t < t_k + 2 * DT_S:
        t = round(t + DT_S, 9)
        st, out = giveway_step(gw.cfg, st, t, _local(st.trajectory, t), [])
        reacted += [t for e in out.events if e.type == EventType.REACTIVE]
    assert reacted and t_k <= reacted[0] < t_k + DT_S + 1e-9


def test_a_cornered_plan_is_replaced_only_by_one_as_degraded_and_safe_until_data():
    """corridor at its start: no escape verifies leaving the desired lane (boxed in). A
    move 2 m along the lane, boxed in as well and clear of the set until data could come,
    is taken only when the plan in force is cornered; a plan into the stand-on never."""
    from onboard.planning.planner import GoTo, plan
    from onboard.units.giveway import _adopt, _answer_bound, _schedule

    scen = apply_overrides(load_scenario("corridor"), {"control_hz": 50})
    gw = build_units(scen, "event", load_channel(scen.channel.file), TRACK_M)["give_way"]
    cfg, t, w = gw.cfg, 0.0, gw.cfg.desired
    sample = cfg.initial_sample
    ans = _answer_bound(cfg, gw.state.delay, ())
    in_force = _schedule(cfg, sample, (), ans, t, w)
    assert in_force.boxed_in and in_force.t_event_s > t  # t_k at the lane's own crossing
    along = plan(GoTo(w.flat_outputs(t), t, w.eval(t) + np.array([2.0, 0.0, 0.0])),
                 cfg.planner.limits).trajectory
    assert _schedule(cfg, sample, (), ans, t, along).boxed_in
    assert _adopt(cfg, sample, (), ans, t, along) is None  # not a verified pair
    taken = _adopt(cfg, sample, (), ans, t, along, in_force)
    assert taken is not None and taken.boxed_in and not taken.verified
    # Towards the stand-on: the set reaches it before data could come, cornered or not.
    at_it = plan(GoTo(w.flat_outputs(t), t, sample.position_m + np.array([0.0, 1.0, 0.5])),
                 cfg.planner.limits).trajectory
    assert _adopt(cfg, sample, (), ans, t, at_it, in_force) is None
