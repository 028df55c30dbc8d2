"""The bench's emulated motion capture (sim_bridge.mocap.emulator): its statistics are the
ones configured, and a vehicle streams them (giveway sim-bridge --mocap-to)."""

from __future__ import annotations

import socket
import time

import numpy as np

from onboard.mocap.frames import MocapFrame
from onboard.mocap.wire import unpack_frame
from sim_bridge.mocap.emulator import EmulatorState, MocapEmulatorConfig, capture, due
from sim_bridge.vehicle_launcher import start_vehicle


def _stream(cfg: MocapEmulatorConfig, seconds: float, dt: float = 0.001, seed: int = 7):
    """Run the emulator on a vehicle hovering at (3, 4, 1.5) ENU; (delivery time, frame)."""
    rng = np.random.default_rng(seed)
    s = EmulatorState()
    out = []
    for k in range(int(seconds / dt)):
        t = k * dt
        s = capture(s, cfg, t, 2, (3.0, 4.0, 1.5), (1.0, 0.0, 0.0, 0.0), rng)
        s, frames = due(s, t)
        out += [(t, f) for f in frames]
    return s, out


def test_latency_noise_and_dropouts_have_the_configured_statistics():
    cfg = MocapEmulatorConfig(rate_hz=100.0, latency_mean_s=0.015, latency_jitter_s=0.004,
                              pos_noise_m=0.003, dropout=0.05, dropout_burst_mean=4.0)
    s, out = _stream(cfg, 120.0)
    assert s.captured == 12000
    lat = np.array([t - f.t_capture_unix_s for t, f in out])
    # Delivery is on the 1 ms grid and in capture order (no overtaking), which adds ~0.5 ms.
    assert abs(lat.mean() - 0.0155) < 0.001 and abs(lat.std() - 0.004) < 0.001
    frames = np.array([f.frame for _, f in out])
    assert np.all(np.diff(frames) > 0)
    lost = s.dropped / s.captured
    assert abs(lost - 0.05) < 0.015
    gaps = np.diff(frames) - 1
    bursts = gaps[gaps > 0]
    assert abs(bursts.mean() - 4.0) < 0.8  # mean run of consecutive lost frames
    # Positions are the truth in the mocap frame (Y-up: x east, y up, z south) plus noise.
    p = np.array([f.p_mocap_m for _, f in out])
    assert np.allclose(p.mean(axis=0), (3.0, 1.5, -4.0), atol=0.001)
    assert np.allclose(p.std(axis=0), 0.003, rtol=0.1)
    assert np.allclose(MocapFrame("y_up").position_ned_m(p.mean(axis=0)), (4.0, 3.0, -1.5),
                       atol=0.001)


def test_no_dropouts_no_latency_gives_every_frame_at_once():
    cfg = MocapEmulatorConfig(rate_hz=50.0, latency_mean_s=0.0, latency_jitter_s=0.0,
                              latency_min_s=0.0, pos_noise_m=0.0, dropout=0.0)
    s, out = _stream(cfg, 2.0)
    assert s.dropped == 0 and len(out) == 100
    assert all(t == f.t_capture_unix_s for t, f in out)


def test_a_vehicle_streams_its_mocap_with_the_configured_latency(tmp_path):
    """The shell: frames arrive at the --mocap-to port, stamped so that their age on
    arrival is the emulated latency (the vehicle's catch-up after start does not count)."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5.0)
    port = rx.getsockname()[1]
    ages = []
    with start_vehicle(2, 0, url="udpout:127.0.0.1:9", extra_args=[
            "--mocap-to", f"127.0.0.1:{port}", "--mocap-latency-ms", "20",
            "--mocap-jitter-ms", "0", "--mocap-dropout", "0", "--spawn-enu", "3,4"]):
        end = time.monotonic() + 6.0
        while time.monotonic() < end:
            f = unpack_frame(rx.recv(200))
            assert f.body_id == 2
            ages.append(time.time() - f.t_capture_unix_s)
    rx.close()
    ages = np.array(ages[len(ages) // 2:])
    assert len(ages) > 100
    # 20 ms emulated, plus the vehicle's 4 ms control period, loopback and this reader (late
    # on a loaded host).
    assert 0.019 < np.median(ages) < 0.06, np.median(ages)
    assert np.allclose(MocapFrame("y_up").position_ned_m(f.p_mocap_m), (4.0, 3.0, 0.0),
                       atol=0.05)
