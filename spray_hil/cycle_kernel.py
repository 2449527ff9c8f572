"""The real-time control cycle's work between its two system calls, as one compiled call (pure).

The plain cycle — SYNC k's two answers read, nothing else on the bus — in one numba call: both
feedbacks checked and decoded (:mod:`spray_hil.raw_codec_kernel`), their counts unwrapped, the
controller's cycle (:func:`~spray_hil.controller_kernel.controller_cycle`, the same bits as the
loop's step), both commands and SYNC k+1 encoded into the transmit records. Why: the same work as
a Python cycle is ≈ 40 interpreter steps of a few µs each that come back to a cold core once a
millisecond; compiled, the controller's CPU per 1 kHz cycle falls to about the machine's floor plus
a few tens of µs (docs/performance.md, "Thirteenth round").

Anything else — a heartbeat or any other frame in the batch, an answer missing, stale or
repeated, a drive in FAULT, a stamp the link's clock mapping cannot place — returns
:data:`LANE_FALLBACK` with nothing changed: the caller hands the bytes back and runs the cycle in
Python, which judges and reports what it is (``drivers/cycle_lane.py``).

``ls`` (int64) holds the link's constants and the state the cycles carry (``LS_*``); ``fo``
(int64) receives the cycle's feedback fields (``FO_*``).
"""

from __future__ import annotations

import functools
import types
from collections.abc import Callable
from typing import Any, Final

import numpy as np

from spray_hil.controller_kernel import OUT_HELD, OUT_LATCHED, OUT_OFF, controller_cycle, register_helpers
from spray_hil.crc import crc_after_id
from spray_hil.protocol import ALIVE_MODULUS, SYNC_MODULUS
from spray_hil.raw_codec_kernel import (
    FB_COUNTS,
    FB_CURRENT_RAW,
    FB_ECHO,
    FB_FRESH,
    FB_STATE,
    N_FB_FIELDS,
    feedback_of_record,
    put_command,
    put_sync,
    register_kernels,
    voltage_raw,
)

# ls: the record layout; ids and CRC registers after the id; the commands' counters and sessions;
# the unwrapped counts (last raw value, continuous count) per wheel; the counter width, the
# voltage field's bound, the oldest stamp the clock mapping trusts (ns), the enable bit
(LS_SIZE, LS_DATA_AT, LS_STAMP_AT, LS_FB_ID_L, LS_FB_ID_R, LS_FB_CRC_L, LS_FB_CRC_R, LS_CMD_ID_L, LS_CMD_ID_R,
 LS_CMD_CRC_L, LS_CMD_CRC_R, LS_SYNC_ID, LS_SYNC_CRC, LS_ALIVE_L, LS_ALIVE_R, LS_SESSION_L, LS_SESSION_R,
 LS_RAW_L, LS_RAW_R, LS_COUNTS_L, LS_COUNTS_R, LS_WIDTH, LS_LIMIT_RAW, LS_MAX_STAMP_AGE, LS_ENABLE) = range(25)
N_LS: Final = 25
# fo: per wheel the raw and continuous counts, current (10 mA units), state code, cmd_fresh, what
# the drive applied (DriveOutput's value); when the later answer was on the bus (monotonic ns)
(FO_RAW_L, FO_RAW_R, FO_COUNTS_L, FO_COUNTS_R, FO_CURRENT_L, FO_CURRENT_R, FO_STATE_L, FO_STATE_R, FO_FRESH_L,
 FO_FRESH_R, FO_APPLIED_L, FO_APPLIED_R, FO_RECEIVED) = range(13)
N_FO: Final = 13
#: nothing done: the cycle is the caller's (Python's) to run
LANE_FALLBACK: Final = 0
#: the controller stepped but a command's voltage is one the codec refuses: the caller's reference
#: encoder says why (the state the cycle advanced stays advanced, nothing was encoded to send)
LANE_REFUSED: Final = -1
_ENABLED, _FAULT = 1, 2  # DriveState's codes


