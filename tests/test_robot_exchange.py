"""Mixed pairs: the stand-on states its agent type and motion limits in S_S (wire 4), and
the give-way builds P_S from them (a robot's set is flat)."""

import dataclasses

import numpy as np
import pytest

from onboard.config.scenarios import load_scenario
from onboard.link.crypto import LinkKeys
from onboard.link.messages import (
    AGENT_GROUND,
    AGENT_UNSTATED,
    Codec,
    DecodeError,
    StandOnData,
    decode_payload,
    encode_payload,
)
from onboard.units.build import build_units
from onboard.units.channel_params import ChannelParams
from onboard.units.giveway import _standon_motion, giveway_init
from onboard.units.prediction import MotionLimits, predict

PSK = bytes(range(32))


def _robot_data(**kw):
    base = dict(agent_type=AGENT_GROUND, v_max_mps=0.15, a_h_max_mps2=0.3,
                a_z_min_mps2=-1e-6, a_z_max_mps2=1e-6)
    return StandOnData(1, 3, 2.0, [1.0, 2.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.0, 0.0],
                       **(base | kw))


def test_motion_limits_round_trip_exactly():
    msg = _robot_data()
    back = decode_payload(msg.kind, 1, 3, 2.0, encode_payload(msg))
    assert (back.agent_type, back.v_max_mps, back.a_h_max_mps2, back.a_z_min_mps2,
            back.a_z_max_mps2) == (AGENT_GROUND, 0.15, 0.3, -1e-6, 1e-6)
    plain = StandOnData(1, 4, 2.0, [0, 0, 0], [0, 0, 0], [0, 0, 0])
    assert decode_payload(plain.kind, 1, 4, 2.0, encode_payload(plain)).agent_type == 0


@pytest.mark.parametrize("kw", [dict(agent_type=3), dict(v_max_mps=0.0),
                                dict(a_z_min_mps2=1.0), dict(a_h_max_mps2=float("nan")),
                                dict(agent_type=AGENT_UNSTATED)])
def test_bad_motion_limits_are_refused(kw):
    with pytest.raises(ValueError):
        _robot_data(**kw)


def test_bad_motion_block_on_the_wire_is_malformed():
    tx = Codec(LinkKeys.from_psk(PSK, 1, 2), session_id=11)
    rx = Codec(LinkKeys.from_psk(PSK, 2, 1), session_id=22)
    tx.trust_peer_session(22)
    rx.trust_peer_session(11)
    msg = _robot_data()
    payload = bytearray(encode_payload(msg))
    payload[-33] = 7  # agent type 7
    data = tx.seal(int(msg.kind), bytes(payload), msg.seq, msg.t_send_s)
    assert rx.decode(data, 2.1).error is DecodeError.MALFORMED_PAYLOAD


def test_giveway_takes_the_stated_type_and_its_set_becomes_flat():
    scen = load_scenario("mixed_pair")
    # Brief the give-way as if the stand-on were an aircraft: what it is told wins.
    units = build_units(scen, "event", ChannelParams(), (0.05, 0.2))
    cfg = dataclasses.replace(units["give_way"].cfg,
                              standon_limits=MotionLimits(0.15, 0.3, -1.0, 1.0))
    st = giveway_init(cfg, 0.0)

    class Item:
        msg = _robot_data()
        t_rx_s = 2.01

    told, cfg2 = _standon_motion(cfg, st, [Item()])
    assert told == MotionLimits(0.15, 0.3, -1e-6, 1e-6)
    assert cfg2.standon_limits == told
    sample = st.sample
    tall = predict(sample, cfg.standon_limits, 5.0).ellipsoids[0].semi_axes()[0]
    flat = predict(sample, cfg2.standon_limits, 5.0).ellipsoids[0].semi_axes()[0]
    assert flat.min() < 0.5 * tall.min()
    # and the stand-on unit of the scenario states it
    assert units["stand_on"].cfg.agent_type == AGENT_GROUND
    assert units["stand_on"].cfg.motion.is_planar
    # nothing stated: the briefing holds
    told0, cfg3 = _standon_motion(cfg, st, [])
    assert told0 is None and cfg3 is cfg
    assert np.isfinite(told.v_max_mps)
