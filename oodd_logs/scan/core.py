"""Scan logs offline: every snippet of every episode through every detector.

The scan streams: one episode is read, encoded, cut into snippets (stride 1 by default), run
through the dynamics model under all inference masks in batched forward passes, judged by each
detector, merged into flagged spans, handed to the sinks (sidecar MCAP, Rerun), and then dropped
unless the caller asked to keep the arrays. Memory is bounded by one episode plus batches.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from oodd_logs.detect.alarms import alarm_spans
from oodd_logs.errors import ConfigError
from oodd_logs.io.foreign import open_log
from oodd_logs.io.logspec import resolve_spec
from oodd_logs.io.reader import Episode
from oodd_logs.runtime.precision import resolve_precision
from oodd_logs.scan.results import EpisodeScan, FileScan, Span

__all__ = [
    "ScanConfig",
    "ScanSink",
    "EpisodeSummary",
    "ScanTimings",
    "scan_file",
    "scan_episode",
    "file_sha256",
]


@dataclass
class ScanConfig:
    """How to scan.

    Attributes:
        stride: steps between snippet starts; 1 scores every step, larger trades resolution for speed.
        threshold: detector family (``intervals``, ``mean_std``, ``max``); None = the artifact's default.
        batch_size: snippets per forward pass (each pass runs all masks, so B x M sequences).
        device: ``auto`` (CUDA when present), ``cpu`` or ``cuda``.
        precision: ``auto`` (the precision the model was fitted at), ``fp32`` or ``bf16``. bf16
            on a device without bf16 units runs in fp32 with a warning
            (:func:`oodd_logs.runtime.precision.resolve_precision`); speed and error in
            ``benchmarks/results/scan_speed.md``.
        keep_arrays: keep every episode's per-snippet arrays and observations in the returned
            :class:`FileScan` (evaluation wants them; a scan of a huge log does not).
        log_spec: log-spec fields over the artifact's stored spec (``oodd_logs.io.logspec``); None =
            the artifact's spec, which is None for models trained on oodd-logs' own logs.
        alarm_rule: ``cusum`` or ``any-detector``: which rule turns judged snippets into the
            spans (alarms); None = the model's (``cusum`` where it has a fitted one). The
            per-snippet verdicts are the thesis's any-detector ones either way.
    """

    stride: int = 1
    threshold: str | None = None
    batch_size: int = 512
    device: str = "auto"
    keep_arrays: bool = False
    precision: str = "auto"
    log_spec: dict[str, Any] | None = None
    alarm_rule: str | None = None

    def __post_init__(self) -> None:
        if self.precision not in ("auto", "fp32", "bf16"):
            raise ConfigError(f"precision must be auto, fp32 or bf16, got {self.precision!r}")
        if self.stride < 1:
            raise ConfigError(f"stride must be >= 1, got {self.stride}")
        if self.batch_size < 1:
            raise ConfigError(f"batch size must be >= 1, got {self.batch_size}")
        if self.alarm_rule not in (None, "cusum", "any-detector"):
            raise ConfigError(f"alarm rule must be cusum or any-detector, got {self.alarm_rule!r}")


class ScanSink(Protocol):
    """Something that consumes a scan as it streams (sidecar writer, Rerun logger)."""

    def begin_file(self, scan: FileScan) -> None: ...
    def add_episode(self, scan: FileScan, episode: EpisodeScan) -> None: ...
    def finish_file(self, scan: FileScan) -> None: ...
    def abort(self) -> None: ...


@dataclass
class EpisodeSummary:
    """The per-episode line of the scan summary.

    ``first_detection_step`` / ``first_detection_ns`` are the first span's ``detected_at``: the
    last step (and its log time) of the first flagged window, the earliest moment the data
    showed anything; ``evidence_start`` is that window's first step.
    """

    episode_id: int
    first_step: int
    steps: int
    snippets: int
    flagged: int
    first_detection_step: int | None
    first_detection_ns: int | None
    longest_span: int
    spans: list[Span]
    onset_step: int | None = None
    start_ns: int = 0  #: log time of the episode run's first observation, ns
    evidence_start: int | None = None  #: first step of the first flagged window
    #: the delay ``evaluate`` reports (:func:`oodd_logs.detect.alarms.onset_delay`): steps from the
    #: onset to the first flagged window's last step at or after it; None without either
    onset_delay: int | None = None

    @property
    def flagged_share(self) -> float:
        return self.flagged / self.snippets if self.snippets else 0.0

    @property
    def first_alarm_offset(self) -> int | None:
        """Steps from the labelled onset to the first alarm, negative for a pre-onset alarm;
        None without an onset or an alarm."""
        if self.onset_step is None or self.first_detection_step is None:
            return None
        return self.first_detection_step - self.onset_step

    def to_dict(self) -> dict[str, Any]:
        return {
            "episode_id": self.episode_id,
            "first_step": self.first_step,
            "steps": self.steps,
            "snippets": self.snippets,
            "flagged": self.flagged,
            "flagged_share": self.flagged_share,
            "first_detection_step": self.first_detection_step,
            "first_detection_ns": self.first_detection_ns,
            "evidence_start": self.evidence_start,
            "longest_span": self.longest_span,
            "onset_step": self.onset_step,
            "first_alarm_offset": self.first_alarm_offset,
            "onset_delay": self.onset_delay,
            "start_ns": self.start_ns,
            "spans": [s.to_dict() for s in self.spans],
        }


@dataclass
class ScanTimings:
    """Wall time per stage, s."""

    read: float = 0.0
    inference: float = 0.0
    write: float = 0.0
    total: float = 0.0


@dataclass
class ScanOutcome:
    """A finished scan of one file: the scan, its summary lines and its timings."""

    scan: FileScan
    summaries: list[EpisodeSummary] = field(default_factory=list)
    timings: ScanTimings = field(default_factory=ScanTimings)

    @property
    def flagged(self) -> int:
        return sum(s.flagged for s in self.summaries)

    @property
    def snippets(self) -> int:
        return sum(s.snippets for s in self.summaries)

    @property
    def steps(self) -> int:
        return sum(s.steps for s in self.summaries)

    def to_dict(self) -> dict[str, Any]:
        sc = self.scan
        return {
            "file": sc.path,
            "episodes": len(self.summaries),
            "steps": self.steps,
            "snippets": self.snippets,
            "flagged": self.flagged,
            "flagged_share": self.flagged / self.snippets if self.snippets else 0.0,
            "spans": sum(len(s.spans) for s in self.summaries),
            "threshold_method": sc.threshold_method,
            "detectors": sc.detector_names,
            "feature_names": sc.feature_names,
            "has_ground_truth": sc.has_ground_truth,
            "unscanned": [{"episode_id": e, "observations": n} for e, n in sc.unscanned],
            "damaged": sc.damaged,
            "warnings": sc.warnings,
            "timings_s": vars(self.timings),
            "per_episode": [s.to_dict() for s in self.summaries],
        }


def file_sha256(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a log file or ROS 2 bag folder (the input log's identity in the sidecar)."""
    from oodd_logs.io.bags import bag_sha256

    return bag_sha256(path)


