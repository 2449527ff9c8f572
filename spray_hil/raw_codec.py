"""The per-cycle frames without the reference codec's generality: the drives' side and the master's (pure).

Why: a virtual drive woken once a millisecond pays several microseconds per frame for the
reference codec's generality (a validated :class:`~spray_hil.frames.CanFrame` per frame, the
kind looked up by id, every field range-checked on encode, the CRC recomputed over the id
bytes). This module does the same for the two frames of every control cycle and nothing else:

* :meth:`RawDriveCodec.decode` accepts exactly the *valid* commands for the protocol's nodes and
  SYNC frames and returns the message :func:`spray_hil.protocol.decode` returns for them; for
  anything else (another kind, a wrong DLC, a bad CRC, reserved bits, an out-of-range voltage) it
  returns ``None``: the caller then takes the reference path, which also says why it refused.
* :meth:`RawDriveCodec.feedback` encodes a feedback frame's payload from the fields of
  :meth:`spray_hil.drive_logic.DriveNode.feedback_fields` byte for byte as
  :func:`spray_hil.protocol.encode_feedback` encodes the :class:`~spray_hil.protocol.Feedback` that
  :meth:`~spray_hil.drive_logic.DriveNode.feedback` builds from them; values outside what that
  method can produce go through the reference encoder (so its errors are the reference's).

On the master's side, :class:`RawMasterCodec` does the same for its three frames out (two
commands, SYNC) and the two in (the drives' feedback) of every cycle:
:meth:`~RawMasterCodec.command_raw` and :meth:`~RawMasterCodec.sync_raw` give the ``(id, payload)``
of the frames :func:`spray_hil.protocol.encode_command` and :func:`~spray_hil.protocol.encode_sync`
give (:meth:`~RawMasterCodec.command` and :meth:`~RawMasterCodec.sync` the frames themselves),
:meth:`~RawMasterCodec.feedback_raw` the fields of a raw frame's valid feedback (None for
anything else) and :meth:`~RawMasterCodec.decode` the message (or the ``FrameRejected``) of
:func:`spray_hil.protocol.decode`; anything but a plain valid value takes the reference function
itself. A raw-frame bus (the hub's ``sprayhub`` link) then carries a cycle without a
``CanFrame`` or a message object per frame.

All are checked against the reference codec with hypothesis (tests/spray_hil/test_raw_codec.py).
The CRC starts from the register value after the frame's two id bytes, computed once per id.
"""

from __future__ import annotations

import struct
from typing import Final

from spray_hil.frames import CanFrame

from spray_hil.crc import _CRC8H2F, crc_after_id
from spray_hil.protocol import (
    ALIVE_MODULUS,
    CURRENT_RAW_MAX,
    CURRENT_RAW_MIN,
    CURRENT_SCALE_A,
    DLC_COMMAND,
    DLC_SYNC,
    SYNC_MODULUS,
    VOLTAGE_SCALE_V,
    SESSION_MODULUS,
    DriveState,
    Feedback,
    Message,
    ProtocolConfig,
    Sync,
    VoltageCommand,
    _CMD_ENABLE,
    _CMD_RESERVED,
    _DRIVE_STATES,
    decode,
    encode_command,
    encode_feedback,
    encode_sync,
    feedback_word,
    voltage_raw_limit,
)

__all__ = ["FeedbackFields", "RawDriveCodec", "RawMasterCodec"]

_FEEDBACK_BODY: Final = struct.Struct("<IHB")
_COMMAND_BODY: Final = struct.Struct("<hHH")
_FEEDBACK_FIELDS: Final = struct.Struct("<IHBB")
_SYNCS: Final = tuple(Sync(k) for k in range(SYNC_MODULUS))  # frozen: one object per counter value will do
#: a valid feedback's fields in Feedback's order: node, cycle echo, raw counts, current (A), state,
#: cmd_fresh, current_clipped
FeedbackFields = tuple[int, int, int, float, DriveState, bool, bool]


