"""Fuzz: >= 100,000 malformed MAVLink frames and garbage datagrams at a real sim-bridge process.

The vehicle must neither crash nor raise inside a handler (it counts and logs such errors;
the test requires zero), and must still answer PING and commands afterwards. The inputs
are seeded: random bytes, bit-flipped / truncated / mis-sized valid frames, signed-flag
frames with junk signatures, MAVLink 1 frames, and -- the sharpest -- frames with a
*correct* CRC for a random known message id and a random payload, which reach the
handlers with nan, inf and out-of-range field values.
"""

from __future__ import annotations

import socket
import struct
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.vehicle_launcher import start_vehicle

pytestmark = [pytest.mark.bench, pytest.mark.slow]

_M = mavlink2
N_DATAGRAMS = 100_000
BATCH = 250  # datagrams per burst; a pause lets the vehicle drain its socket buffer
SEED = 20261213
WAIT_S = 30.0
# Message ids the vehicle handles (and a few it ignores), for valid-CRC random payloads.
TARGET_IDS = (
    _M.MAVLINK_MSG_ID_HEARTBEAT, _M.MAVLINK_MSG_ID_PING, _M.MAVLINK_MSG_ID_TIMESYNC,
    _M.MAVLINK_MSG_ID_COMMAND_LONG, _M.MAVLINK_MSG_ID_COMMAND_INT,
    _M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, _M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
    _M.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET, _M.MAVLINK_MSG_ID_PARAM_SET,
    _M.MAVLINK_MSG_ID_PARAM_REQUEST_READ, _M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST,
    _M.MAVLINK_MSG_ID_MANUAL_CONTROL, _M.MAVLINK_MSG_ID_STATUSTEXT,
)


def _frame_v2(msg_id: int, payload: bytes, seq: int, sysid: int = 200, compid: int = 191,
              incompat: int = 0) -> bytes:
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), incompat, 0, seq, sysid, compid,
                      msg_id & 0xFFFF, msg_id >> 16)
    crc = _M.x25crc(hdr[1:] + payload)
    crc.accumulate(struct.pack("B", _M.mavlink_map[msg_id].crc_extra))
    return hdr + payload + struct.pack("<H", crc.crc)


def _valid_frames(mav: _M.MAVLink) -> list[bytes]:
    msgs = [
        _M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3),
        _M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
        _M.MAVLink_set_attitude_target_message(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.5),
        _M.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 2.0, 9),
        _M.MAVLink_ping_message(1, 2, 0, 0),
    ]
    return [m.pack(mav) for m in msgs]


def malformed_datagrams(rng: np.random.Generator, n: int):
    """Yield ``n`` seeded hostile datagrams (bytes)."""
    mav = _M.MAVLink(None, srcSystem=200, srcComponent=191)
    valid = _valid_frames(mav)
    for i in range(n):
        kind = i % 8
        if kind == 0:  # pure garbage, sometimes empty
            yield rng.bytes(int(rng.integers(0, 300)))
        elif kind == 1:  # a valid frame with one bit flipped
            f = bytearray(valid[int(rng.integers(len(valid)))])
            bit = int(rng.integers(len(f) * 8))
            f[bit // 8] ^= 1 << (bit % 8)
            yield bytes(f)
        elif kind == 2:  # truncated
            f = valid[int(rng.integers(len(valid)))]
            yield f[: int(rng.integers(1, len(f)))]
        elif kind == 3:  # length field lies
            f = bytearray(valid[int(rng.integers(len(valid)))])
            f[1] = int(rng.integers(256))
            yield bytes(f)
        elif kind == 4:  # correct CRC, random payload of a handled message (the sharp one)
            msg_id = TARGET_IDS[int(rng.integers(len(TARGET_IDS)))]
            size = int(rng.integers(1, 256))
            sysid = 1 if rng.random() < 0.5 else int(rng.integers(256))
            yield _frame_v2(msg_id, rng.bytes(size), i & 0xFF, sysid=sysid)
        elif kind == 5:  # signed flag with a junk signature block
            msg_id = TARGET_IDS[int(rng.integers(len(TARGET_IDS)))]
            f = _frame_v2(msg_id, rng.bytes(int(rng.integers(1, 60))), i & 0xFF, incompat=1)
            yield f + rng.bytes(13)
        elif kind == 6:  # MAVLink 1 start byte, random rest; or unknown flags
            if rng.random() < 0.5:
                yield bytes([0xFE]) + rng.bytes(int(rng.integers(0, 280)))
            else:
                yield _frame_v2(0, rng.bytes(9), 0, incompat=int(rng.integers(2, 256)))
        else:  # several frames, good and bad, in one datagram
            parts = [valid[int(rng.integers(len(valid)))], rng.bytes(int(rng.integers(0, 40)))]
            rng.shuffle(parts)
            yield b"".join(parts)


def _ask(sock: socket.socket, vehicle_addr, mav, msg, want, timeout_s=WAIT_S):
    """Send ``msg`` until a reply satisfying ``want`` comes back."""
    parser = _M.MAVLink(None)
    end = time.monotonic() + timeout_s
    resend = 0.0
    while time.monotonic() < end:
        if time.monotonic() >= resend:
            sock.sendto(msg.pack(mav), vehicle_addr)
            resend = time.monotonic() + 0.5
        try:
            data, _ = sock.recvfrom(65535)
        except TimeoutError:
            continue
        for m in parser.parse_buffer(data) or []:
            if want(m):
                return m
    return None


def test_fuzz_100k_malformed_datagrams_no_crash_still_answering():
    rng = np.random.default_rng(SEED)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(0.05)
        port = sock.getsockname()[1]
        with start_vehicle(1, port, vehicle="crazyflie") as v:
            target = v.local_addr if v.local_addr[0] != "0.0.0.0" else ("127.0.0.1",
                                                                        v.local_addr[1])
            sent = 0
            mav = _M.MAVLink(None, srcSystem=201, srcComponent=191)
            for data in malformed_datagrams(rng, N_DATAGRAMS):
                sock.sendto(data, target)
                sent += 1
                if sent % BATCH == 0:
                    # Self-clocking: the vehicle answers this PING only after it has read
                    # the whole burst before it, so no burst overflows its socket buffer.
                    seq = (sent // BATCH) & 0xFF
                    _ask(sock, target, mav, _M.MAVLink_ping_message(sent, seq, 0, 0),
                         lambda m, seq=seq: m.get_type() == "PING" and m.seq == seq, 5.0)
            assert v.proc.poll() is None, v.stderr_text()
            pong = _ask(sock, target, mav, _M.MAVLink_ping_message(42, 99, 0, 0),
                        lambda m: m.get_type() == "PING" and m.seq == 99)
            assert pong is not None and pong.target_system == 201
            ack = _ask(sock, target, mav,
                       _M.MAVLink_command_long_message(1, 1, _M.MAV_CMD_REQUEST_MESSAGE, 0,
                                                       148, 0, 0, 0, 0, 0, 0),
                       lambda m: m.get_type() == "COMMAND_ACK" and m.command == 512)
            assert ack is not None and ack.result == _M.MAV_RESULT_ACCEPTED
            code, summary = v.stop()
            stderr = v.stderr_text()
    assert code == 0, stderr
    counts = dict(kv.split("=") for kv in summary.split()[2:])
    assert int(counts["datagrams"]) >= N_DATAGRAMS  # all of them reached the vehicle
    assert int(counts["bad_frames"]) > 0 and int(counts["garbage_bytes"]) > 0
    assert int(counts["handler_errors"]) == 0, stderr
