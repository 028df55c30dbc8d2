"""The acceptance mission on every shell that can run here, with one pass criterion.

``scenarios/acceptance.toml`` flown by the lockstep simulator (full quadrotor physics) and by
the MAVLink bench (two sim_bridge vehicles, two onboard processes, the radio emulator, real
UDP on loopback), each judged by :func:`offboard.acceptance.check_run` from its run folder.
(That the mission is non-trivial -- the desired paths alone break s_min -- is shown in
tests/test_acceptance_lockstep.py.)
On a real aircraft pair the same function judges the gathered run folder
(``giveway accept RUN_DIR``, docs/deploy.md).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from offboard.acceptance import check_run

REPO = Path(__file__).resolve().parent.parent
PREFLIGHT_S = 15.0  # as tests/test_bench.py: process start on a loaded CI machine + take-off


def _lockstep(run_dir: Path) -> None:
    from sim_bridge.lockstep import run

    run("acceptance", out_dir=run_dir, vehicle_model="quadrotor")


def _bench(run_dir: Path) -> None:
    from _ports import free_bench_base

    base = free_bench_base()
    res = subprocess.run(
        [sys.executable, "-m", "offboard.cli", "bench", "acceptance", "--out", str(run_dir),
         "--preflight", str(PREFLIGHT_S), "--no-plots",
         "--mavlink-base-port", str(base), "--radio-base-port", str(base + 2)],
        capture_output=True, text=True, cwd=REPO, timeout=240)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]


@pytest.mark.slow
@pytest.mark.parametrize("shell", [
    pytest.param(_lockstep, id="lockstep"),
    pytest.param(_bench, id="bench", marks=pytest.mark.bench),
])
def test_acceptance_mission_passes(shell, tmp_path):
    run_dir = tmp_path / "run"
    shell(run_dir)
    report = check_run(run_dir)
    assert report.passed, report.table()
    # The command line gives the same verdict (exit code 0 on a pass).
    res = subprocess.run([sys.executable, "-m", "offboard.cli", "accept", str(run_dir)],
                         capture_output=True, text=True, cwd=REPO, timeout=120)
    assert res.returncode == 0 and "verdict: PASS" in res.stdout, res.stdout + res.stderr


def test_a_failing_run_fails_the_criterion(tmp_path):
    # The criterion can fail: the periodic baseline flies the same mission safely but asks
    # at 10 Hz, so few_messages must say NO (and the CLI exit 1).
    from sim_bridge.lockstep import run

    run("acceptance", out_dir=tmp_path / "run", vehicle_model="kinematic",
        baseline="periodic")
    report = check_run(tmp_path / "run")
    verdict = {c.name: c.ok for c in report.criteria}
    assert not report.passed and verdict["few_messages"] is False, report.table()
    res = subprocess.run([sys.executable, "-m", "offboard.cli", "accept",
                          str(tmp_path / "run")], capture_output=True, text=True, cwd=REPO,
                         timeout=120)
    assert res.returncode == 1 and "verdict: FAIL" in res.stdout
    assert np.isfinite([c.value for c in report.criteria
                        if isinstance(c.value, float)]).all()


def test_a_flight_folder_needs_the_scenario_and_is_judged_the_same(tmp_path):
    # After a real flight the two companion computers' MCAP files are gathered with no
    # summary.json: the band must come from the scenario (never silently from nowhere), and
    # the verdict must equal the one on the full run folder.
    import shutil

    from sim_bridge.lockstep import run

    full = tmp_path / "full"
    run("relay", out_dir=full, vehicle_model="kinematic")
    flight = tmp_path / "flight"
    flight.mkdir()
    for name in ("stand_on.mcap", "give_way.mcap"):
        shutil.copy(full / name, flight / name)
    blind = {c.name: c for c in check_run(flight).criteria}
    assert not blind["s_min_kept"].ok and "band unknown" in blind["s_min_kept"].detail
    judged = check_run(flight, scenario="relay")
    reference = check_run(full)
    assert judged.passed == reference.passed
    values = {c.name: c.value for c in reference.criteria}
    for c in judged.criteria:
        if c.name != "summary_consistent":
            assert c.value == values[c.name], c.name
    with pytest.raises(ValueError, match="different mission"):
        check_run(full, scenario="study_infeasible")  # s_max 6.5 m, not the run's 13 m


def test_the_formation_is_judged_by_its_phase(tmp_path):
    """A formation's upper constraint is the phase (1.3), not the geometric s_max: the
    formation runs, logs, passes on its phase, and fails once the logged phase breaks it."""
    import json

    from onboard.config.scenarios import apply_overrides, load_scenario
    from sim_bridge.lockstep import run

    scen = apply_overrides(load_scenario("formation"), {"duration_s": 20.0})
    run(scen, 1, out_dir=tmp_path, vehicle_model="kinematic")
    report = check_run(tmp_path)
    names = [c.name for c in report.criteria]
    assert "phase_kept" in names and "s_max_kept" not in names
    assert report.passed, report.table()
    # The same logs against a 1-deg tolerance: the logged phase error (several degrees)
    # breaks it, and the criterion says so.
    summary = json.loads((tmp_path / "summary.json").read_text())
    (tmp_path / "summary.json").write_text(json.dumps(summary | {"gamma_deg": 1.0}))
    phase = {c.name: c for c in check_run(tmp_path).criteria}["phase_kept"]
    assert not phase.ok and phase.value > 0
