"""The shipped example runs are what today's code writes (issue 18: a stale golden).

Regenerating ``flight_logs/examples`` into a temporary folder must give the committed
``summary.json`` back, wall-clock fields aside; the MCAP files are checked through the
summary the analysis recomputes from them (tests/test_analysis.py).
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

EXAMPLES_DIR = Path(__file__).resolve().parents[1] / "flight_logs" / "examples"
WALL_CLOCK_FIELDS = {"wall_s"}


def _regenerate_module():
    spec = importlib.util.spec_from_file_location("regenerate", EXAMPLES_DIR / "regenerate.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _summary(folder: Path) -> dict:
    data = json.loads((folder / "summary.json").read_text())
    return {k: v for k, v in data.items() if k not in WALL_CLOCK_FIELDS}


@pytest.mark.slow
def test_regenerating_the_examples_reproduces_the_committed_summaries(tmp_path):
    module = _regenerate_module()
    written = module.regenerate(tmp_path)
    assert {p.name for p in written} == set(module.EXAMPLES)
    for folder in written:
        committed = EXAMPLES_DIR / folder.name
        assert committed.is_dir(), f"{committed} is not shipped: run regenerate.py"
        assert _summary(folder) == _summary(committed), (
            f"{folder.name} is stale: run .venv/bin/python flight_logs/examples/regenerate.py")
