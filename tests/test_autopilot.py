"""Tests of onboard/autopilot/link.py: PX4 mode words, frame conversion at the MAVLink edge,
the supervisor state machine on a simulated clock, and the UDP link against a real
pymavlink endpoint (plus a fuzz loop of malformed datagrams)."""

from __future__ import annotations

import dataclasses
import socket
import time

import numpy as np
import pytest
from _ports import free_port
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule
from pymavlink.dialects.v20 import common as mavlink
from scipy.spatial.transform import Rotation

from onboard.autopilot.link import AutopilotLink
from onboard.autopilot.signing import signing_timestamp
from onboard.autopilot.supervisor import (
    TERMINAL_PHASES,
    Phase,
    SupervisorConfig,
    SupervisorOutput,
    initial_supervisor_state,
    supervise,
)
from onboard.autopilot.translate import (
    ATTITUDE_MASK_YAW_RATE_FF,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_SUB_LAND,
    AutopilotHeartbeat,
    CommandAck,
    LocalPosition,
    arm_command,
    attitude_target,
    decode_px4_mode,
    parse_message,
    px4_custom_mode,
    set_mode_command,
)
from onboard.config.urls import parse_link_url

# Float round-off of a handful of products of unit quaternions (double precision).
QUAT_TOL = 1e-12
# pymavlink packs float fields as IEEE float32: relative precision 2**-24 ~ 6e-8.
FLOAT32_TOL = 1e-6

CFG = SupervisorConfig()


# ----------------------------------------------------------------------- mode words

@pytest.mark.parametrize(("main", "sub", "word", "name"), [
    # Reference words from design/mavlink-vehicle.md (taken from PX4 px4_custom_mode.h).
    (6, 0, 393216, "OFFBOARD"),
    (4, 3, 50593792, "AUTO.LOITER"),
    (4, 6, 100925440, "AUTO.LAND"),
    (4, 2, 33816576, "AUTO.TAKEOFF"),
    (3, 0, 196608, "POSCTL"),
])
def test_px4_custom_mode_matches_px4_words(main, sub, word, name):
    assert px4_custom_mode(main, sub) == word
    assert decode_px4_mode(word) == name


def test_unknown_mode_decodes_without_raising():
    assert decode_px4_mode(0x00FF0000).startswith("UNKNOWN(")


def test_set_mode_uses_small_floats_not_the_packed_word():
    req = set_mode_command(PX4_MAIN_OFFBOARD)
    assert req.command == mavlink.MAV_CMD_DO_SET_MODE
    assert req.params[:3] == (1.0, 6.0, 0.0)


def test_mode_range_is_checked():
    with pytest.raises(ValueError, match="main"):
        px4_custom_mode(300)


# ------------------------------------------------------------------ frame boundary

def _scipy_ned_frd(q_enu_flu_wxyz):
    """Independent reference: R_ned_frd = R_ned_enu @ R_enu_flu @ R_flu_frd with scipy."""
    r_ned_enu = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1]], dtype=float)
    r_flu_frd = np.diag([1.0, -1.0, -1.0])
    w, x, y, z = q_enu_flu_wxyz
    r = r_ned_enu @ Rotation.from_quat([x, y, z, w]).as_matrix() @ r_flu_frd
    return Rotation.from_matrix(r)


@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
    lambda v: np.linalg.norm(v) > 0.1))
@settings(max_examples=200, deadline=None)
def test_attitude_target_rotation_matches_scipy(q_raw):
    q = np.array(q_raw) / np.linalg.norm(q_raw)
    target = attitude_target(q, 0.5, np.array([0.1, 0.2, 0.3]))
    w, x, y, z = target.q_ned_frd_wxyz
    got = Rotation.from_quat([x, y, z, w])
    assert (got.inv() * _scipy_ned_frd(q)).magnitude() < 1e-9
    np.testing.assert_allclose(target.body_rates_frd_radps, [0.1, -0.2, -0.3], atol=QUAT_TOL)
    assert not target.clamped


