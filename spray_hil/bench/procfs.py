"""What the benchmarks read of other processes from Linux's /proc: CPU time, resident memory, children.

From the OS rather than from inside the process, so that the figures cover every thread and
transfer to another machine (docs/performance.md). Every reader returns None (or nothing) once the
process has gone.
"""

from __future__ import annotations

import os
from pathlib import Path

_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float | None:
    """utime + stime of one process in seconds."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_bytes()
    except OSError:
        return None
    fields = stat[stat.rindex(b")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) * _TICK_S


def machine_ticks() -> tuple[int, int] | None:
    """The whole machine's (steal, total) clock ticks since boot, from /proc/stat's ``cpu`` line.

    Steal is the time a virtual machine's CPUs were ready to run but the hypervisor ran someone
    else (the paravirtual steal clock): on a shared VM it is the noise no process here can see in
    its own figures. (The busy ticks are not offered: they are sampled at the tick, and a loop
    woken on its own timers every millisecond is mostly asleep when the tick looks — here they
    read about half of what the processes' own CPU times sum to.)
    """
    try:
        line = Path("/proc/stat").read_text().split("\n", 1)[0].split()
    except OSError:
        return None
    if len(line) < 9 or line[0] != "cpu":
        return None
    # user nice system idle iowait irq softirq steal (guest time is already inside user)
    ticks = [int(v) for v in line[1:9]]
    return ticks[7], sum(ticks)


def machine_percent(before: tuple[int, int] | None, after: tuple[int, int] | None) -> dict[str, float | None]:
    """The share of the machine's CPU time stolen by the hypervisor between two :func:`machine_ticks` readings."""
    if before is None or after is None or after[1] <= before[1]:
        return {"steal_percent": None}
    return {"steal_percent": 100.0 * (after[0] - before[0]) / (after[1] - before[1])}


def rss_kib(pid: int) -> int | None:
    """VmRSS in KiB."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (children of all its threads, recursively), not ``pid`` itself."""
    out: list[int] = []
    todo = [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                kids = [int(c) for c in (task / "children").read_text().split()]
            except OSError:
                continue
            out += kids
            todo += kids
    return out
