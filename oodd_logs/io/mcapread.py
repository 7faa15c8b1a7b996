"""Reading MCAP files: the one record walker every reader in oodd-logs uses, and the file check.

:func:`walk` goes through a file front to back, opening chunks one at a time, and yields each
record it can parse: header, schemas, channels, messages, metadata and attachments. It salvages
what a damaged file holds, and says so in a :class:`Damage` with the same counters and warning
texts whoever reads: a corrupt chunk (bad compression, CRC, sizes) is skipped and counted, a record
whose fields do not parse is skipped and counted, and a file that ends early (cut, or its writer
never finished) yields every complete record before the cut. :func:`read_summary` reads the
summary section alone (no chunk is opened), for listings and up-to-date checks.

The writing side is :mod:`oodd_logs.io.mcapwrite`.
"""

from __future__ import annotations

import mmap
import os
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

from oodd_logs.errors import LogFormatError

__all__ = [
    "MAGIC",
    "Damage",
    "SchemaRecord",
    "ChannelRecord",
    "Summary",
    "TopicInfo",
    "check_mcap_file",
    "walk",
    "read_summary",
    "file_topics",
    "topics_line",
]

MAGIC = b"\x89MCAP0\r\n"
#: The log formats oodd-logs reads, as error messages name them (see :mod:`oodd_logs.io.sources`).
READABLE_LOGS = (
    "oodd-logs reads MCAP files (.mcap), ROS 1 bags (.bag) and ROS 2 bags "
    "(a bag folder with metadata.yaml, or its .db3 or .mcap file)"
)
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_ATTACHMENT, OP_ATTACHMENT_INDEX = 0x07, 0x08, 0x09, 0x0A
OP_STATISTICS, OP_METADATA, OP_METADATA_INDEX, OP_SUMMARY_OFFSET, OP_DATA_END = 0x0B, 0x0C, 0x0D, 0x0E, 0x0F

_MSG_HEAD = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
_FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary_start, summary_offset_start, summary_crc
#: Largest chunk the walker decompresses (its declared size); far above any writer's chunk size.
_MAX_CHUNK_BYTES = 1 << 34
_MAX_TIME = (1 << 63) - 1  # log times are kept as int64 ns
#: How many damaged records are named in warnings (all are counted).
_NAMED_BAD_RECORDS = 5


@dataclass
class Damage:
    """What a walk found wrong with a file: the counters and warnings every reader reports.

    ``truncated``: the file ends without a footer (cut, or its writer never finished);
    ``corrupt_chunks``: chunks skipped whole; ``bad_records``: records skipped whose fields do not parse.
    """

    path: str
    warnings: list[str] = field(default_factory=list)
    truncated: bool = False
    corrupt_chunks: int = 0
    bad_records: int = 0

    @property
    def damaged(self) -> bool:
        return self.truncated or self.corrupt_chunks > 0 or self.bad_records > 0

    def warn(self, text: str) -> None:
        self.warnings.append(f"{self.path}: {text}")


@dataclass(frozen=True)
class SchemaRecord:
    """A Schema record's fields."""

    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class ChannelRecord:
    """A Channel record's fields."""

    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


def check_mcap_file(path: str, what: str = "an MCAP file") -> None:
    """Raise :class:`LogFormatError` unless ``path`` is a regular file that starts like an MCAP file.

    The one check every command runs before reading a log or sidecar: a FIFO, a device or a
    folder named ``*.mcap`` is refused at once (opening or reading one could block or never end).
    """
    import stat

    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise LogFormatError(f"{path}: no such file") from None
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot read it ({exc.strerror})") from None
    if stat.S_ISDIR(st.st_mode):
        raise LogFormatError(f"{path}: is a directory, not {what}")
    if not stat.S_ISREG(st.st_mode):
        kind = "a FIFO" if stat.S_ISFIFO(st.st_mode) else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else (
            "a socket" if stat.S_ISSOCK(st.st_mode) else "not a regular file")
        raise LogFormatError(f"{path}: is {kind}, not {what}; only regular files are read")
    try:
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot read it ({exc.strerror})") from None
    if not head:
        raise LogFormatError(f"{path}: file is empty")
    if head != MAGIC:
        if what == "an MCAP file":  # a log: say which formats are read
            raise LogFormatError(f"{path}: not an MCAP file (bad magic bytes); {READABLE_LOGS}")
        raise LogFormatError(f"{path}: not an MCAP file (bad magic bytes)")


