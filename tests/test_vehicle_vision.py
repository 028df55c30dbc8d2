"""External vision on the sim_bridge vehicle, through pymavlink as a companion sends it:
the estimate follows the poses, stale and jumping poses are rejected, arming waits for a
position, and losing vision in flight is PX4's position-loss failsafe (land)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

from sim_bridge.px4.modes import FlightMode  # noqa: E402
from sim_bridge.vehicle_launcher import start_vehicle  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
NAN = math.nan
ACCEPTED, TEMPORARILY_REJECTED = 0, 1
HOME_ALT_M = 488.0  # sim-bridge's default home altitude (PX4 SITL's Zurich)
VISION = ["--param", "EKF2_EV_CTRL=3", "--param", "EKF2_NOAID_TOUT=1000000"]


def _listen():
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=1,
                                      source_component=191, dialect="common")
    return conn, conn.port.getsockname()[1]


def _odometry(conn, t_usec: int, p_ned, var=1e-4):
    cov = [0.0] * 21
    cov[0] = cov[6] = cov[11] = var
    conn.mav.odometry_send(t_usec, 20, 12, *p_ned, [1, 0, 0, 0], NAN, NAN, NAN, NAN, NAN, NAN,
                           cov, [NAN] * 21, 0, 6, 100)


def _stream(conn, seconds: float, p_ned, t0_usec: int, stamp=None) -> int:
    """ODOMETRY at 50 Hz for ``seconds``; ``stamp`` fixes time_usec (a repeated frame)."""
    t_usec = t0_usec
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        t_usec += 20000
        _odometry(conn, t_usec if stamp is None else stamp, p_ned)
        time.sleep(0.02)
        while conn.recv_msg() is not None:
            pass
    return t_usec


def _position(conn, timeout=2.0):
    m = conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=timeout)
    assert m is not None, "no LOCAL_POSITION_NED"
    return np.array([m.x, m.y, m.z])


def _drain(conn):
    while conn.recv_msg() is not None:
        pass


def _command(conn, command, *params, attempts=5, timeout=2.0):
    """COMMAND_LONG, retried as MAVLink clients do (the handlers are idempotent): a loaded
    host can delay one answer past a single timeout."""
    p = list(params) + [0.0] * (7 - len(params))
    for attempt in range(attempts):
        conn.mav.command_long_send(1, 1, command, attempt, *p)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
            if m is not None and m.command == command:
                return m.result
    raise AssertionError(f"no COMMAND_ACK for {command}")


def test_poses_make_the_estimate_and_stale_or_jumping_ones_are_rejected():
    conn, port = _listen()
    aid_2s = ["--param", "EKF2_NOAID_TOUT=2000000"]
    with start_vehicle(1, port, extra_args=[*VISION, *aid_2s]) as v:
        conn.mav.srcComponent = 197  # MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
        # The vehicle talks first; pymavlink answers the address it heard from.
        assert conn.recv_match(type="HEARTBEAT", blocking=True, timeout=10) is not None
        # No pose yet: no position, so PX4 refuses to arm.
        assert _command(conn, 400, 1) == TEMPORARILY_REJECTED
        # The vehicle stands at home; the poses say 0.3 m north: the estimate follows them.
        t = _stream(conn, 1.5, (0.3, 0.0, 0.0), 1_000_000)
        _drain(conn)
        assert np.allclose(_position(conn), (0.3, 0.0, 0.0), atol=0.02)
        # A mocap repeating its last frame (same time_usec) with another position: stale.
        _stream(conn, 0.5, (2.0, 0.0, 0.0), t, stamp=t)
        _drain(conn)
        # (It dead-reckons meanwhile: a few cm of drift, not the 1.7 m of the bad frames.)
        assert np.allclose(_position(conn), (0.3, 0.0, 0.0), atol=0.06)
        # Fresh frames 1.7 m away: a jump, outside the 5-sigma gate.
        t = _stream(conn, 0.5, (2.0, 0.0, 0.0), t)
        _drain(conn)
        assert np.allclose(_position(conn), (0.3, 0.0, 0.0), atol=0.1)
        # Still there after EKF2_NOAID_TOUT (2 s) without a fused pose: EKF2 resets to it.
        t = _stream(conn, 2.0, (2.0, 0.0, 0.0), t)
        _drain(conn)
        assert np.allclose(_position(conn), (2.0, 0.0, 0.0), atol=0.05)
        assert _command(conn, 400, 1) == ACCEPTED
        _command(conn, 400, 0)
        code, last = v.stop()
    conn.close()
    counts = dict(kv.split("=") for kv in last.split()[2:])
    assert int(counts["vision_rejected"]) >= 40, last  # ~25 stale + ~75 jumps
    assert int(counts["vision_fused"]) >= 100, last


def test_losing_vision_in_flight_lands_the_vehicle():
    """The emulated mocap and the real forwarder fly the vehicle; when the forwarder stops,
    the position is invalid after EKF2_NOAID_TOUT and the vehicle lands (PX4: mode fallback
    to Land/Descend), as a STATUSTEXT and the HEARTBEAT's mode say."""
    conn, port = _listen()
    rx_mocap = subprocess.run([sys.executable, "-c", "import socket; s=socket.socket(2,2); "
                               "s.bind(('127.0.0.1',0)); print(s.getsockname()[1])"],
                              capture_output=True, text=True).stdout.strip()
    mocap_port = int(rx_mocap)
    with start_vehicle(1, port, extra_args=[*VISION, "--mocap-to", f"127.0.0.1:{mocap_port}",
                                            "--mocap-frame", "y_up"]) as v:
        fwd = subprocess.Popen(
            [sys.executable, "-m", "onboard.mocap.service", "--source",
             f"emulated://127.0.0.1:{mocap_port}", "--body", "1", "--frame", "y_up",
             "--autopilot", f"udpout://127.0.0.1:{v.local_addr[1]}", "--sysid", "1",
             "--duration", "14"], cwd=REPO, stdout=subprocess.PIPE, text=True)
        try:
            assert conn.recv_match(type="HEARTBEAT", blocking=True, timeout=10) is not None
            end = time.monotonic() + 20.0  # the forwarder's start, slow on a loaded host
            result = TEMPORARILY_REJECTED
            while result != ACCEPTED and time.monotonic() < end:
                time.sleep(0.5)  # until the forwarder streams
                result = _command(conn, 400, 1)
            assert result == ACCEPTED
            assert _command(conn, 22, 0, 0, 0, NAN, NAN, NAN, HOME_ALT_M + 2.0) == ACCEPTED
            texts, modes, heights = [], [], []
            end = time.monotonic() + 30.0
            while time.monotonic() < end and "Landing detected" not in texts:
                m = conn.recv_match(type=["STATUSTEXT", "HEARTBEAT", "LOCAL_POSITION_NED"],
                                    blocking=True, timeout=1.0)
                if m is None:
                    continue
                if m.get_type() == "STATUSTEXT":
                    texts.append(m.text)
                elif m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    modes.append(m.custom_mode)
                else:
                    heights.append(-m.z)
            out = fwd.communicate(timeout=10)[0]
        finally:
            if fwd.poll() is None:
                fwd.kill()
    conn.close()
    assert "mocap-forward: streaming" in out and "mocap-forward stopped" in out
    assert max(heights) > 1.5  # it flew on vision
    assert "Local position lost (vision): switching to LAND" in texts, texts
    assert FlightMode.LAND.custom_mode in modes
    assert texts.index("Local position lost (vision): switching to LAND") < texts.index(
        "Landing detected")
