"""``spray-hil bus ARGS``: the socketcand-protocol CAN hub, whose own parser takes every argument."""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Sequence

# the hub's command-line entry point (``main(argv)``); the one place that names it
BUS_MAIN_MODULE = "spray_hil.virtual_bus.cli"


def main(argv: Sequence[str]) -> int:
    module = importlib.import_module(BUS_MAIN_MODULE)
    return int(module.main(list(argv)) or 0)


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    # listed in `spray-hil --help`; spray_hil.cli.main hands `bus ARGS` to main() before parsing
    sub.add_parser("bus", help="the socketcand-protocol CAN hub on 127.0.0.1 (spray-hil bus --help)", add_help=False)
