"""Any MCAP log, not only ours: chosen topics and fields, aligned onto a fixed-rate step grid.

A log another tool recorded (a robot's ``/odom`` and ``/cmd_vel``, a vehicle's state estimate) has
no episodes, no steps and no spaces. A :class:`LogSpec` says where they are:

* **state fields** (and optional **action fields**): ``TOPIC:PATH`` references such as
  ``/odom:pose.pose.position.x``, ``/imu:linear_acceleration[0]``, or ``/imu:data`` for a whole
  numeric array, which expands to one feature per element;
* **episodes**: the whole log, split at time gaps longer than ``episode_gap`` (in the state
  topics' messages), and/or at every message on a marker ``episode_topic``;
* **the step rate**: messages on different topics are sampled onto one grid of ``rate`` Hz,
  anchored at the first state topic's first message of each episode (by default the grid runs at
  that topic's median rate). Each step takes, for every field, the value of the **latest message
  at or before** the step's time, never a later one; the steps before every field has a value
  are dropped, and the grid ends at the last message of the state topic that stops first.

:class:`ForeignLog` reads a file through such a spec and offers the interface of
:class:`~oodd_logs.io.reader.EpisodeLog` (``path``, ``header``, ``iter_episodes()``, ``report``), so
train, fit, scan and info take foreign logs unchanged; :func:`open_log` picks one or the other.
Messages are decoded by their channel's encoding: ``json`` (with or without a schema),
``protobuf`` (mcap-protobuf-support) and ``cdr`` with a ``ros2msg`` schema (mcap-ros2-support).

Memory: decoded messages are dropped at once; only the chosen fields' values are kept, as compact
arrays (8 bytes per value and per message time), until the episodes are cut from them. A damaged
file is read as far as it goes: every complete chunk of a cut file, corrupt chunks skipped, with
warnings in ``report``. Each topic's messages are put in log-time order and a repeated log time is
dropped (the first copy kept); a state topic silent inside an episode for longer than
:data:`SILENCE_INTERVALS` of its median message intervals lost messages there, and the grid steps
in the silence are lost steps that split the episode. The counts are in ``report``
(:class:`~oodd_logs.io.reader.ReadReport`), the same fields as for oodd-logs' own logs.
"""

from __future__ import annotations

import json
import math
import os
import re
from array import array
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from oodd_logs.errors import ConfigError, LogFormatError, OoddError
from oodd_logs.io.logformat import LogHeader
from oodd_logs.io.reader import Episode, EpisodeLog, LogData, ReadReport, _ranges, check_mcap_file
from oodd_logs.io.spaces import MAX_FEATURES, SpaceSpec

__all__ = [
    "JSON",
    "PROTOBUF",
    "CDR",
    "SUPPORTED_ENCODINGS",
    "SILENCE_INTERVALS",
    "FieldRef",
    "FieldInfo",
    "LogSpec",
    "ForeignLog",
    "TopicInfo",
    "open_log",
    "read_any",
    "resolve_spec",
    "resolve_rate",
    "spec_from_options",
    "parse_duration",
    "numeric_fields",
    "align_latest",
    "split_episodes",
    "step_grid",
    "iter_mcap_records",
    "file_topics",
    "check_mcap_file",
    "median_rate",
    "make_decoder",
]

#: Message encodings oodd-logs decodes (the MCAP registry's names).
JSON = "json"
PROTOBUF = "protobuf"
CDR = "cdr"
SUPPORTED_ENCODINGS = (JSON, PROTOBUF, CDR)
_ROS2_SCHEMA = "ros2msg"
#: A state topic silent for longer than this many of its median message intervals (inside an
#: episode) has lost messages: the grid steps in the silence are lost steps, and the episode is split.
SILENCE_INTERVALS = 2.5
#: How many numeric fields an error message lists before it says "and N more".
_MAX_LISTED = 40


# ---------------------------------------------------------------------------------------- units
_DURATION = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*([a-zµ]*)\s*$")
_DURATION_UNITS = {
    "": 1.0, "s": 1.0, "sec": 1.0, "secs": 1.0, "second": 1.0, "seconds": 1.0,
    "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "ns": 1e-9,
    "min": 60.0, "mins": 60.0, "minute": 60.0, "minutes": 60.0, "h": 3600.0, "hour": 3600.0,
}


def parse_duration(text: str | float | int) -> float:
    """A duration in seconds from ``"2s"``, ``"500ms"``, ``"1.5min"``, ``"250us"`` or a bare number (s).

    Raises:
        ConfigError: not a positive duration.
    """
    if isinstance(text, bool):
        raise ConfigError(f"not a duration: {text!r}")
    if isinstance(text, (int, float)):
        value = float(text)
    else:
        m = _DURATION.match(str(text).lower())
        if m is None or m.group(2) not in _DURATION_UNITS:
            raise ConfigError(f"not a duration: {text!r} (write e.g. 2s, 500ms, 1.5min)")
        value = float(m.group(1)) * _DURATION_UNITS[m.group(2)]
    if not math.isfinite(value) or value <= 0:
        raise ConfigError(f"a duration must be positive, got {text!r}")
    return value


def _parse_rate(value: Any, where: str) -> float:
    """Hz from a number or a string like ``"50"`` / ``"50Hz"``."""
    if isinstance(value, bool):
        raise ConfigError(f"{where}: rate must be a number of Hz, got {value!r}")
    text = str(value).strip().lower()
    if text.endswith("hz"):
        text = text[:-2].strip()
    try:
        hz = float(text)
    except ValueError:
        raise ConfigError(f"{where}: rate must be a number of Hz, got {value!r}") from None
    if not math.isfinite(hz) or hz <= 0:
        raise ConfigError(f"{where}: rate must be positive, got {value!r}")
    if hz > MAX_RATE_HZ:
        raise ConfigError(f"{where}: rate {hz:g} Hz is above {MAX_RATE_HZ:g} Hz, finer than the logs' nanosecond clock")
    return hz


#: The fastest step rate (1 GHz: one step per nanosecond of log time).
MAX_RATE_HZ = 1e9
#: The longest episode gap, s (about 30 years; leave the gap out to not split at gaps).
MAX_GAP_S = 1e9
#: A step grid may hold at most this many steps per message of the state topics (or
#: :data:`MIN_GRID_STEPS`, whichever is more): a rate far above the topics' own cuts a small
#: log into more steps than memory holds.
GRID_STEPS_PER_MESSAGE = 100
MIN_GRID_STEPS = 100_000


# ---------------------------------------------------------------------------------------- fields
_TOKEN = re.compile(r"\[(-?\d+)\]|\.?([^.\[\]]+)")


