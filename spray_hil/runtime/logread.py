"""Read a spray-hil MCAP flight log, including one cut short by a crash or SIGKILL.

The file is read front to back with mcap's stream reader, which needs no
summary section: a writer killed mid-chunk leaves a file whose complete chunks
are all read; reading stops cleanly at the torn record and the result says
``truncated=True``.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from mcap.exceptions import EndOfFile
from mcap.records import Attachment, Channel, Footer, Message, Metadata
from mcap.stream_reader import StreamReader

from spray_hil.errors import FrameError, SprayHilError
from spray_hil.frames import CanFrame, format_candump
from spray_hil.state import FaultEvent, LoopState, fault_from_json_dict, from_json_dict

MAX_DECODE_ERRORS: Final = 100
MCAP_MAGIC: Final = b"\x89MCAP0\r\n"


@dataclass(frozen=True, slots=True)
class LoggedFrame:
    """A recorded frame; its time is ``frame.timestamp_ns``."""

    direction: str
    frame: CanFrame


@dataclass(frozen=True, slots=True)
class LoggedEvent:
    t_ns: int
    name: str
    data: Mapping[str, Any]


@dataclass(frozen=True)
class FlightLog:
    """Everything read from one flight log, in file (= logging) order."""

    path: Path
    frames: tuple[LoggedFrame, ...]
    states: tuple[LoopState, ...]
    faults: tuple[FaultEvent, ...]
    events: tuple[LoggedEvent, ...]
    config: dict[str, Any] | None
    dbc_text: str | None
    attachments: Mapping[str, bytes]
    metadata: Mapping[str, Mapping[str, str]]
    #: the final ``spray_hil.stats`` counts, else the last periodic /recorder/stats message
    stats: dict[str, Any] | None
    truncated: bool
    truncation_reason: str = ""
    decode_errors: tuple[str, ...] = field(default=())


def _frame_from(d: Any) -> LoggedFrame:
    if not isinstance(d, dict) or d.get("schema") != "spray_hil.CanFrame":
        raise FrameError(f"not a spray_hil.CanFrame message: {str(d)[:80]}")
    try:
        direction, data = d["direction"], bytes.fromhex(d["data"])
        if direction not in ("tx", "rx"):
            raise FrameError(f"CanFrame direction {direction!r} is neither 'tx' nor 'rx'")
        if d["dlc"] != len(data):
            raise FrameError(f"CanFrame dlc {d['dlc']} != {len(data)} data bytes")
        frame = CanFrame(arbitration_id=d["id"], data=data, is_extended_id=d["extended"] is True,
                         is_remote_frame=d["rtr"] is True, is_error_frame=d["error"] is True,
                         timestamp_ns=d["t_ns"])
    except (KeyError, TypeError, ValueError) as exc:
        raise FrameError(f"malformed CanFrame message: {exc!r}") from exc
    return LoggedFrame(direction, frame)


def _event_from(d: Any) -> LoggedEvent:
    if not isinstance(d, dict) or not isinstance(d.get("name"), str) \
            or not isinstance(d.get("t_ns"), int) or not isinstance(d.get("data"), dict):
        raise FrameError(f"malformed event message: {str(d)[:80]}")
    return LoggedEvent(d["t_ns"], d["name"], d["data"])


def _stats_from_metadata(meta: Mapping[str, str]) -> dict[str, Any]:
    def counts(prefix: str) -> dict[str, int]:
        return {k[len(prefix):]: int(v) for k, v in meta.items() if k.startswith(prefix)}

    return {"final": True, "written": counts("written_"), "dropped": counts("dropped_"),
            "encode_errors": int(meta.get("encode_errors", "0"))}


class _Collector:
    def __init__(self) -> None:
        self.frames: list[LoggedFrame] = []
        self.states: list[LoopState] = []
        self.faults: list[FaultEvent] = []
        self.events: list[LoggedEvent] = []
        self.attachments: dict[str, bytes] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.last_stats: dict[str, Any] | None = None
        self.errors: list[str] = []
        self.channels: dict[int, str] = {}

    def message(self, record: Message) -> None:
        topic = self.channels.get(record.channel_id)
        if topic is None:
            raise FrameError(f"message on unknown channel id {record.channel_id}")
        try:
            d = json.loads(record.data)
            if topic == "/can/frames":
                self.frames.append(_frame_from(d))
            elif topic == "/state":
                self.states.append(from_json_dict(d))
            elif topic == "/faults":
                self.faults.append(fault_from_json_dict(d))
            elif topic == "/events":
                self.events.append(_event_from(d))
            elif topic == "/recorder/stats" and isinstance(d, dict):
                self.last_stats = d
        except (ValueError, FrameError) as exc:
            # One bad message must not hide the rest of the flight.
            if len(self.errors) < MAX_DECODE_ERRORS:
                self.errors.append(f"{topic} @ {record.log_time}: {exc}")


def read_log(path: str | Path) -> FlightLog:
    """Read a flight log; tolerates truncation, raises SprayHilError if it is not MCAP at all."""
    path = Path(path)
    c = _Collector()
    truncated, reason = True, "no MCAP footer"
    try:
        stream = open(path, "rb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise SprayHilError(f"cannot open flight log {path}: {exc}") from exc
    with stream:
        head = stream.read(len(MCAP_MAGIC))
        if not MCAP_MAGIC.startswith(head):
            raise SprayHilError(f"{path} is not an MCAP flight log (its first bytes are {head!r})")
        stream.seek(0)
        reader = StreamReader(stream, validate_crcs=True, record_size_limit=1 << 30)
        try:
            for record in reader.records:
                if isinstance(record, Channel):
                    c.channels[record.id] = record.topic
                elif isinstance(record, Message):
                    c.message(record)
                elif isinstance(record, Attachment):
                    c.attachments[record.name] = record.data
                elif isinstance(record, Metadata):
                    c.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    reason = "file ends inside the closing MCAP magic"
            # the stream reader returns only after the footer and the closing magic
            truncated, reason = False, ""
        except EndOfFile:
            reason = "file ends before the MCAP footer (writer killed or still writing)"
        except Exception as exc:  # noqa: BLE001 - a torn record fails in many ways (struct, zstd, CRC)
            reason = f"torn record at the end of the file: {type(exc).__name__}: {exc}"
    config = None
    if "config.json" in c.attachments:
        try:
            config = json.loads(c.attachments["config.json"])
        except ValueError as exc:
            c.errors.append(f"config.json attachment: {exc}")
    dbc = c.attachments.get("can.dbc")
    stats = (_stats_from_metadata(c.metadata["spray_hil.stats"])
             if "spray_hil.stats" in c.metadata else c.last_stats)
    return FlightLog(
        path=path, frames=tuple(c.frames), states=tuple(c.states), faults=tuple(c.faults),
        events=tuple(c.events), config=config,
        dbc_text=dbc.decode("utf-8", errors="replace") if dbc is not None else None,
        attachments=c.attachments, metadata=c.metadata, stats=stats,
        truncated=truncated, truncation_reason=reason, decode_errors=tuple(c.errors))


def iter_candump(log: FlightLog, channel: str = "can0") -> Iterator[str]:
    """The log's frames as ``candump -l`` lines (replayable with ``canplayer``)."""
    for logged in log.frames:
        yield format_candump(logged.frame, channel)
