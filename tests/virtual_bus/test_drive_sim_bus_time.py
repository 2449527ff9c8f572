"""Real-time drives latch their encoders at a SYNC's time on the bus, not at their handling of it.

A python-can ``virtual`` bus carries the drives' answers; SYNCs are handed to the endpoint as the
raw fast path gets them (records with the bus's CLOCK_REALTIME stamp), on an injected clock, so
that "the drive's process handled this SYNC 0.7 periods late" is exact.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import can
import pytest

from spray_hil.config import Config, load_builtin_config
from spray_hil.protocol import Sync, encode_sync
from spray_hil.virtual_bus.drive_sim import VirtualDrives
from spray_hil.frames import MAX_STAMP_AGE_NS
from spray_hil.virtual_bus.serving import bus_time_ns

T0 = 5_000_000_000


class _Clock:
    def __init__(self) -> None:
        self.t = T0

    def __call__(self) -> int:
        return self.t


@pytest.fixture
def cfg() -> Config:
    return load_builtin_config("asr")


@pytest.fixture
def drives(cfg: Config) -> Iterator[tuple[VirtualDrives, _Clock]]:
    clock = _Clock()
    bus = can.Bus(interface="virtual", channel="bus-time", receive_own_messages=False)
    d = VirtualDrives(bus, cfg, "straight", cfg.hil.protocol, cfg.hil.drive_logic, "realtime", clock_ns=clock)
    yield d, clock
    d.close()


def _sync(d: VirtualDrives, clock: _Clock, k: int, handled_ns: int, on_bus_ns: int | None) -> None:
    """SYNC ``k`` handled at ``handled_ns`` on the drive's clock; it was on the bus at ``on_bus_ns`` (None: no stamp)."""
    frame = encode_sync(Sync(k % 256), d._protocol)
    clock.t = handled_ns
    stamp = 0 if on_bus_ns is None else time.time_ns() - (handled_ns - on_bus_ns)
    d.serve_raw_batch([(frame.arbitration_id, len(frame.data), stamp, frame.data.ljust(8, b"\0"))], handled_ns)


