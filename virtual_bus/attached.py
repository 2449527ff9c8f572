"""Drives on the hub's own bus: a node that lives in the hub's process and runs on its event loop.

Why: on a small computer every process wake-up and every socket hop costs tens of
microseconds of CPU and of latency. With the virtual drives as a separate client of the
hub, one control cycle crosses two round trips (controller → hub → drives → hub →
controller) and wakes three processes; attached here it crosses one (controller → hub with
its drives → controller) and wakes two. The bus is the same bus: the drives see every frame
routed on their channel except their own, their frames go through the channel's routing,
bit-rate emulation and fault injection like any client's, sniffers see all of it, and the
stats count them. The drive code is the same object too (:class:`~spray_hil.virtual_bus.
drive_sim.VirtualDrives`): it is pushed the frames of each turn (``serve_raw_batch``) and
ticked (``housekeeping_if_due``) by the loop instead of pulling frames from a python-can bus.

:class:`LocalPort` is both sides of that attachment: for the channel it is a
:class:`~spray_hil.virtual_bus.channel.Receiver` (binary records in), for the drives it is
their python-can bus (``send`` puts a frame on the channel). Everything runs on the hub's
loop thread; frames routed to the port are handed to the node once the read that brought them
has been routed to every receiver (:meth:`~spray_hil.virtual_bus.channel.Channel.hold_nodes`), or
one loop iteration later when they come from a timer, so a SYNC reaches every receiver before
the feedback it causes.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable, Iterable
from typing import Any, Protocol

import can

from spray_hil.drivers.transport import message_to_frame
from spray_hil.errors import BusError, FrameError
from spray_hil.frames import STD_ID_MAX, CanFrame, RawFrame
from spray_hil.virtual_bus.channel import Channel
from spray_hil.virtual_bus.fastlink import RECORD

__all__ = ["AttachedNode", "LocalPort"]

log = logging.getLogger(__name__)


class AttachedNode(Protocol):
    """What runs on a :class:`LocalPort`: the virtual drives' push surface.

    ``serve_raw_batch`` gets every frame routed to the node since its last turn, as
    :data:`~spray_hil.frames.RawFrame` tuples; ``housekeeping_if_due`` serves its timers.
    """

    def serve_raw_batch(self, frames: list[RawFrame], now_ns: int) -> None: ...

    def housekeeping_if_due(self, now_ns: int) -> None: ...


class LocalPort(can.BusABC):
    """A node's attachment to one channel of an in-process hub (see the module docstring).

    Built unattached (so the node can be built around it first, off the loop), then
    :meth:`attach`\\ ed on the loop thread. ``tick_s`` is how often the node's timers
    (watchdog, heartbeats, free-running physics) are served between frames.
    ``clock_ns`` stamps received frames, as the node's own clock.
    """

    binary = True  # the channel hands it 24-byte records

    def __init__(self, channel_name: str, *, tick_s: float = 0.005,
                 clock_ns: Callable[[], int] = time.monotonic_ns,
                 filters: Iterable[tuple[int, int]] = ()) -> None:
        self._acceptance: tuple[tuple[int, int], ...] = tuple((int(w), int(m)) for w, m in filters)
        self.channel_info = f"in-process port on {channel_name}"
        self.channel_name = channel_name
        self._tick_s = tick_s
        self._clock = clock_ns
        self._channel: Channel | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._node: AttachedNode | None = None
        self._pending: list[bytes] = []
        self._scheduled = False
        self._tick: asyncio.TimerHandle | None = None
        self._closed = False
        self.errors = 0  # node exceptions caught on the loop (logged): the bus must survive a node bug
        super().__init__(channel=channel_name)

    @property  # type: ignore[override]  # python-can's is its own software filters; the channel reads this one
    def filters(self) -> tuple[tuple[int, int], ...]:
        """(id word, mask) acceptance filters, as the channel applies them to any receiver; none:
        every frame routed on the channel (the drives sort out what is theirs)."""
        return self._acceptance

    # ---------------------------------------------------------------- lifecycle (loop thread)
    def attach(self, channel: Channel, node: AttachedNode) -> None:
        if self._closed:
            raise BusError(f"{self.channel_info}: attach after close")
        self._channel, self._node = channel, node
        self._loop = asyncio.get_running_loop()
        channel.join(self)
        self._tick = self._loop.call_later(self._tick_s, self._on_tick)

    def detach(self) -> None:
        if self._tick is not None:
            self._tick.cancel()
            self._tick = None
        if self._channel is not None:
            self._channel.leave(self)
        self._channel = self._node = None

    # ---------------------------------------------------------------- the channel's Receiver
    def enqueue(self, line: bytes, data_len: int, error: bool = False) -> bool:
        return self.enqueue_records([line], [data_len]) == 1

    def enqueue_records(self, records: list[bytes], data_lens: list[int]) -> int:
        if self._node is None:
            return 0
        self._pending.extend(records)
        if not self._scheduled:  # one turn of the node for everything routed before it runs
            self._scheduled = True
            deferred = self._channel.deferred if self._channel is not None else None
            if deferred is not None:  # a client's read: once it is routed to every receiver
                deferred.append(self._deliver)
            else:  # a timer's frames (emulated wire, faults) or an ASCII client's: next loop turn
                assert self._loop is not None
                self._loop.call_soon(self._deliver)
        return len(records)

    def pause_reading(self) -> None:
        """Nothing to hold back: a node on the bus itself has no transmit queue the channel could fill."""

    def resume_reading(self) -> None:
        """See :meth:`pause_reading`."""

    def _deliver(self) -> None:
        self._scheduled = False
        records, self._pending = self._pending, []
        node = self._node
        if node is None:
            return
        now = self._clock()
        unpack = RECORD.unpack
        self._guarded(node.serve_raw_batch, [unpack(record) for record in records], now)
        self._guarded(node.housekeeping_if_due, now)

    def _on_tick(self) -> None:
        node, loop = self._node, self._loop
        if node is None or loop is None:
            return
        if self._pending:
            # after a stall of this process the timer can come before the frames that arrived
            # meanwhile: they are taken first, or a watchdog would judge commands already here as missing
            self._deliver()
        else:
            self._guarded(node.housekeeping_if_due, self._clock())
        self._tick = loop.call_later(self._tick_s, self._on_tick)

    def _guarded(self, call: Callable[..., None], *args: Any) -> None:
        try:
            call(*args)
        except Exception:  # noqa: BLE001 - one node bug must not take the hub's loop down
            self.errors += 1
            log.exception("%s: the attached node failed", self.channel_info)

    # ---------------------------------------------------------------- the node's python-can bus
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        channel = self._channel
        if channel is None or self._closed:
            raise can.CanOperationError(f"{self.channel_info}: not attached")
        try:
            frame = message_to_frame(msg, 0)
        except FrameError as exc:
            raise can.CanOperationError(f"{self.channel_info}: {exc}") from exc
        channel.transmit(frame, msg.dlc if msg.is_remote_frame else len(frame.data), self)

    def send_raw(self, frames: Iterable[tuple[int, bytes]]) -> None:
        """The raw-frame fast path (:class:`~spray_hil.drivers.transport.SupportsRawFrames`): standard data frames.

        On a direct bus (no wire emulation, no bus faults) they go out as records, written to
        each client at once; otherwise each takes the channel's checked path.
        """
        channel = self._channel
        if channel is None or self._closed:
            raise can.CanOperationError(f"{self.channel_info}: not attached")
        batch = list(frames)
        for can_id, data in batch:
            if not 0 <= can_id <= STD_ID_MAX or len(data) > 8:
                raise can.CanOperationError(f"{self.channel_info}: send_raw takes 11-bit data frames, "
                                            f"got 0x{can_id:X} with {len(data)} bytes")
        if channel.direct:
            channel.forward_records([(can_id, len(data), 0, data) for can_id, data in batch], self)
            return
        for can_id, data in batch:
            channel.transmit(CanFrame(can_id, data), len(data), self)

    def recv_raw(self, timeout: float | None) -> list[RawFrame]:
        raise can.CanOperationError(f"{self.channel_info}: frames are pushed to the attached node, not received")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        raise can.CanOperationError(f"{self.channel_info}: frames are pushed to the attached node, not received")

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        super().shutdown()

    @property
    def closed(self) -> bool:
        return self._closed

    def link_dead_reason(self) -> str | None:
        return "the in-process port was closed" if self._closed else None
