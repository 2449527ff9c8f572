"""The drive pair over any python-can bus (SocketCAN, socketcand, virtual).

Sessions (docs/protocol.md, "Freshness"): every command and addressed NMT
frame carries the target drive's current session, which the driver learns
from the drive's heartbeats. An accepted NMT frame makes the drive open the
next session and announce it at once in a heartbeat, which is also this
driver's acknowledgement: ``enable()``/``disable()``/``clear_fault()`` return
when both drives have announced a new session, resend once the drive's own
heartbeats show the frame was lost, and raise ``TimeoutError_`` for a drive
that stays silent. E-stop needs no session and never waits.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from types import MappingProxyType
from typing import Any

import can

from spray_hil.drivers.base import (
    DriveAction,
    DriveHealth,
    DrivePair,
    NodeHealth,
    RawWheelFeedback,
    WheelCommand,
)
from spray_hil.drivers.can_bus_io import CanBusIO, FrameTap, RawFramesTap
from spray_hil.drivers.transport import TransportConfig, clock_pair, open_bus, supports_bounded_read, supports_raw
from spray_hil.errors import BusError, TimeoutError_
from spray_hil.frames import MAX_DLC, STD_ID_MAX, CanFrame, bus_arrival_ns
from spray_hil.raw_codec import FeedbackFields, RawMasterCodec
from spray_hil.protocol import (
    ALIVE_MODULUS,
    HEARTBEAT_COUNTER_MODULUS,
    SYNC_MODULUS,
    BROADCAST_NODE,
    DriveState,
    Feedback,
    FrameRejected,
    Heartbeat,
    NmtCommand,
    NmtCommandCode,
    ProtocolConfig,
    encode_nmt,
)

_NMT_FOR_ACTION = {
    DriveAction.ENABLE: NmtCommandCode.ENABLE,
    DriveAction.DISABLE: NmtCommandCode.DISABLE,
    DriveAction.CLEAR_FAULT: NmtCommandCode.CLEAR_FAULT,
    DriveAction.ESTOP: NmtCommandCode.ESTOP,
}


_LATE_READS = 32  # frames read after the deadline before a feedback counts as missing
# how far before its SYNC's send a feedback's mapped arrival may seem to lie and still be its answer
# (the wall-to-monotonic mapping's error); an answer to an earlier SYNC is a period or more older
_STAMP_TOLERANCE_NS = 100_000
_NMT_ATTEMPTS = 3  # sends of one NMT frame before a drive that keeps its session counts as not answering
_FIRST_HEARTBEAT_WAITS = 3  # heartbeat timeouts to wait for the very first heartbeat (the sessions)
_HB_REORDER_WINDOW = 3  # a heartbeat this many counts behind the newest is an old one delivered late
_STATE = 4  # FeedbackFields' drive state


def listen_filters(protocol: ProtocolConfig) -> list[dict[str, Any]]:
    """python-can filters for the frames a master takes from its drives: their feedback and heartbeats (11-bit)."""
    ids = [protocol.feedback_id(n) for n in protocol.node_ids] + [protocol.heartbeat_id(n) for n in protocol.node_ids]
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]


def drive_acceptance_filters(protocol: ProtocolConfig) -> list[dict[str, Any]]:
    """python-can filters of a drive's CAN controller: NMT, SYNC and the drives' command ids.

    The low 11 bits of the id only, whatever the frame's kind: a 29-bit, remote or malformed frame
    aimed at a drive's id still reaches its firmware, which rejects and counts it (the safety
    diagnostics); traffic on every other id — another device, a flood — never costs it anything,
    as on a drive whose controller filters in hardware. The virtual drives' bus takes them
    (``drive-sim``: the hub's filters, the attached port's).
    """
    ids = [protocol.nmt_id, protocol.sync_id, *(protocol.command_id(n) for n in protocol.node_ids)]
    return [{"can_id": i, "can_mask": 0x7FF} for i in ids]


class CanDrivePair(CanBusIO, DrivePair):
    """Left and right drive on one CAN bus, spoken to with :mod:`spray_hil.protocol`.

    ``bus`` is any python-can bus; with ``owns_bus`` (default) :meth:`close`
    shuts it down. ``clock_ns`` stamps frames and measures timeouts.
    ``on_frame`` sees every frame sent ("tx") and received ("rx"). On a bus with the raw-frame
    fast path, ``on_frames`` (if given) sees a cycle's frames instead, a batch in one call: no
    ``CanFrame`` per frame on the cycle's path (the frames and their order are the same).

    ``heartbeat_period_ns`` is the drives' configured heartbeat period
    (``hil.drive_logic.heartbeat_period_ns``); a drive counts as silent, and an
    NMT frame as unanswered, after ``heartbeat_timeout_ns``, by default 1.5
    periods, so this driver alone notices a silent drive within that bound.

    ``poll_slice_ns`` bounds each blocking receive: python-can's ``BusABC.recv``
    re-polls internally until its timeout, and the socketcand client's poll
    returns at once on a closed connection, so an unbounded ``recv`` would spin
    for the whole cycle timeout on a dead hub. Between slices the link is
    checked; a frame still ends a slice immediately.
    """

    def __init__(
        self,
        bus: can.BusABC,
        protocol: ProtocolConfig,
        *,
        on_frame: FrameTap | None = None,
        on_frames: RawFramesTap | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        heartbeat_period_ns: int = 100_000_000,
        heartbeat_timeout_ns: int | None = None,
        owns_bus: bool = True,
        poll_slice_ns: int = 20_000_000,
    ) -> None:
        super().__init__(protocol.counts_width_bits)
        if heartbeat_timeout_ns is None:
            heartbeat_timeout_ns = int(1.5 * heartbeat_period_ns)
        for name, value in (("heartbeat_period_ns", heartbeat_period_ns), ("heartbeat_timeout_ns", heartbeat_timeout_ns),
                            ("poll_slice_ns", poll_slice_ns)):
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"CanDrivePair: {name} must be a positive int of nanoseconds, got {value!r}")
        self._bus = bus
        self._protocol = protocol
        self._codec = RawMasterCodec(protocol)  # the reference codec's frames and errors, cheaper per cycle
        self._tap = on_frame
        self._raw_tap = on_frames
        self._clock = clock_ns
        self._hb_timeout_ns = heartbeat_timeout_ns
        self._owns_bus = owns_bus
        self._poll_slice_ns = poll_slice_ns
        self._nodes = protocol.node_ids
        self._alive = {node: ALIVE_MODULUS - 1 for node in self._nodes}  # first command carries 0
        self._send_lock = threading.Lock()  # estop() may come from another thread than cycle()
        self._lock = threading.Lock()  # guards the health bookkeeping below
        self._heartbeats: dict[int, tuple[Heartbeat, int]] = {}
        self._sessions: dict[int, int] = {}  # node -> session of its newest heartbeat (read without the lock)
        self._feedback_rx_ns: dict[int, int] = {}
        self._rejected: Counter[str] = Counter()
        self._timeouts = 0
        self._cycles = 0
        self._link_error: str | None = None
        # buses with the raw-frame fast path (the hub's sprayhub link) skip python-can's
        # per-frame Message; a batch read at once is handed out frame by frame from here
        self._raw = supports_raw(bus)
        self._bounded = self._raw and supports_bounded_read(bus)
        self._rx: deque[tuple[CanFrame, int]] = deque()  # with each frame's arrival (see _arrival_ns)
        # the bus's own receive stamps (wall clock) mean something on the driver's clock only
        # when that is the machine's monotonic clock (a test's fake clock: read times instead)
        self._bus_stamps = clock_ns is time.monotonic_ns
        self._arrival_ns = 0  # the arrival of the frame _recv returned last (bus stamp mapped, else read time)
        self._sync_sent = (-1, 0)  # (cycle, when) of the SYNC sent last
        self._read_ns: dict[int, int] = {}  # node -> when the feedback taken last was read (to _feedback_rx_ns)

    @classmethod
    def open(cls, *, transport: TransportConfig, protocol: ProtocolConfig, **options: Any) -> CanDrivePair:
        """The pair on a bus of its own, filtered to what the drives send it (feedback, heartbeats).

        A flood on any other id then never reaches this process (docs/protocol.md).
        """
        bus = open_bus(transport, listen_filters(protocol))
        try:
            return cls(bus, protocol, owns_bus=True, **options)
        except Exception:
            bus.shutdown()
            raise

    @property
    def protocol(self) -> ProtocolConfig:
        return self._protocol

    @property
    def heartbeat_timeout_ns(self) -> int:
        return self._hb_timeout_ns

    def session(self, node_id: int) -> int | None:
        """The session ``node_id`` announced last (None before its first heartbeat)."""
        with self._lock:
            hb = self._heartbeats.get(node_id)
        return None if hb is None else hb[0].session

    # ----------------------------------------------------------- backend
    def _control(self, action: DriveAction) -> None:
        code = _NMT_FOR_ACTION[action]
        if action is DriveAction.ESTOP:
            # one broadcast frame (fastest, reaches every node) that needs no session: it must always work
            self._send(encode_nmt(NmtCommand(code, BROADCAST_NODE), self._protocol, self._clock()))
            return
        self._raise_if_link_down()
        # a driver opened between two heartbeats learns the sessions from the next one; a loaded
        # machine may deliver it late, and a first NMT frame is no safety deadline
        self._await_sessions(self._nodes, self._clock() + _FIRST_HEARTBEAT_WAITS * self._hb_timeout_ns,
                             f"{code.name} not sent")
        pending: tuple[int, ...] = self._nodes
        for attempt in range(1, _NMT_ATTEMPTS + 1):
            sent = {node: self.session(node) for node in pending}
            for node, session in sent.items():
                assert session is not None
                self._send(encode_nmt(NmtCommand(code, node, session), self._protocol, self._clock()))
            pending = tuple(self._await_acks(sent, self._clock() + self._hb_timeout_ns))
            if not pending:
                return
            if attempt == _NMT_ATTEMPTS:
                raise TimeoutError_(
                    f"{self._names(pending)} did not acknowledge {code.name} after {_NMT_ATTEMPTS} attempts "
                    f"(no new session announced within {self._hb_timeout_ns / 1e6:.0f} ms each)"
                )

    def _await_acks(self, sent: dict[int, int | None], deadline_ns: int) -> dict[int, int | None]:
        """Read until each node announces a session other than the one its NMT frame carried.

        Returns the nodes still unanswered (to resend to). A heartbeat that still shows the old session after the
        frame went out does not end the wait: it may have been sent just before
        the frame arrived; the drive's acknowledgement follows it.
        """
        waiting = dict(sent)
        while waiting and self._clock() < deadline_ns:
            frame = self._recv(deadline_ns - self._clock())
            if frame is not None:
                self._absorb(frame, -1, {})
            for node in list(waiting):
                now = self.session(node)
                if now is not None and now != sent[node]:
                    del waiting[node]
        return waiting

    def _await_sessions(self, nodes: tuple[int, ...], deadline_ns: int, what: str) -> None:
        """Block until every node in ``nodes`` has announced a session (one heartbeat)."""
        while True:
            unknown = tuple(node for node in nodes if self.session(node) is None)
            if not unknown:
                return
            remaining = deadline_ns - self._clock()
            if remaining <= 0:
                raise TimeoutError_(
                    f"no heartbeat from {self._names(unknown)}: "
                    f"its session is unknown, {what}"
                )
            frame = self._recv(remaining)
            if frame is not None:
                self._absorb(frame, -1, {})

    def _names(self, nodes: Any) -> str:
        return ", ".join(f"{side} drive (node {n})" for side, n in zip(("left", "right"), self._nodes) if n in nodes)

    def _now_ns(self) -> int:
        return self._clock()

    def _send_cycle(self, command: WheelCommand | None, cycle_index: int) -> None:
        start_ns = self._clock()
        self._raise_if_link_down()
        frames: list[tuple[int, bytes]] = []
        codec = self._codec
        if command is not None:
            sessions = self._sessions
            if len(sessions) < len(self._nodes):  # a heartbeat not yet heard: wait for it (boundedly)
                self._await_sessions(self._nodes, start_ns + _FIRST_HEARTBEAT_WAITS * self._hb_timeout_ns,
                                     f"cycle {cycle_index}: no command sent")
            alive = self._alive.copy()
            for node, volts in zip(self._nodes, (command.left_v, command.right_v), strict=True):
                alive[node] = (alive[node] + 1) % ALIVE_MODULUS
                frames.append(codec.command_raw(node, volts, command.enable, alive[node], sessions[node]))
            self._alive = alive  # only after both encoded: a rejected voltage sends nothing
        frames.append(codec.sync_raw(cycle_index % SYNC_MODULUS))
        sync_sent_ns = self._clock()
        # commands, then SYNC: one write where the bus allows it
        if self._raw:
            self._send_raw(frames, sync_sent_ns)
        else:
            self._send_all([CanFrame(ident, data, timestamp_ns=sync_sent_ns) for ident, data in frames])
        self._sync_sent = (cycle_index, sync_sent_ns)

    def _collect(self, cycle_index: int, timeout_ns: int) -> RawWheelFeedback:
        deadline_ns = self._clock() + timeout_ns
        self._raise_if_link_down()
        sent_index, sync_sent_ns = self._sync_sent
        if sent_index != cycle_index:
            raise ValueError(f"collect({cycle_index}): the SYNC sent last was cycle {sent_index}'s")
        echo = cycle_index % SYNC_MODULUS
        got: dict[int, FeedbackFields] = {}
        if self._raw:
            received_ns = self._gather_raw(echo, got, sync_sent_ns, deadline_ns)
        else:
            received_ns = self._gather(echo, got, sync_sent_ns, deadline_ns)
        # a drive announces a fault in a heartbeat sent before the feedback that shows it; should that
        # heartbeat come late (reordered), wait for it within the cycle's deadline, so that the flags
        # reported with the FAULT say why
        if DriveState.FAULT in [fb[_STATE] for fb in got.values()]:
            while self._clock() < deadline_ns and any(
                fb[_STATE] is DriveState.FAULT and not self._fault_announced(node) for node, fb in got.items()
            ):
                frame = self._recv(deadline_ns - self._clock())
                if frame is not None:
                    self._absorb(frame, echo, got, sync_sent_ns)

        if len(got) < len(self._nodes):
            missing = [node for node in self._nodes if node not in got]
            with self._lock:
                self._timeouts += 1
                for node in got:  # a drive that did answer is not silent (health's feedback age)
                    self._feedback_rx_ns[node] = self._read_ns[node]
            self._check_link()
            names = ", ".join(f"{side} (node {n})" for side, n in zip(("left", "right"), self._nodes) if n in missing)
            raise TimeoutError_(
                f"cycle {cycle_index}: no feedback from {names} within {timeout_ns / 1e6:.3f} ms of SYNC {echo}"
            )
        node_l, node_r = self._nodes
        _, _, counts_l, current_l, state_l, fresh_l, _ = got[node_l]
        _, _, counts_r, current_r, state_r, fresh_r, _ = got[node_r]
        heartbeats = self._heartbeats  # written (under the lock) only by the thread that runs the cycles: this one
        hb_l, hb_r = heartbeats.get(node_l), heartbeats.get(node_r)
        read_ns = self._read_ns
        with self._lock:
            self._cycles += 1
            self._feedback_rx_ns[node_l] = read_ns[node_l]
            self._feedback_rx_ns[node_r] = read_ns[node_r]
        return RawWheelFeedback(
            cycle_index, (counts_l, counts_r), (current_l, current_r), (state_l, state_r),
            (0 if hb_l is None else int(hb_l[0].faults), 0 if hb_r is None else int(hb_r[0].faults)),
            (fresh_l, fresh_r), sync_sent_ns, received_ns,
        )

    def _gather(self, echo: int, got: dict[int, FeedbackFields], sent_ns: int, deadline_ns: int) -> int:
        """:meth:`_collect`'s reads, a frame at a time; returns when the last feedback arrived (at least ``sent_ns``)."""
        received_ns = sent_ns
        late_reads = 0
        while len(got) < len(self._nodes):
            remaining_ns = deadline_ns - self._clock()
            if remaining_ns <= 0:
                # a stall of this process may have let the deadline pass with the answer already
                # waiting in the socket: take what is buffered (boundedly: a flood must not hold
                # the cycle) before declaring it missing
                late_reads += 1
                frame = self._recv(1) if late_reads <= _LATE_READS else None
                if frame is None:
                    break
            else:
                frame = self._recv(remaining_ns)
            if frame is not None and self._absorb(frame, echo, got, sent_ns):
                received_ns = max(self._arrival_ns, received_ns)
        return received_ns

    def _gather_raw(self, echo: int, got: dict[int, FeedbackFields], sent_ns: int, deadline_ns: int) -> int:
        """:meth:`_gather` on a raw-frame bus: a whole batch per read, each feedback decoded from its bytes.

        What the frame-at-a-time path does, without a ``CanFrame``, a message or a lock per frame; any
        other frame (a heartbeat, something invalid) takes :meth:`_absorb` as there. The whole batch
        is booked: nothing waits in the driver for the next cycle.
        """
        received_ns = sent_ns
        while self._rx and len(got) < len(self._nodes):  # left by a frame-at-a-time read (an NMT wait)
            frame, self._arrival_ns = self._rx.popleft()
            if self._absorb(frame, echo, got, sent_ns):
                received_ns = max(self._arrival_ns, received_ns)
        late_reads = 0
        decode, earliest_ns, take = self._codec.feedback_raw, sent_ns - _STAMP_TOLERANCE_NS, self._take_feedback
        while len(got) < len(self._nodes):
            remaining_ns = deadline_ns - self._clock()
            if remaining_ns <= 0:
                # past the deadline: what is buffered (a stall of ours), boundedly (see _gather)
                if late_reads >= _LATE_READS:
                    break
                remaining_ns = 1
            # as many frames as answers are missing (where the bus reads a frame per system call)
            batch = self._read_batch(remaining_ns, len(self._nodes) - len(got))
            if not batch:
                if remaining_ns == 1:
                    break
                continue
            if remaining_ns == 1:
                late_reads += len(batch)
            now = self._clock()
            mono, wall = clock_pair() if self._bus_stamps else (now, 0)
            plain = True
            for id_word, dlc, ts, data in batch:
                fields = decode(id_word, dlc, data)
                arrival = bus_arrival_ns(ts, mono, wall) if wall else now
                if fields is None:
                    if id_word > STD_ID_MAX or not 0 <= dlc <= MAX_DLC:
                        plain = False
                    frame = self._frame_of(id_word, dlc, data, now)
                    if frame is None:
                        continue
                    self._arrival_ns = arrival
                    if self._absorb(frame, echo, got, sent_ns):
                        received_ns = max(arrival, received_ns)
                    continue
                if take(fields, echo, got, arrival, earliest_ns, now) and arrival > received_ns:
                    received_ns = arrival
            self._tap_rx(batch, now, plain)
        return received_ns

    def _health(self) -> DriveHealth:
        now = self._clock()
        with self._lock:
            nodes = []
            for node in self._nodes:
                hb = self._heartbeats.get(node)
                fb_ns = self._feedback_rx_ns.get(node)
                age = None if hb is None else now - hb[1]
                nodes.append(
                    NodeHealth(
                        node_id=node,
                        last_heartbeat=None if hb is None else hb[0],
                        heartbeat_age_ns=age,
                        heartbeat_alive=age is not None and age <= self._hb_timeout_ns,
                        feedback_age_ns=None if fb_ns is None else now - fb_ns,
                    )
                )
            return DriveHealth(
                link_up=self._link_error is None and not self.closed,
                nodes=(nodes[0], nodes[1]),
                rejected=MappingProxyType(dict(self._rejected)),
                timeouts=self._timeouts,
                cycles=self._cycles,
                link_error=self._link_error,
            )

    def _shutdown(self) -> None:
        if not self._owns_bus:
            return
        try:
            self._bus.shutdown()
        except (can.CanError, OSError) as exc:
            raise BusError(f"shutting down {self._bus.channel_info}: {exc}") from exc

    # ----------------------------------------------------------- helpers
    def _fault_announced(self, node: int) -> bool:
        """False while a heartbeat producer's latest heartbeat does not yet show its FAULT with flags."""
        with self._lock:
            hb = self._heartbeats.get(node)
        # a node never heard from announces nothing: nothing to wait for
        return hb is None or (hb[0].state is DriveState.FAULT and bool(hb[0].faults))

    def _absorb(self, frame: CanFrame, echo: int, got: dict[int, FeedbackFields], sent_ns: int = 0) -> bool:
        """Book one received frame; True if it is a new feedback for this cycle.

        A feedback on the bus before ``sent_ns`` (its SYNC's send) answers an earlier SYNC with the
        same counter (the warm-up's, or one 256 cycles back): stale, however its echo reads.
        """
        try:
            msg = self._codec.decode(frame)
        except FrameRejected as exc:
            with self._lock:
                self._rejected[str(exc.reason)] += 1
            return False
        if isinstance(msg, Feedback):
            return self._take_feedback((msg.node_id, msg.cycle_echo, msg.counts_raw, msg.current_a, msg.state,
                                        msg.cmd_fresh, msg.current_clipped), echo, got, self._arrival_ns,
                                       sent_ns - _STAMP_TOLERANCE_NS, frame.timestamp_ns)
        if isinstance(msg, Heartbeat):
            with self._lock:
                last = self._heartbeats.get(msg.node_id)
                step = None if last is None else (msg.counter - last[0].counter) % HEARTBEAT_COUNTER_MODULUS
                if step == 0:
                    self._rejected["duplicate_heartbeat"] += 1
                elif step is not None and step >= HEARTBEAT_COUNTER_MODULUS - _HB_REORDER_WINDOW:
                    # an older heartbeat overtaken on the bus: its session may already be spent
                    self._rejected["stale_heartbeat"] += 1
                else:
                    self._heartbeats[msg.node_id] = (msg, frame.timestamp_ns)
                    self._sessions[msg.node_id] = msg.session
        return False  # our own commands/SYNC/NMT (echo or another master) need nothing

    def _take_feedback(self, fields: FeedbackFields, echo: int, got: dict[int, FeedbackFields], arrival_ns: int,
                       earliest_ns: int, read_ns: int) -> bool:
        """Book a feedback into ``got`` if it answers this SYNC: its echo, the first from its node, on the
        bus no earlier than ``earliest_ns``; else count it as a duplicate or stale. True if booked."""
        node = fields[0]
        if fields[1] == echo and node not in got and arrival_ns >= earliest_ns:
            got[node] = fields
            self._read_ns[node] = read_ns  # to _feedback_rx_ns with the cycle (_collect)
            return True
        with self._lock:
            self._rejected["duplicate_feedback" if fields[1] == echo and node in got else "stale_feedback"] += 1
        return False