def test_level_facing_east_is_ned_heading_90_deg():
    target = attitude_target(np.array([1.0, 0, 0, 0]), 0.4, np.zeros(3))
    s = np.sqrt(0.5)
    np.testing.assert_allclose(np.abs(target.q_ned_frd_wxyz), [s, 0, 0, s], atol=QUAT_TOL)


@pytest.mark.parametrize(("thrust", "expected"), [(1.7, 1.0), (-0.2, 0.0), (float("nan"), 0.0)])
def test_thrust_outside_range_is_clamped_and_flagged(thrust, expected):
    target = attitude_target(np.array([1.0, 0, 0, 0]), thrust, np.zeros(3))
    assert target.thrust_norm == expected
    assert target.clamped


def test_nan_attitude_never_reaches_the_wire():
    target = attitude_target(np.full(4, np.nan), 0.5, np.full(3, np.nan))
    assert np.all(np.isfinite(target.q_ned_frd_wxyz))
    assert np.all(target.body_rates_frd_radps == 0.0)
    assert target.clamped


def test_local_position_ned_becomes_enu():
    msg = mavlink.MAVLink_local_position_ned_message(1500, 1.0, 2.0, -3.0, 0.5, -0.25, -1.0)
    item = parse_message(msg, t=7.0)
    assert isinstance(item, LocalPosition)
    np.testing.assert_allclose(item.p_enu_m, [2.0, 1.0, 3.0])
    np.testing.assert_allclose(item.v_enu_mps, [-0.25, 0.5, 1.0])
    assert item.t == 7.0 and item.time_boot_s == pytest.approx(1.5)


def test_attitude_quaternion_round_trips_through_the_setpoint_conversion():
    q_enu = Rotation.from_euler("zyx", [0.7, 0.2, -0.1]).as_quat()  # x, y, z, w
    q_enu_wxyz = np.array([q_enu[3], *q_enu[:3]])
    q_ned = attitude_target(q_enu_wxyz, 0.5, np.zeros(3)).q_ned_frd_wxyz
    msg = mavlink.MAVLink_attitude_quaternion_message(10, *q_ned, 0.1, 0.2, 0.3)
    item = parse_message(msg, t=1.0)
    assert abs(abs(np.dot(item.q_wxyz, q_enu_wxyz)) - 1.0) < FLOAT32_TOL
    np.testing.assert_allclose(item.rates_flu_radps, [0.1, -0.2, -0.3], rtol=FLOAT32_TOL)


def test_non_finite_telemetry_is_dropped():
    msg = mavlink.MAVLink_local_position_ned_message(0, float("nan"), 0, 0, 0, 0, 0)
    assert parse_message(msg, 0.0) is None
    zero_q = mavlink.MAVLink_attitude_quaternion_message(0, 0, 0, 0, 0, 0, 0, 0)
    assert parse_message(zero_q, 0.0) is None


# ----------------------------------------------------------------- supervisor

LOITER = px4_custom_mode(4, 3)


def hb(t, mode=LOITER, armed=False, sysid=1):
    return AutopilotHeartbeat(t=t, sysid=sysid, armed=armed, custom_mode=mode,
                                 system_status=3)


OFFBOARD = px4_custom_mode(PX4_MAIN_OFFBOARD)
LAND = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_LAND)
POSCTL = px4_custom_mode(3)


def labels(out):
    return [c.label for c in out.commands]


def run_to_offboard():
    """Drive a nominal start-up; return the state in OFFBOARD at t = 3.0 s."""
    s = initial_supervisor_state(0.0)
    s, out = supervise(s, 0.1, [hb(0.1)], False, CFG)
    assert s.phase is Phase.ARMING and labels(out) == ["arm"] and s.streaming
    s, out = supervise(s, 0.2, [CommandAck(0.2, 400, 0), hb(0.2, armed=True)], False, CFG)
    assert s.phase is Phase.PRESTREAM and not labels(out)
    s, out = supervise(s, 0.2 + CFG.prestream_s, [], False, CFG)
    assert s.phase is Phase.REQUEST_OFFBOARD and labels(out) == ["set mode OFFBOARD"]
    s, out = supervise(s, 2.5, [CommandAck(2.5, 176, 0), hb(2.5, OFFBOARD, True)],
                          False, CFG)
    assert s.phase is Phase.OFFBOARD and s.in_control
    return s


