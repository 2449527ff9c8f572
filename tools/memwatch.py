"""Sample the resident memory of a command's process tree from /proc while it runs.

    .venv/bin/python tools/memwatch.py --match " run " --every 10 --csv out/mem.csv -- \\
        .venv/bin/spray-hil demo --duration 1800 --json --out out/mem

Every ``--every`` seconds it reads VmRSS of each descendant of the command whose
command line contains ``--match`` (the controller process of a demo) and appends
``elapsed_s,pid,rss_kib`` to the CSV; at the end it prints the first and last
sample and the growth. Linux only (/proc).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from spray_hil.bench.procfs import cmdline, descendants, rss_kib


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--match", required=True, help="substring of the watched process's command line")
    p.add_argument("--every", type=float, default=10.0, help="seconds between samples")
    p.add_argument("--csv", type=Path, required=True)
    p.add_argument("command", nargs=argparse.REMAINDER)
    args = p.parse_args()
    cmd = args.command[1:] if args.command[:1] == ["--"] else args.command
    args.csv.parent.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen(cmd)
    t0 = time.monotonic()
    samples: list[tuple[float, int, int]] = []
    with args.csv.open("w") as f:
        f.write("elapsed_s,pid,rss_kib\n")
        while proc.poll() is None:
            for pid in descendants(proc.pid):
                if args.match in cmdline(pid) and (rss := rss_kib(pid)) is not None:
                    s = (time.monotonic() - t0, pid, rss)
                    samples.append(s)
                    f.write(f"{s[0]:.1f},{s[1]},{s[2]}\n")
                    f.flush()
            time.sleep(args.every)
    if samples:
        (t_a, pid, a), (t_b, _, b) = samples[0], samples[-1]
        print(f"memwatch: pid {pid}: VmRSS {a / 1024:.1f} MiB at {t_a:.0f} s, {b / 1024:.1f} MiB at {t_b:.0f} s "
              f"(growth {(b - a) / 1024:+.1f} MiB; max {max(s[2] for s in samples) / 1024:.1f} MiB; "
              f"{len(samples)} samples)", file=sys.stderr)
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main())
