"""The live view of one onboard process: the progress line, the live datagrams, Foxglove.

:class:`LiveView` sees every record the loop writes to the run folder (the loop hands them
over after writing them, so the log never waits for the view) and, once per
``progress_period_s`` of run time, prints one progress line::

    give_way  t=  12.0 s  offboard OFFBOARD armed  peer 7.31 m  radio tx 41 rx 38  events 3

``peer`` is the distance to the centre of the nearest ``P_S`` ellipsoid (the give-way's
prediction of the stand-on); an agent without a prediction prints ``peer -``.  On a TTY
the line is rewritten in place (``\\r``), otherwise one line per period, so a journal or a
pipe gets plain lines.

Every ``datagram_period_s`` it also sends a *live datagram* (JSON, one UDP datagram, docs/
bench.md "Live view") to ``live_to``: the bench collects both agents' datagrams for its
own progress line and its Foxglove stream.  With ``foxglove`` (a
:class:`onboard.runtime.live_foxglove.FoxglovePublisher`) the same snapshot is published.

Nothing here may stop the flight: a send that fails is counted, never raised.
"""

from __future__ import annotations

import json
import math
import socket
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["LIVE_VERSION", "LiveSnapshot", "LiveView", "format_progress", "pack_live",
           "unpack_live"]

#: Version of the live datagram (docs/bench.md, "Live view"): a reader refuses another.
LIVE_VERSION = 1
_MAX_DATAGRAM_BYTES = 1472
_MAX_ELLIPSOIDS = 4   # a datagram must fit one MTU; the nearest sets matter most
_MAX_EVENTS = 8       # events per datagram; more in one period are counted, not listed


@dataclass(slots=True)
class LiveSnapshot:
    """What one agent shows live: run time ``t`` [s], true position ``p_enu_m`` (the
    autopilot's estimate on a real vehicle), supervisor phase and autopilot mode, radio
    counts, the ``P_S`` ellipsoids (``{center, shape}``, docs/run-folder.md /prediction)
    and the events since the last datagram."""

    agent: str
    t: float = math.nan
    p_enu_m: list[float] | None = None
    phase: str = "-"
    mode: str | None = None
    armed: bool | None = None
    radio_tx: int = 0
    radio_rx: int = 0
    events_total: int = 0
    ellipsoids: list[dict] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)

    def peer_distance_m(self) -> float | None:
        """Distance from ``p_enu_m`` to the nearest ellipsoid centre, or None."""
        if self.p_enu_m is None or not self.ellipsoids:
            return None
        p = np.asarray(self.p_enu_m, dtype=float)
        return float(min(np.linalg.norm(np.asarray(e["center"], dtype=float) - p)
                         for e in self.ellipsoids))


def format_progress(s: LiveSnapshot) -> str:
    """The progress line of one agent (the module docstring shows one)."""
    peer = s.peer_distance_m()
    armed = "" if s.armed is None else (" armed" if s.armed else " disarmed")
    return (f"{s.agent:<8}  t={s.t:6.1f} s  {s.phase} {s.mode or '-'}{armed}  "
            f"peer {'-' if peer is None else f'{peer:.2f} m'}  "
            f"radio tx {s.radio_tx} rx {s.radio_rx}  events {s.events_total}")


def pack_live(s: LiveSnapshot) -> bytes:
    """The live datagram of ``s``; ellipsoids and events are cut to fit one MTU."""
    body = {"v": LIVE_VERSION, "agent": s.agent, "t": s.t, "p": s.p_enu_m, "phase": s.phase,
            "mode": s.mode, "armed": s.armed, "tx": s.radio_tx, "rx": s.radio_rx,
            "events_total": s.events_total, "ellipsoids": s.ellipsoids[:_MAX_ELLIPSOIDS],
            "events": s.events[-_MAX_EVENTS:]}
    data = json.dumps(body, separators=(",", ":"), allow_nan=False, default=_plain).encode()
    while len(data) > _MAX_DATAGRAM_BYTES and (body["ellipsoids"] or body["events"]):
        # One ellipsoid is what the view needs most; then the events (events_total
        # still counts those left out); the last ellipsoid goes last.
        cut = ("ellipsoids" if len(body["ellipsoids"]) > 1 else
               "events" if body["events"] else "ellipsoids")
        body[cut].pop()
        data = json.dumps(body, separators=(",", ":"), allow_nan=False,
                          default=_plain).encode()
    return data


def unpack_live(data: bytes) -> LiveSnapshot:
    """A live datagram back; ``ValueError`` naming what is wrong."""
    try:
        body = json.loads(data)
    except (ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"live datagram: not JSON ({exc})") from None
    if not isinstance(body, dict) or body.get("v") != LIVE_VERSION:
        raise ValueError(f"live datagram: version must be {LIVE_VERSION}")
    if not isinstance(body.get("agent"), str):
        raise ValueError("live datagram: field 'agent' must be a string")
    p = body.get("p")
    if p is not None and not (isinstance(p, list) and len(p) == 3):
        raise ValueError("live datagram: field 'p' must be [3] or null")
    try:
        return LiveSnapshot(
            agent=body["agent"], t=float(body.get("t") or math.nan),
            p_enu_m=None if p is None else [float(x) for x in p],
            phase=str(body.get("phase", "-")), mode=body.get("mode"), armed=body.get("armed"),
            radio_tx=int(body.get("tx", 0)), radio_rx=int(body.get("rx", 0)),
            events_total=int(body.get("events_total", 0)),
            ellipsoids=list(body.get("ellipsoids") or []),
            events=list(body.get("events") or []))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"live datagram: {exc}") from None


