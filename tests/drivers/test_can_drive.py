"""CanDrivePair against fake drives on python-can's virtual interface."""

from __future__ import annotations

import time

import can
import pytest
from drive_fakes import Rig, unique_channel

from spray_hil.crc import frame_crc
from spray_hil.drivers.base import WheelCommand
from spray_hil.drivers.can_drive import CanDrivePair
from spray_hil.drivers.transport import TransportConfig, frame_to_message
from spray_hil.drive_logic import DriveLogicConfig
from spray_hil.errors import BusError, FrameError, TimeoutError_
from spray_hil.frames import CanFrame
from spray_hil.runtime.rig import wait_until
from spray_hil.protocol import (
    DriveState,
    Heartbeat,
    NmtCommand,
    RejectReason,
    encode_heartbeat,
    FaultFlags,
    ProtocolConfig,
    VoltageCommand,
    decode,
)

TIMEOUT_NS = 2_000_000_000  # generous: a shared 2-core machine


def _commands(frames: list[CanFrame], cfg: ProtocolConfig) -> list[VoltageCommand]:
    out = []
    for frame in frames:
        if frame.arbitration_id in (cfg.command_id(1), cfg.command_id(2)):
            msg = decode(frame, cfg)  # raises on a bad CRC, DLC, range
            assert isinstance(msg, VoltageCommand)
            out.append(msg)
    return out


def test_cycle_returns_both_feedbacks_and_latches_commands(make_rig, protocol) -> None:
    rig: Rig = make_rig()
    rig.driver.enable()
    volts = [(1.0, -1.0), (2.0, -2.0), (3.0, -3.0), (4.0, -4.0)]
    fbs = [rig.driver.cycle(WheelCommand(lv, rv), k, TIMEOUT_NS) for k, (lv, rv) in enumerate(volts)]
    for k, fb in enumerate(fbs):
        assert fb.cycle == k
        assert fb.drive_state == (DriveState.ENABLED, DriveState.ENABLED)
        assert fb.counts == (7 * (k + 1), -5 * (k + 1))
        assert fb.received_ns >= fb.sync_sent_ns
        assert fb.cmd_fresh == (True, True)
    # the command sent in cycle k is active from SYNC k on: the current sampled at SYNC k+1 shows it
    assert [fb.current_a for fb in fbs[1:]] == [pytest.approx((lv / 10, rv / 10)) for lv, rv in volts[:-1]]
    assert fbs[0].current_a == (0.0, 0.0)
    latched = rig.drives.latched
    assert [(lv, rv) for _, lv, rv in latched] == volts


def test_commands_carry_increasing_alive_counters_and_valid_crcs(make_rig, protocol) -> None:
    rig: Rig = make_rig()
    rig.driver.enable()
    n = 40
    for k in range(n):
        rig.driver.cycle(WheelCommand(0.5, -0.5), k, TIMEOUT_NS)
    wait_until(lambda: len(_commands(rig.drives.received_frames(), protocol)) == 2 * n, 10, "the drives to receive every command", poll_s=0.005)
    cmds = _commands(rig.drives.received_frames(), protocol)
    for node in (1, 2):
        alive = [c.alive for c in cmds if c.node_id == node]
        assert alive == list(range(n))  # 12 bits: no wrap here
    for frame in rig.drives.received_frames():
        assert frame.data[-1] == frame_crc(frame.arbitration_id, frame.data[:-1])
    assert rig.drives.nodes[1].rejected_total == 0
    assert rig.drives.nodes[1].accepted_commands == n


def test_none_command_sends_only_sync_and_tap_sees_every_frame(make_rig, protocol) -> None:
    rig: Rig = make_rig()
    rig.driver.cycle(None, 0, TIMEOUT_NS)
    tx = [f for d, f in rig.taps if d == "tx"]
    assert [f.arbitration_id for f in tx] == [protocol.sync_id]
    rx_ids = {f.arbitration_id for d, f in rig.taps if d == "rx"}
    assert {protocol.feedback_id(1), protocol.feedback_id(2)} <= rx_ids


def test_encoder_wraparound_is_unwrapped(make_rig) -> None:
    start = (2**32 - 20, 15)
    rig: Rig = make_rig(start_counts=start, counts_per_cycle=(7, -5))
    counts = [rig.driver.cycle(None, k, TIMEOUT_NS) for k in range(8)]
    left = [fb.counts[0] for fb in counts]
    right = [fb.counts[1] for fb in counts]
    # raw registers wrapped (left past 2^32, right below 0) but the unwrapped counts step evenly
    assert any(fb.raw_counts[0] < 100 for fb in counts)
    assert any(fb.raw_counts[1] > 2**31 for fb in counts)
    assert [b - a for a, b in zip(left, left[1:], strict=False)] == [7] * 7
    assert [b - a for a, b in zip(right, right[1:], strict=False)] == [-5] * 7
    assert left[0] == -20 + 7  # first sample is sign-extended
    assert right[-1] == 15 - 5 * 8


