"""Read episode logs: MCAP files in the format of :mod:`oodd_logs.logformat`.

The reader walks the file once, front to back, chunk by chunk, and hands out each episode as
soon as its final observation arrives, so memory is bounded by the open episodes, not the file.
It reads damaged files as far as they go and says what it salvaged:

* a file cut mid-chunk, or whose writer never called ``finish()``: every complete chunk is read,
  the report says how many steps were recovered and which episode was cut;
* a chunk whose data is corrupt (bad compression or CRC): that chunk is skipped and named;
* episodes with missing steps or non-finite observations are split into the valid runs around
  the bad steps, with a warning naming the episode and steps.

Errors the reader cannot get past (empty file, not MCAP, no episode topic) raise
:class:`~oodd_logs.errors.LogFormatError` with the file name in the message.
"""

from __future__ import annotations

import json
import mmap
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from oodd_logs.errors import LogFormatError
from oodd_logs.logformat import EPISODE_METADATA, EPISODE_TOPIC, LOG_METADATA, STEP_SCHEMA_NAME, LogHeader

__all__ = ["Episode", "ReadReport", "EpisodeLog", "LogData", "read_log", "iter_episodes"]

_MAGIC = b"\x89MCAP0\r\n"
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE = 0x03, 0x04, 0x05
_MSG_HEAD = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time


@dataclass
class Episode:
    """One episode (or one contiguous valid run of it), as arrays.

    ``n`` is the number of transitions. Observations include the final one, as in Minari.

    Attributes:
        episode_id: id within the file.
        observations: ``(n + 1, *obs_shape)``.
        actions: ``(n, *act_shape)``, or None when the log records no actions.
        rewards, terminations, truncations: ``(n,)``.
        perturbed: ``(n,)`` bool, ground truth: transition ``t -> t+1`` ran under perturbed dynamics.
        log_times_ns: ``(n + 1,)`` int64, log time of each observation, ns.
        first_step: step index of ``observations[0]`` within the recorded episode (non-zero for a
            run that follows missing or invalid steps).
        metadata: the episode's ``oodd.episode`` record (string values), if any.
        complete: the final observation was read (False for an episode cut by damage).
    """

    episode_id: int
    observations: np.ndarray
    actions: np.ndarray | None
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    perturbed: np.ndarray
    log_times_ns: np.ndarray
    first_step: int = 0
    metadata: dict[str, str] = field(default_factory=dict)
    complete: bool = True

    @property
    def num_steps(self) -> int:
        """Number of transitions ``n``."""
        return int(len(self.observations) - 1)

    @property
    def num_observations(self) -> int:
        return int(len(self.observations))

    @property
    def observation_perturbed(self) -> np.ndarray:
        """``(n + 1,)`` bool: observation ``t`` was produced by perturbed dynamics (``perturbed[t-1]``)."""
        out = np.zeros(self.num_observations, dtype=bool)
        out[1:] = self.perturbed
        return out

    @property
    def onset_step(self) -> int | None:
        """First transition index (within the recorded episode) under perturbed dynamics, or None."""
        idx = np.flatnonzero(self.perturbed)
        return int(idx[0]) + self.first_step if idx.size else None


@dataclass
class ReadReport:
    """What happened while reading one file."""

    path: str
    warnings: list[str] = field(default_factory=list)
    truncated: bool = False
    corrupt_chunks: int = 0
    messages_read: int = 0
    cut_episodes: list[int] = field(default_factory=list)
    topics: dict[str, int] = field(default_factory=dict)

    @property
    def damaged(self) -> bool:
        return self.truncated or self.corrupt_chunks > 0

    def warn(self, text: str) -> None:
        self.warnings.append(f"{self.path}: {text}")

    def summary(self) -> str:
        """One line on what was salvaged, or ``""`` for an undamaged file."""
        if not self.damaged:
            return ""
        parts = []
        if self.truncated:
            parts.append("truncated")
        if self.corrupt_chunks:
            parts.append(f"{self.corrupt_chunks} corrupt chunk(s) skipped")
        cut = f"; episode(s) {', '.join(map(str, self.cut_episodes))} cut" if self.cut_episodes else ""
        return f"{self.path}: damaged ({', '.join(parts)}); recovered {self.messages_read} steps{cut}"


