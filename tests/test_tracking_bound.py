"""Tracking error measured, declared and shared (issue 12, item 2).

The stand-on states its measured state and current tracking bound in every ``S_S``; beyond
its declared bound it says so (``tracking_bound_exceeded``) and pushes. The give-way's margins
use the larger of the declared and the told bound. The closed loop here steps the real units
over a one-step link with the stand-on pushed off its reference (the flown position is the
reference plus the disturbance, as in the lockstep's kinematic model).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from onboard.config.channels import load_channel
from onboard.config.scenarios import load_scenario
from onboard.config.vehicles import declared_tracking_bounds_m
from onboard.link.messages import Request, StandOnData
from onboard.units.build import build_units
from onboard.units.events import EventType
from onboard.units.interfaces import LocalState
from onboard.units.standon import standon_init, standon_step

SCENARIO = Path(__file__).resolve().parent / "scenarios" / "pushed_off.toml"
PUSH_T_S = 8.0  # from t = 8 s the stand-on is pushed towards the give-way
#: The push ends this far from where the give-way was when it began [m]: below s_min = 1.5 m.
PUSH_END_GAP_M = 1.0
RAMP_S, HOLD_S, BACK_S = 4.0, 3.0, 2.0  # peak push speed 1.96 m/s: within v_max 2.1


def _units(path=SCENARIO):
    scen = load_scenario(path)
    return scen, build_units(scen, "event", load_channel(scen.channel.file),
                             declared_tracking_bounds_m(scen), emit_prediction=False)


def _push(t: float) -> tuple[float, float]:
    """Share of the push [0..1] and its rate [1/s]: a smooth ramp, held, then a smooth
    return (what a gust does to a controller)."""
    def ramp(u: float, span: float) -> tuple[float, float]:
        u = min(max(u / span, 0.0), 1.0)
        return 0.5 - 0.5 * math.cos(math.pi * u), 0.5 * math.pi * math.sin(math.pi * u) / span
    up, dup = ramp(t - PUSH_T_S, RAMP_S)
    down, ddown = ramp(t - PUSH_T_S - RAMP_S - HOLD_S, BACK_S)
    return up - down, dup - ddown


def _untold(msg):
    """``S_S`` as before issue 12: the reference only, no measured state, no bound."""
    if not isinstance(msg, StandOnData):
        return msg
    return dataclasses.replace(msg, p_meas_m=None, v_meas_mps=None, t_meas_s=None,
                               tracking_bound_m=0.0)


def _fly(tell: bool = True, t_end: float = 20.0, path=SCENARIO, standon_pushed=True,
         gw_off=None, setup=None):
    """Both units over a lossless one-step link; the separation is between the flown
    positions. ``standon_pushed``: the stand-on's push of this module; ``gw_off(t)``: the
    give-way's flown position off its plan [m] (None: on it); ``setup(units)`` runs
    before the first step. Returns (min separation [m], give-way events, stand-on
    events); with ``gw_off`` also the give-way's last state."""
    scen, units = _units(path)
    if setup is not None:
        setup(units)
    so, gw = units["stand_on"], units["give_way"]
    dt = 1.0 / scen.control_hz
    trajs = {"stand_on": so.cfg.desired, "give_way": gw.cfg.desired}
    in_flight: list = []
    s_min = math.inf
    ev_g, ev_s = [], []
    push = np.zeros(3)  # the full push [m], set when it begins
    for k in range(int(round(t_end / dt)) + 1):
        t = k * dt
        box = {"stand_on": [], "give_way": []}
        for dst, msg in in_flight:
            box[dst].append(SimpleNamespace(msg=msg, t_rx_s=t))
        in_flight = []
        w_s, w_g = trajs["stand_on"], trajs["give_way"]
        if standon_pushed and not push.any() and t >= PUSH_T_S:
            # Straight at the give-way, to PUSH_END_GAP_M from where it is now.
            gap = w_g.eval(t) - w_s.eval(t)
            d = float(np.linalg.norm(gap))
            push = gap * (d - PUSH_END_GAP_M) / d
        share, rate = _push(t)
        p_s = w_s.eval(t) + share * push
        v_s = w_s.eval(t, 1) + rate * push
        o_s = so.step(t, LocalState(p_s, v_s), box["stand_on"])
        off_g = np.zeros(3) if gw_off is None else gw_off(t)
        o_g = gw.step(t, LocalState(w_g.eval(t) + off_g, w_g.eval(t, 1)), box["give_way"])
        trajs["stand_on"], trajs["give_way"] = o_s.trajectory, o_g.trajectory
        in_flight += [("give_way", m if tell else _untold(m)) for m in o_s.outbox]
        in_flight += [("stand_on", m) for m in o_g.outbox]
        ev_s += [(t, e) for e in o_s.events]
        ev_g += [(t, e) for e in o_g.events]
        s_min = min(s_min, float(np.linalg.norm(p_s - trajs["give_way"].eval(t) - off_g)))
    return (s_min, ev_g, ev_s) if gw_off is None else (s_min, ev_g, ev_s, gw.state)


