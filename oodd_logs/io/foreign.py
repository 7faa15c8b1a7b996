"""Any MCAP log, not only ours: chosen topics and fields, aligned onto a fixed-rate step grid.

A log another tool recorded (a robot's ``/odom`` and ``/cmd_vel``, a vehicle's state estimate) has
no episodes, no steps and no spaces. A :class:`~oodd_logs.io.logspec.LogSpec` says where they are:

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
:data:`~oodd_logs.io.align.SILENCE_INTERVALS` of its median message intervals lost messages there, and the grid steps
in the silence are lost steps that split the episode. The counts are in ``report``
(:class:`~oodd_logs.io.reader.ReadReport`), the same fields as for oodd-logs' own logs.

The parts live beside this module: :mod:`~oodd_logs.io.logspec` (the spec),
:mod:`~oodd_logs.io.fields` (field paths), :mod:`~oodd_logs.io.decode` (payloads per encoding),
:mod:`~oodd_logs.io.align` (the step grid) and :mod:`~oodd_logs.io.mcapread` (the records).
"""

from __future__ import annotations

import json
import math
import os
from array import array
from collections.abc import Callable, Iterator, Mapping
from dataclasses import replace
from typing import Any

import numpy as np

from oodd_logs.errors import ConfigError, LogFormatError
from oodd_logs.io.align import (
    _COPY_WORDS,
    SILENCE_INTERVALS,
    _Column,
    _dt_ns,
    _gather,
    _runs,
    _Topic,
    align_latest,
    split_episodes,
    step_grid,
)
from oodd_logs.io.fields import _get, _is_number, _NotNumeric, _numbers, numeric_fields
from oodd_logs.io.logformat import LogHeader
from oodd_logs.io.logspec import GRID_STEPS_PER_MESSAGE, MIN_GRID_STEPS, LogSpec, _median_rate
from oodd_logs.io.mcapread import SchemaRecord, TopicInfo, topics_line
from oodd_logs.io.reader import Episode, EpisodeLog, LogData, ReadReport
from oodd_logs.io.sources import MCAP, log_kind, open_source
from oodd_logs.io.spaces import MAX_FEATURES, SpaceSpec
from oodd_logs.io.steps import _ranges

__all__ = ["ForeignLog", "open_log", "read_any", "resolve_rate"]

#: How many numeric fields an error message lists before it says "and N more".
_MAX_LISTED = 40


def resolve_rate(spec: LogSpec | None, path: str | os.PathLike[str]) -> LogSpec | None:
    """``spec`` with its rate fixed from ``path`` (the first state topic's median rate) if unset.

    Training fixes the rate on its first log so every log of a run, and every later scan with the
    stored spec, uses the same step grid. Reads message times only; decodes nothing.
    """
    if spec is None or spec.rate_hz is not None:
        return spec
    source = open_source(path)
    path = source.path
    topic = spec.grid_topic
    report = ReadReport(path)
    channels: dict[int, str] = {}
    times = array("q")
    for kind, rec in source.records(report):
        if kind == "message":
            if channels.get(rec[0]) == topic:
                times.append(rec[1])
        elif kind == "channel":
            channels[rec.id] = rec.topic
    if topic not in channels.values():
        raise LogFormatError(f"{path}: topic {topic!r} (first state field) is not in the file")
    return spec.with_rate(_median_rate(np.frombuffer(times, dtype=np.int64), topic, path))