# ---------------------------------------------------------------------------------------- records
def _records(data: bytes | mmap.mmap, start: int = 0, stop: int | None = None) -> Iterator[tuple[int, int, int]]:
    """(opcode, body_start, body_end) of each record in ``data[start:stop]``, a byte string of records."""
    pos, end = start, len(data) if stop is None else stop
    while pos + 9 <= end:
        op = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        body = pos + 9
        if body + length > end:
            raise EOFError("record runs past the end of its container")
        yield op, body, body + length
        pos = body + length


class _BadRecord(ValueError):
    """A record whose fields do not parse (cut strings, invalid UTF-8, out-of-range values)."""


def _string(data: Any, p: int, end: int) -> tuple[str, int]:
    """The length-prefixed UTF-8 string at ``p`` and the position after it, inside ``[p, end)``."""
    if p + 4 > end:
        raise _BadRecord("string length past the end of the record")
    (n,) = struct.unpack_from("<I", data, p)
    if p + 4 + n > end:
        raise _BadRecord(f"string of {n} bytes runs past the end of the record")
    try:
        return bytes(data[p + 4 : p + 4 + n]).decode(), p + 4 + n
    except UnicodeDecodeError:
        raise _BadRecord("a string is not valid UTF-8") from None


def _blob(data: Any, p: int, end: int, width: str) -> tuple[bytes, int]:
    """The byte string at ``p`` with a ``width`` ("<I" or "<Q") length prefix, and the position after it."""
    size = struct.calcsize(width)
    if p + size > end:
        raise _BadRecord("byte string length past the end of the record")
    (n,) = struct.unpack_from(width, data, p)
    if p + size + n > end:
        raise _BadRecord(f"byte string of {n} bytes runs past the end of the record")
    return bytes(data[p + size : p + size + n]), p + size + n


def _string_map(data: Any, p: int, end: int) -> tuple[dict[str, str], int]:
    """A ``map<string, string>`` (u32 byte length, then pairs) and the position after it."""
    if p + 4 > end:
        raise _BadRecord("map length past the end of the record")
    (maplen,) = struct.unpack_from("<I", data, p)
    p += 4
    stop = p + maplen
    if stop > end:
        raise _BadRecord("map runs past the end of the record")
    out: dict[str, str] = {}
    while p < stop:
        k, p = _string(data, p, stop)
        out[k], p = _string(data, p, stop)
    return out, stop


def _parse_header(data: Any, body: int, end: int) -> tuple[str, str]:
    """(profile, library) of a Header record body."""
    profile, p = _string(data, body, end)
    library, _ = _string(data, p, end)
    return profile, library


def _parse_schema(data: Any, body: int, end: int) -> SchemaRecord:
    if body + 2 > end:
        raise _BadRecord("schema record too short")
    (sid,) = struct.unpack_from("<H", data, body)
    name, p = _string(data, body + 2, end)
    enc, p = _string(data, p, end)
    blob, _ = _blob(data, p, end, "<I")
    return SchemaRecord(sid, name, enc, blob)


def _parse_channel(data: Any, body: int, end: int) -> ChannelRecord:
    if body + 4 > end:
        raise _BadRecord("channel record too short")
    cid, sid = struct.unpack_from("<HH", data, body)
    topic, p = _string(data, body + 4, end)
    enc, p = _string(data, p, end)
    md, _ = _string_map(data, p, end)
    return ChannelRecord(cid, sid, topic, enc, md)


def _parse_metadata(data: Any, body: int, end: int) -> tuple[str, dict[str, str]]:
    """(name, entries) of a Metadata record body."""
    name, p = _string(data, body, end)
    md, _ = _string_map(data, p, end)
    return name, md


def _parse_message(data: Any, body: int, end: int) -> tuple[int, int, bytes]:
    """(channel_id, log_time, payload) of a Message record body."""
    if body + _MSG_HEAD.size > end:
        raise _BadRecord("message record too short")
    cid, _seq, log_time, _pub = _MSG_HEAD.unpack_from(data, body)
    if log_time > _MAX_TIME:
        raise _BadRecord(f"message log time {log_time} is out of range")
    return cid, log_time, data[body + 22 : end]


