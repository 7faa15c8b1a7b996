"""Stream a scan to the Rerun viewer: error timelines, OOD intervals, verdicts, observations.

This is the only module that imports ``rerun``. Library code takes an explicit
:class:`rerun.RecordingStream`; where the data goes (an ``.rrd`` file, a spawned viewer, a running
viewer) is the caller's choice, parsed from one string by :func:`open_recording`. Every timeline
goes out in one ``send_columns`` call per entity.

Two timelines: ``step`` (the recorded-episode step index, a sequence) and ``message_log_time``
(the log's MCAP log time, a timestamp), so the views line up with the log in either unit. The
second is named as Rerun's own MCAP importer names it (``rerun run.mcap``, ``rerun mcap
convert``), so the log imported by Rerun and this recording share one time axis; the recording
id (:func:`recording_id`) is a function of the log's bytes, so an import given the same id and
application id (``rerun mcap convert run.mcap --application-id oodd-logs --recording-id ID``)
merges with this recording in the viewer. :func:`log_source_topics` sends the log's own numeric
fields into the recording itself, at ``<topic>/<field>`` on the log-time timeline. Rerun's
automatic wall-clock ``log_time`` and ``log_tick`` are switched off on the streams
:func:`open_recording` makes; :func:`log_scan` only sends columns and static data.

**Snippet-level values (errors, scores, verdicts) sit at the snippet's last step**: that is the
first moment an online detector could have known them. So does each span's alarm: its text entry
sits at ``detected_at``, the last step of its first flagged window; the ``verdict/alarm`` lane
shades the steps its evidence covers, the part before ``detected_at`` in its own state.

Entity layout (``<log>`` is the log's file name without ``.mcap``, made path-safe; M detectors)::

    /oodd/<log>/summary                       scan parameters (markdown, static), and what the
                                              episode budget left out
    /oodd/<log>/recording_budget              TextLog where the episode budget starts to leave
                                              episodes out (very long logs only)
    /oodd/<log>/episode_<id>/observations     (n + 1, F): one series per observation feature
    /oodd/<log>/episode_<id>/actions          (n, A): one series per action component, step-after
    /oodd/<log>/episode_<id>/score            combined score (max over detectors)
    /oodd/<log>/episode_<id>/flagged          combined verdict, 0/1, step-after
    /oodd/<log>/episode_<id>/errors           (S, M): one series per detector, "<det> error"
    /oodd/<log>/episode_<id>/bounds           (2, K): every detector's finite OOD interval ends,
                                              constant lines, "<det> OOD interval <i> start|end"
    /oodd/<log>/episode_<id>/verdict/ood      StateChange, M + 1 lanes: "combined", then each
                                              detector; states "<lane>: ID" / "<lane>: OOD"
    /oodd/<log>/episode_<id>/verdict/ground_truth  normal / perturbed, only when the log has ground truth
    /oodd/<log>/episode_<id>/verdict/alarm    StateChange: none / evidence (not yet known) / raised,
                                              over each span, raised from its detected_at
    /oodd/<log>/episode_<id>/detections       TextLog at each span's detected_at, with the
                                              features that drove it ("driven by: ...")
    /oodd/<log>/episode_<id>/feature_errors   (S, V), flagged episodes only: each state variable's
                                              error over its nominal level, "<name> (error / nominal)"
    <topic>/<field>                           with log_source_topics: the log's numeric fields

**An episode costs the same few chunks whatever M is** (at most 21: a static style chunk and
one data chunk per entity, none of a detector's own): the ``.rrd`` footer keeps a manifest row
per chunk until the file closes, so per-detector entities made the memory and the write time of
a many-episode scan grow with M (benchmarks/results/scan_speed.md, section (c)). The default
blueprint picks one detector out of the shared entities with ``visible_series`` overrides.

**A file logs at most** :data:`MAX_DETAILED_EPISODES` **episodes**: past about 70,000 chunks
the footer cannot be read back. :class:`RerunSink` logs a file's first episodes (two thirds of
that budget) whatever they hold, then only episodes with a flagged snippet, then nothing; the file's summary says what was
left out and :attr:`RerunSink.warnings` carries it to the scan's result. The sidecar has every
episode.
"""

from __future__ import annotations

import math
import os
import re
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from oodd_logs.errors import ConfigError
from oodd_logs.scan.results import EpisodeScan, FileScan

if TYPE_CHECKING:
    import rerun as rr
    import rerun.blueprint as rrb

__all__ = [
    "APPLICATION_ID",
    "ROOT",
    "STEP_TIMELINE",
    "LOG_TIME_TIMELINE",
    "log_source_topics",
    "open_recording",
    "finish_recording",
    "discard_recording",
    "recording",
    "parse_target",
    "recording_id",
    "recording_id_for",
    "file_entity",
    "episode_entity",
    "COMBINED_LANE",
    "verdict_lane_names",
    "log_scan",
    "RerunSink",
    "MAX_DETAILED_EPISODES",
    "scan_blueprint",
]

APPLICATION_ID = "oodd-logs"
ROOT = "/oodd"
STEP_TIMELINE = "step"
#: Rerun's MCAP importer's name for a message's log time; the log's clock in this recording too.
LOG_TIME_TIMELINE = "message_log_time"
#: Numeric arrays wider than this are left out of :func:`log_source_topics` (images, point clouds).
MAX_SOURCE_VALUES = 64
#: Episodes laid out as their own tab in the default blueprint (flagged ones first); the rest
#: are in the recording and one click away in the streams panel. A tab per episode of a
#: thousand-episode file would make the viewer crawl.
MAX_EPISODE_TABS = 12

