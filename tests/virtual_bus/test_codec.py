"""The pure socketcand codec: byte literals, round trips, and python-can's own conversions."""

from __future__ import annotations

import json

import can
import pytest
from can.interfaces.socketcand.socketcand import (
    convert_ascii_message_to_can_message,
    convert_can_message_to_ascii_message,
)
from hypothesis import given
from hypothesis import strategies as st

from spray_hil.frames import CanFrame
from spray_hil.virtual_bus.codec import (
    extract_messages,
    format_error,
    format_frame,
    format_send,
    format_stats,
    message_words,
    parse_received,
    parse_send,
    parse_stats,
)

T_NS = 1_700_000_000_123_456_789  # stamps carry microseconds: ...123456


def data_frames() -> st.SearchStrategy[CanFrame]:
    return st.builds(
        lambda ext, can_id, data: CanFrame(can_id & (0x1FFFFFFF if ext else 0x7FF), data, is_extended_id=ext),
        st.booleans(), st.integers(0, 0x1FFFFFFF), st.binary(max_size=8))


def remote_frames() -> st.SearchStrategy[tuple[CanFrame, int]]:
    return st.tuples(st.builds(
        lambda ext, can_id: CanFrame(can_id & (0x1FFFFFFF if ext else 0x7FF), b"", is_extended_id=ext,
                                     is_remote_frame=True),
        st.booleans(), st.integers(0, 0x1FFFFFFF)), st.integers(0, 8))


# -- byte literals --------------------------------------------------------------------------------

def test_send_literals_parse_to_frames() -> None:
    assert parse_send("send", ["123", "2", "1", "ff"]) == (CanFrame(0x123, b"\x01\xff"), 2)
    assert parse_send("send", ["1ABCDEF0", "0"]) == (CanFrame(0x1ABCDEF0, b"", is_extended_id=True), 0)
    assert parse_send("send", ["00000001", "0"])[0].is_extended_id  # 8 digits: extended, whatever the value
    assert parse_send("sendrtr", ["7FF", "3"]) == (CanFrame(0x7FF, b"", is_remote_frame=True), 3)


def test_frames_format_to_send_literals() -> None:
    assert format_send(CanFrame(0x123, b"\x01\xff")) == b"< send 123 2 01 FF >"
    assert format_send(CanFrame(0x5, b"")) == b"< send 005 0 >"
    assert format_send(CanFrame(0x1ABCDEF0, b"\xaa", is_extended_id=True)) == b"< send 1ABCDEF0 1 AA >"
    assert format_send(CanFrame(0x1ABCDEF0, b"", is_extended_id=True, is_remote_frame=True), 3) == \
        b"< sendrtr 1ABCDEF0 3 >"


def test_hub_to_client_literals() -> None:
    assert format_frame(CanFrame(0x181, bytes.fromhex("DEADBEEF")), T_NS) == \
        b"< frame 181 1700000000.123456 DEADBEEF >"
    assert format_frame(CanFrame(0x181, b""), T_NS) == b"< frame 181 1700000000.123456  >"
    assert format_frame(CanFrame(0x100, b"", is_remote_frame=True), T_NS, 4) == \
        b"< rtr 100 1700000000.123456 4 >"
    assert format_frame(CanFrame(0x1ABCDEF0, b"", is_extended_id=True, is_remote_frame=True), 5_000, 0) == \
        b"< rtr 1ABCDEF0 0.000005 0 >"
    assert format_error(0x40, T_NS) == b"< error 040 1700000000.123456 >"


def test_client_side_parse_of_hub_literals() -> None:
    t_us_ns = T_NS // 1000 * 1000
    assert parse_received(b"< frame 181 1700000000.123456 DEADBEEF >") == (
        CanFrame(0x181, bytes.fromhex("DEADBEEF"), timestamp_ns=t_us_ns), 4)
    assert parse_received(b"< frame 181 1700000000.123456  >") == (CanFrame(0x181, b"", timestamp_ns=t_us_ns), 0)
    assert parse_received(b"< rtr 1ABCDEF0 0.000005 3 >") == (
        CanFrame(0x1ABCDEF0, b"", is_extended_id=True, is_remote_frame=True, timestamp_ns=5_000), 3)
    frame, dlc = parse_received(b"< error 100 1.000000 >")
    assert (frame.is_error_frame, frame.arbitration_id, frame.timestamp_ns, dlc) == (True, 0x100, 10**9, 0)


@pytest.mark.parametrize("line", [b"< frame 181 1.5 00 >", b"< frame 800 1.000000 00 >", b"< frame 181 1.000000 0 >",
                                  b"< frame 181 1.000000 001122334455667788 >", b"< rtr 181 1.000000 9 >",
                                  b"< rtr 181 1.000000 >", b"< ok >", b"< error 40 x >", b"< frame >"])
def test_malformed_hub_lines_are_rejected(line: bytes) -> None:
    with pytest.raises(ValueError):
        parse_received(line)


