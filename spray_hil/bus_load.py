"""The bus-load budget: worst-case bits on the wire per frame and per control cycle.

Sizing arithmetic, not codec: it says whether a control rate fits a bitrate (docs/protocol.md,
"Bus-load budget"), and what each frame costs on the virtual bus's channel model
(``virtual_bus/channel.py``, which holds the wire that long when it emulates the bitrate).
Only the frames' DLCs come from :mod:`spray_hil.protocol`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from spray_hil.protocol import DLC_COMMAND, DLC_FEEDBACK, DLC_HEARTBEAT, DLC_SYNC


def frame_bits_worst_case(dlc: int, extended: bool = False) -> int:
    """Worst-case length in bits of one classical data frame, incl. stuffing and interframe space.

    Davis et al. (2007): the 34 (standard) or 54 (extended) stuffable header
    and CRC bits plus 8·dlc data bits can carry one stuff bit per 4 bits after
    the first; 13 fixed-form bits follow (CRC delimiter, ACK, EOF, 3-bit IFS).
    Standard id, 8 bytes: 135 bits; extended, 8 bytes: 160 bits.
    """
    if not 0 <= dlc <= 8:
        raise ValueError(f"classical CAN DLC {dlc} outside 0..8")
    stuffable = (54 if extended else 34) + 8 * dlc
    return stuffable + (stuffable - 1) // 4 + 13


@dataclass(frozen=True, slots=True)
class BusLoad:
    """Bus occupancy of the synchronous control exchange at one control rate and bitrate."""

    bitrate_bps: int
    control_rate_hz: float
    bits_per_cycle: int  # n commands + SYNC + n feedbacks, worst case
    heartbeat_bits_per_s: float
    load: float  # fraction of the bitrate, 0..(>1 means it does not fit)
    cycle_airtime_ns: int  # time the per-cycle frames occupy the wire

    @property
    def max_rate_hz_at_half_load(self) -> float:
        return max_control_rate_hz(self.bitrate_bps, 0.5, self.bits_per_cycle, self.heartbeat_bits_per_s)


def cycle_bits(n_drives: int = 2) -> int:
    """Worst-case bits of one control cycle: n commands, one SYNC, n feedbacks."""
    return n_drives * (frame_bits_worst_case(DLC_COMMAND) + frame_bits_worst_case(DLC_FEEDBACK)) + (
        frame_bits_worst_case(DLC_SYNC)
    )



def heartbeat_bits_per_s(n_drives: int = 2, heartbeat_period_ns: int = 100_000_000) -> float:
    if heartbeat_period_ns <= 0:
        raise ValueError(f"heartbeat_period_ns must be > 0, got {heartbeat_period_ns}")
    return n_drives * frame_bits_worst_case(DLC_HEARTBEAT) * 1e9 / heartbeat_period_ns


def max_control_rate_hz(bitrate_bps: int, load: float, bits_per_cycle: int, hb_bits_per_s: float) -> float:
    """Highest control rate whose traffic (heartbeats included) stays within ``load`` of the bitrate."""
    return max(0.0, (load * bitrate_bps - hb_bits_per_s) / bits_per_cycle)


def bus_load(
    control_rate_hz: float,
    bitrate_bps: int,
    n_drives: int = 2,
    heartbeat_period_ns: int = 100_000_000,
) -> BusLoad:
    """Worst-case bus load of ``n_drives`` drives exchanging commands/SYNC/feedback every cycle."""
    if not (math.isfinite(control_rate_hz) and control_rate_hz > 0):
        raise ValueError(f"control_rate_hz must be a positive number, got {control_rate_hz}")
    if bitrate_bps <= 0 or n_drives <= 0:
        raise ValueError(f"bitrate_bps ({bitrate_bps}) and n_drives ({n_drives}) must be > 0")
    bits = cycle_bits(n_drives)
    hb = heartbeat_bits_per_s(n_drives, heartbeat_period_ns)
    return BusLoad(
        bitrate_bps=bitrate_bps,
        control_rate_hz=control_rate_hz,
        bits_per_cycle=bits,
        heartbeat_bits_per_s=hb,
        load=(bits * control_rate_hz + hb) / bitrate_bps,
        cycle_airtime_ns=round(bits * 1e9 / bitrate_bps),
    )
