"""The onboard give-way's pre-flight start confirmation (issue 12, item 7), on the software
PX4: the core built as ``giveway onboard`` builds it, the stand-on's answers made by the
stand-on's own answer code (``onboard.runtime.preflight.StandOnPreflight``) from where the
test puts the stand-on.

An answer that agrees with the briefing opens the gate and the give-way takes off; one
that contradicts it refuses the mission on the ground; no answer at all refuses it when
the mission is due. Either refusal says why, and the vehicle never leaves the ground.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_runtime import WireHarness

from onboard.config import agent as cfgmod
from onboard.config.agent import load_agent_config
from onboard.config.keys import generate_psk, write_psk
from onboard.link.messages import Request
from onboard.runtime.guidance import LocalState
from onboard.runtime.preflight import GiveWayPreflight, StandOnPreflight
from onboard.runtime.process import build_core, load_parts
from onboard.runtime.radio import Received
from onboard.units.build import build_units
from onboard.units.preflight import is_preflight

T_START_S = -12.0
LINK_DELAY_S = 0.005  # each way, both agents on one clock (the offset is tested elsewhere)


def _core(tmp_path, scenario="relay", y_m=6.5):
    key = tmp_path / "link.psk"
    write_psk(key, generate_psk())
    path = tmp_path / "give_way.toml"
    path.write_text(cfgmod.dump_agent_config({
        "role": "give_way", "sysid": 2, "scenario": scenario, "vehicle": "crazyflie",
        "loop_rate_hz": 100, "log_dir": str(tmp_path / "logs"), "duration_s": 2.0,
        # PX4's local origin is its home, where it stands: the give-way's start (0, 6.5).
        "autopilot": {"url": "udp://127.0.0.1:14999", "insecure": True,
                      "origin_enu_m": [0.0, y_m, 0.0]},
        "radio": {"local": "127.0.0.1:15002", "peer": "127.0.0.1:15001", "peer_sysid": 1,
                  "key_file": str(key)}}))
    cfg = load_agent_config(path)
    parts = load_parts(cfg)
    return build_core(cfg, parts, T_START_S), parts


def _fly(tmp_path, standon_at_m, delay_s=LINK_DELAY_S, **scenario):
    """Fly the give-way core with a stand-on standing at ``standon_at_m`` (None: silent),
    ``delay_s`` each way on the link."""
    from onboard.config.channels import load_channel
    from onboard.config.vehicles import load_vehicle
    from sim_bridge.px4.vehicle import Px4Vehicle

    core, parts = _core(tmp_path, **scenario)
    assert isinstance(core.check, GiveWayPreflight)
    scen = parts.scenario
    desired_s = build_units(scen, "event", load_channel(scen.channel.file),
                            0.2)["stand_on"].cfg.desired
    standon = StandOnPreflight(1, desired_s)
    # (The harness speaks to system 1 whatever the agent's sysid: the vehicle is system 1.)
    vehicle = Px4Vehicle(1, load_vehicle("crazyflie"))
    harness = WireHarness(core, vehicle)
    alt = []

    def on_step(t, out):
        alt.append((t, vehicle.local_p_m()[2]))
        asked = [Received(m, t + delay_s, 2) for m in out.outbox
                 if isinstance(m, Request) and is_preflight(m)]
        if standon_at_m is None or not asked:
            return
        here = LocalState(t, np.asarray(standon_at_m, float), np.zeros(3), np.zeros(3),
                          np.array([1.0, 0.0, 0.0, 0.0]))
        replies, _ = standon.step(t + delay_s, here, asked)
        core.receive([Received(r, r.t_send_s + delay_s, 1) for r in replies])

    harness.run(2.0, on_step=on_step)
    kinds = [k for _, k, _ in core.preflight_events] + [
        r.fields["type"] for _, o in harness.outputs for r in o.records if r.topic == "/events"]
    return core, np.array(alt), kinds


def test_a_confirmed_start_opens_the_gate_and_the_give_way_takes_off(tmp_path):
    core, alt, kinds = _fly(tmp_path, [0.05, -0.03, 0.0])  # below its start point (0, 0, 2)
    assert core.refusal is None
    assert kinds.index("start_confirmed") < kinds.index("start_gate_open") < kinds.index(
        "takeoff")
    assert core.clock_at_start is not None and core.clock_at_start["bound_s"] <= 0.0051
    assert alt[:, 1].max() > 1.5  # flew to its start point at 2 m


@pytest.mark.parametrize("standon_at_m, words", [
    ([4.0, 0.0, 0.0], "from its briefed start"),  # the briefing is wrong: refused at once
    (None, "no answer"),                           # nobody answered: refused at t = 0
])
def test_an_unconfirmed_start_is_refused_on_the_ground(tmp_path, standon_at_m, words):
    core, alt, kinds = _fly(tmp_path, standon_at_m)
    assert core.refusal is not None and words in core.refusal
    assert "mission_refused" in kinds and "takeoff" not in kinds
    if standon_at_m is None:
        assert core.refusal_t_s == pytest.approx(0.0, abs=0.011)
    else:
        assert core.refusal_t_s < T_START_S + 0.5
    assert alt[:, 1].max() < 0.05  # never left the ground


def test_the_onboard_give_way_hands_the_radio_attempts_to_its_estimator(tmp_path):
    """The bench radio's attempt reports (``RadioCore.take_attempts``, fed by the onboard
    loop) pass the pre-flight sorting and the guidance to the unit's estimator D."""
    from onboard.units.interfaces import LinkAttempt

    core, _ = _core(tmp_path)
    core.receive([_preflight_answer(core)])  # the peer was heard: its process runs
    core._check_inbox.clear()
    attempts = [LinkAttempt(0.01 * i, i % 2 == 0, None if i % 2 == 0 else 0.004)
                for i in range(6)]
    core.receive(attempts)
    inbox = list(core._inbox)
    assert inbox == attempts and not core._check_inbox
    unit = core.guidance.unit
    before = unit.state.delay_state.first_w
    here = LocalState(0.1, np.array([0.0, 6.5, 2.5]), np.zeros(3), np.zeros(3),
                      np.array([1.0, 0.0, 0.0, 0.0]))
    core.guidance.step(0.1, here, inbox)
    # six first attempts, three lost (forgetting over 50 ms takes off a few per mille)
    assert unit.state.delay_state.first_w > before + 5.9
    assert unit.state.delay_state.first_lost_w > 2.9


