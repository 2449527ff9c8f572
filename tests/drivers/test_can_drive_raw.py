"""CanDrivePair over a bus with the raw-frame fast path: the same protocol, taps in arrival order.

The bus here is a small python-can bus that answers like the drives, deterministically, so that
a heartbeat arriving in the same read as the feedbacks (left for the next cycle) can be forced.
"""

from __future__ import annotations

from typing import Any

import can

from spray_hil.drivers.base import WheelCommand
from spray_hil.drivers.can_drive import CanDrivePair
from spray_hil.drivers.transport import supports_raw
from spray_hil.frames import CanFrame, RawFrame
from spray_hil.protocol import (DriveState, Feedback, FaultFlags, Heartbeat, ProtocolConfig, decode, encode_feedback,
                                encode_heartbeat)

P = ProtocolConfig()


def _raw(frame: CanFrame) -> RawFrame:
    return (frame.arbitration_id, len(frame.data), 0, frame.data.ljust(8, b"\0"))


class RawDrives(can.BusABC):
    """Answers every SYNC with both feedbacks, and a heartbeat of node 1 behind them every 3rd SYNC."""

    def __init__(self) -> None:
        self.channel_info = "raw drives"
        self.pending: list[RawFrame] = [_raw(encode_heartbeat(Heartbeat(n, DriveState.ENABLED, FaultFlags.NONE, 0,
                                                                        None, 0, 100 + n), P)) for n in P.node_ids]
        self.sent: list[tuple[int, bytes]] = []
        self.hb = 0
        super().__init__(channel="raw")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise AssertionError("the raw path must not build can.Message")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        raise AssertionError("the raw path must not call recv()")

    def send_raw(self, frames: Any) -> None:
        for can_id, data in frames:
            self.sent.append((can_id, bytes(data)))
            if can_id == P.sync_id:
                for n in P.node_ids:
                    self.pending.append(_raw(encode_feedback(Feedback(n, data[0], 1000 + data[0], 0.5,
                                                                      DriveState.ENABLED, True, False), P)))
                if data[0] % 3 == 0:
                    self.hb += 1
                    self.pending.append(_raw(encode_heartbeat(Heartbeat(1, DriveState.ENABLED, FaultFlags.NONE, 0,
                                                                        None, self.hb % 256, 101), P)))

    def recv_raw(self, timeout: float | None) -> list[RawFrame]:
        out, self.pending = self.pending, []
        return out


def test_the_raw_path_runs_the_protocol_and_taps_frames_as_they_arrive() -> None:
    bus = RawDrives()
    assert supports_raw(bus)
    taps: list[tuple[str, CanFrame]] = []
    clock = iter(range(1_000, 10**9, 1_000))
    pair = CanDrivePair(bus, P, on_frame=lambda d, f: taps.append((d, f)), clock_ns=lambda: next(clock))
    with pair:
        for k in range(1, 13):
            fb = pair.cycle(WheelCommand(1.5, -1.5), k, 1_000_000_000)
            assert fb.cycle == k and fb.raw_counts == (1000 + k, 1000 + k)
        assert pair.session(1) == 101 and pair.session(2) == 102
    # commands carry the drives' sessions and consecutive alive counters
    cmds = [decode(CanFrame(i, d), P) for i, d in bus.sent if i == P.command_id(1)]
    assert [c.session for c in cmds] == [101] * 12 and [c.alive for c in cmds] == list(range(12))
    # every frame is tapped once, in the order it was sent or arrived, with non-decreasing stamps
    assert len([t for t in taps if t[0] == "tx"]) == len(bus.sent)
    stamps = [f.timestamp_ns for _, f in taps]
    assert stamps == sorted(stamps)
    hb_taps = [i for i, (d, f) in enumerate(taps) if d == "rx" and f.arbitration_id == P.heartbeat_id(1)]
    assert len(hb_taps) == 1 + 4  # the boot heartbeat and one behind every 3rd SYNC


def _run(bus: RawDrives, **taps: Any) -> None:
    clock = iter(range(1_000, 10**9, 1_000))
    with CanDrivePair(bus, P, clock_ns=lambda: next(clock), **taps) as pair:
        for k in range(1, 10):
            pair.cycle(WheelCommand(0.5 * k, -1.0), k, 1_000_000_000)


def test_the_batch_tap_sees_the_frames_the_frame_tap_sees_in_the_same_order() -> None:
    one: list[tuple[str, int, bytes, int]] = []
    _run(RawDrives(), on_frame=lambda d, f: one.append((d, f.arbitration_id, f.data, f.timestamp_ns)))
    batches: list[tuple[str, int, list[RawFrame]]] = []
    other: list[tuple[str, CanFrame]] = []
    _run(RawDrives(), on_frames=lambda d, t, frames: batches.append((d, t, list(frames))),
         on_frame=lambda d, f: other.append((d, f)))
    flat = [(d, ident, data[:dlc], t) for d, t, frames in batches for ident, dlc, _bus, data in frames]
    # the cycle path leaves nothing to the frame tap but what the startup's frame-at-a-time reads
    # took (the boot heartbeats, awaited before the first command)
    assert [(d, f.arbitration_id, f.data, f.timestamp_ns) for d, f in other] == one[:2]
    assert [f.arbitration_id for _, f in other] == [P.heartbeat_id(n) for n in P.node_ids]
    assert flat == one[2:]
    assert len(flat) >= 9 * 5
    assert all(len(frames) == 3 for d, _, frames in batches if d == "tx")  # a cycle's frames out: one call


class OddFrames(RawDrives):
    """Puts an extended frame, a frame with 9 data bytes and a second copy of a feedback into one answer."""

    def send_raw(self, frames: Any) -> None:
        super().send_raw(frames)
        if any(can_id == P.sync_id for can_id, _ in frames):
            feedbacks = [f for f in self.pending if f[0] == P.feedback_id(1)]
            self.pending[1:1] = [(0x8000_0000 | 0x1234567, 2, 0, bytes(8)), (0x321, 9, 0, bytes(8)), feedbacks[-1]]


def test_odd_frames_in_a_batch_are_booked_as_frame_at_a_time_and_the_cycle_completes() -> None:
    batches: list[tuple[str, list[RawFrame]]] = []
    clock = iter(range(1_000, 10**9, 1_000))
    bus = OddFrames()
    with CanDrivePair(bus, P, clock_ns=lambda: next(clock),
                      on_frames=lambda d, t, frames: batches.append((d, list(frames)))) as pair:
        for k in range(1, 4):
            fb = pair.cycle(WheelCommand(1.0, 1.0), k, 1_000_000_000)
            assert fb.raw_counts == (1000 + k, 1000 + k)
        rejected = pair.health().rejected
    assert rejected["invalid_frame"] == 3  # the 9-byte frame, once a cycle
    assert rejected["duplicate_feedback"] == 3
    assert rejected["extended_id"] == 3  # the extended frame, refused by the reference decoder
    rx = [f for d, frames in batches if d == "rx" for f in frames]
    assert sum(1 for f in rx if f[0] & 0x8000_0000) == 3  # the taps see the extended frame ...
    assert not any(f[1] > 8 for f in rx)  # ... never the one classical CAN cannot carry
