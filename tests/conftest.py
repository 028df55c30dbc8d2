"""Scheduling of the suite over pytest-xdist workers (pyproject: ``-n auto --dist loadgroup``).

Tests that fly real processes or wait on the wall clock (the MAVLink bench, sim_bridge
vehicles, onboard processes, ``ThreadedGuidance``, radio timing) share one xdist group,
``realtime``: xdist runs a group on one worker, one test at a time, so no two of them
compete for the CPU; only CPU-bound lockstep tests run beside them. A test is real-time if
it is marked ``bench`` or its module uses one of :data:`REALTIME_SOURCE` (so a new bench
or process test lands in the group without an edit here).

The kinematic tests that check one shared golden run (tests/_shared_runs.py) are a group per
scenario, so the run is flown once.
"""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path

import pytest
from _cpu_lock import cpu_held, lock_dir
from _shared_runs import KinematicGoldenRuns, shared_run_group

REALTIME_GROUP = "realtime"
#: What in a test module's source means it depends on wall-clock timing or starts processes.
REALTIME_SOURCE = re.compile(
    r"subprocess\.Popen|start_vehicle|ThreadedGuidance|time\.sleep\(|time\.monotonic\("
    r"|perf_counter\(|socket\.socket\(")


@cache
def _module_is_realtime(path: Path) -> bool:
    return bool(REALTIME_SOURCE.search(path.read_text(encoding="utf-8")))


def is_realtime(item: pytest.Item) -> bool:
    return item.get_closest_marker("bench") is not None or _module_is_realtime(item.path)


# At collection of each item, so the marker is there before any pytest_collection_modifyitems
# (xdist's worker reads the groups in that hook, and hook order there is not ours).
def pytest_itemcollected(item: pytest.Item) -> None:
    if is_realtime(item):
        item.add_marker(pytest.mark.xdist_group(REALTIME_GROUP))
    elif "kinematic_golden_run" in getattr(item, "fixturenames", ()):
        params = item.callspec.params
        if params.get("model") == "kinematic":
            item.add_marker(pytest.mark.xdist_group(shared_run_group(Path(params["scenario"]).stem)))


@pytest.hookimpl(tryfirst=True)
def pytest_sessionstart(session: pytest.Session) -> None:
    """Fill numba's on-disk cache once, in the controlling process, before any test runs.

    On a fresh clone the cache is empty: the first processes to call the compiled kernels
    (controller, filter, flatness map, vehicle physics) compile them for seconds each. Run
    serially, a lockstep test happened to do that first; spread over workers, the first
    bench test's five processes compiled them at once, in pre-flight, and took off late
    (a 6.6-m tracking error at t = 3.5 s and the band lost). A 0.5-s quadrotor flight calls
    every kernel with the types the lockstep uses; the lockstep's quadrotors run the compiled
    closed-loop step (sim_bridge.physics.closed_loop) on arrays, so the objects the bench's
    processes fly (PositionFilter, FlatnessController, Quadrotor on tuples, both command
    types) are flown too: by test_kernels' short closed loop in wind, and by the onboard
    process's own pre-mission warm-up (``warm_up_kernels``: the filter's prediction)."""
    if hasattr(session.config, "workerinput"):
        return  # an xdist worker: the controller has done it
    from test_kernels import _fly

    from onboard.config.scenarios import apply_overrides, load_scenario
    from onboard.config.vehicles import load_vehicle
    from onboard.control.jit import COMPILED
    from onboard.runtime.process import warm_up_kernels
    from sim_bridge.lockstep import run

    if COMPILED:
        run(apply_overrides(load_scenario("acceptance"), {"duration_s": 0.5}), 7,
            vehicle_model="quadrotor")
        _fly()
        warm_up_kernels(load_vehicle("px4_sih_quad"), 0.004)


@pytest.fixture(autouse=True)
def _bench_runs_alone(request: pytest.FixtureRequest) -> object:
    """Under xdist a bench-marked test runs with no other test beside it (tests/_cpu_lock.py);
    serially there is nothing to wait for."""
    worker = getattr(request.config, "workerinput", None)
    if worker is None:
        yield
        return
    with cpu_held(lock_dir(worker["testrunuid"]),
                  request.node.get_closest_marker("bench") is not None):
        yield


@pytest.fixture(scope="session")
def kinematic_golden_run(tmp_path_factory: pytest.TempPathFactory) -> KinematicGoldenRuns:
    return KinematicGoldenRuns(tmp_path_factory.mktemp("kinematic-golden"))

