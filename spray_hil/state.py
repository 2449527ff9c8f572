"""The control loop's per-cycle state sample and its JSON wire form.

Pure value types: the control loop fills one :class:`LoopState` per cycle;
telemetry (Zenoh) and the flight recorder (MCAP) carry it as compact JSON with
the envelope ``{"schema": "spray_hil.LoopState", "schema_version": 1, ...}``.

JSON cannot carry NaN or infinities; a non-finite float (a diverging
controller is exactly when telemetry matters) is left out of the object and
read back as NaN (``null``, which older files hold, is read as NaN too). Leaving
it out keeps every float field a plain ``"type": "number"``, the one form that
both strict validators and Foxglove's schema reader accept. The field tables
below and :data:`FIELD_DOCS` are the single source of truth for the JSON Schemas
shipped in :mod:`spray_hil.schemas`; docs/records.md explains the clocks.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from operator import attrgetter
from typing import Any, Final

import msgspec

from spray_hil.errors import FrameError

SCHEMA_VERSION: Final = 1
LOOP_STATE_SCHEMA: Final = "spray_hil.LoopState"
FAULT_EVENT_SCHEMA: Final = "spray_hil.FaultEvent"

#: Field kinds: "float" (JSON number, or null for non-finite), "int",
#: "uint" (int >= 0), "str", "bool", "wheel" (a nested WheelState).
WHEEL_FIELDS: Final[tuple[tuple[str, str], ...]] = (
    ("motor_angle_rad", "float"),
    ("wheel_angle_rad", "float"),
    ("motor_speed_rad_s", "float"),
    ("wheel_speed_rad_s", "float"),
    ("desired_motor_angle_rad", "float"),
    ("error_rad", "float"),
    ("error_rate_rad_s", "float"),
    ("error_accel_rad_s2", "float"),
    ("sliding_s", "float"),
    ("voltage_v", "float"),
    ("current_a", "float"),
    ("drive_state", "str"),
    ("fault_flags", "uint"),
)

LOOP_FIELDS: Final[tuple[tuple[str, str], ...]] = (
    ("schema_version", "uint"),
    ("robot", "str"),
    ("t_ns", "int"),
    ("cycle", "uint"),
    ("controller", "str"),
    ("scenario", "str"),
    ("ref_x_m", "float"),
    ("ref_y_m", "float"),
    ("ref_theta_rad", "float"),
    ("x_m", "float"),
    ("y_m", "float"),
    ("theta_rad", "float"),
    ("err_x_m", "float"),
    ("err_y_m", "float"),
    ("err_theta_rad", "float"),
    ("position_error_m", "float"),
    ("left", "wheel"),
    ("right", "wheel"),
    ("period_ns", "uint"),
    ("jitter_ns", "int"),
    ("latency_ns", "int"),
    ("compute_ns", "uint"),
    ("overruns", "uint"),
    ("safe_state", "bool"),
    ("fault", "str"),
)

FAULT_FIELDS: Final[tuple[tuple[str, str], ...]] = (
    ("t_ns", "int"),
    ("source", "str"),
    ("code", "str"),
    ("reason", "str"),
)


# kw_only: 13 and 25 fields of mostly floats are too many to place by position without a
# silent swap; every construction names its fields.
@dataclass(frozen=True, slots=True, kw_only=True)
class WheelState:
    """One wheel's drive and controller state in one cycle (motor side unless named wheel)."""

    motor_angle_rad: float
    wheel_angle_rad: float
    motor_speed_rad_s: float
    wheel_speed_rad_s: float
    desired_motor_angle_rad: float
    error_rad: float
    error_rate_rad_s: float
    error_accel_rad_s2: float
    sliding_s: float
    voltage_v: float
    current_a: float
    drive_state: str
    fault_flags: int


@dataclass(frozen=True, slots=True, kw_only=True)
class LoopState:
    """Everything the control loop knows at the end of one cycle; ``fault`` is "" when none."""

    schema_version: int
    robot: str
    t_ns: int
    cycle: int
    controller: str
    scenario: str
    ref_x_m: float
    ref_y_m: float
    ref_theta_rad: float
    x_m: float
    y_m: float
    theta_rad: float
    err_x_m: float
    err_y_m: float
    err_theta_rad: float
    position_error_m: float
    left: WheelState
    right: WheelState
    period_ns: int
    jitter_ns: int
    latency_ns: int
    compute_ns: int
    overruns: int
    safe_state: bool
    fault: str


