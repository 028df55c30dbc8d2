"""Failsafes, modes, parameters and wire conversions of the sim_bridge vehicle on a simulated clock.

No sockets here: the pure commander (``px4_modes.transition``) and the socket-free
``Px4Vehicle`` are driven with explicit time, so every timer is checked exactly.
The real-process tests are in test_vehicle_mavlink.py / test_vehicle_mavsdk.py.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2
from scipy.spatial.transform import Rotation

from onboard.autopilot.dialect import decode_rotor_command, rotor_command_message
from onboard.config.vehicles import load_vehicle
from onboard.control.frames import quat_from_rotmat
from sim_bridge.px4 import modes as pm
from sim_bridge.px4.control import thrust_yaw_to_quat
from sim_bridge.px4.mavlink_io import (
    GeoOrigin,
    attitude_setpoint_from_wire,
    default_schedule,
    due_streams,
    enu_to_lla,
    lla_to_enu,
    position_setpoint_from_wire,
    split_frames,
    with_interval,
)
from sim_bridge.px4.params import (
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    commander_config,
    pack_param,
    px4_param_store,
    unpack_param,
)
from sim_bridge.px4.vehicle import Px4Vehicle

_M = mavlink2
CFG = pm.CommanderConfig()  # PX4 defaults: COM_OF_LOSS_T 1 s, COM_OBL_RC_ACT 0 ...
DT = 0.004  # the vehicle's 250 Hz control period
# Wire floats are float32: a unit quaternion survives with ~6e-8 relative error; 1e-6 covers
# the conversion chain (float32 in, float64 maths, scipy reference).
Q_TOL = 1e-6
GEO_TOL_M = 1e-3  # 1.1 km north: the series' error (1 cm/deg) is 0.1 mm here; 1 mm is slack
HOVER_TOL_M = 0.1
# In steady wind the velocity integrator (MPC_XY_VEL_I_ACC) removes the offset; the transient
# decays with a ~4.5 s time constant (measured: 0.19 m at 5 s, 7 mm at 20 s, 2 mm at 25 s).
WIND_HOLD_TOL_M = 0.02  # position hold error after settling in still air (PX4 accepts 0.1-0.3 m)


def _run(state, events, config=CFG):
    """Apply ``[(t, event), ...]``; returns the final state and all texts."""
    texts = []
    for t, ev in events:
        tr = pm.transition(state, ev, t, config)
        state = tr.state
        texts.extend(x.text for x in tr.texts)
    return state, texts


def _ticks(t0, t1, p=(0.0, 0.0, 0.0), landed=True):
    n = int(round((t1 - t0) / DT))
    return [(t0 + i * DT, pm.Tick(p, landed)) for i in range(n + 1)]


# --- PX4 mode encoding ------------------------------------------------------------------------
def test_custom_mode_words_match_px4():
    # Values from design/mavlink-vehicle.md, computed there from px4_custom_mode.h.
    assert pm.FlightMode.OFFBOARD.custom_mode == 393216
    assert pm.FlightMode.HOLD.custom_mode == 50593792
    assert pm.FlightMode.LAND.custom_mode == 100925440
    assert pm.FlightMode.TAKEOFF.custom_mode == 33816576
    assert pm.FlightMode.POSCTL.custom_mode == 196608
    for mode in pm.FlightMode:
        assert pm.FlightMode.from_custom_mode(mode.custom_mode) is mode
    assert pm.FlightMode.from_main_sub(4, 0) is pm.FlightMode.HOLD
    assert pm.FlightMode.from_main_sub(9, 0) is None


# --- commander: arming and modes -----------------------------------------------------------------
def test_arm_is_idempotent_and_disarm_in_air_needs_force():
    s = pm.initial_state()
    tr = pm.transition(s, pm.ArmCommand(True), 0.0, CFG)
    assert tr.result is pm.MavResult.ACCEPTED and tr.state.armed
    again = pm.transition(tr.state, pm.ArmCommand(True), 0.5, CFG)
    assert again.result is pm.MavResult.ACCEPTED and again.state == tr.state and not again.texts
    flying, _ = _run(tr.state, _ticks(0.0, 0.1, (0, 0, 1.0), landed=False))
    refused = pm.transition(flying, pm.ArmCommand(False), 0.2, CFG)
    assert refused.result is pm.MavResult.TEMPORARILY_REJECTED and refused.state.armed
    forced = pm.transition(flying, pm.ArmCommand(False, force=True), 0.2, CFG)
    assert forced.result is pm.MavResult.ACCEPTED and not forced.state.armed


def test_retried_mode_and_takeoff_commands_change_nothing():
    # Clients resend after 0.5 s when an ACK is lost: the retry must be a no-op.
    s = pm.initial_state()
    for ev in (pm.ModeCommand(pm.FlightMode.POSCTL), pm.TakeoffCommand(3.0)):
        first = pm.transition(s, ev, 1.0, CFG)
        s = pm.transition(first.state, pm.Tick((1.0, 2.0, 0.0), True), 1.004, CFG).state
        retry = pm.transition(s, ev, 1.5, CFG)
        assert first.result is retry.result is pm.MavResult.ACCEPTED and first.texts
        assert retry.state == s and not retry.texts  # latched target kept, no new text


def test_offboard_needs_fresh_setpoints():
    s = pm.initial_state()
    tr = pm.transition(s, pm.ModeCommand(pm.FlightMode.OFFBOARD), 5.0, CFG)
    assert tr.result is pm.MavResult.TEMPORARILY_REJECTED and tr.state.mode is pm.FlightMode.HOLD
    s = pm.transition(s, pm.SetpointArrived(), 5.0, CFG).state
    tr = pm.transition(s, pm.ModeCommand(pm.FlightMode.OFFBOARD), 5.0 + 0.99, CFG)
    assert tr.result is pm.MavResult.ACCEPTED and tr.state.mode is pm.FlightMode.OFFBOARD
    late = pm.transition(s, pm.ModeCommand(pm.FlightMode.OFFBOARD), 5.0 + 1.01, CFG)
    assert late.result is pm.MavResult.TEMPORARILY_REJECTED


def test_manual_modes_and_mission_are_denied_without_sticks():
    for mode in (pm.FlightMode.MANUAL, pm.FlightMode.STABILIZED, pm.FlightMode.ACRO,
                 pm.FlightMode.MISSION):
        tr = pm.transition(pm.initial_state(), pm.ModeCommand(mode), 0.0, CFG)
        assert tr.result is pm.MavResult.DENIED and tr.texts


# --- commander: failsafes ------------------------------------------------------------------------
def _flying_offboard(t0=0.0):
    s = pm.initial_state()
    s, _ = _run(s, [(t0, pm.SetpointArrived()), (t0, pm.ModeCommand(pm.FlightMode.OFFBOARD)),
                    (t0, pm.ArmCommand(True))])
    s, _ = _run(s, _ticks(t0, t0 + 0.1, (0, 0, 2.0), landed=False))
    return s


@pytest.mark.parametrize(
    ("action", "mode"),
    [(0, pm.FlightMode.POSCTL), (1, pm.FlightMode.ALTCTL), (3, pm.FlightMode.RTL),
     (4, pm.FlightMode.LAND), (5, pm.FlightMode.HOLD)],
)
def test_offboard_loss_switches_to_com_obl_rc_act_after_com_of_loss_t(action, mode):
    cfg = pm.CommanderConfig(offboard_loss_timeout_s=0.5, offboard_loss_action=action)
    s = _flying_offboard()  # last setpoint at t = 0
    before, texts = _run(s, _ticks(0.1, 0.5, (0, 0, 2.0), landed=False), cfg)
    assert before.mode is pm.FlightMode.OFFBOARD and not texts
    after, texts = _run(before, [(0.504, pm.Tick((0, 0, 2.0), False))], cfg)
    assert after.mode is mode and after.armed and after.failsafe == "offboard_loss"
    assert texts == [f"Offboard lost: switching to {mode.name}"]
    # Setpoints coming back do not grab control back (PX4 needs a new mode request).
    back, _ = _run(after, [(0.6, pm.SetpointArrived())] + _ticks(0.6, 0.7, (0, 0, 2), False), cfg)
    assert back.mode is mode


@pytest.mark.parametrize("action", [6, 7])
def test_offboard_loss_terminate_and_disarm(action):
    cfg = pm.CommanderConfig(offboard_loss_action=action)
    s, texts = _run(_flying_offboard(), _ticks(0.1, 1.1, (0, 0, 2.0), landed=False), cfg)
    assert not s.armed and s.terminated == (action == 6) and s.mode is pm.FlightMode.HOLD
    assert len(texts) == 1  # once, not on every tick
    if action == 6:
        assert pm.transition(s, pm.ArmCommand(True), 2.0, cfg).result is pm.MavResult.DENIED


def test_auto_disarm_preflight_after_com_disarm_prflt():
    s = pm.transition(pm.initial_state(), pm.ArmCommand(True), 1.0, CFG).state
    s, texts = _run(s, _ticks(1.0, 1.0 + 9.996))
    assert s.armed and not texts
    s, texts = _run(s, [(11.0, pm.Tick((0, 0, 0), True))])
    assert not s.armed and texts == ["Disarmed: no takeoff after arming"]


def test_auto_disarm_after_landing_com_disarm_land():
    s = pm.transition(pm.initial_state(), pm.ArmCommand(True), 0.0, CFG).state
    s, _ = _run(s, _ticks(0.0, 1.0, (0, 0, 1.0), landed=False))
    s, texts = _run(s, _ticks(1.004, 1.004 + 1.996))
    assert s.armed and texts == ["Landing detected"]
    s, texts = _run(s, [(3.004, pm.Tick((0, 0, 0), True))])
    assert not s.armed and texts == ["Disarmed after landing"]


def test_geofence_action_fires_once_per_breach():
    cfg = pm.CommanderConfig(geofence_max_hor_m=5.0, geofence_max_ver_m=3.0, geofence_action=4)
    s = pm.transition(pm.initial_state(), pm.ArmCommand(True), 0.0, cfg).state
    s, texts = _run(s, _ticks(0.0, 0.1, (4.9, 0.0, 2.9), landed=False), cfg)
    assert s.armed and not texts
    s, texts = _run(s, _ticks(0.104, 0.2, (0.0, 0.0, 3.1), landed=False), cfg)
    assert s.terminated and texts == ["Geofence breached: flight termination"]
    hold = pm.CommanderConfig(geofence_max_hor_m=5.0, geofence_action=2)
    s = pm.transition(pm.initial_state(), pm.ArmCommand(True), 0.0, hold).state
    s, texts = _run(s, _ticks(0.0, 0.1, (3.0, 4.1, 1.0), landed=False), hold)
    assert s.mode is pm.FlightMode.HOLD and s.failsafe == "geofence"
    assert texts == ["Geofence breached: switching to HOLD"]


def test_datalink_loss_only_after_a_gcs_was_seen():
    cfg = pm.CommanderConfig(datalink_loss_action=3, datalink_loss_timeout_s=5.0)
    s = pm.transition(pm.initial_state(), pm.ArmCommand(True), 0.0, cfg).state
    never, texts = _run(s, _ticks(0.0, 6.0, (0, 0, 1), landed=False), cfg)
    assert never.mode is pm.FlightMode.HOLD and not texts  # no GCS ever: nothing to lose
    s, _ = _run(s, [(0.0, pm.GcsHeartbeat())] + _ticks(0.0, 5.0, (0, 0, 1), False), cfg)
    assert s.mode is pm.FlightMode.HOLD
    s, texts = _run(s, [(5.004, pm.Tick((0, 0, 1), False))], cfg)
    assert s.mode is pm.FlightMode.LAND and texts == ["Data link lost: switching to LAND"]


def test_commander_config_rejects_out_of_range_values():
    with pytest.raises(ValueError, match="COM_OBL_RC_ACT"):
        pm.CommanderConfig(offboard_loss_action=8)
    with pytest.raises(ValueError, match="COM_OF_LOSS_T"):
        pm.CommanderConfig(offboard_loss_timeout_s=0.0)


# --- parameters ----------------------------------------------------------------------------------
def test_int32_params_travel_as_their_bit_pattern():
    # PX4 bytewise encoding: the float's bytes are the int32's bytes (independent reference:
    # struct reinterpretation of the wire float).
    wire = pack_param(4, MAV_PARAM_TYPE_INT32)
    assert struct.pack("<f", wire) == struct.pack("<i", 4)
    assert unpack_param(wire, MAV_PARAM_TYPE_INT32) == 4
    assert unpack_param(pack_param(-1, MAV_PARAM_TYPE_INT32), MAV_PARAM_TYPE_INT32) == -1
    assert pack_param(0.1, MAV_PARAM_TYPE_REAL32) == struct.unpack("<f", struct.pack("<f", 0.1))[0]


def test_param_store_validates_and_feeds_the_commander():
    store = px4_param_store(7, 0.42)
    assert store["MAV_SYS_ID"] == 7 and store["MPC_THR_HOVER"] == pytest.approx(0.42, abs=1e-7)
    for name in ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "NAV_DLL_ACT", "COM_DISARM_PRFLT",
                 "COM_DISARM_LAND", "GF_ACTION", "GF_MAX_HOR_DIST", "GF_MAX_VER_DIST",
                 "MIS_TAKEOFF_ALT", "MPC_THR_HOVER"):
        store.index(name)
    with pytest.raises(ValueError, match="COM_OBL_RC_ACT"):
        store.set("COM_OBL_RC_ACT", 9)
    with pytest.raises(ValueError, match="INT32"):
        store.set("GF_ACTION", 1.5)
    with pytest.raises(KeyError):
        store.set("NO_SUCH_PARAM", 1)
    cfg = commander_config(store.set("COM_OF_LOSS_T", 0.3).set("COM_OBL_RC_ACT", 4))
    assert cfg.offboard_loss_timeout_s == pytest.approx(0.3) and cfg.offboard_loss_action == 4


# --- stream schedule ---------------------------------------------------------------------------
def test_schedule_rates_and_message_interval():
    s = default_schedule(0.0)
    counts: dict[str, int] = {}
    for i in range(1, 1001):  # 4 s at 250 Hz
        s, names = due_streams(s, i * DT)
        for n in names:
            counts[n] = counts.get(n, 0) + 1
    # Over the closed window [0, 4] s a stream of rate f sends 4 f + 1 messages, give or take
    # one where a due time lands within rounding of the last tick.
    for name, hz in (("ATTITUDE", 100), ("LOCAL_POSITION_NED", 30), ("HEARTBEAT", 1),
                     ("HOME_POSITION", 0.5), ("SYS_STATUS", 5)):
        assert abs(counts[name] - (4 * hz + 1)) <= 1, name
    s = with_interval(s, "ATTITUDE", -1, 4.0)
    assert math.isinf(s.interval_s("ATTITUDE"))
    s = with_interval(s, "ATTITUDE", 0, 4.0)
    assert s.interval_s("ATTITUDE") == pytest.approx(0.01)
    s = with_interval(s, "ATTITUDE", 50_000, 4.0)
    assert s.interval_s("ATTITUDE") == pytest.approx(0.05)
    with pytest.raises(KeyError):
        with_interval(s, "VFR_HUD", 1000, 4.0)


# --- wire conversions --------------------------------------------------------------------------
def _scipy_wxyz(r: Rotation) -> np.ndarray:
    x, y, z, w = r.as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


@given(st.floats(-3.0, 3.0), st.floats(-1.4, 1.4), st.floats(-3.1, 3.1))
def test_attitude_setpoint_ned_frd_to_enu_flu_matches_scipy(roll, pitch, yaw):
    # Independent reference: R_enu_flu = R_enu_ned R_ned_frd R_frd_flu with scipy matrices.
    r_ned_frd = Rotation.from_euler("ZYX", [yaw, pitch, roll])
    enu_ned = Rotation.from_matrix([[0, 1, 0], [1, 0, 0], [0, 0, -1]])
    frd_flu = Rotation.from_matrix([[1, 0, 0], [0, -1, 0], [0, 0, -1]])
    expected = _scipy_wxyz(enu_ned * r_ned_frd * frd_flu)
    q_wire = _scipy_wxyz(r_ned_frd).astype(np.float32)
    sp = attitude_setpoint_from_wire(4, tuple(float(c) for c in q_wire), (0.1, 0.2, 9.0), 0.5)
    got = np.array(sp.q_wxyz)
    assert min(np.abs(got - expected).max(), np.abs(got + expected).max()) < Q_TOL * 10
    assert sp.body_rates_radps == pytest.approx((0.1, -0.2, 0.0))  # FRD -> FLU, yaw ignored
    assert sp.thrust_norm == 0.5


@given(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(0.2, 1.0), st.floats(-3.1, 3.1))
def test_thrust_yaw_quaternion_equals_mellingers_matrix_construction(ax, ay, az, yaw):
    # Reference: the rotation matrix [x_B y_B z_B] of docs/quadrotor.md, converted by
    # onboard.control.frames.quat_from_rotmat (Shepperd), against the closed Z-X-Y Euler product.
    z_b = np.array([ax, ay, az]) / math.sqrt(ax * ax + ay * ay + az * az)
    x_c = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    y_b = np.cross(z_b, x_c)
    y_b /= np.linalg.norm(y_b)
    expected = quat_from_rotmat(np.column_stack([np.cross(y_b, z_b), y_b, z_b]))
    got = np.array(thrust_yaw_to_quat(tuple(z_b), yaw))
    assert np.abs(got - expected).max() < 1e-12 or np.abs(got + expected).max() < 1e-12


def test_attitude_setpoint_rejects_bad_fields_and_honours_mask():
    with pytest.raises(ValueError, match="thrust"):
        attitude_setpoint_from_wire(0, (1, 0, 0, 0), (0, 0, 0), 1.5)
    with pytest.raises(ValueError, match="unit"):
        attitude_setpoint_from_wire(0, (0.5, 0, 0, 0), (0, 0, 0), 0.5)
    rates = attitude_setpoint_from_wire(128 | 64, (0, 0, 0, 0), (1.0, 2.0, 3.0), math.nan)
    assert rates.q_wxyz is None and rates.thrust_norm is None
    assert rates.body_rates_radps == (1.0, -2.0, -3.0)


def test_position_setpoint_local_ned_to_enu():
    mask = 8 | 16 | 32 | 64 | 128 | 256 | 2048  # position + yaw only
    sp = position_setpoint_from_wire(1, mask, (1.0, 2.0, -3.0), (9, 9, 9), (9, 9, 9), 0.0, 9.0)
    assert sp.p_m == (2.0, 1.0, 3.0)
    assert all(math.isnan(c) for c in sp.v_mps + sp.a_mps2) and math.isnan(sp.yaw_rate_radps)
    assert sp.yaw_rad == pytest.approx(math.pi / 2)  # facing north: ENU yaw +90 deg
    with pytest.raises(ValueError, match="coordinate_frame"):
        position_setpoint_from_wire(8, 0, (0, 0, 0), (0, 0, 0), (0, 0, 0), 0.0, 0.0)


def test_geodesy_round_trip_and_scale():
    o = GeoOrigin(47.397742, 8.545594, 488.0)
    lat, lon, alt = enu_to_lla(o, (100.0, 200.0, 5.0))
    assert lla_to_enu(o, lat, lon, alt) == pytest.approx((100.0, 200.0, 5.0), abs=1e-9)
    # Independent reference: the standard series for the length of one degree of latitude on
    # WGS84, 111132.954 - 559.822 cos 2phi + 1.175 cos 4phi m (good to ~1 cm per degree).
    phi = math.radians(o.lat_deg)
    deg_m = 111132.954 - 559.822 * math.cos(2 * phi) + 1.175 * math.cos(4 * phi)
    north = lla_to_enu(o, o.lat_deg + 0.01, o.lon_deg, o.alt_m)[1]
    assert north == pytest.approx(0.01 * deg_m, abs=GEO_TOL_M)
    with pytest.raises(ValueError, match="lat_deg"):
        GeoOrigin(91.0, 0.0, 0.0)


def test_split_frames_finds_frames_and_counts_garbage():
    mav = _M.MAVLink(None, srcSystem=9, srcComponent=1)
    a = _M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav)
    b = _M.MAVLink_ping_message(5, 1, 0, 0).pack(mav)
    frames, skipped = split_frames(b"\x00\x01" + a + b"\x55" + b + a[:5])
    assert [bytes(f) for f in frames] == [a, b] and skipped == 2 + 1 + 5


def test_rotor_command_convention_round_trip_and_bounds():
    msg = rotor_command_message(3, (100.0, 200.0, 300.0, 400.0), time_usec=7)
    mav = _M.MAVLink(None, srcSystem=1, srcComponent=191)
    decoded = _M.MAVLink(None).decode(bytearray(msg.pack(mav)))
    rc = decode_rotor_command(decoded)
    assert rc.rotor_radps == (100.0, 200.0, 300.0, 400.0) and rc.target_system == 3
    assert decode_rotor_command(_M.MAVLink_set_actuator_control_target_message(
        0, 0, 3, 1, [0.0] * 8)) is None  # PX4 group 0: not ours
    with pytest.raises(ValueError, match="rotor_radps"):
        rotor_command_message(3, (100.0, -1.0, 0.0, 0.0))


# --- the socket-free vehicle on a simulated clock -------------------------------------------------
def _cmd(v: Px4Vehicle, command: int, *params: float, t: float | None = None):
    p = list(params) + [0.0] * (7 - len(params))
    msg = _M.MAVLink_command_long_message(v.sysid, 1, command, 0, *p)
    msg._header = _M.MAVLink_header(msg.id, srcSystem=1, srcComponent=191)
    return v.receive(msg, v.t_s if t is None else t)


def _from_gcs(msg, src=(1, 191)):
    msg._header = _M.MAVLink_header(msg.id, srcSystem=src[0], srcComponent=src[1])
    return msg


def _attitude_sp(v: Px4Vehicle, thrust: float):
    return v.receive(_from_gcs(_M.MAVLink_set_attitude_target_message(
        0, v.sysid, 1, 7, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, thrust)), v.t_s)


def _texts(msgs):
    return [m.text for m in msgs if m.get_type() == "STATUSTEXT"]


@pytest.fixture(scope="module")
def crazyflie():
    return load_vehicle("crazyflie")


def test_vehicle_takeoff_hold_and_land_on_simulated_clock(crazyflie):
    v = Px4Vehicle(1, crazyflie)
    assert _cmd(v, _M.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0].result == 0
    ack = _cmd(v, _M.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7)[0]
    assert ack.result == 0
    out = v.advance(8.0)
    assert "Takeoff complete: HOLD" in _texts(out)
    assert v.local_p_m()[2] == pytest.approx(2.5, abs=HOVER_TOL_M)
    assert abs(v.local_p_m()[0]) < HOVER_TOL_M and abs(v.local_p_m()[1]) < HOVER_TOL_M
    _cmd(v, _M.MAV_CMD_NAV_LAND)
    out = v.advance(16.0)
    assert _texts(out)[-2:] == ["Landing detected", "Disarmed after landing"]
    assert not v.commander.armed and v.state.on_ground and not v.state.crashed


def test_vehicle_offboard_loss_failsafe_on_simulated_clock(crazyflie):
    v = Px4Vehicle(1, crazyflie)
    _attitude_sp(v, 0.0)
    assert _cmd(v, _M.MAV_CMD_DO_SET_MODE, 1, 6, 0)[0].result == 0
    assert _cmd(v, _M.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0].result == 0
    texts = []
    for _ in range(100):  # 2 s of setpoints at 50 Hz with hover-plus thrust: climb
        _attitude_sp(v, 0.6)
        texts += _texts(v.advance(v.t_s + 0.02))
    assert v.local_p_m()[2] > 0.3 and v.commander.mode is pm.FlightMode.OFFBOARD
    t_last = v.t_s
    out = v.advance(t_last + 1.2)  # setpoints stop
    assert "Offboard lost: switching to POSCTL" in _texts(out)
    assert v.commander.mode is pm.FlightMode.POSCTL and v.commander.armed
    hb = v.build("HEARTBEAT")
    assert hb.custom_mode == pm.FlightMode.POSCTL.custom_mode and hb.system_status == 5


def test_vehicle_param_set_changes_the_failsafe(crazyflie):
    v = Px4Vehicle(1, crazyflie)
    wire = pack_param(4, MAV_PARAM_TYPE_INT32)
    out = v.receive(_from_gcs(_M.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", wire,
                                                           MAV_PARAM_TYPE_INT32)), 0.0)
    assert out[0].get_type() == "PARAM_VALUE" and out[0].param_value == wire
    assert v.config.offboard_loss_action == 4
    bad = v.receive(_from_gcs(_M.MAVLink_param_set_message(
        1, 1, b"COM_OBL_RC_ACT", pack_param(42, MAV_PARAM_TYPE_INT32), MAV_PARAM_TYPE_INT32)),
        0.0)
    assert bad[0].param_value == wire and "COM_OBL_RC_ACT" in _texts(bad)[0]


def test_vehicle_answers_unknown_commands_unsupported_and_ignores_other_targets(crazyflie):
    v = Px4Vehicle(1, crazyflie)
    assert _cmd(v, _M.MAV_CMD_DO_SET_SERVO, 1, 1500)[0].result == pm.MavResult.UNSUPPORTED
    other = _M.MAVLink_command_long_message(2, 1, _M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0,
                                            0, 0, 0, 0)
    assert v.receive(_from_gcs(other), 0.0) == [] and not v.commander.armed


def test_vehicle_is_deterministic(crazyflie):
    def fly():
        v = Px4Vehicle(1, crazyflie)
        _cmd(v, _M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        _cmd(v, _M.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7)
        v.advance(3.0)
        return v.state.p_m.copy(), v.state.q_wxyz.copy()

    a, b = fly(), fly()
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_rotor_commands_only_act_in_offboard(crazyflie):
    v = Px4Vehicle(1, crazyflie)
    hover = crazyflie.hover_rotor_radps
    msg = _from_gcs(rotor_command_message(1, (hover * 1.1,) * 4))
    v.receive(msg, 0.0)
    assert _cmd(v, _M.MAV_CMD_DO_SET_MODE, 1, 6, 0)[0].result == 0
    assert _cmd(v, _M.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0].result == 0
    for _ in range(50):
        v.receive(msg, v.t_s)
        v.advance(v.t_s + 0.02)
    assert v.local_p_m()[2] > 0.05  # 21 % more thrust than hover climbs


def test_hold_rejects_steady_wind_with_its_integrator(crazyflie):
    from sim_bridge.physics.quadrotor import Quadrotor
    from sim_bridge.physics.wind import wind_model

    # 2 m/s east on the crazyflie's rotor drag: 0.45 m/s^2 of disturbance, 4.6 % of g.
    wind = wind_model((2.0, 0.0, 0.0), 0.0, 0, float(np.mean(crazyflie.drag_n_per_mps)))
    v = Px4Vehicle(1, crazyflie, quadrotor=Quadrotor(crazyflie, wind=wind))
    _cmd(v, _M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    _cmd(v, _M.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7)
    v.advance(25.0)
    east, north, up = v.local_p_m()
    assert v.commander.mode is pm.FlightMode.HOLD
    assert math.hypot(east, north) < WIND_HOLD_TOL_M and abs(up - 2.5) < WIND_HOLD_TOL_M
    with pytest.raises(ValueError, match="wind-mps"):
        wind_model((30.0, 0.0, 0.0), 0.0, 0, 0.01)


_EVENTS = st.one_of(
    st.builds(pm.ArmCommand, st.booleans(), st.booleans()),
    st.builds(pm.ModeCommand, st.sampled_from(list(pm.FlightMode))),
    st.builds(pm.TakeoffCommand, st.floats(-5.0, 50.0) | st.just(math.nan)),
    st.just(pm.LandCommand()), st.just(pm.ReturnCommand()), st.just(pm.SetpointArrived()),
    st.just(pm.GcsHeartbeat()),
    st.builds(pm.Tick, st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(0, 10)),
              st.booleans(), st.booleans()),
)


@given(st.lists(st.tuples(st.floats(0.0, 0.5), _EVENTS), max_size=60),
       st.integers(0, 7), st.sampled_from([0, 1, 2, 3, 5, 6]), st.integers(0, 5))
def test_commander_invariants_under_random_event_sequences(steps, obl, dll, gf):
    cfg = pm.CommanderConfig(offboard_loss_action=obl, datalink_loss_action=dll,
                             geofence_action=gf, geofence_max_hor_m=10.0,
                             datalink_loss_timeout_s=5.0)
    s, t = pm.initial_state(), 0.0
    for dt, ev in steps:
        t += dt
        tr = pm.transition(s, ev, t, cfg)
        is_command = isinstance(ev, (pm.ArmCommand, pm.ModeCommand, pm.TakeoffCommand,
                                     pm.LandCommand, pm.ReturnCommand))
        assert (tr.result is not None) == is_command  # every command gets an ACK result
        s = tr.state
        assert not (s.terminated and s.armed)
        assert s.armed == (not math.isnan(s.t_armed_s))
        assert s.mode in pm.FLYABLE_MODES  # refused modes are never entered
        if s.mode is pm.FlightMode.OFFBOARD and isinstance(ev, pm.Tick):
            assert s.offboard_signal_fresh(t, cfg)  # a stale OFFBOARD never survives a tick
        assert all(len(x.text) <= 50 for x in tr.texts)  # fits STATUSTEXT


def test_vehicle_commander_state_is_exactly_the_pure_transitions(crazyflie, monkeypatch):
    # The object holds the state but every change goes through px4_modes.transition:
    # replaying the recorded events from the initial state gives the object's state.
    recorded = []
    real = pm.transition

    def spy(state, event, t, config):
        recorded.append((event, t, config))
        return real(state, event, t, config)

    monkeypatch.setattr(pm, "transition", spy)
    v = Px4Vehicle(1, crazyflie)
    _cmd(v, _M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    _cmd(v, _M.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7)
    v.advance(4.0)
    _cmd(v, _M.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    v.advance(6.0)
    s = pm.initial_state()
    for event, t, config in recorded:
        s = real(s, event, t, config).state
    assert len(recorded) > 1000 and s == v.commander


def test_telemetry_noise_has_its_sigma_and_is_deterministic_by_seed(crazyflie):
    from sim_bridge.physics.quadrotor import SensorNoise

    # 4000 samples: the sample standard deviation is within 3/sqrt(2 N) = 3.4 % of sigma
    # with probability > 99.7 % (chi distribution, normal approximation); 5 % leaves slack.
    n, sigma_p, sigma_v = 4000, 0.05, 0.02

    def samples(seed):
        v = Px4Vehicle(1, crazyflie, noise=SensorNoise(sigma_p, sigma_v),
                       rng=np.random.default_rng(seed))
        msgs = [v.build("LOCAL_POSITION_NED") for _ in range(n)]
        return np.array([[m.x, m.y, m.z, m.vx, m.vy, m.vz] for m in msgs])

    a, b = samples(7), samples(7)
    assert np.array_equal(a, b)  # same seed, same telemetry
    std = a.std(axis=0)
    assert np.all(np.abs(std[:3] / sigma_p - 1) < 0.05)
    assert np.all(np.abs(std[3:] / sigma_v - 1) < 0.05)
    with pytest.raises(ValueError, match="rng"):
        Px4Vehicle(1, crazyflie, noise=SensorNoise(0.1, 0.1))
