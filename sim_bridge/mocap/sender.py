"""The shell of the emulated mocap: one UDP socket sending ``emulator`` frames on time.

Owned by the vehicle process (``giveway sim-bridge --mocap-to HOST:PORT``), which has the
truth; the frames go to the companion's pose forwarder (``giveway mocap-forward --source
emulated://HOST:PORT``), as a lab's mocap streams to the companion over Wi-Fi or Ethernet.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from onboard.mocap.wire import pack_frame
from sim_bridge.mocap.emulator import EmulatorState, MocapEmulatorConfig, capture, due

__all__ = ["MocapSender"]


class MocapSender:
    """Captures from the vehicle state at each control period and sends what is due.

    A frame is stamped when it leaves: ``now - (vehicle time elapsed since its capture)``
    on ``clock`` (UNIX s), so the forwarder measures the emulated latency plus the real
    ones after it, and not how far a loaded machine let the vehicle fall behind real time.
    """

    def __init__(self, cfg: MocapEmulatorConfig, to: tuple[str, int], sysid: int,
                 seed: int, clock: Callable[[], float] = time.time) -> None:
        self.cfg = cfg
        self.to = to
        self.sysid = int(sysid)
        self.clock = clock
        self.rng = np.random.default_rng([int(seed), self.sysid, 0x6D6F636170])
        self.state = EmulatorState()
        self.sock: socket.socket | None = None
        self.sent = 0
        self.send_errors = 0

    def open(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def step(self, t: float, p_world_enu_m, q_enu_flu_wxyz) -> None:
        """Capture at vehicle time ``t`` (if due) and send every frame whose time has come."""
        if self.sock is None:
            return
        self.state = capture(self.state, self.cfg, t, self.sysid, p_world_enu_m,
                             q_enu_flu_wxyz, self.rng)
        self.state, frames = due(self.state, t)
        now = self.clock()
        for f in frames:
            stamped = replace(f, t_capture_unix_s=now - (t - f.t_capture_unix_s))
            try:
                self.sock.sendto(pack_frame(stamped), self.to)
                self.sent += 1
            except OSError:
                self.send_errors += 1  # no forwarder listening yet

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
