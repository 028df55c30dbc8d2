"""The forwarder's pure parts and its sources: ODOMETRY fields, rate, latency, the wire
format of the bench emulator, source URLs, and the motioncapture library's mock system."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from onboard.control.frames import quat_to_rotmat
from onboard.mocap.forward import (
    LatencyWindow,
    Pose,
    RateGate,
    ev_delay_ms,
    odometry_of,
)
from onboard.mocap.frames import MocapFrame
from onboard.mocap.sources import open_source, parse_source_url
from onboard.mocap.wire import MocapFrameMsg, WireError, pack_frame, unpack_frame


def test_odometry_is_ned_with_the_capture_time_and_a_diagonal_covariance():
    pose = Pose(1700000000.123456, 1700000000.2, (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0))
    o = odometry_of(pose, MocapFrame("y_up"), 0.01, 0.02)
    assert o.time_usec == 1700000000123456
    assert np.allclose(o.p_ned_m, (-3.0, 1.0, -2.0))
    assert np.allclose(o.q_ned_frd_wxyz, (1, 0, 0, 0))
    diag = [o.pose_covariance[i] for i in (0, 6, 11, 15, 18, 20)]
    assert np.allclose(diag, [1e-4] * 3 + [4e-4] * 3)
    assert sum(o.pose_covariance) == pytest.approx(sum(diag))
    with pytest.raises(ValueError):
        odometry_of(pose, MocapFrame(), 0.0, 0.02)


def test_rate_gate_thins_a_100_hz_stream_to_50_hz_without_drift():
    gate = RateGate(50.0)
    sent = 0
    for k in range(1000):  # 10 s of 100 Hz poses
        gate, go = gate.due(k * 0.01)
        sent += go
    assert sent == 500
    gate = RateGate(50.0)
    sent = 0
    for k in range(250):  # a 25 Hz source: every pose goes out
        gate, go = gate.due(k * 0.04)
        sent += go
    assert sent == 250
    with pytest.raises(ValueError):
        RateGate(0.5)


def test_ev_delay_is_the_median_latency_clipped_to_px4s_range():
    w = LatencyWindow(size=5)
    for x in (0.010, 0.030, 0.020, 0.500, math.nan, 0.015, 0.025):
        w = w.add(x)
    assert w.values_s == (0.030, 0.020, 0.500, 0.015, 0.025)  # the last 5 finite ones
    assert ev_delay_ms(w) == pytest.approx(25.0)
    assert ev_delay_ms(w, link_s=0.004) == pytest.approx(29.0)
    assert ev_delay_ms(LatencyWindow().add(0.9)) == 300.0
    with pytest.raises(ValueError):
        ev_delay_ms(LatencyWindow())


def test_wire_round_trip_and_refusals():
    m = MocapFrameMsg(2, 77, 1700000000.5, (1.0, -2.0, 0.5), (0.5, 0.5, 0.5, 0.5))
    assert unpack_frame(pack_frame(m)) == m
    data = pack_frame(m)
    for bad in (data[:-1], b"XXXX" + data[4:],
                pack_frame(MocapFrameMsg(2, 1, math.nan, (0, 0, 0), (1, 0, 0, 0))),
                pack_frame(MocapFrameMsg(2, 1, 0.0, (0, 0, 0), (2, 0, 0, 0)))):
        with pytest.raises(WireError):
            unpack_frame(bad)


@pytest.mark.parametrize("url, text", [
    ("mocap://kinect/10.0.0.1", "not one of"),
    ("mocap://vicon/", "expected mocap://vicon/HOST"),
    ("emulated://127.0.0.1", "expected emulated://HOST:PORT"),
    ("udp://1.2.3.4:5", "expected mocap://SYSTEM/HOST"),
])
def test_bad_source_urls_say_what_is_wrong(url, text):
    with pytest.raises(ValueError, match=text):
        parse_source_url(url)


def test_source_urls():
    u = parse_source_url("mocap://optitrack/192.168.1.10")
    assert (u.kind, u.system, u.host) == ("library", "optitrack", "192.168.1.10")
    u = parse_source_url("mocap://mock/?rigid_bodies=cf1(0,0,0.5,1,0,0,0)")
    assert u.options == (("rigid_bodies", "cf1(0,0,0.5,1,0,0,0)"),)
    u = parse_source_url("emulated://127.0.0.1:15107")
    assert (u.kind, u.host, u.port) == ("emulated", "127.0.0.1", 15107)


def test_the_motioncapture_library_source_reads_its_mock_system():
    """The real library (the [mocap] extra) behind mocap://: its mock system streams one
    rigid body, which the source reads, stamps and the frame converts."""
    pytest.importorskip("motioncapture")
    src = open_source("mocap://mock/?rigid_bodies=cf1(1,2,0.5,0.7071068,0,0,0.7071068)",
                      "cf1", time.time)
    try:
        poses = [p for _ in range(5) for p in src.read(1.0)]
    finally:
        src.close()
    assert len(poses) == 5 and poses[-1].t_rx_s <= time.time()
    p = poses[-1]
    assert np.allclose(p.p_mocap_m, (1, 2, 0.5), atol=1e-6)
    # As a Z-up (ENU) system: 1 m east, 2 m north, 0.5 m up, turned +90 deg about up, which
    # takes the nose from the N axis (where the body was created) to west.
    o = odometry_of(p, MocapFrame("z_up"), 0.01, 0.02)
    assert np.allclose(o.p_ned_m, (2.0, 1.0, -0.5), atol=1e-6)
    assert np.allclose(quat_to_rotmat(o.q_ned_frd_wxyz)[:, 0], (0.0, -1.0, 0.0), atol=1e-6)
    with pytest.raises(ValueError, match="Unknown motion capture type|not one of"):
        open_source("mocap://vicon_x/1.2.3.4", "cf1", time.time)


@pytest.mark.parametrize("args, text", [
    (["--source", "gopro://x"], "pose source 'gopro://x'"),
    (["--frame", "END"], "--frame/--home-ned: frame 'END': left-handed"),
    (["--home-ned", "1,2"], "--home-ned: expected 3"),
    (["--rate-hz", "0"], "rate_hz must be in [1, 500]"),
    (["--sysid", "0"], "--sysid must be in 1..254"),
])
def test_bad_forwarder_arguments_exit_2_with_one_line(args, text):
    import subprocess
    import sys

    base = {"--source": "emulated://127.0.0.1:0", "--body": "1",
            "--autopilot": "udpout://127.0.0.1:9", "--sysid": "1"}
    base.update(dict(zip(args[::2], args[1::2], strict=True)))
    argv = [a for kv in base.items() for a in kv]
    res = subprocess.run([sys.executable, "-m", "onboard.mocap.service", *argv],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and text in lines[0], res.stderr
