"""pymavlink against real ``giveway sim-bridge`` processes over loopback UDP.

Each test starts the vehicle as a subprocess (``start_vehicle``) sending to a free port on
which a pymavlink ``udpin`` connection listens, as PX4 SITL and its clients do. Waits have
generous deadlines (the machine is shared); nothing asserts on wall-clock durations:
rates are checked against the vehicle's own ``time_boot_ms`` stamps.
"""

from __future__ import annotations

import math
import signal
import socket
import time
from collections.abc import Callable
from functools import partial

import pytest
from _ports import free_port
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from onboard.config.keys import write_psk
from sim_bridge.px4.modes import FlightMode
from sim_bridge.px4.params import MAV_PARAM_TYPE_INT32, pack_param, unpack_param
from sim_bridge.vehicle_launcher import start_vehicle

pytestmark = pytest.mark.bench

_M = mavlink2
WAIT_S = 15.0  # deadline for any expected reply on a loaded 2-core machine
SETPOINT_PERIOD_S = 0.02  # 50 Hz, above MAVSDK's 20 Hz and PX4's 2 Hz minimum
CLIMB_THRUST = 0.65  # crazyflie hover is ~0.51 of max thrust (thrust-to-weight 1.95)
RATE_TOL = 0.05  # counted messages vs rate x vehicle time over >= 2 s: +-1 message slack


class Client:
    """A pymavlink companion-style client (sysid 200, compid 191) listening on a udpin port
    (PX4 SITL style) or, with ``tcp``, connecting to a TCP port (ArduPilot SITL style)."""

    def __init__(self, port: int, key: bytes | None = None, sysid: int = 200,
                 tcp: bool = False) -> None:
        url = f"tcp:127.0.0.1:{port}" if tcp else f"udpin:127.0.0.1:{port}"
        self.conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=191)
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True)
        self.received: list = []
        self.backlog: list = []

    def close(self) -> None:
        self.conn.close()

    def poll(self) -> list:
        out = []
        while (msg := self.conn.recv_match(blocking=False)) is not None:
            if msg.get_type() != "BAD_DATA":
                out.append(msg)
        self.received.extend(out)
        return out

    def pump(self, duration_s: float, setpoint: Callable[[], None] | None = None) -> list:
        """Read for ``duration_s``, sending ``setpoint()`` every 20 ms if given; returns
        what :meth:`wait` left unread plus what arrived."""
        out, self.backlog = self.backlog, []
        end = time.monotonic() + duration_s
        next_sp = 0.0
        while time.monotonic() < end:
            if setpoint is not None and time.monotonic() >= next_sp:
                setpoint()
                next_sp = time.monotonic() + SETPOINT_PERIOD_S
            out.extend(self.poll())
            time.sleep(0.002)
        return out

    def wait(self, pred: Callable, timeout_s: float = WAIT_S,
             setpoint: Callable[[], None] | None = None):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            msgs = self.pump(0.02, setpoint)
            for i, msg in enumerate(msgs):
                if pred(msg):
                    self.backlog = msgs[i + 1 :]  # later messages stay readable
                    return msg
        return None

    def heartbeat(self, sysid: int = 1, timeout_s: float = WAIT_S, setpoint=None):
        return self.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == sysid,
                         timeout_s, setpoint)

    def command(self, target: int, cmd: int, *params: float, setpoint=None, timeout_s=WAIT_S):
        """Send COMMAND_LONG, resending every second as MAVLink clients do (the vehicle's
        handlers are idempotent), until its ACK arrives or ``timeout_s`` passes."""
        p = list(params) + [0.0] * (7 - len(params))
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.conn.mav.command_long_send(target, 1, cmd, 0, *p)
            ack = self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd
                            and m.get_srcSystem() == target,
                            min(1.0, end - time.monotonic()), setpoint)
            if ack is not None:
                return ack
        return None

    def attitude(self, target: int, thrust: float) -> None:
        self.conn.mav.set_attitude_target_send(0, target, 1, 7, [1.0, 0.0, 0.0, 0.0], 0, 0, 0,
                                               thrust)


@pytest.fixture()
def vehicle1():
    port = free_port()
    with start_vehicle(1, port, vehicle="crazyflie") as v:
        client = Client(port)
        try:
            assert client.heartbeat() is not None, v.stderr_text()
            yield v, client
        finally:
            client.close()


