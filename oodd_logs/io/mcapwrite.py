"""An MCAP writer that builds its records itself: the bytes of ``mcap.writer.Writer``, faster.

``mcap.writer.Writer`` (with its defaults: zstd chunks, every index, statistics, summary offsets,
CRCs) spends ~50 µs of Python per ``add_message``: a ``Message`` object, a record builder and a
chunk builder per call. A scan writes one or two small messages per step of the log (the sidecar's
``/oodd/snippets`` and ``/oodd/steps``), a recorder one per step, so that was most of their
output cost. :class:`ChunkedWriter` produces the same file for the same calls, byte for byte
(``tests/test_mcapwrite.py`` checks random call sequences against ``Writer``): a message is one
``struct.pack`` and two list appends into the open chunk; the chunk, its message indexes and its
chunk index are built in bulk when it closes (past ``chunk_size`` bytes, on :meth:`flush`, or at
:meth:`finish`).

Used by :class:`oodd_logs.io.logformat.EpisodeWriter` (logs) and
:class:`oodd_logs.view.sidecar.SidecarWriter` (sidecars).
"""

from __future__ import annotations

import struct
import zlib
from typing import IO, Any

from oodd_logs.io.mcapread import MAGIC, OP_CHUNK, OP_MESSAGE, OP_MESSAGE_INDEX

__all__ = ["ChunkedWriter", "MAGIC"]

#: opcode, record length, channel id, sequence, log time, publish time (then the data)
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
#: opcode, record length, start, end, uncompressed size, crc, compression length, "zstd", data length
_CHUNK_HEAD = struct.Struct("<BQQQQII4sQ")


def record_bytes(record: Any) -> bytes:
    """One ``mcap.records`` record as bytes."""
    from mcap.data_stream import RecordBuilder

    b = RecordBuilder()
    record.write(b)
    return b.end()


