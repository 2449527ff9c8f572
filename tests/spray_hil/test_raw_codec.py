"""The drives' raw-frame codec against the reference codec (spray_hil/protocol.py), byte for byte."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spray_hil.crc import frame_crc
from spray_hil.drive_logic import DriveNode
from spray_hil.frames import CanFrame
from spray_hil.protocol import (
    CURRENT_RAW_MAX,
    CURRENT_RAW_MIN,
    CURRENT_SCALE_A,
    DriveState,
    Feedback,
    FrameRejected,
    NmtCommand,
    NmtCommandCode,
    ProtocolConfig,
    Sync,
    VoltageCommand,
    decode,
    encode_command,
    encode_feedback,
    encode_nmt,
    encode_sync,
)
from spray_hil.raw_codec import RawDriveCodec, RawMasterCodec

CONFIGS = [ProtocolConfig(),
           ProtocolConfig(sync_id=0x7F0, command_base_id=0x300, left_node_id=5, right_node_id=77, voltage_limit_v=12.0,
                          counts_width_bits=16)]


def _reference(cfg: ProtocolConfig, id_word: int, data: bytes) -> object:
    try:
        return decode(CanFrame(id_word, data), cfg)
    except FrameRejected as exc:
        return exc


@st.composite
def near_valid_frames(draw: st.DrawFn, cfg: ProtocolConfig) -> tuple[int, bytes]:
    """Frames around the valid ones: every kind of id, right and wrong lengths, CRCs, reserved bits, voltages."""
    kind = draw(st.sampled_from(["command", "sync", "other", "random"]))
    if kind == "command":
        node = draw(st.sampled_from(cfg.node_ids))
        ident = cfg.command_id(node)
        limit = round(cfg.voltage_limit_v / 0.001)
        raw_v = draw(st.one_of(st.integers(-32768, 32767), st.sampled_from([-limit - 1, -limit, limit, limit + 1]),
                               st.integers(-limit - 3, -limit + 3), st.integers(limit - 3, limit + 3)))
        word = draw(st.one_of(st.integers(0, 0x1FFF), st.integers(0, 0xFFFF)))  # reserved bits clear, or anything
        body = raw_v.to_bytes(2, "little", signed=True) + word.to_bytes(2, "little") + draw(st.binary(min_size=2,
                                                                                                     max_size=2))
    elif kind == "sync":
        ident, body = cfg.sync_id, draw(st.binary(min_size=1, max_size=1))
    elif kind == "other":
        ident = draw(st.sampled_from([cfg.nmt_id, *(cfg.feedback_id(n) for n in cfg.node_ids),
                                      *(cfg.heartbeat_id(n) for n in cfg.node_ids)]))
        body = draw(st.binary(min_size=1, max_size=7))
    else:
        ident, body = draw(st.integers(0, 0x7FF)), draw(st.binary(max_size=7))
    data = body + bytes(((frame_crc(ident, body) ^ draw(st.sampled_from([0, 0, 0, 1, 0x80]))),))
    data = data[:draw(st.integers(0, len(data)))] if draw(st.integers(0, 9)) == 0 else data  # sometimes cut short
    return ident, data


@pytest.mark.parametrize("cfg", CONFIGS, ids=["default", "other-ids"])
@given(data=st.data())
@settings(max_examples=400)
def test_decode_is_the_reference_decode_or_defers_to_it(cfg: ProtocolConfig, data: st.DataObject) -> None:
    ident, payload = data.draw(near_valid_frames(cfg))
    codec = RawDriveCodec(cfg)
    padded = payload.ljust(8, b"\xA5")  # a record's padding is never read
    got = codec.decode(ident, len(payload), padded)
    ref = _reference(cfg, ident, payload)
    if got is None:  # deferred: only what the reference refuses, or a message this codec does not take
        assert isinstance(ref, FrameRejected) or not isinstance(ref, (VoltageCommand, Sync))
    else:
        assert got == ref
        assert type(got) is type(ref)


@pytest.mark.parametrize("cfg", CONFIGS, ids=["default", "other-ids"])
@given(node_pick=st.integers(0, 1), raw_v=st.integers(-32768, 32767), enable=st.booleans(),
       alive=st.integers(0, 4095), session=st.integers(0, 0xFFFF), counter=st.integers(0, 255))
def test_every_valid_command_and_sync_is_taken_by_the_fast_decoder(
        cfg: ProtocolConfig, node_pick: int, raw_v: int, enable: bool, alive: int, session: int, counter: int) -> None:
    codec = RawDriveCodec(cfg)
    limit = round(cfg.voltage_limit_v / 0.001)
    if abs(raw_v) <= limit:
        frame = encode_command(VoltageCommand(cfg.node_ids[node_pick], raw_v * 0.001, enable, alive, session), cfg)
        got = codec.decode(frame.arbitration_id, len(frame.data), frame.data + b"\0")
        assert got is not None and got == decode(frame, cfg)
    sync = encode_sync(Sync(counter), cfg)
    assert codec.decode(sync.arbitration_id, 2, sync.data.ljust(8, b"\0")) == Sync(counter)


def test_flagged_and_unknown_frames_are_left_to_the_reference() -> None:
    cfg = ProtocolConfig()
    codec = RawDriveCodec(cfg)
    cmd = encode_command(VoltageCommand(1, 1.0, True, 5, 7), cfg)
    nmt = encode_nmt(NmtCommand(NmtCommandCode.ENABLE, 1, 7), cfg)
    for flag in (0x8000_0000, 0x4000_0000, 0x2000_0000):  # the same id with EFF, RTR or ERR set
        assert codec.decode(cmd.arbitration_id | flag, 7, cmd.data + b"\0") is None
    assert codec.decode(nmt.arbitration_id, len(nmt.data), nmt.data.ljust(8, b"\0")) is None  # NMT: the reference's


@pytest.mark.parametrize("cfg", CONFIGS, ids=["default", "other-ids"])
@given(node_pick=st.integers(0, 1), echo=st.integers(0, 255), counts=st.integers(0, 2**32 - 1),
       raw_i=st.integers(CURRENT_RAW_MIN, CURRENT_RAW_MAX), state=st.sampled_from(list(DriveState)),
       fresh=st.booleans(), clipped=st.booleans())
def test_feedback_bytes_are_the_reference_encoders(cfg: ProtocolConfig, node_pick: int, echo: int, counts: int,
                                                   raw_i: int, state: DriveState, fresh: bool, clipped: bool) -> None:
    codec = RawDriveCodec(cfg)
    counts %= 1 << cfg.counts_width_bits
    node = cfg.node_ids[node_pick]
    ref = encode_feedback(Feedback(node, echo, counts, raw_i * CURRENT_SCALE_A, state, fresh, clipped), cfg)
    assert codec.feedback(node, echo, counts, raw_i, state, fresh, clipped) == (ref.arbitration_id, ref.data)


def test_every_current_code_survives_the_scale_round_trip() -> None:
    """The fast encoder takes the raw current code; the reference re-derives it from code × 10 mA."""
    cfg = ProtocolConfig()
    codec = RawDriveCodec(cfg)
    for raw_i in range(CURRENT_RAW_MIN, CURRENT_RAW_MAX + 1):
        ref = encode_feedback(Feedback(1, 3, 12345, raw_i * CURRENT_SCALE_A, DriveState.ENABLED, True), cfg)
        assert codec.feedback(1, 3, 12345, raw_i, DriveState.ENABLED, True, False)[1] == ref.data


def test_feedback_outside_the_fields_a_node_makes_raises_as_the_reference() -> None:
    cfg = ProtocolConfig()
    codec = RawDriveCodec(cfg)
    for args in ((9, 0, 0, 0), (1, 256, 0, 0), (1, 0, 2**32, 0), (1, 0, -1, 0), (1, 0, 0, CURRENT_RAW_MAX + 1)):
        with pytest.raises(FrameRejected) as fast:
            codec.feedback(*args, DriveState.ENABLED, False, False)  # type: ignore[arg-type]
        with pytest.raises(FrameRejected) as ref:
            encode_feedback(Feedback(args[0], args[1], args[2], args[3] * CURRENT_SCALE_A, DriveState.ENABLED), cfg)
        assert str(fast.value) == str(ref.value)


@given(counts=st.integers(-2**40, 2**40), current=st.floats(allow_nan=False, allow_infinity=False, width=64,
                                                             min_value=-100.0, max_value=100.0),
       cycle=st.integers(0, 10**6))
def test_a_nodes_feedback_fields_encode_as_its_feedback(counts: int, current: float, cycle: int) -> None:
    cfg = ProtocolConfig()
    node = DriveNode(1, cfg)
    ref = encode_feedback(node.feedback(cycle, counts, current), cfg)
    assert RawDriveCodec(cfg).feedback(*node.feedback_fields(cycle, counts, current)) == (ref.arbitration_id, ref.data)


def test_a_non_finite_current_is_refused_as_before() -> None:
    node = DriveNode(1, ProtocolConfig())
    for value in (math.nan, math.inf):
        with pytest.raises(FrameRejected):
            node.feedback_fields(0, 0, value)


# ------------------------------------------------------------------ the master's side


def _outcome(fn: object, *args: object) -> object:
    """What a codec call gives: its value, or its error's type, reason and message."""
    try:
        return fn(*args)  # type: ignore[operator]
    except FrameRejected as exc:
        return ("FrameRejected", exc.reason, str(exc))
    except (ValueError, TypeError) as exc:
        return (type(exc).__name__, str(exc))


