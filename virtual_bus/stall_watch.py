"""Where a real-time drive endpoint's worst SYNC lateness went: busy, collecting garbage, or not running.

A soak once stopped on "feedback missing for 10 cycles": the flight record showed the drives'
process answering eleven SYNCs in one burst, about 27 ms after the first of them was on the bus,
with nothing in the controller's process to explain it. A SYNC handled that late was waiting in
this process's socket while the process did one of three things, and each has its own remedy:

* **busy** — its CPU clock advanced about as much as the wall clock over the gap (a slow physics
  step, a rediscretization of the plant, another thread of the process such as the hub's);
* **collecting** — the part of that CPU the garbage collector took, from its own callbacks;
* **not running** — the wall clock advanced and its CPU clock did not: the OS or the hypervisor
  ran something else (the host's steal time, a higher-priority process).

:class:`StallWatch` keeps, for the latest SYNC of the run (handled longest after its time on the
bus), the wall-clock gap since the SYNC handled before it and the process's CPU time and the
collector's time within that gap, and the collections from the first SYNC on. It costs one ``clock_gettime(CLOCK_PROCESS_CPUTIME_ID)`` a SYNC
(≈ 0.6 µs here, against the drives' ≈ 260 µs a cycle) and two calls per garbage collection.
"""

from __future__ import annotations

import gc
import time
import weakref
from collections.abc import Callable
from typing import Any

__all__ = ["StallWatch"]


class StallWatch:
    """The worst SYNC lateness of a run and what the process did meanwhile; :meth:`close` is safe twice."""

    def __init__(self, cpu_ns: Callable[[], int] = time.process_time_ns,
                 clock_ns: Callable[[], int] = time.monotonic_ns, watch_gc: bool = True) -> None:
        self._cpu_ns = cpu_ns
        self._clock_ns = clock_ns
        self.worst_lag_ns = 0
        self.worst_gap_ns = 0  # wall clock from the SYNC handled before the worst one to the worst one
        self.worst_gap_cpu_ns = 0  # the process's CPU time (all its threads) within that gap
        self.worst_gap_gc_ns = 0  # the collector's time within that gap
        self.gc_collections = 0
        self.gc_total_ns = 0
        self.gc_max_ns = 0
        self._prev: tuple[int, int, int] | None = None  # (wall, cpu, gc total) at the previous SYNC
        self._gc_started_ns = 0
        self._callback: Callable[[str, dict[str, Any]], None] | None = None
        if watch_gc:
            self._install_gc_callback()

    def _install_gc_callback(self) -> None:
        # a weak reference: a watch nobody closed must not be kept alive by the interpreter's list
        ref = weakref.ref(self)

        def callback(phase: str, info: dict[str, Any]) -> None:
            watch = ref()
            if watch is not None:
                watch.on_gc(phase)

        gc.callbacks.append(callback)
        self._callback = callback

    def on_gc(self, phase: str) -> None:
        """``gc.callbacks``' phase ("start" or "stop") of one collection; counted from the first SYNC on."""
        if self._prev is None:  # start-up's collections (the real-time settings' freeze: tens of ms) are not the run's
            return
        now = self._clock_ns()
        if phase == "start":
            self._gc_started_ns = now
            return
        if self._gc_started_ns:
            took = now - self._gc_started_ns
            self._gc_started_ns = 0
            self.gc_collections += 1
            self.gc_total_ns += took
            self.gc_max_ns = max(self.gc_max_ns, took)

    def on_sync(self, now_ns: int, at_ns: int) -> None:
        """A SYNC handled at ``now_ns`` that was on the bus at ``at_ns`` (both on the endpoint's clock)."""
        cpu = self._cpu_ns()
        prev = self._prev
        lag = now_ns - at_ns
        if prev is not None and lag > self.worst_lag_ns:
            self.worst_lag_ns = lag
            self.worst_gap_ns = now_ns - prev[0]
            self.worst_gap_cpu_ns = cpu - prev[1]
            self.worst_gap_gc_ns = self.gc_total_ns - prev[2]
        self._prev = (now_ns, cpu, self.gc_total_ns)

    def verdict(self, period_ns: int) -> str:
        """What the worst lateness most likely was; "none" when it stayed under half a period."""
        if self.worst_lag_ns < period_ns // 2:
            return "none"
        if 2 * self.worst_gap_gc_ns >= self.worst_lag_ns:
            return "collecting garbage"
        # the gap holds a normal period's work too; what is beyond it was either CPU or not running
        if 2 * self.worst_gap_cpu_ns >= self.worst_lag_ns:
            return "busy"
        return "not running"

    def summary(self, period_ns: int) -> dict[str, object]:
        return {
            "worst_sync_lag_us": round(self.worst_lag_ns / 1e3, 1),
            "gap_us": round(self.worst_gap_ns / 1e3, 1),
            "gap_cpu_us": round(self.worst_gap_cpu_ns / 1e3, 1),
            "gap_gc_us": round(self.worst_gap_gc_ns / 1e3, 1),
            "verdict": self.verdict(period_ns),
            "gc": {"collections": self.gc_collections, "total_us": round(self.gc_total_ns / 1e3, 1),
                   "max_us": round(self.gc_max_ns / 1e3, 1)},
        }

    def close(self) -> None:
        """Stop watching the collector; safe to call twice."""
        callback, self._callback = self._callback, None
        if callback is not None and callback in gc.callbacks:
            gc.callbacks.remove(callback)
