"""The ground-station mirror of a ``giveway sim-bridge`` vehicle (``--gcs udpout:HOST:PORT``).

Every frame the vehicle sends to its client (the onboard process, MAVSDK ...) is sent, the
same bytes, to the ground station's UDP port as well, as PX4 SITL's GCS link sends to
QGroundControl's 14550. The bench gives vehicle ``i`` the port ``14550 + i``
(``giveway bench --gcs-base-port``), so QGroundControl sees the stand-on on its default
port and MAVProxy opens either with ``--master udpin:127.0.0.1:PORT``.

The mirror is watch-only: what the ground station sends back is read and counted, never
handed to the vehicle, so a ground station left open cannot command a vehicle the onboard
process flies (nor start PX4's data-link-loss failsafe with its heartbeats).
"""

from __future__ import annotations

import socket

__all__ = ["GcsMirror", "parse_gcs_url"]


def parse_gcs_url(url: str) -> tuple[str, int]:
    """``udpout:HOST:PORT`` or ``udpout://HOST:PORT`` -> (host, port); ValueError else."""
    scheme, sep, rest = url.partition("://")
    if not sep:
        scheme, sep, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme != "udpout" or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"--gcs {url!r}: expected udpout:HOST:PORT with port 1..65535")
    return host, int(port)


class GcsMirror:
    """One UDP socket (ephemeral local port) sending copies of the vehicle's frames to
    ``target``; counters ``sent``, ``send_errors``, ``ignored_in`` (datagrams from the GCS)."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self.sock: socket.socket | None = None
        self.sent = 0
        self.send_errors = 0
        self.ignored_in = 0

    def open(self) -> tuple[str, int]:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1" if self.target[0] in ("127.0.0.1", "localhost") else "0.0.0.0",
                   0))
        sock.setblocking(False)
        self.sock = sock
        return sock.getsockname()

    def send(self, frame: bytes) -> None:
        if self.sock is None:
            return
        try:
            self.sock.sendto(frame, self.target)
            self.sent += 1
        except OSError:
            self.send_errors += 1  # no ground station listening: normal

    def drain(self) -> None:
        """Read and drop what the ground station sent (never blocks)."""
        while self.sock is not None:
            try:
                self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue  # an ICMP "port unreachable" of an earlier send
            self.ignored_in += 1

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
