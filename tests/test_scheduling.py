"""The suite's xdist scheduling (tests/conftest.py): the real-time tests share one group, and
the installed xdist keeps a group on one worker (pytest-xdist 3.8 under pytest 9.2 did not:
it renamed a node id attribute pytest no longer reads, and every test was its own group)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REALTIME_GROUP, _module_is_realtime

TESTS = Path(__file__).resolve().parent


@pytest.mark.parametrize("name", ["test_bench.py", "test_runtime.py", "test_compute_delay.py",
                                  "test_vehicle_mavlink.py", "test_radio_emulator.py"])
def test_modules_with_processes_sockets_or_sleeps_are_realtime(name):
    assert _module_is_realtime(TESTS / name)


@pytest.mark.parametrize("name", ["test_golden_summaries.py", "test_user_paths.py",
                                  "test_campaign.py", "test_airspace.py"])
def test_lockstep_modules_are_not_realtime(name):
    assert not _module_is_realtime(TESTS / name)


_PROBE = """
def pytest_collection_finish(session):
    for i in session.items:
        groups = [m.args[0] for m in i.iter_markers("xdist_group")]
        print("ITEM", i.nodeid, bool(i.get_closest_marker("bench")), ",".join(groups))
"""


def test_bench_tests_and_only_they_carry_the_realtime_group_in_test_acceptance(tmp_path):
    """test_acceptance.py starts no process itself: its bench case is in the group by its
    marker, its lockstep case stays out (it may run beside the bench)."""
    (tmp_path / "group_probe.py").write_text(_PROBE)
    res = subprocess.run([sys.executable, "-m", "pytest", "--co", "-q", "-n", "0", "-p",
                          "group_probe", "tests/test_acceptance.py"], cwd=TESTS.parent,
                         env={**os.environ, "PYTHONPATH": str(tmp_path)},
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    items = [line.split() for line in res.stdout.splitlines() if line.startswith("ITEM ")]
    groups = {nodeid.split("::")[-1]: (bench, (rest or [""])[0])
              for _, nodeid, bench, *rest in items}
    assert groups["test_acceptance_mission_passes[bench]"] == ("True", REALTIME_GROUP)
    assert groups["test_acceptance_mission_passes[lockstep]"] == ("False", "")


def test_xdist_runs_a_group_on_one_worker(tmp_path):
    (tmp_path / "test_g.py").write_text(
        "import os, pytest\n"
        "@pytest.mark.xdist_group('g')\n"
        "@pytest.mark.parametrize('i', range(6))\n"
        "def test_g(i):\n"
        "    open(f'w{i}', 'w').write(os.environ['PYTEST_XDIST_WORKER'])\n")
    (tmp_path / "pytest.ini").write_text("[pytest]\n")  # not the repo's addopts
    res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-n", "2", "--dist", "loadgroup",
                          "-p", "no:cacheprovider", "test_g.py"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    workers = {(tmp_path / f"w{i}").read_text() for i in range(6)}
    assert len(workers) == 1, workers


def test_a_bench_test_runs_with_no_other_test_beside_it(tmp_path):
    """Two workers, one bench-marked test and seven others that each take 0.6 s: the
    bench's interval overlaps none of theirs (tests/_cpu_lock.py), while the others do
    overlap each other (the lock is shared among them)."""
    (tmp_path / "conftest.py").write_text(
        f"import sys; sys.path.insert(0, {str(TESTS)!r})\n"
        "import pytest\n"
        "from _cpu_lock import cpu_held, lock_dir\n"
        "def pytest_configure(config):\n"
        "    config.addinivalue_line('markers', 'bench: alone')\n"
        "@pytest.fixture(autouse=True)\n"
        "def _alone(request):\n"
        "    w = request.config.workerinput\n"
        "    with cpu_held(lock_dir(w['testrunuid']),\n"
        "                  request.node.get_closest_marker('bench') is not None):\n"
        "        yield\n")
    (tmp_path / "test_t.py").write_text(
        "import time, pytest\n"
        "def _span(name):\n"
        "    t0 = time.time(); time.sleep(0.6); open(name, 'w').write(f'{t0} {time.time()}')\n"
        "@pytest.mark.parametrize('i', range(7))\n"
        "def test_other(i):\n"
        "    _span(f'o{i}')\n"
        "@pytest.mark.bench\n"
        "@pytest.mark.parametrize('i', [0])\n"  # after two others in each worker's queue
        "def test_bench(i):\n"
        "    _span('b')\n")
    (tmp_path / "pytest.ini").write_text("[pytest]\n")  # not the repo's addopts
    res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-n", "2", "-p",
                          "no:cacheprovider", "test_t.py"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr

    def span(name):
        return tuple(map(float, (tmp_path / name).read_text().split()))

    b0, b1 = span("b")
    others = [span(f"o{i}") for i in range(7)]
    assert all(t1 <= b0 or t0 >= b1 for t0, t1 in others), (b0, b1, others)
    assert any(max(a[0], c[0]) < min(a[1], c[1])
               for i, a in enumerate(others) for c in others[i + 1:]), others
