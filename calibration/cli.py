"""``giveway calibrate {channel,vehicle} LOGS``: dispatch to the fitting modules."""

from __future__ import annotations

import argparse
import importlib

_KINDS = {"channel": "calibration.channel", "vehicle": "calibration.vehicle"}


def add_cli(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("calibrate", help="fit channel or vehicle models from logs")
    kinds = parser.add_subparsers(dest="kind", metavar="KIND", required=True)
    for kind, module_name in _KINDS.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            continue
        module.add_cli(kinds)