def test_nominal_startup_and_landing_on_stop():
    s = run_to_offboard()
    s, out = supervise(s, 3.0, [hb(3.0, OFFBOARD, True)], True, CFG)
    assert s.phase is Phase.LANDING and labels(out) == ["set mode AUTO.LAND"]
    s, out = supervise(s, 3.2, [hb(3.2, LAND, True)], True, CFG)
    assert s.phase is Phase.DONE and not s.streaming


def test_mode_taken_away_is_never_grabbed_back():
    s = run_to_offboard()
    s, out = supervise(s, 3.0, [hb(3.0, POSCTL, True)], False, CFG)
    assert s.phase is Phase.CONTROL_TAKEN and not s.streaming and not out.commands
    # Even if OFFBOARD comes back and time passes, the supervisor sends nothing more.
    for k in range(20):
        s, out = supervise(s, 3.5 + k, [hb(3.5 + k, OFFBOARD, True)], False, CFG)
        assert not out.commands and s.phase is Phase.CONTROL_TAKEN


def test_heartbeat_loss_stops_streaming_and_asks_for_a_landing():
    s = run_to_offboard()
    s, out = supervise(s, 2.5 + CFG.heartbeat_timeout_s - 0.01, [], False, CFG)
    assert s.phase is Phase.OFFBOARD
    s, out = supervise(s, 2.5 + CFG.heartbeat_timeout_s + 0.01, [], False, CFG)
    assert s.phase is Phase.LINK_LOST and not s.streaming
    assert labels(out) == ["set mode AUTO.LAND"]


def test_temporarily_rejected_offboard_is_retried_then_denied_lands():
    s = initial_supervisor_state(0.0)
    s, _ = supervise(s, 0.0, [hb(0.0, armed=True)], False, CFG)
    s, out = supervise(s, CFG.prestream_s, [], False, CFG)
    assert labels(out) == ["set mode OFFBOARD"]
    s, out = supervise(s, 1.1, [CommandAck(1.1, 176, 1)], False, CFG)
    assert not out.commands
    s, out = supervise(s, 1.1 + CFG.command_retry_s, [], False, CFG)
    assert labels(out) == ["set mode OFFBOARD"]
    s, out = supervise(s, 1.7, [CommandAck(1.7, 176, 2)], False, CFG)
    assert s.phase is Phase.LANDING and labels(out) == ["set mode AUTO.LAND"]
    assert "refused" in s.reason


def test_unanswered_command_is_retried_at_most_the_configured_times():
    s = initial_supervisor_state(0.0)
    s, out = supervise(s, 0.0, [hb(0.0)], False, CFG)
    sent = len(out.commands)
    t = 0.0
    while t < CFG.arm_timeout_s - 0.1:
        t += 0.05
        s, out = supervise(s, t, [hb(t)], False, CFG)
        sent += len(out.commands)
    assert sent == CFG.command_attempts and s.phase is Phase.ARMING
    s, _ = supervise(s, CFG.arm_timeout_s + 0.1, [hb(t)], False, CFG)
    assert s.phase is Phase.FAILED


def test_no_autopilot_fails_after_connect_timeout():
    s = initial_supervisor_state(0.0)
    s, _ = supervise(s, CFG.connect_timeout_s + 0.1, [], False, CFG)
    assert s.phase is Phase.FAILED


def test_vehicle_already_flying_offboard_is_left_alone():
    s = initial_supervisor_state(0.0)
    s, out = supervise(s, 0.0, [hb(0.0, OFFBOARD, True)], False, CFG)
    assert s.phase is Phase.CONTROL_TAKEN and not out.commands


def test_supervisor_config_validation_names_the_field():
    with pytest.raises(ValueError, match="prestream_s"):
        SupervisorConfig(prestream_s=0.0)


