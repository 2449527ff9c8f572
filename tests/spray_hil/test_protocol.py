"""Drive protocol codec: byte literals, round trips, DBC consistency, every rejection reason."""

from __future__ import annotations

import math
from importlib.resources import files

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from spray_hil.bus_load import bus_load, cycle_bits, frame_bits_worst_case
from spray_hil.counters import alive_step, next_session, sign_extend, unwrap_counts
from spray_hil.crc import crc8_autosar, frame_crc
from spray_hil.errors import FrameError
from spray_hil.frames import CanFrame
from spray_hil.protocol import (
    CURRENT_RAW_MAX,
    CURRENT_RAW_MIN,
    DriveState,
    FaultFlags,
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
    describe_faults,
    encode,
)

CFG = ProtocolConfig()
DB = cantools.database.load_file(str(files("spray_hil") / "spray_drive.dbc"))


def _bitwise_crc8_autosar(data: bytes) -> int:
    """Independent reference: the textbook MSB-first loop, no table."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x2F) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


# ------------------------------------------------------------------ CRC
def test_crc_check_value() -> None:
    assert crc8_autosar(b"123456789") == 0xDF  # CRC-8/AUTOSAR catalogue check value


@settings(deadline=None)
@given(st.binary(max_size=16))
def test_crc_table_matches_bitwise_reference(data: bytes) -> None:
    assert crc8_autosar(data) == _bitwise_crc8_autosar(data)


@settings(deadline=None)
@given(st.integers(0, 0xFFFF), st.binary(max_size=8))
def test_frame_crc_is_the_crc_of_the_id_bytes_then_the_body(arbitration_id: int, body: bytes) -> None:
    # frame_crc runs the table over the id without building the joined bytes: the same CRC
    expected = _bitwise_crc8_autosar(bytes((arbitration_id & 0xFF, arbitration_id >> 8)) + body)
    assert frame_crc(arbitration_id, body) == expected


def test_equal_configs_decode_alike_and_a_changed_config_is_not_served_a_stale_id_table() -> None:
    frame = encode(Feedback(1, 3, 77, 0.5, DriveState.ENABLED), CFG)
    assert decode(frame, ProtocolConfig()) == decode(frame, CFG)
    moved = ProtocolConfig(feedback_base_id=0x280)
    with pytest.raises(FrameRejected) as err:
        decode(frame, moved)  # 0x181 is no feedback id of this config
    assert err.value.reason is RejectReason.UNKNOWN_ID
    assert decode(encode(Feedback(1, 3, 77, 0.5, DriveState.ENABLED), moved), moved).counts_raw == 77


# ------------------------------------------------------- byte literals
LITERALS = [
    # 12 V = 0x2EE0; alive 5 | enable bit 12 = 0x1005; session 0xBEEF; all little-endian
    (VoltageCommand(1, 12.0, True, 5, 0xBEEF), 0x201, "E02E0510EFBE7C"),
    (VoltageCommand(2, -1.5, False, 0xFFF, 1), 0x202, "24FAFF0F010073"),
    (Sync(0x2A), 0x080, "2A21"),
    (NmtCommand(NmtCommandCode.ESTOP, 0), 0x000, "0400000015"),
    (NmtCommand(NmtCommandCode.ENABLE, 1, 0x1234), 0x000, "010134126E"),
    (Feedback(2, 7, 0x12345678, -1.5, DriveState.ENABLED, cmd_fresh=True), 0x182, "785634126A5F079E"),
    (
        # byte 0: state 2 | reason 6 << 2 = 0x1A
        Heartbeat(
            1, DriveState.FAULT, FaultFlags.WATCHDOG | FaultFlags.BAD_FRAMES, 300, RejectReason.BAD_CRC, 0x99, 0xBEEF
        ),
        0x701,
        "1A052C0199EFBEFC",
    ),
]


@pytest.mark.parametrize(("msg", "ident", "hexdata"), LITERALS)
def test_byte_literals(msg, ident: int, hexdata: str) -> None:
    frame = encode(msg, CFG)
    assert (frame.arbitration_id, frame.data.hex().upper()) == (ident, hexdata)
    assert not frame.is_extended_id
    assert decode(CanFrame(ident, bytes.fromhex(hexdata)), CFG) == msg


# --------------------------------------------------------- strategies
nodes = st.sampled_from(CFG.node_ids)
states = st.sampled_from(list(DriveState))
commands = st.builds(
    VoltageCommand,
    node_id=nodes,
    voltage_v=st.integers(-24_000, 24_000).map(lambda raw: raw * 0.001),
    enable=st.booleans(),
    alive=st.integers(0, 4095),
    session=st.integers(0, 0xFFFF),
)
feedbacks = st.builds(
    Feedback,
    node_id=nodes,
    cycle_echo=st.integers(0, 255),
    counts_raw=st.integers(0, 2**32 - 1),
    current_a=st.integers(CURRENT_RAW_MIN, CURRENT_RAW_MAX).map(lambda raw: raw * 0.01),
    state=states,
    cmd_fresh=st.booleans(),
    current_clipped=st.booleans(),
)
heartbeats = st.builds(
    Heartbeat,
    node_id=nodes,
    state=states,
    faults=st.integers(0, 255).map(FaultFlags),
    rejected_total=st.integers(0, 0xFFFF),
    last_reject=st.none() | st.sampled_from(list(RejectReason)),
    counter=st.integers(0, 255),
    session=st.integers(0, 0xFFFF),
)
nmts = st.builds(
    NmtCommand,
    command=st.sampled_from(list(NmtCommandCode)),
    node_id=st.sampled_from((0, *CFG.node_ids)),
    session=st.integers(0, 0xFFFF),
)
syncs = st.builds(Sync, counter=st.integers(0, 255))
messages = commands | feedbacks | heartbeats | nmts | syncs


def _same(decoded, original) -> None:
    assert type(decoded) is type(original)
    for name in original.__dataclass_fields__:
        a, b = getattr(decoded, name), getattr(original, name)
        if isinstance(b, float):
            assert math.isclose(a, b, abs_tol=1e-9), name
        else:
            assert a == b, name


@settings(deadline=None)
@given(messages)
def test_round_trip(msg) -> None:
    _same(decode(encode(msg, CFG), CFG), msg)


# ------------------------------------------------------------- DBC
def _dbc_name(msg) -> str:
    kind = {VoltageCommand: "Command", Feedback: "Feedback", Heartbeat: "Heartbeat"}.get(type(msg))
    return f"{kind}_{msg.node_id}" if kind else {NmtCommand: "NMT", Sync: "SYNC"}[type(msg)]


_FLAG_SIGNALS = {
    "HbFaultWatchdog": FaultFlags.WATCHDOG,
    "HbFaultEstop": FaultFlags.ESTOP,
    "HbFaultBadFrames": FaultFlags.BAD_FRAMES,
    "HbFaultOvercurrent": FaultFlags.OVERCURRENT,
    "HbFaultSupply": FaultFlags.SUPPLY,
    "HbFaultOvertemp": FaultFlags.OVERTEMP,
    "HbFaultEncoder": FaultFlags.ENCODER,
    "HbFaultInternal": FaultFlags.INTERNAL,
}


def _expected_signals(msg) -> dict[str, float]:
    """Physical signal values the DBC must give for ``msg``."""
    if isinstance(msg, VoltageCommand):
        return {"CmdVoltage": msg.voltage_v, "CmdAlive": msg.alive, "CmdEnable": int(msg.enable), "CmdSession": msg.session}
    if isinstance(msg, Feedback):
        return {
            "FbCounts": msg.counts_raw,
            "FbCurrent": msg.current_a,
            "FbState": int(msg.state),
            "FbCmdFresh": int(msg.cmd_fresh),
            "FbCurrentClipped": int(msg.current_clipped),
            "FbCycleEcho": msg.cycle_echo,
        }
    if isinstance(msg, Heartbeat):
        out = {name: int(bool(msg.faults & flag)) for name, flag in _FLAG_SIGNALS.items()}
        last = 0 if msg.last_reject is None else int(msg.last_reject)
        return out | {
            "HbState": int(msg.state), "HbRejected": msg.rejected_total, "HbLastReject": last, "HbCounter": msg.counter,
            "HbSession": msg.session,
        }
    if isinstance(msg, NmtCommand):
        return {"NmtCommand": int(msg.command), "NmtNode": msg.node_id, "NmtSession": msg.session}
    return {"SyncCounter": msg.counter}


def _crc_signal(db_msg) -> str:
    return next(s.name for s in db_msg.signals if s.name.endswith("CRC"))


@settings(deadline=None)
@given(messages)
def test_codec_frames_decode_with_the_dbc(msg) -> None:
    frame = encode(msg, CFG)
    db_msg = DB.get_message_by_frame_id(frame.arbitration_id)
    assert db_msg.name == _dbc_name(msg)
    assert db_msg.length == frame.dlc
    signals = db_msg.decode(frame.data, decode_choices=False)
    for name, value in _expected_signals(msg).items():
        assert signals[name] == pytest.approx(value, abs=1e-9), name
    assert signals[_crc_signal(db_msg)] == frame_crc(frame.arbitration_id, frame.data[:-1])


@settings(deadline=None)
@given(messages)
def test_dbc_encoded_frames_decode_with_the_codec(msg) -> None:
    db_msg = DB.get_message_by_name(_dbc_name(msg))
    signals = _expected_signals(msg) | {_crc_signal(db_msg): 0}
    body = db_msg.encode(signals, strict=True)[:-1]
    frame = CanFrame(db_msg.frame_id, body + bytes((frame_crc(db_msg.frame_id, body),)))
    _same(decode(frame, CFG), msg)


def test_dbc_ids_and_lengths_match_default_config() -> None:
    expected = {
        "NMT": (CFG.nmt_id, 5),
        "SYNC": (CFG.sync_id, 2),
        **{f"Command_{n}": (CFG.command_id(n), 7) for n in CFG.node_ids},
        **{f"Feedback_{n}": (CFG.feedback_id(n), 8) for n in CFG.node_ids},
        **{f"Heartbeat_{n}": (CFG.heartbeat_id(n), 8) for n in CFG.node_ids},
    }
    assert {m.name: (m.frame_id, m.length) for m in DB.messages} == expected
    assert not any(m.is_extended_frame for m in DB.messages)


# ------------------------------------------------------- rejections
def _cmd_frame(body: bytes, ident: int = 0x201, **flags: bool) -> CanFrame:
    return CanFrame(ident, body + bytes((frame_crc(ident, body),)), **flags)


def _reason(frame: CanFrame, cfg: ProtocolConfig = CFG) -> RejectReason:
    with pytest.raises(FrameRejected) as info:
        decode(frame, cfg)
    assert isinstance(info.value, FrameError)
    assert info.value.frame == frame
    return info.value.reason


def test_decode_rejections() -> None:
    good = encode(VoltageCommand(1, 1.0, True, 1), CFG)
    assert _reason(CanFrame(0x555, good.data)) is RejectReason.UNKNOWN_ID
    assert _reason(CanFrame(0x201, good.data, is_extended_id=True)) is RejectReason.EXTENDED_ID
    assert _reason(CanFrame(0x201, b"", is_remote_frame=True)) is RejectReason.REMOTE_FRAME
    assert _reason(CanFrame(0x201, b"\x00", is_error_frame=True)) is RejectReason.ERROR_FRAME
    assert _reason(CanFrame(0x201, good.data + b"\x00")) is RejectReason.WRONG_DLC
    assert _reason(CanFrame(0x201, good.data[:-1] + bytes((good.data[-1] ^ 1,)))) is RejectReason.BAD_CRC
    # the CRC covers the id: node 1's command replayed as node 2's fails
    assert _reason(CanFrame(0x202, good.data)) is RejectReason.BAD_CRC
    for reserved in (0x20, 0x40, 0x80):  # bits 13..15 of bytes 2-3
        body = good.data[:3] + bytes((good.data[3] | reserved,)) + good.data[4:-1]
        assert _reason(_cmd_frame(body)) is RejectReason.RESERVED_BITS
    tail = b"\x01\x10\x00\x00"
    assert _reason(_cmd_frame((24_001).to_bytes(2, "little", signed=True) + tail)) is RejectReason.OUT_OF_RANGE
    assert _reason(_cmd_frame((-32768).to_bytes(2, "little", signed=True) + tail)) is RejectReason.OUT_OF_RANGE
    # the session is covered by the CRC: a replay cannot be re-labelled with the current session
    relabelled = good.data[:4] + b"\x01\x00" + good.data[-1:]
    assert _reason(CanFrame(0x201, relabelled)) is RejectReason.BAD_CRC


def test_decode_out_of_range_fields() -> None:
    fb_state3 = bytes(4) + (0x3 << 12).to_bytes(2, "little") + b"\x00"
    assert _reason(_cmd_frame(fb_state3, 0x181)) is RejectReason.OUT_OF_RANGE
    narrow = ProtocolConfig(counts_width_bits=16)
    big_counts = (0x10000).to_bytes(4, "little") + bytes(3)
    assert _reason(_cmd_frame(big_counts, 0x181), narrow) is RejectReason.OUT_OF_RANGE
    assert _reason(_cmd_frame(bytes((3, 0, 0, 0, 0, 0, 0)), 0x701)) is RejectReason.OUT_OF_RANGE  # state 3
    assert _reason(_cmd_frame(bytes((50 << 2, 0, 0, 0, 0, 0, 0)), 0x701)) is RejectReason.OUT_OF_RANGE  # reason 50
    assert _reason(_cmd_frame(bytes((9, 0, 0, 0)), 0x000)) is RejectReason.OUT_OF_RANGE
    assert _reason(_cmd_frame(bytes((1, 128, 0, 0)), 0x000)) is RejectReason.OUT_OF_RANGE


@pytest.mark.parametrize(
    ("msg", "reason"),
    [
        (VoltageCommand(1, math.nan, True, 0), RejectReason.NON_FINITE),
        (VoltageCommand(1, math.inf, True, 0), RejectReason.NON_FINITE),
        (VoltageCommand(1, 24.0006, True, 0), RejectReason.OUT_OF_RANGE),
        # finite, but scaled to raw units beyond the float range: a clear rejection, not an OverflowError
        (VoltageCommand(1, 1.797693134862316e305, True, 0), RejectReason.OUT_OF_RANGE),
        (VoltageCommand(1, -1e308, True, 0), RejectReason.OUT_OF_RANGE),
        (VoltageCommand(3, 1.0, True, 0), RejectReason.OUT_OF_RANGE),
        (VoltageCommand(1, 1.0, True, 4096), RejectReason.OUT_OF_RANGE),
        (VoltageCommand(1, 1.0, True, 0, 0x10000), RejectReason.OUT_OF_RANGE),
        (NmtCommand(NmtCommandCode.ENABLE, 1, -1), RejectReason.OUT_OF_RANGE),
        (Heartbeat(1, DriveState.ENABLED, FaultFlags.NONE, session=0x10000), RejectReason.OUT_OF_RANGE),
        (Feedback(1, 0, 0, math.nan, DriveState.DISABLED), RejectReason.NON_FINITE),
        (Feedback(1, 0, 0, 20.48, DriveState.DISABLED), RejectReason.OUT_OF_RANGE),
        (Feedback(1, 0, 0, 1.7e307, DriveState.DISABLED), RejectReason.OUT_OF_RANGE),
        (Feedback(1, 0, 2**32, 0.0, DriveState.DISABLED), RejectReason.OUT_OF_RANGE),
        (Feedback(1, 256, 0, 0.0, DriveState.DISABLED), RejectReason.OUT_OF_RANGE),
        (Sync(-1), RejectReason.OUT_OF_RANGE),
        (NmtCommand(NmtCommandCode.ENABLE, 9), RejectReason.OUT_OF_RANGE),
        (Heartbeat(1, DriveState.FAULT, FaultFlags.NONE, counter=256), RejectReason.OUT_OF_RANGE),
    ],
)
def test_encode_rejections(msg, reason: RejectReason) -> None:
    with pytest.raises(FrameRejected) as info:
        encode(msg, CFG)
    assert info.value.reason is reason
    assert str(reason) in str(info.value)


def test_encode_refuses_non_messages() -> None:
    with pytest.raises(FrameError, match="not a protocol message"):
        encode("hello", CFG)  # type: ignore[arg-type]


def test_alive_counter_window() -> None:
    assert alive_step(None, 9, 3) is None  # no reference yet
    assert alive_step(4094, 4095, 3) is None
    assert alive_step(4094, 1, 3) is None  # wraps: step 3
    assert alive_step(5, 5, 3) is RejectReason.REPEATED_COUNTER
    assert alive_step(5, 9, 3) is RejectReason.STALE_COUNTER  # step 4 > window
    assert alive_step(5, 4, 3) is RejectReason.STALE_COUNTER  # backwards = replay
    # the 12-bit counter: a command from 13..15 back (accepted by the old 4-bit counter) is stale
    for back in (13, 14, 15, 4092):
        assert alive_step(100, (100 - back) % 4096, 3) is RejectReason.STALE_COUNTER


def test_next_session_steps_and_wraps() -> None:
    assert next_session(7) == 8 and next_session(0xFFFF) == 0


def test_describe_faults_names_every_flag() -> None:
    assert describe_faults(0x05) == "WATCHDOG, BAD_FRAMES (flags 0x05)"
    assert describe_faults(FaultFlags.ESTOP) == "ESTOP (flags 0x02)"
    assert describe_faults(0) == "no fault flag reported (flags 0x00)"


# ------------------------------------------------------------ config
def test_config_validation() -> None:
    with pytest.raises(ValidationError, match="must differ"):
        ProtocolConfig(left_node_id=2, right_node_id=2)
    with pytest.raises(ValidationError, match="share the CAN id"):
        ProtocolConfig(sync_id=0x181)
    with pytest.raises(ValidationError, match="exceeds the 11-bit"):
        ProtocolConfig(heartbeat_base_id=0x7F0, right_node_id=0x20)
    with pytest.raises(ValidationError, match="extra"):
        ProtocolConfig(bitrate=5)  # type: ignore[call-arg]
    moved = ProtocolConfig(command_base_id=0x300, left_node_id=5, right_node_id=6)
    frame = encode(VoltageCommand(6, 2.0, True, 0, 9), moved)
    assert frame.arbitration_id == 0x306
    assert decode(frame, moved) == VoltageCommand(6, 2.0, True, 0, 9)


# ----------------------------------------------------------- helpers
@settings(deadline=None)
@given(width=st.integers(8, 32), prev=st.integers(0, 2**32 - 1), delta=st.integers(-(2**7), 2**7 - 1))
def test_unwrap_counts_recovers_small_deltas(width: int, prev: int, delta: int) -> None:
    prev %= 1 << width
    raw = (prev + delta) % (1 << width)
    assert unwrap_counts(prev, raw, width) == delta


def test_unwrap_and_sign_extend_examples() -> None:
    assert unwrap_counts(0xFFFF_FFFE, 0x0000_0003, 32) == 5
    assert unwrap_counts(0x0000_0003, 0xFFFF_FFFE, 32) == -5
    assert sign_extend(0xFFFF_FFFF, 32) == -1 and sign_extend(5, 32) == 5


# ---------------------------------------------------------- bus load
def test_frame_bits() -> None:
    assert frame_bits_worst_case(8) == 135
    assert frame_bits_worst_case(8, extended=True) == 160
    assert frame_bits_worst_case(0) == 55  # 47 fixed + floor(33/4) stuff bits
    assert [frame_bits_worst_case(n) for n in (2, 3, 4, 7)] == [75, 85, 95, 125]
    with pytest.raises(ValueError):
        frame_bits_worst_case(9)


def test_bus_load_budget() -> None:
    # the figures of docs/protocol.md and the README: command 7 bytes, heartbeat 8
    assert cycle_bits(2) == 2 * 125 + 75 + 2 * 135 == 595
    at_1m = bus_load(1000.0, 1_000_000)
    assert at_1m.load == pytest.approx((595_000 + 2 * 135 * 10) / 1e6)
    assert at_1m.cycle_airtime_ns == 595_000
    assert at_1m.max_rate_hz_at_half_load == pytest.approx((500_000 - 2700) / 595)
    at_500k = bus_load(1000.0, 500_000)
    assert at_500k.load > 1.0  # 1 kHz does not fit on a 500 kbit/s bus
    assert at_500k.max_rate_hz_at_half_load == pytest.approx((250_000 - 2700) / 595)
    assert round(bus_load(500.0, 500_000).load * 100, 1) == 60.0
    assert round(bus_load(500.0, 1_000_000).load * 100, 1) == 30.0
