"""Reading MCAP files record by record, salvaging what a damaged file holds, and the topics a file declares."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, replace
from typing import Any

from oodd_logs.io.reader import ReadReport

__all__ = ["iter_mcap_records", "TopicInfo", "file_topics"]

# ---------------------------------------------------------------------------------------- reading MCAP
_TIME_LIMIT = 1 << 63  # message times are kept as int64 ns


def _bad_time(report: ReadReport, rec: Any) -> None:
    report.bad_records += 1
    if report.bad_records <= 5:
        report.warn(f"a message with log time {rec.log_time} (out of range) was skipped")


def iter_mcap_records(path: str, report: ReadReport) -> Iterator[Any]:
    """Every Schema, Channel, Message and Metadata record of an MCAP file, in file order.

    Chunks are opened one at a time (a corrupt one is skipped and named in ``report``); a file that
    ends early (cut, or its writer never finished) yields every complete chunk, then stops with
    ``report.truncated`` set. Records are mcap's own (``mcap.records``).
    """
    from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader, breakup_chunk

    wanted = (Schema, Channel, Message, Metadata)
    chunk_no = 0
    saw_footer = False
    with open(path, "rb") as f:
        records = iter(StreamReader(f, emit_chunks=True, record_size_limit=1 << 32).records)
        while True:
            try:
                rec = next(records)
            except StopIteration:
                break
            except Exception as exc:  # noqa: BLE001 - mcap raises EndOfFile, struct.error, zstd errors... on damage
                report.warn(f"file is damaged after byte {f.tell()} ({type(exc).__name__}: {str(exc)[:120]}); read up to there")
                break
            if isinstance(rec, Chunk):
                chunk_no += 1
                try:
                    inner = breakup_chunk(rec, validate_crc=True)
                except Exception as exc:  # noqa: BLE001 - bad compression, CRC mismatch, cut records
                    report.corrupt_chunks += 1
                    report.warn(f"chunk {chunk_no} is corrupt ({type(exc).__name__}: {str(exc)[:120]}); skipped")
                    continue
                for r in inner:
                    if isinstance(r, Message) and not 0 <= r.log_time < _TIME_LIMIT:
                        _bad_time(report, r)
                        continue
                    yield r
            elif isinstance(rec, Footer):
                saw_footer = True
            elif isinstance(rec, Message) and not 0 <= rec.log_time < _TIME_LIMIT:
                _bad_time(report, rec)
            elif isinstance(rec, wanted):
                yield rec
    if not saw_footer:
        report.truncated = True
        report.warn("file ends without an MCAP footer (cut, or its writer never finished); every complete chunk was read")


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


def file_topics(path: str) -> list[TopicInfo]:
    """The topics a file declares, with message counts: from its summary when it has one (no chunk
    is opened), else by walking the records (a damaged or summary-less file)."""
    from mcap.reader import make_reader

    summary = None
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - a cut footer raises several types; walk the file instead
        summary = None
    if summary is not None and summary.channels:
        counts = summary.statistics.channel_message_counts if summary.statistics is not None else {}
        out = []
        for cid, ch in summary.channels.items():
            schema = summary.schemas.get(ch.schema_id)
            out.append(TopicInfo(ch.topic, ch.message_encoding, getattr(schema, "name", ""),
                                 getattr(schema, "encoding", ""), int(counts.get(cid, 0))))
        return out
    schemas: dict[int, Any] = {}
    infos: dict[int, TopicInfo] = {}
    counts = {}
    for rec in iter_mcap_records(path, ReadReport(path)):
        kind = type(rec).__name__
        if kind == "Message":
            counts[rec.channel_id] = counts.get(rec.channel_id, 0) + 1
        elif kind == "Channel":
            schema = schemas.get(rec.schema_id)
            infos[rec.id] = TopicInfo(rec.topic, rec.message_encoding, getattr(schema, "name", ""), getattr(schema, "encoding", ""))
        elif kind == "Schema":
            schemas[rec.id] = rec
    return [replace(info, messages=counts.get(cid, 0)) for cid, info in infos.items()]


def _topics_line(topics: Iterable[TopicInfo]) -> str:
    items = sorted(topics, key=lambda t: t.topic)
    return ", ".join(t.describe() for t in items) or "none"