class _Accumulator:
    """The steps of one open episode, as Python lists until the episode completes."""

    __slots__ = ("steps", "obs", "act", "rew", "term", "trunc", "pert", "times", "final")

    def __init__(self) -> None:
        self.steps: list[int] = []
        self.obs: list[Any] = []
        self.act: list[Any] = []
        self.rew: list[Any] = []
        self.term: list[bool] = []
        self.trunc: list[bool] = []
        self.pert: list[bool] = []
        self.times: list[int] = []
        self.final = False


def _records(data: bytes | memoryview, start: int = 0) -> Iterator[tuple[int, int, int]]:
    """(opcode, body_start, body_end) of each record in a byte string of records."""
    pos, end = start, len(data)
    while pos + 9 <= end:
        op = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        body = pos + 9
        if body + length > end:
            raise EOFError("record runs past the end of its container")
        yield op, body, body + length
        pos = body + length


def _parse_channel(data: bytes, body: int) -> tuple[int, int, str, str]:
    """(channel_id, schema_id, topic, message_encoding) of a Channel record body."""
    cid, sid = struct.unpack_from("<HH", data, body)
    p = body + 4
    (n,) = struct.unpack_from("<I", data, p)
    topic = bytes(data[p + 4 : p + 4 + n]).decode()
    p += 4 + n
    (n,) = struct.unpack_from("<I", data, p)
    enc = bytes(data[p + 4 : p + 4 + n]).decode()
    return cid, sid, topic, enc


def _parse_schema_name(data: bytes, body: int) -> tuple[int, str]:
    (sid,) = struct.unpack_from("<H", data, body)
    (n,) = struct.unpack_from("<I", data, body + 2)
    return sid, bytes(data[body + 6 : body + 6 + n]).decode()


def _parse_metadata(data: bytes, body: int) -> tuple[str, dict[str, str]]:
    (n,) = struct.unpack_from("<I", data, body)
    name = bytes(data[body + 4 : body + 4 + n]).decode()
    p = body + 4 + n
    (maplen,) = struct.unpack_from("<I", data, p)
    p += 4
    end = p + maplen
    out: dict[str, str] = {}
    while p < end:
        (n,) = struct.unpack_from("<I", data, p)
        k = bytes(data[p + 4 : p + 4 + n]).decode()
        p += 4 + n
        (n,) = struct.unpack_from("<I", data, p)
        out[k] = bytes(data[p + 4 : p + 4 + n]).decode()
        p += 4 + n
    return name, out


def _decompress_chunk(data: bytes, body: int, end: int) -> bytes:
    """The records inside a Chunk record; raises ValueError on a corrupt chunk."""
    _start, _end, usize, crc = struct.unpack_from("<QQQI", data, body)
    p = body + 28
    (n,) = struct.unpack_from("<I", data, p)
    compression = bytes(data[p + 4 : p + 4 + n]).decode()
    p += 4 + n
    (clen,) = struct.unpack_from("<Q", data, p)
    payload = data[p + 8 : p + 8 + clen]
    if compression == "zstd":
        import zstandard

        try:
            raw = zstandard.ZstdDecompressor().decompress(payload, max_output_size=usize)
        except zstandard.ZstdError as exc:
            raise ValueError(f"zstd: {exc}") from None
    elif compression == "lz4":
        import lz4.frame

        raw = lz4.frame.decompress(payload)
    elif compression == "":
        raw = bytes(payload)
    else:
        raise ValueError(f"unknown compression {compression!r}")
    if len(raw) != usize:
        raise ValueError(f"decompressed {len(raw)} bytes, header says {usize}")
    if crc and zlib.crc32(raw) != crc:
        raise ValueError("CRC mismatch")
    return raw


