"""Every shipped scenario's ``summary.json`` (seed 1, both vehicle models) against a golden.

The goldens pin behaviour across refactors (issue 10: a layout change must not change a
single figure). Wall-clock fields are dropped; everything else must match exactly, floats
included, because the lockstep shell is deterministic for a given seed.

A deliberate behaviour change regenerates them, and the commit says why::

    GIVEWAY_REGEN_GOLDENS=1 .venv/bin/python -m pytest tests/test_golden_summaries.py
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from offboard.cli import main

ROOT = Path(__file__).resolve().parent.parent
GOLDENS = Path(__file__).resolve().parent / "goldens" / "summaries"
SCENARIOS = sorted(p.stem for p in (ROOT / "scenarios").glob("*.toml"))
MODELS = ("kinematic", "quadrotor")
#: Fields that measure the machine, not the run.
WALL_CLOCK_FIELDS = {"wall_s"}


def _comparable(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in WALL_CLOCK_FIELDS}


@pytest.mark.slow
@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_summary_matches_golden(scenario, model, tmp_path, capsys):
    out = tmp_path / "run"
    main(["sim", scenario, "--out", str(out), "--seed", "1", "--vehicle-model", model])
    capsys.readouterr()
    got = _comparable(json.loads((out / "summary.json").read_text()))
    golden = GOLDENS / f"{scenario}__{model}.json"
    if os.environ.get("GIVEWAY_REGEN_GOLDENS"):
        GOLDENS.mkdir(parents=True, exist_ok=True)
        golden.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
    assert golden.exists(), f"no golden for {scenario}/{model}: regenerate (see module doc)"
    assert got == json.loads(golden.read_text())
