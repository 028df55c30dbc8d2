"""The Markdown docs name only files and modules that exist.

README.md, docs/*.md and flight_logs/**/*.md are scanned for

* repository paths under ``onboard/``, ``sim_bridge/``, ``offboard/``, ``calibration/``,
  ``tests/``, ``scenarios/`` or ``benchmarks/`` ending in ``.py``, ``.toml`` or ``.md``: the file
  must exist (a path with a placeholder part such as ``NAME`` or ``X`` is a pattern, not a file);
* dotted names starting with ``onboard.``, ``sim_bridge.``, ``offboard.`` or ``calibration.``:
  the longest prefix that is a module of the repository is imported, and the rest must be
  attributes of it (``onboard.units.delay.tau_max``, ``onboard.planning.limits.Limits``);
* ``from <one of those packages>... import a, b`` lines: each name must be an attribute of the
  module (no package re-exports anything, so a name imported from the wrong module fails).

A moved or deleted module thus fails here until the prose that names it is updated.
"""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("onboard", "sim_bridge", "offboard", "calibration")
PATH_ROOTS = (*PACKAGES, "tests", "scenarios", "benchmarks")
_ROOTS, _PKGS = "|".join(PATH_ROOTS), "|".join(PACKAGES)
PATH_RE = re.compile(rf"(?<![\w./-])((?:{_ROOTS})/[\w./-]*\.(?:py|toml|md))(?![\w-])")
DOTTED_RE = re.compile(rf"(?<![\w./-])((?:{_PKGS})(?:\.\w+)+)")
FROM_IMPORT_RE = re.compile(rf"\bfrom\s+((?:{_PKGS})(?:\.\w+)*)\s+import\s+([\w ,]+)")
#: Parts of a path that mark it as a pattern (``scenarios/NAME.toml``, ``channel_X.toml``).
PLACEHOLDERS = {"NAME", "X", "N"}
#: A dotted match ending in one of these is a file name (``stand_on.toml``), not a module.
FILE_SUFFIXES = {"py", "toml", "md", "json", "mcap", "txt", "png", "html", "service", "psk"}


def doc_files() -> list[Path]:
    return [REPO / "README.md", *sorted((REPO / "docs").glob("*.md")),
            *sorted((REPO / "flight_logs").rglob("*.md"))]


def _is_module(dotted: str, root: Path) -> bool:
    rel = Path(*dotted.split("."))
    return (root / rel.with_suffix(".py")).is_file() or (root / rel / "__init__.py").is_file()