def test_heartbeat_has_px4_identity(vehicle1):
    _, c = vehicle1
    hb = c.heartbeat()
    assert (hb.type, hb.autopilot, hb.mavlink_version) == (2, 12, 3)
    assert hb.get_srcComponent() == 1 and hb.custom_mode == FlightMode.HOLD.custom_mode
    assert hb.base_mode == 1 + 28 and hb.system_status == 3  # custom + auto flags, standby


def test_telemetry_rates_in_vehicle_time(vehicle1):
    _, c = vehicle1
    msgs = c.pump(3.0)
    by_type: dict[str, list[int]] = {}
    for m in msgs:
        if hasattr(m, "time_boot_ms"):
            by_type.setdefault(m.get_type(), []).append(m.time_boot_ms)
    for name, hz in (("ATTITUDE", 100), ("ATTITUDE_QUATERNION", 50), ("LOCAL_POSITION_NED", 30),
                     ("GLOBAL_POSITION_INT", 50), ("ATTITUDE_TARGET", 10)):
        stamps = by_type[name]
        span_s = (stamps[-1] - stamps[0]) / 1000.0
        assert span_s > 1.5, name
        assert (len(stamps) - 1) / span_s == pytest.approx(hz, rel=RATE_TOL + 1.0 / (hz * span_s))
    types = {m.get_type() for m in msgs}
    assert {"SYS_STATUS", "EXTENDED_SYS_STATE", "SYSTEM_TIME", "TIMESYNC"} <= types
    sys_status = next(m for m in msgs if m.get_type() == "SYS_STATUS")
    assert sys_status.onboard_control_sensors_health & _M.MAV_SYS_STATUS_PREARM_CHECK
    gpi = next(m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT")
    assert (gpi.lat, gpi.lon, gpi.relative_alt) == (473977420, 85455940, 0)  # default home


def test_message_interval_and_request_message(vehicle1):
    _, c = vehicle1
    ack = c.command(1, _M.MAV_CMD_SET_MESSAGE_INTERVAL, _M.MAVLINK_MSG_ID_ATTITUDE, -1)
    assert ack.result == _M.MAV_RESULT_ACCEPTED
    c.pump(0.3)
    assert not [m for m in c.pump(1.0) if m.get_type() == "ATTITUDE"]
    ack = c.command(1, _M.MAV_CMD_REQUEST_MESSAGE, _M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == _M.MAV_RESULT_ACCEPTED
    av = c.wait(lambda m: m.get_type() == "AUTOPILOT_VERSION")
    assert av.capabilities & _M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert av.capabilities & _M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    assert av.capabilities & _M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    ack = c.command(1, _M.MAV_CMD_REQUEST_MESSAGE, _M.MAVLINK_MSG_ID_HOME_POSITION)
    assert ack.result == _M.MAV_RESULT_ACCEPTED
    assert c.wait(lambda m: m.get_type() == "HOME_POSITION") is not None
    ack = c.command(1, _M.MAV_CMD_DO_SET_SERVO, 1, 1500)
    assert ack.result == _M.MAV_RESULT_UNSUPPORTED and ack.target_system == 200


def test_ping_and_timesync_answers(vehicle1):
    _, c = vehicle1
    c.conn.mav.ping_send(123456, 7, 0, 0)
    pong = c.wait(lambda m: m.get_type() == "PING" and m.seq == 7)
    assert pong.time_usec == 123456 and pong.target_system == 200
    c.conn.mav.timesync_send(0, 987654321)
    ts = c.wait(lambda m: m.get_type() == "TIMESYNC" and m.ts1 == 987654321)
    assert ts.tc1 > 0


def test_parameters_list_read_set_with_int32_packing(vehicle1):
    _, c = vehicle1
    c.conn.mav.param_request_list_send(1, 1)
    first = c.wait(lambda m: m.get_type() == "PARAM_VALUE")
    values = {first.param_id: first}
    end = time.monotonic() + WAIT_S
    while len(values) < first.param_count and time.monotonic() < end:
        for m in c.pump(0.05):
            if m.get_type() == "PARAM_VALUE":
                values[m.param_id] = m
    assert len(values) == first.param_count
    obl = values["COM_OBL_RC_ACT"]
    assert obl.param_type == MAV_PARAM_TYPE_INT32
    assert unpack_param(obl.param_value, MAV_PARAM_TYPE_INT32) == 0
    wire = pack_param(4, MAV_PARAM_TYPE_INT32)
    c.conn.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", wire, MAV_PARAM_TYPE_INT32)
    echo = c.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "COM_OBL_RC_ACT")
    assert unpack_param(echo.param_value, MAV_PARAM_TYPE_INT32) == 4
    c.conn.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
    read = c.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "COM_OF_LOSS_T")
    assert read.param_value == pytest.approx(1.0)