def test_silent_node_times_out_and_names_it(make_rig) -> None:
    rig: Rig = make_rig()
    rig.driver.cycle(None, 0, TIMEOUT_NS)
    rig.drives.faults.silent.add(2)
    age_before = rig.driver.health().nodes[0].feedback_age_ns
    with pytest.raises(TimeoutError_, match=r"right \(node 2\)"):
        rig.driver.cycle(None, 1, 200_000_000)
    health = rig.driver.health()
    assert health.timeouts == 1
    # the left drive answered that SYNC: its feedback is booked with that cycle, the right's is cycle 0's
    left_age, right_age = health.nodes[0].feedback_age_ns, health.nodes[1].feedback_age_ns
    assert age_before is not None and left_age is not None and right_age is not None
    assert right_age - left_age > 0
    rig.drives.faults.silent.clear()
    assert rig.driver.cycle(None, 2, TIMEOUT_NS).cycle == 2  # recovers


def test_wrong_cycle_echo_is_not_accepted(make_rig) -> None:
    rig: Rig = make_rig()
    rig.drives.faults.echo_offset = 5
    with pytest.raises(TimeoutError_):
        rig.driver.cycle(None, 0, 200_000_000)
    rig.drives.faults.echo_offset = 0
    # the wrong-echo frames (sent before cycle 1's, same FIFO) are read and refused in cycle 1
    assert rig.driver.cycle(None, 1, TIMEOUT_NS).cycle == 1
    assert rig.driver.health().rejected["stale_feedback"] == 2


def test_garbage_and_duplicates_are_counted_and_ignored(make_rig, protocol) -> None:
    rig: Rig = make_rig()
    good = rig.driver.cycle(None, 0, TIMEOUT_NS)
    fb_id = protocol.feedback_id(1)
    rig.drives.faults.garbage = [
        CanFrame(fb_id, bytes(8)),  # bad CRC
        CanFrame(fb_id, bytes(3)),  # wrong DLC
        CanFrame(0x555, b"\x01"),  # unknown id
        CanFrame(fb_id, b"", is_remote_frame=True),
        CanFrame(fb_id, bytes(8), is_extended_id=True),
    ]
    rig.drives.faults.duplicate = True
    for k in range(1, 4):
        fb = rig.driver.cycle(None, k, TIMEOUT_NS)
        assert fb.counts == (good.counts[0] + 7 * k, good.counts[1] - 5 * k)
    rejected = rig.driver.health().rejected
    for reason in ("bad_crc", "wrong_dlc", "unknown_id", "remote_frame", "extended_id"):
        assert rejected[reason] >= 3, reason
    assert rejected.get("duplicate_feedback", 0) + rejected.get("stale_feedback", 0) >= 3


def test_estop_faults_both_drives_and_health_reports_it(make_rig) -> None:
    rig: Rig = make_rig()
    rig.driver.enable()
    rig.driver.cycle(WheelCommand(3.0, 3.0), 0, TIMEOUT_NS)
    rig.driver.estop()
    fb = rig.driver.cycle(WheelCommand(3.0, 3.0), 1, TIMEOUT_NS)
    assert fb.drive_state == (DriveState.FAULT, DriveState.FAULT)
    assert rig.drives.latched[-1][1:] == (0.0, 0.0)

    def flagged() -> bool:
        h = rig.driver.health()
        return all(n.last_heartbeat is not None and FaultFlags.ESTOP in n.faults for n in h.nodes)

    k = 2
    while not flagged() and k < 500:  # heartbeats are drained inside cycle()
        fb = rig.driver.cycle(None, k, TIMEOUT_NS)
        k += 1
    assert flagged()
    health = rig.driver.health()
    assert health.link_up
    assert all(n.heartbeat_alive and n.state is DriveState.FAULT for n in health.nodes)
    assert rig.driver.cycle(None, k, TIMEOUT_NS).fault_flags == (int(FaultFlags.ESTOP),) * 2
    rig.driver.clear_fault()
    assert rig.driver.cycle(None, k + 1, TIMEOUT_NS).drive_state == (DriveState.DISABLED,) * 2


