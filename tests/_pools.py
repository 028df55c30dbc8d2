"""The tests' process pool for many lockstep runs in parallel (two workers: two cores).

``concurrent.futures`` with a forkserver, as ``offboard.campaign`` does: a worker that dies
raises ``BrokenProcessPool`` instead of hanging the suite (``multiprocessing.Pool`` keeps
replacing it and waits for ever), and workers fork from a clean server process rather than
from a parent that may hold threads (Ray's) and their locks.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor


def worker_pool(workers: int = 2) -> ProcessPoolExecutor:
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["sim_bridge.lockstep"])
    return ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
