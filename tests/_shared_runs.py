"""Lockstep runs that more than one test checks, flown once per xdist worker.

``giveway sim NAME --seed 1 --vehicle-model kinematic`` is the run whose summary
tests/test_golden_summaries.py pins, and for a scenario whose own seed is 1 it is also the
kinematic run of tests/test_user_paths.py (``giveway sim``'s default seed is the scenario's):
the lockstep is deterministic for a seed, so flying it twice checked nothing more. The tests
that share a run are one xdist group (tests/conftest.py), so they meet on one worker.
"""

from __future__ import annotations

import io
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import dataclass, field
from pathlib import Path

from offboard.cli import main

#: The seed every golden summary is flown with.
GOLDEN_SEED = 1


@dataclass(frozen=True, slots=True)
class SimRun:
    """A finished ``giveway sim``: exit code, what it printed, the run folder it wrote."""

    code: int
    out: str
    err: str
    run_dir: Path


@dataclass
class KinematicGoldenRuns:
    """``giveway sim NAME --out RUN --seed 1 --vehicle-model kinematic``, once per NAME."""

    base_dir: Path
    _runs: dict[str, SimRun] = field(default_factory=dict)

    def __call__(self, scenario: str) -> SimRun:
        if scenario not in self._runs:
            run_dir = self.base_dir / scenario / "run"
            out, err = io.StringIO(), io.StringIO()
            with redirect_stdout(out), redirect_stderr(err):
                code = main(["sim", scenario, "--out", str(run_dir), "--seed", str(GOLDEN_SEED),
                             "--vehicle-model", "kinematic"])
            self._runs[scenario] = SimRun(code, out.getvalue(), err.getvalue(), run_dir)
        return self._runs[scenario]


def shared_run_group(scenario: str) -> str:
    """The xdist group of the tests that check ``scenario``'s kinematic golden run."""
    return f"kinematic-golden-{scenario}"
