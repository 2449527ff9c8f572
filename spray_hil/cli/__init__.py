"""The ``spray-hil`` command: one entry point, a module per command group.

Every deliberate failure is a :class:`~spray_hil.errors.SprayHilError` and ends
as one line on stderr and exit status 2 (argparse's own errors use 2 as well);
a safety stop of the control loop exits 3; Ctrl-C exits 130.

Command groups: :mod:`~spray_hil.cli.sim` (sim, compare, analyze), :mod:`~spray_hil.cli.bus`,
:mod:`~spray_hil.cli.drive_sim`, :mod:`~spray_hil.cli.hil` (run, demo), :mod:`~spray_hil.cli.telemetry`,
:mod:`~spray_hil.cli.replay`, :mod:`~spray_hil.cli.bench`, :mod:`~spray_hil.cli.study` (montecarlo);
what they share is in
:mod:`~spray_hil.cli.common`.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from spray_hil.cli.common import Parser, print_error
from spray_hil.errors import DriveFaultError, SprayHilError

__all__ = ["build_parser", "main"]

# command-group modules, each with register(subparsers); imported when the parser is built,
# and none imports zenoh or python-can at module level, so `spray-hil sim` does not pay for them
_MODULES = (
    "spray_hil.cli.sim",
    "spray_hil.cli.bus",
    "spray_hil.cli.drive_sim",
    "spray_hil.cli.hil",
    "spray_hil.cli.telemetry",
    "spray_hil.cli.replay",
    "spray_hil.cli.recover",
    "spray_hil.cli.bench",
    "spray_hil.cli.study",
)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="spray-hil",
        description="Smooth sliding mode control of a greenhouse spraying robot: offline, HIL over CAN, on the robot.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in _MODULES:
        importlib.import_module(name).register(sub)
    return parser


def _passthrough(command: str, rest: Sequence[str]) -> int:
    """Commands with their own argparse: everything after the name is theirs."""
    if command == "bus":
        from spray_hil.cli import bus

        return bus.main(rest)
    from spray_hil.cli import telemetry

    return int(telemetry.main(list(rest)) or 0)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("bus", "telemetry"):
        try:
            return _passthrough(argv[0], argv[1:])
        except KeyboardInterrupt:
            return 130
    parser = build_parser()
    args = parser.parse_args(argv)
    prog = f"spray-hil {args.command}"
    try:
        return int(args.func(args) or 0)
    except DriveFaultError as exc:
        print(f"{prog}: safety stop: {exc}", file=sys.stderr)
        return 3
    except SprayHilError as exc:
        print_error(prog, str(exc))
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
