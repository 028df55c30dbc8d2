"""The ``giveway`` command line: one entry point, one subcommand per job.

Each subcommand lives in the module that does the work; that module exposes
``add_cli(subparsers)`` which adds its parser and sets ``func=run`` where
``run(args) -> int`` is the exit code. This file only knows the table below, so
adding a job never means editing the others' code.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from onboard import __version__

# subcommand -> module providing add_cli(subparsers). Order is the order of --help.
SUBCOMMANDS: dict[str, str] = {
    "bench": "offboard.bench",
    "sim": "sim_bridge.lockstep",
    "analyze": "offboard.analysis.cli",
    "accept": "offboard.acceptance",
    "campaign": "offboard.campaign",
    "calibrate": "calibration.cli",
    "onboard": "onboard.runtime.process",
    "sim-bridge": "sim_bridge.vehicle",
    "plan": "offboard.plan_cli",
    "keygen": "onboard.config.keys",
    "fleet": "offboard.fleet",
    "mocap-forward": "onboard.mocap.service",
}


def add_subcommands(sub: argparse._SubParsersAction, table: dict[str, str]) -> None:
    """Let each module of ``table`` (name -> module) add its subcommand to ``sub``."""
    for name, module_name in table.items():
        # A missing job module is an error, not a missing subcommand: a deleted module must
        # fail the CLI tests rather than quietly shrink --help.
        module = importlib.import_module(module_name)
        module.add_cli(sub)
        if name not in sub.choices:
            # The table is what --help and the docs promise: a module that registers under
            # another name would silently break scripts that call the documented one.
            raise RuntimeError(f"{module_name}.add_cli did not add the '{name}' subcommand")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="giveway",
        description=(
            "Event-based stand-on/give-way control of two quadrotors over an unreliable "
            "radio link: lockstep simulation, MAVLink bench runs, flight, analysis."
        ),
    )
    parser.add_argument("--version", action="version", version=f"giveway {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    add_subcommands(sub, SUBCOMMANDS)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("giveway: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