@dataclass(frozen=True, slots=True)
class FaultEvent:
    """A fault declared by ``source`` (a drive, the watchdog, the controller) at ``t_ns``."""

    t_ns: int
    source: str
    code: str
    reason: str


#: What each time field means: unit and clock (docs/records.md "Time").
FIELD_DOCS: Final[dict[str, str]] = {
    "LoopState.t_ns": "loop time, ns: cycle x period_ns since the run's first cycle (simulated "
                      "time in lockstep); the record's MCAP log time places it on the file's clock",
    "LoopState.period_ns": "control period, ns",
    "LoopState.jitter_ns": "cycle start minus its deadline, ns, CLOCK_MONOTONIC (0 in lockstep)",
    "LoopState.latency_ns": "SYNC sent to both feedbacks received, ns, CLOCK_MONOTONIC "
                            "(-1 when feedback was missing)",
    "LoopState.compute_ns": "CPU time of the cycle's control computation, ns",
    "FaultEvent.t_ns": "CLOCK_MONOTONIC of the controller process when the fault was detected, ns "
                       "(intervals only; the record's MCAP log time places it on the file's clock)",
    "CanFrame.t_ns": "frame timestamp given by the bus driver, ns (python-can's clock: Unix time "
                     "on the shipped interfaces)",
}

_WHEEL_NAMES: Final = tuple(n for n, _ in WHEEL_FIELDS)
_LOOP_NAMES: Final = tuple(n for n, _ in LOOP_FIELDS)
_FAULT_NAMES: Final = tuple(n for n, _ in FAULT_FIELDS)
_get_wheel: Final = attrgetter(*_WHEEL_NAMES)
_get_loop: Final = attrgetter(*_LOOP_NAMES)
_get_fault: Final = attrgetter(*_FAULT_NAMES)
# One reusable encoder: json.dumps with non-default arguments builds a new
# encoder per call, which is a measurable share of the per-message cost.
_FAST_ENCODER: Final = json.JSONEncoder(separators=(",", ":"), allow_nan=True)
_STRICT_ENCODER: Final = json.JSONEncoder(separators=(",", ":"), allow_nan=False)


# ------------------------------------------------------------------ rows
# A LoopState flattened to one tuple: LOOP_FIELDS in order, each wheel field replaced by its
# WHEEL_FIELDS ("left.voltage_v", …). The control loop builds a row per cycle (one tuple instead
# of three frozen objects, a third of the loop's cost of a state) and hands it to sinks that
# take rows (the flight recorder packs it at once; telemetry builds the LoopState in its own
# thread, for the samples it publishes); a sink without ``log_state_row`` gets the LoopState.
def _flattened() -> tuple[tuple[str, str], ...]:
    out: list[tuple[str, str]] = []
    for name, kind in LOOP_FIELDS:
        if kind == "wheel":
            out.extend((f"{name}.{w}", wk) for w, wk in WHEEL_FIELDS)
        else:
            out.append((name, kind))
    return tuple(out)


ROW_FIELDS: Final[tuple[tuple[str, str], ...]] = _flattened()
ROW_INDEX: Final[dict[str, int]] = {name: i for i, (name, _) in enumerate(ROW_FIELDS)}
StateRow = tuple[Any, ...]
#: LoopState → its row
row_of: Final = attrgetter(*(name for name, _ in ROW_FIELDS))
_LEFT0, _RIGHT0 = ROW_INDEX[f"left.{WHEEL_FIELDS[0][0]}"], ROW_INDEX[f"right.{WHEEL_FIELDS[0][0]}"]
_N_WHEEL = len(WHEEL_FIELDS)


def state_from_row(row: StateRow) -> LoopState:
    """The LoopState of a row (the inverse of :data:`row_of`)."""
    if len(row) != len(ROW_FIELDS):
        raise FrameError(f"LoopState row: {len(row)} values, expected {len(ROW_FIELDS)}")
    values: dict[str, Any] = {}
    for name, kind in LOOP_FIELDS:
        if kind == "wheel":
            first = _LEFT0 if name == "left" else _RIGHT0
            values[name] = WheelState(**dict(zip(_WHEEL_NAMES, row[first:first + _N_WHEEL])))
        else:
            values[name] = row[ROW_INDEX[name]]
    return LoopState(**values)


# The row's JSON without the LoopState: msgspec structs with the field tables' names in their order
# (the key order of to_json_dict), built straight from the row's slices; untyped fields, so a value
# is written as it is, never converted or refused (a row of the wrong kinds is the caller's error)
_RowWheel: Final = msgspec.defstruct("_RowWheel", list(_WHEEL_NAMES))
_RowLoop: Final = msgspec.defstruct(
    "_RowLoop", ["schema", *_LOOP_NAMES], omit_defaults=False)