def _parse_attachment(data: Any, body: int, end: int) -> tuple[int, int, str, str, bytes]:
    """(log_time, create_time, name, media_type, data) of an Attachment record body (CRC checked)."""
    if body + 16 > end:
        raise _BadRecord("attachment record too short")
    log_time, create_time = struct.unpack_from("<QQ", data, body)
    name, p = _string(data, body + 16, end)
    media_type, p = _string(data, p, end)
    blob, p = _blob(data, p, end, "<Q")
    if p + 4 > end:
        raise _BadRecord("attachment record too short")
    (crc,) = struct.unpack_from("<I", data, p)
    if crc and zlib.crc32(data[body:p]) != crc:
        raise _BadRecord("attachment CRC mismatch")
    return log_time, create_time, name, media_type, blob


def _decompress_chunk(data: Any, body: int, end: int) -> bytes:
    """The records inside a Chunk record; raises ValueError on a corrupt chunk."""
    if body + 32 > end:
        raise ValueError("chunk record too short")
    _start, _end, usize, crc = struct.unpack_from("<QQQI", data, body)
    if usize > _MAX_CHUNK_BYTES:
        raise ValueError(f"uncompressed size {usize} is impossible")
    try:
        compression, p = _string(data, body + 28, end)
    except _BadRecord as exc:
        raise ValueError(f"compression name: {exc}") from None
    if p + 8 > end:
        raise ValueError("chunk record too short")
    (clen,) = struct.unpack_from("<Q", data, p)
    if p + 8 + clen > end:
        raise ValueError(f"compressed size {clen} runs past the end of the chunk")
    payload = data[p + 8 : p + 8 + clen]
    if compression == "zstd":
        import zstandard

        try:
            declared = zstandard.frame_content_size(payload)
            if declared >= 0 and declared != usize:
                raise ValueError(f"zstd frame holds {declared} bytes, header says {usize}")
            if declared >= 0:
                raw = zstandard.ZstdDecompressor().decompress(payload, max_output_size=usize)
            else:  # no size in the frame: stream, so that a wrong header allocates nothing
                raw = zstandard.ZstdDecompressor().decompressobj().decompress(payload)
        except zstandard.ZstdError as exc:
            raise ValueError(f"zstd: {exc}") from None
    elif compression == "lz4":
        import lz4.frame

        try:
            raw = lz4.frame.decompress(payload)
        except RuntimeError as exc:
            raise ValueError(f"lz4: {exc}") from None
    elif compression == "":
        raw = bytes(payload)
    else:
        raise ValueError(f"unknown compression {compression!r}")
    if len(raw) != usize:
        raise ValueError(f"decompressed {len(raw)} bytes, header says {usize}")
    if crc and zlib.crc32(raw) != crc:
        raise ValueError("CRC mismatch")
    return raw


#: Record kinds :func:`walk` yields, by opcode, with the parser of each.
_PARSERS = {
    OP_MESSAGE: ("message", _parse_message),
    OP_CHANNEL: ("channel", _parse_channel),
    OP_SCHEMA: ("schema", _parse_schema),
    OP_METADATA: ("metadata", _parse_metadata),
    OP_ATTACHMENT: ("attachment", _parse_attachment),
    OP_HEADER: ("header", _parse_header),
}


def _event(data: Any, op: int, body: int, end: int, damage: Damage) -> tuple[str, Any] | None:
    """One record as ``(kind, value)``; a damaged record is counted, named, and skipped (None)."""
    if op == OP_MESSAGE:  # most records: first, without the table
        try:
            return "message", _parse_message(data, body, end)
        except (_BadRecord, struct.error) as exc:
            _bad_record(damage, op, exc)
            return None
    entry = _PARSERS.get(op)
    if entry is None:
        return None
    try:
        return entry[0], entry[1](data, body, end)
    except (_BadRecord, struct.error) as exc:
        _bad_record(damage, op, exc)
        return None


