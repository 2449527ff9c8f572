"""The record stream from the control loop to the recorder process: compact struct records.

Pure: packing on the loop side costs a few struct calls per record (no JSON);
the recorder process (:mod:`spray_hil.runtime.recorder_proc`) unpacks and
encodes. Every record is a 13-byte header ``<BIq`` (kind, body length,
log time in ns) and its body. The log time is wall-clock Unix ns in real time,
or :data:`STAMP_BY_CYCLE` in lockstep, where the recorder process stamps the
record with the run's start plus the loop time of the cycle it belongs to
(docs/records.md "Time").

=========  ==================================================================
kind       body
=========  ==================================================================
FRAME      ``<BQIBB8s``: direction (0 tx, 1 rx), timestamp_ns, id, flags
           (1 extended, 2 rtr, 4 error), dlc, data padded to 8 bytes
STATE      every number of a LoopState in field-table order (wheels inlined),
           then the lengths and UTF-8 bytes of its strings
FAULT      ``<q`` t_ns, then source, code, reason (``<I`` length + UTF-8 each)
EVENT      ``<q`` t_ns, then name and the JSON of ``data`` (length + bytes)
COUNTS     ``<5Q``: records dropped on the loop side per kind, encode errors
HELLO      the recorder settings as JSON (first record of a stream)
BATCH      the loop's batch before packing, as msgpack: an array of ready records
           (bytes), ``[log time, state row]`` and ``[log time, direction, timestamp_ns,
           [[id word, dlc, bus stamp, data], ...]]`` (raw frames); the recorder
           process packs them (:func:`unpack_batch`) into the records above
=========  ==================================================================

BATCH moves the packing out of the loop's process: one msgspec call for a batch (≈ 9 µs for
20 cycles here) where the loop packed each row and frame itself (≈ 65 µs). The records it
stands for are the ones the loop would have packed, byte for byte.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Sequence
from operator import attrgetter, itemgetter
from typing import Any, Final

import msgspec

from spray_hil.frames import MAX_DLC, STD_ID_MAX, CanFrame, RawFrame
from spray_hil.state import LOOP_FIELDS, ROW_INDEX, WHEEL_FIELDS, FaultEvent, LoopState, StateRow, WheelState

FRAME, STATE, FAULT, EVENT, COUNTS, HELLO, BATCH = range(7)
KINDS: Final = ("frames", "states", "faults", "events")
#: log time of a record the recorder process stamps by cycle (lockstep)
STAMP_BY_CYCLE: Final = -1

HEADER: Final = struct.Struct("<BIq")
_FRAME_BODY: Final = struct.Struct("<BQIBB8s")
FRAME_BODY: Final = _FRAME_BODY
_FRAME_RECORD: Final = struct.Struct("<BIqBQIBB8s")
FRAME_RECORD_SIZE: Final = _FRAME_RECORD.size
_COUNTS_BODY: Final = struct.Struct("<5Q")
_T: Final = struct.Struct("<q")
_LEN: Final = struct.Struct("<I")
_DIRECTION: Final = {"tx": 0, "rx": 1}
_DIRECTION_NAME: Final = ("tx", "rx")

_CODES: Final = {"float": "d", "int": "q", "uint": "Q", "bool": "?"}
_LOOP_NUM: Final = tuple(i for i, (_, k) in enumerate(LOOP_FIELDS) if k in _CODES)
_LOOP_STR: Final = tuple(i for i, (_, k) in enumerate(LOOP_FIELDS) if k == "str")
_WHEEL_NUM: Final = tuple(i for i, (_, k) in enumerate(WHEEL_FIELDS) if k in _CODES)
_WHEEL_STR: Final = tuple(i for i, (_, k) in enumerate(WHEEL_FIELDS) if k == "str")
_N_STR: Final = len(_LOOP_STR) + 2 * len(_WHEEL_STR)
_STATE_NUMS: Final = struct.Struct(
    "<" + "".join(_CODES[LOOP_FIELDS[i][1]] for i in _LOOP_NUM)
    + 2 * "".join(_CODES[WHEEL_FIELDS[i][1]] for i in _WHEEL_NUM) + "I" * _N_STR)
_STATE_HEAD: Final = struct.Struct(HEADER.format + _STATE_NUMS.format[1:])
# the struct's order: loop numbers, each wheel's numbers; loop strings, each wheel's strings
_get_numbers: Final = attrgetter(*(LOOP_FIELDS[i][0] for i in _LOOP_NUM), *(
    f"{wheel}.{WHEEL_FIELDS[i][0]}" for wheel in ("left", "right") for i in _WHEEL_NUM))
_get_strings: Final = attrgetter(*(LOOP_FIELDS[i][0] for i in _LOOP_STR), *(
    f"{wheel}.{WHEEL_FIELDS[i][0]}" for wheel in ("left", "right") for i in _WHEEL_STR))


def pack_frame(log_time_ns: int, direction: str, frame: CanFrame, timestamp_ns: int) -> bytes:
    """One FRAME record; ``direction`` must already be "tx" or "rx"."""
    flags = (frame.is_extended_id and 1) | (frame.is_remote_frame and 2) | (frame.is_error_frame and 4)
    return _FRAME_RECORD.pack(FRAME, _FRAME_BODY.size, log_time_ns, _DIRECTION[direction],
                              timestamp_ns, frame.arbitration_id, flags, len(frame.data), frame.data)


def pack_raw_frames(parts: list[bytes], log_time_ns: int, direction: int, timestamp_ns: int,
                    frames: Sequence[RawFrame]) -> int:
    """The FRAME records of raw frames sent or read together at ``timestamp_ns`` (``direction`` 0 tx,
    1 rx; the frames' own stamps are not used), appended to ``parts``; returns how many could not
    be (a frame classical CAN cannot carry, or not a frame at all)."""
    failed = 0
    for raw in frames:
        try:
            id_word, dlc, _bus_ns, data = raw
            if id_word <= STD_ID_MAX and 0 <= dlc <= MAX_DLC:  # a standard data frame: no flags
                parts.append(_FRAME_RECORD.pack(FRAME, _FRAME_BODY.size, log_time_ns, direction, timestamp_ns,
                                                id_word, 0, dlc, data))
            else:
                parts.append(pack_frame(log_time_ns, _DIRECTION_NAME[direction],
                                        CanFrame.from_raw(id_word, dlc, data, timestamp_ns), timestamp_ns))
        except Exception:  # noqa: BLE001 - counted by the caller
            failed += 1
    return failed


def pack_items(items: Sequence[Any], packer: StatePacker) -> tuple[bytes, int, int, int]:
    """The records of the loop's batch items (module docstring, BATCH): ready records as they are,
    ``(log time, state row)`` and ``(log time, direction, timestamp_ns, raw frames)`` packed. Returns
    the bytes and how many rows, frames and items of no known shape could not be packed."""
    parts: list[bytes] = []
    rows_failed = frames_failed = unknown = 0
    for item in items:
        if type(item) is bytes:
            parts.append(item)
        elif len(item) == 2:
            try:
                parts.append(packer.pack_row(*item))
            except Exception:  # noqa: BLE001 - counted by the caller
                rows_failed += 1
        elif len(item) == 4 and isinstance(item[3], (list, tuple)):
            frames_failed += pack_raw_frames(parts, *item)
        else:
            unknown += 1
    return b"".join(parts), rows_failed, frames_failed, unknown


_batch_encoder: Final = msgspec.msgpack.Encoder()
_batch_decoder: Final = msgspec.msgpack.Decoder()


def pack_batch(items: Sequence[Any]) -> bytes | None:
    """One BATCH record of the loop's items (module docstring); None if one of them is not msgpack's
    to write (the caller then packs the items itself, :func:`pack_items`)."""
    try:
        body = _batch_encoder.encode(items)
    except (TypeError, ValueError, OverflowError):
        return None
    return HEADER.pack(BATCH, len(body), 0) + body


def unpack_batch(body: bytes, packer: StatePacker) -> tuple[bytes, int]:
    """A BATCH body as the records its items stand for, and how many items (or frames) could not be
    packed: the bytes the loop's own packing would have sent. ValueError for a body that is not msgpack."""
    try:
        items = _batch_decoder.decode(body)
    except msgspec.DecodeError as exc:
        raise ValueError(f"BATCH body is not msgpack: {exc}") from exc
    if type(items) is not list:
        raise ValueError("BATCH body is not an array")
    data, rows_failed, frames_failed, unknown = pack_items(
        [item if type(item) in (bytes, list) else () for item in items], packer)
    return data, rows_failed + frames_failed + unknown


def pack_state(log_time_ns: int, state: LoopState) -> bytes:
    """One STATE record (struct.error or AttributeError for something that is not a LoopState)."""
    return StatePacker().pack(log_time_ns, state)


# the same numbers and strings taken from a LoopState row (spray_hil.state.ROW_FIELDS)
_row_numbers: Final = itemgetter(*(ROW_INDEX[LOOP_FIELDS[i][0]] for i in _LOOP_NUM), *(
    ROW_INDEX[f"{wheel}.{WHEEL_FIELDS[i][0]}"] for wheel in ("left", "right") for i in _WHEEL_NUM))
_row_strings: Final = itemgetter(*(ROW_INDEX[LOOP_FIELDS[i][0]] for i in _LOOP_STR), *(
    ROW_INDEX[f"{wheel}.{WHEEL_FIELDS[i][0]}"] for wheel in ("left", "right") for i in _WHEEL_STR))


class StatePacker:
    """:func:`pack_state` that encodes the state's strings only when they change.

    They are the robot, controller and scenario names, the fault and the drive states: the
    same for thousands of cycles, so the loop's per-cycle cost is one attrgetter and one pack.
    """

    __slots__ = ("_strings", "_lengths", "_tail")

    def __init__(self) -> None:
        self._strings: tuple[str, ...] | None = None
        self._lengths: tuple[int, ...] = ()
        self._tail = b""

    def pack(self, log_time_ns: int, state: LoopState) -> bytes:
        return self._pack(log_time_ns, _get_numbers(state), _get_strings(state))

    def pack_row(self, log_time_ns: int, row: StateRow) -> bytes:
        """:meth:`pack` of the LoopState whose row (spray_hil.state.ROW_FIELDS) this is: the same bytes."""
        return self._pack(log_time_ns, _row_numbers(row), _row_strings(row))

    def _pack(self, log_time_ns: int, numbers: tuple[Any, ...], strings: tuple[str, ...]) -> bytes:
        if strings != self._strings:
            encoded = [s.encode() for s in strings]
            self._strings, self._lengths, self._tail = strings, tuple(map(len, encoded)), b"".join(encoded)
        return _STATE_HEAD.pack(STATE, _STATE_NUMS.size + len(self._tail), log_time_ns,
                                *numbers, *self._lengths) + self._tail


def _strings(*texts: str) -> bytes:
    return b"".join(_LEN.pack(len(b)) + b for b in (t.encode() for t in texts))


def pack_fault(log_time_ns: int, t_ns: int, source: str, code: str, reason: str) -> bytes:
    body = _T.pack(t_ns) + _strings(str(source), str(code), str(reason))
    return HEADER.pack(FAULT, len(body), log_time_ns) + body


def pack_event(log_time_ns: int, t_ns: int, name: str, data_json: str) -> bytes:
    body = _T.pack(t_ns) + _strings(str(name), data_json)
    return HEADER.pack(EVENT, len(body), log_time_ns) + body


def pack_counts(dropped: list[int], encode_errors: int) -> bytes:
    return HEADER.pack(COUNTS, _COUNTS_BODY.size, 0) + _COUNTS_BODY.pack(*dropped, encode_errors)


def pack_hello(settings: dict[str, Any]) -> bytes:
    body = json.dumps(settings).encode()
    return HEADER.pack(HELLO, len(body), 0) + body


# ------------------------------------------------------------------ reading

def unpack_frame(body: bytes) -> tuple[str, CanFrame]:
    direction, ts, can_id, flags, dlc, data = _FRAME_BODY.unpack(body)
    return _DIRECTION_NAME[direction], CanFrame(
        arbitration_id=can_id, data=data[:dlc], is_extended_id=bool(flags & 1),
        is_remote_frame=bool(flags & 2), is_error_frame=bool(flags & 4), timestamp_ns=ts)


def _read_strings(body: bytes, offset: int, n: int) -> list[str]:
    out = []
    for _ in range(n):
        (length,) = _LEN.unpack_from(body, offset)
        offset += 4
        out.append(body[offset:offset + length].decode())
        offset += length
    return out


#: where each field sits in :func:`unpack_state_values`'s numbers: loop fields by name,
#: wheel fields as ``left.NAME`` / ``right.NAME``
STATE_NUMBER_INDEX: Final = {
    **{LOOP_FIELDS[i][0]: j for j, i in enumerate(_LOOP_NUM)},
    **{f"left.{WHEEL_FIELDS[i][0]}": len(_LOOP_NUM) + j for j, i in enumerate(_WHEEL_NUM)},
    **{f"right.{WHEEL_FIELDS[i][0]}": len(_LOOP_NUM) + len(_WHEEL_NUM) + j
       for j, i in enumerate(_WHEEL_NUM)},
}
#: where each string sits in :func:`unpack_state_values`'s strings, named as above
STATE_STRING_INDEX: Final = {
    **{LOOP_FIELDS[i][0]: j for j, i in enumerate(_LOOP_STR)},
    **{f"left.{WHEEL_FIELDS[i][0]}": len(_LOOP_STR) + j for j, i in enumerate(_WHEEL_STR)},
    **{f"right.{WHEEL_FIELDS[i][0]}": len(_LOOP_STR) + len(_WHEEL_STR) + j
       for j, i in enumerate(_WHEEL_STR)},
}


def unpack_state_values(body: bytes) -> tuple[tuple[Any, ...], list[str]]:
    """A STATE body as its numbers and strings, no objects (:data:`STATE_NUMBER_INDEX` says where).

    ValueError (UnicodeDecodeError) or struct.error for a body that is not a state's.
    """
    values = _STATE_NUMS.unpack_from(body)
    offset = _STATE_NUMS.size
    strings = []
    for length in values[-_N_STR:]:
        strings.append(body[offset:offset + length].decode())
        offset += length
    if offset != len(body):
        raise ValueError(f"STATE body of {len(body)} bytes, its fields take {offset}")
    return values[:-_N_STR], strings


def unpack_state(body: bytes) -> LoopState:
    return state_from_values(*unpack_state_values(body))


def state_from_values(values: tuple[Any, ...], strings: list[str]) -> LoopState:
    """The LoopState of :func:`unpack_state_values`'s numbers and strings."""
    nums = iter(values)
    texts = iter(strings)
    loop_names = [n for n, _ in LOOP_FIELDS]
    fields: dict[str, Any] = {}
    for i in _LOOP_NUM:
        fields[loop_names[i]] = next(nums)
    left = {WHEEL_FIELDS[i][0]: next(nums) for i in _WHEEL_NUM}
    right = {WHEEL_FIELDS[i][0]: next(nums) for i in _WHEEL_NUM}
    for i in _LOOP_STR:
        fields[loop_names[i]] = next(texts)
    for wheel in (left, right):
        for i in _WHEEL_STR:
            wheel[WHEEL_FIELDS[i][0]] = next(texts)
    return LoopState(**fields, left=WheelState(**left), right=WheelState(**right))


def unpack_fault(body: bytes) -> FaultEvent:
    (t_ns,) = _T.unpack_from(body)
    source, code, reason = _read_strings(body, _T.size, 3)
    return FaultEvent(t_ns, source, code, reason)


def unpack_event(body: bytes) -> tuple[int, str, str]:
    """(t_ns, name, the JSON text of data)."""
    (t_ns,) = _T.unpack_from(body)
    name, data_json = _read_strings(body, _T.size, 2)
    return t_ns, name, data_json


def unpack_counts(body: bytes) -> tuple[list[int], int]:
    *dropped, encode_errors = _COUNTS_BODY.unpack(body)
    return dropped, encode_errors
