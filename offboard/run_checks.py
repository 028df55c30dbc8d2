"""What every command that writes a run folder does before and after the run.

Before: :func:`claim_run_dir` refuses an ``--out`` that already holds a run unless
``--force`` (one 60-s log was lost to a silent overwrite). After: :func:`print_verdict`
judges the folder with the acceptance criterion of ``giveway accept``
(:func:`offboard.acceptance.check_run`), so ``sim``, ``bench`` and ``accept`` can never
disagree on whether a run passed.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

#: Exit code of a run that completed but failed the criterion (as ``giveway accept``).
EXIT_FAIL = 1


class RunDirTaken(ValueError):
    """``--out`` names a folder that already holds something, and ``--force`` was not given."""


def add_force_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--force", action="store_true",
                   help="write into an --out folder that already holds a run (its files are "
                        "overwritten)")


def claim_run_dir(out: Path, force: bool) -> Path:
    """``out`` resolved, after checking it may be written; creates nothing.

    Raises
    ------
    RunDirTaken
        ``out`` is a file, or a non-empty folder and ``force`` is false.
    """
    out = Path(out).resolve()
    if out.exists() and not out.is_dir():
        raise RunDirTaken(f"--out {out}: is a file, not a run folder")
    if out.is_dir() and not force:
        held = sorted(p.name for p in out.iterdir())
        if held:
            shown = ", ".join(held[:4]) + (", ..." if len(held) > 4 else "")
            raise RunDirTaken(f"--out {out}: already holds a run ({shown}); choose a new "
                              f"folder or pass --force to overwrite it")
    return out


def print_verdict(run_dir: Path, echo: Callable[[str], None] = print) -> bool:
    """Judge ``run_dir`` as ``giveway accept`` does; print the table, then one line
    ``verdict: PASS`` or ``verdict: FAIL: <criterion> (<why>); ...``. True on a pass."""
    from offboard.acceptance import check_run

    try:
        report = check_run(run_dir)
    except (FileNotFoundError, ValueError) as exc:
        echo(f"verdict: FAIL: the run folder cannot be judged ({exc})")
        return False
    table = report.table().splitlines()
    # The table's own last line is the bare verdict; ours names the reasons.
    for row in table[:-1]:
        echo(row)
    if report.passed:
        echo("verdict: PASS")
    else:
        reasons = [f"{c.name} ({c.value} against {c.limit}" + (f"; {c.detail})" if c.detail
                                                               else ")")
                   for c in report.criteria if not c.ok]
        echo("verdict: FAIL: " + "; ".join(reasons))
    return report.passed
