"""The CAN link half of :class:`~spray_hil.drivers.can_drive.CanDrivePair`: frames to and from its python-can bus.

Sending and receiving (a frame at a time through python-can's ``Message``, or a batch on a bus
with the raw-frame fast path), the frame taps, and the link's health: a failed read or write
marks the link down once, with its reason, and every later call raises :class:`BusError`. The
protocol half (sessions, NMT, the cycle's answers) is in ``can_drive.py``; this half knows CAN
frames, not what they mean.
"""

from __future__ import annotations

import threading
from collections import Counter, deque
from collections.abc import Callable, Sequence

import can

from spray_hil.drivers.transport import arrival_ns, batched, clock_pair, frame_to_message, link_dead_reason, message_to_frame
from spray_hil.errors import BusError, FrameError
from spray_hil.frames import CanFrame, RawFrame, bus_arrival_ns
from spray_hil.protocol import RejectReason

#: ``on_frame(direction, frame)`` with direction "tx" or "rx"; called synchronously.
FrameTap = Callable[[str, CanFrame], None]
#: ``on_frames(direction, timestamp_ns, frames)``: frames sent or read together, as
#: :data:`~spray_hil.frames.RawFrame` tuples (``FlightRecorder.log_raw_frames``); called synchronously
RawFramesTap = Callable[[str, int, Sequence[RawFrame]], None]


class CanBusIO:
    """Frames on the pair's bus; mixed into :class:`~spray_hil.drivers.can_drive.CanDrivePair`, which sets these up."""

    _bus: can.BusABC
    _raw: bool  # the bus has the raw-frame fast path (send_raw / recv_raw)
    _bounded: bool  # ... and reads that stop after a number of frames (recv_raw_upto)
    _tap: FrameTap | None
    _raw_tap: RawFramesTap | None
    _clock: Callable[[], int]
    _poll_slice_ns: int
    _send_lock: threading.Lock
    _lock: threading.Lock  # guards _rejected and _link_error
    _rejected: Counter[str]
    _link_error: str | None
    _rx: deque[tuple[CanFrame, int]]
    _bus_stamps: bool
    _arrival_ns: int

    def _read_batch(self, timeout_ns: int, wanted: int = 0) -> list[RawFrame]:
        """One ``recv_raw`` of up to ``timeout_ns`` (bounded by the poll slice); [] on a timeout.

        ``wanted``: the frames the caller still waits for; a bus that reads a frame per system call
        stops after that many (:class:`~spray_hil.drivers.transport.SupportsBoundedRead`), 0: all queued.
        """
        self._raise_if_link_down()
        timeout_s = min(timeout_ns, self._poll_slice_ns) / 1e9
        try:
            if wanted and self._bounded:
                batch: list[RawFrame] = self._bus.recv_raw_upto(timeout_s, wanted)  # type: ignore[attr-defined]
            else:
                batch = self._bus.recv_raw(timeout_s)  # type: ignore[attr-defined]
        except (can.CanError, OSError) as exc:
            self._mark_down(f"receive failed: {exc}")
            raise BusError(f"receiving on {self._bus.channel_info}: {exc}") from exc
        if not batch:
            self._check_link()
        return batch

    def _tap_rx(self, batch: list[RawFrame], now: int, plain: bool) -> None:
        """The taps' view of a batch read at ``now``: ``on_frames`` once, or ``on_frame`` a frame each.

        Only frames classical CAN can carry are seen (an invalid one is counted, as on the
        frame-at-a-time path); ``plain``: the batch holds standard data frames only.
        """
        raw_tap, tap = self._raw_tap, self._tap
        if raw_tap is not None and plain:
            raw_tap("rx", now, batch)
            return
        if raw_tap is None and tap is None:
            return
        valid: list[RawFrame] = []
        for raw in batch:
            try:
                frame = CanFrame.from_raw(raw[0], raw[1], raw[3], now)
            except FrameError:
                continue
            if raw_tap is not None:
                valid.append(raw)
            elif tap is not None:
                tap("rx", frame)
        if raw_tap is not None and valid:
            raw_tap("rx", now, valid)

    def _send_all(self, frames: list[CanFrame]) -> None:
        """Frames in order, in one write where the bus batches (python-can buses without the raw path)."""
        with batched(self._bus):
            for frame in frames:
                self._send(frame)

    def _send_raw(self, frames: list[tuple[int, bytes]], sent_ns: int) -> None:
        """A cycle's frames ``(id, payload)`` in one write on a raw-frame bus; the taps see them stamped ``sent_ns``."""
        try:
            with self._send_lock:
                self._bus.send_raw(frames)  # type: ignore[attr-defined]
        except (can.CanError, OSError) as exc:
            self._mark_down(f"send failed: {exc}")
            sent = ", ".join(str(CanFrame(ident, data)) for ident, data in frames)
            raise BusError(f"sending {sent} on {self._bus.channel_info}: {exc}") from exc
        if self._raw_tap is not None:
            self._raw_tap("tx", sent_ns, [(ident, len(data), 0, data) for ident, data in frames])
        elif self._tap is not None:
            for ident, data in frames:
                self._tap("tx", CanFrame(ident, data, timestamp_ns=sent_ns))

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
        # a dead link shows as an error from recv() or, on socketcand, as a None that is then
        # checked below; asking the socket before every read would cost a syscall per frame
        self._raise_if_link_down()
        if self._raw:
            return self._recv_raw(timeout_ns)
        try:
            msg = self._bus.recv(timeout=min(timeout_ns, self._poll_slice_ns) / 1e9)
        except (can.CanError, OSError) as exc:
            self._mark_down(f"receive failed: {exc}")
            raise BusError(f"receiving on {self._bus.channel_info}: {exc}") from exc
        if msg is None:
            self._check_link()
            return None
        now = self._clock()
        try:
            frame = message_to_frame(msg, now)
        except FrameError:
            with self._lock:
                self._rejected[str(RejectReason.INVALID_FRAME)] += 1
            return None
        self._arrival_ns = arrival_ns(round(msg.timestamp * 1e9)) if self._bus_stamps else now
        if self._tap is not None:
            self._tap("rx", frame)
        return frame

    def _frame_of(self, id_word: int, dlc: int, data: bytes, now: int) -> CanFrame | None:
        """The frame of a raw one read at ``now``; None, counted as invalid, for one classical CAN cannot carry."""
        try:
            return CanFrame.from_raw(id_word, dlc, data, now)
        except FrameError:
            with self._lock:
                self._rejected[str(RejectReason.INVALID_FRAME)] += 1
            return None

    def _recv_raw(self, timeout_ns: int) -> CanFrame | None:
        if not self._rx:
            batch = self._read_batch(timeout_ns)
            if not batch:
                return None
            now, tap = self._clock(), self._tap
            mono, wall = clock_pair() if self._bus_stamps else (now, 0)
            for id_word, dlc, ts, data in batch:
                frame = self._frame_of(id_word, dlc, data, now)
                if frame is None:
                    continue
                # seen (and stamped) when read: a frame left for the next cycle must not be
                # recorded after that cycle's SYNC, with a time before it; its arrival on the
                # bus is kept beside it (the SYNC→feedback latency)
                if tap is not None:
                    tap("rx", frame)
                self._rx.append((frame, bus_arrival_ns(ts, mono, wall) if wall else now))
            if not self._rx:
                return None
        frame, self._arrival_ns = self._rx.popleft()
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