def lane_cycle(rx: Any, n: int, ls: Any, table: Any, fo: Any, cs: Any, cp: Any, segments: Any, fuzzy: Any, out: Any,
               tx: Any, t_ns: float, echo: int, sync_counter: int, mono_ns: int, wall_ns: int, earliest_ns: int,
               late_ns: float, next_late_ns: float) -> int:
    """SYNC ``echo``'s answers in ``rx[:n]`` → the controller's cycle at ``t_ns`` → both commands and
    SYNC ``sync_counter`` in ``tx``; returns the bytes to send, :data:`LANE_FALLBACK` or :data:`LANE_REFUSED`.

    ``mono_ns``/``wall_ns``: the reader's clocks read together (a record's wall stamp is placed on
    the monotonic clock as ``drivers/can_drive.py`` places it); an answer on the bus before
    ``earliest_ns`` is stale. The commands' stamps are left zero: the caller stamps them as it sends.
    """
    size, data_at, stamp_at = ls[LS_SIZE], ls[LS_DATA_AT], ls[LS_STAMP_AT]
    if n != 2 * size:  # exactly the two answers, nothing else
        return LANE_FALLBACK
    f = (ls[LS_FB_ID_L], ls[LS_FB_ID_R], ls[LS_FB_CRC_L], ls[LS_FB_CRC_R])
    first, second = np.empty(N_FB_FIELDS, np.int64), np.empty(N_FB_FIELDS, np.int64)
    node0 = feedback_of_record(rx, 0, data_at, f[0], f[1], f[2], f[3], table, ls[LS_WIDTH], first)
    node1 = feedback_of_record(rx, size, data_at, f[0], f[1], f[2], f[3], table, ls[LS_WIDTH], second)
    if node0 < 0 or node1 < 0 or node0 == node1:
        return LANE_FALLBACK
    received = -1
    for r in range(2):
        fl = first if r == 0 else second
        if fl[FB_ECHO] != echo or fl[FB_STATE] == _FAULT:
            return LANE_FALLBACK
        arrival = mono_ns
        if stamp_at >= 0:
            stamp = 0
            for j in range(8):
                stamp |= int(rx[r * size + stamp_at + j]) << (8 * j)
            if stamp > 0 and 0 <= wall_ns - stamp <= ls[LS_MAX_STAMP_AGE]:
                arrival = mono_ns - (wall_ns - stamp)
        if arrival < earliest_ns:
            return LANE_FALLBACK
        received = max(received, arrival)
    fields_l, fields_r = (first, second) if node0 == 0 else (second, first)
    # the cycle is ours from here: unwrap, step, encode
    width = ls[LS_WIDTH]
    modulus, half = 1 << width, 1 << (width - 1)
    for i in range(2):
        fl = fields_l if i == 0 else fields_r
        raw = fl[FB_COUNTS]
        delta = (raw - ls[LS_RAW_L + i]) % modulus
        ls[LS_COUNTS_L + i] += delta - modulus if delta >= half else delta
        ls[LS_RAW_L + i] = raw
        fo[FO_RAW_L + i] = raw
        fo[FO_COUNTS_L + i] = ls[LS_COUNTS_L + i]
        fo[FO_CURRENT_L + i] = fl[FB_CURRENT_RAW]
        fo[FO_STATE_L + i] = fl[FB_STATE]
        fo[FO_FRESH_L + i] = fl[FB_FRESH]
        # drive_output: off unless enabled, else the fresh command or the held one
        fo[FO_APPLIED_L + i] = OUT_OFF if fl[FB_STATE] != _ENABLED else (OUT_LATCHED if fl[FB_FRESH] else OUT_HELD)
    fo[FO_RECEIVED] = received
    controller_cycle(cs, cp, segments, fuzzy, out, t_ns, float(ls[LS_COUNTS_L]), float(ls[LS_COUNTS_R]), True,
                     fo[FO_APPLIED_L], fo[FO_APPLIED_R], late_ns, next_late_ns)
    alive_l, alive_r = (ls[LS_ALIVE_L] + 1) % ALIVE_MODULUS, (ls[LS_ALIVE_R] + 1) % ALIVE_MODULUS
    enable = ls[LS_ENABLE] != 0
    if not (put_command(tx, 0, data_at, stamp_at, ls[LS_CMD_ID_L], ls[LS_CMD_CRC_L], table,
                        voltage_raw(out[0], ls[LS_LIMIT_RAW]), enable, alive_l, ls[LS_SESSION_L], 0)
            and put_command(tx, size, data_at, stamp_at, ls[LS_CMD_ID_R], ls[LS_CMD_CRC_R], table,
                            voltage_raw(out[1], ls[LS_LIMIT_RAW]), enable, alive_r, ls[LS_SESSION_R], 0)
            and put_sync(tx, 2 * size, data_at, stamp_at, ls[LS_SYNC_ID], ls[LS_SYNC_CRC], table,
                         sync_counter % SYNC_MODULUS, 0)):
        return LANE_REFUSED
    ls[LS_ALIVE_L], ls[LS_ALIVE_R] = alive_l, alive_r
    return 3 * size


