"""The receive loop every virtual drive endpoint runs on its bus.

One place for the rules both drive families follow: receive in short slices so a stop request and
the firmware's timers (watchdog, heartbeat, real-time physics) are served between frames, and tell
a quiet bus from a dead link (python-can's socketcand client returns None for both).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import can

from spray_hil.drivers.transport import clock_pair, link_dead_reason, supports_raw
from spray_hil.errors import BusError
from spray_hil.frames import RawFrame, bus_arrival_ns

RECV_SLICE_S = 0.005


def bus_time_ns(stamp_wall_ns: int, now_ns: int, clock: Callable[[], int]) -> int:
    """When a received frame was on the bus, on ``clock``'s time scale (``now_ns`` is its reading at the wake-up).

    Every bus here stamps a frame on CLOCK_REALTIME when it carries it (the hub as it routes it,
    the kernel for SocketCAN, python-can's ``virtual`` at send); a drive's process may handle it
    much later (descheduled on a loaded machine, or the frame waiting behind others). A real drive
    latches its encoder when the SYNC is on its wire, not when its firmware gets round to it.
    Falls back to ``now_ns`` for an unstamped frame (0) or a stamp not within
    [0, :data:`~spray_hil.frames.MAX_STAMP_AGE_NS`] before now.
    """
    # the wall clock as it was at the wake-up (now_ns), read once now (the two clocks read together:
    # a preemption between two plain reads would misplace the SYNC by its length)
    if clock is time.monotonic_ns:
        mono, wall = clock_pair()
    else:
        mono, wall = clock(), time.time_ns()
    return bus_arrival_ns(stamp_wall_ns, now_ns, wall - (mono - now_ns))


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

    A SYNC's time is its time on the bus, which a drive may learn late (its process descheduled):
    free-running meanwhile can have stepped past it. With ``save``/``restore`` (the plant's state
    before each free-run period, the last :data:`MAX_UNDO` kept) those periods are undone and the
    SYNC samples the plant at its own time: the periods are run again after it, with the voltage
    it latches, as they would have been had it been handled at once.

    How many periods a SYNC is after the previous one is, where the SYNC carries the controller's
    cycle counter (``counter_modulus``), the counter's advance — the controller's own count, coasted
    periods included — as long as it agrees with the stamps' distance (within
    :data:`COUNTER_TOLERANCE` periods): a SYNC sent 0.7 periods late is still its cycle's, not the
    next one's. The plant's period boundaries are
    the simulation's, and the controller's model is on its own grid, which the wall-clock phase
    (taken during the warm-up, whose grid is another) does not know; rounding the stamps' distance,
    and bounding it by that phase, put the plant a period ahead of the controller after such a late
    SYNC, or held it a period back. Without a counter (or when it disagrees: another controller, a
    counter reset) the distance is rounded and bounded by the phase, as above.

    Off the grid. A paced SYNC that left late (a late wake-up of the controller, a preemption
    before its write: up to a period) samples the plant late, and the command it carries starts
    late: :attr:`offset_ns` is how far after the plant's period boundary the latest SYNC was, for
    the drives to latch their encoders there (``RobotPlant.encoder_counts_at``) and switch the
    voltage that far into the next period (``RobotPlant.step_switching``). The boundary is anchored
    on the earliest SYNCs: the offset is a SYNC's lateness over the least of the last
    :data:`ANCHOR_SYNCS` (the controller's usual send delay is the grid's, not an offset), so
    jitter of the path is a few µs of offset and a late wake-up its lateness. Without the
    counter (unpaced) a SYNC up to 3/4 of a period after the boundary is that period's, placed
    as late as it is, and one later the next period's: a quarter of a period is left for SYNCs
    early against the anchor (the path's jitter), where the stamps alone cannot tell.
    """

    PHASE_SYNCS = 64
    MAX_UNDO = 8
    #: how far (periods) the counter's advance may be from the stamps' distance and still pace the
    #: plant: a SYNC whose write was delayed after its deadline by a preemption of the controller
    #: (a period or two on a loaded machine) is still its cycle's; a counter that jumps further is
    #: another controller's, or a reset
    COUNTER_TOLERANCE = 3.0
    #: the grid is re-anchored on the least offset of each block of this many SYNCs
    ANCHOR_SYNCS = 64

    def __init__(self, period_ns: int, step: Callable[[], None], after_free_step: Callable[[], None] | None = None,
                 save: Callable[[], Any] | None = None, restore: Callable[[Any], None] | None = None,
                 counter_modulus: int | None = None) -> None:
        self.period_ns, self._step, self._after_free = period_ns, step, after_free_step
        self._save, self._restore = save, restore
        self._modulus = counter_modulus
        self._counter: int | None = None  # the last SYNC's counter
        self.t0_ns: int | None = None  # when the last SYNC came
        self.free_steps = 0  # periods free-run since then
        self.steps = 0  # periods stepped since the first SYNC
        self.undone = 0  # free-run periods undone because a SYNC came from before them
        self._phase_ns = 0  # the plant's period boundaries on the wall clock: phase + steps * period
        self._syncs = 0
        self._saved: deque[Any] = deque(maxlen=self.MAX_UNDO)  # the state before each free-run period
        self.offset_ns = 0  # the latest SYNC's time after the plant's period boundary (paced; 0: on it)
        self._least_ns = 0  # the least offset of the current block of ANCHOR_SYNCS, and its size
        self._block = 0

    def on_sync(self, now_ns: int, counter: int | None = None) -> None:
        """A SYNC that was on the bus at ``now_ns``, carrying ``counter`` (None: none): step the plant to it."""
        last_counter, self._counter = self._counter, counter
        if self.t0_ns is None:  # the first SYNC is t_0
            self.t0_ns = self._phase_ns = now_ns
            return
        period = self.period_ns
        elapsed = (now_ns - self.t0_ns) / period
        # periods since the last boundary, a SYNC 3/4 of a period late still its own
        since = max(1, math.floor((self.offset_ns + now_ns - self.t0_ns) / period + 0.25))
        paced = False  # by the controller's counter
        if counter is not None and last_counter is not None and self._modulus:
            advance = (counter - last_counter) % self._modulus
            advance += self._modulus * round((elapsed - advance) / self._modulus)  # beyond one turn of it
            if advance >= 1 and abs(advance - elapsed) < self.COUNTER_TOLERANCE:
                since, paced = advance, True
        if self._saved:
            # free-run periods beyond the one this SYNC samples: undo them
            undo = min(self.free_steps - since, len(self._saved))
            if undo > 0 and self._restore is not None:
                self._restore(self._saved[-undo])
                self.steps -= undo
                self.free_steps -= undo
                self.undone += undo
            self._saved.clear()
        wanted = since - self.free_steps
        if not paced:
            # whole periods since the phase, a half rounded down: never a period the wall clock has not
            # reached. (A paced SYNC needs no such bound: the controller's grid is never ahead of the wall
            # clock, and the phase, which the warm-up's SYNCs set, is not on the controller's grid.)
            wanted = min(wanted, max(math.ceil((now_ns - self._phase_ns) / period - 0.5) - self.steps, 0))
        for _ in range(wanted):
            self._step()
            self.steps += 1
        self._place(now_ns - self.t0_ns - since * period)
        self._syncs += 1
        if self._syncs < self.PHASE_SYNCS:  # later, a plant ahead would drag the phase with it
            self._phase_ns = min(self._phase_ns, now_ns - self.steps * period)
        self.t0_ns, self.free_steps = now_ns, 0

    def _place(self, drift_ns: int) -> None:
        """:attr:`offset_ns` of this SYNC, ``drift_ns`` later on the grid than the one before it."""
        # earlier than the boundary: the boundary moves to it
        offset = max(self.offset_ns + drift_ns, 0)
        if self._block == 0 or offset < self._least_ns:
            self._least_ns = offset
        self._block += 1
        if self._block >= self.ANCHOR_SYNCS:
            # the block's earliest SYNC is the boundary now: a lasting shift (a startup's first interval,
            # a slower path) is not taken for lateness
            offset -= self._least_ns
            self._block = 0
        self.offset_ns = min(offset, self.period_ns)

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
            if self._save is not None:
                self._saved.append(self._save())
            self._step()
            self.free_steps += 1
            self.steps += 1
            if self._after_free is not None:
                self._after_free()


class OffGridPlant:
    """A real-time drive's plant, sampled where its SYNCs were (:attr:`SyncClock.offset_ns`).

    :meth:`sample` at a SYNC: the encoders' counts at the SYNC's offset after the plant's period
    boundary; the voltages before the SYNC's latch (``voltages()`` then) hold as far into the next
    period, which :meth:`step` runs (whole physics steps: the switch's time is rounded to one,
    a few hundredths of a count for a cycle's change of voltage). The drive's ``SyncClock`` steps
    and saves through :meth:`step`, :meth:`save` and :meth:`restore`, so an undone free-run
    period keeps its switch.
    """

    def __init__(self, plant: Any, period_ns: int, substeps: int, voltages: Callable[[], tuple[float, float]]) -> None:
        self.plant, self._period_ns, self._substeps, self._voltages = plant, period_ns, substeps, voltages
        self.switch: tuple[float, float, int] | None = None  # (voltages before the latch, physics steps they hold)

    def sample(self, offset_ns: int) -> tuple[int, int]:
        """The counts a SYNC ``offset_ns`` after the boundary latches (before the drives latch its command)."""
        plant = self.plant
        if not offset_ns:
            return plant.encoder_counts()  # type: ignore[no-any-return]
        held = round(offset_ns * self._substeps / self._period_ns)
        if held:
            v_l, v_r = self._voltages()
            self.switch = (v_l, v_r, held)
        return plant.encoder_counts_at(offset_ns * 1e-9)  # type: ignore[no-any-return]

    def step(self) -> None:
        """One period with the drives' voltages (after a switch, its first steps with those before it)."""
        switch = self.switch
        if switch is None:
            self.plant.step(*self._voltages())
        else:
            self.switch = None
            self.plant.step_switching(switch[0], switch[1], *self._voltages(), switch[2])

    def save(self) -> tuple[Any, tuple[float, float, int] | None]:
        return self.plant.save(), self.switch

    def restore(self, state: tuple[Any, tuple[float, float, int] | None]) -> None:
        self.plant.restore(state[0])
        self.switch = state[1]
