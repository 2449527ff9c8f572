"""One bus against an injected clock: routing, bit-rate emulation and arbitration, exactly."""

from __future__ import annotations

import heapq
from collections.abc import Callable
from typing import Any

import pytest

from spray_hil.bus_load import frame_bits_worst_case
from spray_hil.frames import CanFrame
from spray_hil.virtual_bus.channel import Channel, ChannelLimits, arbitration_key, wire_bits
from spray_hil.virtual_bus.codec import parse_received
from spray_hil.virtual_bus.faults import FaultScript

BIT_NS = 1_000  # 1 Mbit/s
FRAME8_NS = 135 * BIT_NS  # a standard 8-byte frame, worst-case stuffing


class FakeClock:
    """Timers fire in time order when the test advances the clock, optionally late."""

    def __init__(self) -> None:
        self.t = 0
        self.timers: list[tuple[int, int, Callable[..., None], tuple[Any, ...]]] = []
        self.seq = 0

    def now_ns(self) -> int:
        return self.t

    def wall_ns(self) -> int:
        return 1_700_000_000_000_000_000 + self.t

    def call_at_ns(self, t_ns: int, callback: Callable[..., None], *args: Any) -> None:
        heapq.heappush(self.timers, (t_ns, self.seq, callback, args))
        self.seq += 1

    def run_until(self, t_ns: int, late: bool = False) -> None:
        """Fire every timer due by ``t_ns``; ``late``: all of them only at ``t_ns`` (a stalled loop)."""
        if late:
            self.t = max(self.t, t_ns)
        while self.timers and self.timers[0][0] <= t_ns:
            due, _, callback, args = heapq.heappop(self.timers)
            self.t = max(self.t, due)
            callback(*args)
        self.t = max(self.t, t_ns)


class Tap:
    """A receiver recording (time, frame, dlc) and the back-pressure calls it gets."""

    binary = False  # socketcand lines
    filters: tuple[tuple[int, int], ...] = ()

    def __init__(self, clock: FakeClock, name: str = "") -> None:
        self.clock, self.name = clock, name
        self.got: list[tuple[int, CanFrame, int]] = []
        self.calls: list[str] = []

    def enqueue(self, line: bytes, data_len: int, error: bool = False) -> bool:
        frame, dlc = parse_received(line)
        self.got.append((self.clock.now_ns(), frame, dlc))
        return True

    def pause_reading(self) -> None:
        self.calls.append("pause")

    def resume_reading(self) -> None:
        self.calls.append("resume")

    def ids(self) -> list[int]:
        return [f.arbitration_id for _, f, _ in self.got]

    def __repr__(self) -> str:
        return f"Tap({self.name})"


def frame(can_id: int, n: int = 8, ext: bool = False) -> CanFrame:
    return CanFrame(can_id, bytes(n), is_extended_id=ext)


def make(emulate: bool = True, tx_queue_frames: int = 64, faults: FaultScript | None = None,
         taps: int = 4) -> tuple[FakeClock, Channel, list[Tap]]:
    clock = FakeClock()
    channel = Channel("can0", ChannelLimits(bitrate_bps=1_000_000, emulate_bitrate=emulate,
                                            tx_queue_frames=tx_queue_frames), clock, faults)
    members = [Tap(clock, str(i)) for i in range(taps)]
    for tap in members:
        channel.join(tap)
    return clock, channel, members


def test_wire_bits_is_the_protocol_formula_and_remote_frames_have_no_data_field() -> None:
    assert [wire_bits(frame(1, n)) for n in (0, 1, 8)] == [frame_bits_worst_case(n) for n in (0, 1, 8)]
    assert wire_bits(frame(1, 8, ext=True)) == frame_bits_worst_case(8, True) == 160
    assert wire_bits(CanFrame(1, b"", is_remote_frame=True)) == frame_bits_worst_case(0) == 55


def test_arbitration_key_lower_id_wins_and_standard_beats_extended_at_equal_base() -> None:
    std_low, std_high = frame(0x100), frame(0x101)
    ext_same_base, ext_lower_base = frame(0x100 << 18, ext=True), frame(0x0FF << 18 | 0x3FFFF, ext=True)
    order = sorted([ext_same_base, std_high, ext_lower_base, std_low], key=arbitration_key)
    assert order == [ext_lower_base, std_low, ext_same_base, std_high]


def test_without_emulation_a_frame_reaches_every_other_receiver_at_once() -> None:
    clock, channel, (a, b, c, d) = make(emulate=False)
    channel.leave(d)
    channel.transmit(frame(0x123, 2), 2, a)
    assert a.got == [] and d.got == []
    assert [(t, f.arbitration_id, f.data) for t, f, _ in b.got] == [(0, 0x123, b"\0\0")] == \
        [(t, f.arbitration_id, f.data) for t, f, _ in c.got]
    assert b.got[0][1].timestamp_ns == clock.wall_ns() // 1000 * 1000
    snap = channel.snapshot(1.0)
    assert (snap["clients"], snap["frames_in"], snap["frames_routed"], snap["frames_out"]) == (3, 1, 1, 2)
    assert snap["bus_bits"] == frame_bits_worst_case(2)


