"""Rewrite a truncated MCAP flight log into a complete, indexed file.

A writer killed mid-run leaves complete records followed by a torn one and no
summary: mcap's indexed reader (``make_reader(f).iter_messages()``, and
Foxglove's indexed open) then finds nothing. :func:`recover` reads the
complete top-level records, and from a torn last chunk every complete message
its compressed prefix still yields (zstd and lz4 decompress a prefix), then
writes them all again with a fresh summary, chunk indexes and statistics.
Metadata ``spray_hil.recovered`` says what was cut.
"""

from __future__ import annotations

import io
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Final

from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from spray_hil.errors import SprayHilError

MAGIC: Final = b"\x89MCAP0\r\n"
_OP_CHUNK: Final = 0x06
_OP_FOOTER: Final = 0x02
_RECORD_HEAD: Final = struct.Struct("<BQ")


@dataclass(frozen=True, slots=True)
class RecoverResult:
    messages: int
    truncated: bool
    reason: str
    messages_from_torn_chunk: int


def _top_level(data: bytes) -> tuple[bytes, bytes, str]:
    """(the complete top-level records, the torn record's bytes, why reading stopped)."""
    offset = len(MAGIC)
    while offset < len(data):
        if len(data) - offset < _RECORD_HEAD.size:
            return data[len(MAGIC):offset], data[offset:], "file ends inside a record header"
        opcode, length = _RECORD_HEAD.unpack_from(data, offset)
        end = offset + _RECORD_HEAD.size + length
        if end > len(data):
            return data[len(MAGIC):offset], data[offset:], f"file ends inside a record (opcode 0x{opcode:02x})"
        offset = end
        if opcode == _OP_FOOTER:
            return data[len(MAGIC):offset], b"", ""
    return data[len(MAGIC):offset], b"", "file ends before the MCAP footer"


def _torn_chunk_records(torn: bytes) -> bytes:
    """The inner records a torn chunk's prefix still yields (complete ones only, by the caller)."""
    if len(torn) < _RECORD_HEAD.size + 8 * 3 + 4 + 4 or torn[0] != _OP_CHUNK:
        return b""
    o = _RECORD_HEAD.size + 8 * 3 + 4  # start, end, uncompressed size, crc
    (n,) = struct.unpack_from("<I", torn, o)
    compression = torn[o + 4:o + 4 + n].decode(errors="replace")
    o += 4 + n + 8  # the records' length
    body = torn[o:]
    try:
        if compression == "zstd":
            import zstandard

            return bytes(zstandard.ZstdDecompressor().decompressobj().decompress(body))
        if compression == "lz4":
            import lz4.frame

            return bytes(lz4.frame.LZ4FrameDecompressor().decompress(body))
        if compression == "":
            return body
    except Exception:  # noqa: BLE001 - a corrupt prefix yields what it yields: nothing
        return b""
    return b""


def _records(stream: IO[bytes], **kw: Any) -> list[Any]:
    out: list[Any] = []
    try:
        for record in StreamReader(stream, validate_crcs=True, record_size_limit=1 << 30, **kw).records:
            out.append(record)
    except Exception:  # noqa: BLE001 - the stream ends inside a record: keep what came before
        pass
    return out


def recover(in_path: str | Path, out_path: str | Path) -> RecoverResult:
    """Write ``out_path``: every complete message of ``in_path``, indexed; SprayHilError if not MCAP."""
    in_path, out_path = Path(in_path), Path(out_path)
    try:
        data = in_path.read_bytes()
    except OSError as exc:
        raise SprayHilError(f"cannot read {in_path}: {exc}") from exc
    if not data.startswith(MAGIC):
        raise SprayHilError(f"{in_path} is not an MCAP file (its first bytes are {data[:8]!r})")
    complete, torn, reason = _top_level(data)
    records = _records(io.BytesIO(MAGIC + complete))
    extra = _records(io.BytesIO(_torn_chunk_records(torn)), skip_magic=True) if torn else []
    try:
        out = open(out_path, "wb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise SprayHilError(f"cannot create {out_path}: {exc}") from exc
    messages = from_torn = 0
    with out:
        w = Writer(out, compression=CompressionType.ZSTD)
        header = next((r for r in records if isinstance(r, Header)), None)
        w.start(profile=header.profile if header else "", library=header.library if header else "spray-hil")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for i, record in enumerate(records + extra):
            if isinstance(record, Schema):
                if record.id not in schemas:
                    schemas[record.id] = w.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel):
                if record.id not in channels:
                    channels[record.id] = w.register_channel(
                        record.topic, record.message_encoding, schemas.get(record.schema_id, 0),
                        dict(record.metadata))
            elif isinstance(record, Message) and record.channel_id in channels:
                w.add_message(channels[record.channel_id], record.log_time, record.data,
                              record.publish_time, record.sequence)
                messages += 1
                from_torn += i >= len(records)
            elif isinstance(record, Attachment):
                w.add_attachment(record.create_time, record.log_time, record.name,
                                 record.media_type, record.data)
            elif isinstance(record, Metadata):
                w.add_metadata(record.name, dict(record.metadata))
        w.add_metadata("spray_hil.recovered", {
            "source": in_path.name, "truncated": str(bool(reason)).lower(), "reason": reason,
            "messages": str(messages), "messages_from_torn_chunk": str(from_torn)})
        w.finish()
    return RecoverResult(messages=messages, truncated=bool(reason), reason=reason,
                         messages_from_torn_chunk=from_torn)
