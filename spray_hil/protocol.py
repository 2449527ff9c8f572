"""Drive CAN protocol: the message types, their pure codec and the protocol configuration.

The wire layout's source of truth is ``spray_hil/spray_drive.dbc`` (the tests
decode this codec's frames with cantools against it, both directions);
``docs/protocol.md`` has the frame table, state machine and bus-load budget.
Default ids for node n: NMT 0x000, SYNC 0x080, Feedback 0x180+n, Command
0x200+n, Heartbeat 0x700+n; 11-bit ids, little-endian, every frame ending in a
CRC-8/AUTOSAR byte over ``[id & 0xFF, id >> 8] + payload[:-1]`` (the id is
folded in so a frame replayed under another node's id fails the check).
Commands and addressed NMT frames also carry the target drive's *session*
(announced in its heartbeat), so a frame recorded in one session is refused in
any later one (docs/protocol.md, "Freshness"). Stateful checks (session,
alive-counter window, watchdog) live in :mod:`spray_hil.drive_logic`.

Beside the codec, each in its own module: the check byte (:mod:`spray_hil.crc`), the
wrapping counters' arithmetic (:mod:`spray_hil.counters`) and the bus-load budget
(:mod:`spray_hil.bus_load`).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import NamedTuple

from pydantic import BaseModel, ConfigDict, Field, model_validator

from spray_hil.crc import frame_crc
from spray_hil.errors import FrameError
from spray_hil.frames import STD_ID_MAX, CanFrame

BROADCAST_NODE = 0
VOLTAGE_SCALE_V = 0.001  # one raw unit of CmdVoltage
CURRENT_SCALE_A = 0.01  # one raw unit of FbCurrent
CURRENT_RAW_MIN, CURRENT_RAW_MAX = -2048, 2047  # signed 12-bit
CURRENT_MIN_A, CURRENT_MAX_A = CURRENT_RAW_MIN * CURRENT_SCALE_A, CURRENT_RAW_MAX * CURRENT_SCALE_A
ALIVE_MODULUS = 4096  # 12-bit command alive counter
SYNC_MODULUS = 256
SESSION_MODULUS = 1 << 16
HEARTBEAT_COUNTER_MODULUS = 256

DLC_NMT, DLC_SYNC, DLC_FEEDBACK, DLC_COMMAND, DLC_HEARTBEAT = 5, 2, 8, 7, 8


class RejectReason(IntEnum):
    """Why a received frame was not acted on. The value is the heartbeat's HbLastReject code."""

    UNKNOWN_ID = 1
    EXTENDED_ID = 2  # 29-bit frame where this protocol only uses 11-bit ids
    REMOTE_FRAME = 3
    ERROR_FRAME = 4
    WRONG_DLC = 5
    BAD_CRC = 6
    RESERVED_BITS = 7
    OUT_OF_RANGE = 8
    NON_FINITE = 9
    REPEATED_COUNTER = 10  # alive counter equal to the last accepted one
    STALE_COUNTER = 11  # alive counter outside the forward window (replay / stale)
    INVALID_FRAME = 12  # not even a classical CAN frame (FD, > 8 bytes)
    STALE_SESSION = 13  # intact, but carries another session than the drive's current one (replay, or a stale sender)

    def __str__(self) -> str:
        return self.name.lower()


class FrameRejected(FrameError):
    """A frame failed validation; ``reason`` says why, ``frame`` is the culprit (if any)."""

    def __init__(self, reason: RejectReason, detail: str, frame: CanFrame | None = None) -> None:
        where = "" if frame is None else f"frame {_frame_text(frame)}: "
        super().__init__(f"{where}{reason}: {detail}")
        self.reason = reason
        self.frame = frame


class DriveState(IntEnum):
    DISABLED = 0
    ENABLED = 1
    FAULT = 2


_DRIVE_STATES = tuple(DriveState)  # by code: DriveState(code) costs an enum call per frame


class FaultFlags(IntFlag):
    """Latched fault bits (heartbeat byte 1); cleared only by NMT CLEAR_FAULT."""

    NONE = 0
    WATCHDOG = 0x01
    ESTOP = 0x02
    BAD_FRAMES = 0x04  # too many consecutive bad command frames
    OVERCURRENT = 0x08
    SUPPLY = 0x10
    OVERTEMP = 0x20
    ENCODER = 0x40
    INTERNAL = 0x80


def describe_faults(flags: int) -> str:
    """Fault flags by name for messages, e.g. ``"WATCHDOG, BAD_FRAMES (flags 0x05)"``."""
    value = int(flags)
    names = [f.name for f in FaultFlags if f and value & f and f.name]
    if not names:
        return f"no fault flag reported (flags 0x{value:02X})"
    return f"{', '.join(names)} (flags 0x{value:02X})"