def test_lowest_pending_id_wins_and_the_frame_on_the_wire_finishes() -> None:
    clock, channel, (flooder, control, drive, rx) = make()
    for _ in range(10):
        channel.transmit(frame(0x7F0), 8, flooder)  # the first goes on the idle wire at t=0
    clock.run_until(10_000)
    channel.transmit(frame(0x080, 2), 2, control)  # SYNC, then the two commands
    channel.transmit(frame(0x201, 4), 4, control)
    channel.transmit(frame(0x202, 4), 4, control)
    channel.transmit(frame(0x181), 8, drive)
    clock.run_until(10**9)
    assert rx.ids() == [0x7F0, 0x080, 0x181, 0x201, 0x202] + [0x7F0] * 9
    # Back to back on the bus clock: each frame ends exactly its bit time after the previous one.
    ends = [t for t, _, _ in rx.got]
    bits = [wire_bits(f) for _, f, _ in rx.got]
    assert ends == [sum(bits[:i + 1]) * BIT_NS for i in range(len(bits))]
    assert channel.snapshot(1.0)["wire_backlog"] == 0


def test_a_sender_keeps_its_own_order_while_heads_arbitrate() -> None:
    clock, channel, (x, y, z, rx) = make()
    channel.transmit(frame(0x010), 8, z)  # occupies the wire while the others queue
    channel.transmit(frame(0x300), 8, x)
    channel.transmit(frame(0x100), 8, x)  # behind x's own 0x300, as in a node's FIFO tx queue
    channel.transmit(frame(0x200), 8, y)
    clock.run_until(10**9)
    assert rx.ids() == [0x010, 0x200, 0x300, 0x100]


def test_a_high_id_flood_delays_control_frames_by_at_most_the_frame_on_the_wire() -> None:
    clock, channel, (flooder, control, _, rx) = make(tx_queue_frames=100_000)
    for _ in range(5000):  # ~0.7 s of wire time queued at t=0
        channel.transmit(frame(0x7F0), 8, flooder)
    sent_at: list[int] = []
    for k in range(100):  # a 500 Hz cycle's SYNC and commands, offset so they land mid-frame
        t = k * 2_000_000 + 12_345
        clock.run_until(t)
        sent_at.append(t)
        channel.transmit(frame(0x080, 2), 2, control)
        channel.transmit(frame(0x201, 4), 4, control)
    clock.run_until(10**10)
    control_rx = [(t, f.arbitration_id) for t, f, _ in rx.got if f.arbitration_id != 0x7F0]
    assert [i for _, i in control_rx] == [0x080, 0x201] * 100
    sync_bits, cmd_bits = frame_bits_worst_case(2), frame_bits_worst_case(4)
    for k, t0 in enumerate(sent_at):
        (t_sync, _), (t_cmd, _) = control_rx[2 * k], control_rx[2 * k + 1]
        assert t_sync - t0 <= FRAME8_NS + sync_bits * BIT_NS  # one flood frame on the wire, then SYNC
        assert t_cmd == t_sync + cmd_bits * BIT_NS  # the command follows at once: the flood waits
    assert rx.ids().count(0x7F0) == 5000  # the flood was delayed, not lost


def test_late_timers_keep_the_bus_clock_and_arbitrate_on_it() -> None:
    clock, channel, (a, b, _, rx) = make()
    for i in range(4):
        channel.transmit(frame(0x300 + i), 8, a)
    clock.run_until(FRAME8_NS + 1_000)  # a's first frame ended, its second is on the wire
    channel.transmit(frame(0x100), 8, b)  # pending when a's second frame ends at 2 frame times
    clock.run_until(FRAME8_NS * 20, late=True)  # the loop stalled: every timer fires late
    assert rx.ids() == [0x300, 0x301, 0x100, 0x302, 0x303]
    assert channel.bus_free_ns == 5 * FRAME8_NS  # no time lost to the stall on the bus clock


def test_a_full_transmit_queue_pauses_its_sender_until_half_drained() -> None:
    clock, channel, (a, _, _, rx) = make(tx_queue_frames=4)
    for _ in range(5):  # one on the wire, four pending
        channel.transmit(frame(0x123), 8, a)
    assert a.calls == ["pause"]
    clock.run_until(2 * FRAME8_NS)  # checked as each frame ends: 4, then 3 still pending
    assert a.calls == ["pause"]
    clock.run_until(3 * FRAME8_NS)  # 2 pending: half of the queue
    assert a.calls == ["pause", "resume"]
    clock.run_until(10**9)
    assert len(rx.got) == 5 and a.calls == ["pause", "resume"]