@pytest.mark.parametrize("args", [[], ["123"], ["zz", "0"], ["800", "0"], ["123", "9"], ["123", "2", "01"],
                                  ["123", "1", "100"], ["123", "1", "g"], ["FFFFFFFF", "0"], ["123", "-1"],
                                  ["123", "٣"]])
def test_malformed_send_commands_are_rejected(args: list[str]) -> None:
    with pytest.raises(ValueError):
        parse_send("send", args)


def test_sendrtr_takes_no_data_and_only_send_commands_parse() -> None:
    with pytest.raises(ValueError, match="no data"):
        parse_send("sendrtr", ["123", "1", "00"])
    with pytest.raises(ValueError, match="not a send"):
        parse_send("frame", ["123", "0"])


def test_message_words_and_stats_reply() -> None:
    assert message_words(b"< open  can0 >") == ["open", "can0"]
    assert message_words(b"<\xff>") == [] and message_words(b"<  >") == []
    snap = {"schema": "x", "totals": {"frames_in": 3}}
    reply = format_stats(snap)
    assert reply == b'< stats {"schema":"x","totals":{"frames_in":3}} >'
    assert parse_stats(reply) == snap
    with pytest.raises(ValueError):
        parse_stats(b"< stats [1] >")


# -- round trips ------------------------------------------------------------------------------------

@given(data_frames())
def test_send_round_trip(frame: CanFrame) -> None:
    words = message_words(format_send(frame))
    assert parse_send(words[0], words[1:]) == (frame, len(frame.data))


@given(remote_frames())
def test_sendrtr_round_trip(remote: tuple[CanFrame, int]) -> None:
    frame, dlc = remote
    words = message_words(format_send(frame, dlc))
    assert parse_send(words[0], words[1:]) == (frame, dlc)


@given(st.one_of(data_frames().map(lambda f: (f, len(f.data))), remote_frames()), st.integers(0, 2**62))
def test_received_round_trip(sent: tuple[CanFrame, int], t_ns: int) -> None:
    frame, dlc = sent
    got, got_dlc = parse_received(format_frame(frame, t_ns, dlc))
    assert got_dlc == dlc
    assert got == CanFrame(frame.arbitration_id, frame.data, is_extended_id=frame.is_extended_id,
                           is_remote_frame=frame.is_remote_frame, timestamp_ns=t_ns // 1000 * 1000)


@given(st.dictionaries(st.text(max_size=5), st.integers() | st.text(max_size=5), max_size=5))
def test_stats_round_trip(snap: dict) -> None:
    assert parse_stats(format_stats(snap)) == json.loads(json.dumps(snap))


# -- python-can's own socketcand conversions --------------------------------------------------------

@given(data_frames())
def test_stock_client_send_lines_parse_to_the_same_frame(frame: CanFrame) -> None:
    line = convert_can_message_to_ascii_message(can.Message(
        arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=frame.is_extended_id))
    words = message_words(line.encode())
    assert parse_send(words[0], words[1:]) == (frame, len(frame.data))


@given(data_frames(), st.integers(0, 2**62))
def test_hub_frame_lines_parse_in_the_stock_client(frame: CanFrame, t_ns: int) -> None:
    parsed = convert_ascii_message_to_can_message(format_frame(frame, t_ns).decode())
    assert parsed is not None
    assert (parsed.arbitration_id, parsed.is_extended_id, bytes(parsed.data)) == (
        frame.arbitration_id, frame.is_extended_id, frame.data)
    assert parsed.timestamp == pytest.approx(t_ns // 1000 / 1e6, abs=1e-6, rel=1e-15)


# -- framing ----------------------------------------------------------------------------------------

@given(st.lists(st.sampled_from([b"< send 123 0 >", b"< echo >", b"< send 1ABCDEF0 2 1 ff >"]), max_size=20),
       st.lists(st.integers(0, 400), max_size=10))
def test_framing_is_independent_of_how_tcp_splits_the_stream(msgs: list[bytes], cuts: list[int]) -> None:
    stream = b" \n".join(msgs)
    buf, got = bytearray(), []
    points = sorted({min(c, len(stream)) for c in cuts} | {len(stream)})
    prev = 0
    for point in points:
        buf += stream[prev:point]
        prev = point
        out, bad, garbage = extract_messages(buf, 256)
        assert (bad, garbage) == (0, 0)
        got += out
    assert got == msgs and not buf


def test_framing_counts_garbage_and_bad_messages() -> None:
    buf = bytearray(b"junk < send 1 0 > <<> < send " + b"1" * 300 + b" >x< echo >< unterminated")
    out, bad, garbage = extract_messages(buf, 256)
    assert out == [b"< send 1 0 >", b"<>", b"< echo >"]
    assert bad == 2  # "<" restarted by "<", and the over-long send
    assert garbage == len("junk") + len("x")
    assert bytes(buf) == b"< unterminated"


def test_unterminated_tail_longer_than_the_limit_is_discarded() -> None:
    buf = bytearray(b"< send " + b"1" * 300)
    assert extract_messages(buf, 256) == ([], 1, 0) and not buf
