"""The bench tests run alone under pytest-xdist (tests/conftest.py).

The real-time group keeps the bench tests off each other, but beside them another worker
ran lockstep goldens, and a bench sharing the two cores with one (CI of b5d8c8e, its third
test: acceptance on the bench, tracking 0.57 m against 0.2) is not the bench its figures were
measured on. So every test takes the CPU lock, shared, and a bench-marked test takes it
alone: flock on two files in the run's own folder, the classic writer-preference pair (a
waiting bench holds the turnstile, so no new test starts before it runs).
"""

from __future__ import annotations

import fcntl
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def lock_dir(testrunuid: str) -> Path:
    d = Path(tempfile.gettempdir()) / f"giveway-xdist-{testrunuid}"
    d.mkdir(exist_ok=True)
    return d


@contextmanager
def cpu_held(folder: Path, alone: bool) -> Iterator[None]:
    """Hold the run's CPU lock while the body runs: alone, or shared with other tests."""
    with open(folder / "turnstile", "a+") as gate, open(folder / "cpu", "a+") as cpu:
        fcntl.flock(gate, fcntl.LOCK_EX)
        try:
            fcntl.flock(cpu, fcntl.LOCK_EX if alone else fcntl.LOCK_SH)
        finally:
            if not alone:
                fcntl.flock(gate, fcntl.LOCK_UN)
        try:
            yield
        finally:
            fcntl.flock(cpu, fcntl.LOCK_UN)
            if alone:
                fcntl.flock(gate, fcntl.LOCK_UN)