def test_remote_frames_cross_the_wire_with_their_dlc() -> None:
    clock, channel, (a, b, _, _) = make()
    channel.transmit(CanFrame(0x181, b"", is_remote_frame=True), 8, a)
    clock.run_until(10**9)
    ((t, got, dlc),) = b.got
    assert (got.is_remote_frame, got.arbitration_id, dlc, t) == (True, 0x181, 8, 55 * BIT_NS)


@pytest.mark.parametrize("emulate", [False, True])
def test_a_dropping_fault_script_loses_frames_but_counts_their_bits(emulate: bool) -> None:
    script = FaultScript.model_validate({"seed": 1, "drop": [{"probability": 1.0, "ids": {"min": 0x200}}]})
    clock, channel, (a, b, _, _) = make(emulate=emulate, faults=script)
    channel.transmit(frame(0x201, 4), 4, a)
    channel.transmit(frame(0x181), 8, a)
    clock.run_until(10**9)
    assert b.ids() == [0x181]
    snap = channel.snapshot(1.0)
    assert snap["faults"]["dropped"] == 1 and snap["bus_bits"] == frame_bits_worst_case(4) + 135
    channel.close()


def test_a_late_timer_delivers_every_frame_whose_wire_time_passed_in_one_callback() -> None:
    clock, channel, (a, _, _, rx) = make()
    for i in range(5):
        channel.transmit(frame(0x300 + i), 8, a)
    assert clock.seq == 1  # one timer: the end of the frame on the wire
    clock.run_until(3 * FRAME8_NS + FRAME8_NS // 2, late=True)  # the loop woke 3.5 frame times late
    assert rx.ids() == [0x300, 0x301, 0x302]
    assert clock.seq == 2 and len(clock.timers) == 1  # one callback for the three, one timer armed
    assert channel.bus_free_ns == 4 * FRAME8_NS  # the fourth frame ends on the bus clock
    clock.run_until(10**9)
    assert rx.ids() == [0x300 + i for i in range(5)]
    assert [t for t, _, _ in rx.got[3:]] == [4 * FRAME8_NS, 5 * FRAME8_NS]


def test_the_records_path_follows_a_receivers_new_filters() -> None:
    """Filter verdicts are remembered per receiver; new filters are judged afresh, not by the old verdicts."""
    clock, channel, (sender, tap) = make(emulate=False, taps=2)
    records = [(0x181, 8, 0, bytes(8)), (0x7F0, 8, 0, bytes(8)), (0x181, 8, 0, bytes(8))]
    tap.filters = ((0x181, 0x7FF),)
    channel.forward_records(records, sender)
    assert tap.ids() == [0x181, 0x181]
    tap.filters = ((0x7F0, 0x7FF),)
    channel.forward_records(records, sender)
    assert tap.ids() == [0x181, 0x181, 0x7F0]
    channel.leave(tap)
    channel.join(tap)
    tap.filters = ()
    channel.forward_records(records, sender)
    assert tap.ids() == [0x181, 0x181, 0x7F0, 0x181, 0x7F0, 0x181]


def _stamps(tap: Tap) -> list[int]:
    return [f.timestamp_ns for _, f, _ in tap.got]


def test_a_senders_stamp_is_the_frames_time_on_a_direct_bus() -> None:
    """Routed late (the hub's loop was busy), a frame keeps the time its sender stamped; no stamp: the hub's."""
    clock, channel, (sender, tap) = make(emulate=False, taps=2)
    clock.t = 7_000_000
    wall = clock.wall_ns()
    records = [(0x080, 2, wall - 1_500_000, bytes(8)),  # sent 1.5 ms before the hub got to it
               (0x201, 8, 0, bytes(8)),  # python-can's socketcand client cannot stamp
               (0x202, 8, wall + 5_000_000, bytes(8)),  # from the future: not this machine's clock
               (0x203, 8, wall - 2_000_000_000, bytes(8))]  # two seconds old: not this machine's clock
    channel.forward_records(records, sender)
    assert _stamps(tap) == [wall - 1_500_000, wall, wall, wall]


def test_under_emulation_a_frame_is_stamped_at_its_end_on_the_wire_and_starts_at_its_send_stamp() -> None:
    clock, channel, (a, _, _, rx) = make()
    base = clock.wall_ns()  # wall time of hub time 0
    clock.t = 50_000
    # sent 30 µs before the hub read it: it starts on the (idle) wire then
    channel.transmit(CanFrame(0x300, bytes(8), timestamp_ns=base + 20_000), 8, a)
    channel.transmit(frame(0x301), 8, a)  # unstamped: queued behind it
    clock.run_until(10 * FRAME8_NS, late=True)  # the hub's loop stalled: both delivered in one late callback
    assert [t for t, _, _ in rx.got] == [10 * FRAME8_NS] * 2
    assert _stamps(rx) == [base + 20_000 + FRAME8_NS, base + 20_000 + 2 * FRAME8_NS]
