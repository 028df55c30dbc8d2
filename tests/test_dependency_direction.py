"""The package tree is the architecture: dependencies point one way, the core is pure.

* ``onboard`` (flown on the aircraft) imports nothing from the ground or simulation side.
* The pure core (``trajectories``, ``planning``, ``units``, ``control``, ``link``) imports no
  socket, clock, thread, process, file or MAVLink module, calls no ``open``, and imports no
  package of the onboard shell. It may import ``onboard.config`` for the dataclasses a parsed
  file becomes (only under ``TYPE_CHECKING`` today).
* ``onboard.config`` reads the files it is given and nothing else: no socket, clock, thread or
  MAVLink, no shell package.

Every ``import`` and ``from ... import`` is checked, at module level and inside functions
(lazy imports count: they run in flight all the same).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ONBOARD_DIR = Path(__file__).resolve().parent.parent / "onboard"
#: Packages of the ground station, the simulator and the calibration tools.
FORBIDDEN = {"sim_bridge", "offboard", "calibration"}
CORE = ("trajectories", "planning", "units", "control", "link")
SHELL = ("autopilot", "logs", "runtime", "mocap")
#: Pure modules inside a shell package: the decisions its service makes.
PURE_IN_SHELL = ("mocap/frames.py", "mocap/forward.py", "mocap/wire.py")
CONFIG = ("config",)
#: What reads a clock, moves bytes or talks MAVLink: never in the core or in config.
IO_MODULES = {"socket", "select", "selectors", "time", "threading", "asyncio", "subprocess",
              "signal", "multiprocessing", "concurrent", "termios", "tty", "serial",
              "pymavlink", "mavsdk", "datetime"}
#: Randomness is injected into the core (a seeded numpy Generator), never drawn from a global
#: or the OS there; config draws fresh keys from the OS (``secrets``), as it must.
RANDOM_MODULES = {"random", "secrets", "uuid"}
#: What touches the file system: allowed in config (it parses files), never in the core.
FILE_MODULES = {"os", "pathlib", "io", "shutil", "tempfile", "tomllib", "glob"}


def imports_of(path: Path) -> list[tuple[int, str]]:
    """``(line, module)`` of every import in ``path``; ``from onboard import x`` gives
    ``onboard.x``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
            if node.module in ("onboard",) or node.module.startswith("onboard."):
                found += [(node.lineno, f"{node.module}.{a.name}") for a in node.names]
    return found


def calls_open(path: Path) -> list[int]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return [n.lineno for n in ast.walk(tree) if isinstance(n, ast.Call)
            and isinstance(n.func, ast.Name) and n.func.id == "open"]


def violations(path: Path, forbidden_top: set[str], forbidden_onboard: tuple[str, ...]) -> list:
    out = []
    for line, mod in imports_of(path):
        parts = mod.split(".")
        if parts[0] in forbidden_top:
            out.append(f"{path.name}:{line} {mod}")
        if parts[0] == "onboard" and len(parts) > 1 and parts[1] in forbidden_onboard:
            out.append(f"{path.name}:{line} {mod}")
    return out


def _files(packages) -> list[Path]:
    files = [f for pkg in packages for f in sorted((ONBOARD_DIR / pkg).glob("*.py"))]
    assert files, packages
    return files


def test_the_checker_sees_lazy_imports(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("import numpy\n\ndef f():\n    from sim_bridge.lockstep import run\n"
                     "    import offboard.cli as c\n    from onboard import runtime\n"
                     "    import time\n    open('x')\n")
    assert violations(probe, FORBIDDEN, ()) == ["probe.py:4 sim_bridge.lockstep",
                                                "probe.py:5 offboard.cli"]
    assert violations(probe, IO_MODULES, SHELL) == ["probe.py:6 onboard.runtime",
                                                    "probe.py:7 time"]
    assert calls_open(probe) == [8]


def test_every_onboard_package_is_classified():
    packages = {p.name for p in ONBOARD_DIR.iterdir() if (p / "__init__.py").exists()}
    assert packages == set(CORE) | set(SHELL) | set(CONFIG)
    assert not [p.name for p in ONBOARD_DIR.glob("*.py") if p.name != "__init__.py"], \
        "modules belong in a package of the block diagram"


def test_onboard_imports_no_ground_or_simulation_code():
    bad = [hit for f in ONBOARD_DIR.rglob("*.py") for hit in violations(f, FORBIDDEN, ())]
    assert bad == []


@pytest.mark.parametrize("path", _files(CORE), ids=lambda p: f"{p.parent.name}/{p.name}")
def test_core_is_pure(path):
    assert violations(path, IO_MODULES | FILE_MODULES | RANDOM_MODULES | FORBIDDEN, SHELL) == []
    assert calls_open(path) == []


@pytest.mark.parametrize("name", PURE_IN_SHELL)
def test_pure_modules_of_shell_packages_are_pure(name):
    path = ONBOARD_DIR / name
    others = tuple(s for s in SHELL if s != "mocap")
    assert violations(path, IO_MODULES | FILE_MODULES | RANDOM_MODULES | FORBIDDEN, others) == []
    assert not [m for _, m in imports_of(path) if m.startswith("onboard.mocap.")
                and m.split(".")[2] not in {Path(n).stem for n in PURE_IN_SHELL}]
    assert calls_open(path) == []


@pytest.mark.parametrize("path", _files(CONFIG), ids=lambda p: p.name)
def test_config_only_parses_files(path):
    assert violations(path, IO_MODULES | FORBIDDEN, SHELL) == []


def test_no_package_folder_is_a_flat_heap():
    """Issue 10: a package a newcomer can read holds at most about 15 modules."""
    root = ONBOARD_DIR.parent
    for pkg in ("onboard", "sim_bridge", "offboard", "calibration"):
        for folder in [root / pkg, *[p for p in (root / pkg).rglob("*") if p.is_dir()]]:
            if (folder / "__init__.py").exists():
                assert len(list(folder.glob("*.py"))) <= 16, folder