class NmtCommandCode(IntEnum):
    ENABLE = 1
    DISABLE = 2
    CLEAR_FAULT = 3
    ESTOP = 4


class ProtocolConfig(BaseModel):
    """Ids and ranges of the drive protocol (embedded in the main config)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    nmt_id: int = Field(0x000, ge=0, le=STD_ID_MAX)
    sync_id: int = Field(0x080, ge=0, le=STD_ID_MAX)
    feedback_base_id: int = Field(0x180, ge=0, le=STD_ID_MAX)
    command_base_id: int = Field(0x200, ge=0, le=STD_ID_MAX)
    heartbeat_base_id: int = Field(0x700, ge=0, le=STD_ID_MAX)
    left_node_id: int = Field(1, ge=1, le=127)
    right_node_id: int = Field(2, ge=1, le=127)
    voltage_limit_v: float = Field(24.0, gt=0.0, le=32.767, description="|command| bound, V")
    counts_width_bits: int = Field(32, ge=8, le=32, description="encoder counter wraps at 2^width")
    alive_window: int = Field(3, ge=1, le=ALIVE_MODULUS - 2, description="max forward step of the alive counter")

    @model_validator(mode="after")
    def _ids_distinct(self) -> ProtocolConfig:
        if self.left_node_id == self.right_node_id:
            raise ValueError(f"left_node_id and right_node_id must differ (both {self.left_node_id})")
        ids: dict[int, str] = {}
        for name, ident in self.all_ids().items():
            if ident > STD_ID_MAX:
                raise ValueError(f"{name} id 0x{ident:X} exceeds the 11-bit range")
            if ident in ids:
                raise ValueError(f"{name} and {ids[ident]} share the CAN id 0x{ident:X}")
            ids[ident] = name
        return self

    @property
    def node_ids(self) -> tuple[int, int]:
        return (self.left_node_id, self.right_node_id)

    def command_id(self, node_id: int) -> int:
        return self.command_base_id + node_id

    def feedback_id(self, node_id: int) -> int:
        return self.feedback_base_id + node_id

    def heartbeat_id(self, node_id: int) -> int:
        return self.heartbeat_base_id + node_id

    def all_ids(self) -> dict[str, int]:
        out = {"nmt": self.nmt_id, "sync": self.sync_id}
        for node in self.node_ids:
            out[f"command[{node}]"] = self.command_id(node)
            out[f"feedback[{node}]"] = self.feedback_id(node)
            out[f"heartbeat[{node}]"] = self.heartbeat_id(node)
        return out


@dataclass(frozen=True, slots=True)
class VoltageCommand:
    node_id: int
    voltage_v: float
    enable: bool
    alive: int  # 0..4095
    session: int = 0  # the target drive's current session, 0..65535


@dataclass(frozen=True, slots=True)
class Feedback:
    node_id: int
    cycle_echo: int  # low 8 bits of the SYNC counter
    counts_raw: int  # 0 .. 2^counts_width - 1, wrapping
    current_a: float
    state: DriveState
    cmd_fresh: bool = False
    current_clipped: bool = False


@dataclass(frozen=True, slots=True)
class Heartbeat:
    node_id: int
    state: DriveState
    faults: FaultFlags
    rejected_total: int = 0  # saturates at 65535
    last_reject: RejectReason | None = None
    counter: int = 0  # 0..255
    session: int = 0  # the session commands and NMT frames must now carry, 0..65535


@dataclass(frozen=True, slots=True)
class NmtCommand:
    command: NmtCommandCode
    node_id: int = BROADCAST_NODE  # 0 = every node
    session: int = 0  # the target's current session; ignored for ESTOP, which must always work

    def targets(self, node_id: int) -> bool:
        return self.node_id in (BROADCAST_NODE, node_id)


@dataclass(frozen=True, slots=True)
class Sync:
    counter: int  # 0..255


Message = VoltageCommand | Feedback | Heartbeat | NmtCommand | Sync


# ------------------------------------------------------------------ encode
def _seal(arbitration_id: int, body: bytes, timestamp_ns: int) -> CanFrame:
    return CanFrame(arbitration_id, body + bytes((frame_crc(arbitration_id, body),)), timestamp_ns=timestamp_ns)


_CMD_ENABLE = 0x1000  # bit 12 of command bytes 2-3, above the 12-bit alive counter
_CMD_RESERVED = 0xE000


def _check_node(node_id: int, cfg: ProtocolConfig, *, allow_broadcast: bool = False) -> None:
    if type(node_id) is int and (node_id == cfg.left_node_id or node_id == cfg.right_node_id):
        return
    allowed = cfg.node_ids + ((BROADCAST_NODE,) if allow_broadcast else ())
    if node_id not in allowed:
        raise FrameRejected(RejectReason.OUT_OF_RANGE, f"node id {node_id!r} is not one of {allowed}")


def _check_uint(name: str, value: int, limit: int) -> None:
    if type(value) is int and 0 <= value < limit:
        return
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < limit:
        raise FrameRejected(RejectReason.OUT_OF_RANGE, f"{name}={value!r} outside 0..{limit - 1}")


def round_clamped(scaled: float, low: int, high: int) -> int:
    """``round(scaled)`` within [low, high]: clamped first, since a finite value near the float
    maximum scales to ±inf, which ``round`` cannot take (just outside the raw range is enough
    to tell the caller it was out of range)."""
    return round(min(max(scaled, low), high))


def _finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise FrameRejected(RejectReason.NON_FINITE, f"{name} is {value}")
    return value


_COMMAND_BODY = struct.Struct("<hHH")


def encode_command(msg: VoltageCommand, cfg: ProtocolConfig, timestamp_ns: int = 0) -> CanFrame:
    _check_node(msg.node_id, cfg)
    _check_uint("alive", msg.alive, ALIVE_MODULUS)
    _check_uint("session", msg.session, SESSION_MODULUS)
    volts = _finite("voltage_v", msg.voltage_v)
    limit = voltage_raw_limit(cfg)
    raw = round_clamped(volts / VOLTAGE_SCALE_V, -limit - 1, limit + 1)
    if abs(raw) > limit:
        raise FrameRejected(RejectReason.OUT_OF_RANGE, f"voltage {volts} V beyond ±{cfg.voltage_limit_v} V")
    word = msg.alive | (_CMD_ENABLE if msg.enable else 0)
    return _seal(cfg.command_base_id + msg.node_id, _COMMAND_BODY.pack(raw, word, msg.session), timestamp_ns)


def current_to_raw(current_a: float) -> tuple[int, bool]:
    """Saturating conversion a drive uses for its measurement: ``(raw, clipped)``."""
    raw = round_clamped(_finite("current_a", current_a) / CURRENT_SCALE_A, CURRENT_RAW_MIN - 1, CURRENT_RAW_MAX + 1)
    clipped = min(max(raw, CURRENT_RAW_MIN), CURRENT_RAW_MAX)
    return clipped, clipped != raw


def feedback_word(current_raw: int, state: DriveState, cmd_fresh: bool, current_clipped: bool) -> int:
    """Feedback bytes 4-5: the 12-bit current (two's complement) and the status nibble above it."""
    status = (int(state) | (0x4 if cmd_fresh else 0) | (0x8 if current_clipped else 0)) << 12
    return (current_raw & 0xFFF) | status


def voltage_raw_limit(cfg: ProtocolConfig) -> int:
    """|raw| bound of a command's voltage field under ``cfg`` (kept per config object)."""
    return _derived(cfg).voltage_raw_limit


def encode_feedback(msg: Feedback, cfg: ProtocolConfig, timestamp_ns: int = 0) -> CanFrame:
    _check_node(msg.node_id, cfg)
    _check_uint("cycle_echo", msg.cycle_echo, SYNC_MODULUS)
    _check_uint("counts_raw", msg.counts_raw, 1 << cfg.counts_width_bits)
    raw, clipped = current_to_raw(msg.current_a)
    if clipped:
        raise FrameRejected(
            RejectReason.OUT_OF_RANGE,
            f"current {msg.current_a} A outside {CURRENT_MIN_A}..{CURRENT_MAX_A} A (saturate with current_to_raw)",
        )
    word = feedback_word(raw, DriveState(msg.state), msg.cmd_fresh, msg.current_clipped)
    body = msg.counts_raw.to_bytes(4, "little") + word.to_bytes(2, "little") + bytes((msg.cycle_echo,))
    return _seal(cfg.feedback_id(msg.node_id), body, timestamp_ns)


def encode_heartbeat(msg: Heartbeat, cfg: ProtocolConfig, timestamp_ns: int = 0) -> CanFrame:
    _check_node(msg.node_id, cfg)
    _check_uint("counter", msg.counter, HEARTBEAT_COUNTER_MODULUS)
    _check_uint("faults", int(msg.faults), 256)
    _check_uint("session", msg.session, SESSION_MODULUS)
    rejected = min(max(int(msg.rejected_total), 0), 0xFFFF)
    last = 0 if msg.last_reject is None else int(RejectReason(msg.last_reject))
    body = (
        bytes((int(DriveState(msg.state)) | last << 2, int(msg.faults)))
        + rejected.to_bytes(2, "little")
        + bytes((msg.counter,))
        + msg.session.to_bytes(2, "little")
    )
    return _seal(cfg.heartbeat_id(msg.node_id), body, timestamp_ns)


def encode_nmt(msg: NmtCommand, cfg: ProtocolConfig, timestamp_ns: int = 0) -> CanFrame:
    _check_node(msg.node_id, cfg, allow_broadcast=True)
    _check_uint("session", msg.session, SESSION_MODULUS)
    body = bytes((int(NmtCommandCode(msg.command)), msg.node_id)) + msg.session.to_bytes(2, "little")
    return _seal(cfg.nmt_id, body, timestamp_ns)


def encode_sync(msg: Sync, cfg: ProtocolConfig, timestamp_ns: int = 0) -> CanFrame:
    _check_uint("sync counter", msg.counter, SYNC_MODULUS)
    return _seal(cfg.sync_id, bytes((msg.counter,)), timestamp_ns)


def encode(msg: Message, cfg: ProtocolConfig, timestamp_ns: int = 0) -> CanFrame:
    """Encode any protocol message (dispatch on its type)."""
    encoder = _ENCODERS.get(type(msg))
    if encoder is None:
        raise FrameError(f"cannot encode {type(msg).__name__}: not a protocol message")
    return encoder(msg, cfg, timestamp_ns)  # type: ignore[operator]


_ENCODERS = {
    VoltageCommand: encode_command,
    Feedback: encode_feedback,
    Heartbeat: encode_heartbeat,
    NmtCommand: encode_nmt,
    Sync: encode_sync,
}


# ------------------------------------------------------------------ decode
class _Derived(NamedTuple):
    """What the codec derives from a config once: the id table and the command's raw voltage bound."""

    ids: dict[int, tuple[str, int]]
    voltage_raw_limit: int


# id(cfg) → (cfg, derived): a cache keyed by the config's identity, checked by ``is``. An
# lru_cache keyed by the (frozen, hashable) model hashes all its fields on every lookup,
# which is a good part of a decode; a run holds one config for its whole life.
_DERIVED: dict[int, tuple[ProtocolConfig, _Derived]] = {}


def _derived(cfg: ProtocolConfig) -> _Derived:
    hit = _DERIVED.get(id(cfg))
    if hit is not None and hit[0] is cfg:
        return hit[1]
    table = {cfg.nmt_id: ("nmt", BROADCAST_NODE), cfg.sync_id: ("sync", BROADCAST_NODE)}
    for node in cfg.node_ids:
        table[cfg.command_id(node)] = ("command", node)
        table[cfg.feedback_id(node)] = ("feedback", node)
        table[cfg.heartbeat_id(node)] = ("heartbeat", node)
    derived = _Derived(table, round(cfg.voltage_limit_v / VOLTAGE_SCALE_V))
    if len(_DERIVED) >= 32:
        _DERIVED.clear()
    _DERIVED[id(cfg)] = (cfg, derived)
    return derived


def _id_table(cfg: ProtocolConfig) -> dict[int, tuple[str, int]]:
    return _derived(cfg).ids


_DLC = {"nmt": DLC_NMT, "sync": DLC_SYNC, "feedback": DLC_FEEDBACK, "command": DLC_COMMAND, "heartbeat": DLC_HEARTBEAT}


def classify(frame: CanFrame, cfg: ProtocolConfig) -> tuple[str, int] | None:
    """``(kind, node_id)`` the frame's id number belongs to, ignoring flags; None if unknown.

    Used to attribute a rejected frame (e.g. an RTR or a 29-bit frame carrying a
    command id) to the node it targets.
    """
    return _id_table(cfg).get(frame.arbitration_id)


def decode(frame: CanFrame, cfg: ProtocolConfig) -> Message:
    """Decode and validate one frame; raises :class:`FrameRejected` with the reason."""
    if frame.is_error_frame:
        raise FrameRejected(RejectReason.ERROR_FRAME, "bus error frame", frame)
    if frame.is_extended_id:
        raise FrameRejected(RejectReason.EXTENDED_ID, "protocol uses 11-bit ids only", frame)
    if frame.is_remote_frame:
        raise FrameRejected(RejectReason.REMOTE_FRAME, "RTR frames are not part of the protocol", frame)
    entry = classify(frame, cfg)
    if entry is None:
        raise FrameRejected(RejectReason.UNKNOWN_ID, "id not in the protocol configuration", frame)
    kind, node = entry
    data = frame.data
    if len(data) != _DLC[kind]:
        raise FrameRejected(RejectReason.WRONG_DLC, f"{kind} needs DLC {_DLC[kind]}, got {len(data)}", frame)
    expected = frame_crc(frame.arbitration_id, data[:-1])
    if data[-1] != expected:
        raise FrameRejected(RejectReason.BAD_CRC, f"CRC 0x{data[-1]:02X}, expected 0x{expected:02X}", frame)
    return _DECODERS[kind](frame, node, cfg)


def _decode_command(frame: CanFrame, node: int, cfg: ProtocolConfig) -> VoltageCommand:
    data = frame.data
    word = int.from_bytes(data[2:4], "little")
    if word & _CMD_RESERVED:
        raise FrameRejected(RejectReason.RESERVED_BITS, f"bytes 2-3 = 0x{word:04X} have reserved bits 13..15 set", frame)
    raw = int.from_bytes(data[0:2], "little", signed=True)
    if abs(raw) > voltage_raw_limit(cfg):
        raise FrameRejected(
            RejectReason.OUT_OF_RANGE, f"voltage {raw * VOLTAGE_SCALE_V:.3f} V beyond ±{cfg.voltage_limit_v} V", frame
        )
    session = int.from_bytes(data[4:6], "little")
    return VoltageCommand(node, raw * VOLTAGE_SCALE_V, bool(word & _CMD_ENABLE), word & (ALIVE_MODULUS - 1), session)


def _decode_feedback(frame: CanFrame, node: int, cfg: ProtocolConfig) -> Feedback:
    data = frame.data
    counts = int.from_bytes(data[0:4], "little")
    if counts >> cfg.counts_width_bits:
        raise FrameRejected(
            RejectReason.OUT_OF_RANGE, f"counts 0x{counts:08X} exceed the {cfg.counts_width_bits}-bit counter", frame
        )
    word = int.from_bytes(data[4:6], "little")
    raw = word & 0xFFF
    raw = raw - 0x1000 if raw & 0x800 else raw
    state = (word >> 12) & 0x3
    if state > DriveState.FAULT:
        raise FrameRejected(RejectReason.OUT_OF_RANGE, f"drive state code {state}", frame)
    return Feedback(
        node, data[6], counts, raw * CURRENT_SCALE_A, _DRIVE_STATES[state], bool(word & 0x4000), bool(word & 0x8000)
    )


def _decode_heartbeat(frame: CanFrame, node: int, cfg: ProtocolConfig) -> Heartbeat:
    data = frame.data
    state, code = data[0] & 0x3, data[0] >> 2
    if state > DriveState.FAULT:
        raise FrameRejected(RejectReason.OUT_OF_RANGE, f"drive state code {state}", frame)
    last: RejectReason | None = None
    if code:
        try:
            last = RejectReason(code)
        except ValueError:
            raise FrameRejected(RejectReason.OUT_OF_RANGE, f"reject reason code {code}", frame) from None
    return Heartbeat(
        node, DriveState(state), FaultFlags(data[1]), int.from_bytes(data[2:4], "little"), last, data[4],
        int.from_bytes(data[5:7], "little"),
    )


def _decode_nmt(frame: CanFrame, node: int, cfg: ProtocolConfig) -> NmtCommand:
    code, target = frame.data[0], frame.data[1]
    if code not in NmtCommandCode._value2member_map_:
        raise FrameRejected(RejectReason.OUT_OF_RANGE, f"NMT command code {code}", frame)
    if target > 127:
        raise FrameRejected(RejectReason.OUT_OF_RANGE, f"NMT node id {target} > 127", frame)
    return NmtCommand(NmtCommandCode(code), target, int.from_bytes(frame.data[2:4], "little"))


def _decode_sync(frame: CanFrame, node: int, cfg: ProtocolConfig) -> Sync:
    return Sync(frame.data[0])


_DECODERS = {
    "command": _decode_command,
    "feedback": _decode_feedback,
    "heartbeat": _decode_heartbeat,
    "nmt": _decode_nmt,
    "sync": _decode_sync,
}


def _frame_text(frame: CanFrame) -> str:
    ident = f"{frame.arbitration_id:08X}" if frame.is_extended_id else f"{frame.arbitration_id:03X}"
    flags = "R" if frame.is_remote_frame else ("E" if frame.is_error_frame else "")
    return f"{ident}#{flags}{frame.data.hex().upper()}"
