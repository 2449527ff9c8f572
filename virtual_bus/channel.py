"""One CAN bus of the hub: routing, bit-rate emulation with arbitration, fault injection.

A :class:`Channel` is given its limits (:class:`ChannelLimits`), a :class:`Clock` and a fault
script; it knows nothing of sockets or of the hub.  Its receivers are anything with the
:class:`Receiver` methods (the hub's client sessions, or a test's recorder).

Routing: a frame reaches every receiver on the bus except its sender -- a Linux raw CAN
socket does not receive its own frames, so socketcand does not echo either.

Bus model: each frame costs its worst-case stuffed length
(:func:`spray_hil.bus_load.frame_bits_worst_case`; a remote frame has no data field).  With
``emulate_bitrate`` the bus transmits one frame at a time for its bit time.  When the wire
falls free, the pending frame with the lowest arbitration id wins it, as on CAN: base id
first, and at equal base id a standard frame beats an extended one (SRR/IDE are recessive).
A frame already on the wire always finishes.  Each sender's own frames leave in the order
it sent them (a Linux CAN node's transmit queue is FIFO), so only a sender's head frame
competes: a client flooding a high id delays its own later frames, never another sender's
lower id by more than the one frame on the wire.  A sender with ``tx_queue_frames`` pending
is paused (its TCP back-pressure is the full transmit queue) and resumed at half of that.
Bit times are integer nanoseconds rounded up, and each frame starts when the previous one
ended on the bus clock, not when a late timer fired, so the average rate stays exact.

Output: what one read or one timer callback puts on the bus reaches each binary receiver as one
batch (:meth:`Channel.begin_batch`), which it writes at once; a direct bus (no emulation, no bus
faults) skips the frame objects altogether (:meth:`Channel.forward_records`).

Faults (:mod:`spray_hil.virtual_bus.faults`, times = the clock's nanoseconds since the hub
started) apply as a frame leaves the wire: bus-off suppresses it (no bus bits), a drop loses
it (its bits still count), latency delays it (delivery stays FIFO), duplicates follow the
original, reordering holds a frame back behind later ones; injected error frames go to every
receiver.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from pydantic import Field

from spray_hil.config import Frozen
from spray_hil.frames import CanFrame
from spray_hil.virtual_bus import fastlink
from spray_hil.virtual_bus.codec import NS_PER_S, format_error, format_frame
from spray_hil.virtual_bus.frame_bits import WIRE_BITS, accepts, arbitration_key, fast_record, id_word, send_stamp, wire_bits
from spray_hil.virtual_bus.faults import ERROR_CLASSES, FaultInjector, FaultScript

__all__ = ["CHANNEL_KEYS", "FAULT_KEYS", "Channel", "ChannelLimits", "Clock", "Receiver",
           "arbitration_key", "fast_record", "wire_bits"]

CHANNEL_KEYS = ("frames_in", "frames_routed", "frames_out", "error_frames_out", "bus_bits")
FAULT_KEYS = ("dropped", "duplicated", "delayed", "reordered", "error_frames",
              "bus_off_suppressed", "bus_off_episodes")


class ChannelLimits(Frozen):
    """What a bus is: its bit rate, whether transmission takes that long, a sender's queue."""

    bitrate_bps: int = Field(1_000_000, ge=1)
    emulate_bitrate: bool = False
    tx_queue_frames: int = Field(64, ge=2)


class Clock(Protocol):
    """Time for a channel: nanoseconds since the hub started, timers, and the wall clock."""

    def now_ns(self) -> int: ...

    def wall_ns(self) -> int: ...

    def call_at_ns(self, t_ns: int, callback: Callable[..., None], *args: Any) -> None: ...


class Receiver(Protocol):
    """A client on a bus.  ``enqueue`` returns False when the frame was dropped (queue full).

    ``binary`` receivers get :mod:`~spray_hil.virtual_bus.fastlink` records, the others
    socketcand lines; each encoding is made at most once per routed frame.
    """

    binary: bool
    filters: tuple[tuple[int, int], ...]  # (id word, mask) acceptance filters; () takes every frame

    def enqueue(self, line: bytes, data_len: int, error: bool = False) -> bool: ...

    def enqueue_records(self, records: list[bytes], data_lens: list[int]) -> int:
        """Binary receivers only: several records at once, bounded as ``enqueue``; how many were queued."""
        ...

    def pause_reading(self) -> None: ...

    def resume_reading(self) -> None: ...


