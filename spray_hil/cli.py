"""The ``spray-hil`` command: one entry point, a subcommand per job.

Every deliberate failure is a :class:`~spray_hil.errors.SprayHilError` and ends
as one line on stderr and exit status 2 (argparse's own errors use 2 as well);
a safety stop of the control loop exits 3; Ctrl-C exits 130.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from spray_hil.errors import DriveFaultError, SprayHilError

# subcommand modules, each with register(subparsers); imported lazily so that
# `spray-hil sim` does not pay for zenoh or python-can
_MODULES = (
    "spray_hil.runtime.sim_cli",
    "spray_hil.runtime.hil_cli",
    "spray_hil.runtime.telemetry_cli",
    "spray_hil.runtime.replay",
    "spray_hil.runtime.bench_cli",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="spray-hil",
        description="Smooth sliding mode control of a greenhouse spraying robot: offline, HIL over CAN, on the robot.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in _MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        register = getattr(module, "register", None)
        if register is not None:
            register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except DriveFaultError as exc:
        print(f"spray-hil {args.command}: safety stop: {exc}", file=sys.stderr)
        return 3
    except SprayHilError as exc:
        print(f"spray-hil {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"spray-hil {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
