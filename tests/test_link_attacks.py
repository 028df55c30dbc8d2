"""The attacks of issue 13 against real processes on loopback.

* a bench run under attack: unsigned stranger commands (force disarm, AUTO.LAND) at both
  vehicles and spoofed autopilot telemetry at both onboard processes, all along the flight;
* an agent restarting with its clock stepped back 1 h: no (key, nonce) of its first boot
  again, no lock-out, and the first boot's recorded datagrams rejected;
* an onboard process that gives up control tells its peer (``Degraded``), logs its
  rejections by reason every second and names a companion stall with its length.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from _ports import free_bench_base, free_port
from pymavlink.dialects.v20 import common as mavlink

from offboard import bench

REPO = Path(__file__).resolve().parent.parent
LAND = (4 << 16) | (6 << 24)  # PX4 custom mode AUTO.LAND
MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_DO_SET_MODE, FORCE = 400, 176, 21196


def _ready_port(log: Path, timeout_s: float) -> int | None:
    """The UDP port a sim-bridge vehicle sends from, read from its ready line."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if log.exists():
            m = re.search(r"local=[\d.]+:(\d+)", log.read_text(errors="replace"))
            if m:
                return int(m.group(1))
        time.sleep(0.2)
    return None


class Attacker(threading.Thread):
    """A stranger on loopback: no key, so everything it sends is unsigned."""

    def __init__(self, run_dir: Path, mavlink_ports: tuple[int, int]) -> None:
        super().__init__(daemon=True)
        self.run_dir = run_dir
        self.onboard_ports = mavlink_ports
        self.stop = threading.Event()
        self.sent = 0
        self.vehicle_ports: dict[int, int] = {}

    def run(self) -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for sysid, role in ((1, "stand_on"), (2, "give_way")):
                port = _ready_port(self.run_dir / "bench" / f"vehicle_{role}.log", 60.0)
                if port is not None:
                    self.vehicle_ports[sysid] = port
            gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
            while not self.stop.is_set():
                for sysid, onboard_port in zip((1, 2), self.onboard_ports, strict=True):
                    fake_ap = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
                    frames = [
                        (gcs.command_long_encode(sysid, 1, MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                 0, FORCE, 0, 0, 0, 0, 0), gcs,
                         self.vehicle_ports.get(sysid)),
                        (gcs.command_long_encode(sysid, 1, MAV_CMD_DO_SET_MODE, 0, 1, 4, 6,
                                                 0, 0, 0, 0), gcs, self.vehicle_ports.get(sysid)),
                        (fake_ap.heartbeat_encode(2, 12, 129, LAND, 4), fake_ap, onboard_port),
                        (fake_ap.local_position_ned_encode(1000, 40.0, 40.0, -2.0, 0, 0, 0),
                         fake_ap, onboard_port),
                    ]
                    for msg, mav, port in frames:
                        if port is not None:
                            s.sendto(msg.pack(mav), ("127.0.0.1", port))
                            self.sent += 1
                self.stop.wait(0.05)


@pytest.mark.slow
@pytest.mark.bench
def test_bench_under_attack_flies_both_agents_to_the_end_with_s_min_kept(tmp_path):
    """Issue 13, attack 1: on main (bench unsigned) this ended both flights early."""
    mission_s, base = 15.0, free_bench_base()
    run_dir = tmp_path / "run"
    ports = bench.BenchPorts.from_bases(base, base + 2)
    attacker = Attacker(run_dir, ports.mavlink)
    attacker.start()
    try:
        summary = bench.run_bench("relay", run_dir, duration_s=mission_s, preflight_s=15.0,
                                  mavlink_base_port=base, radio_base_port=base + 2,
                                  echo=lambda *_: None)
    finally:
        attacker.stop.set()
        attacker.join(5.0)
    assert set(attacker.vehicle_ports) == {1, 2} and attacker.sent > 1000
    assert sorted(summary["processes"])[:2] == ["onboard_give_way=0", "onboard_stand_on=0"]
    events = summary["events"]
    assert not any(k in events for k in ("control_taken", "link_lost", "failsafe")), events
    assert summary["duration_s"] >= mission_s - 0.5
    assert summary["violations_min"] == 0
    assert summary["min_separation_m"] >= summary["s_min_m"]
    # The attack arrived and was refused: the vehicles count unsigned commands, the onboard
    # links count unsigned telemetry as malformed.
    for role in ("stand_on", "give_way"):
        text = (run_dir / "bench" / f"vehicle_{role}.log").read_text()
        assert int(re.search(r"unsigned_rejected=(\d+)", text).group(1)) > 100, text[-500:]


