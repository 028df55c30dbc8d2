"""Issue 12, items 4 and 7, before and during the mission: the stand-on's start state is
confirmed by one exchange before take-off, the mission does not start while the clock
offset's bound exceeds its limit, and the bound widens the give-way's margins.

The lockstep tests fly the relay (kinematic model, ~5 s a run): a briefing the stand-on
contradicts is refused, a clock limit below what the link can measure is refused, and a
one-second clock offset on the stand-on keeps the band far better with the estimate than
with a common clock assumed (``preflight.clock_sync = false``, the code before issue 12).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.config.scenarios import ScenarioError, apply_overrides, load_scenario
from onboard.link.messages import Request, StandOnData
from onboard.runtime.radio import Received
from onboard.units.build import build_units, preflight_config
from onboard.units.events import EventType
from onboard.units.giveway import giveway_step, standon_margin_m
from onboard.units.interfaces import LocalState
from onboard.units.preflight import (
    PREFLIGHT_SEQ0,
    PreflightConfig,
    PreflightState,
    giveway_at_start,
    giveway_start,
    is_preflight,
    preflight_step,
    preflight_verdict,
    standon_preflight_reply,
)
from sim_bridge.lockstep import run

BRIEFED = np.array([0.0, 0.0, 2.0])  # the relay stand-on's first waypoint


def _units():
    from onboard.config.channels import load_channel

    scen = load_scenario("relay")
    return build_units(scen, "event", load_channel(scen.channel.file), 0.2)


def _answer(req: Request, p_m, offset_s: float, delay_s: float, desired=None):
    """The stand-on's real answer code, its clock ``offset_s`` ahead, ``delay_s`` each way."""
    t2 = req.t_send_s + delay_s + offset_s
    reply = standon_preflight_reply(1, 1, t2 + 0.004, p_m, np.zeros(3), desired,
                                    Received(req, t2, 2, 0, 0, None))
    return Received(reply, reply.t_send_s - offset_s + delay_s, 1, 0, 0, None)


def _exchange(cfg, st, t, p_m, offset_s=0.3, delay_s=0.01, desired=None):
    st, out, _ = preflight_step(cfg, st, t, ())
    assert len(out) == 1 and is_preflight(out[0]) and out[0].seq >= PREFLIGHT_SEQ0
    rx = _answer(out[0], p_m, offset_s, delay_s, desired)
    st, _, events = preflight_step(cfg, st, rx.t_rx_s, (rx,))
    return st, events


def test_an_answer_that_agrees_opens_the_gate_and_measures_the_offset():
    cfg = PreflightConfig(2, BRIEFED)
    st, events = _exchange(cfg, PreflightState(), -3.0, BRIEFED + [0.2, 0.1, -2.0])
    assert [str(e.type) for e in events] == ["start_confirmed"]
    ready, why, clock = preflight_verdict(cfg, st, -2.9)
    assert ready and why is None
    # true offset 0.3 s; one exchange of 10 ms each way bounds it to half the round trip
    assert abs(clock.offset_s - 0.3) <= clock.bound_s <= 0.0101


@pytest.mark.parametrize("p_m, words", [(BRIEFED + [3.0, 0.0, -2.0], "horizontally"),
                                        (BRIEFED + [0.0, -1.2, -2.0], "horizontally")])
def test_a_contradicting_answer_is_refused_with_the_reason(p_m, words):
    cfg = PreflightConfig(2, BRIEFED)
    st, events = _exchange(cfg, PreflightState(), -3.0, p_m)
    assert [str(e.type) for e in events] == ["start_contradicted"]
    ready, why, _ = preflight_verdict(cfg, st, -2.0)
    assert not ready and words in why and "briefed start" in why
    # No more requests once contradicted: the mission is refused, not re-asked.
    assert preflight_step(cfg, st, -1.0, ())[1] == ()


def test_a_planned_start_that_contradicts_the_briefing_is_refused():
    units = _units()
    desired = units["stand_on"].cfg.desired
    cfg = PreflightConfig(2, BRIEFED + [0.0, 0.0, 1.5])  # briefed 1.5 m above its plan
    st, events = _exchange(cfg, PreflightState(), -3.0, BRIEFED, desired=desired)
    assert str(events[0].type) == "start_contradicted"
    assert "plans to start" in st.contradiction