class RawDriveCodec:
    """The per-cycle frames of the drives of one :class:`ProtocolConfig` (see the module docstring)."""

    def __init__(self, cfg: ProtocolConfig) -> None:
        self._cfg = cfg
        self._limit_raw = voltage_raw_limit(cfg)
        self.sync_id = cfg.sync_id
        self._sync_crc0 = crc_after_id(cfg.sync_id)
        #: command id -> (node id, CRC register after the id bytes)
        self._commands = {cfg.command_id(n): (n, crc_after_id(cfg.command_id(n))) for n in cfg.node_ids}
        #: node id -> (feedback id, CRC register after the id bytes)
        self._feedback = {n: (cfg.feedback_id(n), crc_after_id(cfg.feedback_id(n))) for n in cfg.node_ids}
        self._counts_modulus = 1 << cfg.counts_width_bits

    def decode(self, id_word: int, dlc: int, data: bytes) -> VoltageCommand | Sync | None:
        """A valid command or SYNC of the raw frame ``(id_word, dlc, data)``; None: take the reference path.

        ``id_word`` carries SocketCAN's flag bits (any flag: None); ``data`` holds at least ``dlc`` bytes.
        """
        table = _CRC8H2F
        if id_word == self.sync_id:
            if dlc != DLC_SYNC:
                return None
            counter = data[0]
            if data[1] != table[self._sync_crc0 ^ counter] ^ 0xFF:
                return None
            return _SYNCS[counter]
        entry = self._commands.get(id_word)
        if entry is None or dlc != DLC_COMMAND:
            return None
        node, crc = entry
        # unrolled: a loop's iterator and index cost as much as the table look-ups here
        crc = table[table[table[table[table[table[crc ^ data[0]] ^ data[1]] ^ data[2]] ^ data[3]] ^ data[4]] ^ data[5]]
        if data[6] != crc ^ 0xFF:
            return None
        word = data[2] | data[3] << 8
        if word & _CMD_RESERVED:
            return None
        raw = data[0] | data[1] << 8
        if raw & 0x8000:
            raw -= 0x10000
        if abs(raw) > self._limit_raw:
            return None
        return VoltageCommand(node, raw * VOLTAGE_SCALE_V, bool(word & _CMD_ENABLE), word & (ALIVE_MODULUS - 1),
                              data[4] | data[5] << 8)

    def feedback(self, node_id: int, cycle_echo: int, counts_raw: int, current_raw: int, state: DriveState,
                 cmd_fresh: bool, current_clipped: bool) -> tuple[int, bytes]:
        """``(id, payload)`` of the feedback with these fields; ``current_raw`` in units of 10 mA.

        The same bytes as ``encode_feedback(Feedback(node_id, cycle_echo, counts_raw,
        current_raw * CURRENT_SCALE_A, state, cmd_fresh, current_clipped))``.
        """
        entry = self._feedback.get(node_id)
        if (entry is None or not 0 <= cycle_echo < SYNC_MODULUS or not 0 <= counts_raw < self._counts_modulus
                or not CURRENT_RAW_MIN <= current_raw <= CURRENT_RAW_MAX or type(counts_raw) is not int
                or type(cycle_echo) is not int or type(current_raw) is not int):
            fb = Feedback(node_id, cycle_echo, counts_raw, current_raw * CURRENT_SCALE_A, state, cmd_fresh,
                          current_clipped)
            frame = encode_feedback(fb, self._cfg)  # the reference's checks and errors
            return frame.arbitration_id, frame.data
        ident, crc = entry
        word = feedback_word(current_raw, state, cmd_fresh, current_clipped)
        body = _FEEDBACK_BODY.pack(counts_raw, word, cycle_echo)
        t = _CRC8H2F
        crc = t[t[t[t[t[t[t[crc ^ body[0]] ^ body[1]] ^ body[2]] ^ body[3]] ^ body[4]] ^ body[5]] ^ body[6]]
        return ident, body + bytes((crc ^ 0xFF,))



