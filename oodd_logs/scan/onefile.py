"""One log's scan: where its outputs go, whether they are up to date, and :func:`scan_one`.

:func:`scan_one` composes :func:`oodd_logs.scan.core.scan_file` with the two sinks
(:class:`~oodd_logs.view.sidecar.SidecarWriter`, :class:`~oodd_logs.view.viewer.RerunSink`); the
job over many files (:mod:`oodd_logs.scan.job`) and the worker processes
(:mod:`oodd_logs.scan.parallel`) both call it.
"""

from __future__ import annotations

import json
import os
import socket
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

from oodd_logs.errors import LogFormatError, OoddError
from oodd_logs.io.logspec import resolve_spec
from oodd_logs.io.reader import INTEGRITY_FIELDS
from oodd_logs.scan.core import EpisodeSummary, ScanConfig, ScanOutcome, file_sha256, scan_file
from oodd_logs.view.viewer import parse_target, recording_id

__all__ = [
    "ScanJob",
    "FileResult",
    "SCANNED",
    "SKIPPED",
    "FAILED",
    "scan_one",
    "output_paths",
    "output_options",
    "resolve_rerun_target",
    "rerun_kind",
    "saved_rrd",
    "sidecar_up_to_date",
    "already_done",
    "viewer_running",
    "worker_name",
    "on_cuda",
    "check_outputs",
]

DEFAULT_VIEWER_PORT = 9876
SCANNED, SKIPPED, FAILED = "scanned", "skipped", "failed"
#: ScanConfig fields that change how fast a scan runs, not what it writes (precision does change
#: the numbers, so it enters the options as the resolved ``fp32`` / ``bf16``).
_SPEED_ONLY = {"batch_size", "device", "keep_arrays", "precision"}


@dataclass
class ScanJob:
    """Where a scan reads its model and writes its outputs, and how many processes it uses.

    Attributes:
        model: path of a fitted artifact.
        config: how to scan (stride, threshold family, batch size, device, precision).
        out: sidecar path (one input file only); default ``RUN.oodd.mcap`` beside the log.
        out_dir: folder for the sidecars (and ``.rrd`` files) instead of beside each log.
        rerun: ``auto`` (one process: connect to a viewer listening on the default port, else
            save an ``.rrd`` next to the sidecar; several: always save next to the sidecar),
            ``save`` (next to the sidecar), ``save:PATH.rrd`` (one input file only), ``spawn``,
            ``connect[:URL]`` (one process only), ``none``.
        sidecar_steps: also write the per-step ``/oodd/steps`` topic.
        workers: processes scanning at once on this host: with several files, files at once
            (a spawn-context pool, each with the model loaded once); with one file, that file's
            snippets (:class:`~oodd_logs.scan.errorpool.ErrorPool`, this process reads and writes);
            1 = all in this process; None = :func:`auto_workers` (the CLI's default).
        threads: torch threads per scanning process; None = 1 per worker when ``workers > 1``
            or on a cluster (processes, not threads, fill the cores), torch's default otherwise.
        scheduler: address of a Dask scheduler (``tcp://host:8786``); the files are scanned by
            its workers, which must see the model, the logs and the output folder at the same paths.
        force: rescan files whose sidecar is already up to date.
        overwrite: write over an existing file of another kind than the output (a log, a model,
            another log's sidecar); an input of the run is never written over
            (:func:`oodd_logs.io.fileio.check_output`). The CLI's ``--force`` sets both.
        layout: also write the Foxglove layout beside each sidecar (``RUN.oodd.layout.json``,
            :mod:`oodd_logs.view.foxglove_layout`).
        recording_id: the Rerun recording id; None = :func:`oodd_logs.view.viewer.recording_id`
            of the log's bytes.
        rerun_source_topics: also send the log's own numeric fields into the recording
            (:func:`oodd_logs.view.viewer.log_source_topics`); such a scan always rewrites its outputs.
    """

    model: str
    config: ScanConfig = field(default_factory=ScanConfig)
    out: str | None = None
    out_dir: str | None = None
    rerun: str = "auto"
    sidecar_steps: bool = True
    workers: int | None = 1
    threads: int | None = None
    scheduler: str | None = None
    force: bool = False
    overwrite: bool = False
    layout: bool = True
    recording_id: str | None = None
    rerun_source_topics: bool = False

    @property
    def distributed(self) -> bool:
        """Files are scanned in other processes (a pool or a cluster)."""
        return (self.workers or 1) > 1 or self.scheduler is not None