class ChunkedWriter:
    """Writes one MCAP file to ``stream``: what ``mcap.writer.Writer(stream, chunk_size=...)``
    followed by ``start(profile, library)`` writes for the same calls.

    Args:
        stream: binary output, positioned where the file starts.
        chunk_size: close the open chunk once it holds more than this many bytes.
        profile, library: the Header record's fields.
    """

    def __init__(self, stream: IO[bytes], *, chunk_size: int = 1 << 20, profile: str = "", library: str = "") -> None:
        from mcap.records import Header

        self._stream = stream
        self._chunk_size = int(chunk_size)
        self._pos = 0  # bytes written: offsets for the indexes without a tell() (a syscall) each
        self._compressor: Any = None
        self._schemas: list[Any] = []
        self._channels: list[Any] = []
        self._chunk_indexes: list[Any] = []
        self._metadata_indexes: list[Any] = []
        self._channel_counts: dict[int, int] = {}  # in order of each channel's first message
        self._message_count = 0
        self._first_time = self._last_time = 0
        # The open chunk: its records as byte strings, its length, and per channel (in order of
        # first message in the chunk) the flat list [log_time, offset, log_time, offset, ...].
        self._parts: list[bytes] = []
        self._chunk_len = 0
        self._index: dict[int, list[int]] = {}
        self._chunk_messages = 0
        self._chunk_start = self._chunk_end = 0
        self._finished = False
        self._out(MAGIC)
        self._out(record_bytes(Header(profile=profile, library=library)))

    @property
    def position(self) -> int:
        """Bytes written to the stream so far."""
        return self._pos

    def _out(self, data: bytes) -> None:
        self._stream.write(data)
        self._pos += len(data)

    def _in_chunk(self, data: bytes) -> None:
        self._parts.append(data)
        self._chunk_len += len(data)
        if self._chunk_len > self._chunk_size:
            self._close_chunk()

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """A schema (written into the open chunk and the summary); returns its id, from 1."""
        from mcap.records import Schema

        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._in_chunk(record_bytes(schema))
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        """A channel (written into the open chunk and the summary); returns its id, from 1."""
        from mcap.records import Channel

        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata=dict(metadata or {}))
        self._channels.append(channel)
        self._in_chunk(record_bytes(channel))
        return channel.id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        """One message into the open chunk."""
        n = len(data)
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = []
        index += (log_time, self._chunk_len)
        self._parts += (_MESSAGE_HEAD.pack(OP_MESSAGE, n + 22, channel_id, sequence, log_time, publish_time), data)
        self._chunk_len += _MESSAGE_HEAD.size + n
        if self._chunk_messages:
            if log_time < self._chunk_start:
                self._chunk_start = log_time
            if log_time > self._chunk_end:
                self._chunk_end = log_time
        else:
            # as mcap's ChunkBuilder: the start is the first time, the end max(0, times)
            self._chunk_start = log_time
            self._chunk_end = max(0, log_time)
        self._chunk_messages += 1
        if self._message_count:
            if log_time < self._first_time:
                self._first_time = log_time
        else:
            self._first_time = log_time
        if log_time > self._last_time:
            self._last_time = log_time
        self._message_count += 1
        self._channel_counts[channel_id] = self._channel_counts.get(channel_id, 0) + 1
        if self._chunk_len > self._chunk_size:
            self._close_chunk()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A Metadata record, written at once outside the open chunk, and its index."""
        from mcap.records import Metadata, MetadataIndex

        offset = self._pos
        rec = record_bytes(Metadata(name=name, metadata=data))
        self._out(rec)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(rec), name=name))

    def _close_chunk(self) -> None:
        """Write the open chunk (zstd), its message indexes, and remember its chunk index. A chunk
        without messages stays open (its schema and channel records go into the next one)."""
        from mcap.records import ChunkIndex

        if not self._chunk_messages:
            return
        raw = b"".join(self._parts)
        if self._compressor is None:
            import zstandard

            # mcap's Writer calls zstandard.compress(raw), which builds this same level-3
            # compressor per call (~0.1 ms); one per file gives the same bytes.
            self._compressor = zstandard.ZstdCompressor(level=3)
        packed = self._compressor.compress(raw)
        offset = self._pos
        start, end = self._chunk_start, self._chunk_end
        head = _CHUNK_HEAD.pack(
            OP_CHUNK, _CHUNK_HEAD.size - 9 + len(packed), start, end, len(raw), zlib.crc32(raw), 4, b"zstd", len(packed)
        )
        self._out(head)
        self._out(packed)
        length = len(head) + len(packed)
        index_start = offset + length
        offsets: dict[int, int] = {}
        blobs = []
        pos = index_start
        for ch, flat in self._index.items():
            k = len(flat) // 2
            blob = struct.pack(f"<BQHI{2 * k}Q", OP_MESSAGE_INDEX, 6 + 16 * k, ch, 16 * k, *flat)
            offsets[ch] = pos
            pos += len(blob)
            blobs.append(blob)
        self._out(b"".join(blobs))
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=start,
                message_end_time=end,
                chunk_start_offset=offset,
                chunk_length=length,
                message_index_offsets=offsets,
                message_index_length=pos - index_start,
                compression="zstd",
                compressed_size=len(packed),
                uncompressed_size=len(raw),
            )
        )
        self._parts = []
        self._chunk_len = 0
        self._index = {}
        self._chunk_messages = 0

    def flush(self) -> None:
        """Close the open chunk (as ``Writer.flush``) and push the bytes to the OS."""
        self._close_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """Close the open chunk; write data end, the summary (as ``Writer`` lays it out), footer
        and magic. Does not close the stream."""
        from mcap.data_stream import RecordBuilder
        from mcap.opcode import Opcode
        from mcap.records import DataEnd, Footer, Statistics, SummaryOffset

        if self._finished:
            return
        self._finished = True
        self._close_chunk()
        self._out(record_bytes(DataEnd(data_section_crc=0)))
        summary_start = self._pos
        b = RecordBuilder()
        offsets = []

        def group(opcode: int, records: list[Any]) -> None:
            first = b.count
            for r in records:
                r.write(b)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + first, group_length=b.count - first))

        stats = Statistics(
            attachment_count=0,
            channel_count=len(self._channels),
            channel_message_counts=dict(self._channel_counts),
            chunk_count=len(self._chunk_indexes),
            message_count=self._message_count,
            message_start_time=self._first_time,
            message_end_time=self._last_time,
            metadata_count=len(self._metadata_indexes),
            schema_count=len(self._schemas),
        )
        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, [])
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        offset_start = summary_start + b.count
        for o in offsets:
            o.write(b)
        summary = b.end()
        footer_head = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary))
        self._out(summary)
        self._out(record_bytes(Footer(summary_start=summary_start, summary_offset_start=offset_start, summary_crc=crc)))
        self._out(MAGIC)