def test_give_way_replans_with_the_told_bound_and_keeps_s_min():
    s_min_m = load_scenario(SCENARIO).separation.s_min_m
    told, ev_g, ev_s = _fly(tell=True)
    untold, ev_g0, _ = _fly(tell=False)
    # The stand-on noticed and said so once; the give-way heard it and changed its plan.
    (t_exceeded,) = [t for t, e in ev_s if e.type == EventType.TRACKING_BOUND_EXCEEDED]
    assert PUSH_T_S < t_exceeded < PUSH_T_S + 0.5 * RAMP_S
    heard = [t for t, e in ev_g if e.type == EventType.PEER_TRACKING_BOUND]
    assert heard and heard[0] > PUSH_T_S
    changes = [t for t, e in ev_g if e.type in (EventType.PROACTIVE, EventType.REACTIVE)
               and t >= heard[0]]
    assert changes, "the give-way did not re-plan on the larger margin"
    assert told >= s_min_m, f"s_min lost with the bound shared: {told:.3f} m"
    # The same push with the give-way not told (the old S_S): it flies on and loses s_min.
    assert not [e for _, e in ev_g0 if e.type == EventType.PEER_TRACKING_BOUND]
    assert untold < s_min_m, f"the push is not a threat without the bound: {untold:.3f} m"


def test_stand_on_sends_measured_state_and_pushes_a_growing_bound():
    _, units = _units()
    so = units["stand_on"]
    cfg, st = so.cfg, standon_init(so.cfg)
    w = cfg.desired
    here = LocalState(w.eval(3.0), w.eval(3.0, 1))
    req = SimpleNamespace(msg=Request(sender_id=2, seq=1, t_send_s=3.0), t_rx_s=3.0)
    st, out = standon_step(cfg, st, 3.0, here, [req])
    (reply,) = out.outbox
    assert reply.tracking_bound_m == cfg.tracking_bound_m == 0.2  # crazyflie's declared
    np.testing.assert_array_equal(reply.p_meas_m, here.p_m)
    pushes = []
    for k, off in enumerate((0.1, 0.3, 0.32, 0.5, 0.9)):  # off its reference by off m
        t = 3.2 + 0.2 * k
        local = LocalState(w.eval(t) + [0.0, off, 0.0], w.eval(t, 1))
        st, out = standon_step(cfg, st, t, local, [])
        pushes += [(off, m) for m in out.outbox]
        assert [e.type for e in out.events] == (
            [EventType.TRACKING_BOUND_EXCEEDED] if off == 0.3 else [])
    # Pushed when the error first passed 0.2 m, then on each growth by a fifth of the bound
    # sent (0.32 is not), each with the measured position and the bound as it stood.
    assert [off for off, _ in pushes] == [0.3, 0.5, 0.9]
    for off, m in pushes:
        assert m.reply_to == 0 and not m.changed
        assert m.tracking_bound_m == pytest.approx(off)
        assert float(np.linalg.norm(m.p_meas_m - m.p_m)) == pytest.approx(off)


