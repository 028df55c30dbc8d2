"""The bench's side of the live view: collect both agents' live datagrams, print the bench's
progress line, and feed the Foxglove stream (``giveway bench --foxglove``).

The onboard processes send their :mod:`onboard.runtime.live` datagrams to the collector's
UDP port (ephemeral, on 127.0.0.1; the bench passes it as ``giveway onboard --live-to``).
Its progress line, once a second of mission time (``t < 0`` is pre-flight)::

    bench  t=  12.0 s  separation 7.31 m (band 1.5..13)  stand_on offboard OFFBOARD  \
        give_way offboard OFFBOARD  radio tx 41/39 rx 38/40  events 0/3

(one line; cut here to fit the page).
The separation is between the two agents' logged positions (``/state`` ``p``: the
vehicles' true positions on the bench); a value outside the band is flagged ``OUTSIDE``.
"""

from __future__ import annotations

import math
import socket
import sys
from typing import Any

from onboard.runtime.live import LiveSnapshot, unpack_live

__all__ = ["LiveCollector", "bench_progress"]

_ROLES = ("stand_on", "give_way")


def bench_progress(t: float, snaps: dict[str, LiveSnapshot],
                   band_m: tuple[float, float]) -> str:
    """The bench's progress line from the agents' last snapshots."""
    from onboard.runtime.live_foxglove import separation_m

    lo, hi = band_m
    sep = separation_m([snaps[r] for r in _ROLES if r in snaps])
    flag = "" if sep is None or lo <= sep <= hi else " OUTSIDE"
    sep_text = "-" if sep is None else f"{sep:.2f} m{flag}"
    modes = "  ".join(f"{r} {snaps[r].phase} {snaps[r].mode or '-'}" if r in snaps
                      else f"{r} silent" for r in _ROLES)

    def pair(attr: str) -> str:
        return "/".join(str(getattr(snaps[r], attr)) if r in snaps else "-" for r in _ROLES)

    return (f"bench  t={t:6.1f} s  separation {sep_text} (band {lo:g}..{hi:g})  {modes}  "
            f"radio tx {pair('radio_tx')} rx {pair('radio_rx')}  events {pair('events_total')}")


class LiveCollector:
    """UDP collector of live datagrams; :meth:`poll` is called by the bench's supervisor.

    ``foxglove``: a :class:`onboard.runtime.live_foxglove.FoxglovePublisher` or None;
    ``quiet``: no progress line. Bad datagrams are counted in :attr:`rejected`.
    """

    def __init__(self, band_m: tuple[float, float], *, quiet: bool = False,
                 foxglove: Any = None, out: Any = None, period_s: float = 1.0) -> None:
        self.band_m = band_m
        self.quiet = quiet
        self.foxglove = foxglove
        self.out = out if out is not None else sys.stderr
        self.tty = bool(getattr(self.out, "isatty", lambda: False)())
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.address: tuple[str, int] = self.sock.getsockname()
        self.snapshots: dict[str, LiveSnapshot] = {}
        self.received = 0
        self.rejected = 0
        self.lines = 0
        self.period_s = period_s
        self._next_line = -math.inf

    def poll(self, t: float) -> None:
        """Read what came, publish it, print the line when due (``t``: mission time [s])."""
        fresh: list[LiveSnapshot] = []
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue
            try:
                snap = unpack_live(data)
            except ValueError:
                self.rejected += 1
                continue
            self.received += 1
            self.snapshots[snap.agent] = snap
            fresh.append(snap)
        if self.foxglove is not None and fresh:
            latest = list(self.snapshots.values())
            for s in latest:
                # Every event once: each datagram carries its own period's events, so the
                # agent's latest snapshot gets those of all its datagrams of this poll (an
                # agent that sent none this time gets none again).
                s.events = [e for f in fresh if f.agent == s.agent for e in f.events]
            self.foxglove.publish(latest, t)
        if not self.quiet and t >= self._next_line:
            self._next_line = math.floor(t) + self.period_s
            self._print(bench_progress(t, self.snapshots, self.band_m))

    def _print(self, line: str) -> None:
        self.lines += 1
        try:
            self.out.write(("\r\x1b[K" + line) if self.tty else line + "\n")
            self.out.flush()
        except (OSError, ValueError):
            pass

    def close(self) -> None:
        if self.tty and self.lines:
            self._print_end()
        self.sock.close()
        if self.foxglove is not None:
            self.foxglove.close()
            self.foxglove = None

    def _print_end(self) -> None:
        try:
            self.out.write("\n")
            self.out.flush()
        except (OSError, ValueError):
            pass