@dataclass(frozen=True)
class FieldRef:
    """One ``TOPIC:PATH`` reference into a log's messages.

    ``PATH`` is a dotted path of field names with optional ``[i]`` element indices
    (``pose.pose.position.x``, ``transforms[0].transform.translation.z``, ``data[2]``); it may end
    at a numeric array (``data``), which expands to one value per element, and it may be empty
    (``/speed:``) for a message that is itself a number or an array of numbers (JSON).

    Attributes:
        topic: the channel's topic.
        path: the field path inside each message.
        tokens: the path split into names (str) and indices (int).
    """

    topic: str
    path: str
    tokens: tuple[str | int, ...] = field(compare=False, repr=False, default=())

    @classmethod
    def parse(cls, text: str, where: str = "field") -> FieldRef:
        """``"/odom:pose.pose.position.x"`` -> FieldRef; the topic is everything before the last ``:``."""
        text = str(text).strip()
        if ":" not in text:
            raise ConfigError(
                f"{where} {text!r} must be TOPIC:FIELD, e.g. /odom:pose.pose.position.x "
                "(list a log's fields with `oodd-logs topics FILE`)"
            )
        topic, path = text.rsplit(":", 1)
        topic, path = topic.strip(), path.strip()
        if not topic:
            raise ConfigError(f"{where} {text!r} has no topic before the ':'")
        return cls(topic, path, _parse_path(path, f"{where} {text!r}"))

    def __str__(self) -> str:
        return f"{self.topic}:{self.path}"

    def element_name(self, i: int) -> str:
        """Name of element ``i`` of an array-valued field: ``/imu:data[2]``."""
        return f"{self.topic}:{self.path}[{i}]"


def _parse_path(path: str, where: str) -> tuple[str | int, ...]:
    tokens: list[str | int] = []
    pos = 0
    while pos < len(path):
        m = _TOKEN.match(path, pos)
        if m is None or m.end() == pos:
            raise ConfigError(f"{where}: cannot parse the field path at {path[pos:]!r}")
        if m.group(1) is not None:
            tokens.append(int(m.group(1)))
        else:
            name = m.group(2).strip()
            if not name:
                raise ConfigError(f"{where}: empty field name in {path!r}")
            tokens.append(name)
        pos = m.end()
    return tuple(tokens)


def _join(prefix: str, name: str | int) -> str:
    if isinstance(name, int):
        return f"{prefix}[{name}]"
    return f"{prefix}.{name}" if prefix else str(name)


# ---------------------------------------------------------------------------------------- the spec
_SPEC_KEYS = ("state", "action", "rate", "episode_gap", "episode_topic", "ground_truth", "dtype", "env_id")


