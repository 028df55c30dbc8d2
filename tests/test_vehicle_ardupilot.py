"""The ArduCopter personality of sim_bridge: pure core on a simulated clock, and a real
``giveway sim-bridge --personality ardupilot`` process driven by pymavlink the way ArduPilot
users drive SITL (``tcp:`` connection, ``set_mode('GUIDED')`` by name, ``arducopter_arm``).
"""

from __future__ import annotations

import subprocess
import sys
import time

import pytest
from _ports import free_tcp_port
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from onboard.config.vehicles import load_vehicle
from sim_bridge.ardupilot import modes as am
from sim_bridge.ardupilot.control import climb_rate_from_thrust
from sim_bridge.ardupilot.params import pack_c_cast, unpack_c_cast
from sim_bridge.ardupilot.vehicle import CopterVehicle
from sim_bridge.px4 import modes as pm
from sim_bridge.px4.params import MAV_PARAM_TYPE_INT8, MAV_PARAM_TYPE_INT32, pack_param
from sim_bridge.vehicle import sitl_link
from sim_bridge.vehicle_launcher import start_vehicle

_M = mavlink2
WAIT_S = 20.0  # any expected reply on a loaded 2-core machine


# --- pure core ------------------------------------------------------------------------------
def test_parameters_travel_c_cast_not_bytewise():
    assert pack_c_cast(8, MAV_PARAM_TYPE_INT32) == 8.0
    assert pack_param(8, MAV_PARAM_TYPE_INT32) != 8.0  # PX4's bytewise float is 1.1e-44
    assert unpack_c_cast(8.0, MAV_PARAM_TYPE_INT8) == 8
    assert isinstance(unpack_c_cast(8.0, MAV_PARAM_TYPE_INT8), int)
    assert unpack_c_cast(2.5, MAV_PARAM_TYPE_INT8) == 2.5  # left fractional: the store refuses


def test_thrust_is_a_climb_rate_demand_as_arducopter_maps_it():
    up, dn = 250.0, 150.0  # WPNAV_SPEED_UP / _DN defaults, cm/s
    assert climb_rate_from_thrust(0.5, up, dn) == 0.0
    assert climb_rate_from_thrust(1.0, up, dn) == pytest.approx(2.5)
    assert climb_rate_from_thrust(0.0, up, dn) == pytest.approx(-1.5)
    assert climb_rate_from_thrust(0.75, up, dn) == pytest.approx(1.25)
    assert climb_rate_from_thrust(7.0, up, dn) == pytest.approx(2.5)  # clipped to 0..1


def _vehicle(**params) -> CopterVehicle:
    v = CopterVehicle(1, load_vehicle("crazyflie"))
    for name, value in params.items():
        v.set_param(name, value)
    return v


def _msg(msg, src: int = 255):
    msg._header = _M.MAVLink_header(msg.id, srcSystem=src, srcComponent=190)
    return msg


def _cmd(v: CopterVehicle, cmd: int, *p: float) -> int:
    p = list(p) + [0.0] * (7 - len(p))
    replies = v.receive(_msg(_M.MAVLink_command_long_message(1, 1, cmd, 0, *p)), v.t_s)
    return replies[0].result


def _attitude(v: CopterVehicle, thrust: float) -> None:
    v.receive(_msg(_M.MAVLink_set_attitude_target_message(
        0, 1, 1, 7, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, thrust)), v.t_s)


def _fly_attitude(v: CopterVehicle, thrust: float, duration_s: float) -> None:
    end = v.t_s + duration_s
    while v.t_s < end:
        _attitude(v, thrust)
        v.advance(v.t_s + 0.02)


