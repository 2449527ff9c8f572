"""The project's own immutable classical-CAN frame type (pure, no python-can).

Everything above the driver layer (codec, drive logic, recorder) speaks
:class:`CanFrame`; the adapters in :mod:`drivers` convert to and from
``can.Message`` at the edge, so the pure modules never import python-can.

The text form is the ``candump -l`` log line, e.g.
``(1700000000.123456) can0 123#DEADBEEF``: the format every SocketCAN tool
(``canplayer``, ``log2asc``) and python-can's ``CanutilsLogReader`` read.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from spray_hil.errors import FrameError

STD_ID_MAX = 0x7FF
EXT_ID_MAX = 0x1FFF_FFFF
MAX_DLC = 8
#: SocketCAN marks error frames with this bit in the (extended) id; candump prints it.
CAN_ERR_FLAG = 0x2000_0000
#: SocketCAN's other id-word flags (``linux/can.h``): 29-bit id, remote frame.
CAN_EFF_FLAG = 0x8000_0000
CAN_RTR_FLAG = 0x4000_0000

#: the most a frame's wall-clock stamp may precede the reading it is compared with and still be
#: taken as the frame's time on the bus (hub: a sender's stamp; drives: the bus's stamp of a SYNC;
#: the controller: a feedback's arrival): one further back, or one from the future, is another
#: clock's (another machine, a fake clock in a test)
MAX_STAMP_AGE_NS = 1_000_000_000


def stamp_is_current(stamp_wall_ns: int, wall_now_ns: int) -> bool:
    """Whether a wall-clock stamp is this machine's: set, and within [0, :data:`MAX_STAMP_AGE_NS`] before ``wall_now_ns``."""
    return stamp_wall_ns > 0 and 0 <= wall_now_ns - stamp_wall_ns <= MAX_STAMP_AGE_NS


def bus_arrival_ns(stamp_wall_ns: int, now_ns: int, wall_now_ns: int) -> int:
    """When a frame stamped ``stamp_wall_ns`` (CLOCK_REALTIME) was on the bus, on the reader's clock.

    ``now_ns`` and ``wall_now_ns`` are the reader's clock and the wall clock read together.
    Falls back to ``now_ns`` for a stamp that is not current (:func:`stamp_is_current`).
    """
    if stamp_is_current(stamp_wall_ns, wall_now_ns):
        return now_ns - (wall_now_ns - stamp_wall_ns)
    return now_ns
#: A received frame without an object per frame, as the raw-frame fast path carries it:
#: ``(id_word, dlc, timestamp_ns, data)`` with SocketCAN's flag bits in ``id_word`` and ``data``
#: padded to 8 bytes (the order of ``struct can_frame`` and of the hub's binary records).
RawFrame = tuple[int, int, int, bytes]

_CANDUMP_RE = re.compile(
    r"^\((?P<sec>\d+)\.(?P<usec>\d{6})\)\s+(?P<chan>\S+)\s+"
    r"(?P<id>[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#(?P<body>R|[0-9A-Fa-f]*)$"
)


