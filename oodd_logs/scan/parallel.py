"""Scanning many logs at once: on a local process pool or on a Dask cluster.

Scanning is embarrassingly parallel over files, so both backends map ONE function,
:func:`scan_file_task`, over the file list. It lives in this importable module (spawned pool
workers and Dask workers import it by name), keeps the model loaded once per process, and
returns a small picklable :class:`~oodd_logs.scan.onefile.FileResult` (summaries, never arrays).
Each file is owned by the one task that scans it, which alone writes its sidecar and ``.rrd``.

Why processes and not threads: the per-snippet work is many small matmuls, which scale worse
across torch threads than across processes with one thread each (measured in
``benchmarks/results/scan_speed.md``).
"""

from __future__ import annotations

import contextlib
import glob
import multiprocessing
import os
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from oodd_logs.errors import ArtifactError, ConfigError, OoddError
from oodd_logs.io.bags import bag_folder
from oodd_logs.runtime.termination import signals_deferred
from oodd_logs.scan.onefile import FAILED, FileResult, ScanJob, scan_one, worker_name

__all__ = [
    "expand_inputs",
    "is_pattern",
    "init_worker",
    "scan_file_task",
    "run_pool",
    "run_dask",
    "torch_threads",
]

_SIDECAR_SUFFIX = ".oodd.mcap"

# Per-process model cache: (model path, sha256) -> artifact. One entry: a worker serves one job.
_cache: dict[tuple[str, str], Any] = {}
_cache_lock = threading.Lock()  # Dask runs tasks on threads; load the model once, not once per thread
_init_error: str | None = None


# --------------------------------------------------------------------------------------- inputs
def is_pattern(arg: str) -> bool:
    """True for a glob pattern (``*``, ``?``, ``[``) or a folder that is not a ROS 2 bag, i.e. an
    input that stands for files."""
    return any(c in arg for c in "*?[") or (os.path.isdir(arg) and bag_folder(arg) is None)


def _is_log(name: str) -> bool:
    # sidecars are outputs, and dot-files are other writers' temporary files in progress
    if os.path.basename(name).startswith(".") or name.endswith(_SIDECAR_SUFFIX):
        return False
    return name.endswith((".mcap", ".bag"))


def _walk(folder: str) -> list[str]:
    if bag_folder(folder) is not None and os.path.isdir(folder):
        return [folder]  # a ROS 2 bag: one log, its files are not logs of their own
    found = []
    for root, dirs, names in os.walk(folder):
        bags = sorted(d for d in dirs if not d.startswith(".") and bag_folder(os.path.join(root, d)) is not None)
        dirs[:] = sorted(d for d in dirs if not d.startswith(".") and d not in bags)
        entries = sorted([*(n for n in names if _is_log(n)), *bags])
        found.extend(os.path.join(root, n) for n in entries)
    return found


def expand_inputs(inputs: Sequence[str]) -> list[str]:
    """The log files named by ``inputs``, in order, each once.

    * a folder: every ``*.mcap`` and ``*.bag`` under it and every ROS 2 bag folder (recursively,
      sorted), except ``*.oodd.mcap`` sidecars and dot-files (temporary files of writers in
      progress); a ROS 2 bag folder itself is one log;
    * a glob (``logs/*/run*.mcap``, ``**`` recursive): the same filter over its matches;
    * anything else: taken as one file, as given (a missing file fails in the scan, naming it).

    Raises:
        ConfigError: a folder or glob that names no log.
    """
    files: list[str] = []
    for arg in inputs:
        arg = os.fspath(arg)
        if os.path.isdir(arg):
            found = _walk(arg)
            if not found:
                raise ConfigError(f"{arg}: no logs (.mcap, .bag, ROS 2 bag folders) in this folder (sidecars *.oodd.mcap are not inputs)")
        elif is_pattern(arg):
            found = []
            for m in sorted(glob.glob(arg, recursive=True)):
                found.extend(_walk(m) if os.path.isdir(m) else [m] if _is_log(m) else [])
            if not found:
                raise ConfigError(f"{arg}: the pattern matches no log (.mcap, .bag, ROS 2 bag folder)")
        else:
            found = [arg]
        files.extend(found)
    seen: set[str] = set()
    unique = []
    for f in files:  # the same file named twice (a folder and a glob) is scanned once
        key = os.path.realpath(f)
        if key not in seen:
            seen.add(key)
            unique.append(f)
    return unique


