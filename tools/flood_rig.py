"""The real-time rig beside a client that floods a high CAN id: does the control loop keep running?

Starts the hub with the virtual drives (``--layout``, bit-rate emulation on by default), a flooding
client on the same bus (``sprayhub``, loopback) that writes ``--batch`` frames on ``--flood-id``
per write, every ``--pace-ms`` (0: as fast as the hub takes them), then ``spray-hil run`` at
``--rate`` for ``--duration`` seconds; prints one JSON object: the flood's frames, the loop's cycles,
missed feedback, overruns, SYNC→feedback latency, the safety stop (null or its reason).

    python tools/flood_rig.py [--rate 500] [--duration 10] [--pace-ms 0] [--no-emulate] [--layout attached]

(``spray-hil bench hil --flood`` runs the same flood beside the full benchmark, floor included.)

On a real bus a flood on a high id only delays the control frames by one frame per direction (they
win arbitration); here the flood also costs the machine's CPU (the flooding client, the hub's
emulated wire), which is what this tool shows on a given machine (docs/performance.md).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from spray_hil.bench.flood import Flooder
from spray_hil.errors import SprayHilError
from spray_hil.runtime import rig


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="asr")
    ap.add_argument("--rate", type=float, default=500.0, help="control rate, Hz (default 500)")
    ap.add_argument("--duration", type=float, default=10.0, help="seconds of control (default 10)")
    ap.add_argument("--flood-id", type=lambda v: int(v, 0), default=0x7F0, help="11-bit id (default 0x7F0)")
    ap.add_argument("--batch", type=int, default=16, help="frames per write (default 16)")
    ap.add_argument("--pace-ms", type=float, default=0.0, help="pause between writes, ms (default 0)")
    ap.add_argument("--no-emulate", action="store_true", help="without bit-rate emulation")
    ap.add_argument("--layout", choices=rig.LAYOUTS, default="attached")
    args = ap.parse_args(argv)
    problems = [msg for bad, msg in (
        (not 0 < args.rate <= 2000, f"--rate {args.rate}: outside (0, 2000] Hz"),
        (not 0 < args.duration <= 3600, f"--duration {args.duration}: outside (0, 3600] s"),
        (not 0 <= args.flood_id <= 0x7FF, f"--flood-id 0x{args.flood_id:X}: not an 11-bit id"),
        (not 1 <= args.batch <= 1024, f"--batch {args.batch}: outside 1..1024"),
        (not 0 <= args.pace_ms <= 1000, f"--pace-ms {args.pace_ms}: outside 0..1000")) if bad]
    if problems:
        ap.error("; ".join(problems))
    common = ["--config", args.config, "--rate", str(args.rate)]
    hub_args = [] if args.no_emulate else ["--emulate-bitrate"]
    log = Path(tempfile.mkdtemp(prefix="spray-hil-flood-")) / "flood.mcap"
    try:
        with (rig.hub_and_drives("realtime", common, hub_args, attached=args.layout == "attached") as (_h, _d, port),
              Flooder(port, args.flood_id, args.batch, args.pace_ms / 1e3) as flooder):
            time.sleep(1.0)  # the flood is on before the loop starts
            with rig.start_controller(port, "realtime", "--duration", str(args.duration), "--log", str(log),
                                      *common) as ctrl:
                run = ctrl.wait(args.duration * 10 + 60)
    except SprayHilError as exc:
        print(f"flood_rig: error: {exc}", file=sys.stderr)
        return 1
    summary = rig.last_json(run.stdout)
    timing = summary.get("timing", {})
    print(json.dumps({
        "layout": args.layout, "emulate_bitrate": not args.no_emulate, "rate_hz": args.rate,
        "flood": flooder.summary(),
        "cycles": timing.get("cycles"), "missed_feedback": timing.get("missed_feedback"),
        "overruns": timing.get("overruns"), "latency_us": timing.get("latency_us"),
        "controller_cpu_us_per_cycle": timing.get("cpu_us_per_cycle"),
        "safety_stop": summary.get("fault") or None, "log": str(log),
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