def _bad_record(damage: Damage, op: int, exc: Exception) -> None:
    damage.bad_records += 1
    if damage.bad_records <= _NAMED_BAD_RECORDS:
        damage.warn(f"a damaged record (opcode 0x{op:02x}) was skipped: {exc}")


def walk(path: str, damage: Damage) -> Iterator[tuple[str, Any]]:
    """Every record of an MCAP file in file order, as ``(kind, value)``; damage goes into ``damage``.

    Kinds and values: ``"header"`` (profile, library); ``"schema"`` :class:`SchemaRecord`;
    ``"channel"`` :class:`ChannelRecord`; ``"message"`` (channel_id, log_time, payload bytes);
    ``"metadata"`` (name, entries); ``"attachment"`` (log_time, create_time, name, media_type,
    data). Chunks are decompressed one at a time and their records yielded in place; the summary
    section's records come too (a damaged file may declare a channel only there). The walk stops at
    the footer; a file without one is marked ``truncated``. Call :func:`check_mcap_file` first.
    """
    with open(path, "rb") as f:
        try:
            # A read-only map: the OS pages the file in as the walk goes, and drops what it passed.
            data = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except ValueError:  # emptied since it was checked
            raise LogFormatError(f"{path}: file is empty") from None
    size = len(data)
    pos = len(MAGIC)
    saw_footer = False
    chunk_no = 0
    try:
        for op, body, end in _records(data, pos):
            pos = end
            if op == OP_CHUNK:
                chunk_no += 1
                try:
                    raw = _decompress_chunk(data, body, end)
                    inner = list(_records(raw))
                except (ValueError, EOFError, struct.error) as exc:
                    damage.corrupt_chunks += 1
                    damage.warn(f"chunk {chunk_no} (byte {body - 9}) is corrupt ({exc}); skipped")
                    continue
                for iop, ib, ie in inner:
                    ev = _event(raw, iop, ib, ie, damage)
                    if ev is not None:
                        yield ev
            elif op == OP_FOOTER:
                saw_footer = True
                break
            else:
                ev = _event(data, op, body, end, damage)
                if ev is not None:
                    yield ev
    except (EOFError, struct.error):
        pass
    if not saw_footer:
        damage.truncated = True
        damage.warn(f"file ends at byte {size} without an MCAP footer (cut, or writer never finished); read up to byte {pos}")


# ---------------------------------------------------------------------------------------- summary
@dataclass
class Summary:
    """A file's summary section: its schemas and channels, message counts, and where its metadata is.

    Attributes:
        schemas, channels: by id.
        message_counts: messages per channel id, from the statistics (None without statistics).
        metadata_index: ``(offset, length, name)`` of each metadata record, from its index.
    """

    path: str
    schemas: dict[int, SchemaRecord] = field(default_factory=dict)
    channels: dict[int, ChannelRecord] = field(default_factory=dict)
    message_counts: dict[int, int] | None = None
    metadata_index: list[tuple[int, int, str]] = field(default_factory=list)

    def metadata(self, name: str) -> list[dict[str, str]]:
        """The entries of each metadata record named ``name``, in file order (read through the index)."""
        out: list[dict[str, str]] = []
        with open(self.path, "rb") as f:
            for offset, length, rec_name in sorted(self.metadata_index):
                if rec_name != name:
                    continue
                f.seek(offset)
                data = f.read(length)
                try:
                    recs = list(_records(data))
                    if len(recs) != 1 or recs[0][0] != OP_METADATA:
                        raise ValueError("the index does not point at a metadata record")
                    _, body, end = recs[0]
                    out.append(_parse_metadata(data, body, end)[1])
                except (_BadRecord, EOFError, struct.error) as exc:
                    raise ValueError(f"metadata record at byte {offset}: {exc}") from None
        return out


