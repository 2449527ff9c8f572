"""An ``mcap.writer.Writer`` whose per-message path is one struct pack into the open chunk,
and whose chunks are compressed by one reused compression context.

The stock ``Writer.add_message`` builds a ``Message`` record object and writes it through
five small ``RecordBuilder`` calls plus a seek back to patch the length: about 8 µs a message
on the build machine, most of the recorder process's CPU at 6 messages per 1 kHz cycle
(docs/performance.md "Recorder"). :class:`FastWriter` writes the same bytes (a test compares
both writers' files byte for byte) and keeps the same chunk, index and statistics bookkeeping,
so everything else — schemas, channels, metadata, attachments, the summary — stays the
library's. Chunk finalisation is the library's too, restated with a compressor made once
(``zstd_level`` 3 is the library's choice and gives its bytes; the recorder uses 1: faster and,
on its records, no larger). It reaches the library's private state (name-mangled attributes of
``Writer``); the ``mcap`` pin in pyproject.toml (<2) bounds the versions it must match, and
:func:`FastWriter.__init__` refuses a library whose internals are not the expected ones.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable
from itertools import chain
from typing import IO, Any, Final

import lz4.frame
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Chunk, ChunkIndex, MessageIndex
from mcap.writer import CompressionType, IndexType, Writer

from spray_hil.errors import SprayHilError

#: opcode 0x05, record length, channel_id, sequence, log_time, publish_time (the MCAP Message record)
_MESSAGE_HEAD: Final = struct.Struct("<BQHIQQ")
_MESSAGE_FIELDS: Final = _MESSAGE_HEAD.size - 9  # the record length counts what follows it
_OPCODE_MESSAGE: Final = 0x05
_INDEX_HEAD: Final = struct.Struct("<HI")


class _MessageIndex(MessageIndex):
    """A MessageIndex record written in one pack rather than two calls per message."""

    def write(self, stream: RecordBuilder) -> None:
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write(_INDEX_HEAD.pack(self.channel_id, 16 * len(self.records)))
        stream.write(struct.pack(f"<{2 * len(self.records)}Q", *chain.from_iterable(self.records)))
        stream.finish_record()


class FastWriter(Writer):
    """``mcap.writer.Writer`` with a cheap :meth:`add_message` (chunked files only)."""

    def __init__(self, stream: IO[bytes], *, chunk_size: int, compression: CompressionType,
                 zstd_level: int = 3) -> None:
        super().__init__(stream, chunk_size=chunk_size, compression=compression)
        try:
            self._chunk: Any = self._Writer__chunk_builder  # type: ignore[attr-defined]
            self._stats: Any = self._Writer__statistics  # type: ignore[attr-defined]
            self._flush_records = self._Writer__flush  # type: ignore[attr-defined]
            self._out: Any = self._Writer__stream  # type: ignore[attr-defined]
            self._records: Any = self._Writer__record_builder  # type: ignore[attr-defined]
            self._chunk_indices: list[ChunkIndex] = self._Writer__chunk_indices  # type: ignore[attr-defined]
            self._crcs: bool = self._Writer__enable_crcs  # type: ignore[attr-defined]
            self._index_messages = bool(self._Writer__index_types & IndexType.MESSAGE)  # type: ignore[attr-defined]
            self._chunk.record_writer._buffer.tell  # noqa: B018 - probes the layout
            self._stats.channel_message_counts  # noqa: B018
        except AttributeError as exc:
            raise SprayHilError(f"mcap writer internals changed ({exc}): "
                                "spray_hil/runtime/mcap_writer.py needs updating") from exc
        self._chunk_size = chunk_size
        # one compression context for the whole file: zstandard.compress(), which the library
        # calls, builds a new one (megabytes at level 3) for every chunk
        self._compress: Callable[[bytes], bytes]
        if compression == CompressionType.ZSTD:
            self._compression_name, self._compress = "zstd", zstandard.ZstdCompressor(level=zstd_level).compress
        elif compression == CompressionType.LZ4:
            self._compression_name, self._compress = "lz4", lz4.frame.compress
        else:
            self._compression_name, self._compress = "", bytes

    def _Writer__finalize_chunk(self) -> None:  # noqa: N802 - replaces the library's private method
        """The library's chunk finalisation (same records, same order) with our compressor."""
        chunk = self._chunk
        if chunk.num_messages == 0:
            return
        self._stats.chunk_count += 1
        chunk_data = chunk.end()
        compressed = self._compress(chunk_data)
        record = Chunk(compression=self._compression_name, data=compressed,
                       message_start_time=chunk.message_start_time,
                       message_end_time=chunk.message_end_time,
                       uncompressed_crc=zlib.crc32(chunk_data) if self._crcs else 0,
                       uncompressed_size=len(chunk_data))
        self._flush_records()
        start = self._out.tell()
        record.write(self._records)
        index = ChunkIndex(message_start_time=record.message_start_time,
                           message_end_time=record.message_end_time, chunk_start_offset=start,
                           chunk_length=self._records.count, message_index_offsets={},
                           message_index_length=0, compression=record.compression,
                           compressed_size=len(compressed), uncompressed_size=record.uncompressed_size)
        self._flush_records()
        index_start = self._out.tell()
        if self._index_messages:
            for channel_id, message_index in chunk.message_indices.items():
                index.message_index_offsets[channel_id] = index_start + self._records.count
                message_index.write(self._records)
        index.message_index_length = self._records.count
        self._flush_records()
        self._chunk_indices.append(index)
        chunk.reset()

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        """The same bytes and bookkeeping as ``Writer.add_message`` on a chunked file."""
        stats, chunk = self._stats, self._chunk
        if stats.message_count == 0:
            stats.message_start_time = log_time
        elif log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:
            stats.message_end_time = log_time
        stats.channel_message_counts[channel_id] += 1
        stats.message_count += 1
        if chunk.num_messages == 0:
            chunk.message_start_time = log_time
        elif log_time < chunk.message_start_time:
            chunk.message_start_time = log_time
        if log_time > chunk.message_end_time:
            chunk.message_end_time = log_time
        buffer = chunk.record_writer._buffer  # noqa: SLF001 - replaced at every chunk's end
        offset = buffer.tell()
        index = chunk.message_indices.get(channel_id)
        if index is None:
            index = chunk.message_indices[channel_id] = _MessageIndex(channel_id=channel_id, records=[])
        index.records.append((log_time, offset))
        chunk.num_messages += 1
        buffer.write(_MESSAGE_HEAD.pack(_OPCODE_MESSAGE, _MESSAGE_FIELDS + len(data), channel_id,
                                        sequence, log_time, publish_time))
        buffer.write(data)
        if buffer.tell() > self._chunk_size:
            self._Writer__finalize_chunk()
