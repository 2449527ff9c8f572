"""The recorder process's fast paths against the straightforward ones they replace.

Frames and states are encoded from the struct records without building objects, and MCAP
messages are written by FastWriter: each must give what its slow twin gives (the same bytes
for frames and for the MCAP file, the same values for states).
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from spray_hil.frames import EXT_ID_MAX, STD_ID_MAX, CanFrame
from spray_hil.runtime import record_wire as wire
from spray_hil.runtime.mcap_writer import FastWriter
from spray_hil.runtime.record_messages import can_frame_json, frame_record_json, state_values_json
from spray_hil.state import LOOP_FIELDS, ROW_FIELDS, WHEEL_FIELDS, example_state, row_of, state_from_row, to_json_bytes


def _body(record: bytes) -> bytes:
    return record[wire.HEADER.size:]


@st.composite
def frames(draw: st.DrawFn) -> CanFrame:
    kind = draw(st.sampled_from(["std", "ext", "rtr", "err"]))
    ext = kind == "ext" or (kind == "err" and draw(st.booleans()))
    return CanFrame(arbitration_id=draw(st.integers(0, EXT_ID_MAX if ext else STD_ID_MAX)),
                    data=b"" if kind == "rtr" else draw(st.binary(max_size=8)), is_extended_id=ext,
                    is_remote_frame=kind == "rtr", is_error_frame=kind == "err",
                    timestamp_ns=draw(st.integers(0, 2**64 - 1)))


@settings(max_examples=300, deadline=None)
@given(frames(), st.sampled_from(["tx", "rx"]))
def test_frame_record_json_is_can_frame_json_byte_for_byte(frame: CanFrame, direction: str) -> None:
    body = _body(wire.pack_frame(123, direction, frame, frame.timestamp_ns))
    assert frame_record_json(body) == can_frame_json(direction, frame.timestamp_ns, frame)


@pytest.mark.parametrize("direction, can_id, flags, dlc", [
    (2, 0x100, 0, 1),            # no such direction
    (0, 0x800, 0, 1),            # a standard id past 11 bits
    (0, EXT_ID_MAX + 1, 1, 1),   # an extended id past 29 bits
    (0, 0x100, 0, 9),            # more than 8 data bytes
    (0, 0x100, 2, 3),            # a remote frame with data
    (0, 0x100, 6, 0),            # remote and error at once
    (0, 0x100, 8, 0),            # an unknown flag
])
def test_frame_record_json_refuses_what_no_can_frame_packs_to(direction: int, can_id: int, flags: int,
                                                              dlc: int) -> None:
    body = wire.FRAME_BODY.pack(direction, 1, can_id, flags, dlc, bytes(8))
    with pytest.raises(ValueError):
        frame_record_json(body)


_FLOAT_NAMES = [n for n, k in LOOP_FIELDS if k == "float"]
_WHEEL_FLOATS = [n for n, k in WHEEL_FIELDS if k == "float"]
_any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
_text = st.text(max_size=12)  # commas, quotes, escapes, non-ASCII: all must survive


@st.composite
def states(draw: st.DrawFn):  # noqa: ANN201 - a LoopState
    base = example_state(cycle=draw(st.integers(0, 2**40)), t_ns=draw(st.integers(0, 2**62)))
    wheels = [dataclasses.replace(w, **{n: draw(_any_float) for n in _WHEEL_FLOATS},
                                  drive_state=draw(_text), fault_flags=draw(st.integers(0, 2**64 - 1)))
              for w in (base.left, base.right)]
    return dataclasses.replace(
        base, **{n: draw(_any_float) for n in _FLOAT_NAMES}, left=wheels[0], right=wheels[1],
        robot=draw(_text), controller=draw(_text), scenario=draw(_text), fault=draw(_text),
        jitter_ns=draw(st.integers(-2**63, 2**63 - 1)), safe_state=draw(st.booleans()))


def _same(a: object, b: object) -> bool:
    """Equal JSON values, floats compared exactly (NaN never appears: it is left out)."""
    if isinstance(a, float) or isinstance(b, float):
        return type(a) is type(b) and a == b and math.copysign(1, a) == math.copysign(1, b)
    if isinstance(a, dict) and isinstance(b, dict):
        return list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    return type(a) is type(b) and a == b


@settings(max_examples=300, deadline=None)
@given(states())
def test_state_values_json_reads_as_the_states_own_json(state) -> None:  # noqa: ANN001
    body = _body(wire.pack_state(1, state))
    fast = json.loads(state_values_json(*wire.unpack_state_values(body)))
    slow = json.loads(to_json_bytes(wire.unpack_state(body)))
    assert _same(fast, slow)


def test_a_state_body_of_the_wrong_length_is_refused() -> None:
    body = _body(wire.pack_state(1, example_state()))
    with pytest.raises(ValueError):
        wire.unpack_state_values(body + b"x")


def _write(cls: type[Writer], messages: list[tuple[int, int, bytes]], compression: CompressionType,
           **kw: int) -> bytes:
    out = io.BytesIO()
    w = cls(out, chunk_size=4096, compression=compression, **kw)
    w.start(profile="", library="test")
    schema = w.register_schema(name="s", encoding="jsonschema", data=b"{}")
    channels = [w.register_channel(topic=f"/t{i}", message_encoding="json", schema_id=schema)
                for i in range(3)]
    w.add_metadata("m", {"k": "v"})
    for i, (channel, t, data) in enumerate(messages):
        w.add_message(channel_id=channels[channel], log_time=t, data=data, publish_time=t + 1,
                      sequence=i % 5)
        if i == len(messages) // 2:
            w.flush()  # a chunk cut by a flush, as the recorder's periodic flush does
    w.finish()
    return out.getvalue()


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
def test_fast_writer_writes_the_librarys_file_byte_for_byte(compression: CompressionType) -> None:
    rng = random.Random(7)
    # out-of-order times and sizes that cross many 4 KiB chunk boundaries
    messages = [(rng.randrange(3), rng.randrange(10**12), rng.randbytes(rng.randrange(600)))
                for _ in range(800)]
    fast = _write(FastWriter, messages, compression)
    assert fast == _write(Writer, messages, compression)
    read = [(m.log_time, m.data) for _, _, m in make_reader(io.BytesIO(fast)).iter_messages(log_time_order=False)]
    assert read == [(t, d) for _, t, d in messages]


def test_fast_writer_at_another_zstd_level_reads_back_the_same() -> None:
    rng = random.Random(8)
    messages = [(rng.randrange(3), rng.randrange(10**12), rng.randbytes(rng.randrange(600)))
                for _ in range(400)]
    data = _write(FastWriter, messages, CompressionType.ZSTD, zstd_level=1)
    assert data != _write(Writer, messages, CompressionType.ZSTD)  # really another compression
    reader = make_reader(io.BytesIO(data))
    summary = reader.get_summary()
    assert summary is not None and summary.statistics.message_count == len(messages)
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    read = [(m.log_time, m.data) for _, _, m in reader.iter_messages(log_time_order=False)]
    assert read == [(t, d) for _, t, d in messages]


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**63 - 1), _any_float, _any_float, _any_float)
def test_pose_and_transform_json_carry_the_values_and_leave_non_finite_out(t_ns: int, x: float, y: float,
                                                                            yaw: float) -> None:
    from spray_hil.runtime.record_messages import pose_json, transform_json

    pose, tf = json.loads(pose_json(t_ns, x, y, yaw)), json.loads(transform_json(t_ns, x, y, yaw))
    assert pose["timestamp"] == tf["timestamp"] == {"sec": t_ns // 10**9, "nsec": t_ns % 10**9}
    for position in (pose["pose"]["position"], tf["translation"]):
        assert [position.get(k) for k in "xy"] == [v if math.isfinite(v) else None for v in (x, y)]
    if math.isfinite(yaw):
        assert pose["pose"]["orientation"]["z"] == math.sin(yaw / 2) == tf["rotation"]["z"]
    else:
        assert "z" not in pose["pose"]["orientation"] and "w" not in tf["rotation"]


@settings(max_examples=300, deadline=None)
@given(states())
def test_a_state_row_packs_to_the_same_bytes_and_reads_back_as_the_state(state) -> None:  # noqa: ANN001
    row = row_of(state)
    assert len(row) == len(ROW_FIELDS)
    assert wire.StatePacker().pack_row(7, row) == wire.pack_state(7, state)
    back = state_from_row(row)
    assert to_json_bytes(back) == to_json_bytes(state)  # NaN-safe equality of every field


_raw_frames = st.lists(st.tuples(
    st.one_of(st.integers(0, STD_ID_MAX), st.integers(0, 2**32 - 1)),  # flag bits and impossible ids too
    st.integers(0, 15), st.integers(0, 2**63 - 1), st.binary(min_size=8, max_size=8)), max_size=4)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(
    st.tuples(st.integers(-1, 2**62), states()),
    st.tuples(st.integers(-1, 2**62), st.sampled_from([0, 1]), st.integers(0, 2**63 - 1), _raw_frames),
    frames().map(lambda f: wire.pack_frame(7, "rx", f, f.timestamp_ns)),
), max_size=8))
def test_a_batch_unpacks_to_the_records_the_loop_would_have_packed(items) -> None:  # noqa: ANN001
    """The recorder process packs a BATCH's rows and frames into exactly the loop's own records (its
    packing in StatePacker.pack_row and pack_raw_frames), and counts the same frames as unpackable."""
    loop_items: list[object] = [(item[0], row_of(item[1])) if len(item) == 2 else item for item in items]
    expected: list[bytes] = []
    expected_failed = 0
    packer = wire.StatePacker()
    for item in loop_items:
        if type(item) is bytes:
            expected.append(item)
        elif len(item) == 2:  # type: ignore[arg-type]
            expected.append(packer.pack_row(*item))  # type: ignore[misc]
        else:
            expected_failed += wire.pack_raw_frames(expected, *item)  # type: ignore[misc]
    record = wire.pack_batch(loop_items)
    assert record is not None
    kind, length, _ = wire.HEADER.unpack_from(record)
    assert kind == wire.BATCH and length == len(record) - wire.HEADER.size
    assert wire.unpack_batch(_body(record), wire.StatePacker()) == (b"".join(expected), expected_failed)


def test_a_batch_msgpack_cannot_write_is_refused_and_a_bad_body_is_an_error() -> None:
    assert wire.pack_batch([(1, (object(),))]) is None  # the loop then packs it itself
    assert wire.pack_batch([(1, (2**64,))]) is None
    with pytest.raises(ValueError, match="msgpack"):
        wire.unpack_batch(b"\xc1", wire.StatePacker())
    with pytest.raises(ValueError, match="array"):
        wire.unpack_batch(wire._batch_encoder.encode({"a": 1}), wire.StatePacker())
    # items of no known shape, and rows that do not pack, are counted, not fatal
    body = _body(wire.pack_batch([[1, 2, 3], [5, ["not", "a", "row"]], b"", [1, 0, 5, [[1, 2]]]]) or b"")
    assert wire.unpack_batch(body, wire.StatePacker()) == (b"", 3)
