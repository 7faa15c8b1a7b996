"""The ``scan`` job: logs in, a sidecar MCAP and a Rerun recording out for each.

Expands the inputs, checks the job before any work, skips files whose sidecar is already up to
date, and runs the files one after another in this process, on a local process pool
(``workers > 1``) or on a Dask cluster (``scheduler``), so the CLI only parses and prints. One
file's scan is :func:`oodd_logs.scan.onefile.scan_one`; :mod:`oodd_logs.scan.parallel` maps it
over files in other processes.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

from oodd_logs.errors import ConfigError
from oodd_logs.io.bags import bag_folder
from oodd_logs.scan import parallel
from oodd_logs.scan.core import EpisodeSummary
from oodd_logs.scan.onefile import (
    FAILED,
    SCANNED,
    SKIPPED,
    FileResult,
    ScanJob,
    already_done,
    check_outputs,
    on_cuda,
    output_options,
    output_paths,
    rerun_kind,
    resolve_rerun_target,
    scan_one,
    sidecar_up_to_date,
    viewer_running,
)
from oodd_logs.view.foxglove_layout import layout_path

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
    "auto_workers",
    "usable_cores",
]


#: ``--workers auto`` splits one file over the cores from this size on; below it the workers'
#: start-up (torch import, model) is not won back (benchmarks/results/scan_speed.md).
AUTO_SPLIT_BYTES = 1 << 20
#: ``--workers auto`` starts at most this many processes, and no more than fit in the available
#: memory at :data:`WORKER_MEMORY_BYTES` each (a CPU worker's resident size with torch and a
#: preset model, with headroom; benchmarks/results/scan_speed.md)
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
    if cores < 2 or on_cuda(job.config):
        return 1
    if len(files) > 1:
        return 1 if rerun_kind(job.rerun)[0] in ("connect", "spawn") else cores
    try:
        size = os.path.getsize(files[0])
    except OSError:  # the scan reports a missing file itself
        return 1
    return cores if size >= AUTO_SPLIT_BYTES else 1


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

def _check_job(files: Sequence[str], job: ScanJob) -> None:
    """Refuse, before any work, what cannot be done right."""
    if job.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {job.workers}")
    if job.threads is not None and job.threads < 1:
        raise ConfigError(f"--threads must be >= 1, got {job.threads}")
    if job.out is not None and job.out_dir is not None:
        raise ConfigError("-o/--out and --out-dir exclude each other: -o names one sidecar, --out-dir a folder for them")
    if job.out is not None and len(files) != 1:
        raise ConfigError("-o/--out names one sidecar; with several input files use --out-dir")
    if job.out_dir is not None and os.path.exists(job.out_dir) and not os.path.isdir(job.out_dir):
        raise ConfigError(f"{job.out_dir}: --out-dir is a file, not a folder")
    kind, arg = rerun_kind(job.rerun)
    if kind == "save" and arg and len(files) != 1:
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
    bags: dict[str, str] = {}  # ROS 2 bag folders read: nothing is written inside one
    for f in files:  # every input by resolved path and by device/inode (symlinks, hardlinks)
        names[os.path.realpath(f)] = f
        if os.path.exists(f):
            st = os.stat(f)
            names[f"{st.st_dev}:{st.st_ino}"] = f
        folder = bag_folder(f) if os.path.exists(f) else None
        if folder is not None:
            bags[os.path.realpath(folder)] = f
    for f in files:
        if not os.path.exists(f):
            continue  # a missing input fails in its scan, named as missing (not as an output folder)
        sidecar, rrd = output_paths(f, job.out, job.out_dir)
        saved = (arg or rrd) if kind == "save" else None
        check_outputs(f, job, sidecar, saved, writing=False)
        for out in (sidecar, saved, layout_path(sidecar) if job.layout else None):
            if out is None:
                continue
            keys = [os.path.realpath(out)]
            if os.path.exists(out):
                st = os.stat(out)
                keys.append(f"{st.st_dev}:{st.st_ino}")
            hit = next((names[k] for k in keys if k in names), None)
            if hit is not None:
                raise ConfigError(f"{out}: is the log {hit} this run reads; refusing to write over it")
            inside = next((b for b in bags if os.path.realpath(out).startswith(b + os.sep)), None)
            if inside is not None:
                raise ConfigError(f"{out}: is inside the ROS 2 bag {bags[inside]} this run reads; "
                                  "write the sidecar beside the bag (the default) or elsewhere")


def run_scan(
    inputs: Sequence[str],
    job: ScanJob,
    *,
    on_start: Callable[[list[str]], None] | None = None,
    on_episode: Callable[[str, EpisodeSummary], None] | None = None,
    on_snippets: Callable[[str, int, int, int], None] | None = None,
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
        on_snippets: ``(path, episode_id, done, total)`` as an episode's snippets are scored
            (in-process scans only).
        on_file: called with each file's result as it completes (completion order).
    """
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
            done = None if job.force else already_done(path, job, artifact_hash,
                                                        fitted_precision=artifact.inference.precision)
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
                scan_one(files[i], replace(fresh_job, workers=1), artifact, artifact_hash, on_episode=on_episode, on_snippets=on_snippets,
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
        r = scan_one(files[0], replace(job, workers=1), artifact, artifact_hash, on_episode=on_episode, on_snippets=on_snippets,
                     raise_errors=single, error_workers=job.workers, error_threads=job.threads or 1)
        results.append(r)
        if on_file is not None:
            on_file(r)
    else:
        results, backend, workers = [], "serial", 1
        with parallel.torch_threads(job.threads):
            for path in files:
                r = scan_one(path, job, artifact, artifact_hash, on_episode=on_episode, on_snippets=on_snippets, raise_errors=single)
                results.append(r)
                if on_file is not None:
                    on_file(r)
    return ScanReport(results, backend=backend, workers=workers, wall_s=time.perf_counter() - t0)
