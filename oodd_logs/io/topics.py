"""What a log (MCAP or ROS bag) holds, topic by topic, for writing a log spec (``oodd-logs topics FILE``).

For every channel: its topic, message and schema encodings, schema name, message count, time
range, median message rate (the rate a step grid on that topic would get), and the numeric field
paths found in a sample of its first messages, written as a spec takes them
(``/odom:pose.pose.position.x``). Works on any MCAP file, damaged ones included (every complete
chunk is read; the listing says what was salvaged).
"""

from __future__ import annotations

import os
from array import array
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from oodd_logs.errors import LogFormatError
from oodd_logs.io.fields import FieldInfo, numeric_fields
from oodd_logs.io.logformat import LOG_METADATA
from oodd_logs.io.logspec import median_rate
from oodd_logs.io.mcapread import Damage, SchemaRecord
from oodd_logs.io.sources import open_source

__all__ = ["TopicSummary", "TopicListing", "list_topics"]


@dataclass
class TopicSummary:
    """One channel of a log.

    Attributes:
        topic, message_encoding, schema_name, schema_encoding: as the channel declares them.
        messages: messages read.
        first_ns, last_ns: log time of the first and last message, ns (None without messages).
        rate_hz: median message rate, Hz (None with fewer than two distinct times).
        fields: numeric fields found in the sampled messages (union, in order of appearance).
        sampled: messages decoded to find the fields.
        note: why the fields are missing (an encoding oodd-logs cannot decode, bad messages).
    """

    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    messages: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    rate_hz: float | None = None
    fields: list[FieldInfo] = field(default_factory=list)
    sampled: int = 0
    note: str = ""

    def spec_fields(self) -> list[str]:
        """Each field as a spec names it: ``TOPIC:PATH``."""
        return [f"{self.topic}:{f.path}" for f in self.fields]

    def to_dict(self) -> dict[str, Any]:
        return {
            "topic": self.topic,
            "message_encoding": self.message_encoding,
            "schema_name": self.schema_name,
            "schema_encoding": self.schema_encoding,
            "messages": self.messages,
            "first_ns": self.first_ns,
            "last_ns": self.last_ns,
            "rate_hz": self.rate_hz,
            "sampled": self.sampled,
            "fields": [{"path": f.path, "kind": f.kind, "length": f.length, "spec": f"{self.topic}:{f.path}"} for f in self.fields],
            "note": self.note,
        }


@dataclass
class TopicListing:
    """All channels of one file, and what reading it found."""

    path: str
    topics: list[TopicSummary]
    episode_log: bool = False  #: the file is an oodd-logs episode log (has the ``oodd.log`` record)
    damaged: bool = False
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "file": self.path,
            "episode_log": self.episode_log,
            "damaged": self.damaged,
            "warnings": list(self.warnings),
            "topics": [t.to_dict() for t in self.topics],
        }


class _Channel:
    __slots__ = ("summary", "times", "decoder", "found")

    def __init__(self, summary: TopicSummary) -> None:
        self.summary = summary
        self.times = array("q")
        self.decoder: Any = None
        self.found: dict[str, FieldInfo] = {}


def list_topics(path: str | os.PathLike[str], sample: int = 10) -> TopicListing:
    """List the channels of an MCAP file or ROS bag with their numeric fields.

    Args:
        path: the file.
        sample: messages per channel decoded to find fields (the first ones; fields that only
            some messages carry are found if one of them is in the sample).

    Raises:
        LogFormatError: neither MCAP nor a ROS bag, or cut before its first complete chunk.
    """
    source = open_source(path)
    path = source.path
    report = Damage(path)
    schemas: dict[int, SchemaRecord] = {}
    channels: dict[int, _Channel] = {}
    episode_log = False
    for kind, rec in source.records(report):
        if kind == "message":
            ch = channels.get(rec[0])
            if ch is None:
                continue
            ch.times.append(rec[1])
            s = ch.summary
            if ch.decoder is not None and s.sampled < sample:
                s.sampled += 1
                try:
                    msg = ch.decoder(rec[2])
                except Exception as exc:  # noqa: BLE001 - decoders raise their own types on bad bytes
                    s.note = f"a message does not decode ({type(exc).__name__})"
                    continue
                for f in numeric_fields(msg):
                    ch.found.setdefault(f.path, f)
        elif kind == "channel":
            schema = schemas.get(rec.schema_id)
            s = TopicSummary(rec.topic, rec.message_encoding, getattr(schema, "name", ""), getattr(schema, "encoding", ""))
            ch = _Channel(s)
            try:
                ch.decoder = source.decoder(rec, schema)
            except LogFormatError as exc:
                s.note = str(exc).split(": ", 1)[-1]
            except Exception as exc:  # noqa: BLE001 - a missing optional decoder package
                s.note = str(exc)
            channels.setdefault(rec.id, ch)
        elif kind == "schema":
            schemas[rec.id] = rec
        elif kind == "metadata" and rec[0] == LOG_METADATA:
            episode_log = True
    if not channels and report.damaged:
        raise LogFormatError(f"{path}: cut before its first complete chunk; nothing to list")
    out = []
    for ch in channels.values():
        s = ch.summary
        t = np.frombuffer(ch.times, dtype=np.int64) if len(ch.times) else np.zeros(0, dtype=np.int64)
        s.messages = int(len(t))
        if len(t):
            s.first_ns, s.last_ns = int(t.min()), int(t.max())
        s.rate_hz = median_rate(t)
        s.fields = list(ch.found.values())
        out.append(s)
    out.sort(key=lambda s: s.topic)
    return TopicListing(path, out, episode_log=episode_log, damaged=report.damaged, warnings=list(report.warnings))