#: Episodes one file may log in detail (:class:`RerunSink`); the rest are counted in the
#: summary. An ``.rrd`` whose footer lists too many chunks cannot be read back (RrdReader and
#: ``rerun rrd verify``: "TooManyTables"); this budget stays clear of that limit in the worst
#: case, every episode with ground truth, detections, the alarm lane and per-variable errors (21 chunks an episode;
#: ``python -m benchmarks.speed.rerun_budget``, benchmarks/results/scan_speed.md, "The footer's limit and the episode budget").
#: The budget is per scanned file (``oodd-logs scan`` writes one recording per file); a sink
#: that streams several files into one recording allows this many for each of them.
MAX_DETAILED_EPISODES = 3000
#: Share of the budget logged unconditionally; the rest is kept for flagged episodes, so a
#: perturbation late in a long log still reaches the viewer.
_FULL_SHARE = 2 / 3
#: Left-out flagged episodes named one by one in the summary; the others are counted.
_LIST_LEFT_OUT = 20

#: The first lane of ``<episode>/verdict/ood``: the combined verdict (any detector).
COMBINED_LANE = "combined"

_ID, _OOD = "ID", "OOD"
_NORMAL, _PERTURBED = "normal", "perturbed"
_GREEN, _RED, _GREY = 0x4CAF50FF, 0xE53935FF, 0x9E9E9EFF
_BOUND_COLOR = 0xFF9800FF
_AMBER = 0xFFC107FF


def _colors(*rgba: int) -> np.ndarray:
    """0xRRGGBBAA colours as uint32, so rerun cannot mistake 3 or 4 of them for one RGB(A)."""
    return np.asarray(rgba, dtype=np.uint32)


_TARGETS = "save:PATH.rrd, spawn, connect, connect:URL or none"


# ------------------------------------------------------------------------------ where data goes
def parse_target(target: str) -> tuple[str, str]:
    """``(kind, argument)`` of a viewer target: ``("save", PATH)``, ``("spawn", "")``,
    ``("connect", URL or "")`` or ``("none", "")``; a :class:`ConfigError` for anything else."""
    kind, _, arg = target.strip().partition(":")
    kind = kind.lower()
    if kind in ("none", "spawn") and not arg:
        return kind, ""
    if kind == "connect":
        return kind, arg
    if kind == "save":
        if not arg:
            raise ConfigError(f"viewer target {target!r}: save needs a file name (save:PATH.rrd)")
        return kind, arg
    raise ConfigError(f"viewer target {target!r}: expected {_TARGETS}")


#: Temporary files of ``save:`` recordings being written, by stream: ``(locked fd, path)``.
_PENDING: dict[int, tuple[int, str]] = {}


def _discard_temp(rec: rr.RecordingStream) -> None:
    """Close and remove the temporary ``.rrd`` of ``rec``, if it has one."""
    fd, tmp = _PENDING.pop(id(rec), (None, None))
    if tmp is not None and os.path.exists(tmp):
        os.remove(tmp)
    if fd is not None:
        os.close(fd)


def discard_recording(rec: rr.RecordingStream | None) -> None:
    """Close ``rec`` without finishing it; a ``save:`` target's partial file is removed."""
    if rec is None:
        return
    rec.disconnect()
    _discard_temp(rec)


def open_recording(
    target: str, application_id: str = APPLICATION_ID, recording_id: str | None = None
) -> rr.RecordingStream | None:
    """A recording stream sending where ``target`` says, or None for ``none``.

    Args:
        target: ``save:PATH.rrd`` (a file, written under a temporary name beside it, see
            :func:`oodd_logs.io.fileio.temp_beside`, until :func:`finish_recording` renames it), ``spawn`` (start a native viewer; needs a
            display), ``connect`` / ``connect:URL`` (a running viewer, default
            ``rerun+http://127.0.0.1:9876/proxy``), or ``none``.
        application_id: Rerun application id.
        recording_id: stable id, e.g. :func:`recording_id_for`; data sent under one id goes into
            one recording in the viewer, so re-running a scan does not pile up new recordings.

    Raises:
        ConfigError: the target is malformed, its file cannot be written (``PATH: cannot
            write: REASON``), or the viewer cannot be reached.
    """
    from oodd_logs.io.fileio import temp_beside

    kind, arg = parse_target(target)
    if kind == "none":
        return None
    fd = tmp = None
    if kind == "save":
        if os.path.isdir(arg):
            raise ConfigError(f"{arg}: cannot write: is a folder")
        fd, tmp = temp_beside(arg, hidden=True)  # locked while open: not a stale file to sweep
    import rerun as rr

    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    # The log's own clock is our log_time timeline; rerun's wall-clock one would clash by name.
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    if tmp is not None:
        _PENDING[id(rec)] = (fd, tmp)
    try:
        if kind == "save":
            rec.save(tmp)
        elif kind == "spawn":
            rec.spawn()
        else:
            rec.connect_grpc(arg or None)
    except (RuntimeError, OSError, ValueError) as exc:
        _discard_temp(rec)
        if kind == "save":
            raise ConfigError(f"{arg}: cannot write: {exc}") from None
        raise ConfigError(f"viewer target {target!r}: {exc}") from None
    return rec


def finish_recording(rec: rr.RecordingStream | None, target: str) -> None:
    """Flush and close ``rec``; for ``save:PATH`` rename the finished file into place."""
    if rec is None:
        return
    try:
        rec.flush()
        rec.disconnect()
        kind, arg = parse_target(target)
        if kind == "save":
            fd, tmp = _PENDING.pop(id(rec))
            try:
                os.replace(tmp, arg)
            except OSError as exc:
                _PENDING[id(rec)] = (fd, tmp)
                raise ConfigError(f"{arg}: cannot write: {exc.strerror or exc}") from None
            os.close(fd)
    finally:
        _discard_temp(rec)  # nothing left behind when the rename did not happen


@contextmanager
def recording(
    target: str, *, application_id: str = APPLICATION_ID, recording_id: str | None = None
) -> Iterator[rr.RecordingStream | None]:
    """:func:`open_recording` for a ``with`` block: finished on success; on an error the stream
    is closed and a partial ``.rrd`` removed."""
    rec = open_recording(target, application_id, recording_id)
    try:
        yield rec
    except BaseException:
        discard_recording(rec)
        raise
    finish_recording(rec, target)