# ------------------------------------------------------------------------------------ one worker
@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run a block with ``n`` torch threads (None: leave torch's setting), then restore it."""
    if n is None:
        yield
        return
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _artifact(model: str, sha256: str) -> Any:
    """The artifact at ``model``, loaded once per process, checked to be the file the client hashed."""
    from oodd_logs.model.artifact import Artifact

    key = (model, sha256)
    with _cache_lock:
        art = _cache.get(key)
        if art is None:
            art = Artifact.load(model)
            got = art.sha256()
            if got != sha256:
                raise ArtifactError(
                    f"{model}: worker {worker_name()} reads a different file (sha256 {got[:12]}...) than the "
                    f"client hashed ({sha256[:12]}...); every worker must see the same artifact at that path"
                )
            _cache.clear()
            _cache[key] = art
        return art


def init_worker(model: str, artifact_sha256: str, threads: int) -> None:
    """Pool initializer: set torch's threads and load the model once for this process.

    A failure is kept and reported by every task of this worker as a failed file, instead of
    breaking the pool (which would hide the reason).
    """
    global _init_error
    from oodd_logs.runtime.allocator import tune_allocator
    from oodd_logs.runtime.termination import die_with_parent

    die_with_parent()  # first: an orphan would block on its task queue forever
    tune_allocator()  # this process is ours: the CPU forward passes reuse heap blocks
    import torch

    torch.set_num_threads(threads)
    try:
        _artifact(model, artifact_sha256)
    except OoddError as exc:
        _init_error = str(exc)


def scan_file_task(path: str, job: ScanJob, artifact_sha256: str, threads: int | None = None) -> FileResult:
    """The mapped per-file function: scan ``path`` in this process and return its summary.

    Args:
        path: the input log.
        job: the scan job (``job.rerun`` is resolved here, where the file is written).
        artifact_sha256: hash of the artifact as the client saw it; a worker that reads another
            file at ``job.model`` fails the file instead of scanning with another model.
        threads: torch threads to set first, and the allocator tuned (Dask tasks, in a worker
            process of the cluster; pool workers do both in :func:`init_worker`).

    Returns:
        A :class:`FileResult` without episode arrays; errors come back inside it, never raised.
    """
    t0 = time.perf_counter()
    if _init_error is not None:
        return FileResult(path, status=FAILED, error=_init_error, worker=worker_name())
    try:
        if threads is not None:
            import torch

            from oodd_logs.runtime.allocator import tune_allocator

            tune_allocator()
            torch.set_num_threads(threads)
        artifact = _artifact(job.model, artifact_sha256)
    except OoddError as exc:
        return FileResult(path, status=FAILED, error=str(exc), worker=worker_name(), seconds=time.perf_counter() - t0)
    result = scan_one(path, job, artifact, artifact_sha256)
    if result.outcome is not None:
        result.outcome.scan.episodes = []  # the spans travel in the summaries; arrays stay here
    return result


def _died(path: str, exc: BaseException) -> FileResult:
    return FileResult(
        path,
        status=FAILED,
        error=f"{path}: the worker scanning it died ({type(exc).__name__}: {exc}); killed for memory? "
        "Rerun the scan: files already done are skipped",
    )


# ----------------------------------------------------------------------------------- local pool
def run_pool(
    files: Sequence[str],
    job: ScanJob,
    artifact_sha256: str,
    *,
    workers: int,
    on_file: Callable[[FileResult], None] | None = None,
) -> list[FileResult]:
    """Scan ``files`` on a pool of ``workers`` spawned processes; results in input order.

    Each worker runs :func:`init_worker` once (``job.threads`` torch threads, default 1; the
    model loaded once), then takes files one by one. Largest files go first so that one big file
    at the end does not leave the other workers idle.
    """
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    threads = job.threads or 1
    # spawn, not fork: a forked torch (OpenMP threads, maybe CUDA) is not safe to use
    ctx = multiprocessing.get_context("spawn")
    order = sorted(range(len(files)), key=lambda i: -_size(files[i]))
    results: list[FileResult | None] = [None] * len(files)
    ex = ProcessPoolExecutor(
        max_workers=workers, mp_context=ctx, initializer=init_worker, initargs=(job.model, artifact_sha256, threads)
    )
    try:
        with signals_deferred():  # a submit may start a worker: never cut its start-up pipe
            futs = {ex.submit(scan_file_task, files[i], job, artifact_sha256): i for i in order}
        for fut in as_completed(futs):
            i = futs[fut]
            try:
                r = fut.result()
            except BrokenProcessPool as exc:
                r = _died(files[i], exc)
            r.path = files[i]
            results[i] = r
            if on_file is not None:
                on_file(r)
    except BaseException:
        # Ctrl-C reaches the workers too (same process group): their sinks remove temp files
        ex.shutdown(wait=False, cancel_futures=True)
        raise
    ex.shutdown(wait=True)
    return [r for r in results if r is not None]


def _size(path: str) -> int:
    try:
        return os.path.getsize(path)
    except OSError:
        return 0


# ------------------------------------------------------------------------------------------ Dask
def run_dask(
    files: Sequence[str],
    job: ScanJob,
    artifact_sha256: str,
    *,
    on_file: Callable[[FileResult], None] | None = None,
    connect_timeout_s: float = 10.0,
) -> tuple[list[FileResult], int]:
    """Scan ``files`` on the Dask cluster at ``job.scheduler``; results in input order.

    Paths (logs, model, output folder) are sent as absolute paths: the workers must see the
    same files at the same paths (a shared file system). Each worker process loads the model
    once, on its first file. Results come back to this client, which reports them.

    Returns:
        ``(results, number of workers the cluster had at the start)``.

    Raises:
        ConfigError: Dask is not installed, or the scheduler cannot be reached.
    """
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise ConfigError("--scheduler needs Dask distributed: pip install 'oodd-logs[dask]'") from None
    from dataclasses import replace

    # workers may run in other folders: everything they open or write goes as an absolute path
    remote = replace(
        job,
        model=os.path.abspath(job.model),
        out=None if job.out is None else os.path.abspath(job.out),
        out_dir=None if job.out_dir is None else os.path.abspath(job.out_dir),
    )
    try:
        client = Client(job.scheduler, timeout=connect_timeout_s)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ConfigError(f"{job.scheduler}: cannot reach the Dask scheduler ({type(exc).__name__}: {exc})") from None
    results: list[FileResult | None] = [None] * len(files)
    futs: list[Any] = []
    try:
        n_workers = len(client.scheduler_info(n_workers=-1).get("workers", {}))
        order = sorted(range(len(files)), key=lambda i: -_size(files[i]))
        futs = client.map(
            scan_file_task,
            [os.path.abspath(files[i]) for i in order],
            job=remote,
            artifact_sha256=artifact_sha256,
            threads=job.threads or 1,
            pure=False,  # a rescan after --force must run again, not reuse a cached result
        )
        index = {f.key: i for f, i in zip(futs, order, strict=True)}
        for fut in as_completed(futs):
            i = index[fut.key]
            try:
                r = fut.result()
            except Exception as exc:  # KilledWorker, lost connection: one file fails
                r = _died(files[i], exc)
            r.path = files[i]
            results[i] = r
            if on_file is not None:
                on_file(r)
    except BaseException:
        if futs:  # Ctrl-C: do not leave the cluster scanning for nobody
            client.cancel(futs)
        raise
    finally:
        client.close()
    return [r for r in results if r is not None], n_workers
