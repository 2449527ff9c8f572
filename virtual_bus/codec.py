"""The socketcand ASCII protocol as pure functions: framing, parsing and formatting (no I/O).

Every message is ``< WORD ARGS... >``; no newlines are needed and whitespace between
messages is ignored.  The subset the hub speaks (the socketcand daemon's own protocol
description is the reference; the hub's behaviour per command is in
:mod:`spray_hil.virtual_bus.session`):

* client -> hub: ``< open NAME >`` (``[A-Za-z0-9_.-]``, at most 16 characters),
  ``< rawmode >``, ``< bcmmode >``, ``< echo >``, ``< stats >`` (our extension),
  ``< send ID DLC B0 .. Bn >`` and ``< sendrtr ID DLC >``: ID is 1..8 hex digits, exactly 8
  meaning a 29-bit id; DLC 0..8; one 1-2 digit hex token per data byte;
* hub -> client: ``< hi >``, ``< ok >``, ``< echo >``, ``< frame ID SECS.USECS HEXDATA >``
  (ID as %03X / %08X), ``< rtr ID SECS.USECS DLC >``, ``< error CLASS SECS.USECS >`` (CLASS
  = a Linux can/error.h class, e.g. 040 bus-off, 100 restarted), ``< stats {JSON} >``,
  ``< error could not open bus >``, ``< error unknown command >``, ``< error too many clients >``.

Frames are the project's one frame type, :class:`spray_hil.frames.CanFrame`.  A remote
(RTR) frame carries no data there, but the wire carries the DLC it requests, so every
parse/format function here passes the DLC beside the frame: ``(frame, dlc)`` with
``dlc == len(frame.data)`` for a data frame.

Remote frames and python-can.  The hub carries RTR frames end to end between clients that
speak this codec (or any raw socketcand client).  python-can's stock socketcand client
(``can/interfaces/socketcand/socketcand.py``, python-can 4.x) loses them in both directions:

* sending: ``convert_can_message_to_ascii_message`` ignores ``Message.is_remote_frame`` and
  always writes ``< send ID DLC data... >`` with no data bytes for a remote frame.  With DLC 0
  that is a data frame with no bytes (the RTR bit is lost, the receiver sees a data frame);
  with DLC 1..8 it is a send whose byte count does not match its DLC, which the hub counts
  in ``bad_lines`` and ignores (socketcand does the same);
* receiving: ``convert_ascii_message_to_can_message`` understands only ``< frame `` and
  ``< error ``; an ``< rtr ... >`` line falls through to "Could not parse ascii message",
  returns None, and ``SocketCanDaemonBus._recv_internal`` logs "Invalid Frame" and drops it.

``tests/virtual_bus/test_remote_frames.py`` pins both drops against the installed python-can.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from typing import Any

from spray_hil.frames import EXT_ID_MAX, MAX_DLC, STD_ID_MAX, CanFrame

__all__ = ["CHANNEL_RE", "NS_PER_S", "extract_messages", "format_error", "format_frame", "format_send",
           "format_stats", "message_words", "parse_filter", "parse_received", "parse_send", "parse_stats"]

NS_PER_S = 1_000_000_000
CHANNEL_RE = re.compile(r"[A-Za-z0-9_.-]{1,16}\Z")
_HEX = frozenset("0123456789abcdefABCDEF")
_WS = b" \t\r\n"

HI = b"< hi >"
OK = b"< ok >"
ECHO = b"< echo >"
ERROR_UNKNOWN_COMMAND = b"< error unknown command >"
ERROR_COULD_NOT_OPEN = b"< error could not open bus >"
ERROR_TOO_MANY_CLIENTS = b"< error too many clients >"
_STATS_PREFIX = b"< stats "


def extract_messages(buf: bytearray, max_len: int) -> tuple[list[bytes], int, int]:
    """Remove complete ``<...>`` messages from ``buf``; return (messages, bad, garbage bytes).

    A message longer than ``max_len`` characters, or one interrupted by a new ``<``, is bad;
    non-whitespace bytes outside messages are garbage.  An unterminated tail no longer than
    ``max_len`` stays in ``buf`` for the next call.
    """
    msgs: list[bytes] = []
    bad = garbage = pos = 0
    n = len(buf)
    while pos < n:
        start = buf.find(b"<", pos)
        if start < 0:
            garbage += len(buf[pos:].translate(None, _WS))
            pos = n
            break
        garbage += len(buf[pos:start].translate(None, _WS))
        end = buf.find(b">", start + 1)
        restart = buf.find(b"<", start + 1, end if end >= 0 else n)
        if restart >= 0:  # a new message began before this one ended
            bad, pos = bad + 1, restart
            continue
        if end < 0:
            if n - start > max_len:
                bad, pos = bad + 1, n
            else:
                pos = start  # wait for the rest
            break
        if end + 1 - start > max_len:
            bad += 1
        else:
            msgs.append(bytes(buf[start:end + 1]))
        pos = end + 1
    del buf[:pos]
    return msgs, bad, garbage


def message_words(msg: bytes) -> list[str]:
    """The words of one ``<...>`` message; empty if it is empty or not ASCII."""
    try:
        return msg[1:-1].decode("ascii").split()
    except UnicodeDecodeError:
        return []


def _parse_id(ident: str) -> tuple[int, bool]:
    if not 1 <= len(ident) <= 8 or not _HEX.issuperset(ident):
        raise ValueError(f"bad CAN id {ident!r}")
    can_id, extended = int(ident, 16), len(ident) == 8
    if extended and can_id > EXT_ID_MAX:
        raise ValueError(f"extended id 0x{can_id:X} exceeds 29 bits")
    if not extended and can_id > STD_ID_MAX:
        raise ValueError(f"standard id 0x{can_id:X} exceeds 11 bits (use 8 digits for extended)")
    return can_id, extended


def _parse_dlc(tok: str) -> int:
    if not (tok.isascii() and tok.isdigit()) or int(tok) > MAX_DLC:
        raise ValueError(f"bad DLC {tok!r}, expected 0..8")
    return int(tok)


def parse_filter(arg: str) -> tuple[int, int]:
    """``WORD:MASK`` (hex, 32-bit id words with the SocketCAN flags) of ``< sprayhub-filter >``."""
    word, sep, mask = arg.partition(":")
    if not sep or not all(1 <= len(t) <= 8 and _HEX.issuperset(t) for t in (word, mask)):
        raise ValueError(f"bad filter {arg!r}, expected WORD:MASK in hex")
    return int(word, 16), int(mask, 16)


def parse_send(cmd: str, args: Sequence[str]) -> tuple[CanFrame, int]:
    """``(frame, dlc)`` from the arguments of ``send``/``sendrtr``; ValueError says what is wrong."""
    if cmd not in ("send", "sendrtr"):
        raise ValueError(f"not a send command: {cmd!r}")
    if len(args) < 2:
        raise ValueError(f"expected '< {cmd} ID DLC ... >'")
    can_id, extended = _parse_id(args[0])
    dlc, data = _parse_dlc(args[1]), args[2:]
    if cmd == "sendrtr":
        if data:
            raise ValueError("sendrtr takes no data bytes")
        return CanFrame(can_id, b"", is_extended_id=extended, is_remote_frame=True), dlc
    if len(data) != dlc:
        raise ValueError(f"DLC {dlc} but {len(data)} data bytes")
    if any(not 1 <= len(tok) <= 2 or not _HEX.issuperset(tok) for tok in data):
        raise ValueError(f"bad data bytes {list(data)!r}")
    return CanFrame(can_id, bytes(int(tok, 16) for tok in data), is_extended_id=extended), dlc


def _ident(frame: CanFrame) -> str:
    return f"{frame.arbitration_id:08X}" if frame.is_extended_id else f"{frame.arbitration_id:03X}"


def format_send(frame: CanFrame, dlc: int = 0) -> bytes:
    """The client's ``< send ... >`` (``< sendrtr ID DLC >`` for a remote frame of ``dlc``)."""
    if frame.is_error_frame:
        raise ValueError("an error frame cannot be sent")
    if frame.is_remote_frame:
        if not 0 <= dlc <= MAX_DLC:
            raise ValueError(f"bad DLC {dlc}, expected 0..8")
        return f"< sendrtr {_ident(frame)} {dlc} >".encode()
    body = "".join(f" {b:02X}" for b in frame.data)
    return f"< send {_ident(frame)} {len(frame.data)}{body} >".encode()


