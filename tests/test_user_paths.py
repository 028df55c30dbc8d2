"""Every command a user runs, on every shipped scenario, through the real command line.

The matrix is enumerated from ``scenarios/*.toml`` when the tests are collected, so a new
scenario is covered without editing this file (issue 11: the unit suite was green while
``giveway sim formation --out`` and ``giveway campaign relay`` crashed). Per scenario:

- ``giveway sim SCENARIO --out RUN`` with both vehicle models: the kinematic one over the
  whole scenario (every trajectory change of the stand-on happens), the full quadrotor
  physics over the first :data:`QUADROTOR_S` seconds. ``giveway sim`` has no duration
  option, so the shortened run flies a copy of the scenario file whose only change is
  ``duration_s`` (a scenario file is the documented input, docs/scenarios.md);
  the kinematic run of a scenario whose seed is 1 is the one its golden summary pins,
  ``giveway sim NAME --seed 1`` flown once for both tests (tests/_shared_runs.py);
- ``giveway analyze RUN``: exit 0, no summary mismatch, no incomplete coverage;
- ``giveway accept RUN``: a verdict (PASS or FAIL: the studies are built to fail some
  criteria), never an error.

For every scenario with ``[campaign]`` ranges, ``giveway campaign --runs 2 --jobs 2`` with
wind on (``--set`` of a steady cross wind and gusts, on top of the sampled ranges), on the
default (quadrotor) model over :data:`CAMPAIGN_S` seconds: every run must succeed.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from _shared_runs import GOLDEN_SEED

from offboard.cli import main
from onboard.config.scenarios import campaign_ranges, load_scenario

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = sorted((ROOT / "scenarios").glob("*.toml"))
CAMPAIGN_SCENARIOS = [p for p in SCENARIOS if campaign_ranges(load_scenario(p))]
#: Mission time of the shortened full-physics runs [s]: take-off transients, first requests.
QUADROTOR_S = 6.0
#: Mission time of each campaign run [s] (quadrotor, two in parallel).
CAMPAIGN_S = 4.0
#: Wind every campaign run flies in, on top of the scenario's sampled ranges.
CAMPAIGN_WIND = ["--set", "wind.mean_mps=[0.0, 0.8, 0.0]", "--set", "wind.gust_std_mps=0.5"]
pytestmark = pytest.mark.slow  # seconds each; part of CI (pyproject markers)
_DURATION_RE = re.compile(r"^duration_s\s*=.*$", re.MULTILINE)


def _shortened(scenario: Path, duration_s: float, tmp_path: Path) -> Path:
    """A copy of ``scenario`` flying only ``duration_s`` seconds."""
    text = scenario.read_text(encoding="utf-8")
    short, n = _DURATION_RE.subn(f"duration_s = {duration_s!r}", text, count=1)
    assert n == 1, f"{scenario}: no top-level duration_s line to shorten"
    path = tmp_path / scenario.name
    path.write_text(short, encoding="utf-8")
    return path


def _analyze_and_accept(run_dir: Path, capsys: pytest.CaptureFixture) -> None:
    code = main(["analyze", str(run_dir), "--no-plots"])
    out = capsys.readouterr()
    assert code == 0, out.out + out.err
    assert "summary mismatch" not in out.out and "incomplete" not in out.out.lower(), out.out
    assert (run_dir / "analysis" / "report.md").is_file()
    code = main(["accept", str(run_dir)])
    out = capsys.readouterr()
    assert code in (0, 1), out.out + out.err
    assert re.search(r"^verdict: (PASS|FAIL)$", out.out, re.MULTILINE), out.out + out.err


@pytest.mark.parametrize("model", ["kinematic", "quadrotor"])
@pytest.mark.parametrize("scenario", SCENARIOS, ids=[p.stem for p in SCENARIOS])
def test_sim_analyze_accept(scenario: Path, model: str, tmp_path: Path, capsys,
                            kinematic_golden_run) -> None:
    source = scenario if model == "kinematic" else _shortened(scenario, QUADROTOR_S, tmp_path)
    if model == "kinematic" and load_scenario(scenario).seed == GOLDEN_SEED:
        # The golden's run of this scenario is this one (its default seed is the golden's).
        shared = kinematic_golden_run(scenario.stem)
        run_dir, code, printed = shared.run_dir, shared.code, shared.out + shared.err
    else:
        run_dir = tmp_path / "run"
        code = main(["sim", str(source), "--out", str(run_dir), "--vehicle-model", model])
        out = capsys.readouterr()
        printed = out.out + out.err
    assert code in (0, 1), printed  # 1: s_min broken, a verdict, not a crash
    summary = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
    assert summary["vehicle_model"] == model
    assert summary["duration_s"] == load_scenario(source).duration_s
    # Issue 19: whatever else a run shows, no flown position enters an obstacle or leaves
    # the volume; and a scenario with obstacles is a mission, not a study: flown whole, it
    # passes (the shortened runs end before its changes, so method_exercised cannot hold).
    assert summary["obstacle_violations"] == 0 and summary["volume_violations"] == 0, printed
    space = load_scenario(source).airspace
    if model == "kinematic" and space is not None and space.obstacles:
        assert code == 0, printed
    _analyze_and_accept(run_dir, capsys)


@pytest.mark.parametrize("scenario", CAMPAIGN_SCENARIOS, ids=[p.stem for p in CAMPAIGN_SCENARIOS])
def test_campaign_with_wind(scenario: Path, tmp_path: Path, capsys) -> None:
    out_dir = tmp_path / "campaign"
    code = main(["campaign", str(scenario), "--runs", "2", "--jobs", "2", "--out", str(out_dir),
                 "--set", f"duration_s={CAMPAIGN_S}", *CAMPAIGN_WIND, "--no-progress"])
    out = capsys.readouterr()
    records = [json.loads(line) for line in
               (out_dir / "results.jsonl").read_text(encoding="utf-8").splitlines()]
    assert [r["error"] for r in records] == [None, None], out.out + out.err
    assert code == 0, out.out + out.err
    config = json.loads((out_dir / "campaign.json").read_text(encoding="utf-8"))
    assert config["fixed"]["wind.gust_std_mps"] == 0.5
    assert all(r["summary"]["vehicle_model"] == "quadrotor" for r in records)
    agg = json.loads((out_dir / "aggregate.json").read_text(encoding="utf-8"))
    assert agg["runs"] == 2 and agg["failed"] == 0
    # A formation is judged by its phase, in the aggregate too.
    is_formation = load_scenario(scenario).formation is not None
    assert (agg["runs_violating_phase"] is not None) == is_formation