def _guided_nogps_airborne(**params) -> CopterVehicle:
    v = _vehicle(**params)
    assert _cmd(v, _M.MAV_CMD_DO_SET_MODE, 1, am.CopterMode.GUIDED_NOGPS) == 0
    assert _cmd(v, _M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    return v


def test_guided_nogps_thrust_half_holds_height_without_guid_options():
    v = _guided_nogps_airborne()
    _fly_attitude(v, 0.8, 1.5)  # climb at 0.6 * WPNAV_SPEED_UP
    z_climbed = v.local_p_m()[2]
    assert z_climbed > 0.5
    _fly_attitude(v, 0.5, 2.0)
    # 0.5 = zero climb rate: the velocity loop stops the climb within its ~0.2 s time
    # constant (PSC_VELZ_P = 5/s), so the height moves by less than 0.3 m after that.
    assert abs(v.local_p_m()[2] - z_climbed) < 0.3
    assert abs(v.state.v_mps[2]) < 0.05


def test_guid_options_8_makes_thrust_thrust():
    v = _guided_nogps_airborne(GUID_OPTIONS=8)
    _fly_attitude(v, 0.8, 0.6)  # 0.8 of max thrust on a 0.51-hover vehicle: ~5.6 m/s^2 up
    assert v.local_p_m()[2] > 0.3
    vz = v.state.v_mps[2]
    _fly_attitude(v, 0.3, 0.5)  # below hover thrust: ~4 m/s^2 down (as a climb rate it'd climb)
    assert v.state.v_mps[2] < vz - 1.0


def test_guid_timeout_levels_and_holds_height_when_setpoints_stop():
    v = _guided_nogps_airborne(GUID_TIMEOUT=0.5)
    _fly_attitude(v, 0.9, 1.5)
    v.advance(v.t_s + 3.0)  # no setpoints: after 0.5 s climb rate 0, level
    assert abs(v.state.v_mps[2]) < 0.05 and v.local_p_m()[2] > 1.0
    assert v.commander.armed and v.commander.mode is am.CopterMode.GUIDED_NOGPS


def test_setpoints_outside_guided_are_ignored():
    v = _vehicle()
    _attitude(v, 0.9)
    assert v.offboard is None and v.counters.rx_ignored == 1


def test_gcs_failsafe_is_keyed_on_sysid_mygcs_and_lands():
    v = _vehicle(FS_GCS_ENABLE=5, SYSID_MYGCS=250, FS_GCS_TIMEOUT=2.0)
    hb = _M.MAVLink_heartbeat_message(_M.MAV_TYPE_GCS, _M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    v.receive(_msg(hb, src=250), v.t_s)
    assert _cmd(v, _M.MAV_CMD_DO_SET_MODE, 1, am.CopterMode.GUIDED) == 0
    assert _cmd(v, _M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert _cmd(v, _M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0) == 0
    end = v.t_s + 6.0
    while v.t_s < end:
        v.receive(_msg(hb, src=255), v.t_s)  # a GCS, but not SYSID_MYGCS: does not count
        v.advance(v.t_s + 0.5)
    assert v.commander.failsafe == "gcs"
    assert v.commander.mode is am.CopterMode.LAND or not v.commander.armed


def test_gcs_failsafe_stays_quiet_with_heartbeats_from_mygcs():
    v = _vehicle(FS_GCS_ENABLE=5, SYSID_MYGCS=250, FS_GCS_TIMEOUT=2.0)
    hb = _M.MAVLink_heartbeat_message(_M.MAV_TYPE_GCS, _M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    assert _cmd(v, _M.MAV_CMD_DO_SET_MODE, 1, am.CopterMode.GUIDED) == 0
    assert _cmd(v, _M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert _cmd(v, _M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0) == 0
    end = v.t_s + 6.0
    while v.t_s < end:
        v.receive(_msg(hb, src=250), v.t_s)
        v.advance(v.t_s + 0.5)
    assert v.commander.failsafe == "" and v.commander.mode is am.CopterMode.GUIDED


def test_takeoff_only_in_guided_armed_and_landed():
    v = _vehicle()
    assert _cmd(v, _M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0) == _M.MAV_RESULT_FAILED
    assert _cmd(v, _M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == _M.MAV_RESULT_FAILED  # STABILIZE: no RC
    assert _cmd(v, _M.MAV_CMD_DO_SET_MODE, 1, am.CopterMode.AUTO) == _M.MAV_RESULT_FAILED
    assert _cmd(v, _M.MAV_CMD_DO_SET_MODE, 1, 99) == _M.MAV_RESULT_FAILED


def test_disarm_delay_disarms_an_armed_vehicle_that_never_takes_off():
    v = _vehicle(DISARM_DELAY=3)
    assert _cmd(v, _M.MAV_CMD_DO_SET_MODE, 1, am.CopterMode.GUIDED) == 0
    assert _cmd(v, _M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    v.advance(2.9)
    assert v.commander.armed
    v.advance(3.1)
    assert not v.commander.armed


def test_state_machine_answers_every_command_event():
    cfg = am.CopterConfig()
    s = am.initial_copter_state()
    for ev in (pm.ArmCommand(True), am.CopterModeCommand(4), pm.ArmCommand(True),
               pm.TakeoffCommand(2.0), pm.LandCommand(), pm.ReturnCommand()):
        tr = am.copter_transition(s, ev, 0.0, cfg)
        assert tr.result is not None
        s = tr.state
    assert s.mode is am.CopterMode.RTL and s.armed


# --- a real process, as ArduPilot users talk to SITL -----------------------------------------


def _wait(conn, pred, timeout_s: float = WAIT_S):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        msg = conn.recv_match(blocking=True, timeout=0.2)
        if msg is not None and pred(msg):
            return msg
    return None


def _ack(conn, command: int):
    return _wait(conn, lambda m: m.get_type() == "COMMAND_ACK" and m.command == command)


@pytest.mark.bench
def test_pymavlink_guided_takeoff_land_and_auto_disarm_like_sitl():
    port = free_tcp_port()
    with start_vehicle(1, url=f"tcpin:127.0.0.1:{port}", vehicle="crazyflie",
                       extra_args=("--personality", "ardupilot")) as v:
        conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255)
        try:
            hb = conn.wait_heartbeat(timeout=WAIT_S)
            assert hb is not None, v.stderr_text()
            assert (hb.type, hb.autopilot) == (_M.MAV_TYPE_QUADROTOR,
                                               _M.MAV_AUTOPILOT_ARDUPILOTMEGA)
            assert conn.flightmode == "STABILIZE"
            assert conn.mode_mapping()["GUIDED"] == 4
            conn.set_mode("GUIDED")
            assert _ack(conn, _M.MAV_CMD_DO_SET_MODE).result == _M.MAV_RESULT_ACCEPTED
            conn.arducopter_arm()
            assert _ack(conn, _M.MAV_CMD_COMPONENT_ARM_DISARM).result == 0
            conn.mav.command_long_send(1, 1, _M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 1.5)
            assert _ack(conn, _M.MAV_CMD_NAV_TAKEOFF).result == _M.MAV_RESULT_ACCEPTED
            # Take-off is done within 0.1 m of 1.5 m; GLOBAL_POSITION_INT is in mm.
            up = _wait(conn, lambda m: m.get_type() == "GLOBAL_POSITION_INT"
                       and m.relative_alt > 1400)
            assert up is not None and conn.flightmode == "GUIDED"
            conn.set_mode("LAND")
            assert _ack(conn, _M.MAV_CMD_DO_SET_MODE).result == _M.MAV_RESULT_ACCEPTED
            # LAND descends at LAND_SPEED 0.5 m/s (3 s) and disarms 1 s after touchdown.
            disarmed = _wait(conn, lambda m: m.get_type() == "HEARTBEAT"
                             and not m.base_mode & _M.MAV_MODE_FLAG_SAFETY_ARMED)
            assert disarmed is not None and conn.flightmode == "LAND"
            conn.mav.param_request_read_send(1, 1, b"GUID_OPTIONS", -1)
            pv = _wait(conn, lambda m: m.get_type() == "PARAM_VALUE")
            assert (pv.param_id, pv.param_value) == ("GUID_OPTIONS", 0.0)
            conn.param_set_send("GUID_OPTIONS", 8, _M.MAV_PARAM_TYPE_INT32)
            pv = _wait(conn, lambda m: m.get_type() == "PARAM_VALUE")
            assert pv.param_value == 8.0  # C cast: the value itself
        finally:
            conn.close()
        code, summary = v.stop()
    assert code == 0 and "handler_errors=0" in summary, summary


def test_sitl_port_layout_and_instance_offset():
    link = sitl_link(0)
    assert (link.mode, link.port, link.extra_ports) == ("tcpin", 5760, (5762, 5763))
    link = sitl_link(2)
    assert (link.port, link.extra_ports) == (5780, (5782, 5783))


@pytest.mark.bench
def test_cli_listens_on_all_three_sitl_ports_of_its_instance():
    instance = 43  # 6190/6192/6193: away from a real SITL on 5760 and other tests
    cmd = [sys.executable, "-m", "offboard.cli", "sim-bridge", "--sysid", "1",
           "--personality", "ardupilot", "-I", str(instance), "--vehicle", "crazyflie"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert "ports=6190,6192,6193" in line, line + proc.stderr.read()
        for port in (6190, 6192, 6193):
            conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255)
            try:
                hb = conn.wait_heartbeat(timeout=WAIT_S)
                assert hb is not None and hb.autopilot == _M.MAV_AUTOPILOT_ARDUPILOTMEGA
            finally:
                conn.close()
    finally:
        proc.terminate()
        proc.wait(10)


def test_a_frame_split_across_tcp_reads_is_joined():
    from sim_bridge.px4.mavlink_io import split_stream

    mav = _M.MAVLink(None, 255, 190)
    frame = _M.MAVLink_ping_message(1, 2, 0, 0).pack(mav)
    frames, skipped, tail = split_stream(b"\x00" + frame[:7])
    assert (frames, skipped, tail) == ([], 1, 1)
    frames, skipped, tail = split_stream(frame + frame[:3])
    assert len(frames) == 1 and tail == len(frame) and skipped == 0


# --- the onboard stack flying the ArduCopter personality -------------------------------------
def test_onboard_core_flies_arducopter_in_guided_nogps_from_ground_to_hover():
    """The companion's own supervisor, controller and wire codec against CopterVehicle on a
    simulated clock: GUID_OPTIONS = 8 set and confirmed, GUIDED_NOGPS, arm, attitude
    setpoints up to a 2 m hover, LAND on stop and ArduCopter's auto-disarm."""
    import numpy as np
    from test_runtime import HOVER_TOL_M, WireHarness, _solo_core

    from onboard.autopilot.supervisor import Phase

    core, params = _solo_core(t_start=-12.0, duration_s=8.0, firmware="ardupilot")
    vehicle = CopterVehicle(1, params)
    harness = WireHarness(core, vehicle)
    errors = []

    def check(t, out):
        if t > 4.0 and out.phase is Phase.OFFBOARD:
            errors.append(np.linalg.norm(np.array(vehicle.local_p_m()) - [0, 0, 2.0]))

    out = harness.run(22.0, on_step=check)
    phases = [o.phase for _, o in harness.outputs]
    order = [Phase.CONFIGURE, Phase.SELECT_MODE, Phase.ARMING, Phase.OFFBOARD, Phase.LANDING]
    assert all(p in phases for p in order), set(phases)
    assert [phases.index(p) for p in order] == sorted(phases.index(p) for p in order)
    assert vehicle.store["GUID_OPTIONS"] == 8 and vehicle.thrust_is_thrust
    assert errors and max(errors) < HOVER_TOL_M
    assert out.phase is Phase.DONE
    vehicle.advance(vehicle.t_s + 8.0)  # LAND at 0.5 m/s from 2 m, disarm 1 s after touchdown
    assert vehicle.commander.mode is am.CopterMode.LAND and not vehicle.commander.armed


def test_onboard_refuses_an_autopilot_of_the_other_firmware():
    from test_runtime import WireHarness, _solo_core

    from onboard.autopilot.supervisor import Phase

    core, params = _solo_core(t_start=-12.0, duration_s=8.0, firmware="px4")
    harness = WireHarness(core, CopterVehicle(1, params))
    out = harness.run(3.0)
    assert out.phase is Phase.FAILED and "ArduPilot" in core.sup.reason


@pytest.mark.bench
def test_onboard_process_flies_the_sim_bridge_arducopter_over_tcp(tmp_path):
    """``giveway onboard`` (configs/solo_ardupilot_sitl.toml) against ``giveway sim-bridge
    --personality ardupilot``: hovers at 2 m in GUIDED_NOGPS and lands on SIGTERM."""
    import os
    import signal
    import tomllib

    import numpy as np
    from test_runtime import HOVER_TOL_M, PREFLIGHT_S, REPO, Procs, _cli

    from onboard.config import agent as cfgmod
    from onboard.logs.flightlog import read_agent_log

    port = free_tcp_port()
    # The shipped example, moved from SITL's 5762 to a free port.
    data = tomllib.loads((REPO / "configs" / "solo_ardupilot_sitl.toml").read_text())
    data["autopilot"]["url"] = f"tcp://127.0.0.1:{port}"
    data.update(log_dir=str(tmp_path / "logs"), duration_s=60.0)
    cfg = tmp_path / "solo.toml"
    cfg.write_text(cfgmod.dump_agent_config(data))
    procs = Procs()
    try:
        procs.start(_cli("sim-bridge", "--sysid", "1", "--personality", "ardupilot",
                         "--mavlink", f"tcpin:127.0.0.1:{port}"), tmp_path / "vehicle.log")
        time.sleep(3.0)  # the onboard connects once: the vehicle must be listening
        epoch = time.time() + PREFLIGHT_S
        onboard = procs.start(_cli("onboard", "--config", str(cfg), "--epoch", repr(epoch),
                                   "--run-dir", str(tmp_path / "run")), tmp_path / "onboard.log")
        time.sleep(max(epoch + 3.0 - time.time(), 0.0))
        assert onboard.poll() is None, (tmp_path / "onboard.log").read_text()
        os.killpg(onboard.pid, signal.SIGTERM)
        assert onboard.wait(timeout=15) == 0, (tmp_path / "onboard.log").read_text()
    finally:
        procs.stop()
    log = read_agent_log(tmp_path / "run" / "solo.mcap")
    events = [r["type"] for r in log.topics["/events"]]
    assert events[0] == "preflight" and "autopilot.landing" in events
    milestones = log.topics["/events"][0]["details"]  # pre-flight phases, at t < 0
    assert {"autopilot.configure", "autopilot.select_mode",
            "autopilot.offboard"} <= set(milestones), milestones
    p = np.array([r["p"] for r in log.topics["/state"] if r["t"] >= 1.0])
    assert len(p) and np.all(np.linalg.norm(p - [0.0, 0.0, 2.0], axis=1) < HOVER_TOL_M)