def recording_id(input_sha256: str) -> str:
    """The recording id of a log with these bytes (a UUID5 of their SHA-256): every scan of the
    log, and Rerun's own import of it given this id, go into one recording, wherever the file lies."""
    if not input_sha256:
        raise ConfigError("a recording id needs the log's SHA-256")
    return str(uuid.uuid5(uuid.NAMESPACE_URL, f"oodd-logs:log:{input_sha256}"))


def recording_id_for(scan: FileScan) -> str:
    """:func:`recording_id` of a scanned file."""
    return recording_id(scan.input_sha256)


# -------------------------------------------------------------------------------- entity paths
def _safe(name: str) -> str:
    """A readable entity-path part: runs of anything but letters, digits, ``_`` and ``-`` become ``_``."""
    return re.sub(r"[^A-Za-z0-9_-]+", "_", name).strip("_") or "_"


def _stem(scan: FileScan) -> str:
    base = os.path.basename(scan.path) or "log"
    return base[: -len(".mcap")] if base.endswith(".mcap") else base


def file_entity(scan: FileScan) -> str:
    """``/oodd/<log>``: where one scanned file's entities live."""
    return f"{ROOT}/{_safe(_stem(scan))}"


def episode_entity(scan: FileScan, episode_id: int) -> str:
    return f"{file_entity(scan)}/episode_{int(episode_id)}"


# --------------------------------------------------------------------------------------- logging
def _indexes(ep: EpisodeScan, steps: np.ndarray) -> list[rr.TimeColumn]:
    """Both timelines at the given recorded-episode steps."""
    import rerun as rr

    times = np.asarray(ep.log_times_ns, dtype=np.int64)[steps - ep.first_step]
    return [
        rr.TimeColumn(STEP_TIMELINE, sequence=steps),
        # timestamp= reads plain numbers as seconds; datetime64[ns] keeps the integer ns exact
        rr.TimeColumn(LOG_TIME_TIMELINE, timestamp=times.astype("datetime64[ns]")),
    ]


def _changes(values: np.ndarray) -> np.ndarray:
    """Indices where a 1-D sequence takes a new value (always including 0)."""
    if len(values) == 0:
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(np.r_[True, values[1:] != values[:-1]])


def _lane(rec: rr.RecordingStream, path: str, ep: EpisodeScan, steps: np.ndarray, on: np.ndarray, labels) -> None:
    """A one-lane StateChange entity with a state entry only where the state changes."""
    import rerun as rr

    off_label, on_label = labels
    rec.log(
        path,
        rr.StateConfiguration(values=[off_label, on_label], colors=_colors(_GREEN, _RED)),
        static=True,
    )
    at = _changes(on)
    if at.size:
        states = np.where(on[at], on_label, off_label).tolist()
        rec.send_columns(path, indexes=_indexes(ep, steps[at]), columns=rr.StateChange.columns(state=states))


def _feature_names(names: Sequence[str], width: int, prefix: str) -> list[str]:
    return list(names) if len(names) == width else [f"{prefix}[{i}]" for i in range(width)]


def _state_columns(scan: FileScan) -> int:
    """How many leading columns of ``feature_errors`` are state variables (the rest are actions)."""
    return min(len(scan.observation_names), len(scan.feature_names)) or len(scan.feature_names)


def _is_flagged(ep: EpisodeScan) -> bool:
    return bool(ep.spans) or bool(np.any(ep.flagged))


def _alarm_text(sp) -> str:
    """A detection's text: the ``/oodd/events`` line and, where the scan attributed it, the
    features that drove it."""
    from oodd_logs.view.sidecar import event_text

    text = event_text(sp)
    return f"{text}; driven by: {sp.driven_by(3)}" if sp.attribution else text


def _bounds(intervals: Sequence[tuple[float, float]], name: str) -> tuple[list[float], list[str]]:
    """The finite ends of a detector's OOD intervals, with a legend name each."""
    values, labels = [], []
    for i, (lo, hi) in enumerate(intervals):
        for what, v in (("start", lo), ("end", hi)):
            if math.isfinite(v):
                values.append(float(v))
                labels.append(f"{name} OOD interval {i} {what} ({v:.4g})")
    return values, labels


def _bound_lines(scan: FileScan) -> tuple[list[float], list[str], list[int]]:
    """Every detector's finite interval ends in detector order: values, legend names, and the
    detector (index) each belongs to."""
    values: list[float] = []
    labels: list[str] = []
    owner: list[int] = []
    for j, name in enumerate(scan.detector_names):
        v, lab = _bounds(scan.intervals[j] if j < len(scan.intervals) else [], name)
        values += v
        labels += lab
        owner += [j] * len(v)
    return values, labels, owner


def verdict_lane_names(scan: FileScan) -> list[str]:
    """Lane names of ``<episode>/verdict/ood``, in lane order: ``combined``, then each detector."""
    return [COMBINED_LANE, *scan.detector_names]


