"""The external-vision fusion core (sim_bridge.px4.vision) and the commander's position-loss
failsafe, on a simulated clock: delay compensation, gate, stale samples, loss and reset."""

from __future__ import annotations

import math

import pytest

from sim_bridge.px4 import modes as pm
from sim_bridge.px4 import vision as ev

DT = 0.004  # the vehicle's control period


def _cfg(delay_s=0.0, timeout_s=5.0, h=True, v=True):
    return ev.VisionConfig(h, v, delay_s, 0.1, 5.0, False, timeout_s)


def _circle(delay_s: float, latency_s: float, speed_mps: float = 1.0, seconds: float = 10.0):
    """Fly a 1 m circle at ``speed_mps``; poses at 50 Hz arrive ``latency_s`` late. Returns
    the largest estimate error after 3 s and the final estimate."""
    cfg = _cfg(delay_s)
    est = ev.initial((1.0, 0.0, 1.0), (0.0, 0.0, 0.0))
    pending, err, t, t_cap = [], 0.0, 0.0, 0.0
    w = speed_mps
    while t < seconds:
        if t >= t_cap:
            p = (math.cos(w * t), math.sin(w * t), 1.0)
            pending.append((t + latency_s, ev.VisionSample(p, (1e-4,) * 3, int(t * 1e6))))
            t_cap += 0.02
        while pending and pending[0][0] <= t:
            est, _ = ev.fuse(est, pending.pop(0)[1], t, cfg)
        a = (-w * w * math.cos(w * t), -w * w * math.sin(w * t), 0.0)
        est = ev.predict(est, a, t + DT, DT, cfg)
        t += DT
        if t > 3.0:
            err = max(err, math.dist(est.p_enu_m, (math.cos(w * t), math.sin(w * t), 1.0)))
    return err, est


def test_the_measured_delay_removes_the_lag_of_the_estimate():
    lagging, _ = _circle(delay_s=0.0, latency_s=0.030)
    matched, est = _circle(delay_s=0.030, latency_s=0.030)
    assert 0.025 < lagging < 0.04  # 1 m/s x 30 ms, fused as if it were new
    assert matched < 0.005
    assert est.valid and est.rejected_gate == 0


@pytest.mark.parametrize("delay_s", [0.1, 0.15, 0.3])
def test_long_delays_stay_stable(delay_s):
    """The correction made at the fusion time is carried forward to now; applied as a bare
    position shift the loop would be delayed by EKF2_EV_DELAY and oscillate."""
    err, est = _circle(delay_s=delay_s, latency_s=delay_s)
    assert err < 0.012 and est.valid