class SupervisorMachine(RuleBasedStateMachine):
    """Random heartbeats, ACKs, silences and stop requests: safety invariants hold."""

    def __init__(self):
        super().__init__()
        self.t = 0.0
        self.state = initial_supervisor_state(0.0)
        self.was_taken = False
        self.last_out = SupervisorOutput()

    def _step(self, items, stop=False, dt=0.05):
        self.t += dt
        items = [replace_t(i, self.t) for i in items]
        self.state, self.last_out = supervise(self.state, self.t, items, stop, CFG)
        if self.state.phase is Phase.CONTROL_TAKEN:
            self.was_taken = True

    @rule(mode=st.sampled_from([OFFBOARD, LAND, POSCTL, LOITER]),
          armed=st.booleans())
    def heartbeat(self, mode, armed):
        self._step([hb(0.0, mode, armed)])

    @rule(command=st.sampled_from([400, 176]), result=st.integers(0, 5))
    def ack(self, command, result):
        self._step([CommandAck(0.0, command, result)])

    @rule(dt=st.floats(0.01, 4.0))
    def silence(self, dt):
        self._step([], dt=dt)

    @rule()
    def stop(self):
        self._step([], stop=True)

    @invariant()
    def never_requests_offboard_after_losing_control(self):
        if self.was_taken:
            assert "set mode OFFBOARD" not in labels(self.last_out)
            assert self.state.phase is Phase.CONTROL_TAKEN

    @invariant()
    def terminal_phases_do_not_stream(self):
        if self.state.phase in TERMINAL_PHASES:
            assert not self.state.streaming

    @invariant()
    def in_control_only_with_fresh_offboard_heartbeat(self):
        if self.state.in_control:
            hbeat = self.state.heartbeat
            assert hbeat.offboard and hbeat.armed
            assert self.t - hbeat.t <= CFG.heartbeat_timeout_s


def replace_t(item, t):
    return dataclasses.replace(item, t=t)


TestSupervisorMachine = SupervisorMachine.TestCase
TestSupervisorMachine.settings = settings(max_examples=150, stateful_step_count=40,
                                          deadline=None,
                                          suppress_health_check=[HealthCheck.too_slow])


# ----------------------------------------------------------- the UDP link, for real