def resolves(dotted: str, root: Path = REPO) -> bool:
    """``dotted`` is a module of the repository, or attributes of the longest such prefix."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        module_name = ".".join(parts[:i])
        if not _is_module(module_name, root):
            continue
        obj = importlib.import_module(module_name)
        for attr in parts[i:]:
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


def _is_pattern(path: str) -> bool:
    return bool(PLACEHOLDERS & set(re.split(r"[/._-]", path)))


def missing_references(text: str, root: Path = REPO) -> list[str]:
    """``"line N: what"`` for every path or module ``text`` names that does not exist."""
    bad = []
    for n, line in enumerate(text.splitlines(), 1):
        for m in PATH_RE.finditer(line):
            path = m.group(1)
            if not _is_pattern(path) and not (root / path).exists():
                bad.append(f"line {n}: path {path}")
        for m in DOTTED_RE.finditer(line):
            dotted = m.group(1)
            if dotted.rsplit(".", 1)[1] in FILE_SUFFIXES:
                continue
            if not resolves(dotted, root):
                bad.append(f"line {n}: module or attribute {dotted}")
        for m in FROM_IMPORT_RE.finditer(line):
            module_name = m.group(1)
            if not resolves(module_name, root):
                continue  # already reported as a dotted name
            for name in m.group(2).split(","):
                name = name.split(" as ")[0].strip()
                if name and not resolves(f"{module_name}.{name}", root):
                    bad.append(f"line {n}: from {module_name} import {name}")
    return bad


def test_the_checker_flags_what_does_not_exist():
    text = ("Code: `onboard/units/delay.py` and `onboard/control_unit.py`; the loader\n"
            "`onboard.config.channels.load_channel`, not `onboard.units.delay.load_channel`;\n"
            "module `offboard.scenarios`; `scenarios/NAME.toml` is a pattern.\n"
            "from onboard.units.delay import tau_max, load_channel\n"
            "written to stand_on.mcap by onboard.logs.flightlog.\n")
    assert missing_references(text) == [
        "line 1: path onboard/control_unit.py",
        "line 2: module or attribute onboard.units.delay.load_channel",
        "line 3: module or attribute offboard.scenarios",
        "line 4: from onboard.units.delay import load_channel",
    ]


def test_the_checker_sees_every_kind_of_reference():
    assert PATH_RE.findall("`tests/test_x.py`, benchmarks/bench_y.py, scenarios/relay.toml, "
                           "docs/x.md, ../onboard/a.py, onboard/b.pyc") == [
        "tests/test_x.py", "benchmarks/bench_y.py", "scenarios/relay.toml"]
    assert DOTTED_RE.findall("`sim_bridge.lockstep.run`, x.onboard.y, calibration.cli.") == [
        "sim_bridge.lockstep.run", "calibration.cli"]


@pytest.mark.parametrize("doc", doc_files(), ids=lambda p: str(p.relative_to(REPO)))
def test_docs_name_only_existing_paths_and_modules(doc):
    assert missing_references(doc.read_text(encoding="utf-8")) == []


# --------------------------------------------------------- quoted figures name their source

#: A line quoting a measured speed or cost (issue 18, item 8): microseconds, medians and
#: p99s of times, real-time factors, rates, CPU shares, "N x faster" ratios, wall times;
#: or a value a run measured.
FIGURE_RE = re.compile(
    r"\d\s?(?:us|µs)\b"
    r"|\b(?:median|p99|p50)\b[^|]*\d\s?(?:ms|s)\b|\|\s*(?:jitter|compute) p\d\d\s*\|"
    r"|real[- ]time factor|\bRTF\b|\d\s?x real time"
    r"|runs/min|packets/s|% of one core|\bCPU\b[^|]*\d\s?%|\bCPU s\b"
    r"|\d\s?x (?:faster|cheaper|more)|\bfaster by\b|\bwall time \d"
    # a value a run measured: "(0.3 s measured)", "measured 1.2-2.8 cm"
    r"|\d\s?(?:m|cm|mm|s|ms|%)\s+measured\b|\bmeasured\s+\d", re.IGNORECASE)
#: Where a section's figures come from: a script (a benchmark, a test, a ``giveway``
#: command) and the commit it ran at.
SOURCE_RE = re.compile(r"(?:benchmarks/\w+\.py|tests/test_\w+\.py|\bgiveway \w+)"
                       r".*?\bcommit `?([0-9a-f]{7,40})\b")


def _sections(text: str) -> list[tuple[int, list[str]]]:
    """``(first line number, lines)`` of each part of a Markdown text between headings
    (a fenced block's ``#`` comments are not headings)."""
    out: list[tuple[int, list[str]]] = [(1, [])]
    fenced = False
    for n, line in enumerate(text.splitlines(), 1):
        fenced ^= line.startswith("```")
        if line.startswith("#") and not fenced:
            out.append((n, []))
        out[-1][1].append(line)
    return out


def unsourced_figures(text: str) -> list[str]:
    """``"line N: ..."`` for each quoted figure in a section that names no script and
    commit (:data:`SOURCE_RE`) it was measured with."""
    bad = []
    for first, lines in _sections(text):
        if SOURCE_RE.search(" ".join(lines)):  # a source line may wrap
            continue
        bad += [f"line {first + k}: {line.strip()[:80]}" for k, line in enumerate(lines)
                if FIGURE_RE.search(line)]
    return bad


def named_commits(text: str) -> list[str]:
    return [m.group(1) for _, lines in _sections(text)
            for m in SOURCE_RE.finditer(" ".join(lines))]


def test_the_figure_checker_wants_a_script_and_a_commit_per_section():
    text = ("# A\n| controller step, median / p99 | 37 / 1080 us |\n"
            "# B\n| step | 37 us |\nMeasured by `benchmarks/bench_quadrotor.py` at\ncommit "
            "8d5c791.\n# C\nabout 10x faster (no script named)\n"
            "# D\nretries every 50 ms, a control period of 4 ms: parameters, not figures\n"
            "# E\na reactive change within 3 s (0.3 s measured)\n")
    assert unsourced_figures(text) == [
        "line 2: | controller step, median / p99 | 37 / 1080 us |",
        "line 8: about 10x faster (no script named)",
        "line 12: a reactive change within 3 s (0.3 s measured)"]
    assert named_commits(text) == ["8d5c791"]


@pytest.mark.parametrize("doc", doc_files(), ids=lambda p: str(p.relative_to(REPO)))
def test_every_quoted_figure_names_its_script_and_commit(doc):
    text = doc.read_text(encoding="utf-8")
    assert unsourced_figures(text) == []
    if (REPO / ".git").exists():  # a worktree or clone: the commits must be real ones
        import subprocess

        for commit in named_commits(text):
            assert subprocess.run(["git", "-C", str(REPO), "cat-file", "-e",
                                   f"{commit}^{{commit}}"]).returncode == 0, commit