def _settled():
    cfg = _cfg()
    est = ev.initial((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    t = 0.0
    for k in range(100):
        est, _ = ev.fuse(est, ev.VisionSample((0.0, 0.0, 1.0), (1e-4,) * 3, k), t, cfg)
        for _ in range(5):
            est = ev.predict(est, (0.0, 0.0, 0.0), t + DT, DT, cfg)
            t += DT
    return est, t, cfg


def test_stale_and_jumping_samples_are_rejected():
    est, t, cfg = _settled()
    assert est.valid and abs(est.p_enu_m[2] - 1.0) < 0.01
    same, verdict = ev.fuse(est, ev.VisionSample((0.0, 0.0, 5.0), (1e-4,) * 3, 99), t, cfg)
    assert verdict == "stale" and same.p_enu_m == est.p_enu_m
    jumped, verdict = ev.fuse(est, ev.VisionSample((1.0, 0.0, 1.0), (1e-4,) * 3, 100), t, cfg)
    assert verdict == "jump" and jumped.p_enu_m == est.p_enu_m and jumped.rejected_gate == 1
    # A reset counter that moved on is a new sequence, not a stale one.
    _, verdict = ev.fuse(est, ev.VisionSample((0.0, 0.0, 1.0), (1e-4,) * 3, 5, 1), t, cfg)
    assert verdict == "fused"
    # Only the enabled axes are fused: a horizontal-only config ignores a height error.
    h_only = _cfg(v=False)
    out, verdict = ev.fuse(est, ev.VisionSample((0.0, 0.0, 3.0), (1e-4,) * 3, 101), t, h_only)
    assert verdict == "fused" and out.p_enu_m[2] == pytest.approx(est.p_enu_m[2], abs=1e-6)


def test_the_message_variance_is_floored_by_evp_noise():
    est, t, cfg = _settled()
    # 0.5 m off: inside the gate with the 0.1 m floor (5 sigma of sqrt(P + R) = 0.64 m), though
    # the message claims 1 mm; outside it (0.4 m) when the floor is 1 cm.
    _, verdict = ev.fuse(est, ev.VisionSample((0.5, 0.0, 1.0), (1e-6,) * 3, 100), t, cfg)
    assert verdict == "fused"
    tight = ev.VisionConfig(True, True, 0.0, 0.01, 5.0, False, 5.0)
    _, verdict = ev.fuse(est, ev.VisionSample((0.5, 0.0, 1.0), (1e-6,) * 3, 100), t, tight)
    assert verdict == "jump"


def test_loss_makes_the_position_invalid_and_the_next_pose_resets_it():
    est, t, cfg = _settled()
    short = _cfg(timeout_s=1.0)
    for _ in range(int(1.2 / DT)):
        est = ev.predict(est, (0.0, 0.0, 0.0), t + DT, DT, short)
        t += DT
    assert not est.valid
    drift = math.dist(est.p_enu_m, (0.0, 0.0, 1.0))
    assert drift > 0.01  # the IMU bias: dead reckoning drifts
    est, verdict = ev.fuse(est, ev.VisionSample((2.0, 0.0, 1.0), (1e-4,) * 3, 500), t, short)
    assert verdict == "reset" and est.valid and est.p_enu_m == (2.0, 0.0, 1.0)


def test_disabled_fusion_ignores_poses():
    est = ev.initial((0, 0, 0), (0, 0, 0))
    out, verdict = ev.fuse(est, ev.VisionSample((1, 1, 1), (1e-4,) * 3, 1), 0.0,
                           _cfg(h=False, v=False))
    assert verdict == "disabled" and out is est


def _flying(cfg: pm.CommanderConfig):
    s = pm.initial_state()
    for ev_ in (pm.Tick((0, 0, 0), True), pm.ArmCommand(True), pm.TakeoffCommand(2.0)):
        s = pm.transition(s, ev_, 0.0, cfg).state
    return pm.transition(s, pm.Tick((0, 0, 1.0), False), 1.0, cfg).state


def test_position_loss_in_flight_switches_to_land_once_and_is_reported():
    cfg = pm.CommanderConfig()
    s = _flying(cfg)
    tr = pm.transition(s, pm.Tick((0, 0, 1.0), False, position_valid=False), 2.0, cfg)
    assert tr.state.mode is pm.FlightMode.LAND and tr.state.failsafe == "position_loss"
    assert [t.text for t in tr.texts] == ["Local position lost (vision): switching to LAND"]
    again = pm.transition(tr.state, pm.Tick((0, 0, 1.0), False, position_valid=False), 2.1, cfg)
    assert again.texts == ()
    back = pm.transition(again.state, pm.Tick((0, 0, 1.0), False), 2.2, cfg)
    assert [t.text for t in back.texts] == ["Local position regained"]
    assert back.state.mode is pm.FlightMode.LAND  # it keeps landing: a user picks the mode


def test_no_position_on_the_ground_refuses_arming_instead():
    cfg = pm.CommanderConfig()
    s = pm.transition(pm.initial_state(), pm.Tick((0, 0, 0), True, healthy=False,
                                                  position_valid=False), 0.0, cfg).state
    assert s.mode is pm.FlightMode.HOLD and not s.position_lost
    tr = pm.transition(s, pm.ArmCommand(True), 0.1, cfg)
    assert tr.result is pm.MavResult.TEMPORARILY_REJECTED