@dataclass
class FileResult:
    """One input file's outcome: small and picklable, so a worker process can return it.

    Attributes:
        path: the input log, as given.
        status: :data:`SCANNED`, :data:`SKIPPED` (its sidecar was up to date) or :data:`FAILED`.
        outcome: the scan's summary lines (scanned files only; episode arrays dropped when it
            came from another process).
        sidecar: the sidecar written (or found up to date).
        rerun: where the Rerun stream went (``save:PATH``, ``connect``, ...), None for none.
        recording_id: the Rerun recording's id (None without a Rerun output).
        layout: the Foxglove layout written beside the sidecar (or found there), None for none.
        error: one line naming the file and what went wrong (failed files only).
        counts: ``episodes``, ``steps``, ``snippets``, ``flagged``, ``spans`` (steps is None for a
            skipped sidecar written without ``/oodd/steps``).
        seconds: wall time spent on the file, s.
        worker: ``host:pid`` of the process that handled it.
    """

    path: str
    status: str = SCANNED
    outcome: ScanOutcome | None = None
    sidecar: str | None = None
    rerun: str | None = None
    recording_id: str | None = None
    layout: str | None = None
    error: str | None = None
    counts: dict[str, int | None] = field(default_factory=dict)
    seconds: float = 0.0
    worker: str = ""

    @property
    def flagged(self) -> int:
        return int(self.counts.get("flagged") or 0)

    @property
    def flagged_share(self) -> float:
        n = self.counts.get("snippets") or 0
        return self.flagged / n if n else 0.0

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {}
        if self.outcome is not None:
            d.update(self.outcome.to_dict())
        else:
            d.update({k: self.counts.get(k) for k in ("episodes", "steps", "snippets", "flagged", "spans")})
            d["flagged_share"] = self.flagged_share
        # the reader's step counts: known for a file read in this scan, None for a skipped one
        integrity = self.outcome.scan.integrity if self.outcome is not None else {}
        d.update({k: integrity.get(k) for k in INTEGRITY_FIELDS})
        d.update(
            file=self.path,
            status=self.status,
            sidecar=self.sidecar,
            rerun=self.rerun,
            recording_id=self.recording_id,
            layout=self.layout,
            error=self.error,
            seconds=self.seconds,
            worker=self.worker,
        )
        return d



def viewer_running(host: str = "127.0.0.1", port: int = DEFAULT_VIEWER_PORT, timeout: float = 0.2) -> bool:
    """True when something accepts connections on the Rerun viewer's default gRPC port."""
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def output_paths(log_path: str, out: str | None, out_dir: str | None) -> tuple[str, str]:
    """(sidecar, rrd) paths for one log: beside it, in ``out_dir``, or at ``out``."""
    from oodd_logs.io.bags import bag_sidecar_base
    from oodd_logs.view.sidecar import sidecar_path

    bag = bag_sidecar_base(log_path)  # a bag's beside it (a ROS 2 bag folder's beside the folder)
    beside = sidecar_path(log_path) if bag is None else bag + ".oodd.mcap"
    if out is not None:
        sidecar = out
    elif out_dir is not None:
        sidecar = os.path.join(out_dir, os.path.basename(beside))
    else:
        sidecar = beside
    base = sidecar[: -len(".mcap")] if sidecar.endswith(".mcap") else sidecar
    return sidecar, base + ".rrd"


def rerun_kind(rerun: str) -> tuple[str, str]:
    """``(kind, argument)`` of a job's ``rerun`` value: ``auto`` and a bare ``save`` (resolved per
    file by :func:`resolve_rerun_target`), else the viewer's own target syntax
    (:func:`oodd_logs.view.viewer.parse_target`, a :class:`ConfigError` when malformed)."""
    word = rerun.strip().lower()
    if word in ("auto", "save"):
        return word, ""
    return parse_target(rerun)


