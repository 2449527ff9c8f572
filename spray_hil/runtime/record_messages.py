"""What the recorder writes on each MCAP channel: the channels' schemas and each message's JSON (pure).

The recorder process (:mod:`spray_hil.runtime.recorder_proc`) encodes every record with these;
Foxglove's live bridge (:mod:`spray_hil.runtime.foxglove`) publishes the same poses and
transforms. The hottest ones (CAN frames, the loop's state) are formatted by hand or by msgspec
in one call, not through ``json``.
"""

from __future__ import annotations

import math
from json.encoder import encode_basestring_ascii  # type: ignore[attr-defined]
from operator import itemgetter
from collections.abc import Callable
from typing import Any, Final

import msgspec

from spray_hil.frames import EXT_ID_MAX, MAX_DLC, STD_ID_MAX, CanFrame
from spray_hil.runtime import record_wire as wire
from spray_hil.schemas import generate_schemas, record_only_schemas
from spray_hil.state import LOOP_FIELDS, WHEEL_FIELDS, dumps_compact, to_json_bytes

ODOM_FRAME: Final = "odom"
BASE_FRAME: Final = "base_link"
TOPICS: Final = {
    "/can/frames": "spray_hil.CanFrame", "/state": "spray_hil.LoopState",
    "/pose": "foxglove.PoseInFrame", "/reference_pose": "foxglove.PoseInFrame",
    "/tf": "foxglove.FrameTransform", "/faults": "spray_hil.FaultEvent",
    "/events": "spray_hil.Event", "/recorder/stats": "spray_hil.RecorderStats",
}


# ------------------------------------------------------------------ schemas