_LEFT_END, _RIGHT_END = _LEFT0 + _N_WHEEL, _RIGHT0 + _N_WHEEL
_encode_struct: Final = msgspec.json.Encoder().encode


def row_to_json_bytes(row: StateRow) -> bytes:
    """:func:`to_json_bytes` of the row's LoopState (:func:`state_from_row`), without building it.

    msgspec writes the members in one call (shortest round-trip floats: the text may differ from
    ``to_json_bytes``'s, e.g. ``0.00001`` for ``1e-05``; the values never). It writes a non-finite
    float as ``null``: a text holding ``null`` (or a row of the wrong length, a value msgspec cannot
    write) takes the reference path, which leaves the member out (or says what is wrong). Telemetry's publishing thread
    encodes every sample it sends with this: about a fifth of the reference's CPU.
    """
    text = _row_text(row) if len(row) == len(ROW_FIELDS) else None
    if text is not None and b"null" not in text:
        return text
    return to_json_bytes(state_from_row(row))


def _row_text(row: StateRow) -> bytes | None:
    """msgspec's JSON of a row of the right length; None for a value it cannot write (an int beyond 64 bits)."""
    try:
        return _encode_struct(_RowLoop(  # type: ignore[no-any-return]
            LOOP_STATE_SCHEMA, *row[:_LEFT0], _RowWheel(*row[_LEFT0:_LEFT_END]),
            _RowWheel(*row[_RIGHT0:_RIGHT_END]), *row[_RIGHT_END:]))
    except (TypeError, OverflowError):
        return None


def _wheel_dict(wheel: WheelState) -> dict[str, Any]:
    return dict(zip(_WHEEL_NAMES, _get_wheel(wheel)))


def to_json_dict(state: LoopState) -> dict[str, Any]:
    """The JSON object (envelope included) for ``state``; floats are left as they are."""
    d: dict[str, Any] = {"schema": LOOP_STATE_SCHEMA}
    d.update(zip(_LOOP_NAMES, _get_loop(state)))
    d["left"] = _wheel_dict(state.left)
    d["right"] = _wheel_dict(state.right)
    return d


def _without_non_finite(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _without_non_finite(v) for k, v in value.items()
                if not (isinstance(v, float) and not math.isfinite(v))}
    if isinstance(value, (list, tuple)):
        # a list has no key to leave out; no spray-hil schema has a list of floats
        return [None if isinstance(v, float) and not math.isfinite(v) else _without_non_finite(v)
                for v in value]
    return value


def dumps_compact(obj: Any) -> bytes:
    """Compact JSON bytes; a non-finite float member is left out so the output is valid JSON."""
    text = _FAST_ENCODER.encode(obj)
    # The C encoder is fast but writes NaN/Infinity tokens; re-encode only in
    # that rare case (a string field containing "NaN" merely takes the slow path).
    if "NaN" in text or "Infinity" in text:
        text = _STRICT_ENCODER.encode(_without_non_finite(obj))
    return text.encode()


def to_json_bytes(state: LoopState) -> bytes:
    """Compact UTF-8 JSON for ``state`` (about 1.3 kB; a few µs to encode)."""
    return dumps_compact(to_json_dict(state))