def saved_rrd(target: str) -> str | None:
    """The ``.rrd`` file a resolved viewer target saves to, None when it saves none."""
    kind, arg = parse_target(target)
    return arg if kind == "save" else None


def resolve_rerun_target(target: str, rrd_path: str, *, several_processes: bool = False) -> str:
    """Turn ``auto`` into ``connect`` or ``save:RRD`` and ``save`` into ``save:RRD``; others pass through.

    With several processes ``auto`` always saves: one viewer connection per file from many
    workers at once is not what a fleet scan wants, and a file can be opened later.
    """
    kind, arg = rerun_kind(target)
    if kind == "auto":
        return f"save:{rrd_path}" if several_processes or not viewer_running() else "connect"
    if kind == "save" and not arg:
        return f"save:{rrd_path}"
    return target


def output_options(job: ScanJob, precision: str) -> dict[str, Any]:
    """What, besides the input and the model, decides a sidecar's contents (stored in it, so a
    rescan with other options is not mistaken for work already done)."""
    opts = {k: v for k, v in asdict(job.config).items() if k not in _SPEED_ONLY}
    opts["precision"] = precision
    opts["steps"] = bool(job.sidecar_steps)
    return opts


def options_json(opts: dict[str, Any]) -> str:
    return json.dumps(opts, sort_keys=True, default=str)


def sidecar_up_to_date(
    sidecar: str, input_sha256: str, artifact_sha256: str, options: dict[str, Any]
) -> dict[str, int | None] | None:
    """The counts stored in ``sidecar`` if it is a complete scan of the same input bytes with the
    same artifact and options; None when it must be (re)computed (missing, cut, other input,
    other model, other options, or unreadable)."""
    from oodd_logs.view.sidecar import SIDECAR_FORMAT_VERSION, STEP_TOPIC, read_sidecar_metadata

    if not os.path.isfile(sidecar):
        return None
    try:
        md, topics = read_sidecar_metadata(sidecar)
    except OoddError:
        return None
    same = (
        md.get("sidecar_format_version") == SIDECAR_FORMAT_VERSION
        and md.get("complete") == "true"
        and md.get("input_sha256") == input_sha256
        and md.get("artifact_sha256") == artifact_sha256
        and md.get("scan_options") == options_json(options)
    )
    if not same:
        return None
    try:
        episodes = int(md["num_episodes"])
        counts: dict[str, int | None] = {
            "episodes": episodes,
            "snippets": int(md["num_snippets"]),
            "flagged": int(md["num_flagged"]),
            "spans": int(md["num_spans"]),
            # /oodd/steps holds one message per observation: n + 1 per scanned episode
            "steps": topics[STEP_TOPIC] - episodes if STEP_TOPIC in topics else None,
        }
    except (KeyError, ValueError):
        return None
    return counts


def already_done(
    path: str, job: ScanJob, artifact_sha256: str, input_sha256: str | None = None, fitted_precision: str = "fp32"
) -> FileResult | None:
    """A :data:`SKIPPED` result if ``path``'s sidecar is up to date (and its ``.rrd`` and layout
    exist when the job writes them), else None. Reads the input once to hash it (unless
    ``input_sha256`` is given) and the sidecar's summary."""
    from oodd_logs.view.foxglove_layout import layout_path

    t0 = time.perf_counter()
    if not (os.path.isfile(path) or os.path.isdir(path)):  # a folder: a ROS 2 bag
        return None
    if job.rerun_source_topics:
        return None  # the recording asked for holds what no sidecar records: write it again
    sidecar, rrd = output_paths(path, job.out, job.out_dir)
    target = resolve_rerun_target(job.rerun, rrd, several_processes=job.distributed)
    input_sha256 = input_sha256 or file_sha256(path)
    counts = sidecar_up_to_date(sidecar, input_sha256, artifact_sha256, output_options(job, precision_for(job.config, fitted_precision)))
    if counts is None:
        return None
    saved = saved_rrd(target)
    if saved is not None and not os.path.exists(saved):
        return None  # the annotations are there but the recording asked for is not: redo both
    layout = layout_path(sidecar) if job.layout else None
    if layout is not None and not os.path.exists(layout):
        return None
    return FileResult(
        path,
        status=SKIPPED,
        sidecar=sidecar,
        rerun=target if target != "none" else None,
        recording_id=(job.recording_id or recording_id(input_sha256)) if target != "none" else None,
        layout=layout,
        counts=counts,
        seconds=time.perf_counter() - t0,
        worker=worker_name(),
    )