def test_the_stated_bound_falls_back_once_the_window_forgets_the_excursion():
    """The stand-on states its largest error of the last ``TRACK_WINDOW_S``, not of the
    whole mission: 0.5 m off for 1 s, then on its reference again, it states 0.5 m until
    the window has forgotten the excursion and its declared bound from then on; the
    give-way's ``e_S`` follows the newest S_S down (an older one, reordered, changes
    nothing). With the largest error ever kept (as before) the last assertions fail."""
    from onboard.units.interfaces import TRACK_WINDOW_S, told_standon_bound_m

    _, units = _units()
    so = units["stand_on"]
    cfg, st = so.cfg, standon_init(so.cfg)
    w = cfg.desired
    declared = cfg.tracking_bound_m

    def reply_at(t, off):
        nonlocal st
        local = LocalState(w.eval(t) + [0.0, off, 0.0], w.eval(t, 1))
        req = SimpleNamespace(msg=Request(sender_id=2, seq=int(t * 100), t_send_s=t),
                              t_rx_s=t)
        st, out = standon_step(cfg, st, t, local, [req])
        return [m for m in out.outbox if m.reply_to == int(t * 100)][0]

    stated = {t: reply_at(t, 0.5 if 3.0 <= t < 4.0 else 0.0).tracking_bound_m
              for t in np.arange(2.0, 4.0 + TRACK_WINDOW_S + 2.0, 0.5)}
    assert stated[2.0] == pytest.approx(declared)
    assert stated[3.5] == pytest.approx(0.5)
    assert stated[3.5 + TRACK_WINDOW_S - 0.5] == pytest.approx(0.5)  # still remembered
    last = max(stated)
    assert stated[last] == pytest.approx(declared) and last > 3.5 + TRACK_WINDOW_S

    # The give-way side: the newest S_S's bound, whichever way it went.
    def s_s(t, bound):
        msg = StandOnData(1, int(t * 10), t, w.eval(t), w.eval(t, 1), [0.0, 0.0, 0.0],
                          tracking_bound_m=bound)
        return SimpleNamespace(msg=msg, t_rx_s=t)

    events: list = []
    told = told_standon_bound_m((-math.inf, 0.0), declared, 5.0, [s_s(5.0, 0.5)], events)
    assert told[1] == pytest.approx(0.5, rel=1e-6) and len(events) == 1
    told = told_standon_bound_m(told, declared, 13.0, [s_s(13.0, declared)], events)
    assert told[1] == pytest.approx(declared, rel=1e-6)
    reordered = told_standon_bound_m(told, declared, 13.1, [s_s(4.0, 0.9)], events)
    assert reordered == told and len(events) == 1


def test_the_formation_give_way_widens_its_stand_on_bound_when_told():
    """The circular give-way reads the stated bound as the relay's does: its stand-on
    sample (phase interval and height) grows with it, and it says so once."""
    from onboard.units.formation import formation_step

    scen = load_scenario("formation")
    units = build_units(scen, "event", load_channel(scen.channel.file),
                        declared_tracking_bounds_m(scen), emit_prediction=False)
    gw = units["give_way"]
    cfg, st = gw.cfg, gw.state
    declared = cfg.standon_error_m
    so = units["stand_on"].cfg.desired
    here = LocalState(np.asarray(cfg.desired.eval(0.0)), np.asarray(cfg.desired.eval(0.0, 1)))
    st, _ = formation_step(cfg, st, 0.0, here, [])
    st = dataclasses.replace(st, requests=((7, 0.0),), outstanding=True)
    told = 4.0 * declared
    reply = StandOnData(1, 3, 0.02, so.eval(0.02), so.eval(0.02, 1), [0.0, 0.0, 0.0],
                        reply_to=7, tracking_bound_m=told)
    st2, out = formation_step(cfg, st, 0.02, here, [SimpleNamespace(msg=reply, t_rx_s=0.02)])
    kinds = [ev.type for ev in out.events]
    assert kinds.count(EventType.PEER_TRACKING_BOUND) == 1
    assert st2.standon_observed_m == pytest.approx(told, rel=1e-6)
    assert st2.sample.z_error_m == pytest.approx(told, rel=1e-6) and told > declared
    # Told again the same: no second event, the bound stays.
    st3, out3 = formation_step(cfg, st2, 0.04, here, [])
    assert EventType.PEER_TRACKING_BOUND not in [ev.type for ev in out3.events]
    assert st3.standon_observed_m == st2.standon_observed_m


