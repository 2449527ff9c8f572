"""The master's per-cycle frames as bytes of a link's records, in functions numba compiles (pure).

:class:`~spray_hil.raw_codec.RawMasterCodec` in plain integer arithmetic on byte arrays: both
commands and the SYNC written into a transmit buffer, a feedback read from a receive buffer,
with the same bytes, fields and refusals (checked against it with hypothesis:
tests/spray_hil/test_raw_codec_kernel.py). Why: a compiled control cycle that reads its answers,
steps the controller and writes its frames in one call (no Python object per frame or field)
costs the real-time controller a fraction of the interpreter's cycle (``tools/bench_fused_cycle.py``,
docs/performance.md "Thirteenth round"); these are its codec, for either record layout:

==============  ====  =====  ======  ===============================================
layout          size  data   stamp   what carries it
==============  ====  =====  ======  ===============================================
``HUB_RECORD``  24    16     8       the hub's binary link (virtual_bus/fastlink.py)
``CAN_FRAME``   16    8      none    SocketCAN's ``struct can_frame`` (drivers/socketcan_raw.py)
==============  ====  =====  ======  ===============================================

Every record starts with the id word (little-endian u32, SocketCAN's flag bits) and the DLC
byte; the three bytes after it are written zero, as is the data beyond the DLC. A function that refuses returns a code
(never raises): the caller then takes the reference codec, which also says why.
"""

from __future__ import annotations

from typing import Any, Final

from spray_hil.protocol import ALIVE_MODULUS, SESSION_MODULUS, SYNC_MODULUS, VOLTAGE_SCALE_V

#: (record size, data offset, stamp offset; −1: no stamp) of the hub's binary link's records
HUB_RECORD: Final = (24, 16, 8)
#: the same of SocketCAN's ``struct can_frame`` (classical CAN)
CAN_FRAME: Final = (16, 8, -1)
#: :func:`feedback_of_record`'s fields, in ``fields``: the cycle echo, raw counts, current in units
#: of 10 mA (signed 12 bits), drive state code, cmd_fresh, current_clipped
FB_ECHO, FB_COUNTS, FB_CURRENT_RAW, FB_STATE, FB_FRESH, FB_CLIPPED = range(6)
N_FB_FIELDS: Final = 6
#: :func:`voltage_raw`'s refusal: anything the reference encoder refuses (out of range, NaN, ±inf)
VOLTAGE_REFUSED: Final = 1 << 40
_ENABLE, _FB_MAX_STATE = 0x1000, 2  # protocol._CMD_ENABLE; DriveState.FAULT


def _put_header(buf: Any, at: int, ident: int, dlc: int, stamp_at: int, stamp_ns: int) -> None:
    """A record's id word (standard id: no flag bit), DLC and, where the layout has one, its stamp."""
    buf[at] = ident & 0xFF
    buf[at + 1] = (ident >> 8) & 0xFF
    buf[at + 2] = 0
    buf[at + 3] = 0
    buf[at + 4] = dlc
    buf[at + 5] = buf[at + 6] = buf[at + 7] = 0  # the hub's reserved bytes; can_frame's pad, res0, len8_dlc
    if stamp_at >= 0:
        for j in range(8):
            buf[at + stamp_at + j] = (stamp_ns >> (8 * j)) & 0xFF


def voltage_raw(voltage_v: float, limit_raw: int) -> int:
    """The command's voltage field (1 mV units, rounded half to even as Python's ``round``), or
    :data:`VOLTAGE_REFUSED` for what ``RawMasterCodec.command_raw`` refuses (``|raw| > limit_raw``, NaN, ±inf)."""
    if not -1e6 < voltage_v < 1e6:  # also NaN
        return VOLTAGE_REFUSED
    raw = round(voltage_v / VOLTAGE_SCALE_V)
    if raw > limit_raw or raw < -limit_raw:
        return VOLTAGE_REFUSED
    return int(raw)