def worker_name() -> str:
    """``host:pid`` of this process, naming who scanned a file in its result."""
    return f"{socket.gethostname()}:{os.getpid()}"


def on_cuda(config: ScanConfig) -> bool:
    """Whether the scan's model runs on a GPU (``--device cuda``, or ``auto`` with one present)."""
    if config.device == "cpu":
        return False
    import torch

    return config.device == "cuda" or torch.cuda.is_available()


def precision_for(config: ScanConfig, fitted: str) -> str:
    """The precision the scan will run at for a model fitted at ``fitted`` (as :class:`oodd_logs.scan.core.ScanConfig` resolves it)."""
    from oodd_logs.runtime.precision import resolve_precision

    return resolve_precision(config.precision, fitted, "cuda" if on_cuda(config) else "cpu")[0]


def scan_one(
    path: str,
    job: ScanJob,
    artifact: Any,
    artifact_sha256: str,
    *,
    on_episode: Callable[[str, EpisodeSummary], None] | None = None,
    on_snippets: Callable[[str, int, int, int], None] | None = None,
    raise_errors: bool = False,
    error_workers: int = 1,
    error_threads: int = 1,
) -> FileResult:
    """Scan one log: skip it if its sidecar is up to date, else write the sidecar and the Rerun output.

    Args:
        path: the input log.
        job: outputs and options; ``job.rerun`` is resolved here, in the process that writes.
        artifact: the loaded :class:`~oodd_logs.model.artifact.Artifact`.
        artifact_sha256: its file's hash (stored in the sidecar; decides "up to date").
        on_episode: called with ``(path, summary)`` after each scanned episode.
        on_snippets: called with ``(path, episode_id, done, total)`` as an episode's snippets are scored.
        error_workers, error_threads: processes (and torch threads each) computing the model's
            errors for this one file (:class:`~oodd_logs.scan.errorpool.ErrorPool`); 1 = here.
        raise_errors: let an :class:`OoddError` propagate (one-file scans) instead of returning
            a failed result. Errors that are not :class:`OoddError` are returned as failed
            results too unless ``raise_errors``: one bad file must not stop a fleet scan.
    """
    from oodd_logs.view.foxglove_layout import layout_for_scan, layout_path, write_layout
    from oodd_logs.view.sidecar import SidecarWriter
    from oodd_logs.view.viewer import (
        RerunSink,
        discard_recording,
        finish_recording,
        log_source_topics,
        open_recording,
    )

    t_start = time.perf_counter()
    sidecar, rrd = output_paths(path, job.out, job.out_dir)
    result = FileResult(path, sidecar=sidecar, worker=worker_name())
    rec = target = None
    try:
        if not os.path.exists(path):  # said as such, before any output path is checked
            raise LogFormatError(f"{path}: no such file or folder")
        target = resolve_rerun_target(job.rerun, rrd, several_processes=job.distributed)
        result.rerun = target if target != "none" else None
        saved = saved_rrd(target)
        check_outputs(path, job, sidecar, saved, writing=False)
        fitted_precision = artifact.inference.precision if artifact.inference is not None else "fp32"
        options = output_options(job, precision_for(job.config, fitted_precision))
        input_sha256 = file_sha256(path) if os.path.isfile(path) or os.path.isdir(path) else None
        if not job.force:
            done = already_done(path, job, artifact_sha256, input_sha256, fitted_precision)
            if done is not None:
                return done
        notes: list[str] = []
        check_outputs(path, job, sidecar, saved, writing=True, warn=notes.append)
        # one stable id per log: re-scanning replaces, not piles up, in the viewer, and Rerun's own
        # import of the log given this id lands in the same recording
        rid = job.recording_id or (recording_id(input_sha256) if input_sha256 else None)
        rec = open_recording(target, recording_id=rid)
        result.recording_id = rid if rec is not None else None
        source_roots = log_source_topics(rec, path) if rec is not None and job.rerun_source_topics else []
        metadata = {"model": os.path.basename(job.model), "scan_options": options_json(options)}
        spec = resolve_spec(job.config.log_spec, getattr(artifact, "log_spec", None))
        if spec is not None:  # how to read the log again (oodd-logs report), whoever recorded it
            metadata["log_spec"] = json.dumps(spec.to_dict(), sort_keys=True)
        sinks: list[Any] = [SidecarWriter(sidecar, metadata=metadata, steps=job.sidecar_steps)]
        rerun_sink = RerunSink(rec, sidecar=sidecar, source_topics=source_roots) if rec is not None else None
        if rerun_sink is not None:
            sinks.append(rerun_sink)

        def episode_cb(s: EpisodeSummary) -> None:
            if on_episode is not None:
                on_episode(path, s)

        snippets_cb = None if on_snippets is None else (lambda eid, done, total: on_snippets(path, eid, done, total))
        outcome = scan_file(
            path, artifact, job.config, sinks=sinks, on_episode=episode_cb, on_snippets=snippets_cb,
            artifact_sha256=artifact_sha256, error_workers=error_workers, error_threads=error_threads,
            input_sha256=input_sha256,
        )
        if job.layout:
            result.layout = write_layout(layout_for_scan(outcome.scan, steps=job.sidecar_steps), layout_path(sidecar))
        if rec is not None:
            finish_recording(rec, target)
            rec = None
        if rerun_sink is not None:  # episodes the recording's budget left out (the sidecar has them all)
            outcome.scan.warnings.extend(rerun_sink.warnings)
        outcome.scan.warnings.extend(notes)
        result.outcome = outcome
        result.counts = {
            "episodes": len(outcome.summaries),
            "steps": outcome.steps,
            "snippets": outcome.snippets,
            "flagged": outcome.flagged,
            "spans": sum(len(s.spans) for s in outcome.summaries),
        }
    except OoddError as exc:
        if raise_errors:
            raise
        result.status, result.error = FAILED, str(exc)
    except Exception as exc:  # a bug or an unforeseen damage: report it, go on
        if raise_errors:
            raise
        result.status = FAILED
        result.error = f"{path}: unexpected {type(exc).__name__}: {exc}"
    finally:
        if rec is not None:  # failed mid-file: close the stream, drop a partial .rrd
            discard_recording(rec)
    if result.status == FAILED:
        result.sidecar = result.rerun = result.recording_id = result.layout = None
    result.seconds = time.perf_counter() - t_start
    return result


def check_outputs(
    path: str,
    job: ScanJob,
    sidecar: str,
    rrd: str | None,
    *,
    writing: bool,
    warn: Callable[[str], None] | None = None,
) -> None:
    """The output policy (:func:`oodd_logs.io.fileio.check_output`) for one log's sidecar and,
    when the job writes them, its ``.rrd`` and Foxglove layout: none over the log, the model or
    each other."""
    from oodd_logs.io.fileio import LAYOUT, RRD, SIDECAR, check_output
    from oodd_logs.view.foxglove_layout import layout_path

    inputs = [path, job.model]
    layout = layout_path(sidecar) if job.layout else None
    check_output(sidecar, SIDECAR, inputs=inputs, outputs=[rrd, layout], source=path, force=job.overwrite,
                 writing=writing, warn=warn)
    if rrd is not None:
        check_output(rrd, RRD, inputs=inputs, outputs=[sidecar, layout], force=job.overwrite, writing=writing, warn=warn)
    if layout is not None:
        check_output(layout, LAYOUT, inputs=inputs, outputs=[sidecar, rrd], force=job.overwrite, writing=writing,
                     warn=warn)