class ForeignLog:
    """A log another tool wrote, read through a :class:`LogSpec`; the interface of :class:`EpisodeLog`.

    ``header`` gives a Box observation space of the state fields (unbounded, the spec's dtype),
    a Box action space of the action fields (or None) and ``dt_ns = 1e9 / rate``; episodes have
    ``log_times_ns`` on the grid in the log's own clock, NaN rewards, no terminations, and
    ``perturbed`` from the spec's ground-truth field (all False without one).

    Args:
        path: the MCAP file or ROS bag (:func:`~oodd_logs.io.sources.open_source`).
        spec: where the fields are (a LogSpec or its dict form).
    """

    def __init__(self, path: str | os.PathLike[str], spec: LogSpec | Mapping[str, Any]) -> None:
        self.spec = spec if isinstance(spec, LogSpec) else LogSpec.from_dict(spec)
        #: whether the episodes carry ground truth (the spec names a ground-truth field)
        self.has_ground_truth = self.spec.ground_truth is not None
        self._source = open_source(path)
        self.path = self._source.path
        self.report = ReadReport(self.path)
        self._loaded = False
        self._topics: dict[str, _Topic] = {}
        self._markers = np.zeros(0, dtype=np.int64)
        self._header: LogHeader | None = None
        self._resolved: LogSpec | None = None
        self._read_warnings: list[str] = []
        self._read_damage: tuple[bool, int, int, int] = (False, 0, 0, 0)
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
        schemas: dict[int, SchemaRecord] = {}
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

        for kind, rec in self._source.records(report):
            if kind == "message":
                cid, log_time, data = rec
                counts[cid] = counts.get(cid, 0) + 1
                if cid not in channels:
                    pending.setdefault(cid, []).append((log_time, data))
                    continue
                take(cid, log_time, data)
            elif kind == "channel":
                schema = schemas.get(rec.schema_id)
                channels[rec.id] = TopicInfo(
                    rec.topic, rec.message_encoding, getattr(schema, "name", ""), getattr(schema, "encoding", "")
                )
                if rec.topic == spec.episode_topic:
                    marker_channels.add(rec.id)
                if rec.topic in topics and rec.id not in decoders:
                    try:
                        decoders[rec.id] = self._source.decoder(rec, schema)
                    except LogFormatError as exc:
                        raise LogFormatError(f"{exc}. Topics in file: {topics_line(self._source.topics())}") from None
                held = pending.pop(rec.id, ())
                report.orphan_messages += len(held)
                if held and (rec.topic in topics or rec.id in marker_channels):
                    report.warn(f"{len(held)} message(s) on {rec.topic!r} came before its channel record; read them there")
                for t, data in held:
                    take(rec.id, t, data)
            elif kind == "schema":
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
                f"topics in file: {topics_line(inventory)}"
            )
        if spec.episode_topic is not None and spec.episode_topic not in present:
            raise LogFormatError(
                f"{path}: episode marker topic {spec.episode_topic!r} is not in the file; topics in file: {topics_line(inventory)}"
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
        self._read_damage = (report.truncated, report.corrupt_chunks, report.bad_records, report.orphan_messages)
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
        present = self._source.declared_topics()
        if present is None:  # no summary, or a damaged one: the full read finds out
            return
        wanted = list(self.spec.topics) + ([self.spec.episode_topic] if self.spec.episode_topic else [])
        missing = [t for t in wanted if t not in present]
        if missing:
            raise LogFormatError(
                f"{self.path}: topic(s) {', '.join(repr(t) for t in missing)} named in the log spec are not in the file; "
                f"topics in file: {topics_line(self._source.topics())}"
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
                "source": self._source.kind,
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
        report.truncated, report.corrupt_chunks, report.bad_records, report.orphan_messages = self._read_damage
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
        longer than :data:`~oodd_logs.io.align.SILENCE_INTERVALS` of its median message intervals (its messages were lost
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


# ---------------------------------------------------------------------------------------- entry points
_NAME_FIELDS = (
    "To read another tool's log, name its fields: --state TOPIC:FIELD (repeat), optionally "
    "--action TOPIC:FIELD, --rate HZ, --episode-gap 2s, or --spec FILE"
)


def open_log(path: str | os.PathLike[str], spec: LogSpec | Mapping[str, Any] | None = None) -> EpisodeLog | ForeignLog:
    """Open a log: oodd-logs' own format when ``spec`` is None, else a :class:`ForeignLog` through ``spec``.

    Raises:
        LogFormatError: the file is neither MCAP nor a ROS bag; or no spec was given and it is not
            an oodd-logs episode log (the message lists its topics and says how to name fields).
    """
    path = os.fspath(path)
    if spec is not None:
        return ForeignLog(path, spec)
    kind = log_kind(path)
    if kind != MCAP:
        what = "a ROS 1 bag" if kind == "ros1" else "a ROS 2 bag"
        raise LogFormatError(
            f"{path}: is {what}, not an oodd-logs episode log. {_NAME_FIELDS} (list the fields with `oodd-logs topics {path}`)"
        )
    log = EpisodeLog(path)
    try:
        log.header  # noqa: B018 - read now, so a foreign file fails here with the hint below
    except LogFormatError as exc:
        if "not an oodd-logs episode log" not in str(exc):
            raise
        raise LogFormatError(f"{exc}. {_NAME_FIELDS} (list the fields with `oodd-logs topics {path}`)") from None
    return log


def read_any(path: str | os.PathLike[str], spec: LogSpec | Mapping[str, Any] | None = None) -> LogData:
    """Read a whole log into memory through :func:`open_log`."""
    log = open_log(path, spec)
    episodes = list(log.iter_episodes())
    return LogData(log.path, log.header, episodes, log.report)