@st.composite
def near_valid_feedback(draw: st.DrawFn, cfg: ProtocolConfig) -> CanFrame:
    """Feedback frames around the valid ones (counts, state codes, CRCs, lengths, flags), and other kinds."""
    node = draw(st.sampled_from(cfg.node_ids))
    ident = draw(st.sampled_from([cfg.feedback_id(node), cfg.feedback_id(node), cfg.heartbeat_id(node),
                                  cfg.command_id(node), cfg.sync_id, draw(st.integers(0, 0x7FF))]))
    counts = draw(st.one_of(st.integers(0, (1 << cfg.counts_width_bits) - 1), st.integers(0, 2**32 - 1)))
    word = draw(st.integers(0, 0xFFFF))
    body = counts.to_bytes(4, "little") + word.to_bytes(2, "little") + bytes((draw(st.integers(0, 255)),))
    data = body + bytes(((frame_crc(ident, body) ^ draw(st.sampled_from([0, 0, 0, 1, 0x80]))),))
    data = data[:draw(st.integers(0, 8))] if draw(st.integers(0, 9)) == 0 else data
    flags = draw(st.sampled_from([(False, False, False)] * 6 + [(True, False, False), (False, True, False),
                                                                (False, False, True)]))
    if flags[1]:
        data = b""
    return CanFrame(ident, data, *flags, timestamp_ns=draw(st.integers(0, 2**62)))