class Px4Endpoint:
    """A bare pymavlink endpoint speaking as an autopilot (sysid 1, compid 1)."""

    def __init__(self, port, sysid=1, compid=1, key=None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(1.0)
        self.dest = ("127.0.0.1", port)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        if key is not None:  # as PX4 with signing set up: every frame it sends is signed
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = signing_timestamp(time.time())

    def send(self, msg):
        self.sock.sendto(msg.pack(self.mav), self.dest)

    def recv_all(self, timeout=1.0):
        end = time.monotonic() + timeout
        out = []
        parser = mavlink.MAVLink(None)
        while time.monotonic() < end:
            try:
                data, _ = self.sock.recvfrom(65535)
            except TimeoutError:
                break
            out.extend(parser.parse_buffer(data) or [])
        return out


def _poll_until(link, predicate, timeout=2.0):
    end = time.monotonic() + timeout
    got = []
    while time.monotonic() < end:
        got.extend(link.poll(time.monotonic()))
        if predicate(got):
            return got
        time.sleep(0.01)
    return got


def test_link_talks_to_a_real_mavlink_endpoint_with_companion_ids():
    port = free_port()
    link = AutopilotLink(f"udp://127.0.0.1:{port}", sysid=1, insecure=True)
    link.open(time.time())
    peer = Px4Endpoint(port)
    foreign = Px4Endpoint(port, sysid=7)
    try:
        peer.send(peer.mav.heartbeat_encode(2, 12, 129, OFFBOARD, 4))
        foreign.send(foreign.mav.heartbeat_encode(2, 12, 129, POSCTL, 4))
        peer.send(peer.mav.local_position_ned_encode(100, 1.0, 2.0, -3.0, 0, 0, 0))
        got = _poll_until(link, lambda g: len(g) >= 2)
        hbs = [g for g in got if isinstance(g, AutopilotHeartbeat)]
        assert len(hbs) == 1 and hbs[0].offboard and hbs[0].armed  # sysid 7 ignored
        pos = [g for g in got if isinstance(g, LocalPosition)]
        np.testing.assert_allclose(pos[0].p_enu_m, [2.0, 1.0, 3.0])
        # the foreign system is dropped: as foreign before the link is pinned, unparsed
        # (another address) once our autopilot's first frame pinned it
        assert link.counters.foreign_in + link.counters.unpinned_in == 1
        # Garbage and foreign systems from other addresses must not redirect the replies:
        # they go to where our autopilot's first valid frame came from.
        foreign.sock.sendto(b"\xfd garbage", peer.dest)
        foreign.send(foreign.mav.heartbeat_encode(2, 12, 129, POSCTL, 4))
        _poll_until(link, lambda g: False, timeout=0.2)
        link.send_heartbeat()
        link.send_command(set_mode_command(PX4_MAIN_OFFBOARD))
        link.send_attitude_target(5, attitude_target(np.array([1.0, 0, 0, 0]), 0.6,
                                                        np.zeros(3)))
        msgs = peer.recv_all(0.5)
        kinds = [m.get_type() for m in msgs]
        assert kinds == ["HEARTBEAT", "COMMAND_LONG", "SET_ATTITUDE_TARGET"]
        assert all(m.get_srcSystem() == 1 and m.get_srcComponent() == 191 for m in msgs)
        assert msgs[1].param2 == 6.0 and msgs[1].target_component == 1
        assert msgs[2].thrust == pytest.approx(0.6, rel=FLOAT32_TOL)
        assert msgs[2].type_mask == ATTITUDE_MASK_YAW_RATE_FF
    finally:
        link.close()
        peer.sock.close()
        foreign.sock.close()


def test_signed_link_produces_frames_a_keyed_receiver_accepts():
    key = bytes(range(32))
    port = free_port()
    link = AutopilotLink(f"udp://127.0.0.1:{port}", sysid=3, signing_key=key)
    link.open(time.time())
    peer = Px4Endpoint(port, sysid=3, key=key)
    try:
        peer.send(peer.mav.heartbeat_encode(2, 12, 1, 0, 3))
        assert _poll_until(link, lambda g: len(g) >= 1)
        link.send_heartbeat()
        data, _ = peer.sock.recvfrom(65535)
        assert data[2] & mavlink.MAVLINK_IFLAG_SIGNED
        checker = mavlink.MAVLink(None)
        checker.signing.secret_key = key
        msg = checker.parse_buffer(data)[0]
        assert msg.get_type() == "HEARTBEAT" and checker.signing.goodsig_count == 1
    finally:
        link.close()
        peer.sock.close()


def test_signed_link_accepts_only_authentic_fresh_telemetry():
    # With a key, telemetry must authenticate: unsigned and wrongly keyed frames are
    # dropped, a replayed frame is refused, and a forged frame with a far-future timestamp
    # must not lock out the genuine autopilot (pymavlink 2.4.50 records the timestamp
    # before checking the signature; onboard.autopilot.signing checks first).
    key = bytes(range(1, 33))
    port = free_port()
    link = AutopilotLink(f"udp://127.0.0.1:{port}", sysid=3, signing_key=key)
    link.open(time.time())
    genuine = Px4Endpoint(port, sysid=3, key=key)
    forger = Px4Endpoint(port, sysid=3, key=bytes(32 * [7]))
    unsigned = Px4Endpoint(port, sysid=3)
    try:
        def heartbeat(ep, mode):
            return ep.mav.heartbeat_encode(2, 12, 129, mode, 4).pack(ep.mav)

        def modes():
            got = _poll_until(link, lambda g: False, timeout=0.3)
            return [g.custom_mode for g in got if isinstance(g, AutopilotHeartbeat)]

        unsigned.sock.sendto(heartbeat(unsigned, POSCTL), unsigned.dest)
        forger.mav.signing.timestamp += 10**12  # far future, wrong key
        forger.sock.sendto(heartbeat(forger, POSCTL), forger.dest)
        assert modes() == []
        first = heartbeat(genuine, OFFBOARD)
        genuine.sock.sendto(first, genuine.dest)
        assert modes() == [OFFBOARD]  # not locked out by the forged future timestamp
        genuine.sock.sendto(first, genuine.dest)  # the same frame again: a replay
        assert modes() == []
        genuine.sock.sendto(heartbeat(genuine, LOITER), genuine.dest)
        assert modes() == [LOITER]
        assert link.counters.malformed_in >= 3
    finally:
        link.close()
        for ep in (genuine, forger, unsigned):
            ep.sock.close()


@pytest.mark.parametrize("url", ["tcp://:5760", "ftp://x:1", "udp://:0", "udp://:99999", "udpout://:14540",
                                 "serial://ttyS0:57600", "serial:///dev/ttyS0:1234", "14540"])
def test_bad_urls_are_rejected_with_the_reason(url):
    with pytest.raises(ValueError, match="autopilot url"):
        parse_link_url(url)


def test_link_opens_nothing_in_init():
    port = free_port()
    AutopilotLink(f"udp://127.0.0.1:{port}", sysid=1, insecure=True)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))  # would fail with EADDRINUSE if __init__ had bound it


