"""CanFrame validation and the candump log format."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spray_hil.errors import FrameError
from spray_hil.frames import MAX_STAMP_AGE_NS, CanFrame, bus_arrival_ns, format_candump, parse_candump


def test_candump_format_examples() -> None:
    frame = CanFrame(0x123, bytes.fromhex("DEADBEEF"), timestamp_ns=1_700_000_000_123_456_789)
    assert str(frame) == "(1700000000.123456) can0 123#DEADBEEF"
    assert format_candump(frame, "vcan0") == "(1700000000.123456) vcan0 123#DEADBEEF"
    assert format_candump(CanFrame(0x1ABCDE, b"\x01", is_extended_id=True)) == "(0.000000) can0 001ABCDE#01"
    assert format_candump(CanFrame(0x201, b"", is_remote_frame=True)) == "(0.000000) can0 201#R"
    assert format_candump(CanFrame(0x080, b"")) == "(0.000000) can0 080#"
    err = CanFrame(0x4, bytes(8), is_error_frame=True)
    assert format_candump(err) == "(0.000000) can0 20000004#0000000000000000"
    chan, back = parse_candump(format_candump(err))
    assert chan == "can0" and back.is_error_frame and back.arbitration_id == 4


@settings(deadline=None)
@given(
    ext=st.booleans(),
    rtr=st.booleans(),
    ident=st.integers(0, 0x1FFFFFFF),
    data=st.binary(max_size=8),
    usecs=st.integers(0, 2**50),
    chan=st.sampled_from(["can0", "vcan0", "hub-1"]),
)
def test_candump_round_trip(ext: bool, rtr: bool, ident: int, data: bytes, usecs: int, chan: str) -> None:
    frame = CanFrame(
        ident if ext else ident & 0x7FF,
        b"" if rtr else data,
        is_extended_id=ext,
        is_remote_frame=rtr,
        timestamp_ns=usecs * 1000,
    )
    assert parse_candump(format_candump(frame, chan)) == (chan, frame)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"arbitration_id": 0x800, "data": b""}, "standard"),
        ({"arbitration_id": 0x2000_0000, "data": b"", "is_extended_id": True}, "extended"),
        ({"arbitration_id": -1, "data": b""}, "out of range"),
        ({"arbitration_id": 1, "data": bytes(9)}, "at most 8"),
        ({"arbitration_id": 1, "data": "ab"}, "bytes"),
        ({"arbitration_id": True, "data": b""}, "int"),
        ({"arbitration_id": 1, "data": b"\x01", "is_remote_frame": True}, "no data"),
        ({"arbitration_id": 1, "data": b"", "is_remote_frame": True, "is_error_frame": True}, "both"),
        ({"arbitration_id": 1, "data": b"", "timestamp_ns": -5}, "timestamp_ns"),
        ({"arbitration_id": 1, "data": b"", "timestamp_ns": 1.5}, "timestamp_ns"),
    ],
)
def test_invalid_frames(kwargs: dict, match: str) -> None:
    with pytest.raises(FrameError, match=match):
        CanFrame(**kwargs)


def test_frame_is_immutable_and_normalises_bytearray() -> None:
    frame = CanFrame(0x10, bytearray(b"\x01\x02"))
    assert frame.data == b"\x01\x02" and isinstance(frame.data, bytes) and frame.dlc == 2
    with pytest.raises(AttributeError):
        frame.data = b""  # type: ignore[misc]
    assert hash(frame) == hash(CanFrame(0x10, b"\x01\x02"))


@pytest.mark.parametrize("line", ["", "123#00", "(1.5) can0 123#00", "(1.000000) can0 12#00", "(1.000000) can0 123#0"])
def test_parse_rejects_malformed_lines(line: str) -> None:
    with pytest.raises(FrameError):
        parse_candump(line)


def test_bad_channel_name() -> None:
    with pytest.raises(FrameError, match="channel"):
        format_candump(CanFrame(1, b""), "can 0")


@pytest.mark.parametrize(("stamp", "expected"), [
    (9_999_700_000, 4_999_700_000),  # 300 µs before the reading: 300 µs before on the reader's clock
    (10_000_000_000, 5_000_000_000),  # stamped as it was read
    (0, 5_000_000_000),  # unstamped: the reading
    (10_000_000_001, 5_000_000_000),  # from the future: another clock's
    (10_000_000_000 - MAX_STAMP_AGE_NS - 1, 5_000_000_000),  # older than the bound: another clock's
    (10_000_000_000 - MAX_STAMP_AGE_NS, 4_000_000_000),
])
def test_bus_arrival_maps_a_wall_clock_stamp_onto_the_readers_clock(stamp: int, expected: int) -> None:
    assert bus_arrival_ns(stamp, 5_000_000_000, 10_000_000_000) == expected


@settings(max_examples=200)
@given(stamp=st.integers(-2**62, 2**62), now=st.integers(0, 2**62), wall=st.integers(0, 2**62))
def test_bus_arrival_is_never_after_the_reading_nor_further_back_than_the_bound(stamp: int, now: int, wall: int) -> None:
    assert now - MAX_STAMP_AGE_NS <= bus_arrival_ns(stamp, now, wall) <= now