def test_the_gate_stays_closed_while_the_clock_bound_exceeds_the_limit():
    cfg = PreflightConfig(2, BRIEFED, clock_bound_max_s=0.02)
    st, _ = _exchange(cfg, PreflightState(), -3.0, BRIEFED, delay_s=0.05)  # bound 50 ms
    ready, why, clock = preflight_verdict(cfg, st, -2.8)
    assert not ready and clock.bound_s > 0.02 and "clock_bound_max_s" in why
    # A faster exchange narrows the window's bound below the limit: the gate opens.
    st, _ = _exchange(cfg, st, -2.5, BRIEFED, delay_s=0.005)
    assert preflight_verdict(cfg, st, -2.4)[0]


def test_no_answer_keeps_the_gate_closed():
    cfg = PreflightConfig(2, BRIEFED)
    st = PreflightState()
    for k in range(20):
        st, out, _ = preflight_step(cfg, st, -4.0 + 0.05 * k, ())
    ready, why, _ = preflight_verdict(cfg, st, 0.0)
    assert not ready and "no answer" in why
    assert len(st.requests) == 5  # re-asked every request_interval_s (0.2 s) over 1 s


def test_at_the_go_the_mission_moves_onto_the_own_clock_by_the_offset():
    scen = load_scenario("relay")
    gw = _units()["give_way"]
    cfg = preflight_config(scen)
    st, _ = _exchange(cfg, PreflightState(), -3.0, BRIEFED, offset_s=0.7, delay_s=0.01)
    new_cfg, state = giveway_at_start(gw.cfg, cfg, st, 0.0)
    est = preflight_verdict(cfg, st, 0.0)[2]
    t = 9.0  # mid-flight on the stand-on's clock
    np.testing.assert_allclose(new_cfg.desired.eval(t - est.offset_s), gw.cfg.desired.eval(t),
                               atol=1e-9)
    s0 = new_cfg.initial_sample
    assert s0.t_lo_s <= -0.7 <= s0.t_hi_s  # the stand-on's t0 lies there on our clock
    assert state.trajectory is new_cfg.desired and state.clock is st.clock


def test_the_margin_against_w_s_grows_with_the_clock_bound():
    gw = _units()["give_way"]
    v_max = gw.cfg.standon_limits.v_max_mps
    m0, m1, m2 = (standon_margin_m(gw.cfg, b) for b in (0.0, 0.05, 0.5))
    assert m0 < m1 < m2
    assert m2 - m0 == pytest.approx(v_max * 0.5)


@pytest.mark.parametrize("bad", [{"preflight.clock_bound_max_s": 0.0},
                                 {"preflight.start_tolerance_m": -1.0},
                                 {"preflight.clock_sync": "yes"},
                                 {"preflight.briefed_standon_start_m": [0.0, 1.0]},
                                 {"preflight.other": 1}])
def test_bad_preflight_fields_are_named(bad):
    with pytest.raises(ScenarioError, match="preflight"):
        apply_overrides(load_scenario("relay"), bad)


# ------------------------------------------------------------------------ lockstep


def _relay(**over):
    return apply_overrides(load_scenario("relay"), {f"preflight.{k}": v for k, v in over.items()})


def test_lockstep_refuses_a_briefing_the_stand_on_contradicts():
    scen = _relay(briefed_standon_start_m=[0.0, 3.0, 2.0])  # the stand-on is at (0, 0, 2)
    s = run(scen, seed=1, vehicle_model="kinematic")
    assert s["steps"] == 0 and "from its briefed start" in s["mission_refused"]
    assert s["events"]["start_contradicted"] == 1 and s["events"]["mission_refused"] == 1
    # Without the check the same briefing is flown (what the check prevents).
    flown = run(_relay(briefed_standon_start_m=[0.0, 3.0, 2.0], required=False), seed=1,
                vehicle_model="kinematic")
    assert flown["steps"] > 1000 and "mission_refused" not in flown


def test_lockstep_refuses_while_the_clock_bound_exceeds_the_limit():
    s = run(_relay(clock_bound_max_s=1e-4), seed=1, vehicle_model="kinematic")
    assert s["steps"] == 0 and "clock" in s["mission_refused"]
    assert s["preflight"]["clock_bound_s"] > 1e-4 and s["events"]["start_confirmed"] == 1


#: One second: a chrony that never synchronised, or a companion without an RTC.
OFFSET_S = 1.0