# ---------------------------------------------------------------- restart, clock 1 h back

SENDER = r"""
import sys, time, json
from pathlib import Path
step_s = float(sys.argv[2])
# A companion without a real-time clock: this boot's wall clock is step_s behind.
_time, _time_ns = time.time, time.time_ns
time.time = lambda: _time() - step_s
time.time_ns = lambda: _time_ns() - int(step_s * 1e9)
from onboard.config.agent import load_agent_config
from onboard.link.messages import Heartbeat
from onboard.logs.flightlog import RunLogger
from onboard.runtime.process import RunClock, _open_radio
cfg = load_agent_config(sys.argv[1])
clock = RunClock(cfg.run_epoch_unix_s)
logger = RunLogger(Path(sys.argv[3]), cfg.agent)
radio = _open_radio(cfg, clock, logger)
end = time.monotonic() + float(sys.argv[4])
k = 0
while time.monotonic() < end:
    radio.poll()
    radio.send(Heartbeat(cfg.sysid, k, clock()))
    k += 1
    time.sleep(0.01)
print(json.dumps({"session": radio.core.codec.session_id, "sent": k}), flush=True)
radio.close()
logger.close()
"""


def _agent_config(tmp_path: Path, role: str, sysid: int, peer: int, local: int, peer_port: int,
                  psk: Path, epoch: float) -> Path:
    from onboard.config.agent import dump_agent_config

    path = tmp_path / f"{role}.toml"
    path.write_text(dump_agent_config({
        "role": role, "sysid": sysid, "scenario": "relay", "run_epoch_unix_s": epoch,
        "autopilot": {"url": "udp://127.0.0.1:9", "insecure": True},
        "radio": {"local": f"127.0.0.1:{local}", "peer": f"127.0.0.1:{peer_port}",
                  "peer_sysid": peer, "key_file": str(psk)}}))
    return path


_HDR = struct.Struct("<BBBHHQIQd")  # docs/messages.md, table 1