def test_the_give_way_tells_the_stand_on_its_own_bound_in_every_request():
    """The give-way's requests state its current bound; the stand-on records once when it
    rises past the first one stated (the give-way's declared bound), then per growth by a
    fifth. Decoded from the wire, so the field travels."""
    from test_messages import GW, pair

    scen, units = _units()
    so = units["stand_on"]
    cfg, st = so.cfg, standon_init(so.cfg)
    so_codec, gw_codec = pair()
    here = LocalState(np.asarray(cfg.desired.eval(0.0)), np.asarray(cfg.desired.eval(0.0, 1)))
    seen = []
    for k, bound in enumerate((0.19, 0.19, 0.30, 0.33, 0.40)):
        wire = gw_codec.encode(Request(GW, k + 1, 0.1 * k, tracking_bound_m=bound))
        req = so_codec.decode(wire, 0.0).msg
        assert req.tracking_bound_m == pytest.approx(bound, rel=1e-6)
        item = SimpleNamespace(msg=req, t_rx_s=0.1 * k)
        st, out = standon_step(cfg, st, 0.1 * k, here, [item])
        seen += [ev.details["error_m"] for ev in out.events
                 if ev.type == EventType.PEER_TRACKING_BOUND]
    # 0.30 is beyond 0.19; 0.33 is within a fifth of 0.30; 0.40 is beyond it.
    assert seen == [pytest.approx(0.30, rel=1e-6), pytest.approx(0.40, rel=1e-6)]


#: Two vehicles holding station 12.4 m apart (s_max = 13 m): ``w_G,d`` keeps the band with
#: the declared margin (0.2 m), not with a 1-m one.
STATION = """name = "station"
kind = "relay"
description = "Both hold station, 12.4 m apart"
seed = 1
duration_s = 30.0
physics_hz = 1000
control_hz = 50
[separation]
s_min_m = 1.5
s_max_m = 13.0
[standon]
vehicle = "crazyflie"
limits = { v_max_mps = 2.1, a_h_max_mps2 = 2.0, a_z_min_mps2 = -1.5, a_z_max_mps2 = 1.5, \
tilt_max_deg = 30.0 }
waypoints = [[0.0, 0.0, 0.0, 2.0], [30.0, 0.0, 0.0, 2.0]]
[giveway]
vehicle = "crazyflie"
limits = { v_max_mps = 3.15, a_h_max_mps2 = 6.0, a_z_min_mps2 = -4.0, a_z_max_mps2 = 4.0, \
tilt_max_deg = 30.0 }
waypoints = [[0.0, 0.0, 12.4, 2.0], [30.0, 0.0, 12.4, 2.0]]
[channel]
file = "default"
"""