def _stamp(t_ns: int) -> str:
    secs, rem = divmod(t_ns, NS_PER_S)
    return f"{secs}.{rem // 1000:06d}"


def format_frame(frame: CanFrame, t_ns: int, dlc: int = 0) -> bytes:
    """The hub's ``< frame ... >`` / ``< rtr ... >`` to raw-mode clients, stamped ``t_ns``."""
    if frame.is_remote_frame:
        return f"< rtr {_ident(frame)} {_stamp(t_ns)} {dlc} >".encode()
    # No data still needs the separator: python-can splits on it and needs three fields.
    return f"< frame {_ident(frame)} {_stamp(t_ns)} {frame.data.hex().upper()} >".encode()


def format_error(error_class: int, t_ns: int) -> bytes:
    return f"< error {error_class:03X} {_stamp(t_ns)} >".encode()


def _parse_stamp(tok: str) -> int:
    secs, dot, usecs = tok.partition(".")
    if not (dot and secs.isascii() and secs.isdigit() and len(usecs) == 6 and usecs.isdigit()):
        raise ValueError(f"bad timestamp {tok!r}, expected SECS.USECS")
    return int(secs) * NS_PER_S + int(usecs) * 1000


def parse_received(msg: bytes) -> tuple[CanFrame, int]:
    """``(frame, dlc)`` from a hub-to-client ``frame``/``rtr``/``error`` message.

    The frame's ``timestamp_ns`` is the message's stamp; an error frame's id is its class.
    """
    words = message_words(msg)
    if len(words) not in (3, 4) or words[0] not in ("frame", "rtr", "error"):
        raise ValueError(f"not a frame message: {msg!r}")
    kind, t_ns = words[0], _parse_stamp(words[2])
    if kind == "error":
        if len(words) != 3 or not words[1].isascii() or not _HEX.issuperset(words[1]):
            raise ValueError(f"bad error message {msg!r}")
        error_class = int(words[1], 16)
        if error_class > EXT_ID_MAX:
            raise ValueError(f"error class 0x{error_class:X} exceeds 29 bits")
        return CanFrame(error_class, b"", is_extended_id=True, is_error_frame=True, timestamp_ns=t_ns), 0
    can_id, extended = _parse_id(words[1])
    if kind == "rtr":
        if len(words) != 4:
            raise ValueError(f"expected '< rtr ID SECS.USECS DLC >', got {msg!r}")
        dlc = _parse_dlc(words[3])
        return CanFrame(can_id, b"", is_extended_id=extended, is_remote_frame=True, timestamp_ns=t_ns), dlc
    hexdata = words[3] if len(words) == 4 else ""
    if len(hexdata) % 2 or len(hexdata) > 2 * MAX_DLC or not _HEX.issuperset(hexdata):
        raise ValueError(f"bad frame data {hexdata!r}")
    data = bytes.fromhex(hexdata)
    return CanFrame(can_id, data, is_extended_id=extended, timestamp_ns=t_ns), len(data)


def format_stats(snapshot: dict[str, Any]) -> bytes:
    return _STATS_PREFIX + json.dumps(snapshot, separators=(",", ":")).encode() + b" >"


def parse_stats(msg: bytes) -> dict[str, Any]:
    """The JSON object of a ``< stats {JSON} >`` reply; ValueError if it is not one."""
    start = msg.find(_STATS_PREFIX)
    if start < 0 or not msg.endswith(b" >"):
        raise ValueError("not a stats reply")
    value = json.loads(msg[start + len(_STATS_PREFIX):-2])
    if not isinstance(value, dict):
        raise ValueError("stats reply is not a JSON object")
    return value