class _FileStyle:
    """What every episode of one file shares: series names, bound values, state labels.

    Built once per file, so an episode costs only its own arrays. The archetypes are built once
    too (rerun converts them to Arrow when they are made) and re-logged as each episode's
    static data: static data belongs to an entity, and each episode is its own entities.
    """

    def __init__(self, scan: FileScan) -> None:
        import rerun as rr

        names = scan.detector_names
        m = len(names)
        self.num_detectors = m
        self.errors_style = rr.SeriesLines(names=[f"{n} error" for n in names])
        values, labels, _owner = _bound_lines(scan)
        self.bound_values = np.asarray(values, dtype=np.float64)
        self.bounds_style = (
            rr.SeriesLines(names=labels, colors=_colors(*[_BOUND_COLOR] * len(values)), widths=[1.0] * len(values))
            if values
            else None
        )
        # Each lane's states carry its name: the state timeline labels a lane's bars with their
        # state, and all lanes of one entity share one StateConfiguration.
        lanes = verdict_lane_names(scan)
        self.lane_states = np.asarray([[f"{n}: {_ID}", f"{n}: {_OOD}"] for n in lanes])  # (1 + M, 2)
        self.lanes_style = rr.StateConfiguration(
            values=self.lane_states.ravel().tolist(), colors=_colors(*[_GREEN, _RED] * len(lanes))
        )
        self.flagged_style = rr.SeriesLines(
            names=["OOD verdict (any detector), 0/1"], colors=_colors(_GREY), interpolation_mode="StepAfter"
        )
        self._obs_names = list(scan.observation_names)
        self._act_names = list(scan.action_names)
        self._features: dict[tuple[str, int], rr.SeriesLines] = {}
        self.has_ground_truth = bool(scan.has_ground_truth)
        self.num_state = _state_columns(scan)
        self.feature_errors_style = rr.SeriesLines(
            names=[f"{n} (error / nominal)" for n in scan.feature_names[: self.num_state]]
        ) if self.num_state else None

    def features(self, kind: str, width: int) -> rr.SeriesLines:
        """The style of ``observations`` or ``actions`` with ``width`` series."""
        import rerun as rr

        key = (kind, width)
        if key not in self._features:
            if kind == "obs":
                self._features[key] = rr.SeriesLines(names=_feature_names(self._obs_names, width, "obs"))
            else:
                # a discrete action holds until the next step: draw it as steps, not ramps
                names = _feature_names(self._act_names, width, "action")
                self._features[key] = rr.SeriesLines(names=names, interpolation_mode="StepAfter")
        return self._features[key]


def _log_episode(rec: rr.RecordingStream, scan: FileScan, ep: EpisodeScan, style: _FileStyle | None = None) -> None:
    """Send one episode in a fixed number of chunks, whatever the number of detectors M.

    At most 21 chunks (11 entities, each a static style chunk and one ``send_columns`` chunk; no
    style for the detections): every detector shares the ``errors``, ``bounds`` and
    ``verdict/ood`` entities as series / lanes of one column, since the ``.rrd`` footer keeps a
    row per chunk until the file closes (benchmarks/results/scan_speed.md (c)).
    """
    import rerun as rr

    style = style or _FileStyle(scan)
    e = episode_entity(scan, ep.episode_id)
    steps = ep.steps
    obs = np.asarray(ep.observations, dtype=np.float64).reshape(len(steps), -1)
    rec.log(f"{e}/observations", style.features("obs", obs.shape[1]), static=True)
    rec.send_columns(f"{e}/observations", indexes=_indexes(ep, steps), columns=rr.Scalars.columns(scalars=obs))
    if ep.actions is not None and len(ep.actions):
        act = np.asarray(ep.actions, dtype=np.float64).reshape(len(ep.actions), -1)
        rec.log(f"{e}/actions", style.features("action", act.shape[1]), static=True)
        rec.send_columns(
            f"{e}/actions", indexes=_indexes(ep, steps[: len(act)]), columns=rr.Scalars.columns(scalars=act)
        )
    if ep.observation_perturbed is not None and style.has_ground_truth:
        truth = np.asarray(ep.observation_perturbed, dtype=bool)
        _lane(rec, f"{e}/verdict/ground_truth", ep, steps, truth, (_NORMAL, _PERTURBED))

    if ep.num_snippets == 0:
        return
    last = np.asarray(ep.snippet_start, dtype=np.int64) + scan.snippet_len - 1
    ix = _indexes(ep, last)
    # named for its episode: the overview tab overlays every episode's score
    rec.log(f"{e}/score", rr.SeriesLines(names=[f"episode {ep.episode_id} combined score"]), static=True)
    rec.send_columns(
        f"{e}/score", indexes=ix, columns=rr.Scalars.columns(scalars=np.asarray(ep.score, dtype=np.float64))
    )
    flagged = np.asarray(ep.flagged, dtype=bool)
    rec.log(f"{e}/flagged", style.flagged_style, static=True)
    rec.send_columns(f"{e}/flagged", indexes=ix, columns=rr.Scalars.columns(scalars=flagged.astype(np.float64)))

    m = style.num_detectors
    errors = np.asarray(ep.errors, dtype=np.float64).reshape(ep.num_snippets, m)
    rec.log(f"{e}/errors", style.errors_style, static=True)
    # (S, M): one row per snippet, one series per detector
    rec.send_columns(f"{e}/errors", indexes=ix, columns=rr.Scalars.columns(scalars=errors))
    if style.bounds_style is not None:
        rec.log(f"{e}/bounds", style.bounds_style, static=True)
        # A constant line needs only its two ends: the first and the last snippet.
        ends = np.unique(last[[0, -1]])
        grid = np.tile(style.bound_values, (len(ends), 1))  # (1 or 2, K)
        rec.send_columns(f"{e}/bounds", indexes=_indexes(ep, ends), columns=rr.Scalars.columns(scalars=grid))

    # Lanes: combined verdict, then each detector's; a row wherever any lane changes, each row
    # holding every lane's state (a StateChange's instances are its lanes).
    lanes = np.column_stack([flagged, np.asarray(ep.verdicts, dtype=bool).reshape(ep.num_snippets, m)])
    at = np.flatnonzero(np.r_[True, (lanes[1:] != lanes[:-1]).any(axis=1)])
    states = style.lane_states[np.arange(m + 1), lanes[at].astype(np.int64)]  # (changes, 1 + M)
    rec.log(f"{e}/verdict/ood", style.lanes_style, static=True)
    rec.send_columns(
        f"{e}/verdict/ood",
        indexes=_indexes(ep, last[at]),
        columns=rr.StateChange.columns(state=states.ravel().tolist()).partition([m + 1] * len(at)),
    )

    fe = ep.feature_errors
    if fe is not None and style.feature_errors_style is not None and _is_flagged(ep):
        # flagged episodes only: which variable's error rose is the question there, and every
        # entity costs an episode two chunks of the .rrd footer's budget
        rec.log(f"{e}/feature_errors", style.feature_errors_style, static=True)
        values = np.asarray(fe, dtype=np.float64).reshape(ep.num_snippets, -1)[:, : style.num_state]
        rec.send_columns(f"{e}/feature_errors", indexes=ix, columns=rr.Scalars.columns(scalars=values))

    if ep.spans:
        _log_alarms(rec, e, ep)


