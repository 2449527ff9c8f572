"""JSON Schemas (draft 2020-12) of every message spray-hil publishes or records.

The files in this package are generated from the field tables in
:mod:`spray_hil.state` by :func:`generate_schemas`; run
``python -m spray_hil.schemas`` after changing a table (a test fails while the
shipped files and the tables disagree). Subscribers get the same files at
``<prefix>/<robot>/schema/<name>`` from the telemetry queryable.

Two dialects come from the same tables. The shipped *strict* schemas type a
float as ``["number", "null"]`` (JSON cannot carry NaN; spray-hil writes
``null``). Foxglove's JSON-Schema reader accepts only a single ``type`` string
per property and no ``$ref``, so the schemas embedded in MCAP files use the
*foxglove* dialect (``"number"``); nested objects are inlined in both.
"""

from __future__ import annotations

import json
from importlib import resources
from typing import Any, Final

from spray_hil.errors import ConfigError
from spray_hil.state import (
    FAULT_EVENT_SCHEMA,
    FAULT_FIELDS,
    LOOP_FIELDS,
    LOOP_STATE_SCHEMA,
    SCHEMA_VERSION,
    WHEEL_FIELDS,
)

DRAFT: Final = "https://json-schema.org/draft/2020-12/schema"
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


def _property(name: str, kind: str, foxglove: bool) -> dict[str, Any]:
    if kind == "float":
        prop: dict[str, Any] = {"type": "number" if foxglove else ["number", "null"]}
        unit = _unit(name)
        prop["description"] = f"{unit}; null when not finite" if unit else "null when not finite"
        return prop
    if kind == "int":
        return {"type": "integer"}
    if kind == "uint":
        return {"type": "integer", "minimum": 0}
    if kind == "str":
        return {"type": "string"}
    if kind == "bool":
        return {"type": "boolean"}
    if kind == "wheel":
        return {"title": "spray_hil.WheelState", **_object(WHEEL_FIELDS, foxglove)}
    raise AssertionError(f"unknown field kind {kind!r}")  # pragma: no cover - table bug


def _object(fields: tuple[tuple[str, str], ...], foxglove: bool) -> dict[str, Any]:
    return {
        "type": "object",
        "properties": {n: _property(n, k, foxglove) for n, k in fields},
        "required": [n for n, _ in fields],
        "additionalProperties": False,
    }


def _envelope(title: str, description: str, body: dict[str, Any]) -> dict[str, Any]:
    schema: dict[str, Any] = {"$schema": DRAFT, "$id": f"urn:{title}:v{SCHEMA_VERSION}",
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


def generate_schemas(*, foxglove: bool = False) -> dict[str, dict[str, Any]]:
    """The schemas keyed by short name, built from the field tables (see module doc: dialects)."""
    loop = _envelope(LOOP_STATE_SCHEMA, "One control-loop cycle of spray-hil.",
                     _object(LOOP_FIELDS, foxglove))
    fault = _envelope(FAULT_EVENT_SCHEMA, "A fault declared by a drive, watchdog or controller.",
                      _object(FAULT_FIELDS, foxglove))
    can = _envelope(CAN_FRAME_SCHEMA, "One classical CAN frame seen on the bus.", {
        "type": "object",
        "properties": {
            "t_ns": {"type": "integer", "minimum": 0, "description": "frame timestamp, ns"},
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
