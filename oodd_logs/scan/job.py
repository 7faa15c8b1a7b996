"""The ``scan`` job: logs in, a sidecar MCAP and a Rerun recording out for each.

Composes :func:`oodd_logs.scan.core.scan_file` with the two sinks (:class:`SidecarWriter`,
:class:`RerunSink`), decides where the outputs go, skips files whose sidecar is already up to
date, and runs the files one after another in this process, on a local process pool
(``workers > 1``) or on a Dask cluster (``scheduler``), so the CLI only parses and prints.

:func:`scan_one` is the whole job for one file; :mod:`oodd_logs.scan.parallel` maps it over files.
"""

from __future__ import annotations

import json
import os
import socket
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

from oodd_logs.errors import ConfigError, OoddError
from oodd_logs.io.reader import INTEGRITY_FIELDS
from oodd_logs.scan.core import EpisodeSummary, ScanConfig, ScanOutcome, file_sha256, scan_file

__all__ = [
    "ScanJob",
    "FileResult",
    "ScanReport",
    "SCANNED",
    "SKIPPED",
    "FAILED",
    "run_scan",
    "scan_one",
    "output_paths",
    "output_options",
    "resolve_rerun_target",
    "sidecar_up_to_date",
    "already_done",
    "viewer_running",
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
        workers: processes scanning at once on this machine: with several files, files at once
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

    @property
    def distributed(self) -> bool:
        """Files are scanned in other processes (a pool or a cluster)."""
        return (self.workers or 1) > 1 or self.scheduler is not None


#: ``--workers auto`` splits one file over the cores from this size on. Measured on CartPole logs
#: (benchmarks/results/scan_speed.md): at 10,000 steps (0.7 MB) 2 worker processes and 2 threads
#: in one process take the same time (10.0 vs 10.4 s); at 180,000 steps processes are 1.26x
#: faster; below, the workers' start-up (torch import, model) is not won back.
AUTO_SPLIT_BYTES = 1 << 20
#: ``--workers auto`` starts at most this many processes, and no more than fit in the available
#: memory at :data:`WORKER_MEMORY_BYTES` each (a CPU worker with torch and a preset model held
#: ~270 MB resident on the hour's scan, ps RSS)
AUTO_MAX_WORKERS = 16
WORKER_MEMORY_BYTES = 400 << 20


def _available_memory() -> int | None:
    """Bytes of memory available now (Linux: MemAvailable), None where unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # macOS, Windows
        return max(1, os.cpu_count() or 1)


def auto_workers(files: Sequence[str], job: ScanJob) -> int:
    """``--workers auto``: one process per usable core (at most :data:`AUTO_MAX_WORKERS`, and as
    many as the available memory holds) for several files or one file of at least
    :data:`AUTO_SPLIT_BYTES`; one process for a small file, on a GPU (one process feeds it), on a
    Dask cluster (its workers scan), and for several files streamed to one viewer (``connect`` /
    ``spawn`` need a single writer)."""
    if job.scheduler is not None or not files:
        return 1
    cores = min(usable_cores(), AUTO_MAX_WORKERS)
    mem = _available_memory()
    if mem is not None:
        cores = min(cores, max(1, mem // WORKER_MEMORY_BYTES))
    if cores < 2 or _on_cuda(job.config):
        return 1
    if len(files) > 1:
        return 1 if job.rerun.split(":", 1)[0].lower() in ("connect", "spawn") else cores
    try:
        size = os.path.getsize(files[0])
    except OSError:  # the scan reports a missing file itself
        return 1
    return cores if size >= AUTO_SPLIT_BYTES else 1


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
            error=self.error,
            seconds=self.seconds,
            worker=self.worker,
        )
        return d


@dataclass
class ScanReport:
    """All files of one scan job, in input order, and how the job ran.

    Attributes:
        files: one result per input file.
        backend: ``serial``, ``pool`` or ``dask``.
        workers: processes used (Dask: the cluster's workers).
        wall_s: wall time of the whole job (pool or cluster start-up included), s.
    """

    files: list[FileResult]
    backend: str = "serial"
    workers: int = 1
    wall_s: float = 0.0

    @property
    def failed(self) -> list[FileResult]:
        return [r for r in self.files if r.status == FAILED]

    @property
    def flagged(self) -> bool:
        return any(r.flagged for r in self.files)

    def totals(self) -> dict[str, Any]:
        done = [r for r in self.files if r.status == SCANNED]
        steps = sum(int(r.counts.get("steps") or 0) for r in done)
        return {
            "files": len(self.files),
            "scanned": len(done),
            "skipped": sum(r.status == SKIPPED for r in self.files),
            "failed": len(self.failed),
            "flagged_files": sum(r.flagged > 0 for r in self.files),
            "steps_scanned": steps,
            "backend": self.backend,
            "workers": self.workers,
            "wall_s": self.wall_s,
            "files_per_s": len(done) / self.wall_s if self.wall_s > 0 else None,
            "steps_per_s": steps / self.wall_s if self.wall_s > 0 else None,
        }

    def to_dict(self) -> dict[str, Any]:
        return {"files": [r.to_dict() for r in self.files], "summary": self.totals()}


def viewer_running(host: str = "127.0.0.1", port: int = DEFAULT_VIEWER_PORT, timeout: float = 0.2) -> bool:
    """True when something accepts connections on the Rerun viewer's default gRPC port."""
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def output_paths(log_path: str, out: str | None, out_dir: str | None) -> tuple[str, str]:
    """(sidecar, rrd) paths for one log: beside it, in ``out_dir``, or at ``out``."""
    from oodd_logs.view.sidecar import sidecar_path

    if out is not None:
        sidecar = out
    elif out_dir is not None:
        sidecar = os.path.join(out_dir, os.path.basename(sidecar_path(log_path)))
    else:
        sidecar = sidecar_path(log_path)
    base = sidecar[: -len(".mcap")] if sidecar.endswith(".mcap") else sidecar
    return sidecar, base + ".rrd"


def resolve_rerun_target(target: str, rrd_path: str, *, several_processes: bool = False) -> str:
    """Turn ``auto`` into ``connect`` or ``save:RRD`` and ``save`` into ``save:RRD``; others pass through.

    With several processes ``auto`` always saves: one viewer connection per file from many
    workers at once is not what a fleet scan wants, and a file can be opened later.
    """
    if target == "auto":
        return f"save:{rrd_path}" if several_processes or not viewer_running() else "connect"
    if target == "save":
        return f"save:{rrd_path}"
    return target


def output_options(job: ScanJob, autocast: bool) -> dict[str, Any]:
    """What, besides the input and the model, decides a sidecar's contents (stored in it, so a
    rescan with other options is not mistaken for work already done)."""
    opts = {k: v for k, v in asdict(job.config).items() if k not in _SPEED_ONLY}
    opts["precision"] = "bf16" if autocast else "fp32"
    opts["steps"] = bool(job.sidecar_steps)
    return opts


def _options_json(opts: dict[str, Any]) -> str:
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
        and md.get("scan_options") == _options_json(options)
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


def already_done(path: str, job: ScanJob, artifact_sha256: str) -> FileResult | None:
    """A :data:`SKIPPED` result if ``path``'s sidecar is up to date (and its ``.rrd`` exists when
    the job saves one), else None. Reads the input once to hash it and the sidecar's summary."""
    t0 = time.perf_counter()
    if not os.path.isfile(path):
        return None
    sidecar, rrd = output_paths(path, job.out, job.out_dir)
    target = resolve_rerun_target(job.rerun, rrd, several_processes=job.distributed)
    counts = sidecar_up_to_date(sidecar, file_sha256(path), artifact_sha256, output_options(job, _autocast_for(job.config)))
    if counts is None:
        return None
    if target.startswith("save:") and not os.path.exists(target[len("save:") :]):
        return None  # the annotations are there but the recording asked for is not: redo both
    return FileResult(
        path,
        status=SKIPPED,
        sidecar=sidecar,
        rerun=target if target != "none" else None,
        counts=counts,
        seconds=time.perf_counter() - t0,
        worker=_worker_name(),
    )


def _worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _on_cuda(config: ScanConfig) -> bool:
    """Whether the scan's model runs on a GPU (``--device cuda``, or ``auto`` with one present)."""
    if config.device == "cpu":
        return False
    import torch

    return config.device == "cuda" or torch.cuda.is_available()


def _autocast_for(config: ScanConfig) -> bool:
    """Whether the scan will run under bf16 autocast (mirrors :class:`oodd_logs.scan.core.ScanConfig`)."""
    if config.precision == "bf16":
        return True
    if config.precision == "fp32":
        return False
    return _on_cuda(config)  # auto: bf16 on a GPU


def scan_one(
    path: str,
    job: ScanJob,
    artifact: Any,
    artifact_sha256: str,
    *,
    on_episode: Callable[[str, EpisodeSummary], None] | None = None,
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
        error_workers, error_threads: processes (and torch threads each) computing the model's
            errors for this one file (:class:`~oodd_logs.scan.errorpool.ErrorPool`); 1 = here.
        raise_errors: let an :class:`OoddError` propagate (one-file scans) instead of returning
            a failed result. Errors that are not :class:`OoddError` are returned as failed
            results too unless ``raise_errors``: one bad file must not stop a fleet scan.
    """
    from oodd_logs.view.sidecar import SidecarWriter
    from oodd_logs.view.viewer import RerunSink, discard_recording, finish_recording, open_recording

    t_start = time.perf_counter()
    sidecar, rrd = output_paths(path, job.out, job.out_dir)
    result = FileResult(path, sidecar=sidecar, worker=_worker_name())
    rec = target = None
    try:
        target = resolve_rerun_target(job.rerun, rrd, several_processes=job.distributed)
        result.rerun = target if target != "none" else None
        saved = target[len("save:") :] if target.startswith("save:") else None
        _check_outputs(path, job, sidecar, saved, writing=False)
        options = output_options(job, _autocast_for(job.config))
        if not job.force:
            done = already_done(path, job, artifact_sha256)
            if done is not None:
                return done
        notes: list[str] = []
        _check_outputs(path, job, sidecar, saved, writing=True, warn=notes.append)
        # one stable id per (log, model): re-scanning replaces, not piles up, in the viewer
        rid = str(uuid.uuid5(uuid.NAMESPACE_URL, f"oodd-logs:{os.path.abspath(path)}:{artifact_sha256}"))
        rec = open_recording(target, recording_id=rid)
        metadata = {"model": os.path.basename(job.model), "scan_options": _options_json(options)}
        sinks: list[Any] = [SidecarWriter(sidecar, metadata=metadata, steps=job.sidecar_steps)]
        rerun_sink = RerunSink(rec, sidecar=sidecar) if rec is not None else None
        if rerun_sink is not None:
            sinks.append(rerun_sink)

        def episode_cb(s: EpisodeSummary) -> None:
            if on_episode is not None:
                on_episode(path, s)

        outcome = scan_file(
            path, artifact, job.config, sinks=sinks, on_episode=episode_cb, artifact_sha256=artifact_sha256,
            error_workers=error_workers, error_threads=error_threads,
        )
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
        result.sidecar = result.rerun = None
    result.seconds = time.perf_counter() - t_start
    return result


def _check_outputs(
    path: str,
    job: ScanJob,
    sidecar: str,
    rrd: str | None,
    *,
    writing: bool,
    warn: Callable[[str], None] | None = None,
) -> None:
    """The output policy (:func:`oodd_logs.io.fileio.check_output`) for one log's sidecar and,
    when the job saves one, its ``.rrd``: neither over the log, the model or each other."""
    from oodd_logs.io.fileio import RRD, SIDECAR, check_output

    inputs = [path, job.model]
    check_output(sidecar, SIDECAR, inputs=inputs, outputs=[rrd], source=path, force=job.overwrite,
                 writing=writing, warn=warn)
    if rrd is not None:
        check_output(rrd, RRD, inputs=inputs, outputs=[sidecar], force=job.overwrite, writing=writing, warn=warn)


def _check_job(files: Sequence[str], job: ScanJob) -> None:
    """Refuse, before any work, what cannot be done right."""
    if job.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {job.workers}")
    if job.threads is not None and job.threads < 1:
        raise ConfigError(f"--threads must be >= 1, got {job.threads}")
    if job.out is not None and len(files) != 1:
        raise ConfigError("-o/--out names one sidecar; with several input files use --out-dir")
    if job.out_dir is not None and os.path.exists(job.out_dir) and not os.path.isdir(job.out_dir):
        raise ConfigError(f"{job.out_dir}: --out-dir is a file, not a folder")
    kind = job.rerun.split(":", 1)[0].lower()
    if job.rerun.startswith("save:") and len(files) != 1:
        raise ConfigError(
            f"--rerun {job.rerun} names one .rrd file; with several input files use --rerun save "
            "(or auto): each file's .rrd goes beside its sidecar"
        )
    # one file with --workers > 1 splits its snippets over processes but writes from this one
    several_writers = job.scheduler is not None or (job.workers > 1 and len(files) > 1)
    if several_writers and kind in ("connect", "spawn"):
        raise ConfigError(
            f"--rerun {job.rerun} streams from one process; with --workers > 1 or --scheduler each "
            "worker saves its file's .rrd beside its sidecar (--rerun auto or save): open them with "
            "`rerun FILE.oodd.rrd`, or scan with --workers 1 to stream to a viewer"
        )
    # never two writers on one file: two inputs may not share a sidecar (same name, one --out-dir)
    owner: dict[str, str] = {}
    for f in files:
        side = os.path.abspath(output_paths(f, job.out, job.out_dir)[0])
        if side in owner:
            raise ConfigError(f"{owner[side]} and {f} would both write {side}; give them separate output folders")
        owner[side] = f
    # no output over an input of the run or over a file of another kind: refused before any work
    names: dict[str, str] = {}
    for f in files:  # every input by resolved path and by device/inode (symlinks, hardlinks)
        names[os.path.realpath(f)] = f
        if os.path.exists(f):
            st = os.stat(f)
            names[f"{st.st_dev}:{st.st_ino}"] = f
    for f in files:
        sidecar, rrd = output_paths(f, job.out, job.out_dir)
        saved = job.rerun[len("save:") :] if job.rerun.startswith("save:") else rrd if kind == "save" else None
        _check_outputs(f, job, sidecar, saved, writing=False)
        for out in (sidecar, saved):
            if out is None:
                continue
            keys = [os.path.realpath(out)]
            if os.path.exists(out):
                st = os.stat(out)
                keys.append(f"{st.st_dev}:{st.st_ino}")
            hit = next((names[k] for k in keys if k in names), None)
            if hit is not None:
                raise ConfigError(f"{out}: is the log {hit} this run reads; refusing to write over it")


def run_scan(
    inputs: Sequence[str],
    job: ScanJob,
    *,
    on_start: Callable[[list[str]], None] | None = None,
    on_episode: Callable[[str, EpisodeSummary], None] | None = None,
    on_file: Callable[[FileResult], None] | None = None,
) -> ScanReport:
    """Scan every log named by ``inputs`` (files, folders, globs; see
    :func:`oodd_logs.scan.parallel.expand_inputs`) and write their sidecars and Rerun output.

    Files run in this process (``job.workers == 1``), on a local spawn-context process pool, or
    on a Dask cluster (``job.scheduler``). A sidecar that is up to date (same input hash,
    artifact hash and options, complete) is not recomputed unless ``job.force``.

    With one input naming one file, an error propagates (the CLI prints it as one line). With
    several files, a file that fails is recorded in its :class:`FileResult` and the others go on.

    Args:
        on_start: called once with the expanded file list, before any scanning.
        on_episode: called after each scanned episode (in-process scans only).
        on_file: called with each file's result as it completes (completion order).
    """
    from oodd_logs.scan import parallel
    from oodd_logs.model.artifact import Artifact

    files = parallel.expand_inputs(inputs)
    if job.workers is None:
        job = replace(job, workers=auto_workers(files, job))
    _check_job(files, job)
    if job.out_dir is not None:
        try:
            os.makedirs(job.out_dir, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"{job.out_dir}: cannot write: {exc.strerror or exc}") from None
    # one file named as such: its error is the command's (one line), whether or not its snippets
    # go to worker processes (this process still reads and writes it)
    single = len(inputs) == 1 and len(files) == 1 and job.scheduler is None and not parallel.is_pattern(inputs[0])
    # Load here whatever the backend: a missing or unfitted model is one clear error up front,
    # not one per file from every worker.
    artifact = Artifact.load(job.model)
    if artifact.inference is None:
        raise ConfigError(f"{job.model}: the model has no inference masks or detectors yet; run `oodd-logs fit` first")
    artifact_hash = artifact.sha256()
    if on_start is not None:
        on_start(files)
    t0 = time.perf_counter()
    if job.scheduler is not None:
        results, workers = parallel.run_dask(files, job, artifact_hash, on_file=on_file)
        backend = "dask"
    elif job.workers > 1 and len(files) > 1:
        # Skip finished files here: a rerun after an interruption should not start a pool of
        # processes (each importing torch and loading the model) only to find nothing to do.
        slots: list[FileResult | None] = [None] * len(files)
        for i, path in enumerate(files):
            done = None if job.force else already_done(path, job, artifact_hash)
            if done is not None:
                slots[i] = done
                if on_file is not None:
                    on_file(done)
        todo = [i for i, r in enumerate(slots) if r is None]
        workers = min(job.workers, len(todo))
        # checked above already: the workers need not hash the inputs again
        fresh_job = replace(job, force=True)
        if len(todo) > 1:
            fresh = parallel.run_pool(
                [files[i] for i in todo], fresh_job, artifact_hash, workers=workers, on_file=on_file
            )
            backend = "pool"
        else:  # one file left: its snippets, not files, go to the workers
            fresh = [
                scan_one(files[i], replace(fresh_job, workers=1), artifact, artifact_hash, on_episode=on_episode,
                         error_workers=job.workers, error_threads=job.threads or 1)
                for i in todo
            ]
            for r in fresh:
                if on_file is not None:
                    on_file(r)
            backend = "snippet-pool" if todo else "serial"
        for i, r in zip(todo, fresh, strict=True):
            slots[i] = r
        results = [r for r in slots if r is not None]
    elif job.workers > 1:  # one file: its snippets go to a pool of processes, this one writes
        results, backend, workers = [], "snippet-pool", job.workers
        r = scan_one(files[0], replace(job, workers=1), artifact, artifact_hash, on_episode=on_episode,
                     raise_errors=single, error_workers=job.workers, error_threads=job.threads or 1)
        results.append(r)
        if on_file is not None:
            on_file(r)
    else:
        results, backend, workers = [], "serial", 1
        with parallel.torch_threads(job.threads):
            for path in files:
                r = scan_one(path, job, artifact, artifact_hash, on_episode=on_episode, raise_errors=single)
                results.append(r)
                if on_file is not None:
                    on_file(r)
    return ScanReport(results, backend=backend, workers=workers, wall_s=time.perf_counter() - t0)