#: states of an episode's ``verdict/alarm`` lane
_QUIET, _EVIDENCE, _ALARM = "alarm: none", "alarm: evidence (not yet known)", "alarm: raised"


def _log_alarms(rec: rr.RecordingStream, e: str, ep: EpisodeScan) -> None:
    """Each span as a text entry at its ``detected_at`` (when the data showed it) and as a lane
    shaded from its evidence start to its end, the part before ``detected_at`` set apart."""
    import rerun as rr

    at = np.asarray([s.detected_at for s in ep.spans], dtype=np.int64)
    texts = [_alarm_text(s) for s in ep.spans]
    rec.send_columns(
        f"{e}/detections", indexes=_indexes(ep, at), columns=rr.TextLog.columns(text=texts, level=["WARN"] * len(texts))
    )
    end_of_episode = ep.first_step + len(ep.log_times_ns) - 1
    steps, states = [], []
    for s in ep.spans:  # spans are at least one step apart: only a one-step window shares a step
        for step, state in ((s.first_step, _EVIDENCE), (s.detected_at, _ALARM), (s.last_step + 1, _QUIET)):
            if step > end_of_episode:
                continue
            if steps and steps[-1] == step:
                states[-1] = state
            else:
                steps.append(step)
                states.append(state)
    rec.log(
        f"{e}/verdict/alarm",
        rr.StateConfiguration(values=[_QUIET, _EVIDENCE, _ALARM], colors=_colors(_GREY, _AMBER, _RED)),
        static=True,
    )
    rec.send_columns(
        f"{e}/verdict/alarm",
        indexes=_indexes(ep, np.asarray(steps, dtype=np.int64)),
        columns=rr.StateChange.columns(state=states),
    )


def _fmt_interval(lo: float, hi: float) -> str:
    a = "(-inf" if math.isinf(lo) else f"[{lo:.4g}"
    b = "+inf)" if math.isinf(hi) else f"{hi:.4g}]"
    return f"{a}, {b}"


def _summary(scan: FileScan, budget: _Budget | None = None, sidecar: str | None = None) -> str:
    """The scan's parameters as markdown for a TextDocument, then what ``budget`` left out."""
    lines = [
        f"# Scan of `{os.path.basename(scan.path)}`",
        "",
        f"- input sha256: `{scan.input_sha256 or '?'}`",
        f"- artifact sha256: `{scan.artifact_sha256 or '?'}`",
        f"- snippet length Δ = {scan.snippet_len}, context C = {scan.context_len}",
        f"- threshold method: {scan.threshold_method}; alarm rule: {scan.alarm_rule}",
        f"- episodes scanned: {len(scan.episodes)}, alarms: {len(scan.spans)}",
        f"- model input features: {', '.join(scan.feature_names) or '?'}"
        + ("" if scan.has_ground_truth else "; the log has no ground truth"),
        "- snippet values are drawn at each snippet's **last** step (when an online detector would know them)",
        "",
        "| detector | mask (1 = masked) | OOD intervals on the error axis | threshold |",
        "|---|---|---|---|",
    ]
    masks = np.asarray(scan.masks, dtype=bool).reshape(len(scan.detector_names), -1)
    for j, name in enumerate(scan.detector_names):
        ivs = scan.intervals[j] if j < len(scan.intervals) else []
        thr = scan.thresholds[j] if j < len(scan.thresholds) else math.nan
        mask = "".join("1" if b else "0" for b in masks[j])
        lines.append(f"| {name} | `{mask}` | {', '.join(_fmt_interval(lo, hi) for lo, hi in ivs)} | {thr:.4g} |")
    if scan.unscanned:
        short = ", ".join(f"{e} ({n} obs)" for e, n in scan.unscanned)
        lines += ["", f"Not scanned (shorter than a snippet): {short}"]
    if scan.warnings:
        lines += ["", "Warnings:", *[f"- {w}" for w in scan.warnings]]
    if budget is not None and budget.left_out:
        lines += ["", *budget.report(sidecar)]
    return "\n".join(lines)


def _ids(first: int | None, last: int | None) -> str:
    return f"episode {first}" if first == last else f"episodes {first}-{last}"


@dataclass
class _Stretch:
    """One stretch of a file's episode stream under one rule of the budget."""

    first_id: int | None = None
    last_id: int | None = None
    seen: int = 0
    logged: int = 0
    left_unflagged: int = 0
    left_flagged: int = 0

    def add(self, episode_id: int, logged: bool, flagged: bool) -> None:
        if self.first_id is None:
            self.first_id = episode_id
        self.last_id = episode_id
        self.seen += 1
        if logged:
            self.logged += 1
        elif flagged:
            self.left_flagged += 1
        else:
            self.left_unflagged += 1

    @property
    def left_out(self) -> int:
        return self.left_unflagged + self.left_flagged


