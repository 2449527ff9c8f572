"""JSON Schemas (draft-07) of every message spray-hil publishes or records.

The files in this package are generated from the field tables in
:mod:`spray_hil.state` by :func:`generate_schemas`; run
``python -m spray_hil.schemas`` after changing a table (a test fails while the
shipped files and the tables disagree). Subscribers get the same files at
``<prefix>/<robot>/schema/<name>`` from the telemetry queryable, and every MCAP
flight record embeds the same bytes: one definition per name and version.

Ids are URNs ``urn:spray-hil:<Name>:v<version>`` (a URN namespace id may hold
only letters, digits and hyphens). The dialect is the intersection of strict
validators (ajv, jsonschema) and Foxglove's schema reader: one ``type`` string
per property, nested objects inlined, no ``$ref``. JSON cannot carry NaN, so a
non-finite float is left out of the message (floats are not ``required``).
Every time field's description says its unit and clock (docs/records.md).
"""

from __future__ import annotations

import json
from importlib import resources
from typing import Any, Final

from spray_hil.errors import ConfigError
from spray_hil.state import (
    FAULT_EVENT_SCHEMA,
    FIELD_DOCS,
    FAULT_FIELDS,
    LOOP_FIELDS,
    LOOP_STATE_SCHEMA,
    SCHEMA_VERSION,
    WHEEL_FIELDS,
)

DRAFT: Final = "http://json-schema.org/draft-07/schema#"
URN_NAMESPACE: Final = "spray-hil"
CAN_FRAME_SCHEMA: Final = "spray_hil.CanFrame"

#: short name (used in key expressions and file names) -> (schema title, file name)
SCHEMA_FILES: Final[dict[str, tuple[str, str]]] = {
    "loop_state": (LOOP_STATE_SCHEMA, "loop_state.schema.json"),
    "fault_event": (FAULT_EVENT_SCHEMA, "fault_event.schema.json"),
    "can_frame": (CAN_FRAME_SCHEMA, "can_frame.schema.json"),
}

_UNITS: Final = {
    "_rad_s2": "rad/s²", "_rad_s": "rad/s", "_rad": "rad", "_m": "m", "_v": "V",
    "_a": "A", "_ns": "ns", "sliding_s": "sliding surface value s",
}


def _unit(name: str) -> str:
    for suffix, unit in _UNITS.items():
        if name.endswith(suffix):
            return unit
    return ""


def schema_id(title: str, version: int = SCHEMA_VERSION) -> str:
    """The URN of schema ``title`` ("spray_hil.LoopState" -> "urn:spray-hil:LoopState:v1")."""
    return f"urn:{URN_NAMESPACE}:{title.removeprefix('spray_hil.')}:v{version}"


def _property(owner: str, name: str, kind: str) -> dict[str, Any]:
    doc = FIELD_DOCS.get(f"{owner}.{name}")
    if kind == "float":
        unit = _unit(name)
        return {"type": "number",
                "description": f"{unit}; left out when not finite" if unit else "left out when not finite"}
    if kind in ("int", "uint"):
        prop: dict[str, Any] = {"type": "integer"}
        if kind == "uint":
            prop["minimum"] = 0
        if doc:
            prop["description"] = doc
        return prop
    if kind == "str":
        return {"type": "string"}
    if kind == "bool":
        return {"type": "boolean"}
    if kind == "wheel":
        return {"title": "spray_hil.WheelState", **_object("WheelState", WHEEL_FIELDS)}
    raise AssertionError(f"unknown field kind {kind!r}")  # pragma: no cover - table bug


def _object(owner: str, fields: tuple[tuple[str, str], ...]) -> dict[str, Any]:
    return {
        "type": "object",
        "properties": {n: _property(owner, n, k) for n, k in fields},
        "required": [n for n, k in fields if k != "float"],
        "additionalProperties": False,
    }


