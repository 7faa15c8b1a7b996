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
    bad_records: int = 0
    bad_steps: int = 0
    messages_read: int = 0
    cut_episodes: list[int] = field(default_factory=list)
    topics: dict[str, int] = field(default_factory=dict)

    @property
    def damaged(self) -> bool:
        return self.truncated or self.corrupt_chunks > 0 or self.bad_records > 0 or self.bad_steps > 0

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
        if self.bad_records:
            parts.append(f"{self.bad_records} damaged record(s) skipped")
        if self.bad_steps:
            parts.append(f"{self.bad_steps} invalid step message(s) skipped")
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


class _BadRecord(ValueError):
    """A record whose fields do not parse (cut strings, invalid UTF-8, out-of-range values)."""


def _string(data: bytes, p: int, end: int) -> tuple[str, int]:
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


def _parse_channel(data: bytes, body: int, end: int) -> tuple[int, int, str, str]:
    """(channel_id, schema_id, topic, message_encoding) of a Channel record body."""
    if body + 4 > end:
        raise _BadRecord("channel record too short")
    cid, sid = struct.unpack_from("<HH", data, body)
    topic, p = _string(data, body + 4, end)
    enc, _ = _string(data, p, end)
    return cid, sid, topic, enc


def _parse_schema_name(data: bytes, body: int, end: int) -> tuple[int, str]:
    if body + 2 > end:
        raise _BadRecord("schema record too short")
    (sid,) = struct.unpack_from("<H", data, body)
    name, _ = _string(data, body + 2, end)
    return sid, name


def _parse_metadata(data: bytes, body: int, end: int) -> tuple[str, dict[str, str]]:
    name, p = _string(data, body, end)
    if p + 4 > end:
        raise _BadRecord("metadata record too short")
    (maplen,) = struct.unpack_from("<I", data, p)
    p += 4
    stop = p + maplen
    if stop > end:
        raise _BadRecord("metadata map runs past the end of the record")
    out: dict[str, str] = {}
    while p < stop:
        k, p = _string(data, p, stop)
        out[k], p = _string(data, p, stop)
    return name, out


_MAX_TIME = (1 << 63) - 1  # log times are kept as int64 ns


def _parse_message(data: bytes, body: int, end: int) -> tuple[int, int, Any]:
    """(channel_id, log_time, payload) of a Message record body."""
    if body + _MSG_HEAD.size > end:
        raise _BadRecord("message record too short")
    cid, _seq, log_time, _pub = _MSG_HEAD.unpack_from(data, body)
    if log_time > _MAX_TIME:
        raise _BadRecord(f"message log time {log_time} is out of range")
    return cid, log_time, data[body + 22 : end]


#: Largest chunk the reader decompresses (its declared size); far above any writer's chunk size.
_MAX_CHUNK_BYTES = 1 << 34


def _decompress_chunk(data: bytes, body: int, end: int) -> bytes:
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
            head = f.read(len(_MAGIC))
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot read it ({exc.strerror})") from None
    if not head:
        raise LogFormatError(f"{path}: file is empty")
    if head != _MAGIC:
        raise LogFormatError(f"{path}: not an MCAP file (bad magic bytes)")


_INT64 = 1 << 63
_NUMBER_TYPES = {float, int}


def _json_number(v: Any) -> bool:
    """A JSON number a float array can hold: float, or int within int64 (bools are not numbers here)."""
    t = type(v)
    return t is float or (t is int and -_INT64 <= v < _INT64)


def _json_value(v: Any, what: str) -> Any:
    """A step's observation or action: null, a number, or a flat list of numbers."""
    if v is None or _json_number(v):
        return v
    if type(v) is list:
        types = set(map(type, v))  # C-speed scan; most arrays are all float
        if types <= _NUMBER_TYPES and (int not in types or all(-_INT64 <= x < _INT64 for x in v if type(x) is int)):
            return v
    raise ValueError(f"{what} is not a number or a flat array of numbers")


def _ok_value(v: Any) -> bool:
    """``v`` is what :func:`_json_value` accepts (the fast check; the slow one says why not)."""
    t = type(v)
    if t is list:
        types = set(map(type, v))  # C-speed scan; most arrays are all float
        return types <= _NUMBER_TYPES and (int not in types or all(-_INT64 <= x < _INT64 for x in v if type(x) is int))
    return v is None or t is float or (t is int and -_INT64 <= v < _INT64)


