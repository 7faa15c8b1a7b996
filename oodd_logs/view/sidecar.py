"""The scan's annotations as a sidecar MCAP: ``run.mcap`` -> ``run.oodd.mcap``.

The sidecar never repeats the log's data; it holds only ``/oodd/...`` channels on the log's own
clock, so a viewer that opens both files at once (Foxglove does) shows them on one timeline. All
messages are JSON with a ``jsonschema`` schema, so Foxglove's Plot panel can plot any field
(``/oodd/steps.score`` is the combined score at the step where its window ends, aligned with the
log; ``/oodd/snippets`` messages sit at their window's first step); detections also go out as
Foxglove's well-known ``foxglove.Log`` so its Log panel lists them. ``docs/annotations.md`` is the
reference, :mod:`oodd_logs.view.foxglove_layout` the Foxglove layout that shows them.

Channels (all times integer ns, ``publish_time = log_time``, messages of every topic in
``log_time`` order):

* :data:`SNIPPET_TOPIC`: one message per snippet at the log time of its **first** step.
* :data:`SPAN_TOPIC`: one message per merged flagged span (an alarm) at its ``detected_at``, the
  last step of its first flagged window: a window's evidence exists only once its last step has
  been observed.
* :data:`EVENT_TOPIC`: one ``foxglove.Log`` (level WARNING) per span, at its ``detected_at``.
* :data:`STEP_TOPIC` (optional): one message per scanned step: the combined score of the snippet
  that *ends* there (what an online detector would know at that step) and whether the step lies
  in a flagged span. It makes a step-aligned trace for plots and state panels.

The run's parameters go in one metadata record named :data:`SIDECAR_METADATA`, written when the
file is finished (string values; structured ones as JSON, ``null`` standing for an infinite
interval bound). The ``/oodd/snippets`` channel's own metadata repeats what identifies the scan
(:data:`CHANNEL_METADATA_KEYS`), which a file cut before its end still holds.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from oodd_logs.errors import ConfigError, LogFormatError
from oodd_logs.io.fileio import temp_beside
from oodd_logs.io.logformat import EPISODE_TOPIC, SIDECAR_METADATA
from oodd_logs.io.mcapread import Damage
from oodd_logs.scan.results import EpisodeScan, FileScan, Span

__all__ = [
    "SIDECAR_FORMAT_VERSION",
    "SIDECAR_METADATA",
    "SNIPPET_TOPIC",
    "SPAN_TOPIC",
    "EVENT_TOPIC",
    "STEP_TOPIC",
    "SNIPPET_SCHEMA_NAME",
    "SPAN_SCHEMA_NAME",
    "STEP_SCHEMA_NAME",
    "LOG_SCHEMA_NAME",
    "SNIPPET_SCHEMA",
    "SPAN_SCHEMA",
    "STEP_SCHEMA",
    "LOG_SCHEMA",
    "LOG_LEVEL_WARNING",
    "CHANNEL_METADATA_KEYS",
    "SidecarData",
    "SidecarWriter",
    "sidecar_path",
    "write_sidecar",
    "read_sidecar",
    "read_sidecar_metadata",
    "summarize_sidecar",
    "event_text",
]

SIDECAR_FORMAT_VERSION = "2"
SNIPPET_TOPIC = "/oodd/snippets"
SPAN_TOPIC = "/oodd/spans"
EVENT_TOPIC = "/oodd/events"
STEP_TOPIC = "/oodd/steps"
SNIPPET_SCHEMA_NAME = "oodd_logs.SnippetAnnotation"
SPAN_SCHEMA_NAME = "oodd_logs.OodSpan"
STEP_SCHEMA_NAME = "oodd_logs.StepAnnotation"
#: Foxglove recognises its well-known schemas by this exact name.
LOG_SCHEMA_NAME = "foxglove.Log"
#: ``foxglove.LogLevel``: UNKNOWN 0, DEBUG 1, INFO 2, WARNING 3, ERROR 4, FATAL 5.
LOG_LEVEL_WARNING = 3
_LOG_NAME = "oodd-logs"

_NUM = {"type": ["number", "null"]}
_NUMS = {"type": "array", "items": _NUM}
_INT = {"type": "integer"}

SNIPPET_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": SNIPPET_SCHEMA_NAME,
    "description": "One scanned snippet (context + reconstruction window) of one episode. "
    "Per-detector arrays follow the detector order of the 'oodd' metadata record. null = not finite.",
    "type": "object",
    "properties": {
        "episode_id": {**_INT, "description": "episode id within the scanned log"},
        "first_step": {**_INT, "description": "first step of the snippet (recorded-episode index)"},
        "last_step": {**_INT, "description": "last step of the snippet, inclusive"},
        "first_log_time_ns": {**_INT, "description": "log time of first_step, ns"},
        "last_log_time_ns": {**_INT, "description": "log time of last_step, ns"},
        "errors": {**_NUMS, "description": "each detector's reconstruction error (masked positions only)"},
        "verdicts": {"type": "array", "items": {"type": "boolean"}, "description": "each detector's OOD verdict"},
        "scores": {**_NUMS, "description": "each detector's score, higher = more OOD"},
        "flagged": {"type": "boolean", "description": "combined verdict: OOD if any detector says so"},
        "score": {**_NUM, "description": "combined score (max over detectors), higher = more OOD"},
        "feature_errors": {**_NUMS, "description": "each model input feature's error (masked positions, mean over "
                           "detectors) divided by its level on nominal data, in the order of the metadata's "
                           "feature_names; null for action inputs, which are not reconstructed"},
    },
    "required": ["episode_id", "first_step", "last_step", "errors", "verdicts", "scores", "flagged", "score"],
}
SPAN_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": SPAN_SCHEMA_NAME,
    "description": "One alarm: a run of flagged snippets merged into one interval of steps (union of their "
    "windows), stamped at detected_at, the last step of its first flagged window (when the data first showed it).",
    "type": "object",
    "properties": {
        "episode_id": {**_INT, "description": "episode id within the scanned log"},
        "rule": {"type": "string", "description": "the decision rule that raised the alarm"},
        "detected_at": {**_INT, "description": "last step of the first flagged window: the earliest moment"},
        "detected_at_ns": {**_INT, "description": "log time of detected_at, ns"},
        "evidence_start": {**_INT, "description": "first step of the first flagged window"},
        "first_step": {**_INT, "description": "= evidence_start"},
        "last_step": {**_INT, "description": "last step of the last flagged window, inclusive"},
        "start_ns": {**_INT, "description": "log time of first_step, ns"},
        "end_ns": {**_INT, "description": "log time of last_step, ns"},
        "length": {**_INT, "description": "steps in the span"},
        "duration_s": {"type": "number", "description": "end_ns - start_ns, s"},
        "num_snippets": {**_INT, "description": "flagged snippets merged into the span"},
        "peak_score": {**_NUM, "description": "highest combined score in the span"},
        "detectors": {"type": "array", "items": {"type": "string"},
                      "description": "detectors that flagged at least one window of the span"},
        "attribution": {
            "type": "array",
            "description": "every model input feature's share of the span's normalised error, largest first; "
            "shares sum to 1",
            "items": {"type": "object", "properties": {"name": {"type": "string"}, "share": {"type": "number"}},
                      "required": ["name", "share"]},
        },
    },
    "required": ["episode_id", "detected_at", "detected_at_ns", "evidence_start", "first_step", "last_step",
                 "start_ns", "end_ns", "length", "num_snippets"],
}
STEP_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": STEP_SCHEMA_NAME,
    "description": "One scanned step. score/flagged belong to the snippet(s) ending at this step "
    "(null before the first snippet ends); in_span tells whether the step lies in a flagged span.",
    "type": "object",
    "properties": {
        "episode_id": {**_INT, "description": "episode id within the scanned log"},
        "step": {**_INT, "description": "step index within the recorded episode"},
        "score": {**_NUM, "description": "max combined score of snippets ending here"},
        "flagged": {"type": ["boolean", "null"], "description": "a snippet ending here is flagged"},
        "in_span": {"type": "boolean", "description": "the step lies inside a merged flagged span"},
    },
    "required": ["episode_id", "step", "score", "flagged", "in_span"],
}
#: Foxglove's published ``foxglove.Log`` JSON schema (the six fields of foxglove-sdk 0.30's
#: ``Log``). Foxglove's JSON encoding writes a time as ``{sec, nsec}`` and an enum as its integer.
LOG_SCHEMA: dict[str, Any] = {
    "title": LOG_SCHEMA_NAME,
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
            },
            "description": "Timestamp of log message",
        },
        "level": {
            "title": "foxglove.LogLevel",
            "description": "Log level",
            "oneOf": [
                {"title": "UNKNOWN", "const": 0, "description": "Unknown log level"},
                {"title": "DEBUG", "const": 1, "description": "Debug log level"},
                {"title": "INFO", "const": 2, "description": "Info log level"},
                {"title": "WARNING", "const": 3, "description": "Warning log level"},
                {"title": "ERROR", "const": 4, "description": "Error log level"},
                {"title": "FATAL", "const": 5, "description": "Fatal log level"},
            ],
        },
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}
#: What the ``/oodd/snippets`` channel's metadata repeats of the ``oodd`` record, so that a
#: sidecar cut before its end (no record, no summary) still says what it is and what it scanned.
CHANNEL_METADATA_KEYS = (
    "sidecar_format_version", "software_version", "input_file", "input_path", "input_sha256",
    "artifact_sha256", "snippet_len", "context_len", "detectors", "feature_names",
)


# ---------------------------------------------------------------------------------------- write
def sidecar_path(log_path: str | os.PathLike[str]) -> str:
    """The default sidecar name of a log: ``run.mcap`` -> ``run.oodd.mcap`` (same folder)."""
    p = os.fspath(log_path)
    base = p[: -len(".mcap")] if p.endswith(".mcap") else p
    return base + ".oodd.mcap"


def _num(x: Any) -> float | None:
    """A float for JSON, None where not finite (JSON has no NaN / Infinity)."""
    x = float(x)
    return x if math.isfinite(x) else None


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


_JSON_BOOL = ("false", "true")
_SNIPPET_JSON = (
    '{"episode_id":%d,"first_step":%d,"last_step":%d,"first_log_time_ns":%d,"last_log_time_ns":%d,'
    '"errors":[%s],"verdicts":[%s],"scores":[%s],"flagged":%s,"score":%s,"feature_errors":[%s]}'
)
_STEP_JSON = '{"episode_id":%d,"step":%d,"score":%s,"flagged":%s,"in_span":%s}'


def _json_numbers(a: Any) -> list[str]:
    """Every value of ``a`` (flattened) as JSON text, exactly as ``_dumps`` writes ``_num(v)``:
    ``float.__repr__`` for finite values, ``null`` for NaN and infinities."""
    a = np.asarray(a, dtype=np.float64).ravel()
    out = list(map(float.__repr__, a.tolist()))
    bad = ~np.isfinite(a)
    if bad.any():
        for i in np.flatnonzero(bad).tolist():
            out[i] = "null"
    return out


def _check_episode(scan: FileScan, ep: EpisodeScan) -> None:
    """Shapes the writer relies on; a mismatch is a bug in whoever built the scan."""
    s, m = ep.num_snippets, len(scan.detector_names)
    for name in ("errors", "verdicts", "scores"):
        a = getattr(ep, name)
        if np.shape(a) != (s, m):
            raise ValueError(f"{scan.path}: episode {ep.episode_id}: {name} has shape {np.shape(a)}, expected {(s, m)}")
    for name in ("flagged", "score"):
        if np.shape(getattr(ep, name)) != (s,):
            raise ValueError(f"{scan.path}: episode {ep.episode_id}: {name} has shape {np.shape(getattr(ep, name))}")
    if ep.feature_errors is not None and np.shape(ep.feature_errors) != (s, len(scan.feature_names)):
        raise ValueError(f"{scan.path}: episode {ep.episode_id}: feature_errors has shape {np.shape(ep.feature_errors)}, "
                         f"expected {(s, len(scan.feature_names))}")
    n_obs = len(ep.log_times_ns)
    if s and (
        ep.snippet_start.min() < ep.first_step or ep.snippet_start.max() + scan.snippet_len > ep.first_step + n_obs
    ):
        raise ValueError(f"{scan.path}: episode {ep.episode_id}: a snippet lies outside its {n_obs} observations")


def event_text(sp: Span) -> str:
    """The one-line alarm text of ``/oodd/events`` and the Rerun detections."""
    dets = ", ".join(sp.detectors) or "none named"
    return (
        f"OOD alarm at step {sp.detected_at} (episode {sp.episode_id}): evidence from step {sp.evidence_start}, "
        f"peak {sp.peak_score:.4g}, detectors {dets}; span steps {sp.first_step}-{sp.last_step} "
        f"({sp.duration_steps} steps, {sp.duration_s:.3f} s, {sp.num_snippets} flagged snippets)"
    )


def _episode_records(scan: FileScan, ep: EpisodeScan, with_steps: bool) -> list[tuple[int, str, bytes]]:
    """(log_time_ns, topic, payload) of one episode's messages."""
    out: list[tuple[int, str, bytes]] = []
    times = np.asarray(ep.log_times_ns, dtype=np.int64)
    delta = scan.snippet_len
    names = scan.detector_names
    starts = np.asarray(ep.snippet_start, dtype=np.int64)
    lasts = starts + delta - 1
    # The messages are what _dumps gives for the documented dicts (tests/test_annotations.py checks
    # it byte for byte), built from templates: json.dumps per message was most of a scan's writing.
    m = len(names)
    errs = _json_numbers(ep.errors)
    scores = _json_numbers(ep.scores)
    score = _json_numbers(ep.score)
    verdict_text = [_JSON_BOOL[v] for v in np.asarray(ep.verdicts, dtype=bool).ravel().tolist()]
    flag_text = [_JSON_BOOL[v] for v in np.asarray(ep.flagged, dtype=bool).tolist()]
    t_first = times[starts - ep.first_step].tolist()
    t_last = times[lasts - ep.first_step].tolist()
    eid = int(ep.episode_id)
    nf = len(scan.feature_names)
    if ep.feature_errors is None:
        feats = ["null"] * (len(starts) * nf)
    else:
        feats = _json_numbers(ep.feature_errors)
    for k, (a, b) in enumerate(zip(starts.tolist(), lasts.tolist(), strict=True)):
        j = k * m
        f = k * nf
        data = _SNIPPET_JSON % (
            eid, a, b, t_first[k], t_last[k], ",".join(errs[j : j + m]), ",".join(verdict_text[j : j + m]),
            ",".join(scores[j : j + m]), flag_text[k], score[k], ",".join(feats[f : f + nf]),
        )
        out.append((t_first[k], SNIPPET_TOPIC, data.encode()))
    flagged = np.asarray(ep.flagged, dtype=bool)
    for sp in ep.spans:
        # both stamped at the alarm: the earliest moment the data showed it, never the evidence start
        at = int(sp.detected_at_ns)
        out.append((at, SPAN_TOPIC, _dumps(sp.to_dict())))
        log_msg = {
            "timestamp": {"sec": at // 1_000_000_000, "nsec": at % 1_000_000_000},
            "level": LOG_LEVEL_WARNING,
            "message": event_text(sp),
            "name": _LOG_NAME,
            "file": os.path.basename(scan.path),
            "line": 0,
        }
        out.append((at, EVENT_TOPIC, _dumps(log_msg)))
    if with_steps:
        n_obs = len(times)
        step_score = np.full(n_obs, -np.inf)
        has = np.zeros(n_obs, dtype=bool)
        step_flag = np.zeros(n_obs, dtype=bool)
        idx = lasts - ep.first_step
        # max / any over snippets ending at the same step (only one each with stride 1)
        np.maximum.at(step_score, idx, np.where(np.isnan(ep.score), -np.inf, ep.score))
        np.logical_or.at(step_flag, idx, flagged)
        has[idx] = True
        in_span = np.zeros(n_obs, dtype=bool)
        for sp in ep.spans:
            in_span[sp.first_step - ep.first_step : sp.last_step - ep.first_step + 1] = True
        score_text = _json_numbers(step_score)
        flag_step = step_flag.tolist()
        span_text = [_JSON_BOOL[v] for v in in_span.tolist()]
        first = int(ep.first_step)
        for i, (t, h) in enumerate(zip(times.tolist(), has.tolist(), strict=True)):
            data = _STEP_JSON % (eid, first + i, score_text[i] if h else "null",
                                 _JSON_BOOL[flag_step[i]] if h else "null", span_text[i])
            out.append((t, STEP_TOPIC, data.encode()))
    return out


def _metadata(scan: FileScan, extra: Mapping[str, Any] | None, counts: Mapping[str, int] | None) -> dict[str, str]:
    """The ``oodd`` record. Without ``counts`` only what is known before the first episode
    (``complete`` is then ``"false"``)."""
    from oodd_logs import __version__

    masks = np.asarray(scan.masks, dtype=bool).reshape(len(scan.detector_names), -1)
    md = {
        "sidecar_format_version": SIDECAR_FORMAT_VERSION,
        "software_version": __version__,
        "input_file": os.path.basename(scan.path),
        "input_path": scan.path,
        "input_sha256": scan.input_sha256,
        "artifact_sha256": scan.artifact_sha256,
        "threshold_method": scan.threshold_method,
        "alarm_rule": scan.alarm_rule,
        "snippet_len": str(int(scan.snippet_len)),
        "context_len": str(int(scan.context_len)),
        "detectors": json.dumps(list(scan.detector_names)),
        # one string per detector, one character per snippet position, "1" = masked
        "masks": json.dumps(["".join("1" if b else "0" for b in row) for row in masks]),
        "intervals": json.dumps([[[_num(lo), _num(hi)] for lo, hi in ivs] for ivs in scan.intervals], allow_nan=False),
        "thresholds": json.dumps([_num(t) for t in scan.thresholds], allow_nan=False),
        "observation_names": json.dumps(list(scan.observation_names)),
        "action_names": json.dumps(list(scan.action_names)),
        "feature_names": json.dumps(list(scan.feature_names)),
        "complete": "false",
    }
    if counts is not None:
        md.update(
            complete="true",
            unscanned=json.dumps([{"episode_id": int(e), "num_observations": int(n)} for e, n in scan.unscanned]),
            warnings=json.dumps(list(scan.warnings)),
            damaged="true" if scan.damaged else "false",
            **{k: str(int(v)) for k, v in counts.items()},
        )
    # The caller's entries win: the scan knows things this module cannot (artifact path, options).
    md.update({str(k): str(v) for k, v in (extra or {}).items()})
    return md


class SidecarWriter:
    """Writes a sidecar as a scan streams; a :class:`oodd_logs.scan.core.ScanSink`.

    Lifecycle: ``begin_file(scan)`` (opens a temporary file next to ``path``; the channels, the
    ``/oodd/snippets`` one carrying what is being scanned in its metadata),
    ``add_episode(scan, episode)`` per scanned episode (its messages, in log-time order),
    ``finish_file(scan)`` (the one ``oodd`` record with the counts, unscanned episodes and
    warnings; then footer and rename), or ``abort()`` (close and remove the temporary file).

    Args:
        path: output file, conventionally :func:`sidecar_path` of the log. Must not be the log.
        metadata: extra entries for the ``oodd`` record (values are turned into strings; they
            override computed entries of the same name).
        steps: also write :data:`STEP_TOPIC` (one small message per scanned step).
        chunk_size: MCAP chunk size, bytes.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        metadata: Mapping[str, Any] | None = None,
        steps: bool = True,
        chunk_size: int = 1 << 20,
    ) -> None:
        self.path = os.fspath(path)
        self.metadata = dict(metadata or {})
        self.steps = steps
        self.chunk_size = chunk_size
        self._stream: Any = None
        self._writer: Any = None
        self._tmp: str | None = None
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._counts = {"num_episodes": 0, "num_snippets": 0, "num_flagged": 0, "num_spans": 0}

    def begin_file(self, scan: FileScan) -> None:
        from oodd_logs import __version__
        from oodd_logs.io.mcapwrite import ChunkedWriter  # mcap's Writer's bytes, built faster

        if self._writer is not None:
            raise RuntimeError("begin_file() twice; a SidecarWriter writes one file")
        out = self.path
        if scan.path and os.path.exists(out) and os.path.exists(scan.path) and os.path.samefile(out, scan.path):
            raise ConfigError(f"{out}: is the scanned log itself; a sidecar never overwrites its log")
        folder = os.path.dirname(os.path.abspath(out))
        if not os.path.isdir(folder):
            raise ConfigError(f"{out}: folder {folder} does not exist")
        fd, self._tmp = temp_beside(out, hidden=True)
        self._stream = os.fdopen(fd, "wb")
        w = self._writer = ChunkedWriter(self._stream, chunk_size=self.chunk_size, library=f"oodd-logs {__version__}")
        # The one `oodd` record is written at the end; the first channel's metadata says what is
        # scanned, so a sidecar cut before its end still tells what it is.
        opening = _metadata(scan, self.metadata, None)
        topics = [(SNIPPET_TOPIC, SNIPPET_SCHEMA), (SPAN_TOPIC, SPAN_SCHEMA), (EVENT_TOPIC, LOG_SCHEMA)]
        if self.steps:
            topics.append((STEP_TOPIC, STEP_SCHEMA))
        for topic, schema in topics:
            sid = w.register_schema(name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode())
            md = {k: opening[k] for k in CHANNEL_METADATA_KEYS} if topic == SNIPPET_TOPIC else None
            self._channels[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid, metadata=md)
        self._seq = dict.fromkeys(self._channels, 0)

    def add_episode(self, scan: FileScan, episode: EpisodeScan) -> None:
        if self._writer is None:
            raise RuntimeError("add_episode() before begin_file()")
        _check_episode(scan, episode)
        records = _episode_records(scan, episode, self.steps)
        # Stable sort: each topic in time order; ties keep snippet / span / event order. Episodes
        # arrive in the order the log completes them, which is time order for a sequential log;
        # the chunk index covers the rest.
        records.sort(key=lambda r: r[0])
        for t, topic, data in records:
            ch = self._channels[topic]
            self._writer.add_message(channel_id=ch, log_time=t, data=data, publish_time=t, sequence=self._seq[topic])
            self._seq[topic] += 1
        c = self._counts
        c["num_episodes"] += 1
        c["num_snippets"] += episode.num_snippets
        c["num_flagged"] += int(np.count_nonzero(episode.flagged))
        c["num_spans"] += len(episode.spans)

    def finish_file(self, scan: FileScan) -> str:
        """Write the ``oodd`` record and the footer, rename into place; returns the path."""
        if self._writer is None or self._tmp is None:
            raise RuntimeError("finish_file() before begin_file()")
        try:
            self._writer.add_metadata(SIDECAR_METADATA, _metadata(scan, self.metadata, self._counts))
            self._writer.finish()
            self._stream.close()
            os.replace(self._tmp, self.path)
        except BaseException:
            self.abort()
            raise
        self._tmp = None
        return self.path

    def abort(self) -> None:
        """Close without finishing and remove the temporary file (nothing is left behind)."""
        if self._stream is not None and not self._stream.closed:
            self._stream.close()
        if self._tmp is not None and os.path.exists(self._tmp):
            os.remove(self._tmp)
        self._tmp = None


def write_sidecar(
    scan: FileScan,
    path: str | os.PathLike[str],
    *,
    metadata: Mapping[str, Any] | None = None,
    steps: bool = True,
    chunk_size: int = 1 << 20,
) -> str:
    """Write a whole scan's annotations as a sidecar MCAP, atomically (see :class:`SidecarWriter`).

    The file is written under a temporary name in the target folder and renamed into place when
    complete; on any error the temporary file is removed and nothing is left behind.

    Args:
        scan: the scan result, with its episodes' arrays.
        path: output file, conventionally :func:`sidecar_path` of the log. Must not be the log.
        metadata: extra entries for the ``oodd`` metadata record.
        steps: also write :data:`STEP_TOPIC`.
        chunk_size: MCAP chunk size, bytes.

    Returns:
        The path written.
    """
    w = SidecarWriter(path, metadata=metadata, steps=steps, chunk_size=chunk_size)
    try:
        w.begin_file(scan)
        for ep in scan.episodes:
            w.add_episode(scan, ep)
    except BaseException:
        w.abort()
        raise
    return w.finish_file(scan)


# ----------------------------------------------------------------------------------------- read
@dataclass
class SidecarData:
    """A sidecar read back.

    Attributes:
        path: the sidecar file.
        metadata: its ``oodd`` record (string values).
        detector_names: ``M`` names, the column order of the per-detector arrays.
        episode_id, first_step, last_step: ``(S,)`` int64, per snippet.
        first_log_time_ns, last_log_time_ns: ``(S,)`` int64, ns.
        errors, scores: ``(S, M)`` float64 (NaN where the file holds null).
        verdicts: ``(S, M)`` bool.
        flagged: ``(S,)`` bool; score: ``(S,)`` float64.
        feature_names: the model's input features (metadata ``feature_names``), the column order
            of ``feature_errors``; empty in sidecars written before they were recorded.
        feature_errors: ``(S, len(feature_names))`` float64 normalised per-feature errors (NaN
            where the file holds null or has none).
        spans: merged flagged spans, in file order, each with its ``attribution``.
        span_detectors: per span, the detectors that flagged inside it.
        num_events: ``foxglove.Log`` messages read.
        topics: message count per topic.
        warnings: what was wrong with the file and what was salvaged.
        damaged: the file was cut or had a corrupt record.
        damage: the file-level counts (cut, corrupt chunks, damaged records), as every reader reports them.
    """

    path: str
    metadata: dict[str, str]
    detector_names: list[str]
    episode_id: np.ndarray
    first_step: np.ndarray
    last_step: np.ndarray
    first_log_time_ns: np.ndarray
    last_log_time_ns: np.ndarray
    errors: np.ndarray
    verdicts: np.ndarray
    scores: np.ndarray
    flagged: np.ndarray
    score: np.ndarray
    spans: list[Span] = field(default_factory=list)
    span_detectors: list[list[str]] = field(default_factory=list)
    feature_names: list[str] = field(default_factory=list)
    feature_errors: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    num_events: int = 0
    topics: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    damaged: bool = False
    damage: Damage | None = None

    @property
    def num_snippets(self) -> int:
        return int(len(self.first_step))

    def _json(self, key: str, default: Any) -> Any:
        raw = self.metadata.get(key)
        if raw is None:
            return default
        try:
            return _loads(raw)
        except ValueError:
            raise LogFormatError(f"{self.path}: metadata entry {key!r} is not valid JSON") from None

    def _parsed(self, key: str, parse: Callable[[Any], Any]) -> Any:
        """``parse`` of metadata entry ``key`` (a JSON list, default empty); LogFormatError naming
        the file when the entry's values are not what ``parse`` takes."""
        try:
            return parse(self._json(key, []))
        except (KeyError, TypeError, ValueError, OverflowError, AttributeError) as exc:
            raise LogFormatError(f"{self.path}: metadata entry {key!r} is malformed ({type(exc).__name__}: {exc})") from None

    @property
    def intervals(self) -> list[list[tuple[float, float]]]:
        """Per detector, its OOD intervals ``(lo, hi)``; null bounds read back as -inf / +inf."""
        return self._parsed("intervals", lambda doc: [
            [(-math.inf if lo is None else float(lo), math.inf if hi is None else float(hi)) for lo, hi in _list(ivs)]
            for ivs in _list(doc)
        ])

    @property
    def thresholds(self) -> list[float]:
        return self._parsed("thresholds", lambda doc: [math.inf if t is None else float(t) for t in _list(doc)])

    @property
    def unscanned(self) -> list[tuple[int, int]]:
        """``(episode_id, num_observations)`` of episodes too short to scan."""
        return self._parsed("unscanned", lambda doc: [(_int(u["episode_id"]), _int(u["num_observations"])) for u in _list(doc)])


def _nan(x: Any) -> float:
    if x is None:
        return math.nan
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise TypeError(f"{_short(x)} is not a number")
    try:
        return float(x)
    except OverflowError:
        return math.inf if x > 0 else -math.inf


def _int(x: Any) -> int:
    """A JSON integer within int64 (a sidecar's ids, steps and times); TypeError / ValueError else."""
    if isinstance(x, bool) or not isinstance(x, int):
        raise TypeError(f"{_short(x)} is not an integer")
    if not -(1 << 63) <= x < 1 << 63:
        raise ValueError(f"{_short(x)} is out of range")
    return x


def _list(x: Any) -> list[Any]:
    if not isinstance(x, list):
        raise TypeError(f"{_short(x)} is not a list")
    return x


def _short(x: Any) -> str:
    text = repr(x)
    return text if len(text) <= 30 else text[:27] + "..."


def _loads(data: Any) -> Any:
    """``json.loads``; too deep a nesting is a ValueError like any other bad JSON."""
    try:
        return json.loads(data)
    except RecursionError:
        raise ValueError("JSON nested too deeply") from None


_SNIPPET_INTS = ("episode_id", "first_step", "last_step", "first_log_time_ns", "last_log_time_ns")


def _snippet_row(s: Any, m_det: int, n_feat: int = 0) -> tuple[Any, ...]:
    """One ``/oodd/snippets`` message as checked values (ints, per-detector lists, flags, score,
    per-feature errors: all NaN when the message has none)."""
    if not isinstance(s, dict):
        raise TypeError(f"a JSON {type(s).__name__}, not an object")
    ints = tuple(_int(s.get(k, 0)) for k in _SNIPPET_INTS)
    errors, verdicts, scores = _list(s["errors"]), _list(s["verdicts"]), _list(s["scores"])
    if not (len(errors) == len(verdicts) == len(scores) == m_det):
        raise ValueError(f"per-detector arrays do not have {m_det} entries")
    if not all(isinstance(v, (bool, int)) for v in verdicts) or not isinstance(s.get("flagged", False), (bool, int)):
        raise TypeError("a verdict is not true or false")
    feats = s.get("feature_errors")
    if feats is None:
        feats = [None] * n_feat
    elif len(_list(feats)) != n_feat:
        raise ValueError(f"feature_errors do not have {n_feat} entries")
    return (*ints, [_nan(v) for v in errors], [bool(v) for v in verdicts], [_nan(v) for v in scores],
            bool(s.get("flagged", False)), _nan(s.get("score")), [_nan(v) for v in feats])


def _name_list(path: str, md: Mapping[str, str], key: str) -> list[str]:
    """Metadata entry ``key`` as a list of names (empty when absent); a one-line error otherwise."""
    try:
        names = _list(_loads(md.get(key, "[]")))
        if all(isinstance(n, str) for n in names):
            return names
    except (TypeError, ValueError):
        pass
    raise LogFormatError(f"{path}: metadata entry '{key}' is not a JSON list of names")


def read_sidecar(path: str | os.PathLike[str]) -> SidecarData:
    """Read a sidecar written by :func:`write_sidecar`.

    A damaged file (cut, or a corrupt chunk) is read as far as it goes; ``warnings`` says what
    was salvaged. Raises :class:`~oodd_logs.errors.LogFormatError` naming the file when it is
    missing, not MCAP, or not an oodd-logs sidecar.
    """
    from oodd_logs.io.mcapread import check_mcap_file, walk

    p = os.fspath(path)
    check_mcap_file(p, "a sidecar MCAP file")
    damage = Damage(p)  # its warnings are the sidecar's: the walk's damage first, then the content's
    md: dict[str, str] | None = None
    topic_of: dict[int, str] = {}
    topics: dict[str, int] = {}
    snippets: list[dict[str, Any]] = []
    span_msgs: list[dict[str, Any]] = []
    num_events = 0
    opening: dict[str, str] | None = None  # what the snippet channel says; stands in for a missing record
    for kind, rec in walk(p, damage):
        if kind == "message":
            cid, log_time, data = rec
            topic = topic_of.get(cid)
            if topic is None:
                continue
            topics[topic] += 1
            if topic not in (SNIPPET_TOPIC, SPAN_TOPIC, EVENT_TOPIC):
                continue
            try:
                m = _loads(data)
            except ValueError:
                damage.warn(f"a {topic} message at log time {log_time} is not JSON; skipped")
                continue
            if topic == SNIPPET_TOPIC:
                snippets.append(m)
            elif topic == SPAN_TOPIC:
                span_msgs.append(m)
            else:
                num_events += 1
        elif kind == "metadata" and rec[0] == SIDECAR_METADATA:
            md = {**(md or {}), **rec[1]}
        elif kind == "channel":
            topic_of[rec.id] = rec.topic
            topics.setdefault(rec.topic, 0)
            if rec.topic == SNIPPET_TOPIC and "sidecar_format_version" in rec.metadata:
                opening = dict(rec.metadata)
            if rec.topic.startswith("/oodd/") and rec.message_encoding != "json":
                raise LogFormatError(f"{p}: topic {rec.topic!r} has encoding {rec.message_encoding!r}, expected 'json'")
    damaged = damage.damaged
    warnings = damage.warnings

    if md is None and opening is not None:
        # cut before its end: the record is missing, the channel still says what was scanned
        md = {**opening, "complete": "false"}
    if md is None:
        found = ", ".join(sorted(topics)) or "none"
        hint = ""
        if EPISODE_TOPIC in topics:
            hint = f" (this looks like an episode log; its sidecar would be {sidecar_path(p)})"
        raise LogFormatError(
            f"{p}: not an oodd-logs sidecar (no {SIDECAR_METADATA!r} metadata record); topics in file: {found}{hint}"
        )
    version = md.get("sidecar_format_version", "")
    if version != SIDECAR_FORMAT_VERSION:
        raise LogFormatError(
            f"{p}: sidecar format version {version!r}; this oodd-logs reads {SIDECAR_FORMAT_VERSION!r}"
        )
    names = _name_list(p, md, "detectors")
    m_det = len(names)
    feature_names = _name_list(p, md, "feature_names")
    n_feat = len(feature_names)

    rows: list[tuple[Any, ...]] = []
    for s in snippets:
        try:
            rows.append(_snippet_row(s, m_det, n_feat))
        except (KeyError, TypeError, ValueError) as exc:
            warnings.append(f"{p}: a snippet message is malformed ({exc!r}); skipped")
    n = len(rows)

    def col(i: int, dtype: Any) -> np.ndarray:
        return np.array([r[i] for r in rows], dtype=dtype).reshape(n)

    spans: list[Span] = []
    span_dets: list[list[str]] = []
    for m in span_msgs:
        try:
            if not isinstance(m, dict):
                raise TypeError(f"a JSON {type(m).__name__}, not an object")
            dets = _list(m.get("detectors", []))
            if not all(isinstance(d, str) for d in dets):
                raise TypeError("a detector name is not a string")
            rule = m.get("rule", "any-detector")
            if not isinstance(rule, str):
                raise TypeError("the rule is not a string")
            attribution = []
            for a in _list(m.get("attribution", [])):
                if not isinstance(a, dict) or not isinstance(a.get("name"), str):
                    raise TypeError("an attribution entry is not a {name, share} object")
                attribution.append((a["name"], _nan(a.get("share"))))
            span = Span(
                episode_id=_int(m["episode_id"]),
                first_step=_int(m["first_step"]),
                last_step=_int(m["last_step"]),
                start_ns=_int(m["start_ns"]),
                end_ns=_int(m["end_ns"]),
                num_snippets=_int(m["num_snippets"]),
                peak_score=_nan(m.get("peak_score")),
                detected_at=_int(m["detected_at"]),
                detected_at_ns=_int(m["detected_at_ns"]),
                detectors=tuple(dets),
                rule=rule,
                attribution=tuple(attribution),
            )
            spans.append(span)
            span_dets.append(list(dets))
        except (KeyError, TypeError, ValueError) as exc:
            warnings.append(f"{p}: a span message is malformed ({exc!r}); skipped")
    if damaged:
        expected = md.get("num_snippets")
        warnings.append(f"{p}: salvaged {n} of {expected or '?'} snippets and {len(spans)} spans")
    return SidecarData(
        path=p,
        metadata=md,
        detector_names=names,
        episode_id=col(0, np.int64),
        first_step=col(1, np.int64),
        last_step=col(2, np.int64),
        first_log_time_ns=col(3, np.int64),
        last_log_time_ns=col(4, np.int64),
        errors=np.array([r[5] for r in rows], dtype=np.float64).reshape(n, m_det),
        verdicts=np.array([r[6] for r in rows], dtype=bool).reshape(n, m_det),
        scores=np.array([r[7] for r in rows], dtype=np.float64).reshape(n, m_det),
        flagged=col(8, bool),
        score=col(9, np.float64),
        spans=spans,
        span_detectors=span_dets,
        feature_names=[str(n) for n in feature_names],
        feature_errors=np.array([r[10] for r in rows], dtype=np.float64).reshape(n, n_feat),
        num_events=num_events,
        topics=topics,
        warnings=warnings,
        damaged=damaged,
        damage=damage,
    )


def read_sidecar_metadata(path: str | os.PathLike[str]) -> tuple[dict[str, str], dict[str, int]]:
    """A finished sidecar's ``oodd`` record and its message count per topic, from the MCAP
    summary section alone (no message is decoded): what a scan needs to tell whether a sidecar
    is up to date, in milliseconds however large the sidecar.

    Returns:
        ``(metadata, topic_counts)``: the ``oodd`` record, and messages per topic from the
        summary statistics.

    Raises:
        LogFormatError: naming the file, when it is missing, not MCAP, has no readable summary
            (a cut or unfinished file) or no ``oodd`` record.
    """
    from oodd_logs.io.mcapread import check_mcap_file, read_summary

    p = os.fspath(path)
    check_mcap_file(p, "a sidecar MCAP file")
    md: dict[str, str] | None = None
    counts: dict[str, int] = {}
    try:
        summary = read_summary(p)
        per_channel = summary.message_counts or {}
        for cid, ch in summary.channels.items():
            counts[ch.topic] = counts.get(ch.topic, 0) + int(per_channel.get(cid, 0))
        for rec in summary.metadata(SIDECAR_METADATA):
            md = {**(md or {}), **rec}
    except (ValueError, OSError) as exc:
        raise LogFormatError(f"{p}: cannot read the sidecar's summary: {exc}") from None
    if md is None:
        raise LogFormatError(f"{p}: not an oodd-logs sidecar (no {SIDECAR_METADATA!r} metadata record)")
    return md, counts


def summarize_sidecar(path: str | os.PathLike[str]) -> dict[str, Any]:
    """What ``oodd-logs annotations`` prints: a sidecar's run parameters and spans, JSON-ready."""
    sc = read_sidecar(path)
    md = sc.metadata

    def as_int(key: str) -> int | None:
        try:
            return int(md[key])
        except (KeyError, ValueError):
            return None

    return {
        "file": sc.path,
        "input_file": md.get("input_file", ""),
        "input_sha256": md.get("input_sha256", ""),
        "artifact_sha256": md.get("artifact_sha256", ""),
        "software_version": md.get("software_version", ""),
        "threshold_method": md.get("threshold_method", ""),
        "alarm_rule": md.get("alarm_rule", "any-detector"),
        "snippet_len": as_int("snippet_len"),
        "context_len": as_int("context_len"),
        "detectors": sc.detector_names,
        "feature_names": sc.feature_names,
        "episodes": int(len(np.unique(sc.episode_id))),
        "snippets": sc.num_snippets,
        "flagged_snippets": int(np.count_nonzero(sc.flagged)),
        "spans": [s.to_dict() for s in sc.spans],
        "unscanned": [{"episode_id": e, "num_observations": k} for e, k in sc.unscanned],
        "warnings": sc.warnings,
        "damaged": sc.damaged,
    }