@pytest.mark.parametrize("flow", ["schedule", "request"])
def test_lockstep_clock_offset_is_measured_and_its_mechanism_keeps_the_band(flow):
    def fly(offset_s, **over):
        scen = apply_overrides(_relay(**over), {"messages.flow": flow})
        return run(scen, seed=1, vehicle_model="kinematic",
                   clock_offsets_s={"stand_on": offset_s} if offset_s else None)

    with_it, without = fly(OFFSET_S), fly(OFFSET_S, clock_sync=False)
    pre = with_it["preflight"]
    assert abs(pre["clock_offset_s"] - OFFSET_S) <= pre["clock_bound_s"] < 0.1
    assert with_it["violations_min"] == 0 and with_it["unverified_contingencies"] == 0
    # Without it the give-way flies its desired trajectory a second off the stand-on's
    # (and takes pushed w_S a second off). In the thesis' flow it loses margin towards
    # s_min (5.07 m vs 4.52 m) and leaves the band far more often (0 vs 1932 steps beyond
    # s_max). The article's flow times its data by delays, not stamps: it keeps the band
    # and the margin (5.07 m vs 5.09 m), at 68 % more datagrams (128 vs 215, measured once
    # scheduled answers stopped counting as round trips).
    if flow == "request":
        assert without["min_separation_m"] < with_it["min_separation_m"] - 0.3
        assert without["violations_max"] > 4 * with_it["violations_max"] + 100
    else:
        assert without["violations_min"] == 0 and without["violations_max"] == 0
        assert without["messages_total"] > 1.3 * with_it["messages_total"]
    base = fly(0.0)
    # With the estimate the offset costs little against no offset at all.
    assert with_it["violations_max"] <= 1.2 * base["violations_max"]
    assert math.isclose(base["preflight"]["clock_offset_s"], 0.0, abs_tol=0.01)


def test_push_before_any_clock_exchange_is_not_placed_on_the_own_clock():
    # Its times mean nothing yet on our clock: w_S stays unknown until an exchange.
    from onboard.units.giveway import giveway_step
    from onboard.units.interfaces import LocalState

    gw = _units()["give_way"]
    sd = StandOnData(1, 5, 100.0, BRIEFED, np.zeros(3), np.zeros(3),
                     StandOnData.segments_from(gw.cfg.desired), reply_to=0, changed=True)
    st, _ = giveway_step(gw.cfg, gw.state, 0.1, LocalState(gw.cfg.desired.eval(0.1),
                                                           np.zeros(3)),
                         (Received(sd, 0.1, 1, 0, 0, None),))
    assert st.standon_traj is None


def test_giveway_sim_says_why_a_mission_was_refused(tmp_path, capsys):
    from offboard.cli import main

    root = __import__("pathlib").Path(__file__).resolve().parent.parent
    scen = tmp_path / "misbriefed.toml"
    scen.write_text((root / "scenarios" / "relay.toml").read_text()
                    + "\n[preflight]\nbriefed_standon_start_m = [0.0, 3.0, 2.0]\n")
    rc = main(["sim", str(scen), "--out", str(tmp_path / "run"), "--vehicle-model",
               "kinematic"])
    err = capsys.readouterr().err
    assert rc == 1
    # 3 m less the measured position's 1-cm sensor noise
    assert "mission refused before take-off: the stand-on stands 2.9" in err
    assert "from its briefed start [0.0, 3.0, 2.0], more than 1 m" in err


def test_the_onboard_run_clock_can_be_given_an_offset():
    import time

    from onboard.runtime.process import RunClock

    epoch = time.time() + 5.0
    a, b = RunClock(epoch), RunClock(epoch, offset_s=0.75)
    # both read within microseconds of each other: 1 ms covers the scheduler
    assert b() - a() == pytest.approx(0.75, abs=1e-3)


def test_a_stand_on_clock_behind_ours_starts_the_set_at_our_first_step():
    # The stand-on's t0 comes 1 s after our first step: the briefed sample may not lie in
    # our future (the set cannot grow backwards); it waits at rest at its start till then.
    scen = load_scenario("relay")
    gw = _units()["give_way"]
    cfg = preflight_config(scen)
    st, _ = _exchange(cfg, PreflightState(), -3.0, BRIEFED, offset_s=-1.0)
    new_cfg, state = giveway_at_start(gw.cfg, cfg, st, 0.0)
    assert new_cfg.initial_sample.t_hi_s == 0.0 and new_cfg.initial_sample.t_lo_s <= 0.0


