"""Runs whose logs end early are called incomplete (issue 11, item 6).

A real simulator run folder is cut the way a killed onboard process cuts it: one agent's
log stops at :data:`CUT_S` of the :data:`DURATION_S` flown (written up to there and closed,
or its bytes truncated mid-file), and ``summary.json`` is missing (the process never wrote
it) or present. ``giveway analyze`` must not exit 0 with a clean headline; the coverage
(span logged against span flown) is in ``metrics.json``, the report, the bench's summary,
and ``giveway accept`` fails ``logs_complete``.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from offboard.acceptance import check_run
from offboard.analysis.metrics import analyze, coverage
from offboard.cli import main
from onboard.logs.flightlog import META_FORMAT, RunLogger, read_agent_log

DURATION_S = 20.0
CUT_S = 7.0


@pytest.fixture(scope="module")
def full_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from onboard.config.scenarios import apply_overrides, load_scenario
    from sim_bridge.lockstep import run

    run_dir = tmp_path_factory.mktemp("full")
    run(apply_overrides(load_scenario("relay"), {"duration_s": DURATION_S}), 3,
        out_dir=run_dir, vehicle_model="kinematic")
    return run_dir


def _stopped_early(full_run: Path, dst: Path, agent: str, *, keep_summary: bool) -> Path:
    """``full_run`` with ``agent``'s log rewritten up to ``CUT_S`` (a clean early stop)."""
    dst.mkdir()
    for other in ("stand_on", "give_way"):
        if other != agent:
            shutil.copy(full_run / f"{other}.mcap", dst)
    if keep_summary:
        shutil.copy(full_run / "summary.json", dst)
    log = read_agent_log(full_run / f"{agent}.mcap")
    records = sorted(((r["t"], topic, r) for topic, recs in log.topics.items() for r in recs
                      if r["t"] <= CUT_S), key=lambda x: x[0])
    with RunLogger(dst, agent, metadata=log.metadata[META_FORMAT]) as w:
        for t, topic, r in records:
            w.log(topic, t, {k: v for k, v in r.items() if k != "t"})
    return dst


def test_coverage_against_closed_form() -> None:
    cov = coverage({"a": (0.0, 60.0), "b": (0.0, 19.0)}, (0.0, 60.0))
    assert not cov["complete"] and cov["common_s"] == [0.0, 19.0]
    assert cov["agents"]["b"]["share"] == pytest.approx(19.0 / 60.0)
    assert coverage({"a": (0.004, 60.0), "b": (0.0, 59.8)}, (0.0, 60.0))["complete"]
    # Both logs cut at the same time look whole only if the flown span is unknown: then
    # the run is not called complete either.
    assert not coverage({"a": (0.0, 19.0), "b": (0.0, 19.0)}, None)["complete"]
    assert not coverage({"a": (0.0, 60.0), "b": None}, (0.0, 60.0))["complete"]


def test_the_complete_run_is_complete(full_run: Path, capsys) -> None:
    m = analyze(full_run)
    assert m.complete and m.coverage["flown_s"] == [0.0, DURATION_S]
    assert main(["analyze", str(full_run), "--no-plots", "--out", str(full_run / "a")]) == 0
    assert "INCOMPLETE" not in capsys.readouterr().out


@pytest.mark.parametrize("keep_summary", [False, True], ids=["killed", "summary"])
def test_a_log_ending_early_is_called_incomplete(full_run: Path, tmp_path: Path, capsys,
                                                 keep_summary: bool) -> None:
    run_dir = _stopped_early(full_run, tmp_path / "run", "give_way", keep_summary=keep_summary)
    m = analyze(run_dir)
    cov = m.coverage
    assert not m.complete and cov["flown_s"] == [0.0, DURATION_S] and cov["flown_known"]
    assert cov["agents"]["give_way"]["logged_s"] == [0.0, pytest.approx(CUT_S, abs=0.005)]
    assert cov["agents"]["give_way"]["share"] == pytest.approx(CUT_S / DURATION_S, abs=1e-3)
    assert cov["common_s"][1] == pytest.approx(CUT_S, abs=0.005)

    assert main(["analyze", str(run_dir)]) == 1
    out = capsys.readouterr().out
    headline = out.splitlines()[0]
    assert headline.startswith("INCOMPLETE: ") and "give_way logged 0.0-7.0 s (35 %)" in headline
    assert "separation covers 0.0-7.0 s only" in headline
    assert "over 0.0-7.0 s of 0.0-20.0 s" in out  # the separation line says its span
    metrics = json.loads((run_dir / "analysis" / "metrics.json").read_text())
    assert metrics["coverage"]["complete"] is False
    assert "**INCOMPLETE**" in (run_dir / "analysis" / "report.md").read_text()

    logs = {c.name: c for c in check_run(run_dir).criteria}["logs_complete"]
    assert not logs.ok and "give_way" in logs.detail


def test_truncated_bytes_are_called_incomplete(full_run: Path, tmp_path: Path, capsys) -> None:
    """A SIGKILL leaves the file cut mid-chunk: the readable part is analysed and the run
    is still called incomplete."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    shutil.copy(full_run / "stand_on.mcap", run_dir)
    data = (full_run / "give_way.mcap").read_bytes()
    (run_dir / "give_way.mcap").write_bytes(data[: len(data) // 3])
    m = analyze(run_dir)
    assert not m.complete and m.coverage["agents"]["give_way"]["share"] < 0.5
    assert main(["analyze", str(run_dir), "--no-plots"]) == 1
    assert capsys.readouterr().out.startswith("INCOMPLETE: ")


def test_the_bench_summary_states_the_coverage(full_run: Path, tmp_path: Path) -> None:
    """The bench writes summary.json from the analysis: coverage in, and no "summary.json
    missing" note about the very file being written."""
    from offboard.bench import summarize
    from onboard.config.scenarios import apply_overrides, load_scenario

    scen = apply_overrides(load_scenario("relay"), {"duration_s": DURATION_S})
    run_dir = _stopped_early(full_run, tmp_path / "run", "stand_on", keep_summary=False)
    s = summarize(run_dir, scen, DURATION_S, 1.0)
    assert s["coverage"]["complete"] is False
    assert s["coverage"]["agents"]["stand_on"]["logged_s"][1] == pytest.approx(CUT_S, abs=0.005)
    assert not any("summary.json" in n for n in s["notes"])
    assert any(n.startswith("incomplete run: ") and "stand_on logged 0.0-7.0 s" in n
               for n in s["notes"])
