"""``spray-hil bench sim|hil|telemetry``: the benchmarks (:mod:`spray_hil.bench`) on the command line."""

from __future__ import annotations

import argparse
import subprocess
import sys

from spray_hil.cli.common import DURATION_S, RATE_HZ, bounded_help


def cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "sim":
        from spray_hil.config import resolve_config
        from spray_hil.bench.sim import bench_sim

        return bench_sim(resolve_config(args.config), args.json)
    if args.what == "hil":
        from spray_hil.bench.hil import bench_hil

        return bench_hil(args.config, args.rate or [500.0, 1000.0], args.duration or 60.0, args.json,
                         relaxed=args.relaxed, emulate_bitrate=args.emulate_bitrate, faults=args.faults,
                         layout=args.layout, flood=args.flood)
    if args.what == "hub":
        from spray_hil.bench.hub import main as bench_hub

        return bench_hub((args.rate or [1000.0])[0], args.duration or 10.0, args.json, args.emulate_bitrate,
                         args.flood)
    return subprocess.call([sys.executable, "-m", "spray_hil.bench.telemetry", *(["--json"] if args.json else [])])


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("bench", help="benchmarks: simulator speed, HIL loop timing, the hub's cost, telemetry/logging cost")
    p.add_argument("what", choices=("sim", "hil", "hub", "telemetry"))
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--rate", type=RATE_HZ, action="append", metavar="HZ",
                   help=bounded_help("hil: control rate(s) (default 500 and 1000); hub: the rate (default 1000)", RATE_HZ))
    p.add_argument("--duration", type=DURATION_S, metavar="S",
                   help=bounded_help("hil: seconds per rate (default 60); hub: seconds per link (default 10)", DURATION_S))
    p.add_argument("--emulate-bitrate", action="store_true", help="hil, hub: the hub holds each frame for its time on the wire")
    p.add_argument("--faults", metavar="FILE|NAME", help="hil: run under a fault script (realistic, harsh or a file)")
    p.add_argument("--flood", action="store_true", help="hil, hub: another client floods a high id at full speed meanwhile")
    p.add_argument("--relaxed", action="store_true",
                   help="hil: the rig's relaxed safety limits (stalls counted, not stopping the run)")
    p.add_argument("--layout", choices=("attached", "separate"),
                   help="hil: the drives on the hub's own bus in one process (default where the drive family "
                        "allows it), or hub and drives as two processes")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench)