def _check(where: str, kind: str, value: Any) -> Any:
    """Return ``value`` converted to its Python type, or raise FrameError naming ``where``."""
    if kind == "float":
        if value is None:
            return math.nan
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise FrameError(f"{where}: expected a number or null, got {value!r}")
        return float(value)
    if kind in ("int", "uint"):
        if isinstance(value, bool) or not isinstance(value, int):
            raise FrameError(f"{where}: expected an integer, got {value!r}")
        if kind == "uint" and value < 0:
            raise FrameError(f"{where}: expected a non-negative integer, got {value}")
        return value
    if kind == "str":
        if not isinstance(value, str):
            raise FrameError(f"{where}: expected a string, got {value!r}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise FrameError(f"{where}: expected true/false, got {value!r}")
        return value
    if kind == "wheel":
        return _wheel_from(where, value)
    raise AssertionError(f"unknown field kind {kind!r}")  # pragma: no cover - table bug


_EXACT_TYPE: Final = {"float": float, "int": int, "uint": int, "str": str, "bool": bool}


def _fields_from(
    where: str, d: Any, fields: tuple[tuple[str, str], ...], ignore: frozenset[str] = frozenset()
) -> dict[str, Any]:
    if not isinstance(d, dict):
        raise FrameError(f"{where}: expected a JSON object, got {type(d).__name__}")
    expected = {n for n, _ in fields}
    present = d.keys() - ignore
    if present != expected:
        missing = sorted(n for n, k in fields if n not in present and k != "float")
        if missing:
            raise FrameError(f"{where}: missing field(s) {', '.join(missing)}")
        unknown = sorted(present - expected)
        if unknown:
            raise FrameError(f"{where}: unknown field(s) {', '.join(unknown)}")
    out: dict[str, Any] = {}
    for name, kind in fields:
        value = d.get(name)  # only a float may be absent (= not finite), checked above
        # Fast path on the exact JSON type (reading a log parses every state);
        # anything else goes through the full check with its error message.
        if type(value) is _EXACT_TYPE.get(kind) and (kind != "uint" or value >= 0):
            out[name] = value
        else:
            out[name] = _check(f"{where}.{name}", kind, value)
    return out


def _wheel_from(where: str, d: Any) -> WheelState:
    return WheelState(**_fields_from(where, d, WHEEL_FIELDS))


def _check_envelope(where: str, d: Any, schema: str) -> None:
    if not isinstance(d, dict):
        raise FrameError(f"{where}: expected a JSON object, got {type(d).__name__}")
    if d.get("schema") != schema:
        raise FrameError(f"{where}: schema is {d.get('schema')!r}, expected {schema!r}")
    version = d.get("schema_version")
    if version != SCHEMA_VERSION or isinstance(version, bool):
        raise FrameError(
            f"{where}: unsupported schema_version {version!r} (this build reads {SCHEMA_VERSION})"
        )


def from_json_dict(d: Any) -> LoopState:
    """Parse and validate a LoopState JSON object; FrameError names the offending field."""
    _check_envelope("LoopState", d, LOOP_STATE_SCHEMA)
    return LoopState(**_fields_from("LoopState", d, LOOP_FIELDS, frozenset({"schema"})))


def from_json_bytes(data: bytes | str) -> LoopState:
    """Parse LoopState JSON text; FrameError on malformed JSON or fields."""
    try:
        d = json.loads(data)
    except (ValueError, UnicodeDecodeError) as exc:
        raise FrameError(f"LoopState: not valid JSON: {exc}") from exc
    return from_json_dict(d)


def fault_to_json_dict(event: FaultEvent) -> dict[str, Any]:
    """The JSON object (envelope included) for a fault event."""
    d: dict[str, Any] = {"schema": FAULT_EVENT_SCHEMA, "schema_version": SCHEMA_VERSION}
    d.update(zip(_FAULT_NAMES, _get_fault(event)))
    return d


def fault_from_json_dict(d: Any) -> FaultEvent:
    """Parse and validate a FaultEvent JSON object; FrameError names the offending field."""
    _check_envelope("FaultEvent", d, FAULT_EVENT_SCHEMA)
    ignore = frozenset({"schema", "schema_version"})
    return FaultEvent(**_fields_from("FaultEvent", d, FAULT_FIELDS, ignore))


def example_state(robot: str = "asr-01", cycle: int = 0, t_ns: int = 0) -> LoopState:
    """A plausible mid-run sample (straight-line scenario) for examples, benchmarks and tests."""
    t_s = t_ns / 1e9

    def wheel(sign: float) -> WheelState:
        return WheelState(
            motor_angle_rad=330.0 * t_s * sign, wheel_angle_rad=10.0 * t_s * sign,
            motor_speed_rad_s=330.0 * sign, wheel_speed_rad_s=10.0 * sign,
            desired_motor_angle_rad=330.0 * t_s * sign + 0.01, error_rad=0.01,
            error_rate_rad_s=-0.2, error_accel_rad_s2=3.5, sliding_s=0.12,
            voltage_v=22.5 * sign, current_a=1.4, drive_state="enabled", fault_flags=0)

    return LoopState(
        schema_version=SCHEMA_VERSION, robot=robot, t_ns=t_ns, cycle=cycle, controller="ssmc",
        scenario="straight_line", ref_x_m=0.5 * t_s, ref_y_m=1.0, ref_theta_rad=0.0,
        x_m=0.5 * t_s - 0.01, y_m=0.98, theta_rad=0.05, err_x_m=0.01, err_y_m=0.02,
        err_theta_rad=-0.05, position_error_m=math.hypot(0.01, 0.02), left=wheel(1.0),
        right=wheel(1.0), period_ns=1_000_000, jitter_ns=-1_500, latency_ns=350_000,
        compute_ns=120_000, overruns=0, safe_state=False, fault="")
