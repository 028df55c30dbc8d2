"""Benchmarks time one thing at a time: pyproject's ``-n auto`` (the test suite's workers)
becomes no workers here, since pytest-benchmark switches itself off under xdist and two
benchmarks side by side would time each other."""

from __future__ import annotations


def pytest_xdist_auto_num_workers(config) -> int:
    return 0
