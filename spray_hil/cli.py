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
        if name == _PASSTHROUGH["telemetry"]:
            # main() hands `telemetry ARGS` to the module before parsing: listed without importing it,
            # so that building the parser does not import zenoh
            sub.add_parser("telemetry", help="watch a running controller's live state over Zenoh", add_help=False)
            continue
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        register = getattr(module, "register", None)
        if register is not None:
            register(sub)
        elif hasattr(module, "main"):
            # a module with its own argparse: hand it the rest of the command line
            name_ = name.rsplit(".", 1)[1].removesuffix("_cli")
            doc = (module.__doc__ or "").strip().splitlines()[0] if module.__doc__ else ""
            p = sub.add_parser(name_, help=doc, add_help=False)
            p.add_argument("rest", nargs=argparse.REMAINDER)
            p.set_defaults(func=lambda a, m=module: m.main(a.rest))
    return parser


# commands with their own argparse: everything after the name is theirs
_PASSTHROUGH = {"telemetry": "spray_hil.runtime.telemetry_cli", "bus": "spray_hil.virtual_bus.hub"}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in _PASSTHROUGH:
        module = importlib.import_module(_PASSTHROUGH[argv[0]])
        try:
            return int(module.main(argv[1:]) or 0)
        except KeyboardInterrupt:
            return 130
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
