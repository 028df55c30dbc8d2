"""The live view during a real bench run (docs/bench.md, "Live view"): clients connect while
it flies, as a user's would.

* pymavlink, as MAVProxy and QGroundControl listen, on each vehicle's ground-station port
  (``--gcs-base-port G``: stand-on on G, give-way on G + 1) sees that vehicle's heartbeats
  and positions;
* a WebSocket client of the Foxglove protocol (``foxglove.sdk.v1``) on ``--foxglove PORT``
  is advertised the standard-schema channels and receives their messages: both poses, the
  scene with the band and the P_S ellipsoids, the events as log messages;
* the bench prints its progress line (t, separation, modes, messages) once a second.
"""

from __future__ import annotations

import json
import threading
import time

import pytest
from _ports import free_bench_base, free_block, free_port, free_tcp_port

from offboard import bench

pytestmark = pytest.mark.bench

PREFLIGHT_S = 25.0  # process start takes 10-15 s on this loaded 2-core machine
MISSION_S = 6.0


class _GcsListener(threading.Thread):
    """pymavlink listening where a ground station listens; counts messages per sysid."""

    def __init__(self, port: int, stop: threading.Event) -> None:
        super().__init__(daemon=True)
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
        self.stop, self.seen = stop, {}
        self.positions: list[tuple[float, float, float]] = []

    def run(self) -> None:
        while not self.stop.is_set():
            msg = self.conn.recv_match(blocking=True, timeout=0.5)
            if msg is None or msg.get_type() == "BAD_DATA":
                continue
            key = (msg.get_srcSystem(), msg.get_type())
            self.seen[key] = self.seen.get(key, 0) + 1
            if msg.get_type() == "LOCAL_POSITION_NED":
                self.positions.append((msg.x, msg.y, msg.z))
        self.conn.close()


class _FoxgloveClient(threading.Thread):
    """Connects (retrying until the server is up), subscribes to every channel advertised,
    keeps the binary message payloads per topic."""

    def __init__(self, port: int, stop: threading.Event) -> None:
        super().__init__(daemon=True)
        self.port, self.stop = port, stop
        self.schemas: dict[str, str] = {}
        self.payloads: dict[str, list[bytes]] = {}
        # What else the server said (status messages, unadvertisements, subscriptions
        # refused): shown when a channel stays silent, which a loaded CI run saw once.
        self.said: list[dict] = []
        self.error: Exception | None = None

    def run(self) -> None:
        from websockets.exceptions import ConnectionClosedOK
        from websockets.sync.client import connect

        try:
            while not self.stop.is_set():
                try:
                    ws = connect(f"ws://127.0.0.1:{self.port}", subprotocols=["foxglove.sdk.v1"],
                                 open_timeout=2)
                    break
                except OSError:
                    time.sleep(0.2)
            else:
                return
            by_sub: dict[int, str] = {}
            with ws:
                while not self.stop.is_set():
                    try:
                        msg = ws.recv(timeout=0.5)
                    except TimeoutError:
                        continue
                    except ConnectionClosedOK:
                        return  # the bench stopped its server at the end of the run
                    if isinstance(msg, str):
                        body = json.loads(msg)
                        if body["op"] == "advertise":
                            subs = []
                            for c in body["channels"]:
                                self.schemas[c["topic"]] = c["schemaName"]
                                by_sub[c["id"]] = c["topic"]
                                subs.append({"id": c["id"], "channelId": c["id"]})
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                        elif body["op"] != "serverInfo":
                            self.said.append(body)
                    elif msg[0] == 0x01:  # message data: op, subscription id, log time, payload
                        topic = by_sub[int.from_bytes(msg[1:5], "little")]
                        self.payloads.setdefault(topic, []).append(bytes(msg[13:]))
        except Exception as exc:  # noqa: BLE001 - reported by the test, not swallowed
            self.error = exc