@dataclass(frozen=True)
class LogSpec:
    """Where the state and actions are in a foreign log, how it splits into episodes, and the step rate.

    The dict / TOML form uses the keys ``state``, ``action``, ``rate``, ``episode_gap``,
    ``episode_topic``, ``ground_truth``, ``dtype``, ``env_id`` (see ``docs/foreign-logs.md``).

    Attributes:
        state: ``TOPIC:PATH`` of each state field, in feature order; at least one. The first
            field's topic defines the step grid (its median rate, unless ``rate_hz`` is set).
        action: ``TOPIC:PATH`` of each action field; empty for a log read without actions.
        rate_hz: step rate, Hz; None = the first state topic's median message rate.
        episode_gap_s: split episodes where the state topics fall silent for longer than this, s;
            None = no split at gaps.
        episode_topic: split episodes at every message on this topic (its content is not read);
            None = no marker topic.
        ground_truth: ``TOPIC:PATH`` of a boolean (or 0/1) field that is true while the dynamics
            are perturbed; None = no ground truth (``perturbed`` all False).
        dtype: observation and action dtype, ``float64`` or ``float32``.
        env_id: the name the logs get as an "environment"; None = derived from the state topics.
    """

    state: tuple[str, ...]
    action: tuple[str, ...] = ()
    rate_hz: float | None = None
    episode_gap_s: float | None = None
    episode_topic: str | None = None
    ground_truth: str | None = None
    dtype: str = "float64"
    env_id: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "state", tuple(str(s) for s in _as_list(self.state)))
        object.__setattr__(self, "action", tuple(str(s) for s in _as_list(self.action)))
        if not self.state:
            raise ConfigError(
                "a log spec needs at least one state field (--state TOPIC:FIELD, or `state = [...]` in the spec file)"
            )
        for s in self.state:
            FieldRef.parse(s, "state field")
        for a in self.action:
            FieldRef.parse(a, "action field")
        if self.ground_truth is not None:
            FieldRef.parse(self.ground_truth, "ground-truth field")
        if self.rate_hz is not None:
            object.__setattr__(self, "rate_hz", _parse_rate(self.rate_hz, "log spec"))
        if self.episode_gap_s is not None:
            object.__setattr__(self, "episode_gap_s", parse_duration(self.episode_gap_s))
            if self.episode_gap_s > MAX_GAP_S:
                raise ConfigError(
                    f"episode gap {self.episode_gap_s:g} s is longer than {MAX_GAP_S:g} s; leave --episode-gap out "
                    "to not split at gaps"
                )
        if self.dtype not in ("float64", "float32"):
            raise ConfigError(f"log spec dtype must be float64 or float32, got {self.dtype!r}")
        names = list(self.state) + list(self.action) + ([self.ground_truth] if self.ground_truth else [])
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ConfigError(f"log spec names field(s) more than once: {', '.join(dup)}")

    # ----------------------------------------------------------------- parsed views
    @property
    def state_fields(self) -> tuple[FieldRef, ...]:
        return tuple(FieldRef.parse(s) for s in self.state)

    @property
    def action_fields(self) -> tuple[FieldRef, ...]:
        return tuple(FieldRef.parse(a) for a in self.action)

    @property
    def ground_truth_field(self) -> FieldRef | None:
        return FieldRef.parse(self.ground_truth) if self.ground_truth else None

    @property
    def grid_topic(self) -> str:
        """The topic whose messages anchor (and by default pace) the step grid: the first state field's."""
        return self.state_fields[0].topic

    @property
    def state_topics(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(f.topic for f in self.state_fields))

    @property
    def topics(self) -> tuple[str, ...]:
        """Every topic whose messages are decoded (state, action, ground truth), in first-use order."""
        refs = list(self.state_fields) + list(self.action_fields)
        if self.ground_truth_field is not None:
            refs.append(self.ground_truth_field)
        return tuple(dict.fromkeys(r.topic for r in refs))

    @property
    def default_env_id(self) -> str:
        return self.env_id or "mcap:" + ",".join(self.state_topics)

    def with_rate(self, rate_hz: float) -> LogSpec:
        return replace(self, rate_hz=float(rate_hz))

    # ----------------------------------------------------------------- dict / TOML
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON / TOML types only (the artifact stores this)."""
        return {
            "state": list(self.state),
            "action": list(self.action),
            "rate": self.rate_hz,
            "episode_gap": self.episode_gap_s,
            "episode_topic": self.episode_topic,
            "ground_truth": self.ground_truth,
            "dtype": self.dtype,
            "env_id": self.env_id,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "log spec") -> LogSpec:
        """Read the dict form; unknown keys are an error naming ``source`` (e.g. the TOML file)."""
        if not isinstance(d, Mapping):
            raise ConfigError(f"{source}: a log spec must be a table of keys, got {type(d).__name__}")
        unknown = sorted(set(d) - set(_SPEC_KEYS))
        if unknown:
            raise ConfigError(f"{source}: unknown log spec key(s) {', '.join(unknown)}; known: {', '.join(_SPEC_KEYS)}")
        try:
            return cls(
                state=tuple(_as_list(d.get("state", ()))),
                action=tuple(_as_list(d.get("action", ()))),
                rate_hz=d.get("rate"),
                episode_gap_s=d.get("episode_gap"),
                episode_topic=_opt_str(d.get("episode_topic")),
                ground_truth=_opt_str(d.get("ground_truth")),
                dtype=str(d.get("dtype") or "float64"),
                env_id=_opt_str(d.get("env_id")),
            )
        except ConfigError as exc:
            text = str(exc)
            raise ConfigError(text if text.startswith(source) else f"{source}: {text}") from None

    @classmethod
    def from_toml(cls, path: str | os.PathLike[str]) -> LogSpec:
        """Read a spec file (TOML; the keys of :meth:`to_dict`, at top level or under ``[spec]``)."""
        return cls.from_dict(_load_toml(path), source=os.fspath(path))

    def describe(self) -> str:
        """One line: fields, rate, episode rule."""
        parts = [f"state {', '.join(self.state)}"]
        if self.action:
            parts.append(f"action {', '.join(self.action)}")
        parts.append(f"rate {self.rate_hz:g} Hz" if self.rate_hz else f"rate of {self.grid_topic}")
        if self.episode_gap_s:
            parts.append(f"episodes split at gaps > {self.episode_gap_s:g} s")
        if self.episode_topic:
            parts.append(f"episodes split at {self.episode_topic}")
        return "; ".join(parts)


def _as_list(value: Any) -> list[Any]:
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    return list(value)


def _opt_str(value: Any) -> str | None:
    return None if value is None or value == "" else str(value)


def _load_toml(path: str | os.PathLike[str]) -> dict[str, Any]:
    path = os.fspath(path)
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        try:
            import tomli as tomllib  # type: ignore[no-redef]
        except ModuleNotFoundError:
            raise ConfigError(f"{path}: reading TOML spec files needs Python 3.11 or the tomli package") from None
    if not os.path.isfile(path):
        raise ConfigError(f"{path}: " + ("is a directory, not a spec file" if os.path.isdir(path) else
                                         "no such spec file" if not os.path.exists(path) else
                                         "is not a regular file, not a spec file"))
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not a valid TOML spec file ({exc})") from None
    if set(doc) == {"spec"} and isinstance(doc["spec"], dict):
        doc = doc["spec"]
    return doc


def spec_from_options(
    *,
    spec_file: str | os.PathLike[str] | None = None,
    state: Sequence[str] = (),
    action: Sequence[str] = (),
    rate: float | None = None,
    episode_gap: str | float | None = None,
    episode_topic: str | None = None,
    ground_truth: str | None = None,
) -> dict[str, Any] | None:
    """The spec fields a command line gives: the spec file's keys, overridden by each option given.

    Returns a *partial* spec dict (only what was given; :func:`resolve_spec` fills the rest from
    a model's stored spec), or None when nothing was given. Every value is checked here, so a bad
    option fails before any file is read.
    """
    out: dict[str, Any] = {}
    if spec_file is not None:
        doc = _load_toml(spec_file)
        LogSpec.from_dict(doc, source=os.fspath(spec_file))  # check it whole, with the file's name
        out.update({k: v for k, v in doc.items() if v is not None})
    if state:
        out["state"] = [str(s) for s in state]
    if action:
        out["action"] = [str(a) for a in action]
    if rate is not None:
        out["rate"] = _parse_rate(rate, "--rate")
    if episode_gap is not None:
        out["episode_gap"] = parse_duration(episode_gap)
    if episode_topic:
        out["episode_topic"] = str(episode_topic)
    if ground_truth:
        out["ground_truth"] = str(ground_truth)
    for s in out.get("state", []):
        FieldRef.parse(s, "--state")
    for a in out.get("action", []):
        FieldRef.parse(a, "--action")
    if out.get("ground_truth"):
        FieldRef.parse(out["ground_truth"], "--ground-truth")
    return out or None


def resolve_spec(given: LogSpec | Mapping[str, Any] | None, stored: Mapping[str, Any] | None = None) -> LogSpec | None:
    """The spec a run uses: ``stored`` (a model's, from training) with the fields ``given`` overridden.

    ``given`` may be partial (e.g. only a rate). None and None -> None: the log is read in oodd-logs'
    own format.
    """
    if isinstance(given, LogSpec):
        given = given.to_dict()
    if not given and not stored:
        return None
    merged: dict[str, Any] = dict(stored or {})
    merged.update({k: v for k, v in (given or {}).items() if v is not None})
    if not merged.get("state"):
        raise ConfigError(
            "the log spec names no state fields: give --state TOPIC:FIELD (or --spec FILE); "
            "list a log's fields with `oodd-logs topics FILE`"
        )
    return LogSpec.from_dict(merged, source="log spec")


def resolve_rate(spec: LogSpec | None, path: str | os.PathLike[str]) -> LogSpec | None:
    """``spec`` with its rate fixed from ``path`` (the first state topic's median rate) if unset.

    Training fixes the rate on its first log so every log of a run, and every later scan with the
    stored spec, uses the same step grid. Reads message times only; decodes nothing.
    """
    if spec is None or spec.rate_hz is not None:
        return spec
    path = os.fspath(path)
    check_mcap_file(path)
    topic = spec.grid_topic
    report = ReadReport(path)
    channels: dict[int, str] = {}
    times = array("q")
    for rec in iter_mcap_records(path, report):
        kind = type(rec).__name__
        if kind == "Message":
            if channels.get(rec.channel_id) == topic:
                times.append(rec.log_time)
        elif kind == "Channel":
            channels[rec.id] = rec.topic
    if topic not in channels.values():
        raise LogFormatError(f"{path}: topic {topic!r} (first state field) is not in the file")
    return spec.with_rate(_median_rate(np.frombuffer(times, dtype=np.int64), topic, path))


def median_rate(times_ns: np.ndarray) -> float | None:
    """Messages per second from the median spacing of distinct message times, ns (robust to gaps
    and to a few late messages); None with fewer than two distinct times."""
    t = np.unique(np.asarray(times_ns, dtype=np.int64))
    if len(t) < 2:
        return None
    return 1e9 / float(np.median(np.diff(t)))


def _median_rate(times_ns: np.ndarray, topic: str, path: str) -> float:
    rate = median_rate(times_ns)
    if rate is None:
        raise ConfigError(
            f"{path}: cannot infer the step rate from {topic!r} ({len(times_ns)} message(s)); give --rate HZ"
        )
    return rate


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


def make_decoder(message_encoding: str, schema: Any, topic: str, path: str) -> Callable[[bytes], Any]:
    """The function that turns one message's bytes into a Python value, for a channel's encoding.

    JSON gives dicts and lists; protobuf gives message objects; ROS 2 CDR gives objects whose
    attributes are the msgdef's fields. Raises :class:`LogFormatError` for an encoding (or schema
    encoding) oodd-logs cannot decode, or a schema that does not parse.
    """
    schema_enc = getattr(schema, "encoding", "") if schema is not None else ""
    schema_name = getattr(schema, "name", "") if schema is not None else ""
    if message_encoding == JSON:
        return json.loads
    if message_encoding == PROTOBUF:
        if schema is None or schema_enc != PROTOBUF:
            raise LogFormatError(f"{path}: topic {topic!r} is protobuf but its schema encoding is {schema_enc!r}, not 'protobuf'")
        try:
            from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
        except ImportError:
            raise OoddError(f"{path}: reading protobuf topics needs the mcap-protobuf-support package") from None
        try:
            decoder = ProtobufDecoders().decoder_for(PROTOBUF, schema)
        except Exception as exc:  # noqa: BLE001 - descriptor parsing raises protobuf's and mcap's errors
            raise LogFormatError(f"{path}: topic {topic!r}: protobuf schema {schema_name!r} does not load ({exc})") from None
        assert decoder is not None
        return decoder
    if message_encoding == CDR:
        if schema is None or schema_enc != _ROS2_SCHEMA:
            raise LogFormatError(
                f"{path}: topic {topic!r} is ROS 2 CDR with schema encoding {schema_enc!r}; oodd-logs reads "
                f"{_ROS2_SCHEMA!r} message definitions (not IDL)"
            )
        try:
            from mcap_ros2.decoder import DecoderFactory as Ros2Decoders
        except ImportError:
            raise OoddError(f"{path}: reading ROS 2 topics needs the mcap-ros2-support package") from None
        try:
            decoder = Ros2Decoders().decoder_for(CDR, schema)
        except Exception as exc:  # noqa: BLE001 - msgdef parsing raises several types
            raise LogFormatError(f"{path}: topic {topic!r}: ROS 2 message definition {schema_name!r} does not parse ({exc})") from None
        assert decoder is not None
        return decoder
    raise LogFormatError(
        f"{path}: topic {topic!r} has message encoding {message_encoding!r}"
        + (f" (schema {schema_name!r})" if schema_name else "")
        + f", which oodd-logs cannot decode; it reads {', '.join(SUPPORTED_ENCODINGS)} (cdr = ROS 2)"
    )


# ---------------------------------------------------------------------------------------- decoded values
def _is_message(v: Any) -> bool:
    return hasattr(v, "DESCRIPTOR") and hasattr(v, "ListFields")


def _is_ros2(v: Any) -> bool:
    return hasattr(type(v), "__slots__") and hasattr(v, "_type")


def _message_fields(v: Any) -> list[tuple[str, Any]]:
    if _is_message(v):
        return [(f.name, getattr(v, f.name)) for f in v.DESCRIPTOR.fields]
    return [(s, getattr(v, s, None)) for s in type(v).__slots__]


def _is_sequence(v: Any) -> bool:
    if isinstance(v, (str, bytes, bytearray, Mapping)):
        return False
    return isinstance(v, (Sequence, np.ndarray)) or (hasattr(v, "__len__") and hasattr(v, "__getitem__") and not _is_message(v))


def _is_number(v: Any) -> bool:
    return isinstance(v, (bool, int, float, np.number, np.bool_))


@dataclass(frozen=True)
class FieldInfo:
    """A numeric field found in a message.

    Attributes:
        path: the field path (what follows ``TOPIC:`` in a spec).
        kind: ``number``, ``bool``, or ``array`` (numbers; expands to one feature per element).
        length: number of values (1 unless an array).
    """

    path: str
    kind: str
    length: int = 1

    def describe(self) -> str:
        return f"{self.path} ({self.length} values)" if self.kind == "array" else self.path


def numeric_fields(value: Any, prefix: str = "", max_elements: int = 3) -> list[FieldInfo]:
    """The numeric field paths of one decoded message (JSON, protobuf or ROS 2), in field order.

    Arrays of numbers are listed once, as an array; arrays of messages list their first
    ``max_elements`` elements' fields (``transforms[0].transform.translation.x``). Strings are left out.
    """
    out: list[FieldInfo] = []

    def walk(v: Any, path: str) -> None:
        if isinstance(v, (bool, np.bool_)):
            out.append(FieldInfo(path, "bool"))
        elif _is_number(v):
            out.append(FieldInfo(path, "number"))
        elif v is None or isinstance(v, str):
            return
        elif isinstance(v, (bytes, bytearray)):
            if len(v):
                out.append(FieldInfo(path, "array", len(v)))
        elif isinstance(v, Mapping):
            for k, c in v.items():
                walk(c, _join(path, str(k)))
        elif _is_message(v) or _is_ros2(v):
            for k, c in _message_fields(v):
                walk(c, _join(path, k))
        elif _is_sequence(v):
            items = list(v)
            if not items:
                return
            if all(_is_number(x) for x in items):
                out.append(FieldInfo(path, "array", len(items)))
            else:
                for i, c in enumerate(items[:max_elements]):
                    walk(c, _join(path, i))

    walk(value, prefix)
    return out


class _NotNumeric(Exception):
    """A field resolved to something that is not a number or an array of numbers."""


def _get(value: Any, tokens: tuple[str | int, ...]) -> Any:
    """Follow a parsed path into a decoded message; raises KeyError/AttributeError/IndexError/TypeError."""
    for tok in tokens:
        if type(value) is dict:  # JSON, the common case, first
            value = value[tok]
        elif isinstance(tok, int):
            if not _is_sequence(value) and not isinstance(value, (bytes, bytearray)):
                raise TypeError(f"[{tok}] applied to a {type(value).__name__}")
            value = value[tok]
        elif isinstance(value, Mapping):
            value = value[tok]
        elif _is_message(value) or _is_ros2(value):
            value = getattr(value, tok)
        else:
            raise TypeError(f".{tok} applied to a {type(value).__name__}")
    return value


def _float(x: Any) -> float:
    """``float(x)``; an integer beyond the float range is infinite (a non-finite value, split around)."""
    try:
        return float(x)
    except OverflowError:
        return math.inf if x > 0 else -math.inf


def _numbers(value: Any) -> list[float]:
    """A resolved field as floats: one for a number, one per element for an array. JSON null -> NaN."""
    if value is None:
        return [math.nan]
    if _is_number(value):
        return [_float(value)]
    if isinstance(value, (bytes, bytearray)):
        return [float(b) for b in value]
    if isinstance(value, np.ndarray) and value.dtype.kind in "biuf":
        return value.astype(np.float64).ravel().tolist()
    if _is_sequence(value):
        out = []
        for x in value:
            if _is_number(x):
                out.append(_float(x))
            elif x is None:
                out.append(math.nan)
            else:
                raise _NotNumeric(f"an array of {type(x).__name__}")
        return out
    raise _NotNumeric(f"a {type(value).__name__}" if not (_is_message(value) or _is_ros2(value) or isinstance(value, Mapping)) else "a message")


# ---------------------------------------------------------------------------------------- alignment
def align_latest(grid_ns: np.ndarray, times_ns: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sample a topic onto step times: each step takes the latest message at or before it, never a later one.

    Args:
        grid_ns: ``(K,)`` int64 step times, ns.
        times_ns: ``(n,)`` int64 message times, ns, sorted ascending (ties: the later one in
            ``values`` order wins, as it was logged last).
        values: ``(n, w)`` the messages' values.

    Returns:
        ``(K, w)`` values (row 0's where there is none yet) and ``(K,)`` bool: the step has a value.
    """
    idx = np.searchsorted(times_ns, grid_ns, side="right") - 1
    valid = idx >= 0
    if len(times_ns) == 0:
        return np.zeros((len(grid_ns), values.shape[1] if values.ndim == 2 else 0)), valid
    return values[np.maximum(idx, 0)], valid


def step_grid(anchor_ns: int, last_ns: int, dt_ns: int) -> np.ndarray:
    """``(K,)`` int64 step times ``anchor + k * dt`` for every ``k >= 0`` with time ``<= last_ns``."""
    if last_ns < anchor_ns:
        return np.zeros(0, dtype=np.int64)
    k = (int(last_ns) - int(anchor_ns)) // int(dt_ns)
    return int(anchor_ns) + np.arange(k + 1, dtype=np.int64) * int(dt_ns)


def split_episodes(times_ns: np.ndarray, gap_ns: int | None = None, markers_ns: np.ndarray | None = None) -> list[tuple[int, int]]:
    """Episode time ranges ``[start, end)`` of a log, ns.

    Args:
        times_ns: sorted message times of the state topics, ns.
        gap_ns: a silence longer than this between consecutive ``times_ns`` ends an episode.
        markers_ns: times of marker messages; each starts a new episode (a message at the
            marker's own time belongs to the new one).
    """
    if len(times_ns) == 0:
        return []
    cuts = [int(times_ns[0])]
    if gap_ns is not None:
        gaps = np.flatnonzero(np.diff(times_ns) > gap_ns)
        cuts.extend(int(times_ns[g + 1]) for g in gaps)
    if markers_ns is not None and len(markers_ns):
        inside = markers_ns[(markers_ns > times_ns[0]) & (markers_ns <= times_ns[-1])]
        cuts.extend(int(m) for m in inside)
    bounds = sorted(set(cuts)) + [int(times_ns[-1]) + 1]
    return [(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


# ---------------------------------------------------------------------------------------- foreign logs
class _Column:
    """One referenced field of one topic: where its values sit in that topic's rows."""

    __slots__ = ("ref", "role", "width", "offset", "is_array")

    def __init__(self, ref: FieldRef, role: str) -> None:
        self.ref = ref
        self.role = role  # "state", "action" or "ground_truth"
        self.width = 0
        self.offset = 0
        self.is_array = False  # resolved to an array: features are named per element

    def names(self) -> list[str]:
        if self.is_array:
            return [self.ref.element_name(i) for i in range(self.width)]
        return [str(self.ref)]


class _Topic:
    """What is kept of one topic: message times and the referenced fields' values, compact.

    :meth:`settle` puts the messages in time order once the file is read, drops later copies of a
    log time already read (the first copy is kept), and keeps the times of what it found.
    """

    def __init__(self, topic: str) -> None:
        self.topic = topic
        self.columns: list[_Column] = []
        self.row_width: int | None = None  # fixed by the first message
        self.times = array("q")
        self.values = array("d")
        self.skipped: dict[str, int] = {}
        self._settled: tuple[np.ndarray, np.ndarray] | None = None
        self.late_ns = np.zeros(0, dtype=np.int64)  # times of messages read after a later one
        self.dup_ns = np.zeros(0, dtype=np.int64)  # times read again (the copies dropped)
        self.conflict_ns = np.zeros(0, dtype=np.int64)  # of those, the copies whose values differ
        self.interval_ns: float | None = None  # median time between messages

    def settle(self) -> None:
        """Sort by time (stably), drop repeated times (keeping the first copy read), note the rest."""
        t = np.frombuffer(self.times, dtype=np.int64) if len(self.times) else np.zeros(0, dtype=np.int64)
        w = self.row_width or 0
        v = np.frombuffer(self.values, dtype=np.float64).reshape(len(t), w) if len(t) else np.zeros((0, w))
        if len(t) > 1:
            order = np.argsort(t, kind="stable")
            st = t[order]
            dup = np.zeros(len(t), dtype=bool)
            dup[1:] = st[1:] == st[:-1]
            if dup.any():
                first = np.maximum.accumulate(np.where(dup, 0, np.arange(len(t))))
                vs = v[order]
                same = (vs == vs[first]) | (np.isnan(vs) & np.isnan(vs[first]))
                self.dup_ns = st[dup]
                self.conflict_ns = st[dup & ~same.all(axis=1)]
            # read after a later message (and not a repeated time): put back in order
            seen_max = np.maximum.accumulate(t)
            late = np.zeros(len(t), dtype=bool)
            late[1:] = t[1:] < seen_max[:-1]
            late[order[dup]] = False
            self.late_ns = np.sort(t[late])
            keep = order[~dup]
            t, v = t[keep], v[keep]
            if len(t) > 1:
                self.interval_ns = float(np.median(np.diff(t)))
        self._settled = (t, v)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(times (n,) int64 sorted and distinct, values (n, row_width) float64): the settled messages."""
        if self._settled is None:
            self.settle()
        assert self._settled is not None
        return self._settled


class ForeignLog:
    """A log another tool wrote, read through a :class:`LogSpec`; the interface of :class:`EpisodeLog`.

    ``header`` gives a Box observation space of the state fields (unbounded, the spec's dtype),
    a Box action space of the action fields (or None) and ``dt_ns = 1e9 / rate``; episodes have
    ``log_times_ns`` on the grid in the log's own clock, NaN rewards, no terminations, and
    ``perturbed`` from the spec's ground-truth field (all False without one).

    Args:
        path: the MCAP file.
        spec: where the fields are (a LogSpec or its dict form).
    """

    def __init__(self, path: str | os.PathLike[str], spec: LogSpec | Mapping[str, Any]) -> None:
        self.path = os.fspath(path)
        self.spec = spec if isinstance(spec, LogSpec) else LogSpec.from_dict(spec)
        check_mcap_file(self.path)
        self.report = ReadReport(self.path)
        self._loaded = False
        self._topics: dict[str, _Topic] = {}
        self._markers = np.zeros(0, dtype=np.int64)
        self._header: LogHeader | None = None
        self._resolved: LogSpec | None = None
        self._read_warnings: list[str] = []
        self._read_damage: tuple[bool, int, int] = (False, 0, 0)
        self._read_topics: dict[str, int] = {}
        self.state_names: list[str] = []
        self.action_names: list[str] = []

    # ----------------------------------------------------------------- reading
    def _load(self) -> None:
        if self._loaded:
            return
        spec, path = self.spec, self.path
        report = ReadReport(path)
        self._check_topics_early()
        topics: dict[str, _Topic] = {t: _Topic(t) for t in spec.topics}
        for role, refs in (("state", spec.state_fields), ("action", spec.action_fields)):
            for ref in refs:
                topics[ref.topic].columns.append(_Column(ref, role))
        if spec.ground_truth_field is not None:
            gt = spec.ground_truth_field
            topics[gt.topic].columns.append(_Column(gt, "ground_truth"))
        schemas: dict[int, Any] = {}
        channels: dict[int, TopicInfo] = {}
        decoders: dict[int, Callable[[bytes], Any] | None] = {}
        counts: dict[int, int] = {}
        markers = array("q")
        marker_channels: set[int] = set()
        # messages on a channel whose record has not come yet (a damaged file may hold it only in
        # its summary): held until it comes, then read
        pending: dict[int, list[tuple[int, bytes]]] = {}

        def take(cid: int, log_time: int, data: bytes) -> None:
            if cid in marker_channels:
                markers.append(log_time)
            dec = decoders.get(cid)
            if dec is None:
                return
            info = channels[cid]
            try:
                msg = dec(data)
            except Exception as exc:  # noqa: BLE001 - each decoder raises its own types on bad bytes
                self._skip(topics[info.topic], f"undecodable message ({type(exc).__name__})")
                return
            self._add(topics[info.topic], log_time, msg)

        for rec in iter_mcap_records(path, report):
            kind = type(rec).__name__
            if kind == "Message":
                cid = rec.channel_id
                counts[cid] = counts.get(cid, 0) + 1
                if cid not in channels:
                    pending.setdefault(cid, []).append((rec.log_time, rec.data))
                    continue
                take(cid, rec.log_time, rec.data)
            elif kind == "Channel":
                schema = schemas.get(rec.schema_id)
                channels[rec.id] = TopicInfo(
                    rec.topic, rec.message_encoding, getattr(schema, "name", ""), getattr(schema, "encoding", "")
                )
                if rec.topic == spec.episode_topic:
                    marker_channels.add(rec.id)
                if rec.topic in topics and rec.id not in decoders:
                    try:
                        decoders[rec.id] = make_decoder(rec.message_encoding, schema, rec.topic, path)
                    except LogFormatError as exc:
                        raise LogFormatError(f"{exc}. Topics in file: {_topics_line(file_topics(path))}") from None
                held = pending.pop(rec.id, ())
                report.orphan_messages += len(held)
                if held and (rec.topic in topics or rec.id in marker_channels):
                    report.warn(f"{len(held)} message(s) on {rec.topic!r} came before its channel record; read them there")
                for t, data in held:
                    take(rec.id, t, data)
            elif kind == "Schema":
                schemas[rec.id] = rec
        if pending:
            n = sum(map(len, pending.values()))
            report.orphan_messages += n
            report.warn(f"{n} message(s) on channel id(s) {', '.join(map(str, sorted(pending)))}, which the file never declares; skipped")
        inventory = self._inventory(channels, counts)
        report.topics = {}
        for t in inventory:
            report.topics[t.topic] = report.topics.get(t.topic, 0) + t.messages
        present = {t.topic for t in inventory}
        missing = [t for t in spec.topics if t not in present]
        if missing:
            if not channels and report.damaged:
                raise LogFormatError(f"{path}: cut before its first complete chunk; nothing to salvage")
            raise LogFormatError(
                f"{path}: topic(s) {', '.join(repr(t) for t in missing)} named in the log spec are not in the file; "
                f"topics in file: {_topics_line(inventory)}"
            )
        if spec.episode_topic is not None and spec.episode_topic not in present:
            raise LogFormatError(
                f"{path}: episode marker topic {spec.episode_topic!r} is not in the file; topics in file: {_topics_line(inventory)}"
            )
        for t in topics.values():
            if t.row_width is None and not t.skipped and all(c.role == "ground_truth" for c in t.columns):
                # a truth topic may publish only on change: no message at all means never perturbed
                t.columns[0].width, t.row_width = 1, 1
            if t.row_width is None:
                raise LogFormatError(f"{path}: topic {t.topic!r} has no readable messages" + (
                    f" ({', '.join(f'{n} {why}' for why, n in t.skipped.items())})" if t.skipped else ""))
            for why, n in t.skipped.items():
                report.warn(f"topic {t.topic!r}: {n} message(s) skipped: {why}")
            report.messages_read += len(t.times)
            t.settle()
        self._topics = topics
        self._markers = np.unique(np.frombuffer(markers, dtype=np.int64)) if len(markers) else np.zeros(0, dtype=np.int64)
        rate = spec.rate_hz
        if rate is None:
            times, _ = topics[spec.grid_topic].arrays()
            rate = _median_rate(times, spec.grid_topic, path)
        self._check_grid(topics, spec, rate)
        self._resolved = spec.with_rate(rate)
        # features in the order the spec lists the fields, not grouped by topic
        self.state_names = [n for c in self._columns("state") for n in c.names()]
        self.action_names = [n for c in self._columns("action") for n in c.names()]
        self._read_warnings = list(report.warnings)
        self._read_damage = (report.truncated, report.corrupt_chunks, report.orphan_messages)
        self._read_topics = dict(report.topics)
        self.report = report
        self._loaded = True

    def _check_grid(self, topics: dict[str, _Topic], spec: LogSpec, rate: float) -> None:
        """Refuse a rate that would cut the log into far more steps than it has messages, before
        any step is allocated (the grid spans the grid topic's first to last message)."""
        times = np.frombuffer(topics[spec.grid_topic].times, dtype=np.int64) if len(topics[spec.grid_topic].times) else None
        if times is None:
            return
        span_s = (int(times.max()) - int(times.min())) / 1e9
        steps = span_s * rate + 1
        messages = sum(len(topics[t].times) for t in spec.state_topics)
        limit = max(MIN_GRID_STEPS, GRID_STEPS_PER_MESSAGE * messages)
        if steps > limit:
            given = "--rate" if spec.rate_hz is not None else "the inferred rate (give --rate)"
            raise ConfigError(
                f"{self.path}: {given} {rate:g} Hz would cut {span_s:.4g} s of {spec.grid_topic!r} into {steps:,.0f} steps, "
                f"more than {limit:,} ({GRID_STEPS_PER_MESSAGE} per message of the state topics, which have {messages:,}); "
                "lower --rate, or check the log's message times"
            )

    def _check_topics_early(self) -> None:
        """A spec topic missing from the file's summary fails before any message is decoded."""
        from mcap.reader import make_reader

        try:
            with open(self.path, "rb") as f:
                summary = make_reader(f).get_summary()
        except Exception:  # noqa: BLE001 - damaged footer: the full read finds out
            return
        if summary is None or not summary.channels:
            return
        present = {ch.topic for ch in summary.channels.values()}
        wanted = list(self.spec.topics) + ([self.spec.episode_topic] if self.spec.episode_topic else [])
        missing = [t for t in wanted if t not in present]
        if missing:
            raise LogFormatError(
                f"{self.path}: topic(s) {', '.join(repr(t) for t in missing)} named in the log spec are not in the file; "
                f"topics in file: {_topics_line(file_topics(self.path))}"
            )

    @staticmethod
    def _inventory(channels: dict[int, TopicInfo], counts: dict[int, int]) -> list[TopicInfo]:
        return [replace(info, messages=counts.get(cid, 0)) for cid, info in channels.items()]

    @staticmethod
    def _skip(topic: _Topic, why: str) -> None:
        topic.skipped[why] = topic.skipped.get(why, 0) + 1

    def _add(self, topic: _Topic, log_time: int, msg: Any) -> None:
        """Append one message's referenced values to its topic's rows."""
        row: list[float] = []
        first = topic.row_width is None
        for col in topic.columns:
            try:
                value = _get(msg, col.ref.tokens)
                vals = _numbers(value)
            except (KeyError, AttributeError, IndexError, TypeError, _NotNumeric) as exc:
                if first:
                    self._field_error(col, msg, exc)
                self._skip(topic, f"no field {col.ref.path!r}")
                return
            if first:
                if col.role == "ground_truth" and len(vals) != 1:
                    raise LogFormatError(f"{self.path}: ground-truth field {col.ref} holds {len(vals)} values; it must be one boolean")
                if not vals:
                    raise LogFormatError(f"{self.path}: field {col.ref} is an empty array in the first message of {topic.topic!r}")
                if len(vals) > MAX_FEATURES:
                    raise LogFormatError(
                        f"{self.path}: field {col.ref} holds {len(vals):,} values in the first message of {topic.topic!r}; "
                        f"at most {MAX_FEATURES:,} features are supported (name elements, e.g. {col.ref}[0])"
                    )
                col.offset, col.width = len(row), len(vals)
                col.is_array = not (value is None or _is_number(value))
            elif len(vals) != col.width:
                self._skip(topic, f"field {col.ref.path!r} has {len(vals)} values instead of {col.width}")
                return
            row.extend(vals)
        if first:
            topic.row_width = len(row)
        topic.times.append(int(log_time))
        topic.values.extend(row)

    def _field_error(self, col: _Column, msg: Any, exc: Exception) -> None:
        found = numeric_fields(msg)
        listed = ", ".join(f.describe() for f in found[:_MAX_LISTED]) or "none"
        if len(found) > _MAX_LISTED:
            listed += f", ... ({len(found) - _MAX_LISTED} more)"
        what = "is not a number or an array of numbers" if isinstance(exc, _NotNumeric) else "is not in its messages"
        raise LogFormatError(
            f"{self.path}: {col.role.replace('_', '-')} field {str(col.ref)!r} {what}; numeric fields of "
            f"{col.ref.topic!r}: {listed} (see `oodd-logs topics {self.path}`)"
        )

    def _columns(self, role: str) -> list[_Column]:
        refs = {"state": self.spec.state_fields, "action": self.spec.action_fields}[role]
        cols = {c.ref: c for t in self._topics.values() for c in t.columns if c.role == role}
        return [cols[r] for r in refs]

    # ----------------------------------------------------------------- the EpisodeLog interface
    @property
    def resolved_spec(self) -> LogSpec:
        """The spec with its rate fixed (the grid topic's median rate when the spec left it open)."""
        self._load()
        assert self._resolved is not None
        return self._resolved

    @property
    def header(self) -> LogHeader:
        if self._header is None:
            self._load()
            spec = self.resolved_spec
            n_state, n_act = len(self.state_names), len(self.action_names)
            inf = [math.inf]
            obs = SpaceSpec.box([-math.inf] * n_state, inf * n_state, spec.dtype)
            act = SpaceSpec.box([-math.inf] * n_act, inf * n_act, spec.dtype) if n_act else None
            assert spec.rate_hz is not None
            md = {
                "source": "mcap",
                "log_spec": json.dumps(spec.to_dict(), separators=(",", ":")),
                "observation_names": json.dumps(self.state_names),
                "action_names": json.dumps(self.action_names),
                "rate_hz": repr(spec.rate_hz),
            }
            self._header = LogHeader(spec.default_env_id, obs, act, _dt_ns(spec.rate_hz), md)
        return self._header

    def iter_episodes(self) -> Iterator[Episode]:
        """Cut the log into episodes on the step grid, one at a time, in time order."""
        header = self.header
        spec = self.resolved_spec
        report = self.report = ReadReport(self.path)
        report.warnings.extend(self._read_warnings)
        report.truncated, report.corrupt_chunks, report.orphan_messages = self._read_damage
        report.topics = dict(self._read_topics)
        report.messages_read = sum(len(t.times) for t in self._topics.values())
        report.duplicate_steps = sum(len(t.dup_ns) for t in self._topics.values())
        report.conflicting_steps = sum(len(t.conflict_ns) for t in self._topics.values())
        report.out_of_order_steps = sum(len(t.late_ns) for t in self._topics.values())
        named = {name: [np.zeros(len(x), dtype=bool) for x in (t.dup_ns, t.conflict_ns, t.late_ns)] for name, t in self._topics.items()}
        data = {name: t.arrays() for name, t in self._topics.items()}
        state_times = np.unique(np.concatenate([data[t][0] for t in spec.state_topics]))
        gap_ns = None if spec.episode_gap_s is None else int(round(spec.episode_gap_s * 1e9))
        bounds = split_episodes(state_times, gap_ns, self._markers if spec.episode_topic else None)
        dt = header.dt_ns
        state_cols, action_cols = self._columns("state"), self._columns("action")
        gt_cols = [c for t in self._topics.values() for c in t.columns if c.role == "ground_truth"]
        dtype = np.dtype(spec.dtype)
        for eid, (a, b) in enumerate(bounds):
            sliced = {}
            for name, (t, v) in data.items():
                lo, hi = np.searchsorted(t, a, side="left"), np.searchsorted(t, b, side="left")
                sliced[name] = (t[lo:hi], v[lo:hi])
            grid_t = sliced[spec.grid_topic][0]
            if len(grid_t) == 0:
                continue
            last = min(int(sliced[s][0][-1]) if len(sliced[s][0]) else a - 1 for s in spec.state_topics)
            grid = step_grid(int(grid_t[0]), last, dt)
            if len(grid) == 0:
                continue
            aligned: dict[str, np.ndarray] = {}
            valid = np.ones(len(grid), dtype=bool)
            for name, (t, v) in sliced.items():
                vals, ok = align_latest(grid, t, v)
                aligned[name] = vals
                # the ground truth is False before its first message (it may be sent only on change)
                if any(c.role != "ground_truth" for c in self._topics[name].columns):
                    valid &= ok
                else:
                    aligned[name] = np.where(ok[:, None], vals, 0.0)
            for name in self._topics:
                self._name_copies(report, eid, name, a, b, grid, named[name])
            lost = np.zeros(len(grid), dtype=bool)
            for name in spec.state_topics:
                lost |= self._silences(report, eid, name, sliced[name][0], grid, valid)
            if lost.any():
                report.lost_steps += int(lost.sum())
                valid &= ~lost
            obs = _gather(aligned, state_cols, len(grid)).astype(dtype)
            act = _gather(aligned, action_cols, len(grid)).astype(dtype) if action_cols else None
            gt = (_gather(aligned, gt_cols, len(grid))[:, 0] != 0) if gt_cols else np.zeros(len(grid), dtype=bool)
            finite = np.isfinite(obs).all(axis=1) & (np.isfinite(act).all(axis=1) if act is not None else True)
            if not finite[valid].all():
                report.warn(f"episode {eid}: {int((~finite[valid]).sum())} step(s) with non-finite values; split around them")
            yield from _runs(eid, a, grid, valid & finite, obs, act, gt)
        for name, marks in named.items():
            for seen, what in zip(marks, _COPY_WORDS, strict=True):
                if (~seen).any():
                    report.warn(f"topic {name!r}: {int((~seen).sum())} message(s) outside the episodes {what}")
        if report.damaged:
            report.warn(f"damaged file: salvaged {report.messages_read} messages of the spec's topics")

    def _name_copies(
        self, report: ReadReport, eid: int, name: str, a: int, b: int, grid: np.ndarray, seen: list[np.ndarray]
    ) -> None:
        """Warn about one topic's repeated and late messages inside episode ``eid`` (times ``[a, b)``),
        naming the steps that sample them; ``seen`` marks the ones named."""
        t = self._topics[name]
        for times, mask, what in zip((t.dup_ns, t.conflict_ns, t.late_ns), seen, _COPY_WORDS, strict=True):
            inside = (times >= a) & (times < b)
            if not inside.any():
                continue
            mask |= inside
            # the first step that takes the message's value: at or after its time
            steps = np.clip(np.searchsorted(grid, times[inside], side="left"), 0, len(grid) - 1)
            report.warn(f"episode {eid}: topic {name!r}: {int(inside.sum())} message(s) at step(s) {_ranges(np.unique(steps))} {what}")

    def _silences(
        self, report: ReadReport, eid: int, name: str, times: np.ndarray, grid: np.ndarray, valid: np.ndarray
    ) -> np.ndarray:
        """``(K,)`` bool: the grid steps of episode ``eid`` inside a silence of state topic ``name``
        longer than :data:`SILENCE_INTERVALS` of its median message intervals (its messages were lost
        there: a step would only repeat a stale value); each silence is named in a warning."""
        out = np.zeros(len(grid), dtype=bool)
        interval = self._topics[name].interval_ns
        if interval is None or len(times) < 2:
            return out
        holes = np.flatnonzero(np.diff(times) > SILENCE_INTERVALS * interval)
        for h in holes:
            lo = int(np.searchsorted(grid, times[h], side="right"))
            hi = int(np.searchsorted(grid, times[h + 1], side="left"))
            gone = np.zeros(len(grid), dtype=bool)
            gone[lo:hi] = True
            gone &= valid & ~out
            if gone.any():
                out |= gone
                silent = (int(times[h + 1]) - int(times[h])) / 1e9
                report.warn(
                    f"episode {eid}: topic {name!r} is silent for {silent:.3g} s at step(s) {_ranges(np.flatnonzero(gone))} "
                    f"({int(gone.sum())} step(s) lost); split there"
                )
        return out

    def __repr__(self) -> str:
        return f"ForeignLog({self.path!r}, {self.spec.describe()!r})"


#: What :meth:`ForeignLog.iter_episodes` says of a topic's repeated, disagreeing and late messages.
_COPY_WORDS = (
    "read more than once; the extra copies dropped, the first kept",
    "have copies that disagree; the first read was kept",
    "read out of time order; put back in order",
)


def _dt_ns(rate_hz: float) -> int:
    return max(1, int(round(1e9 / rate_hz)))


def _gather(aligned: Mapping[str, np.ndarray], cols: Sequence[_Column], n: int) -> np.ndarray:
    """``(n, sum(widths))`` the columns' aligned values side by side, in ``cols`` order."""
    if not cols:
        return np.zeros((n, 0))
    return np.concatenate([aligned[c.ref.topic][:, c.offset : c.offset + c.width] for c in cols], axis=1)


def _runs(
    eid: int, start_ns: int, grid: np.ndarray, ok: np.ndarray, obs: np.ndarray, act: np.ndarray | None, gt: np.ndarray
) -> Iterator[Episode]:
    """The maximal runs of usable steps of one episode, as Episodes (``first_step`` = grid index)."""
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return
    breaks = np.flatnonzero(np.diff(idx) > 1)
    starts = np.concatenate([[idx[0]], idx[breaks + 1]])
    stops = np.concatenate([idx[breaks], [idx[-1]]])
    md = {"episode_id": str(eid), "start_time_ns": str(int(start_ns)), "source": "mcap"}
    for s, e in zip(starts.tolist(), stops.tolist(), strict=True):
        sl, tr = slice(s, e + 1), slice(s, e)
        n = e - s
        yield Episode(
            episode_id=eid,
            observations=obs[sl],
            actions=None if act is None else act[tr],
            rewards=np.full(n, np.nan),
            terminations=np.zeros(n, dtype=bool),
            truncations=np.zeros(n, dtype=bool),
            # transition t -> t+1 is perturbed when the truth says so at step t+1
            perturbed=gt[s + 1 : e + 1].copy(),
            log_times_ns=grid[sl].copy(),
            first_step=int(s),
            metadata=md,
            complete=True,
        )


# ---------------------------------------------------------------------------------------- entry points
def open_log(path: str | os.PathLike[str], spec: LogSpec | Mapping[str, Any] | None = None) -> EpisodeLog | ForeignLog:
    """Open a log: oodd-logs' own format when ``spec`` is None, else a :class:`ForeignLog` through ``spec``.

    Raises:
        LogFormatError: the file is not MCAP; or no spec was given and the file is not an
            oodd-logs episode log (the message lists its topics and says how to name fields).
    """
    path = os.fspath(path)
    if spec is not None:
        return ForeignLog(path, spec)
    log = EpisodeLog(path)
    try:
        log.header  # noqa: B018 - read now, so a foreign file fails here with the hint below
    except LogFormatError as exc:
        if "not an oodd-logs episode log" not in str(exc):
            raise
        raise LogFormatError(
            f"{exc}. To read another tool's log, name its fields: --state TOPIC:FIELD (repeat), "
            f"optionally --action TOPIC:FIELD, --rate HZ, --episode-gap 2s, or --spec FILE "
            f"(list the fields with `oodd-logs topics {path}`)"
        ) from None
    return log


def read_any(path: str | os.PathLike[str], spec: LogSpec | Mapping[str, Any] | None = None) -> LogData:
    """Read a whole log into memory through :func:`open_log`."""
    log = open_log(path, spec)
    episodes = list(log.iter_episodes())
    return LogData(log.path, log.header, episodes, log.report)