FUZZ_DATAGRAMS = 100_000


def test_fuzzed_datagrams_never_crash_the_link():
    """100,000 datagrams: random bytes, truncated and bit-flipped valid frames; a valid
    heartbeat after each batch must still get through (the parser is not wedged)."""
    rng = np.random.default_rng(20261213)
    port = free_port()
    link = AutopilotLink(f"udp://127.0.0.1:{port}", sysid=1, insecure=True)
    link.open(time.time())
    peer = Px4Endpoint(port)
    valid = [peer.mav.heartbeat_encode(2, 12, 129, OFFBOARD, 4).pack(peer.mav),
             peer.mav.local_position_ned_encode(1, 1, 2, 3, 0, 0, 0).pack(peer.mav),
             peer.mav.command_ack_encode(176, 0, 0, 0, 1, 191).pack(peer.mav),
             peer.mav.attitude_quaternion_encode(1, 1, 0, 0, 0, 0, 0, 0).pack(peer.mav)]
    heard = 0
    try:
        batch = 100  # small enough that the kernel's receive buffer never overflows
        for start in range(0, FUZZ_DATAGRAMS, batch):
            for _ in range(batch):
                kind = rng.integers(4)
                frame = bytearray(valid[rng.integers(len(valid))])
                if kind == 0:
                    data = rng.bytes(int(rng.integers(1, 300)))
                elif kind == 1:
                    data = bytes(frame[: rng.integers(1, len(frame))])
                elif kind == 2:
                    pos = rng.integers(len(frame))
                    frame[pos] ^= 1 << int(rng.integers(8))
                    data = bytes(frame)
                else:
                    data = bytes([0xFD]) + rng.bytes(int(rng.integers(1, 280)))
                peer.sock.sendto(data, peer.dest)
            link.poll(float(start))
            peer.sock.sendto(valid[0], peer.dest)
            got = _poll_until(link, lambda g: any(isinstance(i, AutopilotHeartbeat)
                                                  for i in g), timeout=1.0)
            heard += any(isinstance(i, AutopilotHeartbeat) for i in got)
        assert heard == FUZZ_DATAGRAMS // batch
        assert link.counters.chunks_in == FUZZ_DATAGRAMS + heard  # every datagram was read
        # Random bytes and bit flips (about half of all datagrams) must be seen as malformed.
        assert link.counters.malformed_in > FUZZ_DATAGRAMS // 4
    finally:
        link.close()
        peer.sock.close()


def test_serial_link_over_a_pty_parses_frames_split_across_reads():
    """serial:// on a pseudo-terminal: the stream parser keeps partial frames between
    reads (unlike UDP, where a datagram is whole), and commands go out on the line."""
    import os
    import tty

    master, slave = os.openpty()
    tty.setraw(master)
    os.set_blocking(master, False)
    try:
        link = AutopilotLink(f"serial://{os.ttyname(slave)}:921600", sysid=1)
        link.open(time.time())
        mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        frame = mav.heartbeat_encode(2, 12, 129, OFFBOARD, 4).pack(mav)
        os.write(master, frame[:5])
        time.sleep(0.05)
        assert link.poll(0.0) == []  # half a frame: kept, not parsed, not dropped
        os.write(master, frame[5:] + b"\x00junk" + frame)
        got = _poll_until(link, lambda g: len(g) >= 2)
        assert [type(g) for g in got] == [AutopilotHeartbeat, AutopilotHeartbeat]
        link.send_command(arm_command(True))
        data = b""
        end = time.monotonic() + 2.0
        parser = mavlink.MAVLink(None)
        msgs = []
        while not msgs and time.monotonic() < end:
            try:
                data = os.read(master, 4096)
            except BlockingIOError:
                data = b""
            msgs = parser.parse_buffer(data) or []
        assert msgs and msgs[0].get_type() == "COMMAND_LONG" and msgs[0].command == 400
    finally:
        link.close()
        os.close(master)
        os.close(slave)