def _envelope(title: str, description: str, body: dict[str, Any]) -> dict[str, Any]:
    schema: dict[str, Any] = {"$schema": DRAFT, "$id": schema_id(title),
                              "title": title, "description": description}
    schema.update(body)
    schema["properties"] = {
        "schema": {"type": "string", "const": title},
        "schema_version": {"type": "integer", "const": SCHEMA_VERSION},
        **{k: v for k, v in body["properties"].items() if k != "schema_version"},
    }
    schema["required"] = ["schema", "schema_version"] + [
        n for n in body["required"] if n != "schema_version"
    ]
    return schema


def generate_schemas() -> dict[str, dict[str, Any]]:
    """The schemas keyed by short name, built from the field tables (see the module doc)."""
    loop = _envelope(LOOP_STATE_SCHEMA, "One control-loop cycle of spray-hil.",
                     _object("LoopState", LOOP_FIELDS))
    fault = _envelope(FAULT_EVENT_SCHEMA, "A fault declared by a drive, watchdog or controller.",
                      _object("FaultEvent", FAULT_FIELDS))
    can = _envelope(CAN_FRAME_SCHEMA, "One classical CAN frame seen on the bus.", {
        "type": "object",
        "properties": {
            "t_ns": {"type": "integer", "minimum": 0, "description": FIELD_DOCS["CanFrame.t_ns"]},
            "direction": {"type": "string", "enum": ["tx", "rx"]},
            "id": {"type": "integer", "minimum": 0, "maximum": 0x1FFFFFFF},
            "extended": {"type": "boolean"},
            "rtr": {"type": "boolean"},
            "error": {"type": "boolean"},
            "dlc": {"type": "integer", "minimum": 0, "maximum": 8},
            "data": {"type": "string", "pattern": "^([0-9a-f]{2}){0,8}$",
                     "description": "payload as lower-case hex, two digits per byte"},
        },
        "required": ["t_ns", "direction", "id", "extended", "rtr", "error", "dlc", "data"],
        "additionalProperties": False,
    })
    return {"loop_state": loop, "fault_event": fault, "can_frame": can}


def _counts() -> dict[str, Any]:
    return {"type": "object", "properties": {k: {"type": "integer", "minimum": 0} for k in
                                             ("frames", "states", "faults", "events")}}


def record_only_schemas() -> dict[str, dict[str, Any]]:
    """Schemas of the topics only the flight record has (``/events``, ``/recorder/stats``)."""
    def head(title: str, description: str) -> dict[str, Any]:
        return {"$schema": DRAFT, "$id": schema_id(title), "title": title,
                "description": description, "type": "object"}

    event = head("spray_hil.Event", "A named event (e.g. from the supervisor) with a JSON object.")
    event["properties"] = {
        "t_ns": {"type": "integer", "description": "CLOCK_MONOTONIC of the process that logged "
                 "the event, ns (intervals only; the MCAP log time places it on the file's clock)"},
        "name": {"type": "string"}, "data": {"type": "object", "properties": {}}}
    event["required"] = ["t_ns", "name", "data"]
    stats = head("spray_hil.RecorderStats", "Records written and dropped so far by the recorder.")
    stats["properties"] = {
        "t_ns": {"type": "integer", "description": "the message's own MCAP log time, ns "
                 "(the file's clock, see metadata spray_hil.time)"},
        "final": {"type": "boolean"}, "written": _counts(), "dropped": _counts(),
        "encode_errors": {"type": "integer", "minimum": 0}}
    stats["required"] = ["t_ns", "final", "written", "dropped", "encode_errors"]
    return {"event": event, "recorder_stats": stats}


def schema_bytes(name: str) -> bytes:
    """The shipped schema file for short name ``name`` (e.g. "loop_state")."""
    if name not in SCHEMA_FILES:
        raise ConfigError(f"unknown schema {name!r}; known: {', '.join(sorted(SCHEMA_FILES))}")
    return resources.files(__package__).joinpath(SCHEMA_FILES[name][1]).read_bytes()


def load_schema(name: str) -> dict[str, Any]:
    """The shipped schema ``name`` parsed into a dict."""
    result: dict[str, Any] = json.loads(schema_bytes(name))
    return result


def render(schema: dict[str, Any]) -> str:
    """The canonical file text of a schema (what :mod:`spray_hil.schemas.__main__` writes)."""
    return json.dumps(schema, indent=2, ensure_ascii=False) + "\n"