def _preflight_answer(core):
    """The stand-on's answer to the give-way core's first pre-flight request."""
    from onboard.units.preflight import PREFLIGHT_SEQ0

    desired_s = core.guidance.unit.cfg.desired
    here = LocalState(T_START_S, np.asarray(desired_s.eval(0.0), float) * [1, 1, 0],
                      np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    ask = Request(sender_id=2, seq=PREFLIGHT_SEQ0 + 1, t_send_s=T_START_S)
    assert is_preflight(ask)
    replies, _ = StandOnPreflight(1, desired_s).step(T_START_S, here,
                                                     [Received(ask, T_START_S, 2)])
    return Received(replies[0], T_START_S + LINK_DELAY_S, 1)


def test_losses_before_the_peer_was_ever_heard_are_not_the_channels(tmp_path):
    """The bench starts both agents at once: the first pre-flight request went unanswered
    because the stand-on's process was not up yet. Counted as a lost attempt, that one of
    six made D plan 20 tries and request 4-5 s ahead; so a loss reported before any datagram
    of the peer's is dropped, a delivery kept, and after the first datagram all count."""
    from onboard.units.interfaces import LinkAttempt

    core, _ = _core(tmp_path)
    early = [LinkAttempt(-15.4, True), LinkAttempt(-15.0, False, 0.004)]
    core.receive(early)
    assert core._inbox == [early[1]]
    core.receive([_preflight_answer(core)])
    late = [LinkAttempt(-14.0, True), LinkAttempt(-13.8, False, 0.004)]
    core.receive(late)
    assert core._inbox == [early[1]] + late


def test_the_gate_opens_after_several_exchanges_not_at_the_first(tmp_path):
    core, _, kinds = _fly(tmp_path, [0.05, -0.03, 0.0])
    n = core.check.cfg.min_exchanges
    assert kinds.index("start_gate_open") > kinds.index("start_confirmed")
    assert core.clock_at_start["samples"] >= n


@pytest.mark.parametrize("delay_s, refused", [(0.3, True), (LINK_DELAY_S, False)])
def test_a_start_without_a_verified_contingency_is_refused_on_the_ground(tmp_path, delay_s,
                                                                        refused):
    # The give-way 3 m beside the stand-on and the stand-on's clock known to +-0.3 s only
    # (0.3 s each way: NTP cannot tell that from an offset): no verified escape at t = 0.
    from test_preflight import tight_relay

    scen = tight_relay(tmp_path / "tight_start.toml")
    core, alt, kinds = _fly(tmp_path, [0.05, -0.03, 0.0], delay_s, scenario=str(scen),
                            y_m=3.0)
    if refused:
        assert "no verified contingency" in core.refusal and "+-0.30" in core.refusal
        assert "mission_refused" in kinds and "takeoff" not in kinds
        assert "start_gate_open" not in kinds
        assert alt[:, 1].max() < 0.05  # never left the ground
    else:
        assert core.refusal is None and "takeoff" in kinds and alt[:, 1].max() > 1.5


def test_standon_preflight_answers_are_numbered_apart_from_the_missions_data():
    """Answers numbered 1, 2, ... took the mission's first S_S numbers, and the give-way's
    radio dropped those S_S as duplicates of pre-flight answers (bench relay: five lost
    replies and a reactive change at 1.5 s once the gate waited for five exchanges)."""
    from onboard.units.preflight import PREFLIGHT_SEQ0

    standon = StandOnPreflight(1, None)
    here = LocalState(-5.0, np.zeros(3), np.zeros(3), np.zeros(3),
                      np.array([1.0, 0.0, 0.0, 0.0]))
    seqs = []
    for k in range(8):
        asked = Received(Request(2, PREFLIGHT_SEQ0 + k, -5.0 + 0.2 * k), -5.0 + 0.2 * k, 2)
        out, _ = standon.step(-5.0 + 0.2 * k, here, [asked])
        seqs += [m.seq for m in out]
    assert len(seqs) == 8 and min(seqs) >= PREFLIGHT_SEQ0 and len(set(seqs)) == 8
