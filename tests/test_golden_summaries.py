"""Every shipped scenario's ``summary.json`` (seed 1, both vehicle models) against a golden.

The goldens pin behaviour across refactors (issue 10: a layout change must not change a
single figure). Wall-clock fields are dropped; counts, names and structure must match
exactly, floats to ``FLOAT_REL_TOL``: the lockstep shell is deterministic for a given seed,
but numpy's vectorised kernels differ in the last bit between builds and CPUs (three
goldens differed by 1 ulp, e.g. max_separation_m 6.648671931769823 against ...824, between
two venvs made a session apart on this machine).

A deliberate behaviour change regenerates them, and the commit says why::

    GIVEWAY_REGEN_GOLDENS=1 .venv/bin/python -m pytest tests/test_golden_summaries.py
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest
from _shared_runs import GOLDEN_SEED

from offboard.cli import main

ROOT = Path(__file__).resolve().parent.parent
GOLDENS = Path(__file__).resolve().parent / "goldens" / "summaries"
SCENARIOS = sorted(p.stem for p in (ROOT / "scenarios").glob("*.toml"))
MODELS = ("kinematic", "quadrotor")
#: Fields that measure the machine, not the run.
WALL_CLOCK_FIELDS = {"wall_s"}


#: Relative tolerance on floats: a few ulp grown over a run's steps, far below any figure
#: a behaviour change moves (the smallest seen: a count of one step, or 1e-3 m).
FLOAT_REL_TOL = 1e-9


def _same(got, want) -> bool:
    if isinstance(want, float) and isinstance(got, float):
        return math.isclose(got, want, rel_tol=FLOAT_REL_TOL, abs_tol=1e-12)
    if isinstance(want, dict) and isinstance(got, dict):
        return got.keys() == want.keys() and all(_same(got[k], want[k]) for k in want)
    if isinstance(want, list) and isinstance(got, list):
        return len(got) == len(want) and all(_same(g, w) for g, w in zip(got, want, strict=True))
    return type(got) is type(want) and got == want


def _comparable(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in WALL_CLOCK_FIELDS}


@pytest.mark.slow
@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_summary_matches_golden(scenario, model, tmp_path, capsys, kinematic_golden_run):
    if model == "kinematic":  # the same run tests/test_user_paths.py analyses (_shared_runs)
        out = kinematic_golden_run(scenario).run_dir
    else:
        out = tmp_path / "run"
        main(["sim", scenario, "--out", str(out), "--seed", str(GOLDEN_SEED),
              "--vehicle-model", model])
        capsys.readouterr()
    got = _comparable(json.loads((out / "summary.json").read_text()))
    golden = GOLDENS / f"{scenario}__{model}.json"
    if os.environ.get("GIVEWAY_REGEN_GOLDENS"):
        GOLDENS.mkdir(parents=True, exist_ok=True)
        golden.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
    assert golden.exists(), f"no golden for {scenario}/{model}: regenerate (see module doc)"
    want = json.loads(golden.read_text())
    assert _same(got, want), (got, want)


def test_comparison_is_exact_but_for_float_rounding():
    want = {"a": 1.0, "n": 3, "e": {"x": [1.5, 2]}, "s": "relay"}
    assert _same({"a": 1.0 + 1e-15, "n": 3, "e": {"x": [1.5, 2]}, "s": "relay"}, want)
    assert not _same({"a": 1.001, "n": 3, "e": {"x": [1.5, 2]}, "s": "relay"}, want)
    assert not _same({"a": 1.0, "n": 4, "e": {"x": [1.5, 2]}, "s": "relay"}, want)
    assert not _same({"a": 1.0, "n": 3, "e": {"x": [1.5]}, "s": "relay"}, want)
    assert not _same({"a": 1.0, "n": 3.0, "e": {"x": [1.5, 2]}, "s": "relay"}, want)
