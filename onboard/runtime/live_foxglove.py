"""A live Foxglove stream (``foxglove-sdk``'s WebSocket server) of one or two agents.

Channels (docs/bench.md, "Live view"; frame ``world`` is the scenario's ENU frame [m]):

* ``/<agent>/pose``, ``foxglove.PoseInFrame``: the agent's position;
* ``/scene``, ``foxglove.SceneUpdate``: entity ``<agent>`` (a 0.3-m sphere), ``band``
  (spheres of radius ``s_min`` and ``s_max`` round the stand-on) and ``p_s`` (the
  give-way's ``P_S`` ellipsoids, each a sphere primitive scaled and turned to it);
* ``/events``, ``foxglove.Log``: every event, ``name`` the agent, ``message`` its type and
  details;
* ``/live``, JSON: ``t``, ``separation_m`` (null unless both agents are seen) and per agent
  ``phase``, ``mode``, ``radio_tx``, ``radio_rx``.

``offboard/foxglove/giveway_layout.json`` is a layout (3-D, plot, log panels) on these
topics.  The SDK is an optional dependency (``pip install 'giveway[live]'``):
:func:`open_publisher` says so in one line when it is missing.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import numpy as np

from onboard.logs.foxglove_json import ellipsoid_pose_size

__all__ = ["FoxglovePublisher", "open_publisher", "separation_m"]

_VEHICLE_DIAMETER_M = 0.3
_LIVE_SCHEMA = json.dumps({
    "type": "object", "properties": {
        "t": {"type": "number"}, "separation_m": {"type": ["number", "null"]},
        "agents": {"type": "object"}}}).encode()
_COLORS = {"stand_on": (0.2, 0.45, 1.0), "give_way": (1.0, 0.55, 0.1)}


def separation_m(snapshots: Sequence[Any]) -> float | None:
    """Distance between the first two agents with a position, or None."""
    ps = [s.p_enu_m for s in snapshots if s.p_enu_m is not None]
    if len(ps) < 2:
        return None
    return float(np.linalg.norm(np.asarray(ps[0], dtype=float) - np.asarray(ps[1], dtype=float)))


class FoxglovePublisher:
    """The server and its channels; :meth:`publish` sends one frame of every channel.

    ``port`` 0 takes a free port (read it back from :attr:`port`); ``band_m`` is the
    scenario's ``(s_min, s_max)``, drawn round the agent named ``stand_on``; ``agents``
    names the agents whose pose channels exist from the start.

    Every channel is made before the server starts. foxglove-sdk 0.30 advertises a channel
    made while a client is connected before it can take that client's subscription, and
    refuses a quick one ("Unknown channel ID"): the client then never gets the channel's
    messages (1 of 30 tries here, and the loaded CI run's silent pose channels). An agent
    not named in ``agents`` still gets its channel at its first snapshot, with that risk.
    """

    def __init__(self, port: int, band_m: tuple[float, float] | None = None,
                 host: str = "127.0.0.1", name: str = "giveway",
                 agents: Sequence[str] = ()) -> None:
        import foxglove
        from foxglove import channels

        self._fg = foxglove
        self._ctx = foxglove.Context()
        self.band_m = band_m
        self._scene = channels.SceneUpdateChannel("/scene", context=self._ctx)
        self._log = channels.LogChannel("/events", context=self._ctx)
        self._live = foxglove.Channel("/live", message_encoding="json", context=self._ctx,
                                      schema=foxglove.Schema(name="giveway.Live",
                                                             encoding="jsonschema",
                                                             data=_LIVE_SCHEMA))
        self._pose_channel = channels.PoseInFrameChannel
        self._poses: dict[str, Any] = {
            a: self._pose_channel(f"/{a}/pose", context=self._ctx) for a in agents}
        self.server = foxglove.start_server(name=name, host=host, port=port, context=self._ctx)
        self.port = int(self.server.port)

    def publish(self, snapshots: Sequence[Any], t: float) -> None:
        """One frame of the agents in ``snapshots`` (:class:`onboard.runtime.live.LiveSnapshot`)
        at run time ``t`` [s]; their ``events`` go out as log messages."""
        from foxglove import messages as m

        stamp = m.Timestamp.now()
        entities = []
        for s in snapshots:
            for ev in s.events:
                self._log.log(m.Log(timestamp=stamp, level=m.LogLevel.Info, name=s.agent,
                                    message=f"t={ev['t']:.2f} s {ev['type']} "
                                            f"{json.dumps(ev.get('details') or {})}"))
            if s.p_enu_m is None:
                continue
            pos = m.Vector3(x=s.p_enu_m[0], y=s.p_enu_m[1], z=s.p_enu_m[2])
            pose = m.Pose(position=pos, orientation=m.Quaternion(w=1.0))
            if s.agent not in self._poses:
                self._poses[s.agent] = self._pose_channel(f"/{s.agent}/pose", context=self._ctx)
            self._poses[s.agent].log(m.PoseInFrame(timestamp=stamp, frame_id="world", pose=pose))
            r, g, b = _COLORS.get(s.agent, (0.7, 0.7, 0.7))
            entities.append(_entity(m, stamp, s.agent, [_sphere(
                m, s.p_enu_m, [0.0, 0.0, 0.0, 1.0], [_VEHICLE_DIAMETER_M] * 3, (r, g, b, 1.0))]))
            if s.agent == "stand_on" and self.band_m is not None:
                lo, hi = self.band_m
                entities.append(_entity(m, stamp, "band", [
                    _sphere(m, s.p_enu_m, [0.0, 0.0, 0.0, 1.0], [2 * lo] * 3, (1, 0.1, 0.1, 0.25)),
                    _sphere(m, s.p_enu_m, [0.0, 0.0, 0.0, 1.0], [2 * hi] * 3,
                            (0.1, 0.8, 0.2, 0.08))]))
            if s.ellipsoids:
                spheres = [_sphere(m, *ellipsoid_pose_size(e["center"], e["shape"]),
                                   (0.6, 0.2, 0.9, 0.3)) for e in s.ellipsoids]
                entities.append(_entity(m, stamp, "p_s", spheres))
        if entities:
            self._scene.log(m.SceneUpdate(entities=entities))
        self._live.log({"t": t, "separation_m": separation_m(snapshots),
                        "agents": {s.agent: {"phase": s.phase, "mode": s.mode,
                                             "radio_tx": s.radio_tx, "radio_rx": s.radio_rx}
                                   for s in snapshots}})

    def close(self) -> None:
        self.server.stop()


def _sphere(m: Any, position: Sequence[float], q_xyzw: Sequence[float],
            size: Sequence[float], rgba: Sequence[float]) -> Any:
    return m.SpherePrimitive(
        pose=m.Pose(position=m.Vector3(x=position[0], y=position[1], z=position[2]),
                    orientation=m.Quaternion(x=q_xyzw[0], y=q_xyzw[1], z=q_xyzw[2],
                                             w=q_xyzw[3])),
        size=m.Vector3(x=size[0], y=size[1], z=size[2]),
        color=m.Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]))


def _entity(m: Any, stamp: Any, entity_id: str, spheres: list) -> Any:
    return m.SceneEntity(timestamp=stamp, frame_id="world", id=entity_id, spheres=spheres)


def open_publisher(port: int, band_m: tuple[float, float] | None = None,
                   host: str = "127.0.0.1", agents: Sequence[str] = ()) -> FoxglovePublisher:
    """The publisher; ``ValueError`` (one line) when the SDK is missing or the port taken."""
    try:
        import foxglove  # noqa: F401
    except ImportError:
        raise ValueError("--foxglove needs the foxglove-sdk package: pip install "
                         "'giveway[live]'") from None
    try:
        return FoxglovePublisher(port, band_m, host, agents=agents)
    except Exception as exc:  # noqa: BLE001 - the SDK raises its own error types
        raise ValueError(f"--foxglove {port}: cannot start the server ({exc})") from None