def test_lockstep_with_the_stand_on_clock_behind_flies_and_measures_it():
    s = run(_relay(), seed=1, vehicle_model="kinematic", clock_offsets_s={"stand_on": -1.0})
    pre = s["preflight"]
    assert abs(pre["clock_offset_s"] + 1.0) <= pre["clock_bound_s"]
    assert s["violations_min"] == 0 and s["unverified_contingencies"] == 0


def test_the_gate_waits_for_several_exchanges_and_keeps_the_fastest():
    # One slow first answer (0.3 s each way, a queue) and then fast ones: before the
    # deadline the gate waits for min_exchanges answers, and the bound is the fastest's.
    cfg = PreflightConfig(2, BRIEFED)
    st, _ = _exchange(cfg, PreflightState(), -6.0, BRIEFED, delay_s=0.3)
    ready, why, clock = preflight_verdict(cfg, st, -5.0, final=False)
    assert not ready and f"1 of {cfg.min_exchanges} clock exchanges" in why
    assert clock.bound_s > 0.3
    assert preflight_verdict(cfg, st, -5.0, final=True)[0]  # at the deadline one will do
    for k in range(1, cfg.min_exchanges):
        st, _ = _exchange(cfg, st, -6.0 + k, BRIEFED, delay_s=0.005 if k == 1 else 0.2)
    ready, _, clock = preflight_verdict(cfg, st, -1.0, final=False)
    # half the fast round trip (5 ms) and 4 s of drift allowance since (0.4 ms)
    assert ready and abs(clock.offset_s - 0.3) <= clock.bound_s <= 0.0055


def tight_relay(path, extra_delay_s: float | None = None):
    """The relay with the give-way's lane 3 m beside the stand-on's (the safety campaign's
    tightest), written to ``path`` (the onboard shell reads scenario files)."""
    root = __import__("pathlib").Path(__file__).resolve().parent.parent
    text = (root / "scenarios" / "relay.toml").read_text().replace(
        "6.50, 2.50]", "3.00, 2.50]").replace('name = "relay"', 'name = "tight_start"')
    if extra_delay_s is not None:
        text = text.replace('file = "default"',
                            f'file = "default"\nextra_delay_s = {extra_delay_s}')
    path.write_text(text)
    return path


@pytest.mark.parametrize("delay_s, starts", [(0.005, True), (0.3, False)])
def test_a_start_without_a_verified_contingency_is_refused(tmp_path, delay_s, starts):
    # Known to +-0.3 s, the stand-on's start time lets P_S grow for 0.3 s more before the
    # give-way's first step, 3 m away: no escape verifies, and the unit's first step would
    # take an unverified one. Known to +-5 ms, the same start verifies.
    from onboard.config.channels import load_channel

    scen = load_scenario(tight_relay(tmp_path / "tight.toml"))
    gw = build_units(scen, "event", load_channel(scen.channel.file), 0.2)["give_way"]
    cfg = preflight_config(scen)
    st = PreflightState()
    for k in range(cfg.min_exchanges):
        st, _ = _exchange(cfg, st, -6.0 + k, BRIEFED, offset_s=0.0, delay_s=delay_s)
    why, (new_cfg, state) = giveway_start(cfg, st, gw.cfg, gw.state, 0.0)
    assert (why is None) == starts
    if not starts:
        assert "no verified contingency for the give-way at its start" in why
        assert "+-0.30" in why  # the clock bound that makes it so
    # What the gate foresees is what the first step does.
    _, out = giveway_step(new_cfg, state, 0.0, LocalState(new_cfg.desired.eval(0.0),
                                                          np.zeros(3)), ())
    unverified = [e for e in out.events if e.type == EventType.NO_VERIFIED_CONTINGENCY or (
        e.type == EventType.REACTIVE and not e.details["verified"])]
    assert bool(unverified) == (not starts)


def test_lockstep_refuses_a_start_without_a_verified_contingency(tmp_path):
    scen = apply_overrides(load_scenario(tight_relay(tmp_path / "t.toml", 0.3)),
                           {"duration_s": 2.0, "control_hz": 25})
    s = run(scen, seed=1, vehicle_model="kinematic")
    assert s["steps"] == 0 and s["unverified_contingencies"] == 0
    assert "no verified contingency" in s["mission_refused"]
    assert s["events"]["mission_refused"] == 1 and s["preflight"]["ready"] is False
    # Without the gate the same mission flies its first escape unverified.
    s = run(scen, seed=1, vehicle_model="kinematic", disable_monitors=("start_gate",))
    assert "mission_refused" not in s and s["unverified_contingencies"] >= 1