@pytest.mark.parametrize("cfg", CONFIGS, ids=["default", "other-ids"])
@given(data=st.data())
@settings(max_examples=500)
def test_master_decode_is_the_reference_decode(cfg: ProtocolConfig, data: st.DataObject) -> None:
    frame = data.draw(near_valid_feedback(cfg))
    got, ref = _outcome(RawMasterCodec(cfg).decode, frame), _outcome(decode, frame, cfg)
    assert got == ref
    assert type(got) is type(ref)


_VOLTS = st.one_of(
    st.floats(-20.0, 20.0), st.floats(allow_nan=True, allow_infinity=True), st.integers(-30, 30),
    st.sampled_from([24.0, -24.0, 24.0005, -24.0005, 23.9995, 12.0, 12.0005, -12.0004999, 1e300, -0.0]),
)


@pytest.mark.parametrize("cfg", CONFIGS, ids=["default", "other-ids"])
@given(node=st.one_of(st.sampled_from([1, 2, 5, 77]), st.integers(-1, 130)), volts=_VOLTS,
       enable=st.one_of(st.booleans(), st.sampled_from([0, 1])),
       alive=st.one_of(st.integers(0, 4095), st.integers(-2, 5000)),
       session=st.one_of(st.integers(0, 0xFFFF), st.integers(-2, 0x10002)), ts=st.integers(0, 2**62))
@settings(max_examples=500)
def test_master_commands_are_the_reference_encoders(cfg: ProtocolConfig, node: int, volts: float, enable: bool,
                                                    alive: int, session: int, ts: int) -> None:
    got = _outcome(RawMasterCodec(cfg).command, node, volts, enable, alive, session, ts)
    ref = _outcome(lambda: encode_command(VoltageCommand(node, volts, enable, alive, session), cfg, ts))
    assert got == ref