class _Budget:
    """Which of one file's episodes go to the recording, decided in stream order (no look-ahead).

    The first ``cap - cap // 3`` episodes are logged whatever they hold; then only episodes with
    a flagged snippet, until ``cap`` are logged; then none. ``cap`` None logs every episode.
    """

    def __init__(self, cap: int | None) -> None:
        self.cap = cap
        self.full = None if cap is None else cap - cap // 3
        self.logged_ids: set[int] = set()
        self.stretches = [_Stretch(), _Stretch(), _Stretch()]  # all logged, flagged only, none
        self.left_flagged_ids: list[int] = []

    @property
    def logged(self) -> int:
        return sum(s.logged for s in self.stretches)

    @property
    def seen(self) -> int:
        return sum(s.seen for s in self.stretches)

    @property
    def left_out(self) -> int:
        return sum(s.left_out for s in self.stretches)

    def admit(self, ep: EpisodeScan) -> tuple[bool, str | None]:
        """Whether to log ``ep``, and a warning when it is the first episode its rule leaves out."""
        flagged = bool(ep.spans) or bool(np.any(ep.flagged))
        n = self.logged
        if self.cap is None or n < self.full:
            rule, keep = 0, True
        elif n < self.cap:
            rule, keep = 1, flagged
        else:
            rule, keep = 2, False
        st = self.stretches[rule]
        first_left = not keep and st.left_out == 0
        st.add(ep.episode_id, keep, flagged)
        if keep:
            self.logged_ids.add(ep.episode_id)
        elif flagged:
            self.left_flagged_ids.append(ep.episode_id)
        if not first_left:
            return keep, None
        if rule == 1:
            msg = (
                f"episode {ep.episode_id}: {n:,} episodes logged in full; from here on only episodes with a "
                f"flagged snippet are logged, {self.cap - n:,} more at most (max_detailed_episodes = {self.cap:,}), "
                "to keep the recording readable; every episode is in the sidecar"
            )
        else:
            msg = (
                f"episode {ep.episode_id}: the recording holds max_detailed_episodes = {self.cap:,} episodes; "
                "no later episode is logged, to keep it readable; every episode is in the sidecar"
            )
        return keep, msg

    def report(self, sidecar: str | None = None) -> list[str]:
        """Markdown lines: what each stretch of the stream logged and what it left out."""
        where = f"the sidecar `{sidecar}`" if sidecar else "the sidecar (`.oodd.mcap`)"
        full, flagged_only, none = self.stretches
        lines = [
            "## Not every episode is in this recording",
            "",
            f"{self.logged:,} of {self.seen:,} scanned episodes are logged here (max_detailed_episodes = "
            f"{self.cap:,}): an `.rrd` of many more cannot be read back. Every episode is in {where}.",
            "",
        ]
        if full.seen:
            lines.append(f"- {_ids(full.first_id, full.last_id)}: all {full.logged:,} logged in full")
        if flagged_only.seen:
            lines.append(
                f"- {_ids(flagged_only.first_id, flagged_only.last_id)}: only flagged episodes logged: "
                f"{flagged_only.logged:,} flagged episodes logged, {flagged_only.left_unflagged:,} unflagged "
                "episodes not logged to keep the recording readable"
            )
        if none.seen:
            lines.append(
                f"- {_ids(none.first_id, none.last_id)}: the budget was full: {none.left_out:,} episodes not "
                f"logged ({none.left_flagged:,} flagged, {none.left_unflagged:,} unflagged)"
            )
        if self.left_flagged_ids:
            shown = ", ".join(str(i) for i in self.left_flagged_ids[:_LIST_LEFT_OUT])
            more = len(self.left_flagged_ids) - _LIST_LEFT_OUT
            lines.append(f"- flagged episodes not logged: {shown}" + (f" and {more:,} more" if more > 0 else ""))
        return lines

    def warning(self, path: str, sidecar: str | None = None) -> str:
        """One line for the scan's result, naming the file."""
        where = f"the sidecar {sidecar}" if sidecar else "the sidecar"
        unflagged = sum(s.left_unflagged for s in self.stretches)
        flagged = sum(s.left_flagged for s in self.stretches)
        left = " and ".join(f"{n:,} {what}" for n, what in ((unflagged, "unflagged"), (flagged, "flagged")) if n)
        return (
            f"{path}: the Rerun recording holds {self.logged:,} of {self.seen:,} scanned episodes "
            f"(max_detailed_episodes = {self.cap:,}, to keep the .rrd readable): {left} episodes not logged; "
            f"every episode is in {where}"
        )