def _plain(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return str(x)


def _finite_or_none(x: Any) -> Any:
    """JSON of a record's details without NaN (the datagram is strict JSON)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite_or_none(v) for v in x]
    if isinstance(x, np.ndarray):
        return _finite_or_none(x.tolist())
    if isinstance(x, np.generic):
        return _finite_or_none(x.item())
    return x


class LiveView:
    """Progress line, live datagrams and Foxglove for one onboard process.

    Parameters
    ----------
    agent : str
    quiet : bool
        No progress line (``--quiet``); datagrams and Foxglove still flow.
    live_to : (host, port) or None
        Where the live datagrams go (the bench's collector).
    foxglove : object or None
        Has ``publish(snapshots, t)``: :class:`onboard.runtime.live_foxglove.FoxglovePublisher`.
    out : text stream
        Where the progress line goes (stderr: stdout stays for results).
    """

    def __init__(self, agent: str, *, quiet: bool = False,
                 live_to: tuple[str, int] | None = None, foxglove: Any = None,
                 out: Any = None, progress_period_s: float = 1.0,
                 datagram_period_s: float = 0.1) -> None:
        self.snapshot = LiveSnapshot(agent)
        self.quiet = quiet
        self.out = out if out is not None else sys.stderr
        self.tty = bool(getattr(self.out, "isatty", lambda: False)())
        self.foxglove = foxglove
        self.live_to = live_to
        self._sock: socket.socket | None = None
        if live_to is not None:
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._sock.setblocking(False)
        self.progress_period_s = progress_period_s
        self.datagram_period_s = datagram_period_s
        self._next_progress = -math.inf
        self._next_datagram = -math.inf
        self.send_errors = 0
        self.lines = 0
        self._p: Any = None
        self._prediction: Any = None

    def record(self, topic: str, t: float, fields: dict) -> None:
        """One record the loop wrote (``LogRecord`` topic, time, fields)."""
        s = self.snapshot
        # Kept as given and converted when a datagram is due (10 Hz, not every step).
        if topic == "/state":
            self._p = fields["p"]
        elif topic == "/prediction":
            self._prediction = fields["prediction"]
        elif topic == "/mode":
            s.phase = str(fields.get("phase", s.phase))
            s.mode, s.armed = fields.get("mode", s.mode), fields.get("armed", s.armed)
        elif topic == "/events":
            s.events_total += 1
            s.events.append({"t": float(t), "type": str(fields.get("type")),
                             "details": _finite_or_none(fields.get("details") or {})})

    def tick(self, t: float, phase: str, radio_tx: int = 0, radio_rx: int = 0,
             printer: Callable[[str], None] | None = None) -> None:
        """End of one loop step at run time ``t`` [s]: print, send, publish when due."""
        s = self.snapshot
        s.t, s.phase, s.radio_tx, s.radio_rx = t, phase, radio_tx, radio_rx
        due_line = not self.quiet and t >= self._next_progress
        if t >= self._next_datagram or due_line:
            if self._p is not None:
                s.p_enu_m = [float(x) for x in np.asarray(self._p, dtype=float)]
            if self._prediction is not None:
                s.ellipsoids = _finite_or_none(self._prediction.to_log())
        if t >= self._next_datagram:
            self._next_datagram = t + self.datagram_period_s
            self._send()
            if self.foxglove is not None:
                self._publish(t)
            s.events = []
        if due_line:
            self._next_progress = t + self.progress_period_s
            (printer or self._print)(format_progress(s))

    def _print(self, line: str) -> None:
        self.lines += 1
        try:
            if self.tty:
                self.out.write("\r\x1b[K" + line)
            else:
                self.out.write(line + "\n")
            self.out.flush()
        except (OSError, ValueError):
            self.send_errors += 1

    def _send(self) -> None:
        if self._sock is None:
            return
        try:
            self._sock.sendto(pack_live(self.snapshot), self.live_to)
        except (OSError, ValueError):
            self.send_errors += 1  # nobody listening, or a value JSON refuses: not a fault

    def _publish(self, t: float) -> None:
        try:
            self.foxglove.publish([self.snapshot], t)
        except Exception:  # noqa: BLE001 - a viewer must never stop the flight loop
            self.send_errors += 1

    def close(self) -> None:
        if self.tty and self.lines and not self.quiet:
            self._print_newline()
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        if self.foxglove is not None:
            self.foxglove.close()
            self.foxglove = None

    def _print_newline(self) -> None:
        try:
            self.out.write("\n")
            self.out.flush()
        except (OSError, ValueError):
            pass
