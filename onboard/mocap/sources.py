"""Pose sources behind one URL (shell): a lab's mocap through ``motioncapture``, or the
bench's emulator.

* ``mocap://SYSTEM/HOST[?key=value&...]``: the ``motioncapture`` library (libmotioncapture,
  Crazyswarm2's): SYSTEM is one of :data:`LIBRARY_SYSTEMS` (``vicon``, ``optitrack``,
  ``qualisys``, ``vrpn``, ...), HOST its server; query keys go to the library's config
  (``mocap://mock/?rigid_bodies=cf1(0,0,0.5,1,0,0,0)`` is the library's own mock system,
  which needs no lab). The library does not give the capture time, so a pose is stamped when
  ``waitForNextFrame`` returns: the logged latency is then the companion's part only and the
  mocap's own (its SDK reports it) must be added (``--source-latency-ms``).
* ``emulated://HOST:PORT``: listen there for the bench emulator's datagrams
  (``onboard.mocap.wire``), which carry their capture time.

A source returns, for one rigid body (``body``: a name for the library, the vehicle's sysid
for the emulator), the poses read since the last call.
"""

from __future__ import annotations

import select
import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from urllib.parse import parse_qsl, urlsplit

from onboard.mocap.forward import Pose
from onboard.mocap.wire import WireError, unpack_frame

__all__ = ["SourceUrl", "parse_source_url", "open_source", "LIBRARY_SYSTEMS",
           "LibrarySource", "EmulatedSource"]

#: libmotioncapture's system names (motioncapture 1.1).
LIBRARY_SYSTEMS = ("vicon", "optitrack", "optitrack_closed_source", "qualisys", "vrpn",
                   "nokov", "fzmotion", "motionanalysis", "mock")


@dataclass(frozen=True, slots=True)
class SourceUrl:
    kind: str  # "library" or "emulated"
    system: str = ""
    host: str = ""
    port: int = 0
    options: tuple[tuple[str, str], ...] = field(default=())


def parse_source_url(url: str) -> SourceUrl:
    """Parse a pose source URL; ValueError says what is wrong with it."""
    parts = urlsplit(url)
    if parts.scheme == "mocap":
        system = parts.netloc.lower()
        if system not in LIBRARY_SYSTEMS:
            raise ValueError(f"pose source {url!r}: system {system!r} is not one of "
                             f"{', '.join(LIBRARY_SYSTEMS)}")
        host = parts.path.strip("/")
        if not host and system != "mock":
            raise ValueError(f"pose source {url!r}: expected mocap://{system}/HOST")
        return SourceUrl("library", system, host, 0, tuple(parse_qsl(parts.query)))
    if parts.scheme == "emulated":
        try:
            port = parts.port
        except ValueError:
            port = None
        if not port:
            raise ValueError(f"pose source {url!r}: expected emulated://HOST:PORT")
        return SourceUrl("emulated", "", parts.hostname or "127.0.0.1", port)
    raise ValueError(f"pose source {url!r}: expected mocap://SYSTEM/HOST or "
                     f"emulated://HOST:PORT")


class LibrarySource:
    """A lab mocap through the ``motioncapture`` package (the ``[mocap]`` extra)."""

    def __init__(self, url: SourceUrl, body: str, clock: Callable[[], float]) -> None:
        try:
            import motioncapture
        except ImportError:
            raise ValueError("mocap:// sources need the motioncapture package: "
                             "pip install -e '.[mocap]'") from None
        cfg = {"hostname": url.host, **dict(url.options)}
        try:
            self._mc = motioncapture.connect(url.system, cfg)
        except RuntimeError as exc:
            raise ValueError(f"mocap://{url.system}/{url.host}: {exc}") from None
        self.body = body
        self.clock = clock
        self.frames = 0
        self.missing = 0  # frames without our rigid body ("no updated pose")

    def read(self, timeout_s: float) -> list[Pose]:
        # The library blocks until the next frame; the mocap's rate paces the loop.
        self._mc.waitForNextFrame()
        t = self.clock()
        self.frames += 1
        rb = self._mc.rigidBodies.get(self.body)
        if rb is None:
            self.missing += 1
            return []
        r = rb.rotation
        p = tuple(float(x) for x in rb.position)
        return [Pose(t, t, p, (float(r.w), float(r.x), float(r.y), float(r.z)), self.frames)]

    def close(self) -> None:
        self._mc = None


class EmulatedSource:
    """The bench emulator's datagrams on a UDP port."""

    def __init__(self, url: SourceUrl, body: str, clock: Callable[[], float]) -> None:
        try:
            self.body_id = int(body)
        except ValueError:
            raise ValueError(f"an emulated source's body is the vehicle's sysid, got "
                             f"{body!r}") from None
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((url.host, url.port))
        except OSError as exc:
            self.sock.close()
            raise ValueError(f"emulated://{url.host}:{url.port}: {exc.strerror}") from None
        self.sock.setblocking(False)
        self.clock = clock
        self.bad = 0
        self.frames = 0

    def read(self, timeout_s: float) -> list[Pose]:
        ready, _, _ = select.select([self.sock], [], [], timeout_s)
        out: list[Pose] = []
        if not ready:
            return out
        for _ in range(256):
            try:
                data = self.sock.recv(4096)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue
            t_rx = self.clock()
            try:
                m = unpack_frame(data)
            except WireError:
                self.bad += 1
                continue
            if m.body_id != self.body_id:
                continue
            self.frames += 1
            out.append(Pose(m.t_capture_unix_s, t_rx, m.p_mocap_m, m.q_mocap_wxyz, m.frame))
        return out

    def close(self) -> None:
        self.sock.close()


def open_source(url: str, body: str, clock: Callable[[], float]
                ) -> LibrarySource | EmulatedSource:
    """Open the source of ``url`` for rigid body ``body``; ValueError names the problem."""
    spec = parse_source_url(url)
    if spec.kind == "library":
        return LibrarySource(spec, body, clock)
    return EmulatedSource(spec, body, clock)
