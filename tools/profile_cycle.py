"""Where one real-time controller cycle's CPU goes: ``spray-hil run`` profiled against the rig.

Starts the attached hub + virtual drives (real time), then runs the controller in this process
under cProfile with the loop thread's CPU clock (``time.thread_time``), and prints the functions
by own time per cycle. The profiler inflates every call (about 1 µs each), so read the ranking
and the per-cycle ratios, not the absolute sum; the unprofiled figure is ``spray-hil bench hil``.

    python tools/profile_cycle.py --rate 1000 --duration 10 [--top 30] [--out prof.pstats]
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import io
import json
import pstats
import sys
import tempfile
import time
from contextlib import redirect_stdout
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="asr")
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--top", type=int, default=30)
    ap.add_argument("--out", type=Path, default=None, help="also write the pstats file here")
    args = ap.parse_args(argv)

    from spray_hil.cli import main as cli_main
    from spray_hil.runtime import rig

    out = Path(tempfile.mkdtemp(prefix="spray-hil-prof-"))
    common = ["--config", args.config, "--rate", str(args.rate)]
    with rig.hub_and_drives("realtime", common, attached=True) as (_hub, _drives, port):
        run_argv = ["run", "--json", *common, "--duration", str(args.duration), "--log", str(out / "p.mcap"),
                    "--telemetry-port", str(rig.free_port()), *rig.bus_args(port, "realtime")]
        prof = cProfile.Profile(time.thread_time)
        buf = io.StringIO()
        prof.enable()
        with redirect_stdout(buf), contextlib.suppress(SystemExit):  # the CLI exits with the run's code
            cli_main(run_argv)
        prof.disable()
    summary = rig.last_json(buf.getvalue())
    timing = summary.get("timing", {})
    cycles = max(int(timing.get("cycles") or 1), 1)
    print(json.dumps({k: timing.get(k) for k in ("cycles", "overruns", "missed_feedback", "latency_us",
                                                  "cpu_us_per_cycle")}), file=sys.stderr)
    stats = pstats.Stats(prof)
    if args.out is not None:
        stats.dump_stats(str(args.out))
    rows = []
    for (file, line, name), (_cc, ncalls, tt, ct, _callers) in stats.stats.items():  # type: ignore[attr-defined]
        rows.append((tt, ct, ncalls, f"{Path(file).name}:{line}({name})"))
    rows.sort(reverse=True)
    total = sum(r[0] for r in rows)
    print(f"{'own µs/cycle':>12} {'cum µs/cycle':>12} {'calls/cycle':>11}  function   "
          f"(profiled total {total / cycles * 1e6:.0f} µs/cycle over {cycles} cycles)")
    for tt, ct, n, where in rows[: args.top]:
        print(f"{tt / cycles * 1e6:12.1f} {ct / cycles * 1e6:12.1f} {n / cycles:11.2f}  {where}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