class RawMasterCodec:
    """The master's per-cycle frames for one :class:`ProtocolConfig` (see the module docstring)."""

    def __init__(self, cfg: ProtocolConfig) -> None:
        self._cfg = cfg
        self._limit_raw = voltage_raw_limit(cfg)
        #: node id -> (command id, CRC register after the id bytes)
        self._commands = {n: (cfg.command_id(n), crc_after_id(cfg.command_id(n))) for n in cfg.node_ids}
        self._sync_id = cfg.sync_id
        crc0, table = crc_after_id(cfg.sync_id), _CRC8H2F
        #: the SYNC payload of each counter value
        self._syncs = tuple(bytes((k, table[crc0 ^ k] ^ 0xFF)) for k in range(SYNC_MODULUS))
        #: feedback id -> (node id, CRC register after the id bytes)
        self._feedback = {cfg.feedback_id(n): (n, crc_after_id(cfg.feedback_id(n))) for n in cfg.node_ids}
        self._counts_width = cfg.counts_width_bits

    def command_raw(self, node_id: int, voltage_v: float, enable: bool, alive: int, session: int) -> tuple[int, bytes]:
        """``(id, payload)`` of ``encode_command(VoltageCommand(node_id, voltage_v, enable, alive, session), cfg)``
        (its errors for anything it refuses): what a raw-frame bus sends as it is."""
        entry = self._commands.get(node_id)
        raw = self._limit_raw + 1
        if (entry is not None and type(voltage_v) is float and type(alive) is int and type(session) is int
                and 0 <= alive < ALIVE_MODULUS and 0 <= session < SESSION_MODULUS and -1e6 < voltage_v < 1e6):
            raw = round(voltage_v / VOLTAGE_SCALE_V)  # NaN fails the bound above, as does ±inf
        if raw > self._limit_raw or raw < -self._limit_raw or type(enable) is not bool:
            # the reference's checks and errors (a voltage out of range, a bad node, counter, type)
            frame = encode_command(VoltageCommand(node_id, voltage_v, enable, alive, session), self._cfg)
            return frame.arbitration_id, frame.data
        ident, crc = entry  # type: ignore[misc]
        body = _COMMAND_BODY.pack(raw, alive | _CMD_ENABLE if enable else alive, session)
        t = _CRC8H2F
        crc = t[t[t[t[t[t[crc ^ body[0]] ^ body[1]] ^ body[2]] ^ body[3]] ^ body[4]] ^ body[5]]
        return ident, body + bytes((crc ^ 0xFF,))

    def command(self, node_id: int, voltage_v: float, enable: bool, alive: int, session: int,
                timestamp_ns: int = 0) -> CanFrame:
        """The frame ``encode_command(VoltageCommand(node_id, voltage_v, enable, alive, session), cfg, timestamp_ns)``."""
        ident, data = self.command_raw(node_id, voltage_v, enable, alive, session)
        return CanFrame(ident, data, timestamp_ns=timestamp_ns)

    def sync_raw(self, counter: int) -> tuple[int, bytes]:
        """``(id, payload)`` of ``encode_sync(Sync(counter), cfg)`` (its errors)."""
        if type(counter) is not int or not 0 <= counter < SYNC_MODULUS:
            frame = encode_sync(Sync(counter), self._cfg)
            return frame.arbitration_id, frame.data
        return self._sync_id, self._syncs[counter]

    def sync(self, counter: int, timestamp_ns: int = 0) -> CanFrame:
        """The frame ``encode_sync(Sync(counter), cfg, timestamp_ns)``."""
        if type(counter) is not int or not 0 <= counter < SYNC_MODULUS:
            return encode_sync(Sync(counter), self._cfg, timestamp_ns)
        return CanFrame(self._sync_id, self._syncs[counter], timestamp_ns=timestamp_ns)

    def feedback_raw(self, id_word: int, dlc: int, data: bytes) -> FeedbackFields | None:
        """The fields of the valid feedback in the raw frame ``(id_word, dlc, data)``, in
        :class:`~spray_hil.protocol.Feedback`'s order; None for anything else (another kind, a
        flag bit, a wrong DLC or CRC, an invalid value): the reference decoder then says what it is.

        ``data`` holds at least ``dlc`` bytes. No object per frame: the master's driver reads two
        feedbacks a cycle straight from the bus's batch.
        """
        entry = self._feedback.get(id_word)
        if entry is None or dlc != 8:
            return None
        node, crc = entry
        t = _CRC8H2F
        crc = t[t[t[t[t[t[t[crc ^ data[0]] ^ data[1]] ^ data[2]] ^ data[3]] ^ data[4]] ^ data[5]] ^ data[6]]
        counts, word, echo, check = _FEEDBACK_FIELDS.unpack_from(data)
        state = (word >> 12) & 0x3
        if check != crc ^ 0xFF or counts >> self._counts_width or state > DriveState.FAULT:
            return None
        raw = word & 0xFFF
        if raw & 0x800:
            raw -= 0x1000
        return node, echo, counts, raw * CURRENT_SCALE_A, _DRIVE_STATES[state], bool(word & 0x4000), bool(word & 0x8000)

    def decode(self, frame: CanFrame) -> Message:
        """``decode(frame, cfg)``: the same message, or the same ``FrameRejected``."""
        fields = None
        if not (frame.is_extended_id or frame.is_remote_frame or frame.is_error_frame):
            fields = self.feedback_raw(frame.arbitration_id, len(frame.data), frame.data)
        return decode(frame, self._cfg) if fields is None else Feedback(*fields)
