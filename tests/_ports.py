"""Loopback ports for tests that start vehicles, benches and clients side by side.

Asking the kernel for a free port (bind to port 0, read it, close) and binding it again
later loses a race: between the two, any socket that sends without binding first (every
vehicle, emulator and onboard process has several) is given an ephemeral port by the
kernel, and it may be that one (CI of 29f873a: ``udpin:127.0.0.1:45678`` taken in the
fixture of ``test_offboard_loss_switches_mode_and_says_so``). A fixed base scanned from the
same first port by every xdist worker loses a second race, between workers.

So ports come from below the kernel's ephemeral range, which it never hands out on its
own, and each xdist worker scans a slice of its own; within a worker a cursor moves on, so
a port a just-stopped process may still hold is not offered again soon.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

FIRST_PORT = 10000
#: Ports a bench run needs above its base: MAVLink base + 0..1, radio base (= base + 2)
#: + 0..4, motion capture radio base + 5..8 (``offboard.bench_mocap.mocap_ports``).
BENCH_BLOCK = 16
_SLICES = 8  # xdist workers beyond 8 share slices (mod 8); a bind check still applies


def _ephemeral_first(default: int = 32768) -> int:
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return default


def _worker_slice() -> range:
    """xdist worker gwN scans slice N mod 8; a pytest without xdist (``-n 0``, or a second
    suite beside CI) scans a ninth slice of its own."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    index = int(worker[2:]) % _SLICES if worker[2:].isdigit() else _SLICES
    span = (_ephemeral_first() - FIRST_PORT) // (_SLICES + 1)
    start = FIRST_PORT + index * span
    return range(start, start + span)


_SLICE = _worker_slice()
# Two processes in one slice (two suites side by side) start apart, by their pids.
_cursor = _SLICE.start + (os.getpid() * BENCH_BLOCK) % (len(_SLICE) - BENCH_BLOCK)


def _bindable(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_block(n: int, tcp: bool = False) -> int:
    """The first port P of ``n`` consecutive loopback ports free now (UDP, or TCP with
    ``tcp``), from this worker's slice; the next call starts after them."""
    global _cursor
    kind = socket.SOCK_STREAM if tcp else socket.SOCK_DGRAM
    for _ in range(len(_SLICE) // n):
        if _cursor + n > _SLICE.stop:
            _cursor = _SLICE.start
        base, _cursor = _cursor, _cursor + n
        if all(_bindable(p, kind) for p in range(base, base + n)):
            return base
    raise RuntimeError(f"no {n} free consecutive ports in {_SLICE}")


def free_port() -> int:
    """One free UDP port."""
    return free_block(1)


def free_tcp_port() -> int:
    return free_block(1, tcp=True)


def free_bench_base() -> int:
    """A MAVLink base port ``b`` for ``BenchPorts.from_bases(b, b + 2)``, with the
    motion-capture ports above it free too."""
    return free_block(BENCH_BLOCK)
