"""One :class:`~spray_hil.runtime.loop.ControlLoop` run's bookkeeping: what it returns, what it keeps
between cycles, and how it waits for a deadline (the benchmark's floor waits the same way)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

from spray_hil.controller import DriveOutput
from spray_hil.drivers.base import WheelCommand, WheelFeedback
from spray_hil.errors import TimeoutError_
from spray_hil.protocol import DriveState
from spray_hil.runtime.cycle_books import CycleBooks

UNTIL_STOPPED = math.inf  # ``duration_s``: until a stop request, a signal or the end of the trajectory


@dataclass
class LoopResult:
    """What one run did: its cycles, the streamed metrics and timing summary, why it ended, the last trace window."""

    cycles: int
    metrics: dict[str, Any]
    timing: dict[str, Any]
    fault: str = ""
    stopped_by_signal: str = ""
    trace: Any = None
    commands: list[tuple[float, float]] = field(default_factory=list)
    counts: list[tuple[int, int]] = field(default_factory=list)


def drive_output(state: int, cmd_fresh: bool) -> DriveOutput:
    """What a drive applied at its SYNC, from its feedback: off unless enabled, else the fresh command or the held one."""
    if state != DriveState.ENABLED:
        return DriveOutput.OFF
    return DriveOutput.LATCHED if cmd_fresh else DriveOutput.HELD


def sleep_until(deadline_ns: int, spin_ns: int = 0) -> None:
    """Sleep to ``deadline_ns`` on the monotonic clock, busy-waiting its last ``spin_ns``.

    The loop and the benchmark's floor (:mod:`spray_hil.bench.floor`) wake the same way.
    """
    while True:
        left = deadline_ns - time.monotonic_ns()
        if left <= 0:
            return
        if left > spin_ns:
            time.sleep((left - spin_ns) / 1e9)


@dataclass(slots=True, eq=False)
class LoopRun:
    """The bookkeeping of one :meth:`ControlLoop.run`: fixed-size buffers taken up front, counters, the last exchange."""

    n: int  # the cycle the scenario ends at (exclusive; sys.maxsize: until stopped)
    k0: int
    k: int
    timeout_ns: int  # how long one exchange waits for feedback
    books: CycleBooks  # the state rows, metrics, trace window and timing histograms
    cpu0_ns: int
    t0_ns: int = 0  # the clock at cycle 0: cycle k is due at t0 + k·T
    fb: WheelFeedback = field(init=False)  # the latest feedback (stale while coasting)
    command: WheelCommand | None = None  # what the next exchange sends
    history_u: list[tuple[float, float]] = field(default_factory=list)
    history_c: list[tuple[int, int]] = field(default_factory=list)
    overruns: int = 0  # periods coasted through after stalls of ours
    missed: int = 0  # consecutive exchanges without feedback
    total_missed: int = 0
    miss_start_ns: int = 0  # from when the drives' current silence is counted
    stale_commands: int = 0  # cycles in which a drive had no fresh command at SYNC (it held its output)
    late_samples: int = 0  # cycles whose SYNC left half a period or more late (sampled then: ControlLoop._control's late_ns)
    wake_ns: int = 0  # the latest wake-up (real time): the SYNC it sent is collected at the next
    send_delay_ns: float = 0.0  # usual time from a wake-up to its SYNC's write (the next SYNC's expected lateness)
    implausible: int = 0  # consecutive cycles with an estimated motor speed beyond the plausible
    sent_k: int = -1  # real time: the cycle whose SYNC was sent last
    unsent: TimeoutError_ | None = None  # why the last SYNC due was not sent


