"""Regenerate the example run folders from the lockstep simulator (``flight_logs/examples``).

    .venv/bin/python flight_logs/examples/regenerate.py [OUT_DIR]

Writes ``relay_6s`` into ``OUT_DIR`` (default: this folder). ``tests/test_example_runs.py``
runs this into a temporary folder and requires the committed ``summary.json`` back, so the
example can never go stale against the code: a behaviour change regenerates it in the same
commit.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from onboard.config.scenarios import apply_overrides, load_scenario
from sim_bridge.lockstep import run

HERE = Path(__file__).resolve().parent
#: name -> (scenario, seed, overrides): the first 6 s of the relay, quadrotor physics at 1 kHz,
#: control at 50 Hz (not the scenario's 250 Hz, to stay under 300 kB).
EXAMPLES = {"relay_6s": ("relay", 1, {"duration_s": 6.0, "control_hz": 50})}


def regenerate(out_dir: Path) -> list[Path]:
    written = []
    for name, (scenario, seed, overrides) in EXAMPLES.items():
        folder = out_dir / name
        if folder.exists():
            shutil.rmtree(folder)
        run(apply_overrides(load_scenario(scenario), overrides), seed, out_dir=folder)
        written.append(folder)
    return written


if __name__ == "__main__":
    for folder in regenerate(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE):
        print(folder)
