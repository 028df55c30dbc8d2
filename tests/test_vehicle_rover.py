"""The PX4 rover personality of sim_bridge (``--personality px4_rover``): PX4's rover offboard
rules on a simulated clock, then a real vehicle process driven with pymavlink as a user
drives a PX4 rover (udp, arm, stream SET_POSITION_TARGET_LOCAL_NED, request OFFBOARD).

Rules (PX4 ``docs/en/flight_modes/offboard.md``, rover sections): velocity ``vx, vy`` is
driven and ``z`` / accelerations are ignored; a differential rover's heading follows the
velocity; SET_ATTITUDE_TARGET is not supported; OFFBOARD engages only after the setpoint
stream has run at >= 2 Hz for more than a second.
"""

from __future__ import annotations

import math
import re
import time
from pathlib import Path

import numpy as np
import pytest
from _ports import free_port
from pymavlink.dialects.v20 import common as mavlink2
from test_vehicle_mavlink import Client

from sim_bridge.physics.diffdrive import DiffDriveParams
from sim_bridge.px4 import modes as pm
from sim_bridge.px4.params import MAV_PARAM_TYPE_INT32, pack_param, unpack_param
from sim_bridge.rover.control import StreamState, stream_arrival, stream_established
from sim_bridge.rover.params import ROVER_DEPLOY_PARAMS
from sim_bridge.rover.vehicle import RoverVehicle
from sim_bridge.vehicle_launcher import start_vehicle

_M = mavlink2
ROBOT = DiffDriveParams(track_width_m=0.3, wheel_speed_max_mps=1.0, wheel_accel_max_mps2=2.0,
                        wheel_time_constant_s=0.05)
OFFBOARD = (1, 6)  # DO_SET_MODE p1 custom flag, p2 main mode OFFBOARD
VEL_MASK = 0b110111000111  # 3527: velocity only (position, acceleration, yaw, yaw rate ignored)


def _msg(msg, src: int = 255):
    msg._header = _M.MAVLink_header(msg.id, srcSystem=src, srcComponent=190)
    return msg


def _cmd(v: RoverVehicle, cmd: int, *p: float) -> int:
    p = list(p) + [0.0] * (7 - len(p))
    return v.receive(_msg(_M.MAVLink_command_long_message(1, 1, cmd, 0, *p)), v.t_s)[0].result


def _velocity(v_north: float, v_east: float, *, v_down: float = 0.0, z: float = 0.0,
              accel: tuple[float, float, float] = (0.0, 0.0, 0.0), yaw: float = 0.0,
              mask: int = VEL_MASK):
    return _msg(_M.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, _M.MAV_FRAME_LOCAL_NED, mask, 0.0, 0.0, z, v_north, v_east, v_down, *accel,
        yaw, 0.0))


def _attitude():
    # Pitched forward 30 degrees at full thrust: what would drive a multicopter away.
    h = math.radians(30.0) / 2
    return _msg(_M.MAVLink_set_attitude_target_message(
        0, 1, 1, 0, [math.cos(h), 0.0, math.sin(h), 0.0], 0.0, 0.0, 0.0, 1.0))


def _stream(v: RoverVehicle, make, duration_s: float, rate_hz: float = 10.0) -> list:
    out, end, next_sp = [], v.t_s + duration_s, v.t_s
    while v.t_s < end - 1e-9:
        if v.t_s >= next_sp - 1e-9:
            out += v.receive(make(), v.t_s)
            next_sp += 1.0 / rate_hz
        out += v.advance(v.t_s + 0.004)
    return out


def _rover() -> RoverVehicle:
    v = RoverVehicle(1, ROBOT)
    v.set_param("RO_YAW_P", 5.0)  # five times PX4's default: turns in about a second
    return v


