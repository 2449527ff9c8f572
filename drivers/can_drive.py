"""The drive pair over any python-can bus (SocketCAN, socketcand, virtual)."""

from __future__ import annotations

import threading
import time
from collections import Counter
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
from spray_hil.drivers.transport import (
    TransportConfig,
    batched,
    frame_to_message,
    link_dead_reason,
    message_to_frame,
    open_bus,
)
from spray_hil.errors import BusError, FrameError, TimeoutError_
from spray_hil.frames import CanFrame
from spray_hil.protocol import (
    ALIVE_MODULUS,
    SYNC_MODULUS,
    BROADCAST_NODE,
    Feedback,
    FrameRejected,
    Heartbeat,
    NmtCommand,
    NmtCommandCode,
    ProtocolConfig,
    RejectReason,
    Sync,
    VoltageCommand,
    decode,
    encode_command,
    encode_nmt,
    encode_sync,
)

#: ``on_frame(direction, frame)`` with direction "tx" or "rx"; called synchronously.
FrameTap = Callable[[str, CanFrame], None]

_NMT_FOR_ACTION = {
    DriveAction.ENABLE: NmtCommandCode.ENABLE,
    DriveAction.DISABLE: NmtCommandCode.DISABLE,
    DriveAction.CLEAR_FAULT: NmtCommandCode.CLEAR_FAULT,
    DriveAction.ESTOP: NmtCommandCode.ESTOP,
}


_LATE_READS = 32  # frames read after the deadline before a feedback counts as missing