def test_a_sync_handled_late_samples_the_period_it_was_sent_in(drives: tuple[VirtualDrives, _Clock]) -> None:
    d, clock = drives
    period = d.period_ns
    for k in range(10):
        _sync(d, clock, k, T0 + k * period, T0 + k * period)
    assert d.stats.physics_steps == 9 and d.stats.late_syncs == 0
    # SYNC 10 was on the bus on time; the drive's process got to it 0.7 periods later
    _sync(d, clock, 10, T0 + 10 * period + 7 * period // 10, T0 + 10 * period)
    assert d.stats.physics_steps == 10 and d.stats.late_syncs == 1
    assert d.plant.t_s == pytest.approx(10 * period * 1e-9)
    # the summary keeps that SYNC's lateness and the gap before it; on the injected clock 1.7
    # periods passed while this process's CPU clock hardly moved: "not running"
    stall = d.summary()["stall"]
    assert stall["worst_sync_lag_us"] == pytest.approx(0.7 * period / 1e3, abs=200)
    assert stall["gap_us"] == pytest.approx(1.7 * period / 1e3)
    assert stall["verdict"] == "not running"


def test_without_a_stamp_the_counter_keeps_a_sync_handled_late_in_its_period(
        drives: tuple[VirtualDrives, _Clock]) -> None:
    """Unstamped (python-can's socketcand client), the handling time is all there is; the SYNC's
    counter still says it is the next cycle's, not the one after."""
    d, clock = drives
    period = d.period_ns
    for k in range(10):
        _sync(d, clock, k, T0 + k * period, None)
    _sync(d, clock, 10, T0 + 10 * period + 7 * period // 10, None)
    assert d.stats.physics_steps == 10


def test_free_run_past_a_sync_not_yet_read_is_undone(drives: tuple[VirtualDrives, _Clock]) -> None:
    d, clock = drives
    period = d.period_ns
    for k in range(10):
        _sync(d, clock, k, T0 + k * period, T0 + k * period)
    late = T0 + 9 * period + 26 * period // 10  # 2.6 periods after SYNC 9, SYNC 10 not yet read
    clock.t = late
    d.housekeeping_if_due(late)
    assert d.stats.physics_steps == 11  # it free-ran two periods, as with a silent controller
    _sync(d, clock, 10, late, T0 + 10 * period)
    assert d.summary()["free_run_undone"] == 1
    assert d.plant.t_s == pytest.approx(10 * period * 1e-9)  # the sample is SYNC 10's period's


def test_bus_time_maps_a_wall_clock_stamp_onto_the_callers_clock() -> None:
    now = 42_000_000_000
    assert bus_time_ns(time.time_ns() - 1_500_000, now, lambda: now) == pytest.approx(now - 1_500_000, abs=200_000)
    # read later than the wake-up: the lag counts from the wake-up, not from the reading
    assert bus_time_ns(time.time_ns() - 1_500_000, now, lambda: now + 1_000_000) == pytest.approx(
        now - 500_000, abs=200_000)


@pytest.mark.parametrize("stamp_offset_ns", [None, 10_000_000, -(MAX_STAMP_AGE_NS + 10**9)])
def test_a_missing_or_implausible_stamp_falls_back_to_the_handling_time(stamp_offset_ns: int | None) -> None:
    """None: unstamped (0); +10 ms: a stamp in the future; beyond a second old: another clock."""
    now = 42_000_000_000
    stamp = 0 if stamp_offset_ns is None else time.time_ns() + stamp_offset_ns
    assert bus_time_ns(stamp, now, lambda: now) == now


def test_a_sync_sent_late_latches_the_encoders_at_its_time_and_starts_its_command_there(
        drives: tuple[VirtualDrives, _Clock]) -> None:
    """SYNC 10 was on the bus 0.6 periods after its place on the grid (the controller sent it late): the
    encoders latch there — the counts of the shafts 0.6 periods on — and the voltages before it hold
    that far into the next period; SYNC 11, on time, is sampled on the grid again."""
    from spray_hil.drivers.transport import message_to_frame
    from spray_hil.protocol import Feedback, decode

    d, clock = drives
    rx = can.Bus(interface="virtual", channel="bus-time")
    period, width = d.period_ns, 1 << d._protocol.counts_width_bits
    try:
        for k in range(10):
            _sync(d, clock, k, T0 + k * period, T0 + k * period)
        d.plant.x[2] = d.plant.x[3] = 150.0  # both shafts turning (rad/s)
        late = 6 * period // 10
        _sync(d, clock, 10, T0 + 10 * period + late, T0 + 10 * period + late)
        # (the stamps are made on the real wall clock beside the injected one: µs apart, a tenth of a
        # millisecond or more on a loaded machine; the counts below are checked at the offset found)
        offset = d._sync_clock.offset_ns
        assert offset == pytest.approx(late, abs=period // 4) and d.plant.t_s == pytest.approx(10 * period * 1e-9)
        expected = d.plant.encoder_counts_at(offset * 1e-9)
        assert expected[0] - d.plant.encoder_counts()[0] >= 40  # 150 rad/s for 1.2 ms: ≈ 59 counts on
        answers = []
        while (msg := rx.recv(timeout=0.05)) is not None:
            m = decode(message_to_frame(msg), d._protocol)
            if isinstance(m, Feedback) and m.cycle_echo == 10:  # SYNC 10's answers (the earlier ones wait too)
                answers.append(m.counts_raw)
        assert answers == [expected[0] % width, expected[1] % width]
        assert d._off_grid.switch == (0.0, 0.0, round(offset * d._cfg.physics.substeps / period))
        _sync(d, clock, 11, T0 + 11 * period, T0 + 11 * period)
        # on the grid again (within the stamps' noise): no switch left for the period after it
        assert d._sync_clock.offset_ns < period // 4 and d._off_grid.switch is None
        assert d.stats.physics_steps == 11
    finally:
        rx.shutdown()