def test_watchdog_trips_when_commands_stop(make_rig) -> None:
    rig: Rig = make_rig(logic=DriveLogicConfig(watchdog_timeout_ns=30_000_000, heartbeat_period_ns=20_000_000))
    rig.driver.enable()
    rig.driver.cycle(WheelCommand(1.0, 1.0), 0, TIMEOUT_NS)

    k = 1

    def tripped() -> bool:
        nonlocal k
        fb = rig.driver.cycle(None, k, TIMEOUT_NS)  # SYNC only: never feeds the watchdog
        k += 1
        return fb.drive_state == (DriveState.FAULT, DriveState.FAULT)

    wait_until(tripped, 10, "the bad-frame trip", poll_s=0.005)
    assert all(FaultFlags.WATCHDOG in n.faults for n in rig.drives.nodes.values())


def test_invalid_arguments_are_refused_before_sending(make_rig) -> None:
    rig: Rig = make_rig()
    with pytest.raises(ValueError, match="non-finite"):
        rig.driver.cycle(WheelCommand(float("nan"), 0.0), 0, TIMEOUT_NS)
    with pytest.raises(FrameError, match="out_of_range"):
        rig.driver.cycle(WheelCommand(0.0, 99.0), 0, TIMEOUT_NS)
    with pytest.raises(ValueError, match="timeout_ns"):
        rig.driver.cycle(None, 0, 0)
    with pytest.raises(ValueError, match="cycle_index"):
        rig.driver.cycle(None, -1, TIMEOUT_NS)
    assert not [f for d, f in rig.taps if d == "tx"]


def test_close_is_idempotent_and_later_calls_raise(protocol) -> None:
    bus = can.Bus(interface="virtual", channel=unique_channel())
    with CanDrivePair(bus, protocol) as driver:
        pass
    driver.close()
    assert driver.closed and not driver.health().link_up
    with pytest.raises(BusError, match="closed"):
        driver.cycle(None, 0, TIMEOUT_NS)
    with pytest.raises(BusError, match="closed"):
        driver.estop()


def test_bus_shut_down_underneath_raises_bus_error(protocol) -> None:
    bus = can.Bus(interface="virtual", channel=unique_channel())
    driver = CanDrivePair(bus, protocol)
    bus.shutdown()
    with pytest.raises(BusError):
        driver.cycle(None, 0, TIMEOUT_NS)
    assert not driver.health().link_up
    driver.close()


def test_open_from_transport_config(protocol) -> None:
    transport = TransportConfig(interface="virtual", channel=unique_channel())
    with CanDrivePair.open(transport=transport, protocol=protocol) as driver:
        assert driver.protocol is protocol
        with pytest.raises(TimeoutError_):
            driver.cycle(None, 0, 20_000_000)  # nobody answers on a fresh channel


def test_heartbeat_timeout_follows_the_configured_period(protocol) -> None:
    now, ticking = [0], [True]

    def clock() -> int:  # the driver's clock: 1 ms per reading while the exchange runs, then held
        now[0] += 1_000_000 if ticking[0] else 0
        return now[0]

    channel = unique_channel()
    bus = can.Bus(interface="virtual", channel=channel)
    drive = can.Bus(interface="virtual", channel=channel)
    try:
        with CanDrivePair(can.Bus(interface="virtual", channel=unique_channel()), protocol) as default:
            assert default.heartbeat_timeout_ns == 150_000_000  # 1.5 x the default 100 ms period
        driver = CanDrivePair(bus, protocol, clock_ns=clock, heartbeat_period_ns=40_000_000)
        assert driver.heartbeat_timeout_ns == 60_000_000  # 1.5 periods
        for node in protocol.node_ids:
            drive.send(frame_to_message(encode_heartbeat(Heartbeat(node, DriveState.DISABLED, FaultFlags.NONE), protocol)))
        with pytest.raises(TimeoutError_):
            driver.cycle(None, 0, 200_000_000)  # drains the heartbeats (nobody answers SYNC)
        ticking[0] = False
        stamped = [now[0] - n.heartbeat_age_ns for n in driver.health().nodes]
        now[0] = max(stamped) + 60_000_000
        assert driver.health().nodes[stamped.index(max(stamped))].heartbeat_alive
        now[0] = max(stamped) + 60_000_001
        assert not any(n.heartbeat_alive for n in driver.health().nodes)
        driver.close()
    finally:
        drive.shutdown()