class EpisodeLog:
    """An episode log on disk, read lazily.

    ``header`` is read from the file's ``oodd.log`` metadata (a short read near the start);
    ``iter_episodes()`` streams the episodes; ``report`` fills in as the file is read.

    Args:
        path: the MCAP file.
        topic: the episode channel's topic (default :data:`~oodd_logs.logformat.EPISODE_TOPIC`;
            a channel whose schema is named ``oodd_logs.EpisodeStep`` is found on any topic).
    """

    def __init__(self, path: str | os.PathLike[str], topic: str | None = None) -> None:
        self.path = os.fspath(path)
        self.topic = topic
        self.report = ReadReport(self.path)
        self._header: LogHeader | None = None
        self._episode_md: dict[int, dict[str, str]] = {}
        if not os.path.exists(self.path):
            raise LogFormatError(f"{self.path}: no such file")
        if os.path.isdir(self.path):
            raise LogFormatError(f"{self.path}: is a directory, not an MCAP file")
        with open(self.path, "rb") as f:
            head = f.read(len(_MAGIC))
        if not head:
            raise LogFormatError(f"{self.path}: file is empty")
        if head != _MAGIC:
            raise LogFormatError(f"{self.path}: not an MCAP file (bad magic bytes)")

    # ------------------------------------------------------------------ raw walk
    def _walk(self, report: ReadReport) -> Iterator[tuple[str, Any]]:
        """Yield ("channel", ...), ("schema", ...), ("metadata", ...), ("message", ...) events."""
        with open(self.path, "rb") as f:
            # A read-only map: the OS pages the file in as the walk goes, and drops what it passed.
            data = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        size = len(data)
        pos = len(_MAGIC)
        # Header record: opcode 0x01; the generic record walk below skips it.
        saw_footer = False
        chunk_no = 0
        try:
            for op, body, end in _records(data, pos):
                pos = end
                if op == 0x06:  # Chunk
                    chunk_no += 1
                    try:
                        raw = _decompress_chunk(data, body, end)
                        inner = list(_records(raw))
                    except (ValueError, EOFError, struct.error) as exc:
                        report.corrupt_chunks += 1
                        report.warn(f"chunk {chunk_no} (byte {body - 9}) is corrupt ({exc}); skipped")
                        continue
                    for iop, ib, ie in inner:
                        yield from self._event(raw, iop, ib, ie)
                elif op == 0x02:  # Footer
                    saw_footer = True
                    break
                else:
                    yield from self._event(data, op, body, end)
        except (EOFError, struct.error):
            pass
        if not saw_footer:
            report.truncated = True
            report.warn(f"file ends at byte {size} without an MCAP footer (cut, or writer never finished); read up to byte {pos}")

    @staticmethod
    def _event(data: bytes, op: int, body: int, end: int) -> Iterator[tuple[str, Any]]:
        if op == _OP_MESSAGE:
            cid, seq, log_time, _pub = _MSG_HEAD.unpack_from(data, body)
            yield "message", (cid, log_time, data[body + 22 : end])
        elif op == _OP_CHANNEL:
            yield "channel", _parse_channel(data, body)
        elif op == _OP_SCHEMA:
            yield "schema", _parse_schema_name(data, body)
        elif op == 0x0C:  # Metadata
            yield "metadata", _parse_metadata(data, body)

    # ------------------------------------------------------------------ header
    @property
    def header(self) -> LogHeader:
        if self._header is None:
            self._header = self._read_header()
        return self._header

    def _read_header(self) -> LogHeader:
        # Our writer puts the record right after the MCAP header, so this walk stops at once;
        # a file without it is walked to the end to list its topics in the error.
        topics: set[str] = set()
        for kind, ev in self._walk(ReadReport(self.path)):
            if kind == "metadata" and ev[0] == LOG_METADATA:
                return LogHeader.from_metadata(ev[1], source=self.path)
            if kind == "channel":
                topics.add(ev[2])
        found = ", ".join(sorted(topics)) or "none"
        raise LogFormatError(
            f"{self.path}: not an oodd-logs episode log (no {LOG_METADATA!r} metadata record); topics in file: {found}"
        )

    # ------------------------------------------------------------------ episodes
    def iter_episodes(self) -> Iterator[Episode]:
        """Stream the episodes (valid runs) in the order they complete in the file."""
        header = self.header
        report = self.report = ReadReport(self.path)
        schemas: dict[int, str] = {}
        episode_channels: set[int] = set()
        channel_topics: dict[int, str] = {}
        open_eps: dict[int, _Accumulator] = {}
        has_actions = header.action_space is not None
        loads = json.loads
        for kind, ev in self._walk(report):
            if kind == "message":
                cid, log_time, payload = ev
                topic = channel_topics.get(cid)
                if topic is not None:
                    report.topics[topic] = report.topics.get(topic, 0) + 1
                if cid not in episode_channels:
                    continue
                try:
                    m = loads(payload)
                    eid = m["episode_id"]
                    acc = open_eps.get(eid)
                    if acc is None:
                        acc = open_eps[eid] = _Accumulator()
                    acc.steps.append(m["step"])
                    acc.obs.append(m["observation"])
                    act = m["action"]
                    acc.act.append(act)
                    acc.rew.append(m.get("reward"))
                    acc.term.append(m.get("terminated", False))
                    acc.trunc.append(m.get("truncated", False))
                    acc.pert.append(m["perturbed"])
                    acc.times.append(log_time)
                except (ValueError, KeyError, TypeError) as exc:
                    report.warn(f"message at log time {log_time} is not a valid episode step ({exc!r}); skipped")
                    continue
                report.messages_read += 1
                if has_actions and act is None:
                    acc.final = True
                    del open_eps[eid]
                    yield from self._finish(eid, acc, report)
            elif kind == "channel":
                cid, sid, topic, enc = ev
                channel_topics[cid] = topic
                report.topics.setdefault(topic, 0)
                wanted = topic == (self.topic or EPISODE_TOPIC) or schemas.get(sid) == STEP_SCHEMA_NAME
                if self.topic is not None:
                    wanted = topic == self.topic
                if wanted:
                    if enc != "json":
                        raise LogFormatError(f"{self.path}: episode topic {topic!r} has encoding {enc!r}, expected 'json'")
                    episode_channels.add(cid)
            elif kind == "schema":
                schemas[ev[0]] = ev[1]
            elif kind == "metadata" and ev[0] == EPISODE_METADATA:
                try:
                    self._episode_md[int(ev[1]["episode_id"])] = ev[1]
                except (KeyError, ValueError):
                    report.warn(f"an {EPISODE_METADATA!r} record has no valid episode_id; ignored")
        if not episode_channels and report.truncated:
            raise LogFormatError(f"{self.path}: cut before its first complete chunk; no episode data to salvage")
        if not episode_channels:
            found = ", ".join(f"{t} ({n} msgs)" for t, n in sorted(report.topics.items())) or "none"
            raise LogFormatError(f"{self.path}: no episode topic {self.topic or EPISODE_TOPIC!r}; topics in file: {found}")
        for eid, acc in list(open_eps.items()):
            del open_eps[eid]
            if has_actions:
                report.cut_episodes.append(eid)
                report.warn(f"episode {eid} was cut after {len(acc.steps)} steps (no final observation)")
            yield from self._finish(eid, acc, report)
        if report.damaged:
            report.warn(report.summary().split(": ", 1)[1])

    def _finish(self, eid: int, acc: _Accumulator, report: ReadReport) -> Iterator[Episode]:
        header = self.header
        steps = np.asarray(acc.steps, dtype=np.int64)
        order = np.argsort(steps, kind="stable")
        if np.any(order != np.arange(len(order))):
            report.warn(f"episode {eid}: steps out of order; sorted")
        steps = steps[order]
        dup = np.flatnonzero(np.diff(steps) == 0)
        keep = np.ones(len(steps), dtype=bool)
        if dup.size:
            keep[dup + 1] = False
            report.warn(f"episode {eid}: {dup.size} duplicated step(s); first copy kept")
        order, steps = order[keep], steps[keep]
        try:
            obs = header.observation_space.to_array([acc.obs[i] for i in order])
        except (ValueError, TypeError) as exc:
            report.warn(f"episode {eid}: observations do not match the observation space ({exc}); episode skipped")
            return
        n = len(steps)
        valid = np.ones(n, dtype=bool)
        if not header.observation_space.is_discrete:
            finite = np.isfinite(obs.reshape(n, -1)).all(axis=1)
            if not finite.all():
                bad = steps[~finite]
                report.warn(f"episode {eid}: non-finite observation at step(s) {_ranges(bad)}; split around them")
                valid &= finite
        acts = None
        if header.action_space is not None:
            # JSON values are flat; the final observation's missing action becomes zeros
            filler = np.zeros(header.action_space.flat_size, dtype=header.action_space.dtype).tolist()
            if header.action_space.kind == "discrete":
                filler = header.action_space.start
            try:
                acts = header.action_space.to_array([acc.act[i] if acc.act[i] is not None else filler for i in order])
            except (ValueError, TypeError) as exc:
                report.warn(f"episode {eid}: actions do not match the action space ({exc}); episode skipped")
                return
        rew = np.array([np.nan if acc.rew[i] is None else acc.rew[i] for i in order], dtype=np.float64)
        term = np.asarray([acc.term[i] for i in order], dtype=bool)
        trunc = np.asarray([acc.trunc[i] for i in order], dtype=bool)
        pert = np.asarray([acc.pert[i] for i in order], dtype=bool)
        times = np.asarray([acc.times[i] for i in order], dtype=np.int64)
        gaps = np.flatnonzero(np.diff(steps) > 1)
        for g in gaps:
            report.warn(f"episode {eid}: steps {steps[g] + 1}-{steps[g + 1] - 1} missing; split there")
        if steps.size and steps[0] != 0:
            report.warn(f"episode {eid}: steps 0-{steps[0] - 1} missing")
        # A run ends at a gap, at an invalid observation, or at the end. Inside a run every step
        # but the last must carry an action; the final observation's row is dropped from actions.
        brk = np.zeros(n, dtype=bool)
        brk[gaps] = True
        md = self._episode_md.get(eid, {})
        start = 0
        while start < n:
            while start < n and not valid[start]:
                start += 1
            if start >= n:
                break
            stop = start
            while stop + 1 < n and valid[stop + 1] and not brk[stop]:
                stop += 1
            sl = slice(start, stop + 1)
            tr = slice(start, stop)  # transitions out of observations start..stop-1
            yield Episode(
                episode_id=int(eid),
                observations=obs[sl],
                actions=None if acts is None else acts[tr],
                rewards=rew[tr],
                terminations=term[tr],
                truncations=trunc[tr],
                perturbed=pert[tr],
                log_times_ns=times[sl],
                first_step=int(steps[start]),
                metadata=md,
                complete=bool(acc.final and stop == n - 1) if header.action_space is not None else True,
            )
            start = stop + 1