def read_summary(path: str) -> Summary:
    """The summary section of an MCAP file, found through its footer; no chunk is opened.

    Raises:
        ValueError: saying why there is none to read (cut file, no summary written, damaged summary).
    """
    size = os.path.getsize(path)
    tail = _FOOTER.size + len(MAGIC)
    if size < len(MAGIC) + tail:
        raise ValueError("no MCAP footer (cut, or written without one)")
    with open(path, "rb") as f:
        f.seek(size - tail)
        end = f.read(tail)
        op, length, start, _offsets, crc = _FOOTER.unpack_from(end, 0)
        if end[-len(MAGIC) :] != MAGIC or op != OP_FOOTER or length != _FOOTER.size - 9:
            raise ValueError("no MCAP footer (cut, or written without one)")
        footer_at = size - tail
        if start == 0:
            raise ValueError("no MCAP summary section (written without one)")
        if not len(MAGIC) <= start <= footer_at:
            raise ValueError(f"the footer's summary start {start} is outside the file")
        f.seek(start)
        data = f.read(footer_at - start)
    if crc and zlib.crc32(end[: _FOOTER.size - 4], zlib.crc32(data)) != crc:
        raise ValueError("the summary section's CRC does not match")
    out = Summary(path)
    try:
        for op, body, stop in _records(data):
            if op == OP_SCHEMA:
                s = _parse_schema(data, body, stop)
                out.schemas[s.id] = s
            elif op == OP_CHANNEL:
                c = _parse_channel(data, body, stop)
                out.channels[c.id] = c
            elif op == OP_STATISTICS:
                out.message_counts = _parse_statistics(data, body, stop)
            elif op == OP_METADATA_INDEX:
                if body + 16 > stop:
                    raise _BadRecord("metadata index record too short")
                offset, length = struct.unpack_from("<QQ", data, body)
                name, _ = _string(data, body + 16, stop)
                out.metadata_index.append((offset, length, name))
    except (_BadRecord, EOFError, struct.error) as exc:
        raise ValueError(f"damaged summary section ({exc})") from None
    return out


def _parse_statistics(data: bytes, body: int, end: int) -> dict[int, int]:
    """Messages per channel id of a Statistics record body."""
    p = body + 8 + 2 + 4 * 4 + 8 + 8  # message, schema, channel, attachment, metadata, chunk counts; times
    if p + 4 > end:
        raise _BadRecord("statistics record too short")
    (maplen,) = struct.unpack_from("<I", data, p)
    p += 4
    if p + maplen > end or maplen % 10:
        raise _BadRecord("statistics channel counts run past the end of the record")
    return {cid: n for cid, n in struct.iter_unpack("<HQ", data[p : p + maplen])}


# ---------------------------------------------------------------------------------------- topics
@dataclass(frozen=True)
class TopicInfo:
    """One topic as the file declares it (for listings and error messages)."""

    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    messages: int = 0

    def describe(self) -> str:
        schema = f" {self.schema_name}" if self.schema_name else ""
        return f"{self.topic} ({self.message_encoding}{schema}, {self.messages} msgs)"


def _topic_info(ch: ChannelRecord, schemas: dict[int, SchemaRecord], messages: int = 0) -> TopicInfo:
    schema = schemas.get(ch.schema_id)
    return TopicInfo(ch.topic, ch.message_encoding, getattr(schema, "name", ""), getattr(schema, "encoding", ""), messages)


def file_topics(path: str) -> list[TopicInfo]:
    """The topics a file declares, with message counts: from its summary when it has one (no chunk
    is opened), else by walking the records (a damaged or summary-less file)."""
    try:
        summary = read_summary(path)
    except (ValueError, OSError):
        summary = None
    if summary is not None and summary.channels:
        counts = summary.message_counts or {}
        return [_topic_info(ch, summary.schemas, int(counts.get(cid, 0))) for cid, ch in summary.channels.items()]
    schemas: dict[int, SchemaRecord] = {}
    infos: dict[int, TopicInfo] = {}
    msgs: dict[int, int] = {}
    for kind, rec in walk(path, Damage(path)):
        if kind == "message":
            msgs[rec[0]] = msgs.get(rec[0], 0) + 1
        elif kind == "channel":
            infos[rec.id] = _topic_info(rec, schemas)
        elif kind == "schema":
            schemas[rec.id] = rec
    return [replace(info, messages=msgs.get(cid, 0)) for cid, info in infos.items()]


def topics_line(topics: Iterable[TopicInfo]) -> str:
    """The topics in one line, for error messages: ``/odom (json, 300 msgs), ...``."""
    items = sorted(topics, key=lambda t: t.topic)
    return ", ".join(t.describe() for t in items) or "none"