def lane_state(layout: tuple[int, int, int], feedback_ids: tuple[int, int], command_ids: tuple[int, int], sync_id: int,
               counts_width: int, limit_raw: int, max_stamp_age_ns: int) -> Any:
    """A new ``ls`` for a link's record ``layout`` (size, data offset, stamp offset) and a pair's ids
    (left, right), commands enabled; the state the cycles carry is zero (:func:`carry` sets it)."""
    ls = np.zeros(N_LS, np.int64)
    ls[LS_SIZE], ls[LS_DATA_AT], ls[LS_STAMP_AT] = layout
    ls[LS_FB_ID_L], ls[LS_FB_ID_R] = feedback_ids
    ls[LS_FB_CRC_L], ls[LS_FB_CRC_R] = crc_after_id(feedback_ids[0]), crc_after_id(feedback_ids[1])
    ls[LS_CMD_ID_L], ls[LS_CMD_ID_R] = command_ids
    ls[LS_CMD_CRC_L], ls[LS_CMD_CRC_R] = crc_after_id(command_ids[0]), crc_after_id(command_ids[1])
    ls[LS_SYNC_ID], ls[LS_SYNC_CRC] = sync_id, crc_after_id(sync_id)
    ls[LS_WIDTH], ls[LS_LIMIT_RAW], ls[LS_MAX_STAMP_AGE] = counts_width, limit_raw, max_stamp_age_ns
    ls[LS_ENABLE] = 1
    return ls


def carry(ls: Any, alive: tuple[int, int], sessions: tuple[int, int], raw: tuple[int, int], counts: tuple[int, int]) -> None:
    """The state the cycles carry, per wheel (left, right): the last alive counter sent, the drive's
    session, the last raw encoder value and the continuous count it unwrapped to."""
    ls[LS_ALIVE_L], ls[LS_ALIVE_R] = alive
    ls[LS_SESSION_L], ls[LS_SESSION_R] = sessions
    ls[LS_RAW_L], ls[LS_RAW_R] = raw
    ls[LS_COUNTS_L], ls[LS_COUNTS_R] = counts


def carried(ls: Any) -> tuple[tuple[int, int], tuple[int, int], tuple[int, int]]:
    """:func:`carry`'s alive counters, raw values and counts as they are now (the sessions do not change)."""
    return ((int(ls[LS_ALIVE_L]), int(ls[LS_ALIVE_R])), (int(ls[LS_RAW_L]), int(ls[LS_RAW_R])),
            (int(ls[LS_COUNTS_L]), int(ls[LS_COUNTS_R])))


@functools.cache
def compiled_lane_cycle() -> Callable[..., int] | None:
    """numba build of :func:`lane_cycle` (compiled or loaded from numba's cache at the first call,
    never in a control period); None without numba."""
    if not (register_helpers() and register_kernels()):
        return None
    import numba  # type: ignore[import-not-found,import-untyped,unused-ignore]

    from spray_hil.controller_kernel import HELPERS, _fingerprint
    from spray_hil.raw_codec_kernel import KERNELS

    kernel = types.FunctionType(lane_cycle.__code__, lane_cycle.__globals__, lane_cycle.__name__)
    kernel.__qualname__ = f"lane_cycle_{_fingerprint((lane_cycle, controller_cycle, *HELPERS, *KERNELS))}"
    u8, i64v, f64v, f64, i64 = numba.uint8[::1], numba.int64[::1], numba.float64[::1], numba.float64, numba.int64
    signature = numba.int64(u8, i64, i64v, i64v, i64v, f64v, f64v, f64v, f64v, f64v, u8, f64, i64, i64, i64, i64, i64,
                            f64, f64)
    dispatcher = numba.njit(signature, cache=True, fastmath=False, error_model="python")(kernel)
    entry: Callable[..., int] = dispatcher.overloads[signature.args].entry_point
    return entry