class CanDrivePair(DrivePair):
    """Left and right drive on one CAN bus, spoken to with :mod:`spray_hil.protocol`.

    ``bus`` is any python-can bus; with ``owns_bus`` (default) :meth:`close`
    shuts it down. ``clock_ns`` stamps frames and measures timeouts.
    ``on_frame`` sees every frame sent ("tx") and received ("rx").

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
        clock_ns: Callable[[], int] = time.monotonic_ns,
        heartbeat_timeout_ns: int = 500_000_000,
        owns_bus: bool = True,
        poll_slice_ns: int = 20_000_000,
    ) -> None:
        super().__init__(protocol.counts_width_bits)
        if heartbeat_timeout_ns <= 0 or poll_slice_ns <= 0:
            raise ValueError(f"heartbeat_timeout_ns ({heartbeat_timeout_ns}) and poll_slice_ns ({poll_slice_ns}) must be > 0")
        self._bus = bus
        self._protocol = protocol
        self._tap = on_frame
        self._clock = clock_ns
        self._hb_timeout_ns = heartbeat_timeout_ns
        self._owns_bus = owns_bus
        self._poll_slice_ns = poll_slice_ns
        self._nodes = protocol.node_ids
        self._alive = {node: ALIVE_MODULUS - 1 for node in self._nodes}  # first command carries 0
        self._send_lock = threading.Lock()  # estop() may come from another thread than cycle()
        self._lock = threading.Lock()  # guards the health bookkeeping below
        self._heartbeats: dict[int, tuple[Heartbeat, int]] = {}
        self._feedback_rx_ns: dict[int, int] = {}
        self._rejected: Counter[str] = Counter()
        self._timeouts = 0
        self._cycles = 0
        self._link_error: str | None = None

    @classmethod
    def open(cls, *, transport: TransportConfig, protocol: ProtocolConfig, **options: Any) -> CanDrivePair:
        bus = open_bus(transport)
        try:
            return cls(bus, protocol, owns_bus=True, **options)
        except Exception:
            bus.shutdown()
            raise

    @property
    def protocol(self) -> ProtocolConfig:
        return self._protocol

    # ----------------------------------------------------------- backend
    def _control(self, action: DriveAction) -> None:
        code = _NMT_FOR_ACTION[action]
        # e-stop is one broadcast frame (fastest, reaches every node); the rest address our two nodes only
        targets = (BROADCAST_NODE,) if action is DriveAction.ESTOP else self._nodes
        for node in targets:
            self._send(encode_nmt(NmtCommand(code, node), self._protocol, self._clock()))

    def _exchange(self, command: WheelCommand | None, cycle_index: int, timeout_ns: int) -> RawWheelFeedback:
        start_ns = self._clock()
        deadline_ns = start_ns + timeout_ns
        self._raise_if_link_down()
        frames: list[CanFrame] = []
        if command is not None:
            alive = dict(self._alive)
            for node, volts in zip(self._nodes, (command.left_v, command.right_v), strict=True):
                alive[node] = (alive[node] + 1) % ALIVE_MODULUS
                msg = VoltageCommand(node, volts, command.enable, alive[node])
                frames.append(encode_command(msg, self._protocol, self._clock()))
            self._alive = alive  # only after both encoded: a rejected voltage sends nothing
        echo = cycle_index % SYNC_MODULUS
        sync_sent_ns = self._clock()
        frames.append(encode_sync(Sync(echo), self._protocol, sync_sent_ns))
        with batched(self._bus):  # commands, then SYNC: one write where the bus allows it
            for frame in frames:
                self._send(frame)

        got: dict[int, Feedback] = {}
        received_ns = sync_sent_ns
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
            if frame is not None and self._absorb(frame, echo, got):
                received_ns = frame.timestamp_ns

        missing = [node for node in self._nodes if node not in got]
        if missing:
            with self._lock:
                self._timeouts += 1
            self._check_link()
            names = ", ".join(f"{side} (node {n})" for side, n in zip(("left", "right"), self._nodes) if n in missing)
            raise TimeoutError_(
                f"cycle {cycle_index}: no feedback from {names} within {timeout_ns / 1e6:.3f} ms of SYNC {echo}"
            )
        left, right = (got[node] for node in self._nodes)
        with self._lock:
            self._cycles += 1
            flags = tuple(int(self._heartbeats[n][0].faults) if n in self._heartbeats else 0 for n in self._nodes)
        return RawWheelFeedback(
            cycle=cycle_index,
            raw_counts=(left.counts_raw, right.counts_raw),
            current_a=(left.current_a, right.current_a),
            drive_state=(left.state, right.state),
            fault_flags=(flags[0], flags[1]),
            cmd_fresh=(left.cmd_fresh, right.cmd_fresh),
            sync_sent_ns=sync_sent_ns,
            received_ns=received_ns,
        )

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
    def _absorb(self, frame: CanFrame, echo: int, got: dict[int, Feedback]) -> bool:
        """Book one received frame; True if it is a new feedback for this cycle."""
        try:
            msg = decode(frame, self._protocol)
        except FrameRejected as exc:
            with self._lock:
                self._rejected[str(exc.reason)] += 1
            return False
        if isinstance(msg, Heartbeat):
            with self._lock:
                self._heartbeats[msg.node_id] = (msg, frame.timestamp_ns)
        elif isinstance(msg, Feedback):
            if msg.cycle_echo != echo:
                reason = "stale_feedback"
            elif msg.node_id in got:
                reason = "duplicate_feedback"
            else:
                got[msg.node_id] = msg
                with self._lock:
                    self._feedback_rx_ns[msg.node_id] = frame.timestamp_ns
                return True
            with self._lock:
                self._rejected[reason] += 1
        return False  # our own commands/SYNC/NMT (echo or another master) need nothing

    def _send(self, frame: CanFrame) -> None:
        try:
            with self._send_lock:
                self._bus.send(frame_to_message(frame))
        except (can.CanError, OSError) as exc:
            self._mark_down(f"send failed: {exc}")
            raise BusError(f"sending {frame} on {self._bus.channel_info}: {exc}") from exc
        if self._tap is not None:
            self._tap("tx", frame)

    def _recv(self, timeout_ns: int) -> CanFrame | None:
        self._check_link()
        try:
            msg = self._bus.recv(timeout=min(timeout_ns, self._poll_slice_ns) / 1e9)
        except (can.CanError, OSError) as exc:
            self._mark_down(f"receive failed: {exc}")
            raise BusError(f"receiving on {self._bus.channel_info}: {exc}") from exc
        if msg is None:
            self._check_link()
            return None
        try:
            frame = message_to_frame(msg, self._clock())
        except FrameError:
            with self._lock:
                self._rejected[str(RejectReason.INVALID_FRAME)] += 1
            return None
        if self._tap is not None:
            self._tap("rx", frame)
        return frame

    def _check_link(self) -> None:
        # socketcand's recv() returns None on EOF as on a timeout: ask the socket itself
        dead = link_dead_reason(self._bus)
        if dead is not None:
            self._mark_down(dead)
            self._raise_if_link_down()

    def _mark_down(self, reason: str) -> None:
        with self._lock:
            if self._link_error is None:
                self._link_error = reason

    def _raise_if_link_down(self) -> None:
        if self._link_error is not None:
            raise BusError(f"CAN link on {self._bus.channel_info} is down: {self._link_error}")