def test_clients_watch_a_bench_run_live(tmp_path, capsys):
    pytest.importorskip("foxglove")
    pytest.importorskip("websockets")
    base = free_bench_base()
    gcs, fox = free_block(2), free_tcp_port()
    stop = threading.Event()
    gcs_clients = [_GcsListener(gcs, stop), _GcsListener(gcs + 1, stop)]
    fox_client = _FoxgloveClient(fox, stop)
    for c in (*gcs_clients, fox_client):
        c.start()
    try:
        summary = bench.run_bench("relay", tmp_path / "run", duration_s=MISSION_S,
                                  mavlink_base_port=base, radio_base_port=base + 2,
                                  preflight_s=PREFLIGHT_S, echo=lambda *_: None,
                                  foxglove_port=fox, gcs_base_port=gcs)
    finally:
        stop.set()
        for c in (*gcs_clients, fox_client):
            c.join(timeout=5)
    assert summary["min_separation_m"] is not None
    # The ground-station mirror: vehicle i on gcs + i, heartbeats and positions, airborne.
    for sysid, client in ((1, gcs_clients[0]), (2, gcs_clients[1])):
        assert client.seen.get((sysid, "HEARTBEAT"), 0) >= 5, client.seen
        assert client.seen.get((sysid, "LOCAL_POSITION_NED"), 0) >= 50, client.seen
        assert {s for s, _ in client.seen} == {sysid}, client.seen
        assert min(z for _, _, z in client.positions) < -1.0  # NED: above 1 m, it took off
    # Foxglove: standard schemas, and messages on each channel while it flew.
    assert fox_client.error is None, fox_client.error
    s = fox_client.schemas
    assert s.get("/scene") == "foxglove.SceneUpdate", s
    assert s.get("/stand_on/pose") == s.get("/give_way/pose") == "foxglove.PoseInFrame", s
    assert s.get("/events") == "foxglove.Log", s
    got = fox_client.payloads
    assert len(got.get("/stand_on/pose", [])) >= 20 and len(got.get("/give_way/pose", [])) >= 20, (
        {k: len(v) for k, v in got.items()}, fox_client.said)
    scene = got.get("/scene", [])
    assert any(b"band" in p for p in scene) and any(b"p_s" in p for p in scene)
    # The give-way's pre-flight milestones are an event at its first step.
    assert any(b"preflight" in p for p in got.get("/events", [])), got.keys()
    live = [json.loads(p) for p in got.get("/live", [])]
    seps = [r["separation_m"] for r in live if r["separation_m"] is not None]
    assert seps and 1.5 < min(seps) and max(seps) < 13.0
    # The progress line: plain lines (stderr is no TTY here), about one a second.
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("bench  t=")]
    assert len(lines) >= PREFLIGHT_S, lines[-3:]
    flying = [ln for ln in lines if "stand_on offboard OFFBOARD" in ln
              and "give_way offboard OFFBOARD" in ln]
    assert len(flying) >= MISSION_S - 2, lines[-5:]
    assert "separation " in flying[-1] and " m (band 1.5..13)" in flying[-1], flying[-1]


def test_a_solo_onboard_process_prints_its_progress_and_streams_to_foxglove(tmp_path):
    """`giveway onboard` alone against a sim-bridge vehicle (docs/deploy.md section 6):
    plain progress lines on stderr, and its own Foxglove stream with ``--foxglove``. No
    epoch: the mission starts 15 s after the process has started (however slowly)."""
    pytest.importorskip("foxglove")
    import subprocess
    import sys

    from test_runtime import _solo_config

    from sim_bridge.vehicle_launcher import start_vehicle

    port, fox = free_port(), free_tcp_port()
    cfg = _solo_config(tmp_path, port, duration_s=4.0)
    stop = threading.Event()
    client = _FoxgloveClient(fox, stop)
    client.start()
    try:
        with start_vehicle(1, port):
            res = subprocess.run(
                [sys.executable, "-m", "offboard.cli", "onboard", "--config", str(cfg),
                 "--run-dir", str(tmp_path / "run"), "--foxglove", str(fox)],
                capture_output=True, text=True, timeout=120,
                cwd=bench.Path(__file__).resolve().parent.parent)
    finally:
        stop.set()
        client.join(timeout=5)
    assert res.returncode == 0, res.stderr[-2000:]
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("solo      t=")]
    # Once a second from the loop's start (pre-flight, t < 0) to the landing.
    ts = [float(ln.split("t=")[1].split(" s")[0]) for ln in lines]
    assert sum(t >= 0.0 for t in ts) >= 3 and min(ts) < 0.0, res.stderr[-2000:]
    gaps = sorted(b - a for a, b in zip(ts, ts[1:], strict=False))
    # Never two in one second; a loop stalled by the load may leave a longer gap.
    assert gaps[0] > 0.5 and 0.9 < gaps[len(gaps) // 2] < 1.2, ts
    assert any(" offboard OFFBOARD armed  peer -  radio tx 0 rx 0" in ln for ln in lines), lines
    assert f"Foxglove live stream on ws://127.0.0.1:{fox}" in res.stderr
    assert client.error is None, client.error
    assert client.schemas.get("/solo/pose") == "foxglove.PoseInFrame", client.schemas
    counts = {k: len(v) for k, v in client.payloads.items()}
    assert counts.get("/solo/pose", 0) >= 20, (counts, client.said)