def test_a_recorded_sequence_replayed_in_a_later_session_neither_clears_enables_nor_moves(make_rig, protocol) -> None:
    rig: Rig = make_rig()
    rig.driver.estop()
    assert wait_until(lambda: all(n.state is DriveState.FAULT for n in rig.drives.nodes.values()), 5.0, "the drives to follow")
    start = len(rig.taps)
    rig.driver.clear_fault()
    rig.driver.enable()
    for k in range(5):
        rig.driver.cycle(WheelCommand(3.0, -3.0), k, TIMEOUT_NS)
    recorded = [f for d, f in rig.taps[start:] if d == "tx"]
    kinds = {type(decode(f, protocol)).__name__ for f in recorded}
    assert {"NmtCommand", "VoltageCommand", "Sync"} <= kinds
    assert rig.drives.latched[-1][1:] == (3.0, -3.0)  # the original sequence moved the drives
    # a later session: the run ends, the drives are stopped again
    rig.driver.disable()
    rig.driver.estop()
    assert wait_until(lambda: all(n.state is DriveState.FAULT for n in rig.drives.nodes.values()), 5.0, "the drives to follow")
    for state in (DriveState.FAULT, DriveState.DISABLED):
        if state is DriveState.DISABLED:
            rig.driver.clear_fault()  # from a legitimately cleared drive, the replay must not enable either
        before = len(rig.drives.latched)
        for frame in recorded:  # replayed on the bus by another node, byte for byte
            _replay(rig, frame)
        assert wait_until(lambda: len(rig.drives.latched) >= before + 5, 5.0, "the drives to follow")
        assert all(n.state is state for n in rig.drives.nodes.values())
        assert all(lv == 0.0 and rv == 0.0 for _, lv, rv in rig.drives.latched[before:])
    for node in rig.drives.nodes.values():
        assert node.rejected[RejectReason.STALE_SESSION] == 2 * len([f for f in recorded if _targets(f, node.node_id, protocol)])


def _targets(frame: CanFrame, node_id: int, protocol: ProtocolConfig) -> bool:
    msg = decode(frame, protocol)
    return (isinstance(msg, VoltageCommand) and msg.node_id == node_id) or (
        isinstance(msg, NmtCommand) and msg.node_id in (0, node_id))


def _replay(rig: Rig, frame: CanFrame) -> None:
    """Put a recorded frame on the bus again, unchanged (through the driver's bus: the fakes receive it)."""
    rig.driver._bus.send(frame_to_message(frame))


def test_send_then_collect_is_one_cycle_and_stamps_the_answers_arrival_not_their_read(make_rig) -> None:
    """The real-time loop's split cycle: SYNC out, later the answers already received; their time is
    when they were on the bus (python-can's stamp), not when the driver read them."""
    rig: Rig = make_rig()
    rig.driver.enable()
    rig.driver.send_cycle(WheelCommand(1.0, -1.0), 0)
    wait_until(lambda: any(k == 0 for k, _, _ in rig.drives.latched), 5.0, "the drives to answer SYNC 0")
    time.sleep(0.05)  # the answers wait in the driver's queue
    read_ns = time.monotonic_ns()
    fb = rig.driver.collect(0, 1)  # nothing left to wait for: what is received is taken
    assert fb.cycle == 0 and fb.counts == (7, -5) and fb.cmd_fresh == (True, True)
    assert fb.sync_sent_ns <= fb.received_ns < read_ns
    rig.driver.send_cycle(None, 1)
    with pytest.raises(ValueError, match=r"collect\(2\): the SYNC sent last was cycle 1's"):
        rig.driver.collect(2, TIMEOUT_NS)
    assert rig.driver.collect(1, TIMEOUT_NS).counts == (14, -10)


def test_an_answer_on_the_bus_before_its_sync_left_is_stale_whatever_its_echo(make_rig) -> None:
    """A SYNC's counter repeats (the warm-up's, every 256 cycles): an answer with the right echo that
    was received before the SYNC was sent answers an earlier one, and is not taken for this one's."""
    rig: Rig = make_rig()
    rig.driver.send_cycle(None, 0)
    wait_until(lambda: len([k for k, _, _ in rig.drives.latched if k == 0]) == 1, 5.0, "the answers to the first SYNC 0")
    time.sleep(0.05)  # ... waiting in the driver's queue
    rig.driver.send_cycle(None, 0)  # the same counter again
    fb = rig.driver.collect(0, TIMEOUT_NS)
    assert fb.received_ns >= fb.sync_sent_ns and fb.counts == (14, -10)  # the second SYNC's sample
    assert rig.driver.health().rejected["stale_feedback"] == 2
