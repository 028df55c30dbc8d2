"""``giveway calibrate {channel,vehicle,tracking} LOGS``: dispatch to the fitting modules."""

from __future__ import annotations

import argparse

_KINDS = {"channel": "calibration.channel", "vehicle": "calibration.vehicle",
          "tracking": "calibration.tracking"}


def add_cli(sub: argparse._SubParsersAction) -> None:
    from offboard.cli import add_subcommands

    parser = sub.add_parser("calibrate",
                            help="fit channel or vehicle models, or a tracking bound, from logs")
    kinds = parser.add_subparsers(dest="kind", metavar="KIND", required=True)
    add_subcommands(kinds, _KINDS)