# Mode the companion flies attitude setpoints in, as DO_SET_MODE (p2, p3) and HEARTBEAT
# custom_mode: PX4 OFFBOARD, ArduCopter GUIDED_NOGPS (20).
_ATTITUDE_MODE = {"px4": ((6, 0), FlightMode.OFFBOARD.custom_mode), "ardupilot": ((20, 0), 20)}


def _fly_up(c: Client, sysid: int = 1, personality: str = "px4"):
    """Stream attitude setpoints, OFFBOARD (PX4) or GUIDED_NOGPS (ArduCopter), arm, climb
    until 0.5 m; returns the setpoint fn. CLIMB_THRUST is thrust on PX4 and, without
    GUID_OPTIONS = 8, a 0.75 m/s climb-rate demand on ArduCopter: both climb."""
    sp = partial(c.attitude, sysid, 0.0)
    c.pump(0.3, sp)
    (main, sub), custom = _ATTITUDE_MODE[personality]
    ack = c.command(sysid, _M.MAV_CMD_DO_SET_MODE, 1, main, sub, setpoint=sp)
    assert ack.result == _M.MAV_RESULT_ACCEPTED
    assert c.heartbeat(sysid, setpoint=sp).custom_mode == custom
    ack = c.command(sysid, _M.MAV_CMD_COMPONENT_ARM_DISARM, 1, setpoint=sp)
    assert ack.result == _M.MAV_RESULT_ACCEPTED
    climb = partial(c.attitude, sysid, CLIMB_THRUST)
    up = c.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.get_srcSystem() == sysid
                and m.z < -0.5, setpoint=climb)
    assert up is not None, "did not climb"
    return climb


@pytest.fixture(params=["px4", "ardupilot"])
def any_vehicle(request):
    """Vehicle 1 with either personality and a client on its SITL-style transport."""
    port = free_port()
    tcp = request.param == "ardupilot"
    kwargs = ({"url": f"tcpin:127.0.0.1:{port}", "extra_args": ("--personality", "ardupilot")}
              if tcp else {"port": port})
    with start_vehicle(1, vehicle="crazyflie", **kwargs) as v:
        client = Client(port, tcp=tcp)
        try:
            assert client.heartbeat() is not None, v.stderr_text()
            yield request.param, client
        finally:
            client.close()


def test_pymavlink_offboard_attitude_climb_land_disarm(any_vehicle):
    personality, c = any_vehicle
    _fly_up(c, personality=personality)
    hover = partial(c.attitude, 1, 0.5)
    c.pump(0.2, hover)
    ack = c.command(1, _M.MAV_CMD_NAV_LAND, setpoint=hover)
    assert ack.result == _M.MAV_RESULT_ACCEPTED
    landed = c.wait(lambda m: m.get_type() == "EXTENDED_SYS_STATE"
                    and m.landed_state == _M.MAV_LANDED_STATE_ON_GROUND, timeout_s=30.0)
    assert landed is not None
    ack = c.command(1, _M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert ack.result == _M.MAV_RESULT_ACCEPTED
    hb = c.wait(lambda m: m.get_type() == "HEARTBEAT" and not m.base_mode & 128)
    assert hb is not None


def test_offboard_loss_switches_mode_and_says_so(vehicle1):
    _, c = vehicle1
    _fly_up(c)
    # Setpoints stop: after COM_OF_LOSS_T (1 s) the vehicle falls back to COM_OBL_RC_ACT = 0.
    text = c.wait(lambda m: m.get_type() == "STATUSTEXT" and "Offboard lost" in m.text)
    assert text is not None and "POSCTL" in text.text
    hb = c.heartbeat()
    assert hb.custom_mode == FlightMode.POSCTL.custom_mode and hb.base_mode & 128


def test_rotor_commands_over_the_wire_fly_in_offboard(vehicle1):
    from onboard.autopilot.dialect import rotor_command_message
    from onboard.config.vehicles import load_vehicle

    _, c = vehicle1
    hover = load_vehicle("crazyflie").hover_rotor_radps

    def rotors(scale: float) -> None:
        c.conn.mav.send(rotor_command_message(1, (scale * hover,) * 4))

    idle = partial(rotors, 0.0)
    c.pump(0.3, idle)
    assert c.command(1, _M.MAV_CMD_DO_SET_MODE, 1, 6, 0, setpoint=idle).result == 0
    assert c.command(1, _M.MAV_CMD_COMPONENT_ARM_DISARM, 1, setpoint=idle).result == 0
    up = c.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.z < -0.3,
                setpoint=partial(rotors, 1.1))  # 21 % more thrust than hover
    assert up is not None