_VERDICTS_KEPT = 4096  # id words whose filter verdict a receiver's cache keeps


@dataclass(slots=True)
class _Tx:
    """One frame travelling the bus: ``dlc`` is the wire DLC (requested length for RTR)."""

    frame: CanFrame
    dlc: int
    sender: Receiver | None
    arrival_ns: int = 0
    #: wire emulation: when the frame's last bit left the emulated wire (hub clock); its stamp then
    wire_end_ns: int | None = None
    bits: int = field(init=False)

    def __post_init__(self) -> None:
        self.bits = wire_bits(self.frame)


class Channel:
    """One bus: its receivers, optional wire emulation and its fault pipeline."""

    def __init__(self, name: str, limits: ChannelLimits, clock: Clock,
                 faults: FaultScript | None = None) -> None:
        self.name, self.limits, self.clock = name, limits, clock
        self.receivers: dict[Receiver, None] = {}  # insertion-ordered set
        self.c = dict.fromkeys(CHANNEL_KEYS, 0)
        self.faults = dict.fromkeys(FAULT_KEYS, 0)
        self.inj = FaultInjector(faults, name) if faults is not None and faults.has_bus_faults else None
        self.delayed: deque[tuple[int, _Tx]] = deque()
        self.last_due_ns = 0
        self.held: list[list[Any]] = []  # [frames still to pass, deadline_ns, tx]
        self.pending: dict[Receiver, deque[_Tx]] = {}
        self.paused: set[Receiver] = set()
        self.backlog = 0
        self.on_wire: _Tx | None = None
        self.bus_free_ns = 0
        self.closed = False
        self.batch: dict[Receiver, tuple[list[bytes], list[int]]] | None = None
        #: per filtered receiver: (its filters, id word -> accepted), the verdicts of the records fast path
        self._accepted: dict[Receiver, tuple[tuple[tuple[int, int], ...], dict[int, bool]]] = {}
        #: while a client's read is routed (:meth:`hold_nodes`): in-process nodes to serve once it is
        self.deferred: list[Callable[[], None]] | None = None
        self._end_of_frame = self._batched(self._deliver_due)  # type: ignore[method-assign]
        self._release_delayed = self._batched(self._release_delayed_now)  # type: ignore[method-assign]
        self._release_held = self._batched(self._release_held_now)  # type: ignore[method-assign]
        if self.inj is not None:
            self._schedule_fault_timers(self.inj)

    # -- membership -----------------------------------------------------------------
    def join(self, receiver: Receiver) -> None:
        self.receivers[receiver] = None

    def leave(self, receiver: Receiver) -> None:
        self.receivers.pop(receiver, None)
        self.paused.discard(receiver)
        self._accepted.pop(receiver, None)

    def close(self) -> None:
        """Stop the wire and the fault timers (their callbacks then do nothing)."""
        self.closed = True

    # -- transmission -------------------------------------------------------------
    def transmit(self, frame: CanFrame, dlc: int, sender: Receiver | None) -> None:
        """A frame sent by ``sender`` (None: the hub itself); counted in ``frames_in``."""
        self.c["frames_in"] += 1
        tx = _Tx(frame, dlc, sender)
        if not self.limits.emulate_bitrate:
            self._on_bus(tx)
            return
        now_ns = self.clock.now_ns()
        # a client's send stamp (frame.timestamp_ns) is when it reached its CAN controller: a late
        # turn of the hub's loop must not start the frame on the wire later than that
        wall_ns = self.clock.wall_ns()
        sent_ns = send_stamp(frame.timestamp_ns, wall_ns)
        tx.arrival_ns = now_ns if sent_ns is None else now_ns - (wall_ns - sent_ns)
        queue = self.pending.setdefault(sender, deque())  # type: ignore[arg-type]
        queue.append(tx)
        self.backlog += 1
        if sender is not None and len(queue) >= self.limits.tx_queue_frames and sender not in self.paused:
            self.paused.add(sender)
            sender.pause_reading()
        if self.on_wire is None:
            self._start_next(max(self.bus_free_ns, tx.arrival_ns))
            self._arm()

    def _arm(self) -> None:
        """One timer for the end of the frame on the wire."""
        if self.on_wire is not None:
            self.clock.call_at_ns(self.bus_free_ns, self._end_of_frame)

    def _start_next(self, free_ns: int) -> None:
        """Arbitrate among the head frames pending when the wire fell free at ``free_ns``."""
        if not self.backlog or self.closed:
            return
        start_ns = max(free_ns, min(q[0].arrival_ns for q in self.pending.values()))
        sender = min((s for s, q in self.pending.items() if q[0].arrival_ns <= start_ns),
                     key=lambda s: arbitration_key(self.pending[s][0].frame))
        queue = self.pending[sender]
        tx = queue.popleft()
        self.backlog -= 1
        if not queue:
            del self.pending[sender]
        self.on_wire = tx
        self.bus_free_ns = start_ns - (-tx.bits * NS_PER_S // self.limits.bitrate_bps)

    def _deliver_due(self) -> None:
        """Deliver every frame whose wire time has passed by now, in bus order, then arm one timer.

        A late timer (a busy loop, a loaded machine) thus costs one callback, and the frames
        behind it are not each held for a timer of their own.
        """
        now = self.clock.now_ns()
        while (tx := self.on_wire) is not None and not self.closed and self.bus_free_ns <= now:
            self.on_wire = None
            tx.wire_end_ns = self.bus_free_ns
            sender = tx.sender
            if sender in self.paused and len(self.pending.get(sender, ())) <= self.limits.tx_queue_frames // 2:
                self.paused.discard(sender)
                sender.resume_reading()  # type: ignore[union-attr]
            self._on_bus(tx)
            if self.on_wire is None:
                self._start_next(self.bus_free_ns)
        if not self.closed:
            self._arm()

    def _on_bus(self, tx: _Tx) -> None:
        inj = self.inj
        if inj is None:
            self.c["bus_bits"] += tx.bits
            self._fanout(tx)
            return
        t_ns = self.clock.now_ns()
        if inj.in_bus_off(t_ns):
            self.faults["bus_off_suppressed"] += 1
            return
        self.c["bus_bits"] += tx.bits  # a corrupted (dropped) frame used the wire too
        fate = inj.fate(tx.frame.arbitration_id, tx.frame.is_extended_id, t_ns)
        if fate.dropped:
            self.faults["dropped"] += 1
            return
        self.faults["duplicated"] += fate.duplicated
        for delay_ns in fate.delays_ns:
            self.faults["delayed"] += delay_ns > 0
            if delay_ns > 0:
                tx.wire_end_ns = None  # a delayed frame is stamped when it is finally delivered
            due_ns = max(t_ns + delay_ns, self.last_due_ns)  # delivery stays FIFO
            if due_ns <= t_ns and not self.delayed:
                self._fanout(tx)
                continue
            self.last_due_ns = due_ns
            self.delayed.append((due_ns, tx))
            if len(self.delayed) == 1:
                self.clock.call_at_ns(due_ns, self._release_delayed)

    def _release_delayed_now(self) -> None:
        now = self.clock.now_ns()
        while self.delayed and self.delayed[0][0] <= now:
            self._fanout(self.delayed.popleft()[1])
        if self.delayed:
            self.clock.call_at_ns(self.delayed[0][0], self._release_delayed)

    def _fanout(self, tx: _Tx) -> None:
        if self.inj is not None and self.inj.reorder_rules:
            now = self.clock.now_ns()
            hold = self.inj.reorder(tx.frame.arbitration_id, tx.frame.is_extended_id, now)
            if hold is not None:
                self.faults["reordered"] += 1
                self.held.append([hold[0], now + hold[1], tx])
                self.clock.call_at_ns(now + hold[1], self._release_held)
                return
            self._emit(tx)
            for entry in self.held:
                entry[0] -= 1
            self._release_held_now()
            return
        self._emit(tx)

    def _release_held_now(self) -> None:
        now = self.clock.now_ns()
        due = [h for h in self.held if h[0] <= 0 or h[1] <= now]
        self.held = [h for h in self.held if not (h[0] <= 0 or h[1] <= now)]
        for _, _, tx in due:
            self._emit(tx)

    def _forward_filtered(self, receiver: Receiver, records: list[tuple[int, int, int, bytes]],
                          out: list[bytes], lens: list[int], stamps: list[int]) -> None:
        filters = receiver.filters
        cached = self._accepted.get(receiver)
        if cached is None or cached[0] is not filters:  # new filters (or a new receiver): judge afresh
            cached = self._accepted[receiver] = (filters, {})
        verdicts = cached[1]
        keep = []
        for i, rec in enumerate(records):
            ok = verdicts.get(rec[0])
            if ok is None:
                ok = accepts(filters, rec[0])
                if len(verdicts) < _VERDICTS_KEPT:  # bounded: a client sweeping every id must not grow it
                    verdicts[rec[0]] = ok
            if ok:
                keep.append(i)
        if not keep:
            return
        if receiver.binary:
            self.c["frames_out"] += receiver.enqueue_records([out[i] for i in keep], [lens[i] for i in keep])
            return
        for i in keep:
            raw_id, dlc, _ts, data = records[i]
            if receiver.enqueue(format_frame(fastlink.frame_of(raw_id, dlc, 0, data), stamps[i], dlc), lens[i]):
                self.c["frames_out"] += 1

    # -- batches: the frames of one read or one timer callback, one write per binary receiver
    def begin_batch(self) -> None:
        """Collect binary receivers' records until :meth:`end_batch` (not nested)."""
        self.batch = {}

    def end_batch(self) -> None:
        """Hand each binary receiver the records of the batch at once (it writes them now)."""
        batch, self.batch = self.batch, None
        for receiver, (records, lens) in (batch or {}).items():
            self.c["frames_out"] += receiver.enqueue_records(records, lens)

    # -- in-process nodes (virtual_bus/attached.py): served at the end of the read that fed them
    def hold_nodes(self) -> None:
        """Until :meth:`release_nodes`, an in-process node handed frames defers its turn here (not nested).

        Why: the node then runs right after the read that routed its frames to every receiver (a
        SYNC reaches them all before the feedback it causes), in the same turn of the event loop,
        instead of one loop turn later (a ``call_soon`` and another pass through the selector).
        """
        self.deferred = []

    def release_nodes(self) -> None:
        """Serve the nodes deferred since :meth:`hold_nodes`, in the order their frames came."""
        deferred, self.deferred = self.deferred, None
        for serve in deferred or ():
            serve()

    def _batched(self, callback: Callable[..., None]) -> Callable[..., None]:
        def run(*args: Any) -> None:
            if self.batch is not None:  # already inside one (a read's batch)
                callback(*args)
                return
            self.begin_batch()
            try:
                callback(*args)
            finally:
                self.end_batch()
        return run

    def _emit(self, tx: _Tx) -> None:
        self.c["frames_routed"] += 1
        frame, n, t_ns = tx.frame, len(tx.frame.data), self.clock.wall_ns()
        if tx.wire_end_ns is not None:  # the emulated wire's time, not this (possibly late) callback's
            t_ns -= max(0, self.clock.now_ns() - tx.wire_end_ns)
        line = record = None
        batch = self.batch
        word: int | None = None
        for receiver in list(self.receivers):
            if receiver is tx.sender:
                continue
            if receiver.filters:
                if word is None:
                    word = id_word(frame)
                if not accepts(receiver.filters, word):
                    continue
            if receiver.binary:
                if record is None:
                    record = fastlink.pack_fields(frame.arbitration_id, frame.data, frame.is_extended_id,
                                                  frame.is_remote_frame, False, t_ns, tx.dlc)
                if batch is not None:
                    records, lens = batch.setdefault(receiver, ([], []))
                    records.append(record)
                    lens.append(n)
                    continue
                payload = record
            else:
                if line is None:
                    line = format_frame(frame, t_ns, tx.dlc)
                payload = line
            if receiver.enqueue(payload, n):
                self.c["frames_out"] += 1

    @property
    def direct(self) -> bool:
        """Frames go straight to the receivers (no wire emulation, no bus faults): the records fast path."""
        return not self.limits.emulate_bitrate and self.inj is None

    def forward_records(self, records: list[tuple[int, int, int, bytes]], sender: Receiver) -> int:
        """Records of ``sender`` on a :attr:`direct` bus, counted and routed as :meth:`transmit` would.

        The caller has checked each ``(id_word, dlc, _, data)`` (dlc <= 8, no error flag, an 11-bit id
        unless extended: :func:`fast_record`). No frame object is made for binary receivers: each
        record is packed once with the hub's stamp and handed over as one batch, which the receiver
        writes at once. Returns the data bytes carried (the sender's ``data_bytes_in``).
        """
        t_ns = self.clock.wall_ns()
        pack = fastlink.RECORD.pack
        out: list[bytes] = []
        lens: list[int] = []
        stamps: list[int] = []
        bits = 0
        for raw_id, dlc, ts, data in records:
            n = 0 if raw_id & fastlink.RTR_FLAG else dlc
            # the sender's stamp where it gave one: on a direct bus the frame is on the wire when it
            # is sent, and a late turn of the hub's loop would otherwise shift a SYNC's sample time
            sent = send_stamp(ts, t_ns)
            stamp = t_ns if sent is None else sent
            out.append(pack(raw_id, dlc, stamp, data[:n]))
            stamps.append(stamp)
            lens.append(n)
            bits += WIRE_BITS[raw_id >> 31][n]
        c = self.c
        c["frames_in"] += len(out)
        c["frames_routed"] += len(out)
        c["bus_bits"] += bits
        lines: list[bytes] | None = None
        for receiver in list(self.receivers):
            if receiver is sender:
                continue
            if receiver.filters:
                self._forward_filtered(receiver, records, out, lens, stamps)
                continue
            if receiver.binary:
                c["frames_out"] += receiver.enqueue_records(out, lens)
                continue
            if lines is None:
                lines = [format_frame(fastlink.frame_of(raw_id, dlc, 0, data), stamp, dlc)
                         for (raw_id, dlc, _ts, data), stamp in zip(records, stamps)]
            for line, n in zip(lines, lens):
                if receiver.enqueue(line, n):
                    c["frames_out"] += 1
        return sum(lens)

    def broadcast_error(self, error_class: int) -> None:
        t_ns = self.clock.wall_ns()
        line = format_error(error_class, t_ns)
        record = fastlink.pack_fields(error_class, bytes(8), False, False, True, t_ns)
        for receiver in list(self.receivers):
            if receiver.enqueue(record if receiver.binary else line, 0, error=True):
                self.c["error_frames_out"] += 1

    # -- fault timers -------------------------------------------------------------
    def _schedule_fault_timers(self, inj: FaultInjector) -> None:
        now = self.clock.now_ns()
        for ep in inj.bus_off_episodes:
            if ep.stop_ns > now:
                self.clock.call_at_ns(max(now, ep.start_ns), self._bus_off_tick, ep, True)
        for rule in inj.error_frames:
            first = inj.next_error_frame_ns(rule, now)
            if first is not None:
                self.clock.call_at_ns(first, self._error_tick, rule)

    def _bus_off_tick(self, ep: Any, first: bool) -> None:
        if self.closed:
            return
        now = self.clock.now_ns()
        if now >= ep.stop_ns:
            self.broadcast_error(ERROR_CLASSES["restarted"])
            return
        self.faults["bus_off_episodes"] += first
        self.broadcast_error(ERROR_CLASSES["bus_off"])
        nxt = min(now + round(ep.error_interval_s * NS_PER_S), ep.stop_ns)
        self.clock.call_at_ns(nxt, self._bus_off_tick, ep, False)

    def _error_tick(self, rule: Any) -> None:
        if self.closed:
            return
        self.faults["error_frames"] += 1
        self.broadcast_error(ERROR_CLASSES[rule.error_class])
        assert self.inj is not None
        nxt = self.inj.next_error_frame_ns(rule, self.clock.now_ns())
        if nxt is not None:
            self.clock.call_at_ns(nxt, self._error_tick, rule)

    def snapshot(self, uptime_s: float) -> dict[str, Any]:
        load = self.c["bus_bits"] / (self.limits.bitrate_bps * uptime_s) if uptime_s > 0 else 0.0
        return {"clients": len(self.receivers), **self.c, "bus_load": load,
                "wire_backlog": self.backlog, "faults": dict(self.faults)}
