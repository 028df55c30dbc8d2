"""``giveway analyze RUN_DIR``: metrics, figures and a report of a run folder."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from offboard.analysis.metrics import analyze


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
    sep = metrics.separation
    if sep is not None:
        print(f"separation {sep['min_separation_m']:.3f} .. {sep['max_separation_m']:.3f} m, "
              f"violations min/max {sep['violations_min']}/{sep['violations_max']}")
    for agent, lost in metrics.losses.items():
        if lost["describe"] != "complete":
            print(f"{agent}: {lost['describe']}")
    for note in metrics.notes:
        print(f"note: {note}")
    bad = [c for c in metrics.checks if not c.ok]
    for c in bad:
        print(f"summary mismatch: {c.name}: summary {c.summary!r} vs logs {c.recomputed!r}")
    print(f"report: {report}")
    return 1 if bad else 0