def test_two_vehicles_with_distinct_sysids():
    p1, p2 = free_port(), free_port()
    with start_vehicle(1, p1, vehicle="crazyflie"), start_vehicle(2, p2, vehicle="px4_sih_quad"):
        c1, c2 = Client(p1), Client(p2)
        try:
            assert c1.heartbeat(1) is not None and c2.heartbeat(2) is not None
            assert all(m.get_srcSystem() == 2 for m in c2.pump(0.5))
            ack = c2.command(2, _M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert ack.result == _M.MAV_RESULT_ACCEPTED
            assert c2.wait(lambda m: m.get_type() == "HEARTBEAT" and m.base_mode & 128)
            # A command for sysid 2 sent to vehicle 1 is not for it: no ACK, stays disarmed.
            assert c1.command(2, _M.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout_s=1.5) is None
            assert not c1.heartbeat(1).base_mode & 128
        finally:
            c1.close()
            c2.close()


def test_signing_required_ignores_unsigned_commands(tmp_path):
    key_path = tmp_path / "mavlink.key"
    key = bytes(range(32))
    write_psk(key_path, key)
    port = free_port()
    args = ("--signing-key", str(key_path), "--require-signing")
    with start_vehicle(1, port, extra_args=args, vehicle="crazyflie"):
        unsigned = Client(port)
        try:
            hb = unsigned.heartbeat()
            assert hb is not None  # telemetry is signed but readable without the key
            assert unsigned.command(1, _M.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout_s=2.0) is None
            unsigned.conn.mav.ping_send(1, 1, 0, 0)
            assert unsigned.wait(lambda m: m.get_type() == "PING", timeout_s=1.0) is None
            assert not unsigned.heartbeat().base_mode & 128
        finally:
            unsigned.close()
        signed = Client(port, key=key)
        try:
            assert signed.heartbeat() is not None
            ack = signed.command(1, _M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert ack is not None and ack.result == _M.MAV_RESULT_ACCEPTED
        finally:
            signed.close()


def test_sigterm_stops_cleanly_with_a_final_statustext():
    port = free_port()
    # the real `giveway sim-bridge` entry
    with start_vehicle(1, port, via_cli=True, vehicle="crazyflie") as v:
        c = Client(port)
        try:
            assert c.heartbeat() is not None
            v.proc.send_signal(signal.SIGTERM)
            bye = c.wait(lambda m: m.get_type() == "STATUSTEXT" and "shutting down" in m.text)
            assert bye is not None
            v.proc.wait(WAIT_S)  # exits by itself after the goodbye
            code, last = v.stop()
            assert code == 0 and last.startswith("sim-bridge stopped")
        finally:
            c.close()


def test_taken_port_is_a_clear_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        with pytest.raises(RuntimeError, match="cannot open udpin"):
            with start_vehicle(1, url=f"udpin:127.0.0.1:{port}", ready_timeout_s=20.0,
                               vehicle="crazyflie"):
                pass


def test_nan_and_garbage_command_params_get_an_answer(vehicle1):
    _, c = vehicle1
    ack = c.command(1, _M.MAV_CMD_DO_SET_MODE, math.nan, math.nan, math.nan)
    assert ack.result == _M.MAV_RESULT_DENIED
    ack = c.command(1, _M.MAV_CMD_COMPONENT_ARM_DISARM, 7.0)
    assert ack.result == _M.MAV_RESULT_DENIED


def test_truth_datagrams_are_in_the_shared_world_frame():
    from sim_bridge.radio.emulator import unpack_truth

    port = free_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as truth_sock:
        truth_sock.bind(("127.0.0.1", 0))
        truth_sock.settimeout(WAIT_S)
        truth_port = truth_sock.getsockname()[1]
        args = ("--truth-to", f"127.0.0.1:{truth_port}", "--spawn-enu", "10,-5")
        with start_vehicle(3, port, extra_args=args, vehicle="crazyflie"):
            c = Client(port)
            try:
                truth = unpack_truth(truth_sock.recvfrom(1024)[0])
                local = c.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED")
            finally:
                c.close()
    assert truth.sysid == 3
    assert tuple(truth.p_m) == (10.0, -5.0, 0.0)  # world ENU: the spawn point, on the ground
    assert (local.x, local.y, local.z) == (0.0, 0.0, 0.0)  # local frame starts at home


# --- the shell's decode path in process (no socket: replies are dropped) -------------------------
def _shell(key: bytes | None, require: bool):
    from onboard.config.vehicles import load_vehicle
    from sim_bridge.px4.vehicle import Px4Vehicle
    from sim_bridge.vehicle import LinkSpec, MavlinkShell

    v = Px4Vehicle(1, load_vehicle("crazyflie"))
    return MavlinkShell(v, LinkSpec("udpout", "127.0.0.1", 9), key, require)


def _arm_frame(key: bytes | None) -> bytes:
    mav = _M.MAVLink(None, srcSystem=200, srcComponent=191)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)
    return _M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav)


