"""Real-time process settings: scheduling class, CPU affinity, locked memory, garbage collector.

Applied where the OS permits and reported where it does not, as ros2_control's
``realtime_tools`` does: a controller started without the capability (``CAP_SYS_NICE``,
an ``rtprio`` limit in ``/etc/security/limits.conf``, or ``ulimit -l`` for locked memory) still
runs, and its status, its MCAP events and its summary say which settings did not take and why.

Why each one:

* ``SCHED_FIFO`` keeps the loop from waiting behind ordinary processes for a time slice; it
  is what cuts the wake-up lateness from hundreds of microseconds to a few.
* CPU affinity keeps the loop's cache warm and lets a user give it a core of its own.
* ``mlockall`` keeps page faults (a first touch of a buffer, memory reclaimed under pressure)
  out of the cycle.
* The garbage collector: the loop allocates small objects every cycle; a full collection of
  a long run's heap can take milliseconds. ``freeze`` moves everything allocated during
  start-up out of the collector's view (``gc.freeze``), so a collection only walks the young
  objects of the run; ``disable`` stops automatic collection altogether (reference counting
  still frees almost everything; use it when the loop is known not to build cycles).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
from dataclasses import dataclass, field

from spray_hil.hil_config import RealtimeConfig

_MCL_CURRENT = 1
_MCL_FUTURE = 2


@dataclass
class RealtimeReport:
    """What was applied, and what the OS refused (with its reason)."""

    applied: dict[str, str] = field(default_factory=dict)
    refused: dict[str, str] = field(default_factory=dict)

    def as_dict(self) -> dict[str, dict[str, str]]:
        return {"applied": dict(self.applied), "refused": dict(self.refused)}

    def summary(self) -> str:
        parts = [f"{k}={v}" for k, v in self.applied.items()]
        parts += [f"{k} refused ({v})" for k, v in self.refused.items()]
        return ", ".join(parts) if parts else "none requested"


def apply_realtime(cfg: RealtimeConfig) -> RealtimeReport:
    """Apply ``cfg`` to the calling process; never raises for a refused setting."""
    report = RealtimeReport()
    if not cfg.enabled:
        report.applied["realtime"] = "off"
        return report
    if cfg.cpus:
        try:
            os.sched_setaffinity(0, set(cfg.cpus))
            report.applied["cpus"] = ",".join(str(c) for c in sorted(cfg.cpus))
        except (OSError, ValueError) as exc:
            report.refused["cpus"] = _reason(exc)
    if cfg.priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(cfg.priority))
            report.applied["sched"] = f"SCHED_FIFO {cfg.priority}"
        except (OSError, AttributeError) as exc:
            report.refused["sched"] = _reason(exc) + " (needs CAP_SYS_NICE or an rtprio limit)"
    if cfg.lock_memory:
        err = _mlockall()
        if err is None:
            report.applied["mlockall"] = "current+future"
        else:
            report.refused["mlockall"] = err + " (needs CAP_IPC_LOCK or a memlock limit)"
    if cfg.gc == "freeze":
        gc.collect()
        gc.freeze()
        report.applied["gc"] = f"frozen ({gc.get_freeze_count()} objects)"
    elif cfg.gc == "disable":
        gc.collect()
        gc.disable()
        report.applied["gc"] = "disabled"
    return report


def _mlockall() -> str | None:
    name = ctypes.util.find_library("c")
    if name is None:
        return "libc not found"
    libc = ctypes.CDLL(name, use_errno=True)
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        return os.strerror(ctypes.get_errno())
    return None


def _reason(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.errno is not None:
        return os.strerror(exc.errno)
    return str(exc)
