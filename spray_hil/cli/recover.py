"""``spray-hil recover IN.mcap OUT.mcap``: a truncated flight log rewritten complete and indexed."""

from __future__ import annotations

import argparse
import json
from typing import Any


def _run(args: argparse.Namespace) -> int:
    from spray_hil.runtime.recover import recover  # mcap: not imported to build the parser

    result = recover(args.input, args.output)
    if args.json:
        print(json.dumps({"input": args.input, "output": args.output, "messages": result.messages,
                          "truncated": result.truncated, "reason": result.reason,
                          "messages_from_torn_chunk": result.messages_from_torn_chunk}))
    else:
        cut = f"input was cut ({result.reason}); " if result.truncated else "input was complete; "
        print(f"{args.output}: {cut}{result.messages} messages written "
              f"({result.messages_from_torn_chunk} from the torn last chunk), indexed")
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``recover`` subcommand (handler in ``func``)."""
    p = subparsers.add_parser("recover", help="rewrite a truncated MCAP flight log into a complete, indexed file")
    p.add_argument("input", metavar="IN.mcap")
    p.add_argument("output", metavar="OUT.mcap")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=_run)
    return p