class _Scanner:
    """The artifact's model, masks and detectors, ready to judge episodes."""

    def __init__(self, artifact: Any, config: ScanConfig) -> None:
        from oodd_logs.detect.inference import fitted_state

        self.state = fitted_state(artifact)
        self.artifact = artifact
        self.config = config
        self.context_len = int(artifact.config.context_len)
        self.snippet_len = int(artifact.config.context_len + artifact.config.recon_len)
        self.method = self.state.resolve_method(config.threshold)
        self.masks = self.state.masks
        self.detectors = self.state.detectors_for(self.method)
        self.rule = config.alarm_rule or self.state.default_rule
        self.cusum = self.state.cusum_rule(self.method) if self.rule == "cusum" else None
        if self.rule == "cusum" and self.cusum is None:
            raise ConfigError(
                f"{self.state.source or 'the model'}: no fitted CUSUM alarm rule; refit it "
                "(`oodd-logs fit`) or scan with --alarm-rule any-detector"
            )
        # region features are computed where any method's CUSUM rule judges against state regions:
        # evaluation re-judges the same scan with every method
        self.needs_region = any(
            getattr(self.state.cusum_rule(m), "baseline_", None) is not None for m in self.state.methods)
        self.device = _device(config.device)
        # the intervals were fitted on errors of one precision: run at it unless told otherwise
        self.precision, self.precision_warning = resolve_precision(config.precision, self.state.precision, self.device)
        artifact.model.to(self.device)
        artifact.model.eval()
        self.feature_names = list(artifact.feature_names)
        self.scale = self.state.scale_for(artifact.model.num_state_variables)  # (V,)

    def snippets(self, ep: Episode, encoded: np.ndarray | None = None) -> np.ndarray:
        """The episode's snippets at the scan's stride: ``(S, Δ, F)`` float32 tokens (from
        ``encoded``, its ``encoder.encode``, where the caller has it)."""
        from oodd_logs.model.snippets import make_snippets

        tokens = self.artifact.encoder.encode(ep) if encoded is None else encoded
        return make_snippets(tokens, self.snippet_len, self.config.stride)

    def errors(
        self, snippets: np.ndarray, progress: Callable[[int], None] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(S, M)`` errors of the snippets under every mask and ``(S, V)`` errors of each state
        variable, from one set of forward passes in this process; ``progress`` gets the number of
        snippets done after each batch."""
        from oodd_logs.model.dynamics import snippet_errors

        return snippet_errors(
            self.artifact.model,
            snippets,
            self.masks,
            batch_size=self.config.batch_size,
            device=self.device,
            precision=self.precision,
            progress=progress,
            per_variable=True,
            whitening=self.state.whitening,
        )

    def judge(
        self, ep: Episode, errors: np.ndarray | None = None, variable_errors: np.ndarray | None = None,
        progress: Callable[[int, int], None] | None = None,
    ) -> EpisodeScan:
        """Score and judge one episode; ``errors`` (``(S, M)``) and ``variable_errors`` (``(S, V)``),
        from :meth:`errors` of :meth:`snippets`, if they were computed elsewhere (an
        :class:`~oodd_logs.scan.errorpool.ErrorPool`); ``progress(done, total)`` follows the
        snippets computed here."""
        from oodd_logs.model.snippets import snippet_starts
        from oodd_logs.scan.results import normalised_feature_errors, span_attribution

        starts = snippet_starts(ep.num_observations, self.snippet_len, self.config.stride) + ep.first_step
        # the episode's tokens, encoded once for the snippets made here and the region features
        encoded = self.artifact.encoder.encode(ep) if errors is None or self.needs_region else None
        if errors is None:
            snips = self.snippets(ep, encoded)
            total = len(snips)
            errors, variable_errors = self.errors(
                snips, None if progress is None else (lambda done: progress(done, total))
            )  # (S, M), (S, V)
        judged = self.state.judge(errors, self.method)
        flagged, score = judged.flagged, judged.score
        n_obs = ep.num_observations
        region = None
        if self.needs_region:
            from oodd_logs.detect.baseline import episode_region_features

            region = episode_region_features(self.artifact.encoder, ep, self.snippet_len, starts - ep.first_step,
                                             tokens=encoded)
        spans = alarm_spans(self.rule, self.cusum, ep.episode_id, starts, flagged, score, self.snippet_len,
                            ep.first_step, ep.log_times_ns, stride=self.config.stride, verdicts=judged.verdicts,
                            detector_names=[f"mask{m}" for m in range(len(self.detectors))], features=region)
        features = None
        if variable_errors is not None:
            features = normalised_feature_errors(variable_errors, self.scale, len(self.feature_names))
            spans = [replace(sp, attribution=span_attribution(self.feature_names, features, starts, flagged, sp,
                                                              self.snippet_len)) for sp in spans]
        acts = None if ep.actions is None else ep.actions.reshape(len(ep.actions), -1).astype(np.float64)
        return EpisodeScan(
            episode_id=ep.episode_id,
            first_step=ep.first_step,
            observations=ep.observations.reshape(n_obs, -1).astype(np.float64),
            actions=acts,
            log_times_ns=ep.log_times_ns,
            snippet_start=starts.astype(np.int64),
            errors=errors.astype(np.float64),
            verdicts=judged.verdicts,
            scores=judged.scores,
            flagged=flagged,
            score=score.astype(np.float64),
            spans=spans,
            observation_perturbed=ep.observation_perturbed,
            feature_errors=features,
            region=region,
        )


def _device(name: str) -> str:
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda was asked for, but torch sees no CUDA device")
    if name not in ("cpu", "cuda"):
        raise ConfigError(f"unknown device {name!r}; use auto, cpu or cuda")
    return name


def _component_names(header: Any, artifact: Any) -> tuple[list[str], list[str]]:
    """Observation and action names of a scanned log: the ones it records (a foreign log's field
    paths), else the ones the model's training logs recorded, else the known names of the log's
    environment, else the model's, else ``obs[i]`` / ``action[i]``."""
    from oodd_logs.io.names import ACTION_NAMES_KEY, OBSERVATION_NAMES_KEY, given_names, known_names

    model = artifact.header
    out = []
    for key, space, m_space, role, own, theirs in (
        (OBSERVATION_NAMES_KEY, header.observation_space, model.observation_space, "observation",
         header.component_names[0], model.component_names[0]),
        (ACTION_NAMES_KEY, header.action_space, model.action_space, "action",
         header.component_names[1], model.component_names[1]),
    ):
        fits = len(theirs) == len(own)
        if given_names(header.metadata.get(key), space) or not fits:
            out.append(own)
        elif given_names(model.metadata.get(key), m_space) or not known_names(header.env_id, space, role):
            out.append(theirs)
        else:
            out.append(own)
    return out[0], out[1]


def scan_episode(artifact: Any, episode: Episode, config: ScanConfig | None = None) -> EpisodeScan:
    """Judge one episode (at least Δ observations) with a fitted artifact: the arrays of every
    snippet (errors, verdicts, scores) and its flagged spans."""
    scanner = _Scanner(artifact, config or ScanConfig())
    if episode.num_observations < scanner.snippet_len:
        raise ConfigError(
            f"episode {episode.episode_id} has {episode.num_observations} observation(s); "
            f"the model judges snippets of {scanner.snippet_len}"
        )
    return scanner.judge(episode)


def scan_file(
    path: str | os.PathLike[str],
    artifact: Any,
    config: ScanConfig | None = None,
    *,
    sinks: Iterable[ScanSink] = (),
    on_episode: Callable[[EpisodeSummary], None] | None = None,
    on_snippets: Callable[[int, int, int], None] | None = None,
    artifact_sha256: str = "",
    error_workers: int = 1,
    error_threads: int = 1,
    input_sha256: str | None = None,
) -> ScanOutcome:
    """Scan one log with a fitted artifact, streaming each episode to the sinks.

    ``error_workers > 1`` computes the model's errors on that many processes (``error_threads``
    torch threads each, :class:`~oodd_logs.scan.errorpool.ErrorPool`) while this process reads, judges and writes:
    how one large log uses several cores. The result is the same as with one (CPU only; on
    CUDA the model runs here). ``input_sha256``: the log's hash when the caller has it already.
    ``on_snippets(episode_id, done, total)`` follows each episode's snippets as the model gets
    through them (once per batch; once per episode from a pool).

    Raises:
        LogFormatError: the file cannot be read at all.
        ConfigError / ArtifactError: the log's spaces do not match the artifact's, or no detectors.
    """
    config = config or ScanConfig()
    t_start = time.perf_counter()
    timings = ScanTimings()
    log = open_log(path, resolve_spec(config.log_spec, getattr(artifact, "log_spec", None)))
    header = log.header
    compat_warnings = artifact.check_compatible(header, source=log.path)
    scanner = _Scanner(artifact, config)
    dets = scanner.detectors
    obs_names, act_names = _component_names(header, artifact)
    scanner.feature_names = obs_names + (act_names if artifact.encoder.use_actions else [])
    scan = FileScan(
        path=log.path,
        snippet_len=scanner.snippet_len,
        context_len=scanner.context_len,
        detector_names=[f"mask{m}" for m in range(len(dets))],
        masks=np.asarray(scanner.masks, dtype=bool),
        intervals=[[(float(a), float(b)) for a, b in d.intervals_] for d in dets],
        thresholds=[float(d.threshold_) for d in dets],
        threshold_method=scanner.method,
        alarm_rule=scanner.rule,
        has_ground_truth=bool(getattr(log, "has_ground_truth", True)),
        observation_names=obs_names,
        action_names=act_names,
        feature_names=list(scanner.feature_names),
        artifact_sha256=artifact_sha256,
        input_sha256=input_sha256 or file_sha256(log.path),
    )
    sinks = list(sinks)
    outcome = ScanOutcome(scan, timings=timings)
    pool = None
    if error_workers > 1 and scanner.device == "cpu":
        from oodd_logs.scan.errorpool import ErrorPool

        pool = ErrorPool(
            artifact.model, scanner.masks, workers=error_workers, threads=error_threads,
            batch_size=config.batch_size, precision=scanner.precision, per_variable=True,
            whitening=scanner.state.whitening,
        )
    # episodes whose errors the pool is computing, oldest first: (episode, pending errors)
    waiting: deque[tuple[Episode, Any]] = deque()

    def finish(ep: Episode, errors: tuple[np.ndarray, np.ndarray] | None) -> None:
        t0 = time.perf_counter()
        progress = None if on_snippets is None else (lambda done, total: on_snippets(ep.episode_id, done, total))
        es = scanner.judge(ep, *(errors or (None, None)), progress)
        if errors is not None and on_snippets is not None:  # computed by the pool, all at once
            on_snippets(ep.episode_id, len(errors[0]), len(errors[0]))
        timings.inference += time.perf_counter() - t0
        t0 = time.perf_counter()
        for s in sinks:
            s.add_episode(scan, es)
        timings.write += time.perf_counter() - t0
        summary = _summarise(es, ep, scanner.snippet_len)
        outcome.summaries.append(summary)
        if on_episode is not None:
            on_episode(summary)
        if config.keep_arrays:
            scan.episodes.append(es)
        else:  # keep the spans, drop the arrays: memory stays bounded by one episode
            scan.episodes.append(_light(es))

    def finish_oldest() -> None:
        ep, pending = waiting.popleft()
        t0 = time.perf_counter()
        errors = pending.results()
        timings.inference += time.perf_counter() - t0
        finish(ep, errors)

    try:
        for s in sinks:
            s.begin_file(scan)
        episodes = log.iter_episodes()
        while True:
            t0 = time.perf_counter()
            ep = next(episodes, None)
            timings.read += time.perf_counter() - t0
            if ep is None:
                break
            if ep.num_observations < scanner.snippet_len:
                scan.unscanned.append((ep.episode_id, ep.num_observations))
                continue
            if pool is None:
                finish(ep, None)
                continue
            t0 = time.perf_counter()
            waiting.append((ep, pool.submit(scanner.snippets(ep))))
            timings.inference += time.perf_counter() - t0
            # a few episodes ahead keep every worker busy; more would only hold memory
            while len(waiting) > 2 * error_workers:
                finish_oldest()
        while waiting:
            finish_oldest()
        if pool is not None:
            pool.close()
            pool = None
        scan.warnings = list(compat_warnings) + list(log.report.warnings)
        if scanner.precision_warning:
            scan.warnings.append(scanner.precision_warning)
        scan.damaged = log.report.damaged
        scan.integrity = log.report.integrity()
        t0 = time.perf_counter()
        for s in sinks:
            s.finish_file(scan)
        timings.write += time.perf_counter() - t0
    except BaseException:
        if pool is not None:
            pool.terminate()
        for s in sinks:
            s.abort()
        raise
    timings.total = time.perf_counter() - t_start
    return outcome


def _summarise(es: EpisodeScan, ep: Episode, snippet_len: int) -> EpisodeSummary:
    from oodd_logs.detect.alarms import onset_delay

    # the alarm is the unit: the first span's detected_at, never the window's first step
    first = min(es.spans, key=lambda sp: sp.detected_at, default=None)
    return EpisodeSummary(
        episode_id=es.episode_id,
        first_step=es.first_step,
        steps=ep.num_steps,
        snippets=es.num_snippets,
        flagged=int(es.flagged.sum()),
        first_detection_step=None if first is None else first.detected_at,
        first_detection_ns=None if first is None else first.detected_at_ns,
        longest_span=max((s.length for s in es.spans), default=0),
        spans=es.spans,
        onset_step=ep.onset_step,
        start_ns=int(es.log_times_ns[0]),
        evidence_start=None if first is None else first.evidence_start,
        onset_delay=onset_delay(es.snippet_start, es.flagged, snippet_len, ep.onset_step),
    )


def _light(es: EpisodeScan) -> EpisodeScan:
    empty = np.zeros(0)
    return EpisodeScan(
        episode_id=es.episode_id,
        first_step=es.first_step,
        observations=empty,
        actions=None,
        log_times_ns=np.zeros(0, dtype=np.int64),
        snippet_start=np.zeros(0, dtype=np.int64),
        errors=np.zeros((0, es.errors.shape[1])),
        verdicts=np.zeros((0, es.errors.shape[1]), dtype=bool),
        scores=np.zeros((0, es.errors.shape[1])),
        flagged=np.zeros(0, dtype=bool),
        score=empty,
        spans=es.spans,
        observation_perturbed=None,
    )
