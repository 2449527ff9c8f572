"""The drive side's codec for raw frames: id words and bytes to messages and back, without ``CanFrame`` (pure).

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

Both are checked against the reference codec with hypothesis (tests/spray_hil/test_raw_codec.py).
The CRC starts from the register value after the frame's two id bytes, computed once per id.
"""

from __future__ import annotations

import struct
from typing import Final

from spray_hil.protocol import (
    ALIVE_MODULUS,
    CURRENT_RAW_MAX,
    CURRENT_RAW_MIN,
    CURRENT_SCALE_A,
    DLC_COMMAND,
    DLC_SYNC,
    SYNC_MODULUS,
    VOLTAGE_SCALE_V,
    DriveState,
    Feedback,
    ProtocolConfig,
    Sync,
    VoltageCommand,
    _CMD_ENABLE,
    _CMD_RESERVED,
    _CRC8H2F,
    crc_after_id,
    encode_feedback,
    feedback_word,
    voltage_raw_limit,
)

__all__ = ["RawDriveCodec"]

_FEEDBACK_BODY: Final = struct.Struct("<IHB")
_SYNCS: Final = tuple(Sync(k) for k in range(SYNC_MODULUS))  # frozen: one object per counter value will do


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

