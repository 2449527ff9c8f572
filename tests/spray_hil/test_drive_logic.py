"""Drive firmware state machine: watchdog, alive counters, faults, output rules."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spray_hil.crc import frame_crc
from spray_hil.drive_logic import DUE_NOW, DriveLogicConfig, DriveNode
from spray_hil.frames import CanFrame
from spray_hil.protocol import (
    DriveState,
    FaultFlags,
    FrameRejected,
    Heartbeat,
    NmtCommand,
    NmtCommandCode,
    ProtocolConfig,
    RejectReason,
    Sync,
    VoltageCommand,
    encode,
)

P = ProtocolConfig()
MS = 1_000_000
WD = 50 * MS


#: the node under test, by id: frames built by cmd()/nmt() carry its session at the time they are built,
#: as a controller that has seen the node's latest heartbeat would send them
_LIVE: dict[int, DriveNode] = {}


def node(boot_session: int = 0, **kw) -> DriveNode:
    n = DriveNode(1, P, DriveLogicConfig(watchdog_timeout_ns=WD, **kw), boot_session=boot_session)
    _LIVE[1] = n
    return n


def _session(node_id: int, session: int | None) -> int:
    if session is not None:
        return session
    live = _LIVE.get(node_id or 1)
    return 0 if live is None else live.session


def cmd(volts: float, alive: int, node_id: int = 1, enable: bool = True, session: int | None = None) -> CanFrame:
    return encode(VoltageCommand(node_id, volts, enable, alive, _session(node_id, session)), P)


def nmt(code: NmtCommandCode, node_id: int = 1, session: int | None = None) -> CanFrame:
    return encode(NmtCommand(code, node_id, _session(node_id, session)), P)


def sealed(ident: int, body: bytes, **flags: bool) -> CanFrame:
    return CanFrame(ident, body + bytes((frame_crc(ident, body),)), **flags)


def enabled(**kw) -> DriveNode:
    n = node(**kw)
    n.on_frame(nmt(NmtCommandCode.ENABLE), 0)
    assert n.state is DriveState.ENABLED
    return n


def test_disabled_drive_outputs_zero_even_with_commands() -> None:
    n = node()
    assert n.on_frame(cmd(5.0, 0), 1 * MS) == VoltageCommand(1, 5.0, True, 0, 0)
    assert n.on_sync(0, 2 * MS) == 0.0
    assert n.output_voltage_v == 0.0 and n.accepted_commands == 1
    assert n.feedback(0, 0, 0.0).state is DriveState.DISABLED


def test_command_before_sync_k_is_the_output_from_sync_k() -> None:
    n = enabled()
    assert n.on_sync(0, 1 * MS) == 0.0  # nothing received since enable
    assert not n.feedback(0, 0, 0.0).cmd_fresh
    n.on_frame(cmd(3.0, 0), 2 * MS)
    assert n.output_voltage_v == 0.0  # not before the SYNC
    assert n.on_sync(1, 3 * MS) == 3.0
    assert n.feedback(1, 0, 0.0).cmd_fresh
    # no new command: held (the watchdog bounds how long), but not "fresh"
    assert n.on_sync(2, 4 * MS) == 3.0
    assert not n.feedback(2, 0, 0.0).cmd_fresh
    n.on_frame(cmd(-2.0, 1), 5 * MS)
    n.on_frame(cmd(-4.0, 2), 6 * MS)  # the most recent one wins
    assert n.on_sync(3, 7 * MS) == -4.0


def test_output_is_clamped_to_supply_and_enable_flag_zeroes_it() -> None:
    n = enabled(supply_voltage_v=12.0)
    n.on_frame(cmd(20.0, 0), 1 * MS)
    assert n.on_sync(0, 2 * MS) == 12.0
    n.on_frame(cmd(-20.0, 1), 3 * MS)
    assert n.on_sync(1, 4 * MS) == -12.0
    n.on_frame(cmd(5.0, 2, enable=False), 5 * MS)
    assert n.on_sync(2, 6 * MS) == 0.0
    # the enable=False command fed the watchdog
    n.tick(5 * MS + WD)
    assert n.state is DriveState.ENABLED


def test_watchdog_expiry_latches_fault() -> None:
    n = enabled()
    n.on_frame(cmd(2.0, 0), 10 * MS)
    n.on_sync(0, 11 * MS)
    n.tick(10 * MS + WD)  # exactly the timeout: still fine
    assert n.state is DriveState.ENABLED and n.output_voltage_v == 2.0
    n.tick(10 * MS + WD + 1)
    assert n.state is DriveState.FAULT and n.faults == FaultFlags.WATCHDOG
    assert n.output_voltage_v == 0.0
    # later valid commands do not revive it
    assert n.on_frame(cmd(2.0, 1), 100 * MS) is None
    assert n.on_sync(5, 101 * MS) == 0.0
    assert n.ignored_frames == 1
    hb = n.heartbeat(102 * MS)
    assert (hb.state, hb.faults) == (DriveState.FAULT, FaultFlags.WATCHDOG)


def test_watchdog_runs_from_enable_and_is_checked_on_every_input() -> None:
    n = enabled()
    # a command arriving after the deadline must not be accepted first and checked later
    assert n.on_frame(cmd(2.0, 0), WD + 1) is None
    assert n.state is DriveState.FAULT and FaultFlags.WATCHDOG in n.faults


def _invalid_frames() -> list[tuple[CanFrame, RejectReason | None]]:
    good = cmd(1.0, 1)
    hb = encode(Heartbeat(2, DriveState.ENABLED, FaultFlags.NONE), P)
    return [
        (hb, None),  # another node's heartbeat: not for us, not a rejection
        (encode(Sync(3), P), None),
        (cmd(1.0, 7, node_id=2), None),  # the other drive's command
        (CanFrame(0x201, b"", is_remote_frame=True), RejectReason.REMOTE_FRAME),  # poll
        (CanFrame(0x201, good.data, is_extended_id=True), RejectReason.EXTENDED_ID),
        (CanFrame(0x201, good.data[:-1] + b"\x00"), RejectReason.BAD_CRC),
        (CanFrame(0x201, good.data + b"\x00"), RejectReason.WRONG_DLC),
        (sealed(0x201, (30_000).to_bytes(2, "little", signed=True) + good.data[2:-1]), RejectReason.OUT_OF_RANGE),
        (sealed(0x201, good.data[:3] + b"\xf0" + good.data[4:-1]), RejectReason.RESERVED_BITS),
        (CanFrame(0x201, b"\x00", is_error_frame=True), RejectReason.ERROR_FRAME),
        (CanFrame(0x5A5, b"garbage!"), RejectReason.UNKNOWN_ID),
        (cmd(1.0, 0), RejectReason.REPEATED_COUNTER),  # replay of the accepted frame
        (cmd(1.0, 12), RejectReason.STALE_COUNTER),
        (cmd(1.0, 1, session=0xBEEF), RejectReason.STALE_SESSION),  # intact, but of another session
    ]


def test_only_valid_commands_feed_the_watchdog() -> None:
    n = enabled(bad_frame_trip_count=1000)
    n.on_frame(cmd(1.0, 0), 1 * MS)
    frames = _invalid_frames()
    t = 1 * MS
    for _ in range(4):
        for frame, _reason in frames:
            t += WD // (2 * len(frames))
            n.on_frame(frame, t)
    assert t > 1 * MS + WD
    assert n.state is DriveState.FAULT and n.faults == FaultFlags.WATCHDOG
    expected = {reason for _, reason in frames if reason is not None}
    assert set(n.rejected) == expected
    assert n.accepted_commands == 1


def test_every_rejection_is_counted_by_reason() -> None:
    n = enabled(bad_frame_trip_count=1000)
    n.on_frame(cmd(1.0, 0), 1 * MS)
    for frame, reason in _invalid_frames():
        before = dict(n.rejected)
        n.on_frame(frame, 2 * MS)
        after = dict(n.rejected)
        if reason is None:
            assert after == before
        else:
            assert after.get(reason, 0) == before.get(reason, 0) + 1, reason
    assert n.rejected_total == sum(1 for _, r in _invalid_frames() if r is not None)
    hb = n.heartbeat(3 * MS)
    assert hb.rejected_total == n.rejected_total and hb.last_reject is RejectReason.STALE_SESSION


def test_consecutive_bad_command_frames_trip() -> None:
    n = enabled(bad_frame_trip_count=3)
    bad = CanFrame(0x201, bytes(4))  # bad CRC on our command id
    n.on_frame(cmd(1.0, 0), 1 * MS)
    n.on_frame(bad, 2 * MS)
    n.on_frame(bad, 3 * MS)
    n.on_frame(cmd(1.0, 1), 4 * MS)  # resets the run
    n.on_frame(bad, 5 * MS)
    n.on_frame(bad, 6 * MS)
    for _ in range(10):  # bad frames elsewhere do not count toward the trip
        n.on_frame(CanFrame(0x181, bytes(8)), 7 * MS)
        n.on_frame(CanFrame(0x333, b"x"), 7 * MS)
    assert n.state is DriveState.ENABLED and n.consecutive_bad == 2
    n.on_frame(CanFrame(0x201, b"", is_remote_frame=True), 8 * MS)
    assert n.state is DriveState.FAULT and n.faults == FaultFlags.BAD_FRAMES


def test_replayed_alive_counter_rejected() -> None:
    n = enabled()
    for alive, volts in ((0, 1.0), (1, 2.0), (2, 3.0)):
        n.on_frame(cmd(volts, alive), (alive + 1) * MS)
    assert n.on_frame(cmd(9.0, 1), 5 * MS) is None  # replay of an older frame
    assert n.on_frame(cmd(9.0, 2), 6 * MS) is None  # duplicate of the newest
    assert n.on_sync(0, 7 * MS) == 3.0
    assert n.rejected == {RejectReason.STALE_COUNTER: 1, RejectReason.REPEATED_COUNTER: 1}
    n.on_frame(cmd(4.0, 5), 8 * MS)  # step of 3 = window: accepted
    assert n.on_sync(1, 9 * MS) == 4.0


def test_enable_resets_the_alive_reference() -> None:
    n = enabled()
    n.on_frame(cmd(1.0, 6), 1 * MS)
    n.on_frame(nmt(NmtCommandCode.DISABLE), 2 * MS)
    n.on_frame(nmt(NmtCommandCode.ENABLE), 3 * MS)
    assert n.on_frame(cmd(1.5, 5), 4 * MS) is not None  # would be stale without the reset
    assert n.on_sync(0, 5 * MS) == 1.5


def test_clear_fault_then_enable_then_fresh_commands_needed() -> None:
    n = enabled()
    n.on_frame(cmd(5.0, 0), 1 * MS)
    n.on_sync(0, 2 * MS)
    n.on_frame(nmt(NmtCommandCode.ESTOP, 0), 3 * MS)  # broadcast e-stop
    assert n.state is DriveState.FAULT and n.faults == FaultFlags.ESTOP and n.output_voltage_v == 0.0
    n.on_frame(nmt(NmtCommandCode.ENABLE), 4 * MS)  # refused while latched
    assert n.state is DriveState.FAULT and n.ignored_frames == 1
    n.on_frame(nmt(NmtCommandCode.CLEAR_FAULT), 5 * MS)
    assert n.state is DriveState.DISABLED and n.faults == FaultFlags.NONE
    n.on_frame(cmd(5.0, 1), 6 * MS)  # valid, but the drive is disabled
    n.on_frame(nmt(NmtCommandCode.ENABLE), 7 * MS)
    assert n.on_sync(1, 8 * MS) == 0.0  # nothing from before ENABLE is applied
    n.on_frame(cmd(2.5, 9), 9 * MS)
    assert n.on_sync(2, 10 * MS) == 2.5


def test_nmt_addressing() -> None:
    n = node()
    n.on_frame(nmt(NmtCommandCode.ENABLE, node_id=2), 1 * MS)
    assert n.state is DriveState.DISABLED
    assert n.on_frame(nmt(NmtCommandCode.ENABLE, node_id=0), 2 * MS) == NmtCommand(NmtCommandCode.ENABLE, 0)
    assert n.state is DriveState.ENABLED
    n.on_frame(nmt(NmtCommandCode.DISABLE), 3 * MS)
    assert n.state is DriveState.DISABLED


def test_power_stage_fault() -> None:
    n = enabled()
    n.raise_fault(FaultFlags.OVERCURRENT, 1 * MS)
    n.raise_fault(FaultFlags.OVERTEMP, 2 * MS)
    assert n.faults == FaultFlags.OVERCURRENT | FaultFlags.OVERTEMP
    with pytest.raises(ValueError):
        n.raise_fault(FaultFlags.NONE, 3 * MS)


def test_feedback_wraps_counts_saturates_current_and_echoes_cycle() -> None:
    n = DriveNode(2, ProtocolConfig(counts_width_bits=16), DriveLogicConfig())
    fb = n.feedback(cycle=300, counts_raw=70_000, current_a=-25.0)
    assert (fb.node_id, fb.cycle_echo, fb.counts_raw) == (2, 300 % 256, 70_000 % 65_536)
    assert fb.current_a == pytest.approx(-20.48) and fb.current_clipped
    fb = n.feedback(cycle=1, counts_raw=-1, current_a=1.234)
    assert fb.counts_raw == 0xFFFF and fb.current_a == pytest.approx(1.23) and not fb.current_clipped
    encode(fb, ProtocolConfig(counts_width_bits=16))  # always encodable
    with pytest.raises(FrameRejected) as info:
        n.feedback(1, 0, math.nan)
    assert info.value.reason is RejectReason.NON_FINITE


def test_heartbeat_counter_and_period() -> None:
    n = node(heartbeat_period_ns=100 * MS)
    assert n.heartbeat_due(0)
    counters = [n.heartbeat(t * 100 * MS).counter for t in range(258)]
    assert counters[:3] == [0, 1, 2] and counters[256:] == [0, 1]
    last = 257 * 100 * MS
    assert not n.heartbeat_due(last + 99 * MS) and n.heartbeat_due(last + 100 * MS)


def test_inputs_are_checked() -> None:
    with pytest.raises(ValueError, match="node id 9"):
        DriveNode(9, P)
    n = node()
    with pytest.raises(TypeError, match="now_ns"):
        n.tick(1.5)  # type: ignore[arg-type]


_any_frame = st.one_of(
    st.builds(lambda v, a: cmd(v, a), st.floats(-24, 24), st.integers(0, 15)),
    st.builds(nmt, st.sampled_from(list(NmtCommandCode)), st.sampled_from([0, 1, 2])),
    st.builds(lambda c: encode(Sync(c), P), st.integers(0, 255)),
    st.builds(
        lambda i, d, e: CanFrame(i, d, is_extended_id=e),
        st.sampled_from([0x000, 0x080, 0x181, 0x201, 0x202, 0x701, 0x123]),
        st.binary(max_size=8),
        st.booleans(),
    ),
)


@settings(deadline=None)
@given(
    supply=st.floats(1.0, 48.0),
    events=st.lists(st.tuples(_any_frame, st.integers(0, 30 * MS), st.booleans()), max_size=60),
)
def test_output_is_always_safe(supply: float, events) -> None:
    n = node(supply_voltage_v=supply, bad_frame_trip_count=4)
    t = 0
    for frame, dt, sync in events:
        t += dt
        n.on_frame(frame, t)
        v = n.on_sync(0, t) if sync else n.output_voltage_v
        assert math.isfinite(v) and abs(v) <= supply
        if n.state is not DriveState.ENABLED:
            assert v == 0.0


# -------------------------------------------------------------- sessions
def test_every_accepted_nmt_frame_opens_the_next_session_and_announces_it() -> None:
    n = node(boot_session=0xFFFE)
    assert n.heartbeat(0).session == 0xFFFE
    assert not n.heartbeat_due(1 * MS)
    n.on_frame(nmt(NmtCommandCode.CLEAR_FAULT), 1 * MS)  # no effect in DISABLED, but spent all the same
    assert n.session == 0xFFFF and n.heartbeat_due(1 * MS)  # announced at once, not a period later
    assert n.heartbeat(1 * MS).session == 0xFFFF
    n.on_frame(nmt(NmtCommandCode.ENABLE), 2 * MS)
    assert (n.state, n.session) == (DriveState.ENABLED, 0)  # wraps
    hb = n.heartbeat(2 * MS)
    assert (hb.state, hb.session) == (DriveState.ENABLED, 0)


def test_frames_of_another_session_are_refused_without_effect() -> None:
    n = enabled()
    old = n.session - 1  # the session the ENABLE was sent in
    assert n.on_frame(cmd(4.0, 0, session=old), 1 * MS) is None
    assert n.on_frame(nmt(NmtCommandCode.DISABLE, session=old), 2 * MS) is None
    assert n.state is DriveState.ENABLED and n.accepted_commands == 0
    assert n.rejected == {RejectReason.STALE_SESSION: 2}
    # intact frames of another session do not count towards the bad-frame trip (a replay must not fault a drive)
    assert n.consecutive_bad == 0
    assert n.heartbeat(3 * MS).last_reject is RejectReason.STALE_SESSION


def test_estop_works_with_any_session() -> None:
    n = enabled()
    n.on_frame(nmt(NmtCommandCode.ESTOP, node_id=0, session=0x1234), 1 * MS)
    assert (n.state, n.faults) == (DriveState.FAULT, FaultFlags.ESTOP)


def test_a_recorded_sequence_replayed_in_a_later_session_does_nothing() -> None:
    """clear-fault + enable + commands recorded in one session, replayed after the drive faulted again."""
    n = node(boot_session=0x4000)
    n.on_frame(nmt(NmtCommandCode.ESTOP, node_id=0), 0)
    recorded = [nmt(NmtCommandCode.CLEAR_FAULT)]
    n.on_frame(recorded[-1], 1 * MS)
    recorded.append(nmt(NmtCommandCode.ENABLE))
    n.on_frame(recorded[-1], 2 * MS)
    for alive in range(5):
        recorded.append(cmd(6.0, alive))
        n.on_frame(recorded[-1], (3 + alive) * MS)
    assert n.on_sync(0, 9 * MS) == 6.0  # the original run moved the drive
    n.on_frame(nmt(NmtCommandCode.DISABLE), 10 * MS)  # the run ends: a later session
    n.on_frame(nmt(NmtCommandCode.ESTOP, node_id=0), 10 * MS)  # and a later stop
    for t, frame in enumerate(recorded * 2, start=11):  # played twice, for good measure
        n.on_frame(frame, t * MS)
        assert n.on_sync(t, t * MS) == 0.0
    assert (n.state, n.faults) == (DriveState.FAULT, FaultFlags.ESTOP)  # not cleared
    assert n.rejected[RejectReason.STALE_SESSION] == 2 * len(recorded)
    # and from DISABLED (a cleared fault) the replayed ENABLE is refused too
    n.on_frame(nmt(NmtCommandCode.CLEAR_FAULT), 40 * MS)
    for t, frame in enumerate(recorded, start=41):
        n.on_frame(frame, t * MS)
        assert n.on_sync(t, t * MS) == 0.0
    assert n.state is DriveState.DISABLED and n.accepted_commands == 5


@settings(deadline=None, max_examples=200)
@given(st.lists(st.tuples(st.sampled_from(list(NmtCommandCode)), st.booleans(), st.integers(0, 3)), max_size=30))
def test_a_drive_in_fault_always_says_why(steps) -> None:
    n = node(bad_frame_trip_count=2)
    t = 0
    for code, fresh, commands in steps:
        t += 30 * MS  # sometimes past the 50 ms watchdog
        n.on_frame(nmt(code, session=None if fresh else n.session + 7), t)
        for i in range(commands):
            n.on_frame(cmd(1.0, i) if i % 2 else CanFrame(0x201, bytes(7)), t + i)
        hb = n.heartbeat(t + 5)
        assert (hb.state is DriveState.FAULT) == bool(hb.faults)


# ------------------------------------------------------------ next_due_ns
_INPUTS = st.lists(
    st.tuples(
        st.sampled_from(["cmd", "sync", "enable", "disable", "clear", "estop", "heartbeat", "junk"]),
        st.integers(0, 3 * WD),  # time step to the input
    ),
    max_size=30,
)


@settings(max_examples=150, deadline=None)
@given(_INPUTS, st.integers(1, 4 * WD))
def test_next_due_is_exactly_when_the_timers_can_act(inputs: list[tuple[str, int]], probe: int) -> None:
    """Before next_due_ns the timers change nothing; at it something is due (the endpoint skips its timers on this)."""
    n = node(heartbeat_period_ns=3 * WD)
    now, alive = 0, 0
    for kind, gap in inputs:
        now += gap
        if kind == "cmd":
            alive = (alive + 1) % 4096
            n.on_frame(cmd(2.0, alive), now)
        elif kind == "sync":
            n.on_frame(encode(Sync(alive % 256), P), now)
            n.on_sync(alive % 256, now)
        elif kind == "heartbeat":
            n.heartbeat(now)
        elif kind == "junk":
            n.on_frame(sealed(P.command_id(1), b"\xff" * 6), now)
        else:
            code = {"enable": NmtCommandCode.ENABLE, "disable": NmtCommandCode.DISABLE,
                    "clear": NmtCommandCode.CLEAR_FAULT, "estop": NmtCommandCode.ESTOP}[kind]
            n.on_frame(nmt(code), now)
            if kind == "enable":
                alive = 0
                n.on_frame(cmd(2.0, alive), now)
    due = n.next_due_ns()
    if due == DUE_NOW:
        assert n.heartbeat_due(now)
        return
    t = min(max(now, due - probe), due - 1)
    before = (n.state, n.faults, n.session)
    assert not n.heartbeat_due(t)
    n.tick(t)
    assert (n.state, n.faults, n.session) == before  # nothing happened before the deadline
    n.tick(due)
    assert n.heartbeat_due(due) or n.state is DriveState.FAULT  # and something at it


def test_next_due_counts_an_unannounced_change_as_due_now() -> None:
    n = node()
    assert n.next_due_ns() == DUE_NOW  # nothing announced yet
    n.heartbeat(0)
    assert n.next_due_ns() == DriveLogicConfig().heartbeat_period_ns
    n.on_frame(nmt(NmtCommandCode.ENABLE), 5)  # a new session and state, not yet announced
    assert n.next_due_ns() == DUE_NOW
    n.heartbeat(5)
    assert n.next_due_ns() == 5 + WD + 1  # the watchdog, before the next heartbeat
