"""Start ``giveway sim-bridge`` vehicles as real subprocesses (tests, bench scripts).

:func:`start_vehicle` is a context manager around one vehicle process: it waits until the
vehicle reports its socket open and always stops it (SIGINT, then SIGKILL) when the block
exits, however it exits. Kept apart from ``sim_bridge/vehicle.py`` so a launcher does not
import the vehicle itself.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from onboard.config.vehicles import DEFAULT_VEHICLE

__all__ = ["READY_PREFIX", "VehicleProcess", "default_url", "start_vehicle"]

READY_PREFIX = "sim-bridge ready"  # first stdout line of a vehicle whose socket is open


def default_url(sysid: int) -> str:
    """PX4 SITL's offboard-API port for vehicle ``sysid``: ``udpout:127.0.0.1:(14539+sysid)``."""
    return f"udpout:127.0.0.1:{14539 + sysid}"


@dataclass
class VehicleProcess:
    """A running ``giveway sim-bridge`` subprocess (see :func:`start_vehicle`).

    Attributes
    ----------
    proc : subprocess.Popen
    sysid : int
    local_addr : (host, port)
        The vehicle's own UDP address (talk to it there, e.g. in udpin mode).
    ready_line : str
    stderr_path : Path
    """

    proc: subprocess.Popen
    sysid: int
    local_addr: tuple[str, int]
    ready_line: str
    stderr_path: Path

    def stop(self, timeout_s: float = 10.0) -> tuple[int, str]:
        """SIGINT, wait; SIGKILL if it does not exit. Returns (exit code, last stdout line)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)
        tail = self.proc.stdout.read() if self.proc.stdout else ""
        lines = [ln for ln in tail.splitlines() if ln.strip()]
        return self.proc.returncode, lines[-1] if lines else ""

    def stderr_text(self) -> str:
        return self.stderr_path.read_text(errors="replace")


@contextlib.contextmanager
def start_vehicle(
    sysid: int,
    port: int | None = None,
    *,
    url: str | None = None,
    vehicle: str = DEFAULT_VEHICLE,
    extra_args: Sequence[str] = (),
    ready_timeout_s: float = 20.0,
    via_cli: bool = False,
) -> Iterator[VehicleProcess]:
    """Run ``giveway sim-bridge`` as a real subprocess for the duration of a ``with`` block.

    Parameters
    ----------
    sysid : int
    port : int or None
        Client port the vehicle sends to (``udpout:127.0.0.1:PORT``); ignored with ``url``.
        ``None`` and no ``url``: PX4 SITL's default ``14539 + sysid``.
    url : str or None
        Full ``--mavlink`` URL.
    vehicle : str
        ``--vehicle`` value.
    extra_args : sequence of str
        More command-line arguments (``--speed``, ``--signing-key`` ...).
    ready_timeout_s : float
        How long to wait for the vehicle to report its socket open.
    via_cli : bool
        Start through the ``giveway`` dispatcher (``python -m offboard.cli sim-bridge``)
        instead of ``python -m sim_bridge.vehicle``. Both run
        :func:`sim_bridge.vehicle.add_cli` and :func:`sim_bridge.vehicle.run`; the direct form
        does not import every other subcommand's module, so a bench vehicle starts faster and
        does not depend on unrelated code.

    Yields
    ------
    VehicleProcess
        Stopped (SIGINT, then SIGKILL) when the block exits, however it exits.
    """
    if url is None:
        url = f"udpout:127.0.0.1:{port}" if port is not None else default_url(sysid)
    entry = ["offboard.cli", "sim-bridge"] if via_cli else ["sim_bridge.vehicle"]
    cmd = [sys.executable, "-m", *entry, "--sysid", str(sysid), "--mavlink", url,
           "--vehicle", vehicle, *extra_args]
    fd, err_name = tempfile.mkstemp(prefix=f"sim_bridge_{sysid}_", suffix=".stderr")
    err = os.fdopen(fd, "w")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    err.close()
    handle = None
    try:
        deadline = time.monotonic() + ready_timeout_s
        line = ""
        while time.monotonic() < deadline:
            r, _, _ = select.select([proc.stdout], [], [], 0.1)
            if r:
                line = proc.stdout.readline()
                if line.startswith(READY_PREFIX) or not line:
                    break
            if proc.poll() is not None:
                break
        if not line.startswith(READY_PREFIX):
            proc.kill()
            proc.wait()
            raise RuntimeError(
                f"sim-bridge sysid {sysid} did not start: {Path(err_name).read_text()[-2000:]}"
            )
        local = line.split("local=", 1)[1].split()[0]
        host, _, lport = local.rpartition(":")
        handle = VehicleProcess(proc, sysid, (host, int(lport)), line.strip(), Path(err_name))
        yield handle
    finally:
        if handle is not None:
            handle.stop()
        elif proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stdout:
            proc.stdout.close()
        with contextlib.suppress(OSError):
            os.unlink(err_name)
