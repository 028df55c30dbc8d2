"""``giveway analyze RUN_DIR``: metrics, figures and a report of a run folder.

Exit 0 when the logs cover the flown span and agree with ``summary.json``; 1 when they do
not (a mismatch, or an agent's log ending early: the headline then says INCOMPLETE and what
each agent logged); 2 when the folder cannot be read.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from offboard.analysis.metrics import analyze, describe_coverage


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("analyze", help="metrics, plots and a report of a run folder")
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    p.add_argument("--ulog", type=Path, action="append", default=[], metavar="FILE",
                   help="PX4 ULog of the same flight to align and overlay (repeatable)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="output folder (default RUN_DIR/analysis)")
    p.add_argument("--no-plots", action="store_true", help="metrics and report only")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        metrics = analyze(args.run_dir, args.ulog)
    except (FileNotFoundError, ValueError) as exc:
        print(f"giveway analyze: {exc}", file=sys.stderr)
        return 2
    from offboard.analysis.report import write_outputs

    report = write_outputs(metrics, args.out or args.run_dir / "analysis", plots=not args.no_plots)
    cov = metrics.coverage
    if cov is not None and not cov["complete"]:
        # First, so nobody reads the separation figures below as the whole flight's.
        print(f"INCOMPLETE: {describe_coverage(cov)}")
    sep = metrics.separation
    if sep is not None:
        span = ""
        if cov is not None and not cov["complete"] and cov["common_s"]:
            span = (f" over {cov['common_s'][0]:.1f}-{cov['common_s'][1]:.1f} s of "
                    f"{cov['flown_s'][0]:.1f}-{cov['flown_s'][1]:.1f} s")
        print(f"separation {sep['min_separation_m']:.3f} .. {sep['max_separation_m']:.3f} m, "
              f"violations min/max {sep['violations_min']}/{sep['violations_max']}{span}")
    for agent, lost in metrics.losses.items():
        if lost["describe"] != "complete":
            print(f"{agent}: {lost['describe']}")
    for note in metrics.notes:
        if not note.startswith("incomplete run: "):  # printed as the headline
            print(f"note: {note}")
    bad = [c for c in metrics.checks if not c.ok]
    for c in bad:
        print(f"summary mismatch: {c.name}: summary {c.summary!r} vs logs {c.recomputed!r}")
    print(f"report: {report}")
    return 1 if bad or (cov is not None and not cov["complete"]) else 0