class RerunSink:
    """Streams each episode to ``rec`` as a scan goes; a :class:`oodd_logs.scan.core.ScanSink`.

    ``finish_file`` adds the file's summary document and (re)sends the default blueprint
    covering every file this sink has seen, so several files can share one recording. The
    stream itself belongs to the caller (see :func:`recording`), so ``abort`` leaves it open.

    **Episode budget.** Each episode costs up to 21 chunks and an ``.rrd`` of too many chunks
    cannot be read back, so a file logs at most ``max_detailed_episodes`` episodes, decided in
    stream order: the first two thirds of them whatever they hold, then only episodes with a
    flagged snippet (what a forensic user opens) until the budget is full, then none. The first
    episode each rule leaves out gets a ``TextLog`` warning at ``<log>/recording_budget``; the
    summary counts what was left out; :attr:`warnings` gets one line per such file.

    Args:
        rec: where to send (see :func:`open_recording`).
        blueprint: send :func:`scan_blueprint` at the end of each file (of the logged episodes).
        max_episode_tabs: passed to :func:`scan_blueprint`.
        max_detailed_episodes: episodes one file may log; None = no limit (the file may then be
            unreadable past some 4,000 episodes).
        sidecar: the sidecar's path, named in the summary as where the left-out episodes are.
        source_topics: entity roots :func:`log_source_topics` sent, shown in a blueprint tab.

    Attributes:
        warnings: one line per file whose episodes did not all fit, naming the file.
    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        *,
        blueprint: bool = True,
        max_episode_tabs: int = MAX_EPISODE_TABS,
        max_detailed_episodes: int | None = MAX_DETAILED_EPISODES,
        sidecar: str | None = None,
        source_topics: Sequence[str] = (),
    ):
        if max_detailed_episodes is not None and max_detailed_episodes < 0:
            raise ConfigError(f"max_detailed_episodes must be >= 0 or None, got {max_detailed_episodes}")
        self.rec = rec
        self.blueprint = blueprint
        self.max_episode_tabs = max_episode_tabs
        self.max_detailed_episodes = max_detailed_episodes
        self.sidecar = sidecar
        self.source_topics = list(source_topics)
        self.warnings: list[str] = []
        self._scans: list[FileScan] = []
        self._file: tuple[FileScan, _FileStyle, _Budget] | None = None

    def _file_for(self, scan: FileScan) -> tuple[FileScan, _FileStyle, _Budget]:
        if self._file is None or self._file[0] is not scan:
            self._file = (scan, _FileStyle(scan), _Budget(self.max_detailed_episodes))
        return self._file

    def begin_file(self, scan: FileScan) -> None:
        self._file_for(scan)  # names and bounds are the file's: built once, reused per episode

    def add_episode(self, scan: FileScan, episode: EpisodeScan) -> None:
        _, style, budget = self._file_for(scan)
        keep, warning = budget.admit(episode)
        if warning is not None:
            import rerun as rr

            self.rec.send_columns(
                f"{file_entity(scan)}/recording_budget",
                indexes=_indexes(episode, np.asarray([episode.first_step], dtype=np.int64)),
                columns=rr.TextLog.columns(text=[warning], level=["WARN"]),
            )
        if keep:
            _log_episode(self.rec, scan, episode, style)

    def finish_file(self, scan: FileScan) -> None:
        import rerun as rr

        _, _, budget = self._file_for(scan)
        if budget.left_out:
            self.warnings.append(budget.warning(scan.path, self.sidecar))
        doc = rr.TextDocument(_summary(scan, budget, self.sidecar), media_type="text/markdown")
        self.rec.log(f"{file_entity(scan)}/summary", doc, static=True)
        # the layout names only entities that exist: an episode left out has no tab, no plot
        shown = (
            scan
            if not budget.left_out
            else replace(scan, episodes=[e for e in scan.episodes if e.episode_id in budget.logged_ids])
        )
        self._scans.append(shown)
        self._file = None
        if self.blueprint:
            self.rec.send_blueprint(
                scan_blueprint(self._scans, max_episode_tabs=self.max_episode_tabs, source_topics=self.source_topics)
            )

    def abort(self) -> None:
        pass


def log_scan(
    rec: rr.RecordingStream,
    scan: FileScan,
    *,
    blueprint: bool = True,
    max_detailed_episodes: int | None = MAX_DETAILED_EPISODES,
) -> list[str]:
    """Send one whole file's scan to ``rec``: per episode its observations, actions, errors with
    interval bounds, scores, verdict series and lanes, and detection texts; plus a summary.

    Args:
        rec: where to send (see :func:`open_recording`).
        scan: the scan result, with its episodes' arrays.
        blueprint: also send :func:`scan_blueprint` of this scan as the default layout (turn off
            when logging several files into one recording, then send one blueprint for all).
        max_detailed_episodes: the episode budget of :class:`RerunSink`.

    Returns:
        The sink's warnings: one line if the budget left episodes out, else none.
    """
    sink = RerunSink(rec, blueprint=blueprint, max_detailed_episodes=max_detailed_episodes)
    sink.begin_file(scan)
    for ep in scan.episodes:
        sink.add_episode(scan, ep)
    sink.finish_file(scan)
    return sink.warnings


# ---------------------------------------------------------------------------- the log's own topics
def _entity_of(topic: str, path: str) -> str:
    """``/odom`` + ``pose.position.x`` -> ``/odom/pose/position/x``; each part made path-safe."""
    parts = [p for p in topic.split("/") if p]
    parts += [p for p in re.split(r"[.\[\]]+", path) if p]
    return "/" + "/".join(_safe(p) for p in parts) if parts else "/_"


class _SourceField:
    """One numeric field of one topic, gathered message by message."""

    __slots__ = ("path", "tokens", "width", "times", "values")

    def __init__(self, path: str, tokens: tuple[str | int, ...], width: int) -> None:
        self.path, self.tokens, self.width = path, tokens, width
        self.times: list[int] = []
        self.values: list[list[float]] = []


def _source_fields(path: str, max_values: int) -> dict[str, list[_SourceField]]:
    """Per topic of the log (the sidecar's ``/oodd/...`` excepted), its numeric fields as the
    first decodable message shows them, with every message's values and log time."""
    from oodd_logs.io.decode import make_decoder
    from oodd_logs.io.fields import FieldRef, field_values, numeric_fields
    from oodd_logs.io.mcapread import Damage, check_mcap_file, walk

    check_mcap_file(path)
    schemas: dict[int, object] = {}
    decoders: dict[int, object] = {}
    topic_of: dict[int, str] = {}
    fields: dict[str, list[_SourceField] | None] = {}
    for kind, rec in walk(path, Damage(path)):
        if kind == "message":
            cid, log_time, data = rec
            decode = decoders.get(cid)
            if decode is None:
                continue
            topic = topic_of[cid]
            try:
                msg = decode(data)
            except Exception:  # noqa: BLE001 - decoders raise their own types on bad bytes
                continue
            found = fields.get(topic)
            if found is None:
                found = fields[topic] = [
                    _SourceField(f.path, FieldRef.parse(f"{topic}:{f.path}").tokens, f.length)
                    for f in numeric_fields(msg)
                    if f.length <= max_values
                ]
            for fld in found:
                vals = field_values(msg, fld.tokens) or []
                if len(vals) != fld.width:
                    vals = (vals + [math.nan] * fld.width)[: fld.width]
                fld.times.append(log_time)
                fld.values.append(vals)
        elif kind == "schema":
            schemas[rec.id] = rec
        elif kind == "channel" and rec.id not in topic_of:
            topic_of[rec.id] = rec.topic
            if rec.topic == ROOT or rec.topic.startswith(ROOT + "/"):
                continue
            try:
                decoders[rec.id] = make_decoder(rec.message_encoding, schemas.get(rec.schema_id), rec.topic, path)
            except Exception:  # noqa: BLE001 - an encoding oodd-logs cannot decode: not plotted
                continue
    return {t: f for t, f in fields.items() if f}


def log_source_topics(
    rec: rr.RecordingStream, path: str | os.PathLike[str], *, max_values: int = MAX_SOURCE_VALUES
) -> list[str]:
    """Send the log's own numeric fields into ``rec``: each field of each topic as scalar series
    at ``<topic>/<field>`` (``/episode/observation``, ``/odom/pose/pose/position/x``) on the
    :data:`LOG_TIME_TIMELINE` timeline at each message's log time, so one view shows the
    physics beside the detections. Booleans are 0/1; arrays wider than ``max_values`` are left
    out. Returns the topics' entity roots, for the blueprint."""
    import rerun as rr

    p = os.fspath(path)
    roots: list[str] = []
    for topic, found in _source_fields(p, max_values).items():
        for fld in found:
            if not fld.times:
                continue
            e = _entity_of(topic, fld.path)
            names = [fld.path or topic] if fld.width == 1 else [f"{fld.path}[{i}]" for i in range(fld.width)]
            rec.log(e, rr.SeriesLines(names=names), static=True)
            times = np.asarray(fld.times, dtype=np.int64)
            values = np.asarray(fld.values, dtype=np.float64).reshape(len(times), fld.width)
            rec.send_columns(
                e,
                indexes=[rr.TimeColumn(LOG_TIME_TIMELINE, timestamp=times.astype("datetime64[ns]"))],
                columns=rr.Scalars.columns(scalars=values),
            )
        roots.append(_entity_of(topic, ""))
    return roots


# ------------------------------------------------------------------------------------- blueprint
def _episode_layout(scan: FileScan, ep: EpisodeScan) -> rrb.Container:
    import rerun as rr
    import rerun.blueprint as rrb

    e = episode_entity(scan, ep.episode_id)
    names = scan.detector_names
    _values, _labels, owner = _bound_lines(scan)
    error_views = [rrb.TimeSeriesView(origin=f"{e}/errors", name="errors of all detectors")]
    for j, n in enumerate(names):
        # One detector out of the shared entities: the other series hidden by a view override
        # (they stay in the legend, greyed), so the data keeps to two entities whatever M is.
        overrides = {f"{e}/errors": rr.SeriesLines(visible_series=[k == j for k in range(len(names))])}
        if owner:
            overrides[f"{e}/bounds"] = rr.SeriesLines(visible_series=[k == j for k in owner])
        error_views.append(
            rrb.TimeSeriesView(
                origin=e,
                contents=["$origin/errors", "$origin/bounds"],
                name=f"{n}: error vs its OOD interval bounds",
                overrides=overrides,
            )
        )
    if ep.feature_errors is not None and _state_columns(scan) and _is_flagged(ep):
        error_views.insert(0, rrb.TimeSeriesView(origin=f"{e}/feature_errors",
                                                 name="error of each state variable / its nominal level"))
    truth = scan.has_ground_truth
    lanes = "OOD verdicts: combined, per detector" + (", ground truth" if truth else "")
    rows: list[rrb.Container | rrb.View] = [
        rrb.TimeSeriesView(
            origin=e,
            contents=["$origin/score", "$origin/flagged"],
            name="combined OOD score and verdict (at each snippet's last step)",
        ),
        rrb.Tabs(*error_views, name="detector errors"),
        rrb.StateTimelineView(origin=f"{e}/verdict", name=lanes),
        rrb.TimeSeriesView(origin=f"{e}/observations", name="observations"),
    ]
    # the state view needs the height of its lanes: ground truth, combined, one per detector
    shares = [2.0, 2.0, 1.0 + 0.3 * (len(names) + 1 + truth), 2.0]
    # action_names too: a streamed scan keeps only spans of its episodes, not their arrays
    if ep.actions is not None or scan.action_names:
        rows.append(rrb.TimeSeriesView(origin=f"{e}/actions", name="actions"))
        shares.append(1.0)
    rows.append(rrb.TextLogView(origin=f"{e}/detections", name="detections"))
    shares.append(1.0)
    n = len(ep.spans)
    title = f"episode {ep.episode_id}" + (f" ({n} OOD span{'s' if n > 1 else ''})" if n else "")
    return rrb.Vertical(*rows, row_shares=shares, name=title)


def scan_blueprint(
    scans: Sequence[FileScan], *, max_episode_tabs: int = MAX_EPISODE_TABS, source_topics: Sequence[str] = ()
) -> rrb.Blueprint:
    """The default layout: per file an overview tab (every episode's combined score, all
    detections, the scan parameters), then a tab per episode (flagged episodes first, at most
    ``max_episode_tabs`` per file) with error timelines above the observations; with
    ``source_topics`` (from :func:`log_source_topics`) a tab of the log's own topics and the scores."""
    import rerun.blueprint as rrb

    tabs: list[rrb.Container] = []
    if source_topics:
        scores = [f"{episode_entity(scan, e.episode_id)}/score" for scan in scans for e in scan.episodes]
        views = [rrb.TimeSeriesView(origin="/", contents=scores, name="combined OOD score (every episode)")]
        views += [rrb.TimeSeriesView(origin=t, name=f"log topic {t}") for t in source_topics]
        tabs.append(rrb.Vertical(*views, name=f"log topics (timeline {LOG_TIME_TIMELINE})"))
    for scan in scans:
        base, stem = file_entity(scan), _stem(scan)
        tabs.append(
            rrb.Vertical(
                rrb.TimeSeriesView(
                    origin=base,
                    contents=[f"{episode_entity(scan, e.episode_id)}/score" for e in scan.episodes],
                    name=f"{stem}: combined OOD score of every episode",
                ),
                rrb.Horizontal(
                    rrb.TextLogView(origin=base, name=f"{stem}: detections"),
                    rrb.TextDocumentView(origin=f"{base}/summary", name="scan parameters"),
                ),
                row_shares=[2.0, 1.0],
                name=f"{stem}: overview",
            )
        )
        ranked = sorted(scan.episodes, key=lambda e: (not e.spans, e.episode_id))[:max_episode_tabs]
        tabs.extend(_episode_layout(scan, e) for e in sorted(ranked, key=lambda e: e.episode_id))
    return rrb.Blueprint(
        rrb.Tabs(*tabs),
        # the plots need the width more than the blueprint / selection panels do; both reopen
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        # the log's own topics have no step: with them, open on the log's clock
        rrb.TimePanel(timeline=LOG_TIME_TIMELINE if source_topics else STEP_TIMELINE, state="collapsed"),
    )