def test_a_numpy_voltage_encodes_as_the_reference() -> None:
    import numpy as np

    cfg = ProtocolConfig()
    for v in (np.float64(3.2), np.float32(-1.5), np.float64("nan")):
        got = _outcome(RawMasterCodec(cfg).command, 1, v, True, 3, 4, 5)
        assert got == _outcome(lambda: encode_command(VoltageCommand(1, v, True, 3, 4), cfg, 5))  # noqa: B023


@pytest.mark.parametrize("cfg", CONFIGS, ids=["default", "other-ids"])
def test_master_sync_is_the_reference_encoder(cfg: ProtocolConfig) -> None:
    codec = RawMasterCodec(cfg)
    for counter in (*range(256), -1, 256, True):
        assert _outcome(codec.sync, counter, 7) == _outcome(lambda: encode_sync(Sync(counter), cfg, 7))  # noqa: B023


@pytest.mark.parametrize("cfg", CONFIGS, ids=["default", "other-ids"])
@given(data=st.data())
@settings(max_examples=500)
def test_master_feedback_raw_is_the_reference_decode_or_none(cfg: ProtocolConfig, data: st.DataObject) -> None:
    """The raw frame's fields exactly when the reference decodes that frame to a Feedback, and then its fields."""
    frame = data.draw(near_valid_feedback(cfg))
    flags = ((0x8000_0000 if frame.is_extended_id else 0) | (0x4000_0000 if frame.is_remote_frame else 0)
             | (0x2000_0000 if frame.is_error_frame else 0))
    pad = data.draw(st.sampled_from([b"\0", b"\xff"]))
    fields = RawMasterCodec(cfg).feedback_raw(frame.arbitration_id | flags, len(frame.data), frame.data.ljust(8, pad))
    ref = _outcome(decode, frame, cfg)
    if isinstance(ref, Feedback):
        assert fields is not None and Feedback(*fields) == ref
    else:
        assert fields is None


def test_master_feedback_raw_byte_literals() -> None:
    cfg = ProtocolConfig()
    codec = RawMasterCodec(cfg)
    # node 1: counts 0x01020304, current word 0x5032 (+0.50 A, ENABLED, cmd_fresh), echo 7, its CRC
    ref = encode_feedback(Feedback(1, 7, 0x01020304, 0.5, DriveState.ENABLED, True, False), cfg)
    assert ref.data[:7] == bytes.fromhex("0403020132 50 07".replace(" ", ""))
    assert codec.feedback_raw(ref.arbitration_id, 8, ref.data) == (1, 7, 0x01020304, 0.5, DriveState.ENABLED, True, False)
    bad_crc = ref.data[:7] + bytes((ref.data[7] ^ 1,))
    assert codec.feedback_raw(ref.arbitration_id, 8, bad_crc) is None
    assert codec.feedback_raw(ref.arbitration_id, 7, ref.data) is None  # a wrong DLC
    assert codec.feedback_raw(ref.arbitration_id | 0x8000_0000, 8, ref.data) is None  # extended
    assert codec.feedback_raw(cfg.heartbeat_id(1), 8, ref.data) is None  # another kind


@pytest.mark.parametrize("cfg", CONFIGS, ids=["default", "other-ids"])
@given(node=st.one_of(st.sampled_from([1, 2, 5, 77]), st.integers(-1, 130)), volts=_VOLTS,
       enable=st.one_of(st.booleans(), st.sampled_from([0, 1])),
       alive=st.one_of(st.integers(0, 4095), st.integers(-2, 5000)),
       session=st.one_of(st.integers(0, 0xFFFF), st.integers(-2, 0x10002)), counter=st.integers(-2, 258))
@settings(max_examples=300)
def test_master_raw_payloads_are_the_reference_frames(cfg: ProtocolConfig, node: int, volts: float, enable: bool,
                                                      alive: int, session: int, counter: int) -> None:
    codec = RawMasterCodec(cfg)
    ref = _outcome(lambda: encode_command(VoltageCommand(node, volts, enable, alive, session), cfg))
    got = _outcome(codec.command_raw, node, volts, enable, alive, session)
    assert got == ((ref.arbitration_id, ref.data) if isinstance(ref, CanFrame) else ref)
    ref_sync = _outcome(lambda: encode_sync(Sync(counter), cfg))
    got_sync = _outcome(codec.sync_raw, counter)
    assert got_sync == ((ref_sync.arbitration_id, ref_sync.data) if isinstance(ref_sync, CanFrame) else ref_sync)
