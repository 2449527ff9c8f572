"""The receive loop every virtual drive endpoint runs on its bus.

One place for the rules both drive families follow: receive in short slices so a stop request and
the firmware's timers (watchdog, heartbeat, real-time physics) are served between frames, and tell
a quiet bus from a dead link (python-can's socketcand client returns None for both).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable

import can

from spray_hil.drivers.transport import link_dead_reason, supports_raw
from spray_hil.errors import BusError
from spray_hil.frames import RawFrame

RECV_SLICE_S = 0.005


def serve_bus(bus: can.BusABC, *, who: str, stop: threading.Event, clock: Callable[[], int], end_ns: int | None,
              on_message: Callable[[can.Message, int], bool], housekeeping: Callable[[int], None],
              on_raw: Callable[[list[RawFrame], int], None] | None = None) -> None:
    """Receive until ``stop`` is set, ``end_ns`` passes or the link dies (:class:`BusError` naming ``who``).

    ``on_message(msg, now_ns)`` handles one frame and returns False when the frame was refused
    before it reached the firmware (the timers then wait for the next one).
    ``on_raw(frames, now_ns)``, where given and the bus has the raw-frame fast path
    (:func:`~spray_hil.drivers.transport.supports_raw`), handles every frame of one wake-up at
    once instead (a control cycle's commands and SYNC arrive in one write); ``housekeeping``
    then runs once per wake-up, not once per frame.
    """
    if on_raw is not None and supports_raw(bus):
        _serve_raw(bus, who=who, stop=stop, clock=clock, end_ns=end_ns, on_raw=on_raw, housekeeping=housekeeping)
        return
    while not stop.is_set():
        now = clock()
        if end_ns is not None and now >= end_ns:
            return
        try:
            msg = bus.recv(timeout=RECV_SLICE_S)
        except (can.CanError, OSError) as exc:
            raise BusError(f"{who}: receive failed: {exc}") from exc
        now = clock()
        if msg is None:
            if stop.is_set():  # closed while we waited: the shut-down bus is ours, not a lost link
                return
            dead = link_dead_reason(bus)
            if dead is not None:
                raise BusError(f"{who}: bus link lost: {dead}")
        elif not on_message(msg, now):
            continue
        housekeeping(now)


def _serve_raw(bus: can.BusABC, *, who: str, stop: threading.Event, clock: Callable[[], int], end_ns: int | None,
               on_raw: Callable[[list[RawFrame], int], None], housekeeping: Callable[[int], None]) -> None:
    recv_raw = bus.recv_raw  # type: ignore[attr-defined]
    while not stop.is_set():
        now = clock()
        if end_ns is not None and now >= end_ns:
            return
        try:
            frames = recv_raw(RECV_SLICE_S)
        except (can.CanError, OSError) as exc:
            if stop.is_set():
                return
            raise BusError(f"{who}: receive failed: {exc}") from exc
        now = clock()
        if frames:
            on_raw(frames, now)
        elif stop.is_set():
            return
        else:
            dead = link_dead_reason(bus)
            if dead is not None:
                raise BusError(f"{who}: bus link lost: {dead}")
        housekeeping(now)


class SyncClock:
    """Real-time physics paced by SYNC: one plant period per SYNC, free-running between them.

    The drives' physics must advance with the wall clock even when SYNCs stop (a dead
    controller's robot keeps rolling until its watchdog trips), yet a SYNC that arrives a little
    late or early must not add or drop a period of motion: each SYNC advances to its own time in
    whole periods, counting the periods already free-run since the last one.

    And the plant never runs ahead of the wall clock: SYNCs the drive takes in a burst (its own
    process stalled, the frames queued) were sent a period apart, and the first of them already
    brings the plant to the present; the others sample it without adding motion. (Forcing a
    period per SYNC there put the robot periods ahead of the controller's model, which then
    corrected with a burst of full-scale voltage.) The wall clock's phase is that of the
    earliest-arriving of the first ``PHASE_SYNCS`` SYNCs (the warm-up's), so ordinary delivery
    jitter never counts as "ahead"; it is then kept, as the two ends share one clock.
    """

    PHASE_SYNCS = 64

    def __init__(self, period_ns: int, step: Callable[[], None], after_free_step: Callable[[], None] | None = None) -> None:
        self.period_ns, self._step, self._after_free = period_ns, step, after_free_step
        self.t0_ns: int | None = None  # when the last SYNC came
        self.free_steps = 0  # periods free-run since then
        self.steps = 0  # periods stepped since the first SYNC
        self._phase_ns = 0  # the plant's period boundaries on the wall clock: phase + steps * period
        self._syncs = 0

    def on_sync(self, now_ns: int) -> None:
        if self.t0_ns is None:  # the first SYNC is t_0
            self.t0_ns = self._phase_ns = now_ns
            return
        period = self.period_ns
        wanted = max(1, round((now_ns - self.t0_ns) / period)) - self.free_steps
        # whole periods since the phase, a half rounded down: never a period the wall clock has not reached
        to_present = math.ceil((now_ns - self._phase_ns) / period - 0.5) - self.steps
        for _ in range(min(wanted, max(to_present, 0))):
            self._step()
            self.steps += 1
        self._syncs += 1
        if self._syncs < self.PHASE_SYNCS:  # later, a plant ahead would drag the phase with it
            self._phase_ns = min(self._phase_ns, now_ns - self.steps * period)
        self.t0_ns, self.free_steps = now_ns, 0

    def next_due_ns(self) -> int | None:
        """The first time :meth:`free_run` would step (None before the first SYNC)."""
        if self.t0_ns is None:
            return None
        # the smallest integer time t with t − t0 > (free_steps + 1.5)·period, as free_run compares
        return self.t0_ns + math.floor((self.free_steps + 1.5) * self.period_ns) + 1

    def free_run(self, now_ns: int) -> None:
        """Between SYNCs: advance while more than 1.5 periods have gone by without one."""
        if self.t0_ns is None:
            return
        while now_ns - self.t0_ns > (self.free_steps + 1.5) * self.period_ns:
            self._step()
            self.free_steps += 1
            self.steps += 1
            if self._after_free is not None:
                self._after_free()