def test_restart_with_the_clock_stepped_back_1h_no_nonce_reuse_no_lock_out(tmp_path):
    """Issue 13, attacks 2 and 3 with real processes: the stand-on's second boot has its
    wall clock 1 h behind. A tap between the agents records every datagram of both boots;
    the give-way's radio runs in this process, built by the runtime's own function."""
    from onboard.config.agent import load_agent_config
    from onboard.config.keys import generate_psk, write_psk
    from onboard.link.messages import Heartbeat
    from onboard.logs.flightlog import RunLogger
    from onboard.runtime.process import RunClock, _open_radio

    psk = tmp_path / "link.psk"
    write_psk(psk, generate_psk())
    epoch = time.time() - 10.0
    gw_port, tap_port = free_port(), free_port()
    so_cfg = _agent_config(tmp_path, "stand_on", 1, 2, free_port(), tap_port, psk, epoch)
    gw_cfg = _agent_config(tmp_path, "give_way", 2, 1, gw_port, tap_port, psk, epoch)
    cfg = load_agent_config(gw_cfg)
    logger = RunLogger(tmp_path / "gw", "give_way")
    gw = _open_radio(cfg, RunClock(epoch), logger)
    tap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tap.bind(("127.0.0.1", tap_port))
    tap.setblocking(False)
    so_addr = ("127.0.0.1", load_agent_config(so_cfg).radio.local[1])
    gw.peer_addr = ("127.0.0.1", tap_port)
    recorded: dict[int, list[bytes]] = {}
    heard: dict[int, int] = {}

    def pump(seconds: float, boot: int) -> None:
        end = time.monotonic() + seconds
        k = 0
        while time.monotonic() < end:
            while True:  # the tap: stand-on -> give-way recorded, give-way -> stand-on
                try:
                    data, addr = tap.recvfrom(2048)
                except BlockingIOError:
                    break
                if addr[1] == gw_port:
                    tap.sendto(data, so_addr)
                else:
                    recorded.setdefault(boot, []).append(data)
                    tap.sendto(data, ("127.0.0.1", gw_port))
            for r in gw.poll():
                if isinstance(r.msg, Heartbeat):
                    heard[boot] = heard.get(boot, 0) + 1
            gw.send(Heartbeat(2, k, 0.0))
            k += 1
            time.sleep(0.005)

    try:
        for boot, step_s in ((1, 0.0), (2, 3600.0)):
            proc = subprocess.Popen(
                [sys.executable, "-c", SENDER, str(so_cfg), str(step_s),
                 str(tmp_path / f"so{boot}"), "4.0"],
                cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            pump(6.0, boot)
            out, err = proc.communicate(timeout=30)
            assert proc.returncode == 0, err
            # What this boot sent after the pump (a loaded machine starts the sender late)
            # still waits at the tap: it is this boot's, not the next one's (CI on d4385de,
            # load average 4: boot 1's session was among boot 2's recorded datagrams).
            pump(0.3, boot)
        # No lock-out: the second boot (clock 1 h behind) is heard, most of what it sent.
        assert heard.get(1, 0) > 100 and heard.get(2, 0) > 100, (heard, gw.stats())
        # No (key, nonce) pair twice: the key is the session's, the nonce src || counter.
        pairs = [(h[5], h[3], h[7]) for d in recorded[1] + recorded[2]
                 for h in [_HDR.unpack_from(d)]]
        assert len(pairs) == len(set(pairs))
        sessions = {b: {_HDR.unpack_from(d)[5] for d in recorded[b]} for b in (1, 2)}
        assert len(sessions[1]) == len(sessions[2]) == 1 and sessions[1] != sessions[2]
        # A datagram recorded in the previous session is rejected now.
        before = gw.stats().received
        rejected_before = gw.stats().decode_errors.get("unverified_session", 0)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for data in recorded[1][-20:]:
                s.sendto(data, ("127.0.0.1", gw_port))
        time.sleep(0.2)
        assert gw.poll() == [] and gw.stats().received == before
        assert gw.stats().decode_errors["unverified_session"] >= rejected_before + 20
    finally:
        tap.close()
        gw.close()
        logger.close()


# ------------------------------------------------- Degraded, rejection reasons, stall


def _procs_stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def test_onboard_process_logs_reasons_and_stalls_and_tells_its_peer_when_it_gives_up(
        tmp_path):
    """A signed give-way onboard process against a signed sim-bridge vehicle, its peer's
    radio in this process. The peer sends forged and replayed datagrams, the process is
    frozen 0.6 s (SIGSTOP; under the vehicle's 1 s offboard-loss timeout), then its vehicle
    is killed: it gives up (autopilot link lost)
    and its peer receives ``Degraded``."""
    from onboard.config.agent import dump_agent_config, load_agent_config
    from onboard.config.keys import write_fleet_keys
    from onboard.link.crypto import LinkKeys
    from onboard.link.messages import Codec, Heartbeat
    from onboard.logs.flightlog import RunLogger, read_agent_log
    from onboard.runtime.process import RunClock, _open_radio

    keys = write_fleet_keys(tmp_path / "keys", [1, 2])
    mav_port, gw_port, so_port = free_port(), free_port(), free_port()
    epoch = time.time() + 14.0
    # The peer here is a radio, not a stand-on: nothing answers the pre-flight start
    # confirmation, which would refuse the mission (tests/test_preflight.py).
    scenario = tmp_path / "relay_alone.toml"
    scenario.write_text((REPO / "scenarios" / "relay.toml").read_text()
                        + "\n[preflight]\nrequired = false\n")
    common = {"scenario": str(scenario), "vehicle": "crazyflie", "run_epoch_unix_s": epoch,
              "log_dir": str(tmp_path / "logs"), "duration_s": 60.0}
    gw_cfg = tmp_path / "give_way.toml"
    gw_cfg.write_text(dump_agent_config({
        "role": "give_way", "sysid": 2, **common,
        "autopilot": {"url": f"udp://127.0.0.1:{mav_port}",
                      "signing_key_file": str(keys["mavlink_2"])},
        "radio": {"local": f"127.0.0.1:{gw_port}", "peer": f"127.0.0.1:{so_port}",
                  "peer_sysid": 1, "key_file": str(keys["psk"])}}))
    so_cfg = tmp_path / "stand_on.toml"
    so_cfg.write_text(dump_agent_config({
        "role": "stand_on", "sysid": 1, **common,
        "autopilot": {"url": "udp://127.0.0.1:9", "insecure": True},
        "radio": {"local": f"127.0.0.1:{so_port}", "peer": f"127.0.0.1:{gw_port}",
                  "peer_sysid": 2, "key_file": str(keys["psk"])}}))
    cli = [sys.executable, "-m", "offboard.cli"]
    vehicle = subprocess.Popen(
        [*cli, "sim-bridge", "--sysid", "2", "--mavlink", f"udpout:127.0.0.1:{mav_port}",
         "--spawn-enu", "0,6.5", "--signing-key", str(keys["mavlink_2"]), "--require-signing"],
        cwd=REPO, stdout=open(tmp_path / "vehicle.log", "wb"), stderr=subprocess.STDOUT,
        start_new_session=True)
    onboard = subprocess.Popen(
        [*cli, "onboard", "--config", str(gw_cfg), "--run-dir", str(tmp_path / "run")],
        cwd=REPO, stdout=open(tmp_path / "onboard.log", "wb"), stderr=subprocess.STDOUT,
        start_new_session=True)
    cfg = load_agent_config(so_cfg)
    clock = RunClock(epoch)
    logger = RunLogger(tmp_path / "so", "stand_on")
    peer = _open_radio(cfg, clock, logger)
    forger = Codec(LinkKeys.from_psk(bytes(range(40, 72)), 1, 2, cfg.mission_id), session_id=5)
    degraded_at = None
    try:
        def run_peer(until_t: float, hostile: bool) -> None:
            nonlocal degraded_at
            k = 0
            while clock() < until_t and degraded_at is None:
                peer.poll()
                peer.send(Heartbeat(1, k, clock()))
                if hostile and k % 10 == 0:
                    genuine = peer.core.codec.encode(Heartbeat(1, k, clock()))
                    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                        s.sendto(forger.encode(Heartbeat(1, k, clock())), ("127.0.0.1", gw_port))
                        for _ in range(2):  # the second copy is a replay
                            s.sendto(genuine, ("127.0.0.1", gw_port))
                if peer.core.peer_degraded:
                    degraded_at = clock()
                k += 1
                time.sleep(0.02)

        run_peer(3.0, hostile=True)
        assert onboard.poll() is None, (tmp_path / "onboard.log").read_text()
        os.killpg(onboard.pid, signal.SIGSTOP)
        time.sleep(0.6)
        os.killpg(onboard.pid, signal.SIGCONT)
        run_peer(5.0, hostile=False)
        os.killpg(vehicle.pid, signal.SIGKILL)
        run_peer(15.0, hostile=False)
        assert onboard.wait(timeout=20) == 4, (tmp_path / "onboard.log").read_text()
        assert degraded_at is not None  # the peer was told, and blacks the link out
        assert peer.stats().peer_degraded
    finally:
        _procs_stop([onboard, vehicle])
        peer.close()
        logger.close()
    log = read_agent_log(tmp_path / "run" / "give_way.mcap")
    events = [{"type": e["type"], **e["details"]} for e in log.topics["/events"]]
    stalls = [e for e in events if e["type"] == "companion_stall"]
    assert stalls and 0.5 <= max(e["stall_s"] for e in stalls) <= 2.0, stalls
    assert any(e["type"] == "degraded_sent" and e["code"] == 4 for e in events)
    reasons = [r.get("radio_rejected_by_reason") or {} for r in log.topics["/loop_stats"]]
    assert sum(r.get("auth_failed", 0) for r in reasons) > 0, reasons
    assert sum(r.get("replay", 0) for r in reasons) > 0, reasons
