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


@pytest.fixture(scope="session")
def kinematic_golden_run(tmp_path_factory: pytest.TempPathFactory) -> KinematicGoldenRuns:
    return KinematicGoldenRuns(tmp_path_factory.mktemp("kinematic-golden"))