@pytest.mark.parametrize("require", [False, True])
def test_a_wrong_signature_never_counts(require):
    key = bytes(range(32))
    sh = _shell(key, require)
    sh.handle_datagram(_arm_frame(bytes(32)), ("127.0.0.1", 5))  # signed with another key
    assert not sh.vehicle.commander.armed
    assert sh.counters.bad_signatures + sh.counters.unsigned_rejected == 1
    sh.handle_datagram(_arm_frame(None), ("127.0.0.1", 5))  # unsigned
    assert sh.vehicle.commander.armed is (not require)
    sh.handle_datagram(_arm_frame(key), ("127.0.0.1", 5))  # the right key
    assert sh.vehicle.commander.armed


def test_a_forged_future_timestamp_does_not_lock_out_the_genuine_sender():
    key = bytes(range(32))
    sh = _shell(key, True)
    genuine = _arm_frame(key)
    forged = bytearray(genuine)
    # Same stream, timestamp pushed far ahead, signature left as it was (so it is wrong).
    forged[-12:-6] = (int.from_bytes(genuine[-12:-6], "little") + 10**9).to_bytes(6, "little")
    sh.handle_datagram(bytes(forged), ("127.0.0.1", 5))
    assert sh.counters.bad_signatures == 1 and not sh.vehicle.commander.armed
    sh.handle_datagram(genuine, ("127.0.0.1", 5))
    assert sh.vehicle.commander.armed
    from sim_bridge.px4.modes import initial_state

    sh.vehicle.commander = initial_state()  # disarmed again
    sh.handle_datagram(genuine, ("127.0.0.1", 5))  # the same frame again: a replay
    assert not sh.vehicle.commander.armed


@pytest.mark.parametrize(
    ("args", "message"),
    [(["--sysid", "300"], "--sysid must be in 1..254"),
     (["--sysid", "1", "--mavlink", "tcp:1:2"], "expected udpout:HOST:PORT"),
     (["--sysid", "1", "--vehicle", "nosuch"], "no vehicle file"),
     (["--sysid", "1", "--home", "95,0,0"], "lat_deg"),
     (["--sysid", "1", "--speed", "0"], "speed must be in (0, 1000]")],
)
def test_bad_arguments_exit_2_naming_the_field(args, message):
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "sim_bridge.vehicle", *args],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and message in out.stderr, out.stderr