def _ranges(steps: np.ndarray) -> str:
    """'3, 7-9' for steps [3, 7, 8, 9] (at most 5 ranges shown)."""
    out: list[str] = []
    if steps.size == 0:
        return ""
    a = b = int(steps[0])
    for s in map(int, steps[1:]):
        if s == b + 1:
            b = s
            continue
        out.append(f"{a}" if a == b else f"{a}-{b}")
        a = b = s
    out.append(f"{a}" if a == b else f"{a}-{b}")
    return ", ".join(out[:5]) + (f" (+{len(out) - 5} more)" if len(out) > 5 else "")


@dataclass
class LogData:
    """A whole log in memory: header, episodes, and the read report."""

    path: str
    header: LogHeader
    episodes: list[Episode]
    report: ReadReport

    @property
    def num_steps(self) -> int:
        return sum(e.num_steps for e in self.episodes)


def read_log(path: str | os.PathLike[str], topic: str | None = None) -> LogData:
    """Read a whole episode log into memory (see :class:`EpisodeLog` to stream instead)."""
    log = EpisodeLog(path, topic)
    episodes = list(log.iter_episodes())
    return LogData(log.path, log.header, episodes, log.report)


def iter_episodes(path: str | os.PathLike[str], topic: str | None = None) -> Iterator[Episode]:
    """Stream the episodes of one log."""
    return EpisodeLog(path, topic).iter_episodes()
