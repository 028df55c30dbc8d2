"""The live view's parts on their own: the onboard progress line (plain lines off a TTY, one
rewritten line on a TTY, none with --quiet), the live datagram, the bench's progress line,
the P_S ellipsoid as a Foxglove sphere primitive, and the shipped Foxglove layout against
the channels a real publisher advertises to a real WebSocket client."""

from __future__ import annotations

import io
import json
import time
from pathlib import Path

import numpy as np
import pytest

from offboard.live.collector import LiveCollector, bench_progress
from onboard.runtime.live import LiveSnapshot, LiveView, pack_live, unpack_live
from onboard.units.prediction import Ellipsoid, InclusionSet

REPO = Path(__file__).resolve().parent.parent
LAYOUT = REPO / "offboard" / "foxglove" / "giveway_layout.json"


class _Tty(io.StringIO):
    """A terminal as the view sees one: a text stream that says it is a TTY."""

    def isatty(self) -> bool:
        return True


def _prediction(center, shape) -> InclusionSet:
    return InclusionSet(0.0, (Ellipsoid(np.asarray(center, float), np.asarray(shape, float)),))


def _fly(view: LiveView, seconds: float, step_s: float = 0.01) -> None:
    """Steps of a 100-Hz loop: the give-way at (0, 6.5, 2), P_S round (0, 0, 2)."""
    view.record("/mode", 0.0, {"phase": "offboard", "mode": "OFFBOARD", "armed": True})
    for k in range(int(round(seconds / step_s))):
        t = k * step_s
        view.record("/state", t, {"p": [0.0, 6.5, 2.0]})
        view.record("/prediction", t, {"prediction": _prediction([0, 0, 2], np.eye(3))})
        if k == 5:
            view.record("/events", t, {"type": "request", "details": {"x": float("nan")}})
        view.tick(t, "offboard", radio_tx=k, radio_rx=k // 2)


def test_off_a_tty_the_progress_line_is_a_plain_line_a_second():
    out = io.StringIO()
    view = LiveView("give_way", out=out)
    _fly(view, 3.0)
    lines = out.getvalue().splitlines()
    assert len(lines) == 3, lines  # t = 0, 1, 2 s
    assert "\r" not in out.getvalue()
    assert lines[-1].startswith("give_way  t=   2.0 s  offboard OFFBOARD armed  peer 6.50 m")
    assert "radio tx 200 rx 100  events 1" in lines[-1]


def test_on_a_tty_the_progress_line_is_rewritten_in_place():
    out = _Tty()
    view = LiveView("give_way", out=out)
    _fly(view, 3.0)
    view.close()
    text = out.getvalue()
    assert text.count("\r\x1b[K") == 3 and text.count("\n") == 1 and text.endswith("\n")


def test_quiet_prints_nothing():
    out = io.StringIO()
    view = LiveView("give_way", out=out, quiet=True)
    _fly(view, 3.0)
    assert out.getvalue() == ""


def test_the_live_datagram_round_trips_and_fits_one_mtu():
    big = LiveSnapshot("give_way", t=3.0, p_enu_m=[0.0, 6.5, 2.0], phase="offboard",
                       mode="OFFBOARD", armed=True, radio_tx=7, radio_rx=5, events_total=40,
                       ellipsoids=[{"center": [1.0, 2.0, 3.0], "shape": np.eye(3).tolist()}] * 4,
                       events=[{"t": 1.0, "type": "request", "details": {"note": "x" * 300}}] * 8)
    data = pack_live(big)
    assert len(data) <= 1472
    back = unpack_live(data)
    assert back.agent == "give_way" and back.p_enu_m == [0.0, 6.5, 2.0] and back.armed
    assert back.ellipsoids and back.ellipsoids[0]["center"] == [1.0, 2.0, 3.0]
    for bad, what in ((b"\xff", "not JSON"), (b'{"v": 9, "agent": "a"}', "version"),
                      (b'{"v": 1, "agent": "a", "p": [1, 2]}', "'p'")):
        with pytest.raises(ValueError, match=what):
            unpack_live(bad)


def test_the_bench_collects_both_agents_and_prints_their_separation():
    out = io.StringIO()
    collector = LiveCollector((1.5, 13.0), out=out)
    views = {r: LiveView(r, quiet=True, live_to=collector.address) for r in ("stand_on",
                                                                              "give_way")}
    try:
        for role, p in (("stand_on", [0.0, 0.0, 2.0]), ("give_way", [0.0, 6.5, 2.0])):
            views[role].record("/state", 1.0, {"p": p})
            views[role].tick(1.0, "offboard", 3, 4)
        deadline = time.monotonic() + 5.0
        while len(collector.snapshots) < 2 and time.monotonic() < deadline:
            collector.poll(0.5)  # before t = 1: no line yet after the first
            time.sleep(0.01)
        collector.poll(1.0)
    finally:
        for v in views.values():
            v.close()
        collector.close()
    last = out.getvalue().splitlines()[-1]
    assert last.startswith("bench  t=   1.0 s  separation 6.50 m (band 1.5..13)"), last
    assert "stand_on offboard -  give_way offboard -" in last
    assert "radio tx 3/3 rx 4/4" in last
    far = bench_progress(2.0, {"stand_on": LiveSnapshot("stand_on", p_enu_m=[0, 0, 0]),
                               "give_way": LiveSnapshot("give_way", p_enu_m=[0, 20, 0])},
                         (1.5, 13.0))
    assert "separation 20.00 m OUTSIDE" in far


def test_an_ellipsoid_becomes_the_sphere_primitive_that_is_it():
    from onboard.logs.foxglove_json import ellipsoid_pose_size

    rng = np.random.default_rng(3)
    a = rng.normal(size=(3, 3))
    q = a @ a.T + 0.1 * np.eye(3)
    pos, (x, y, z, w), diam = ellipsoid_pose_size([1.0, 2.0, 3.0], q)
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    semi = np.asarray(diam) / 2.0
    # The unit sphere scaled by the semi-axes and turned by the pose is E(c, Q).
    np.testing.assert_allclose(r @ np.diag(semi ** 2) @ r.T, q, atol=1e-9)
    assert pos == [1.0, 2.0, 3.0]


def _advertised(port: int, timeout_s: float = 3.0) -> dict[str, str]:
    from websockets.sync.client import connect

    topics: dict[str, str] = {}
    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"]) as ws:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                msg = ws.recv(timeout=0.3)
            except TimeoutError:
                if topics:
                    break
                continue
            if isinstance(msg, str) and json.loads(msg)["op"] == "advertise":
                topics.update({c["topic"]: c["schemaName"] for c in json.loads(msg)["channels"]})
    return topics


def test_named_agents_pose_channels_are_advertised_before_any_frame():
    """A client that connects before the first frame is told of every named agent's pose
    channel at once, so it never subscribes to a channel advertised mid-connection: that
    subscription foxglove-sdk 0.30 may refuse ("Unknown channel ID"), and the channel stays
    silent for that client (tests/test_bench_live.py saw it on a loaded machine)."""
    pytest.importorskip("foxglove")
    from onboard.runtime.live_foxglove import open_publisher

    pub = open_publisher(0, (1.5, 13.0), agents=["stand_on", "give_way"])
    try:
        topics = _advertised(pub.port)
    finally:
        pub.close()
    assert topics.get("/stand_on/pose") == topics.get("/give_way/pose") == "foxglove.PoseInFrame"


def test_the_shipped_layout_shows_only_topics_the_stream_has():
    pytest.importorskip("foxglove")
    from onboard.runtime.live_foxglove import FoxglovePublisher

    pub = FoxglovePublisher(0, (1.5, 13.0))
    try:
        pub.publish([LiveSnapshot("stand_on", t=0.0, p_enu_m=[0, 0, 2]),
                     LiveSnapshot("give_way", t=0.0, p_enu_m=[0, 6.5, 2])], 0.0)
        topics = _advertised(pub.port)
    finally:
        pub.close()
    assert topics["/scene"] == "foxglove.SceneUpdate"
    assert topics["/stand_on/pose"] == topics["/give_way/pose"] == "foxglove.PoseInFrame"
    assert topics["/events"] == "foxglove.Log" and topics["/live"] == "giveway.Live"
    layout = json.loads(LAYOUT.read_text())
    named = set(layout["configById"]["3D!giveway"]["topics"])
    named |= {layout["configById"]["RosOut!events"]["topicToRender"],
              layout["configById"]["RawMessages!live"]["topicPath"]}
    named |= {p["value"].split(".")[0] for p in layout["configById"]["Plot!separation"]["paths"]}
    assert named <= set(topics), named - set(topics)