def _parse_step(payload: Any) -> tuple[int, int, Any, Any, Any, bool, bool, bool]:
    """(episode_id, step, observation, action, reward, terminated, truncated, perturbed) of one
    step message; raises ValueError for anything the step schema does not allow."""
    try:
        m = json.loads(payload)
    except RecursionError:
        raise ValueError("JSON nested too deeply") from None
    if type(m) is not dict:
        raise ValueError(f"payload is a JSON {type(m).__name__}, not an object")
    try:
        eid, step, obs, act, pert = m["episode_id"], m["step"], m["observation"], m["action"], m["perturbed"]
    except KeyError as exc:
        raise ValueError(f"no {exc.args[0]!r}") from None
    get = m.get
    rew, term, trunc = get("reward"), get("terminated", False), get("truncated", False)
    if (
        type(eid) is int and type(step) is int and 0 <= eid < _INT64 and 0 <= step < _INT64
        and type(term) is bool and type(trunc) is bool and type(pert) is bool
        and (rew is None or _json_number(rew)) and _ok_value(obs) and _ok_value(act)
    ):
        return eid, step, obs, act, rew, term, trunc, pert
    # the slow path only says what is wrong
    if type(eid) is not int or not 0 <= eid < _INT64:
        raise ValueError(f"episode_id {_short(eid)} is not a non-negative integer")
    if type(step) is not int or not 0 <= step < _INT64:
        raise ValueError(f"step {_short(step)} is not a non-negative integer")
    if rew is not None and not _json_number(rew):
        raise ValueError(f"reward {_short(rew)} is not a number")
    for key, v in (("terminated", term), ("truncated", trunc), ("perturbed", pert)):
        if type(v) is not bool:
            raise ValueError(f"{key} {_short(v)} is not true or false")
    _json_value(obs, "observation")
    _json_value(act, "action")
    raise ValueError("not a valid step")  # unreachable: one check above failed


def _short(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 30 else text[:27] + "..."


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
        check_mcap_file(self.path)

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
                        ev = self._event(raw, iop, ib, ie, report)
                        if ev is not None:
                            yield ev
                elif op == 0x02:  # Footer
                    saw_footer = True
                    break
                else:
                    ev = self._event(data, op, body, end, report)
                    if ev is not None:
                        yield ev
        except (EOFError, struct.error):
            pass
        if not saw_footer:
            report.truncated = True
            report.warn(f"file ends at byte {size} without an MCAP footer (cut, or writer never finished); read up to byte {pos}")

    @staticmethod
    def _event(data: bytes, op: int, body: int, end: int, report: ReadReport) -> tuple[str, Any] | None:
        """One record as an event; a damaged record is counted in ``report``, named, and skipped (None)."""
        try:
            if op == _OP_MESSAGE:
                return "message", _parse_message(data, body, end)
            if op == _OP_CHANNEL:
                return "channel", _parse_channel(data, body, end)
            if op == _OP_SCHEMA:
                return "schema", _parse_schema_name(data, body, end)
            if op == 0x0C:  # Metadata
                return "metadata", _parse_metadata(data, body, end)
        except (_BadRecord, struct.error) as exc:
            report.bad_records += 1
            if report.bad_records <= 5:
                report.warn(f"a damaged record (opcode 0x{op:02x}) was skipped: {exc}")
        return None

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
        for kind, ev in self._walk(report):
            if kind == "message":
                cid, log_time, payload = ev
                topic = channel_topics.get(cid)
                if topic is not None:
                    report.topics[topic] = report.topics.get(topic, 0) + 1
                if cid not in episode_channels:
                    continue
                try:
                    eid, step, obs, act, rew, term, trunc, pert = _parse_step(payload)
                except ValueError as exc:
                    report.bad_steps += 1
                    if report.bad_steps <= 5:
                        report.warn(f"message at log time {log_time} is not a valid episode step ({exc}); skipped")
                    continue
                acc = open_eps.get(eid)
                if acc is None:
                    acc = open_eps[eid] = _Accumulator()
                acc.steps.append(step)
                acc.obs.append(obs)
                acc.act.append(act)
                acc.rew.append(rew)
                acc.term.append(term)
                acc.trunc.append(trunc)
                acc.pert.append(pert)
                acc.times.append(log_time)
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
