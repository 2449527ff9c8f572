"""Real-time process settings: scheduling class, CPU affinity, locked memory, thread pools, garbage collector.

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
* Native thread pools: numpy and scipy call OpenBLAS, which runs a call on a pool of worker
  threads, one per core, that spin and wait for each other. On a loaded machine one 10 × 10
  matrix exponential of the plant (a new discretization as the tank drains, every ~10 s) then
  took 3–4 ms of CPU instead of 0.2 ms, on the drives' SYNC path. The loop's matrices are tiny:
  one thread is always faster there (``blas_threads``, through threadpoolctl).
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
    if cfg.blas_threads > 0:
        try:
            from threadpoolctl import threadpool_limits

            pools = threadpool_limits(limits=cfg.blas_threads).get_original_num_threads()
            report.applied["blas_threads"] = f"{cfg.blas_threads} ({', '.join(sorted(pools)) or 'no pool loaded'})"
        except Exception as exc:  # noqa: BLE001 - a library without a pool API: reported, the run goes on
            report.refused["blas_threads"] = f"{type(exc).__name__}: {exc}"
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