def test_the_own_margin_returns_to_the_declared_bound_and_the_give_way_to_its_plan(tmp_path):
    """The give-way holds a hover 1.4 m inside its plan (where an escape's brake left it)
    and is pushed 1 m off it, then recovers. While the 1-m error is in its margin,
    ``w_G,d`` does not keep the band and the hover stays; once the window
    (``TRACK_WINDOW_S``) holds no error beyond the declared bound, the margin is the
    declared one again, the give-way re-plans and returns to ``w_G,d``. Before, the
    largest error ever seen stayed the margin and it hovered on for good."""
    from onboard.trajectories.trajectory import Trajectory
    from onboard.units.interfaces import TRACK_WINDOW_S

    path = tmp_path / "station.toml"
    path.write_text(STATION.replace("\\\n", ""))
    t_up, t_hold, t_down = 0.5, 1.0, 1.0  # the push: ramp to 1 m, held, back [s]

    def gw_off(t: float) -> np.ndarray:
        share = min(t / t_up, 1.0) if t < t_up + t_hold else max(
            1.0 - (t - t_up - t_hold) / t_down, 0.0)
        return np.array([0.0, share, 0.0])

    def in_hover(units):
        gw = units["give_way"]
        hover = Trajectory.hover(np.array([0.0, 11.0, 2.0]), 0.0, 30.0)
        gw.state = dataclasses.replace(gw.state, mode="proactive", trajectory=hover)

    # The last error beyond the declared 0.2 m comes 0.8 s into the push's way down; the
    # hold's 1-m errors leave the window TRACK_WINDOW_S after it ends.
    t_last = t_up + t_hold + 0.8 * t_down
    _, ev_g, _, st = _fly(t_end=t_last + TRACK_WINDOW_S + 2.0, path=path,
                          standon_pushed=False, gw_off=gw_off, setup=in_hover)
    exceeded = [t for t, e in ev_g if e.type == EventType.TRACKING_BOUND_EXCEEDED]
    assert len(exceeded) == 1 and exceeded[0] < t_up
    back = [t for t, e in ev_g if e.type == EventType.RETURN]
    assert back, "the give-way stayed in its hover"
    assert t_up + t_hold + TRACK_WINDOW_S < back[0] < t_last + TRACK_WINDOW_S + 0.5, back
    assert st.mode == "desired" and st.observed_error_m == 0.0 and st.track_window == ()


@pytest.mark.parametrize("seed", range(4))
def test_the_error_window_is_the_filtered_running_maximum(seed: int) -> None:
    """``excess_window`` keeps its pairs by bisection on the window's two orders: it must
    keep exactly the pairs a plain filter keeps (within TRACK_WINDOW_S, above the new
    error), over errors that rise, fall slowly (long windows), repeat exactly and stay
    below the bound; ``in_excursion`` likewise."""
    from onboard.units.interfaces import TRACK_WINDOW_S, excess_window, in_excursion

    rng = np.random.default_rng(seed)
    window: tuple = ()
    period = rng.uniform(20, 600)
    for k in range(6000):
        t = k * 0.004
        err = max(0.0, 0.2 + 0.15 * math.sin(k / period) + rng.normal(0.0, 0.01))
        if k % 97 == 0 and window:
            err = window[len(window) // 2][1]  # an error equal to one kept
        want = tuple(w for w in window if w[0] > t - TRACK_WINDOW_S and w[1] > err)
        want += ((t, err),) if err > 0.2 else ()
        assert in_excursion(window, t) == any(w[0] > t - TRACK_WINDOW_S for w in window)
        window = excess_window(window, t, err, 0.2)
        assert window == want, k


def test_the_margin_config_is_reused_only_for_its_own_config_and_margin() -> None:
    from onboard.units.giveway import _with_own_margin

    _, units = _units()
    cfg = units["give_way"].cfg
    a = _with_own_margin(cfg, 0.35)
    assert a.events.own_error_m == 0.35 and a == dataclasses.replace(
        cfg, events=dataclasses.replace(cfg.events, own_error_m=0.35))
    assert _with_own_margin(cfg, 0.35) is a
    assert _with_own_margin(cfg, 0.4).events.own_error_m == 0.4
    other = dataclasses.replace(cfg, standon_error_m=cfg.standon_error_m + 0.1)
    b = _with_own_margin(other, 0.4)
    assert b.standon_error_m == other.standon_error_m and b.events.own_error_m == 0.4