def put_command(buf: Any, at: int, data_at: int, stamp_at: int, ident: int, crc_after_id: int, table: Any,
                raw_v: int, enable: bool, alive: int, session: int, stamp_ns: int) -> bool:
    """The record of ``RawMasterCodec.command_raw`` at ``buf[at:]`` (``raw_v`` from :func:`voltage_raw`);
    False (nothing written) for a counter or voltage it would refuse."""
    if raw_v == VOLTAGE_REFUSED or not 0 <= alive < ALIVE_MODULUS or not 0 <= session < SESSION_MODULUS:
        return False
    _put_header(buf, at, ident, 7, stamp_at, stamp_ns)
    word = alive | _ENABLE if enable else alive
    v = raw_v & 0xFFFF
    d = at + data_at
    buf[d], buf[d + 1], buf[d + 2], buf[d + 3], buf[d + 4], buf[d + 5] = (
        v & 0xFF, v >> 8, word & 0xFF, word >> 8, session & 0xFF, session >> 8)
    crc = crc_after_id
    for j in range(6):
        crc = table[crc ^ buf[d + j]]
    buf[d + 6] = crc ^ 0xFF
    buf[d + 7] = 0
    return True


def put_sync(buf: Any, at: int, data_at: int, stamp_at: int, ident: int, crc_after_id: int, table: Any,
             counter: int, stamp_ns: int) -> bool:
    """The record of ``RawMasterCodec.sync_raw(counter)`` at ``buf[at:]``; False for a counter it refuses."""
    if not 0 <= counter < SYNC_MODULUS:
        return False
    _put_header(buf, at, ident, 2, stamp_at, stamp_ns)
    d = at + data_at
    buf[d] = counter
    buf[d + 1] = table[crc_after_id ^ counter] ^ 0xFF
    for j in range(2, 8):
        buf[d + j] = 0
    return True


def feedback_of_record(buf: Any, at: int, data_at: int, ident_l: int, ident_r: int, crc_l: int, crc_r: int,
                       table: Any, counts_width: int, fields: Any) -> int:
    """The record at ``buf[at:]`` as a valid feedback: 0 (left) or 1 (right) with ``fields`` filled
    (``FB_*``), or −1 for anything ``RawMasterCodec.feedback_raw`` returns None for (another id or
    a flag bit, a DLC other than 8, a bad CRC, counts wider than ``counts_width``, a reserved state)."""
    # int(): a byte array's element shifted as a byte would lose its high bits (NumPy's rules)
    ident = int(buf[at]) | int(buf[at + 1]) << 8 | int(buf[at + 2]) << 16 | int(buf[at + 3]) << 24
    if ident == ident_l:
        node, crc = 0, crc_l
    elif ident == ident_r:
        node, crc = 1, crc_r
    else:
        return -1
    if buf[at + 4] != 8:
        return -1
    d = at + data_at
    for j in range(7):
        crc = table[crc ^ buf[d + j]]
    if buf[d + 7] != crc ^ 0xFF:
        return -1
    counts = int(buf[d]) | int(buf[d + 1]) << 8 | int(buf[d + 2]) << 16 | int(buf[d + 3]) << 24
    word = int(buf[d + 4]) | int(buf[d + 5]) << 8
    state = (word >> 12) & 0x3
    if counts >> counts_width or state > _FB_MAX_STATE:
        return -1
    current = word & 0xFFF
    fields[FB_ECHO] = int(buf[d + 6])
    fields[FB_COUNTS] = counts
    fields[FB_CURRENT_RAW] = current - 0x1000 if current & 0x800 else current
    fields[FB_STATE] = state
    fields[FB_FRESH] = 1 if word & 0x4000 else 0
    fields[FB_CLIPPED] = 1 if word & 0x8000 else 0
    return node


#: every function above, for numba (:func:`register_kernels`)
KERNELS: Final = (_put_header, voltage_raw, put_command, put_sync, feedback_of_record)


def register_kernels() -> bool:
    """Make the functions callable from numba code (``register_jitable``); False without numba."""
    try:
        from numba.extending import register_jitable  # type: ignore[import-not-found,import-untyped,unused-ignore]
    except ImportError:
        return False
    for fn in KERNELS:
        register_jitable(fn)
    return True
