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

from sim_bridge.radio.emulator import (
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
    assert cfg.out_dir == tmp_path / "emu" and cfg.loss_override == (0.3, 2.0, False)
    assert cfg.agents[1].forward_to == ("127.0.0.1", 14720)


@pytest.mark.parametrize("change, match", [
    ({"colour": 1}, "unknown fields"),
    ({"truth_port": 70000}, "truth_port"),
    ({"default_distance_m": -1.0}, "default_distance_m"),
    ({"loss_override": {"p_loss": 1.0}}, "loss_override"),
    ({"loss_override": 0.5}, "loss_override must be a table"),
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
    with subprocess.Popen([sys.executable, "-m", "sim_bridge.radio.emulator", "--config",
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


# ------------------------------------------------------- the channel model behind it

# Geometry of the model check: 900 m apart, 30 m/s relative speed across the line of sight.
# There the default channel (docs/channel.md) loses 78 % of first attempts and, after 7
# attempts 5 ms apart, 17.6 % of packets (onboard.units.delay.delay_bound); fast fading (30 m/s)
# decorrelates packets 30 ms apart, so the packets are nearly independent samples.
MODEL_D_M, MODEL_V_MPS = 900.0, 30.0
N_MODEL_PACKETS, MODEL_GAP_S = 250, 0.03
# Statistical tolerances for 250 packets: 4 standard deviations of the estimate over 100
# offline replicas of this send pattern with GilbertElliottLink (sd 0.026 for the loss
# rate, 0.65 ms for the mean delay, 0.026 for the share of retried packets).
LOSS_TOL, MEAN_DELAY_TOL_S, RETRIED_TOL = 0.10, 2.6e-3, 0.10


def _truth_sender(port: int, stop: threading.Event) -> threading.Thread:
    """Vehicles holding the model geometry: truth every 50 ms (the extrapolation over 50 ms
    moves the distance by < 2 mm)."""

    def body():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            while not stop.is_set():
                s.sendto(pack_truth(1, 0.0, [0, 0, 10], [0, 0, 0]), ("127.0.0.1", port))
                s.sendto(pack_truth(2, 0.0, [MODEL_D_M, 0, 10], [0, MODEL_V_MPS, 0]),
                         ("127.0.0.1", port))
                stop.wait(0.05)

    th = threading.Thread(target=body, daemon=True)
    th.start()
    return th


def test_loss_and_delay_match_the_channel_model(tmp_path, ends):
    from onboard.config.channels import load_channel
    from onboard.units.delay import delay_bound
    from sim_bridge.radio.channel_sim import GilbertElliottLink

    a, b = ends
    seed = 21
    cfg = config_for(a, b, tmp_path, channel="default", seed=seed)
    stop_truth = threading.Event()
    with emulator(cfg) as (ports, result):
        th = _truth_sender(ports["truth"], stop_truth)
        time.sleep(0.1)
        sent_at = {}
        for i in range(N_MODEL_PACKETS):
            sent_at[i] = time.monotonic()
            a.sock.sendto(i.to_bytes(4, "little"), ("127.0.0.1", ports["stand_on"]))
            time.sleep(MODEL_GAP_S)
        time.sleep(0.1)
        stop_truth.set()
        th.join()
    trace = [json.loads(x) for x in (tmp_path / "packets.jsonl").read_text().splitlines()]
    assert len(trace) == N_MODEL_PACKETS
    params = load_channel("default")

    # 1. The relay applied exactly the link's decisions: replaying the trace's times and
    #    geometry through a fresh link with the same seed gives the same outcomes.
    replay = GilbertElliottLink(params, np.random.default_rng(seed),
                                include_computation_delay=False)
    for rec in trace:
        out = replay.transmit(rec["t"], rec["d_m"], rec["v_rel_mps"])
        assert out.delivered == rec["delivered"]
        if out.delivered:
            assert out.delay_s == rec["delay_s"]
        assert rec["d_m"] == pytest.approx(MODEL_D_M, abs=0.01)

    # 2. What arrived is what the trace says was delivered, no earlier than the model
    #    delay and late by at most the forwarding tolerance (loopback keeps send order).
    arrivals = {int.from_bytes(d, "little"): t for t, d in b.arrivals}
    delivered = [i for i, rec in enumerate(trace) if rec["delivered"]]
    assert sorted(arrivals) == delivered
    late = np.array([arrivals[i] - sent_at[i] - trace[i]["delay_s"] for i in delivered])
    assert late.min() > 0.0 and np.median(late) < FORWARD_LATE_P50_S

    # 3. The statistics are the model's.
    bound = delay_bound(MODEL_D_M, MODEL_V_MPS, params)
    loss = 1.0 - len(delivered) / N_MODEL_PACKETS
    mean_delay = np.mean([trace[i]["delay_s"] for i in delivered])
    retried = np.mean([rec["attempts"] > 1 for rec in trace])
    pi_b = replay.chain(MODEL_D_M, MODEL_V_MPS).pi_b
    assert loss == pytest.approx(bound.p_loss, abs=LOSS_TOL)
    assert mean_delay == pytest.approx(bound.tau_mean_s - params.tau_c_s, abs=MEAN_DELAY_TOL_S)
    assert retried == pytest.approx(pi_b, abs=RETRIED_TOL)
    fwd = result["stats"]["directions"]["stand_on->give_way"]
    assert fwd["loss_rate"] == pytest.approx(loss)


def test_udp_radios_through_a_half_loss_emulator_deliver_within_budget():
    from onboard.config.channels import load_channel
    from onboard.link.crypto import LinkKeys
    from onboard.link.messages import Codec, StandOnData
    from onboard.runtime.radio import RetryPolicy, UdpRadio
    from sim_bridge.radio.channel_sim import GilbertElliottLink, LossOverride

    psk = bytes(range(9, 41))
    budget, n = 15, 40
    # one attempt per packet, so the override's 50 % is the packet loss; mean burst 2 with
    # p_loss 0.5 is the iid case (r = 1 / 2 = 1 - p_loss)
    params = load_channel("default").replace(retry_limit=1)
    link = GilbertElliottLink(params, np.random.default_rng(4), include_computation_delay=False,
                              override=LossOverride(0.5, 2.0, replace=True))
    policy = RetryPolicy(spacing_s=0.02, max_attempts=budget, max_pending=64, supersede=False)
    # Each trusts the other's session (id as session id): the handshake is not under test.
    codecs = [Codec(LinkKeys.from_psk(psk, a, b), session_id=a) for a, b in ((1, 2), (2, 1))]
    codecs[0].trust_peer_session(2)
    codecs[1].trust_peer_session(1)
    so = UdpRadio(("127.0.0.1", 0), ("127.0.0.1", 9), codecs[0],
                  rng=np.random.default_rng(1), policy=policy)
    gw = UdpRadio(("127.0.0.1", 0), ("127.0.0.1", 9), codecs[1],
                  rng=np.random.default_rng(2), policy=policy)
    cfg = EmulatorConfig(agents=(AgentPort("stand_on", 1, 0, so.local_addr),
                                 AgentPort("give_way", 2, 0, gw.local_addr)), truth_port=0)
    with so, gw, emulator(cfg, links=(link, link)) as (ports, result):
        so.peer_addr = ("127.0.0.1", ports["stand_on"])
        gw.peer_addr = ("127.0.0.1", ports["give_way"])
        got: list[int] = []
        start, sent = time.monotonic(), 0
        while time.monotonic() - start < 10.0:
            if sent < n and time.monotonic() - start > 0.01 * sent:
                so.send(StandOnData(1, sent, 0.0, [0, 0, 10], [0, 0, 0], [0, 0, 0]))
                sent += 1
            so.poll()
            got.extend(r.msg.seq for r in gw.poll())
            if sent == n and so.core.pending == 0:
                break
            time.sleep(0.001)
        stats = so.stats()
    assert sorted(got) == list(range(n))
    assert stats.retries > 0 and stats.acked + stats.gave_up == n
    directions = result["stats"]["directions"]
    total = sum(d["sent"] for d in directions.values())
    dropped = sum(d["dropped"] for d in directions.values())
    # binomial: sd of the loss share over ~200 datagrams is 0.035; 4 sd
    assert dropped / total == pytest.approx(0.5, abs=0.14)


def test_trace_time_is_on_the_run_epoch_when_given(tmp_path, ends):
    a, b = ends
    epoch = time.time() - 100.0  # the run started 100 s ago
    cfg = config_for(a, b, tmp_path, channel="ideal", run_epoch_unix_s=epoch)
    with emulator(cfg) as (ports, _):
        a.sock.sendto(b"x", ("127.0.0.1", ports["stand_on"]))
        assert b.wait_for(1, 1.0)
    rec = json.loads((tmp_path / "packets.jsonl").read_text().splitlines()[0])
    # the thread start and one relay take well under a second
    assert 100.0 <= rec["t"] < 101.0