def _armed() -> RoverVehicle:
    v = _rover()
    assert _cmd(v, _M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == pm.MavResult.ACCEPTED
    return v


def _driving(make) -> RoverVehicle:
    v = _armed()
    _stream(v, make, 1.2)
    assert _cmd(v, _M.MAV_CMD_DO_SET_MODE, *OFFBOARD) == pm.MavResult.ACCEPTED
    return v


# --- the stream gate (pure) -------------------------------------------------------------------
def test_stream_counts_as_established_only_after_more_than_a_second_at_two_hz():
    s = StreamState()
    for t in (0.0, 0.5, 1.0):
        s = stream_arrival(s, t)
    assert not stream_established(s, 1.0)  # exactly 1 s: not "more than"
    assert stream_established(s, 1.01)
    assert not stream_established(s, 1.6)  # last setpoint older than the 2-Hz period
    s = stream_arrival(s, 1.7)  # after a 0.7 s gap the stream starts over
    assert s.t_start_s == 1.7 and not stream_established(s, 2.5)


# --- the rover on a simulated clock ------------------------------------------------------------
def test_no_offboard_before_one_second_of_setpoints_at_two_hz_or_more():
    v = _armed()
    _stream(v, lambda: _velocity(0.5, 0.0), 0.9)
    assert _cmd(v, _M.MAV_CMD_DO_SET_MODE, *OFFBOARD) == pm.MavResult.TEMPORARILY_REJECTED
    _stream(v, lambda: _velocity(0.5, 0.0), 0.3)
    assert _cmd(v, _M.MAV_CMD_DO_SET_MODE, *OFFBOARD) == pm.MavResult.ACCEPTED
    assert v.commander.mode is pm.FlightMode.OFFBOARD

    slow = _armed()
    _stream(slow, lambda: _velocity(0.5, 0.0), 3.0, rate_hz=1.5)  # fresh within 1 s, < 2 Hz
    assert _cmd(slow, _M.MAV_CMD_DO_SET_MODE, *OFFBOARD) == pm.MavResult.TEMPORARILY_REJECTED
    assert slow.commander.mode is pm.FlightMode.HOLD


def test_arming_in_offboard_needs_the_established_stream_too():
    v = _rover()
    _stream(v, lambda: _velocity(0.5, 0.0), 1.2)
    assert _cmd(v, _M.MAV_CMD_DO_SET_MODE, *OFFBOARD) == pm.MavResult.ACCEPTED
    v.advance(v.t_s + 0.7)  # setpoints stop: the stream is no longer at 2 Hz when arming
    assert v.commander.mode is pm.FlightMode.OFFBOARD
    assert _cmd(v, _M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == pm.MavResult.TEMPORARILY_REJECTED


def test_velocity_setpoints_drive_and_the_heading_follows_their_direction():
    v = _driving(lambda: _velocity(0.0, -0.5, yaw=0.0))  # west; the yaw field says north
    _stream(v, lambda: _velocity(0.0, -0.5, yaw=0.0), 6.0)
    yaw = v.state.drive.yaw_rad  # ENU: west is pi
    assert abs(math.remainder(yaw - math.pi, 2 * math.pi)) < math.radians(5.0)
    p = v.local_p_m()
    assert p[0] < -1.5 and abs(p[1]) < 0.2  # driven west (ENU x negative), not north
    assert float(np.hypot(*v.state.v_mps[:2])) == pytest.approx(0.5, abs=0.05)


def test_z_vz_and_acceleration_fields_are_ignored():
    plain = _driving(lambda: _velocity(0.4, 0.0))
    _stream(plain, lambda: _velocity(0.4, 0.0), 4.0)
    noisy = lambda: _velocity(0.4, 0.0, v_down=-3.0, z=-5.0, accel=(9.0, -9.0, -9.0),  # noqa: E731
                              mask=0b110000000000)  # every position/velocity/accel field "used"
    odd = _driving(noisy)
    _stream(odd, noisy, 4.0)
    assert odd.local_p_m() == pytest.approx(plain.local_p_m(), abs=1e-9)
    assert odd.local_p_m()[2] == ROBOT.ground_z_m
    assert odd.local_p_m()[1] > 1.0  # it drove north


def test_set_attitude_target_is_not_obeyed():
    v = _driving(lambda: _velocity(0.5, 0.0))
    _stream(v, lambda: _velocity(0.5, 0.0), 3.0)
    assert float(np.hypot(*v.state.v_mps[:2])) > 0.4
    out = _stream(v, _attitude, 3.0)
    texts = [m.text for m in out if m.get_type() == "STATUSTEXT"]
    assert texts.count("SET_ATTITUDE_TARGET not supported for rovers") == 1
    # As PX4: the stream keeps offboard alive, but no rover controller drives it: it stops.
    assert v.commander.mode is pm.FlightMode.OFFBOARD
    assert float(np.hypot(*v.state.v_mps[:2])) < 1e-3
    assert v.local_p_m()[2] == ROBOT.ground_z_m

    still = _armed()  # attitude alone, from rest: offboard engages, nothing moves
    _stream(still, _attitude, 1.2)
    assert _cmd(still, _M.MAV_CMD_DO_SET_MODE, *OFFBOARD) == pm.MavResult.ACCEPTED
    _stream(still, _attitude, 2.0)
    assert np.allclose(still.local_p_m(), (0.0, 0.0, 0.0))


def test_no_takeoff_or_land_and_an_armed_rover_is_not_auto_disarmed():
    v = _armed()
    assert _cmd(v, _M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 500.0) == pm.MavResult.DENIED
    assert _cmd(v, _M.MAV_CMD_NAV_LAND) == pm.MavResult.DENIED
    assert _cmd(v, _M.MAV_CMD_DO_SET_MODE, 1, 4, 6) == pm.MavResult.DENIED  # AUTO.LAND
    v.advance(v.t_s + 12.0)  # past COM_DISARM_PRFLT (10 s): a rover is never "landed" armed
    assert v.commander.armed
    hb = v.build("HEARTBEAT")
    assert hb.type == _M.MAV_TYPE_GROUND_ROVER and hb.autopilot == _M.MAV_AUTOPILOT_PX4

    moving = _driving(lambda: _velocity(0.5, 0.0))
    _stream(moving, lambda: _velocity(0.5, 0.0), 1.0)
    assert _cmd(moving, _M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == pm.MavResult.ACCEPTED


def test_offboard_loss_stops_the_rover_in_the_loss_mode():
    v = _driving(lambda: _velocity(0.5, 0.0))
    v.set_param("COM_OBL_RC_ACT", 5)  # HOLD, as docs/deploy.md's rover section sets it
    _stream(v, lambda: _velocity(0.5, 0.0), 2.0)
    v.advance(v.t_s + 3.0)
    assert v.commander.mode is pm.FlightMode.HOLD and v.commander.failsafe == "offboard_loss"
    assert float(np.hypot(*v.state.v_mps[:2])) < 1e-3


# --- a real vehicle process, pymavlink as a user ---------------------------------------------
def _yaw_ned_deg(client: Client) -> float:
    att = client.wait(lambda m: m.get_type() == "ATTITUDE")
    return math.degrees(att.yaw)


def test_pymavlink_user_drives_the_rover_process_by_px4_rover_rules():
    port = free_port()
    with start_vehicle(1, port, vehicle="turtlebot3_burger",
                       extra_args=("--param", "RO_YAW_P=5")) as v:
        c = Client(port)
        try:
            hb = c.heartbeat()
            assert hb is not None, v.stderr_text()
            assert (hb.type, hb.autopilot) == (_M.MAV_TYPE_GROUND_ROVER, _M.MAV_AUTOPILOT_PX4)
            assert c.command(1, _M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0

            def west():  # 0.2 m/s west, with z, vz, accelerations and yaw all "set"
                c.conn.mav.set_position_target_local_ned_send(
                    0, 1, 1, _M.MAV_FRAME_LOCAL_NED, 0, 0.0, 0.0, -3.0, 0.0, -0.2, -1.0,
                    5.0, 5.0, 5.0, 0.0, 0.0)

            t0 = time.monotonic()
            c.pump(0.5, west)
            early = c.command(1, _M.MAV_CMD_DO_SET_MODE, 1, 6, setpoint=west)
            if time.monotonic() - t0 < 0.95:  # the ACK came before 1 s of setpoints
                assert early.result == _M.MAV_RESULT_TEMPORARILY_REJECTED
            c.pump(1.2, west)
            assert c.command(1, _M.MAV_CMD_DO_SET_MODE, 1, 6, setpoint=west).result == 0
            c.pump(4.0, west)
            pos = c.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED", setpoint=west)
            # A spot turn from east to west (~2 s at 90 deg/s), then 0.2 m/s west.
            assert pos.y < -0.25 and abs(pos.x) < 0.1 and pos.z == 0.0  # east negative: west
            assert abs(abs(_yaw_ned_deg(c)) - 90.0) < 5.0 and _yaw_ned_deg(c) < 0  # heading west

            def pitch():
                c.attitude(1, 1.0)

            c.pump(2.0, pitch)  # attitude setpoints: no motion, still OFFBOARD
            a = c.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED", setpoint=pitch)
            c.pump(1.0, pitch)
            b = c.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED", setpoint=pitch)
            assert math.hypot(b.x - a.x, b.y - a.y) < 0.01 and b.z == 0.0
            hb = c.heartbeat(setpoint=pitch)
            assert (hb.custom_mode >> 16) & 0xFF == 6  # OFFBOARD
            texts = [m.text for m in c.received if m.get_type() == "STATUSTEXT"]
            assert "SET_ATTITUDE_TARGET not supported for rovers" in texts
        finally:
            c.close()


def test_deploy_guides_rover_parameters_are_the_benchs_and_take_effect():
    text = (Path(__file__).resolve().parent.parent / "docs" / "deploy.md").read_text()
    block = re.search(r"```px4-rover\n(.*?)```", text, re.S).group(1)
    guide = [(w[2], float(w[3])) for w in (line.split() for line in block.splitlines())]
    assert guide == [(n, float(v)) for n, v in ROVER_DEPLOY_PARAMS]
    v = RoverVehicle(1, ROBOT)
    for name, value in guide:  # as a ground station's PARAM_SET, PX4 bytewise
        ptype = v.store.defs[v.store.index(name)].param_type
        echo = v.receive(_msg(_M.MAVLink_param_set_message(
            1, 1, name.encode(), pack_param(value, ptype), ptype)), 0.0)[0]
        assert unpack_param(echo.param_value, ptype) == pytest.approx(value)
    assert v.store.defs[v.store.index("COM_OBL_RC_ACT")].param_type == MAV_PARAM_TYPE_INT32
    assert v.config.offboard_loss_action == 5 and v.config.offboard_loss_timeout_s == 0.5


def test_telemetry_noise_on_a_rover_is_horizontal_only():
    from sim_bridge.physics.quadrotor import SensorNoise

    v = RoverVehicle(1, ROBOT, noise=SensorNoise(0.01, 0.01), rng=np.random.default_rng(3))
    msgs = [v.build("LOCAL_POSITION_NED") for _ in range(50)]
    assert np.std([m.x for m in msgs]) > 0.005 and np.std([m.y for m in msgs]) > 0.005
    assert all(m.z == 0.0 and m.vz == 0.0 for m in msgs)  # ground plane, as the logs must be
