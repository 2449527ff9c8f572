"""LoopState / FaultEvent JSON codec and the shipped JSON Schemas."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from typing import Any

import jsonschema
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spray_hil.errors import FrameError
from spray_hil.schemas import SCHEMA_FILES, generate_schemas, load_schema, render, schema_bytes
from spray_hil.state import (
    FaultEvent,
    LoopState,
    WheelState,
    example_state,
    fault_from_json_dict,
    fault_to_json_dict,
    from_json_bytes,
    from_json_dict,
    row_of,
    row_to_json_bytes,
    state_from_row,
    to_json_bytes,
    to_json_dict,
)

LOOP_VALIDATOR = jsonschema.Draft202012Validator(load_schema("loop_state"))
FAULT_VALIDATOR = jsonschema.Draft202012Validator(load_schema("fault_event"))

finite = st.floats(allow_nan=False, allow_infinity=False)
any_float = st.floats(allow_nan=True, allow_infinity=True)
text = st.text(max_size=20)
i64 = st.integers(min_value=-(2**63), max_value=2**63 - 1)
u64 = st.integers(min_value=0, max_value=2**64 - 1)


def wheels(floats: st.SearchStrategy[float]) -> st.SearchStrategy[WheelState]:
    names = [f.name for f in dataclasses.fields(WheelState) if f.name not in ("drive_state", "fault_flags")]
    return st.builds(WheelState, **{n: floats for n in names}, drive_state=text, fault_flags=u64)


def states(floats: st.SearchStrategy[float] = finite) -> st.SearchStrategy[LoopState]:
    return st.builds(
        LoopState, schema_version=st.just(1), robot=text, t_ns=i64, cycle=u64, controller=text,
        scenario=text, ref_x_m=floats, ref_y_m=floats, ref_theta_rad=floats, x_m=floats,
        y_m=floats, theta_rad=floats, err_x_m=floats, err_y_m=floats, err_theta_rad=floats,
        position_error_m=floats, left=wheels(floats), right=wheels(floats), period_ns=u64,
        jitter_ns=i64, latency_ns=i64, compute_ns=u64, overruns=u64, safe_state=st.booleans(),
        fault=text)


@settings(max_examples=200, deadline=None)
@given(states())
def test_round_trip_is_exact_and_validates(state: LoopState) -> None:
    data = to_json_bytes(state)
    assert b"\n" not in data
    decoded = json.loads(data)
    LOOP_VALIDATOR.validate(decoded)
    assert decoded["schema"] == "spray_hil.LoopState" and decoded["schema_version"] == 1
    assert from_json_dict(decoded) == state
    assert from_json_bytes(data) == state


@settings(max_examples=100, deadline=None)
@given(states(any_float))
def test_non_finite_floats_are_left_out_and_read_as_nan(state: LoopState) -> None:
    data = to_json_bytes(state)
    decoded = json.loads(data, parse_constant=_no_constants)  # strict JSON: no NaN/Infinity
    LOOP_VALIDATOR.validate(decoded)
    back = from_json_dict(decoded)
    for name, value in _floats(state):
        got = dict(_floats(back))[name]
        assert got == value if math.isfinite(value) else math.isnan(got)


@settings(max_examples=200, deadline=None)
@given(states(any_float))
def test_a_rows_json_is_its_states_json(state: LoopState) -> None:
    """row_to_json_bytes (telemetry's encoder): the object to_json_bytes writes for the row's LoopState,
    in the same key order, non-finite floats left out, valid against the shipped schema."""
    row = row_of(state)
    assert state_from_row(row) == state
    data = row_to_json_bytes(row)
    decoded = json.loads(data, parse_constant=_no_constants)
    reference = json.loads(to_json_bytes(state), parse_constant=_no_constants)
    assert decoded == reference
    assert list(decoded) == list(reference) and list(decoded["left"]) == list(reference["left"])
    LOOP_VALIDATOR.validate(decoded)
    assert from_json_bytes(data) == state or not all(math.isfinite(v) for _, v in _floats(state))


def test_a_row_json_with_null_in_a_string_or_a_bad_row_takes_the_reference_path() -> None:
    state = dataclasses.replace(example_state(), fault="null pointer", ref_x_m=math.inf)
    assert json.loads(row_to_json_bytes(row_of(state))) == json.loads(to_json_bytes(state))
    assert "ref_x_m" not in json.loads(row_to_json_bytes(row_of(state)))
    with pytest.raises(FrameError, match="49"):
        row_to_json_bytes(row_of(state)[:-1])


def _no_constants(token: str) -> None:
    raise AssertionError(f"non-standard JSON token {token}")


def _floats(state: LoopState) -> list[tuple[str, float]]:
    out = []
    for f in dataclasses.fields(state):
        value = getattr(state, f.name)
        if isinstance(value, WheelState):
            out += [(f"{f.name}.{g.name}", getattr(value, g.name))
                    for g in dataclasses.fields(value) if isinstance(getattr(value, g.name), float)]
        elif isinstance(value, float):
            out.append((f.name, value))
    return out


def test_json_has_no_nan_tokens_even_when_strings_say_nan() -> None:
    state = dataclasses.replace(example_state(), scenario="NaN Infinity", x_m=math.inf)
    decoded = json.loads(to_json_bytes(state), parse_constant=_no_constants)
    assert "x_m" not in decoded and decoded["scenario"] == "NaN Infinity"
    assert math.isnan(from_json_dict(decoded).x_m)


def test_null_floats_of_older_files_read_as_nan() -> None:
    d = to_json_dict(example_state())
    d["x_m"] = None
    assert math.isnan(from_json_dict(d).x_m)


def test_compact_output() -> None:
    data = to_json_bytes(example_state())
    assert b": " not in data and b", " not in data and len(data) < 1500


def _mutated(path: tuple[str, ...], value: Any = None, delete: bool = False) -> dict[str, Any]:
    d = to_json_dict(example_state())
    d["left"] = dict(d["left"])
    target = d
    for key in path[:-1]:
        target = target[key]
    if delete:
        del target[path[-1]]
    else:
        target[path[-1]] = value
    return d


@pytest.mark.parametrize(("path", "value", "delete", "message"), [
    (("robot",), None, True, "missing field(s) robot"),
    (("bogus",), 1, False, "unknown field(s) bogus"),
    (("x_m",), "1.0", False, "LoopState.x_m: expected a number"),
    (("cycle",), True, False, "LoopState.cycle: expected an integer"),
    (("cycle",), -1, False, "LoopState.cycle: expected a non-negative integer"),
    (("safe_state",), 0, False, "LoopState.safe_state: expected true/false"),
    (("left", "voltage_v"), [], False, "LoopState.left.voltage_v: expected a number"),
    (("left", "drive_state"), None, True, "LoopState.left: missing field(s) drive_state"),
    (("right",), 3, False, "LoopState.right: expected a JSON object"),
    (("schema",), "other", False, "schema is 'other'"),
    (("schema_version",), 2, False, "unsupported schema_version 2"),
])
def test_bad_input_names_the_field(path: tuple[str, ...], value: Any, delete: bool,
                                   message: str) -> None:
    bad = _mutated(path, value, delete)
    with pytest.raises(FrameError, match=message.replace("(", r"\(").replace(")", r"\)")):
        from_json_dict(bad)
    # the schema rejects exactly what the parser rejects
    assert not LOOP_VALIDATOR.is_valid(bad)


def test_not_an_object_or_not_json() -> None:
    with pytest.raises(FrameError, match="expected a JSON object"):
        from_json_dict([1, 2])
    with pytest.raises(FrameError, match="not valid JSON"):
        from_json_bytes(b"{nope")


@given(st.builds(FaultEvent, t_ns=i64, source=text, code=text, reason=text))
def test_fault_event_round_trip(event: FaultEvent) -> None:
    d = json.loads(json.dumps(fault_to_json_dict(event)))
    FAULT_VALIDATOR.validate(d)
    assert fault_from_json_dict(d) == event


def test_fault_event_rejects_missing_reason() -> None:
    d = fault_to_json_dict(FaultEvent(1, "left", "OC", "overcurrent"))
    del d["reason"]
    with pytest.raises(FrameError, match="FaultEvent: missing field"):
        fault_from_json_dict(d)


@pytest.mark.parametrize("name", sorted(SCHEMA_FILES))
def test_shipped_schema_files_are_current_and_valid(name: str) -> None:
    assert schema_bytes(name).decode() == render(generate_schemas()[name]), (
        "stale schema file: run python -m spray_hil.schemas")
    schema = load_schema(name)
    jsonschema.Draft7Validator.check_schema(schema)
    assert schema["$schema"] == "http://json-schema.org/draft-07/schema#"
    assert schema["title"] == SCHEMA_FILES[name][0]
    # a URN's namespace id holds only letters, digits and hyphens (ajv refuses anything else)
    assert re.fullmatch(r"urn:[A-Za-z0-9][A-Za-z0-9-]{0,31}:[A-Za-z0-9]+:v1", schema["$id"]), schema["$id"]
    assert schema["$id"] == f"urn:spray-hil:{schema['title'].removeprefix('spray_hil.')}:v1"


def _time_fields(schema: dict[str, Any], where: str) -> list[tuple[str, dict[str, Any]]]:
    out = []
    for key, prop in schema.get("properties", {}).items():
        if key.endswith("_ns"):
            out.append((f"{where}.{key}", prop))
        out += _time_fields(prop, f"{where}.{key}")
    return out


@pytest.mark.parametrize("name", sorted(SCHEMA_FILES))
def test_every_time_field_says_its_unit_and_clock(name: str) -> None:
    fields = _time_fields(load_schema(name), name)
    assert fields
    for where, prop in fields:
        text = prop.get("description", "")
        assert "ns" in text, f"{where}: no unit in {text!r}"
        if where.split(".")[-1] in ("t_ns", "jitter_ns", "latency_ns"):
            assert any(c in text for c in ("CLOCK_MONOTONIC", "loop time", "Unix")), (
                f"{where}: no clock in {text!r}")


def test_value_types_are_frozen() -> None:
    state = example_state()
    with pytest.raises(dataclasses.FrozenInstanceError):
        state.x_m = 1.0  # type: ignore[misc]
    assert not hasattr(state, "__dict__")  # slots


def test_states_are_built_by_keyword_only() -> None:
    """A positional LoopState/WheelState would let two of its many floats swap silently."""
    state = example_state()
    values = [getattr(state, f.name) for f in dataclasses.fields(LoopState)]
    with pytest.raises(TypeError):
        LoopState(*values)  # type: ignore[misc]
    with pytest.raises(TypeError):
        WheelState(*[getattr(state.left, f.name) for f in dataclasses.fields(WheelState)])  # type: ignore[misc]
    assert LoopState(**{f.name: v for f, v in zip(dataclasses.fields(LoopState), values)}) == state
