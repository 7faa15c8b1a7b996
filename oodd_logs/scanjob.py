"""The ``scan`` job: files in, a sidecar MCAP and a Rerun recording out for each.

Composes :func:`oodd_logs.scan.scan_file` with the two sinks (:class:`SidecarWriter`,
:class:`RerunSink`) and decides where the outputs go, so the CLI only parses and prints.
"""

from __future__ import annotations

import os
import socket
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from oodd_logs.errors import ConfigError, OoddError
from oodd_logs.scan import EpisodeSummary, ScanConfig, ScanOutcome, scan_file

__all__ = ["ScanJob", "FileResult", "run_scan", "output_paths", "resolve_rerun_target", "viewer_running"]

DEFAULT_VIEWER_PORT = 9876


@dataclass
class ScanJob:
    """Where a scan reads its model and writes its outputs.

    Attributes:
        model: path of a fitted artifact.
        config: how to scan (stride, threshold family, batch size, device).
        out: sidecar path (one input file only); default ``RUN.oodd.mcap`` beside the log.
        out_dir: folder for the sidecars (and ``.rrd`` files) instead of beside each log.
        rerun: ``auto`` (connect to a viewer listening on the default port, else save an
            ``.rrd`` next to the sidecar), ``save:PATH.rrd``, ``spawn``, ``connect[:URL]``, ``none``.
        sidecar_steps: also write the per-step ``/oodd/steps`` topic.
    """

    model: str
    config: ScanConfig = field(default_factory=ScanConfig)
    out: str | None = None
    out_dir: str | None = None
    rerun: str = "auto"
    sidecar_steps: bool = True


@dataclass
class FileResult:
    """One input file's outcome: the scan and where its outputs went, or the error."""

    path: str
    outcome: ScanOutcome | None = None
    sidecar: str | None = None
    rerun: str | None = None
    error: str | None = None

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"file": self.path, "sidecar": self.sidecar, "rerun": self.rerun, "error": self.error}
        if self.outcome is not None:
            d.update(self.outcome.to_dict())
            d["file"] = self.path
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
    from oodd_logs.annotations import sidecar_path

    if out is not None:
        sidecar = out
    elif out_dir is not None:
        sidecar = os.path.join(out_dir, os.path.basename(sidecar_path(log_path)))
    else:
        sidecar = sidecar_path(log_path)
    base = sidecar[: -len(".mcap")] if sidecar.endswith(".mcap") else sidecar
    return sidecar, base + ".rrd"


def resolve_rerun_target(target: str, rrd_path: str) -> str:
    """Turn ``auto`` into ``connect`` or ``save:RRD``; other targets pass through."""
    if target == "auto":
        return "connect" if viewer_running() else f"save:{rrd_path}"
    return target


def run_scan(
    files: Sequence[str],
    job: ScanJob,
    *,
    on_episode: Callable[[str, EpisodeSummary], None] | None = None,
    on_file: Callable[[FileResult], None] | None = None,
) -> list[FileResult]:
    """Scan each file, writing its sidecar and Rerun output.

    With one file, an error propagates (the CLI prints it as one line). With several, a file
    that fails is recorded in its :class:`FileResult` and the others go on.
    """
    from oodd_logs.annotations import SidecarWriter
    from oodd_logs.artifact import Artifact
    from oodd_logs.viewer import RerunSink, finish_recording, open_recording

    if job.out is not None and len(files) != 1:
        raise ConfigError("-o/--out names one sidecar; with several input files use --out-dir")
    if job.out_dir is not None and not os.path.isdir(job.out_dir):
        raise ConfigError(f"{job.out_dir}: output folder does not exist")
    artifact = Artifact.load(job.model)
    artifact_hash = artifact.sha256()
    results: list[FileResult] = []
    for path in files:
        sidecar, rrd = output_paths(path, job.out, job.out_dir)
        if os.path.abspath(sidecar) == os.path.abspath(path):
            raise ConfigError(f"{path}: the sidecar would overwrite the input log; choose another -o")
        target = resolve_rerun_target(job.rerun, rrd)
        result = FileResult(path, sidecar=sidecar, rerun=target if target != "none" else None)
        rec = None
        try:
            # one stable id per (log, model): re-scanning replaces, not piles up, in the viewer
            rid = str(uuid.uuid5(uuid.NAMESPACE_URL, f"oodd-logs:{os.path.abspath(path)}:{artifact_hash}"))
            rec = open_recording(target, recording_id=rid)
            sinks: list[Any] = [SidecarWriter(sidecar, metadata={"model": os.path.basename(job.model)}, steps=job.sidecar_steps)]
            if rec is not None:
                sinks.append(RerunSink(rec))

            def episode_cb(s: EpisodeSummary, _p: str = path) -> None:
                if on_episode is not None:
                    on_episode(_p, s)

            result.outcome = scan_file(
                path, artifact, job.config, sinks=sinks, on_episode=episode_cb, artifact_sha256=artifact_hash
            )
            if rec is not None:
                finish_recording(rec, target)
                rec = None
        except OoddError as exc:
            if len(files) == 1:
                raise
            result.error = str(exc)
            result.sidecar = result.rerun = None
        finally:
            if rec is not None:  # failed mid-file: close the stream, drop a partial .rrd
                _discard_recording(rec, target)
        results.append(result)
        if on_file is not None:
            on_file(result)
    return results


def _discard_recording(rec: Any, target: str) -> None:
    rec.disconnect()
    if target.startswith("save:"):
        tmp = target[len("save:") :] + ".tmp"
        if os.path.exists(tmp):
            os.remove(tmp)
