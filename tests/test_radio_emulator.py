"""Radio emulator: truth datagrams, config, relaying real UDP datagrams on loopback."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from sim_bridge.radio_emulator import (
    TRUTH_BYTES,
    AgentPort,
    EmulatorConfig,
    EmulatorConfigError,
    IdealLink,
    TruthError,
    config_from_dict,
    load_config,
    pack_truth,
    run_emulator,
    unpack_truth,
)

REPO = Path(__file__).resolve().parents[1]
# Forwarding lateness of the relay against the model's due time: one select round
# (timeout set by the next due packet) plus Python scheduling on a shared 2-core machine.
# Measured p50 ~0.1 ms, p99 ~1-2 ms idle; 5 ms leaves room for a loaded CI box.
FORWARD_LATE_P50_S = 5e-3


class Endpoint:
    """A bare UDP socket standing in for an agent radio; a thread stamps each arrival."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.01)
        self.arrivals: list[tuple[float, bytes]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._listen, daemon=True)
        self._thread.start()

    def _listen(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            self.arrivals.append((time.monotonic(), data))

    @property
    def addr(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def wait_for(self, n: int, timeout_s: float) -> list[tuple[float, bytes]]:
        end = time.monotonic() + timeout_s
        while len(self.arrivals) < n and time.monotonic() < end:
            time.sleep(0.002)
        return list(self.arrivals)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close()


@pytest.fixture
def ends():
    """Two agent stand-ins, closed after the test."""
    a, b = Endpoint(), Endpoint()
    yield a, b
    a.close()
    b.close()


def config_for(a: Endpoint, b: Endpoint, out_dir: Path | None, **kw) -> EmulatorConfig:
    return EmulatorConfig(
        agents=(AgentPort("stand_on", 1, 0, a.addr), AgentPort("give_way", 2, 0, b.addr)),
        truth_port=0, out_dir=out_dir, **kw)


@contextmanager
def emulator(config: EmulatorConfig, links=None):
    """The emulator loop in a thread; yields (ports, result dict filled at exit)."""
    stop, ports_ready, result = threading.Event(), threading.Event(), {}

    def ready(ports):
        result["ports"] = ports
        ports_ready.set()

    def body():
        result["stats"] = run_emulator(config, stop, links=links, ready=ready)

    th = threading.Thread(target=body, daemon=True)
    th.start()
    assert ports_ready.wait(5.0)
    try:
        yield result["ports"], result
    finally:
        stop.set()
        th.join(5.0)
        assert not th.is_alive()


# --------------------------------------------------------------------------- truth


def test_truth_round_trip():
    data = pack_truth(7, 12.5, [1.0, -2.0, 30.0], [0.5, 0.0, -1.0])
    assert len(data) == TRUTH_BYTES == 63
    t = unpack_truth(data)
    assert (t.sysid, t.t_s) == (7, 12.5)
    np.testing.assert_array_equal(t.p_m, [1.0, -2.0, 30.0])
    np.testing.assert_array_equal(t.v_mps, [0.5, 0.0, -1.0])


@pytest.mark.parametrize("mangle, match", [
    (lambda d: d[:-1], "63 bytes"),
    (lambda d: b"XXXX" + d[4:], "version 1"),
    (lambda d: d[:4] + b"\x02" + d[5:], "version 1"),
    (lambda d: pack_truth(1, math.nan, [0, 0, 0], [0, 0, 0]), "non-finite"),
])
def test_malformed_truth_is_refused(mangle, match):
    with pytest.raises(TruthError, match=match):
        unpack_truth(mangle(pack_truth(1, 0.0, [0, 0, 0], [0, 0, 0])))


# -------------------------------------------------------------------------- config

GOOD = {
    "seed": 3, "channel": "ideal", "truth_port": 14600, "out_dir": "emu",
    "agents": [
        {"name": "stand_on", "sysid": 1, "listen_port": 14610, "forward_to": "127.0.0.1:14710"},
        {"name": "give_way", "sysid": 2, "listen_port": 14620, "forward_to": "127.0.0.1:14720"},
    ],
    "loss_override": {"p_loss": 0.3, "mean_burst_len": 2.0},
}


def test_config_file_round_trip(tmp_path):
    path = tmp_path / "emu.toml"
    path.write_text("""
seed = 3
channel = "ideal"
truth_port = 14600
out_dir = "emu"
[loss_override]
p_loss = 0.3
mean_burst_len = 2.0
[[agents]]
name = "stand_on"
sysid = 1
listen_port = 14610
forward_to = "127.0.0.1:14710"
[[agents]]
name = "give_way"
sysid = 2
listen_port = 14620
forward_to = "127.0.0.1:14720"
""")
    cfg = load_config(path)
    assert cfg == config_from_dict(GOOD, tmp_path)
    assert cfg.out_dir == tmp_path / "emu" and cfg.loss_override == (0.3, 2.0)
    assert cfg.agents[1].forward_to == ("127.0.0.1", 14720)


@pytest.mark.parametrize("change, match", [
    ({"colour": 1}, "unknown fields"),
    ({"truth_port": 70000}, "truth_port"),
    ({"default_distance_m": -1.0}, "default_distance_m"),
    ({"loss_override": {"p_loss": 1.5}}, "loss_override"),
    ({"agents": GOOD["agents"][:1]}, "exactly 2"),
    ({"agents": [GOOD["agents"][0], {**GOOD["agents"][1], "sysid": 1}]}, "sysid must differ"),
    ({"agents": [GOOD["agents"][0], {**GOOD["agents"][1], "forward_to": "nohost"}]},
     r"agents\[1\].forward_to"),
    ({"agents": [GOOD["agents"][0], {"name": "x", "sysid": 3, "listen_port": 1}]},
     r"agents\[1\].forward_to is required"),
])
def test_bad_config_fields_are_named(change, match):
    with pytest.raises(EmulatorConfigError, match=match):
        config_from_dict({**GOOD, **change})


# -------------------------------------------------------------------- relaying


def test_relays_both_ways_with_the_extra_delay_and_writes_outputs(tmp_path, ends):
    extra = 0.03
    a, b = ends
    cfg = config_for(a, b, tmp_path, channel="ideal", extra_delay_s=extra)
    with emulator(cfg) as (ports, result):
        sent_at = []
        for i in range(20):
            sent_at.append(time.monotonic())
            a.sock.sendto(b"a%d" % i, ("127.0.0.1", ports["stand_on"]))
            b.sock.sendto(b"b%d" % i, ("127.0.0.1", ports["give_way"]))
            time.sleep(0.005)
        got_b = b.wait_for(20, 1.0)
        got_a = a.wait_for(20, 1.0)
    assert [d for _, d in got_b] == [b"a%d" % i for i in range(20)]
    assert sorted(d for _, d in got_a) == sorted(b"b%d" % i for i in range(20))
    delays = np.array([t for t, _ in got_b]) - np.array(sent_at)
    assert np.median(delays) == pytest.approx(extra, abs=FORWARD_LATE_P50_S)
    stats = json.loads((tmp_path / "emulator_stats.json").read_text())
    assert stats == result["stats"]
    fwd = stats["directions"]["stand_on->give_way"]
    assert (fwd["sent"], fwd["delivered"], fwd["loss_rate"]) == (20, 20, 0.0)
    assert fwd["forward_late_s"]["p50"] < FORWARD_LATE_P50_S
    trace = [json.loads(x) for x in (tmp_path / "packets.jsonl").read_text().splitlines()]
    assert len(trace) == 40
    assert {"t", "d_m", "delivered", "delay_s"} <= set(trace[0])
    assert stats["packets_without_truth"] == 40 and trace[0]["d_m"] == cfg.default_distance_m


def test_distance_comes_from_truth_and_bad_truth_is_counted(tmp_path, ends):
    a, b = ends
    cfg = config_for(a, b, tmp_path, channel="ideal")
    with emulator(cfg) as (ports, _), socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as veh:
        truth_addr = ("127.0.0.1", ports["truth"])
        veh.sendto(pack_truth(1, 0.0, [0, 0, 10], [0, 0, 0]), truth_addr)
        veh.sendto(pack_truth(2, 0.0, [30, 40, 10], [1, 0, 0]), truth_addr)
        veh.sendto(b"garbage", truth_addr)
        veh.sendto(pack_truth(9, 0.0, [0, 0, 0], [0, 0, 0]), truth_addr)
        time.sleep(0.05)
        a.sock.sendto(b"x", ("127.0.0.1", ports["stand_on"]))
        assert b.wait_for(1, 1.0)
    stats = json.loads((tmp_path / "emulator_stats.json").read_text())
    assert (stats["truth_received"], stats["truth_malformed"], stats["truth_unknown_sysid"]) \
        == (2, 1, 1)
    rec = json.loads((tmp_path / "packets.jsonl").read_text().splitlines()[0])
    # 50 m at the truth instant, growing at 1 m/s east (0.6 of it along the line of sight)
    # during the ~50-100 ms until the packet: within 0.2 m
    assert rec["d_m"] == pytest.approx(50.0, abs=0.2)
    assert rec["v_rel_mps"] == pytest.approx(1.0)


def test_port_in_use_gives_a_clear_error(ends):
    a, b = ends
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        cfg = EmulatorConfig(
            agents=(AgentPort("stand_on", 1, port, a.addr), AgentPort("give_way", 2, 0, b.addr)),
            truth_port=0, channel="ideal")
        with pytest.raises(OSError, match=f"cannot bind stand_on port 127.0.0.1:{port}"):
            run_emulator(cfg, threading.Event(), links=(IdealLink(), IdealLink()))


def test_runs_as_a_process_and_stops_cleanly_on_sigterm(tmp_path, ends):
    a, b = ends
    path = tmp_path / "emu.toml"
    path.write_text(f"""
channel = "ideal"
truth_port = 0
out_dir = "out"
[[agents]]
name = "stand_on"
sysid = 1
listen_port = 0
forward_to = "{a.addr[0]}:{a.addr[1]}"
[[agents]]
name = "give_way"
sysid = 2
listen_port = 0
forward_to = "{b.addr[0]}:{b.addr[1]}"
""")
    with subprocess.Popen([sys.executable, "-m", "sim_bridge.radio_emulator", "--config",
                           str(path), "--seed", "5"], cwd=REPO, stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True,
                          env={**os.environ, "PYTHONPATH": str(REPO)}) as proc:
        try:
            line = proc.stdout.readline()
            assert line.startswith("radio emulator ready"), proc.stderr.read()
            ports = json.loads(line.split("ready", 1)[1])
            a.sock.sendto(b"hello", ("127.0.0.1", ports["stand_on"]))
            assert [d for _, d in b.wait_for(1, 2.0)] == [b"hello"]
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(5.0) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
    stats = json.loads((tmp_path / "out" / "emulator_stats.json").read_text())
    assert stats["seed"] == 5 and stats["directions"]["stand_on->give_way"]["delivered"] == 1
