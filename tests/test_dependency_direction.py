"""``onboard`` (flown on the aircraft) imports nothing from the ground or simulation side.

Every ``import`` and ``from ... import`` in ``onboard/*.py`` is checked, at module level
and inside functions (lazy imports count: they run in flight all the same).
"""

from __future__ import annotations

import ast
from pathlib import Path

ONBOARD_DIR = Path(__file__).resolve().parent.parent / "onboard"
#: Packages of the ground station, the simulator and the calibration tools.
FORBIDDEN = {"sim_bridge", "offboard", "calibration"}


def forbidden_imports(path: Path) -> list[str]:
    """``"file:line module"`` for every import of a forbidden package in ``path``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            modules = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            modules = [node.module]
        else:
            continue
        found += [f"{path.name}:{node.lineno} {m}" for m in modules
                  if m.split(".")[0] in FORBIDDEN]
    return found


def test_the_checker_sees_lazy_imports(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("import numpy\n\ndef f():\n    from sim_bridge.lockstep import run\n"
                     "    import offboard.cli as c\n    from onboard import bezier\n")
    assert forbidden_imports(probe) == ["probe.py:4 sim_bridge.lockstep",
                                        "probe.py:5 offboard.cli"]


def test_onboard_imports_no_ground_or_simulation_code():
    files = sorted(ONBOARD_DIR.glob("*.py"))
    assert len(files) > 10  # the package is where this test thinks it is
    bad = [hit for f in files for hit in forbidden_imports(f)]
    assert bad == []