@dataclass(frozen=True, slots=True)
class CanFrame:
    """One classical CAN 2.0 frame (at most 8 data bytes).

    ``timestamp_ns`` is whatever clock the producer uses (the drivers stamp
    frames with ``time.monotonic_ns()`` unless given another clock); it is
    carried, never interpreted, by the pure code.
    Remote (RTR) frames carry no data here: the requested DLC is not modelled
    because this protocol rejects every RTR frame anyway.
    """

    arbitration_id: int
    data: bytes
    is_extended_id: bool = False
    is_remote_frame: bool = False
    is_error_frame: bool = False
    timestamp_ns: int = 0

    def __post_init__(self) -> None:
        # the common frame (bytes, int id and time, a standard data frame) in one test: codecs build
        # several per control cycle on both ends of the bus; anything else takes the checks below
        data, aid, ts = self.data, self.arbitration_id, self.timestamp_ns
        if (type(data) is bytes and type(aid) is int and type(ts) is int and len(data) <= MAX_DLC
                and 0 <= aid <= STD_ID_MAX and ts >= 0 and not self.is_remote_frame and not self.is_error_frame):
            return
        self._check()

    def _check(self) -> None:
        if isinstance(self.data, (bytearray, memoryview)):
            object.__setattr__(self, "data", bytes(self.data))
        if not isinstance(self.data, bytes):
            raise FrameError(f"CanFrame.data must be bytes, got {type(self.data).__name__}")
        aid = self.arbitration_id
        if isinstance(aid, bool) or not isinstance(aid, int):
            raise FrameError(f"CanFrame.arbitration_id must be int, got {type(aid).__name__}")
        limit = EXT_ID_MAX if self.is_extended_id else STD_ID_MAX
        if not 0 <= aid <= limit:
            kind = "extended (29-bit)" if self.is_extended_id else "standard (11-bit)"
            raise FrameError(f"CanFrame id 0x{aid:X} out of range for a {kind} id (max 0x{limit:X})")
        if len(self.data) > MAX_DLC:
            raise FrameError(
                f"CanFrame 0x{aid:X}: {len(self.data)} data bytes, classical CAN allows at most 8"
            )
        if self.is_remote_frame and self.is_error_frame:
            raise FrameError(f"CanFrame 0x{aid:X}: cannot be both a remote and an error frame")
        if self.is_remote_frame and self.data:
            raise FrameError(f"CanFrame 0x{aid:X}: a remote (RTR) frame carries no data")
        ts = self.timestamp_ns
        if isinstance(ts, bool) or not isinstance(ts, int) or ts < 0:
            raise FrameError(f"CanFrame.timestamp_ns must be a non-negative int, got {ts!r}")

    @property
    def dlc(self) -> int:
        return len(self.data)

    @classmethod
    def from_raw(cls, id_word: int, dlc: int, data: bytes, timestamp_ns: int) -> CanFrame:
        """The frame of a :data:`RawFrame`'s fields (SocketCAN flag bits in ``id_word``).

        Raises :class:`FrameError` for what classical CAN cannot carry (a DLC above 8, an
        11-bit frame with a larger id, a negative time).
        """
        if id_word <= STD_ID_MAX and 0 <= dlc <= MAX_DLC and timestamp_ns >= 0:
            return cls(id_word, data[:dlc], timestamp_ns=timestamp_ns)  # no flag bit: a standard data frame
        if not 0 <= dlc <= MAX_DLC:
            raise FrameError(f"raw frame 0x{id_word:08X}: dlc {dlc} outside 0..8")
        error = bool(id_word & CAN_ERR_FLAG)
        remote = bool(id_word & CAN_RTR_FLAG)
        extended = bool(id_word & CAN_EFF_FLAG)
        can_id = id_word & EXT_ID_MAX
        if not extended and not error and can_id > STD_ID_MAX:
            raise FrameError(f"raw frame: standard id 0x{can_id:X} has more than 11 bits")
        if timestamp_ns < 0:
            raise FrameError(f"raw frame 0x{can_id:X}: negative timestamp {timestamp_ns}")
        return cls(can_id, b"" if remote else bytes(data[:dlc]), extended and not error, remote, error, timestamp_ns)

    def __str__(self) -> str:
        return format_candump(self)


def format_candump(frame: CanFrame, channel: str = "can0") -> str:
    """``(secs.usecs) channel ID#DATA`` exactly as ``candump -l`` writes it."""
    if not channel or any(c.isspace() for c in channel):
        raise FrameError(f"candump channel name must be non-empty without spaces, got {channel!r}")
    secs, rem_ns = divmod(frame.timestamp_ns, 1_000_000_000)
    if frame.is_error_frame:
        ident = f"{(frame.arbitration_id & EXT_ID_MAX) | CAN_ERR_FLAG:08X}"
    elif frame.is_extended_id:
        ident = f"{frame.arbitration_id:08X}"
    else:
        ident = f"{frame.arbitration_id:03X}"
    body = "R" if frame.is_remote_frame else frame.data.hex().upper()
    return f"({secs}.{rem_ns // 1000:06d}) {channel} {ident}#{body}"


def parse_candump(line: str) -> tuple[str, CanFrame]:
    """Inverse of :func:`format_candump` (microsecond timestamp resolution).

    Returns ``(channel, frame)``; raises :class:`FrameError` naming the line.
    """
    match = _CANDUMP_RE.match(line.strip())
    if match is None:
        raise FrameError(f"not a candump log line: {line!r}")
    ident_txt = match["id"]
    ident = int(ident_txt, 16)
    body = match["body"]
    extended = len(ident_txt) == 8
    error = extended and bool(ident & CAN_ERR_FLAG)
    if body != "R" and len(body) % 2:
        raise FrameError(f"candump line has an odd number of hex digits: {line!r}")
    ts_ns = int(match["sec"]) * 1_000_000_000 + int(match["usec"]) * 1000
    frame = CanFrame(
        arbitration_id=ident & EXT_ID_MAX if error else ident,
        data=b"" if body == "R" else bytes.fromhex(body),
        is_extended_id=extended,
        is_remote_frame=body == "R",
        is_error_frame=error,
        timestamp_ns=ts_ns,
    )
    return match["chan"], frame