def test_taken_port_is_reported_with_the_address():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        link = AutopilotLink(f"udp://127.0.0.1:{port}", sysid=1, insecure=True)
        with pytest.raises(OSError, match=f"127.0.0.1:{port}"):
            link.open(time.time())


def test_insecure_udp_link_is_pinned_to_the_first_sender_of_our_autopilot():
    """Issue 13, attack 1: a HEARTBEAT in AUTO.LAND and a LOCAL_POSITION_NED at (40, 40)
    from another port, once the genuine autopilot has spoken, are neither taken as the
    autopilot's nor do they redirect the companion's output."""
    port = free_port()
    link = AutopilotLink(f"udp://127.0.0.1:{port}", sysid=1, insecure=True)
    link.open(time.time())
    genuine, spoofer = Px4Endpoint(port), Px4Endpoint(port)  # same ids, other port
    try:
        genuine.send(genuine.mav.heartbeat_encode(2, 12, 129, OFFBOARD, 4))
        assert [g.custom_mode for g in _poll_until(link, lambda g: len(g) >= 1)] == [OFFBOARD]
        spoofer.send(spoofer.mav.heartbeat_encode(2, 12, 129, LAND, 4))
        spoofer.send(spoofer.mav.local_position_ned_encode(100, 40.0, 40.0, -2.0, 0, 0, 0))
        assert _poll_until(link, lambda g: False, timeout=0.3) == []
        assert link.counters.unpinned_in == 2
        link.send_heartbeat()
        assert [m.get_type() for m in genuine.recv_all(0.3)] == ["HEARTBEAT"]
        assert spoofer.recv_all(0.3) == []  # our output still goes to the autopilot
    finally:
        link.close()
        genuine.sock.close()
        spoofer.sock.close()


def test_signed_link_is_not_pinned_by_unsigned_frames_sent_first():
    key = bytes(range(5, 37))
    port = free_port()
    link = AutopilotLink(f"udp://127.0.0.1:{port}", sysid=2, signing_key=key)
    link.open(time.time())
    spoofer, genuine = Px4Endpoint(port, sysid=2), Px4Endpoint(port, sysid=2, key=key)
    try:
        spoofer.send(spoofer.mav.heartbeat_encode(2, 12, 129, LAND, 4))
        spoofer.send(spoofer.mav.local_position_ned_encode(100, 40.0, 40.0, -2.0, 0, 0, 0))
        assert _poll_until(link, lambda g: False, timeout=0.3) == []
        assert link.pinned_source is None
        genuine.send(genuine.mav.heartbeat_encode(2, 12, 129, OFFBOARD, 4))
        assert [g.custom_mode for g in _poll_until(link, lambda g: len(g) >= 1)] == [OFFBOARD]
        assert link.pinned_source == genuine.sock.getsockname()
        link.send_heartbeat()
        assert [m.get_type() for m in genuine.recv_all(0.3)] == ["HEARTBEAT"]
        assert spoofer.recv_all(0.3) == []
    finally:
        link.close()
        genuine.sock.close()
        spoofer.sock.close()


@pytest.mark.parametrize("url", ["udp://:14540", "udpout://10.0.0.2:14580"])
def test_network_link_without_a_key_needs_insecure(url):
    with pytest.raises(ValueError, match="signing key"):
        AutopilotLink(url, sysid=1)
    AutopilotLink(url, sysid=1, insecure=True)
    AutopilotLink("serial:///dev/ttyAMA0:921600", sysid=1)  # one peer on the wire
