"""What the bus model knows of one frame, apart from any bus (pure): its worst-case bits on the wire,
its arbitration key, its SocketCAN id word and whether acceptance filters pass it, whether a
record can be forwarded as it is, and whether a sender's stamp can be its time on the bus.
:class:`~spray_hil.virtual_bus.channel.Channel` is built on these."""

from __future__ import annotations

from spray_hil.bus_load import frame_bits_worst_case
from spray_hil.frames import CanFrame, stamp_is_current
from spray_hil.virtual_bus import fastlink


def send_stamp(stamp_ns: int, wall_now_ns: int) -> int | None:
    """A client's send stamp (CLOCK_REALTIME ns) if this hub can take it as the frame's time, else None."""
    return stamp_ns if stamp_is_current(stamp_ns, wall_now_ns) else None


#: worst-case wire bits by [extended][data length], for records that carry no frame object
WIRE_BITS = tuple(tuple(frame_bits_worst_case(n, ext) for n in range(9)) for ext in (False, True))
_STD_ID_EXTRA_BITS = 0x1FFF_F800


def fast_record(raw_id: int, dlc: int) -> bool:
    """Whether a record's id word and dlc are a frame :meth:`~spray_hil.virtual_bus.channel.Channel.forward_records` can carry as is.

    The rest (dlc > 8, an error flag, a standard id over 11 bits) takes the checked path, which
    refuses or converts it exactly as :func:`~spray_hil.virtual_bus.fastlink.frame_of` does.
    """
    if dlc > 8 or raw_id & fastlink.ERR_FLAG:
        return False
    return bool(raw_id & fastlink.EFF_FLAG) or not raw_id & _STD_ID_EXTRA_BITS


def id_word(frame: CanFrame) -> int:
    """A frame's SocketCAN id word (id | EFF | RTR), what acceptance filters match."""
    return frame.arbitration_id | (fastlink.EFF_FLAG if frame.is_extended_id else 0) | (
        fastlink.RTR_FLAG if frame.is_remote_frame else 0)


def accepts(filters: tuple[tuple[int, int], ...], word: int) -> bool:
    """Whether one of ``filters`` passes the id word (``CAN_RAW_FILTER``: word & mask == f & mask)."""
    return any(word & mask == f & mask for f, mask in filters)


def wire_bits(frame: CanFrame) -> int:
    """Worst-case bits ``frame`` occupies on the wire (a remote frame has no data field)."""
    return frame_bits_worst_case(0 if frame.is_remote_frame else len(frame.data), frame.is_extended_id)


def arbitration_key(frame: CanFrame) -> tuple[int, int, int]:
    """Sorts as CAN arbitration does: the smallest key wins the bus."""
    if frame.is_extended_id:
        return (frame.arbitration_id >> 18, 1, frame.arbitration_id & 0x3FFFF)
    return (frame.arbitration_id, 0, 0)