def _time(description: str) -> dict[str, Any]:
    return {"type": "object", "title": "time", "description": description, "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}}


def _numbers(title: str, description: str, names: str) -> dict[str, Any]:
    return {"title": title, "description": description, "type": "object",
            "properties": {n: {"type": "number"} for n in names}}


def foxglove_schemas() -> dict[str, dict[str, Any]]:
    """foxglove.PoseInFrame and foxglove.FrameTransform as Foxglove publishes them (JSON Schema)."""
    position = _numbers("foxglove.Vector3", "Point denoting position in 3D space", "xyz")
    orientation = _numbers("foxglove.Quaternion", "Quaternion denoting orientation in 3D space",
                           "xyzw")
    pose_in_frame = {
        "title": "foxglove.PoseInFrame",
        "description": "A timestamped pose for an object or reference frame in 3D space",
        "type": "object",
        "properties": {
            "timestamp": _time("Timestamp of pose"),
            "frame_id": {"type": "string",
                         "description": "Frame of reference for pose position and orientation"},
            "pose": {"title": "foxglove.Pose", "description": "Pose in 3D space", "type": "object",
                     "properties": {"position": position, "orientation": orientation}},
        },
    }
    frame_transform = {
        "title": "foxglove.FrameTransform",
        "description": "A transform between two reference frames in 3D space",
        "type": "object",
        "properties": {
            "timestamp": _time("Timestamp of transform"),
            "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
            "child_frame_id": {"type": "string", "description": "Name of the child frame"},
            "translation": {**position, "description": "Translation component of the transform"},
            "rotation": {**orientation, "description": "Rotation component of the transform"},
        },
    }
    return {"foxglove.PoseInFrame": pose_in_frame, "foxglove.FrameTransform": frame_transform}


def recorder_schemas() -> dict[str, dict[str, Any]]:
    """Every schema the recorder registers, by schema name: the shipped ones, byte for byte."""
    schemas = {s["title"]: s for s in generate_schemas().values()}
    schemas.update({s["title"]: s for s in record_only_schemas().values()})
    schemas.update(foxglove_schemas())
    return schemas


# ----------------------------------------------------------------- encoders

def can_frame_json(direction: str, t_ns: int, frame: CanFrame) -> bytes:
    """The ``spray_hil.CanFrame`` JSON of one frame (hand-formatted: it is the hottest record)."""
    return (
        '{"schema":"spray_hil.CanFrame","schema_version":1,'
        f'"t_ns":{t_ns},"direction":"{direction}","id":{frame.arbitration_id},'
        f'"extended":{"true" if frame.is_extended_id else "false"},'
        f'"rtr":{"true" if frame.is_remote_frame else "false"},'
        f'"error":{"true" if frame.is_error_frame else "false"},'
        f'"dlc":{len(frame.data)},"data":"{frame.data.hex()}"}}'
    ).encode()


_FRAME_JSON: Final = (
    '{"schema":"spray_hil.CanFrame","schema_version":1,"t_ns":%d,"direction":"%s","id":%d,'
    '"extended":%s,"rtr":%s,"error":%s,"dlc":%d,"data":"%s"}')
_JSON_BOOL: Final = ("false", "true")
_DIRECTION_NAMES: Final = ("tx", "rx")


def frame_record_json(body: bytes) -> bytes:
    """:func:`can_frame_json` of a FRAME record's body, without building a CanFrame.

    The same checks as :class:`~spray_hil.frames.CanFrame` on what a record can hold
    (ValueError for a body no CanFrame packs to).
    """
    direction, ts, can_id, flags, dlc, data = wire.FRAME_BODY.unpack(body)
    if (direction > 1 or dlc > MAX_DLC or flags > 7 or flags & 6 == 6 or (flags & 2 and dlc)
            or can_id > (EXT_ID_MAX if flags & 1 else STD_ID_MAX)):
        raise ValueError("FRAME record holds no valid CAN frame")
    return (_FRAME_JSON % (ts, _DIRECTION_NAMES[direction], can_id, _JSON_BOOL[flags & 1],
                           _JSON_BOOL[(flags >> 1) & 1], _JSON_BOOL[flags >> 2], dlc,
                           data[:dlc].hex())).encode()


def _state_template() -> tuple[str, Callable[[list[str]], tuple[str, ...]]]:
    """The LoopState JSON as one %-format of pre-encoded members, built from the field tables in
    the key order of :func:`spray_hil.state.to_json_dict`; and the getter that orders the texts
    of :func:`record_wire.unpack_state_values`'s numbers, then its strings, into its arguments."""
    n_numbers = len(wire.STATE_NUMBER_INDEX)
    order: list[int] = []

    def members(fields: tuple[tuple[str, str], ...], prefix: str) -> str:
        out = []
        for name, kind in fields:
            if kind == "wheel":
                out.append(f'"{name}":{{{members(WHEEL_FIELDS, name + ".")}}}')
                continue
            key = prefix + name
            order.append(n_numbers + wire.STATE_STRING_INDEX[key] if kind == "str"
                         else wire.STATE_NUMBER_INDEX[key])
            out.append(f'"{name}":%s')
        return ",".join(out)

    template = '{"schema":"spray_hil.LoopState",' + members(LOOP_FIELDS, "") + "}"
    return template, itemgetter(*order)


_STATE_JSON, _state_arguments = _state_template()
_encode: Final = msgspec.json.Encoder().encode


def state_values_json(numbers: tuple[Any, ...], strings: list[str]) -> bytes:
    """The ``spray_hil.LoopState`` JSON of what :func:`record_wire.unpack_state_values` returned,
    without building the LoopState or its dicts.

    The numbers are written by msgspec in one call (shortest round-trip floats, ~10x faster
    than ``repr`` per float; the text may differ from :func:`spray_hil.state.to_json_bytes`'s,
    e.g. ``0.00001`` for ``1e-05``, the values never), the strings by json's own escaper. A
    non-finite float (msgspec writes ``null``) takes the slow path, which leaves it out.
    """
    text = _encode(numbers)
    if b"null" in text:
        return to_json_bytes(wire.state_from_values(numbers, strings))
    parts = text[1:-1].decode().split(",")  # numbers hold no comma; strings are added after
    parts.extend(map(encode_basestring_ascii, strings))
    return (_STATE_JSON % _state_arguments(parts)).encode()


def _stamp(t_ns: int) -> dict[str, int]:
    sec, nsec = divmod(max(0, t_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _quaternion(yaw_rad: float) -> dict[str, float]:
    if math.isinf(yaw_rad):
        yaw_rad = math.nan  # math.sin(inf) raises and would end the recorder; NaN is left out
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw_rad / 2.0), "w": math.cos(yaw_rad / 2.0)}


def _dumps(obj: dict[str, Any]) -> bytes:
    """Compact JSON by msgspec; a non-finite float (msgspec writes null) the slow way, left out."""
    text = _encode(obj)
    return dumps_compact(obj) if b"null" in text else text


def pose_json(t_ns: int, x_m: float, y_m: float, yaw_rad: float) -> bytes:
    """A foxglove.PoseInFrame in ``odom`` (planar: z = 0, rotation about z); ``t_ns`` Unix ns."""
    return _dumps({"timestamp": _stamp(t_ns), "frame_id": ODOM_FRAME, "pose": {
        "position": {"x": x_m, "y": y_m, "z": 0.0}, "orientation": _quaternion(yaw_rad)}})


def transform_json(t_ns: int, x_m: float, y_m: float, yaw_rad: float) -> bytes:
    """A foxglove.FrameTransform ``odom`` -> ``base_link``; ``t_ns`` Unix ns."""
    return _dumps({"timestamp": _stamp(t_ns), "parent_frame_id": ODOM_FRAME,
                          "child_frame_id": BASE_FRAME,
                          "translation": {"x": x_m, "y": y_m, "z": 0.0},
                          "rotation": _quaternion(yaw_rad)})


