"""The hub's command line: ``python -m spray_hil.virtual_bus`` (and ``spray-hil bus``).

Readiness and stats contract (other programs parse both): once listening, stdout gets one
line ``socketcand-hub ready host=H port=P pid=N``
(:func:`spray_hil.virtual_bus.client.parse_ready_line`).  SIGINT/SIGTERM stop it cleanly
(exit 0; 2 = bad arguments or fault script, 1 = cannot bind).  ``--stats-file F`` rewrites F
atomically every ``--stats-interval`` s and on exit (without a file, the interval prints a
one-line summary to stderr); ``--stats-json`` prints the final stats as one JSON line on
stdout.  The stats keys are listed in :mod:`spray_hil.virtual_bus.hub`.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import signal
import sys
from pathlib import Path

from spray_hil.errors import BusError, ConfigError
from spray_hil.hil_config import SOCKETCAND_DEFAULT_PORT
from spray_hil.virtual_bus.faults import load_fault_script
from spray_hil.virtual_bus.hub import SocketcandHub, run

__all__ = ["DEFAULT_PORT", "build_parser", "main"]

DEFAULT_PORT = SOCKETCAND_DEFAULT_PORT


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m spray_hil.virtual_bus",
                                description="socketcand-protocol CAN hub on loopback")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="0 picks a free port")
    p.add_argument("--channel", action="append", help="allowed bus name (repeatable; default any)")
    p.add_argument("--bitrate", type=int, default=1_000_000, help="bit/s for bus load and emulation")
    p.add_argument("--emulate-bitrate", action="store_true",
                   help="serialise frames at the bit rate, lowest pending id first")
    p.add_argument("--faults", metavar="FILE|NAME",
                   help="fault script: a YAML file or a built-in name (realistic, harsh)")
    p.add_argument("--stats-file", type=Path, help="stats JSON, rewritten every interval and on exit")
    p.add_argument("--stats-interval", type=float, help="seconds between stats writes")
    p.add_argument("--stats-json", action="store_true", help="print final stats JSON on stdout")
    p.add_argument("--client-queue", type=int, default=4096, help="frames queued per client")
    p.add_argument("--handshake-timeout", type=float, default=30.0, help="0 disables")
    p.add_argument("--max-clients", type=int, default=128)
    p.add_argument("--tcp-only", action="store_true",
                   help="no local socket beside the TCP port (sprayhub clients on this machine then use TCP)")
    p.add_argument("--log-level", default="WARNING")
    p.add_argument("--realtime-priority", type=int, default=0, metavar="0..99",
                   help="run the hub SCHED_FIFO at this priority (0: normal scheduler); refused ones are reported")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not 0 <= args.realtime_priority <= 99:
        print(f"socketcand-hub: error: --realtime-priority: {args.realtime_priority} is outside 0..99", file=sys.stderr)
        return 2
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        faults = load_fault_script(args.faults) if args.faults is not None else None
        hub = SocketcandHub(args.host, args.port, bitrate_bps=args.bitrate,
                            emulate_bitrate=args.emulate_bitrate, faults=faults, channels=args.channel,
                            client_queue_frames=args.client_queue, max_clients=args.max_clients,
                            handshake_timeout_s=args.handshake_timeout or None,
                            stats_path=args.stats_file, stats_interval_s=args.stats_interval,
                            local_socket=not args.tcp_only)
    except ConfigError as exc:
        print(f"socketcand-hub: error: {exc}", file=sys.stderr)
        return 2

    def ready(h: SocketcandHub) -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, h.request_stop)
        if args.realtime_priority:
            from spray_hil.hil_config import RealtimeConfig
            from spray_hil.runtime.realtime import apply_realtime

            report = apply_realtime(RealtimeConfig(priority=args.realtime_priority, lock_memory=False))
            if report.refused:
                print(f"socketcand-hub: real-time settings not applied: {report.summary()}", file=sys.stderr)
        print(h.ready_line(), flush=True)

    try:
        run(hub.serve(ready=ready))
    except BusError as exc:
        print(f"socketcand-hub: error: {exc}", file=sys.stderr)
        return 1
    if args.stats_json:
        print(json.dumps(hub.stats(), separators=(",", ":")), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
