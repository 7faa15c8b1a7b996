"""The Python API: one :class:`Detector` object that trains, fits, saves, loads, scans and scores.

It follows the scikit-learn shape: settings go to the constructor, :meth:`Detector.fit` learns
from normal episodes and returns the detector, learned state ends in ``_``. Episodes are log
files or plain arrays of observations (and optionally actions); the command line tool runs on
the same calls, so a notebook and ``oodd-logs`` give the same numbers.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from oodd_logs.errors import ConfigError

if TYPE_CHECKING:
    from oodd_logs.detect.fitting import FitResult
    from oodd_logs.detect.inference import InferenceState
    from oodd_logs.model.artifact import Artifact
    from oodd_logs.scan.core import EpisodeSummary, ScanOutcome
    from oodd_logs.scan.job import FileResult
    from oodd_logs.scan.results import EpisodeScan, FileScan, Span

__all__ = ["Detector", "ScanResult", "split_overrides"]

#: Options with the same meaning for training and fitting: one value sets both.
_SHARED = ("seed", "device", "num_threads")


def split_overrides(overrides: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Route option names to the training config and the fit config.

    A name of only one of :class:`~oodd_logs.train.loop.TrainConfig` and
    :class:`~oodd_logs.detect.fitting.FitConfig` goes there; ``seed``, ``device`` and
    ``num_threads`` go to both; ``train_NAME`` / ``fit_NAME`` pick one side (needed for
    ``stride`` and ``batch_size``, which mean different things in each). Anything else is a
    :class:`ConfigError` naming it.
    """
    from oodd_logs.detect.fitting import FitConfig
    from oodd_logs.train.loop import TrainConfig

    train_names = {f.name for f in fields(TrainConfig)}
    fit_names = {f.name for f in fields(FitConfig)}
    train: dict[str, Any] = {}
    fit: dict[str, Any] = {}
    unknown, ambiguous = [], []
    for key, value in overrides.items():
        if key.startswith("train_") and key[6:] in train_names:
            train[key[6:]] = value
        elif key.startswith("fit_") and key[4:] in fit_names:
            fit[key[4:]] = value
        elif key in _SHARED:
            train[key] = fit[key] = value
        elif key in train_names and key in fit_names:
            ambiguous.append(key)
        elif key in train_names:
            train[key] = value
        elif key in fit_names:
            fit[key] = value
        else:
            unknown.append(key)
    if unknown:
        raise ConfigError(
            f"unknown option(s) {', '.join(sorted(unknown))}: options are TrainConfig or FitConfig fields "
            "(e.g. epochs, num_inf_masks), optionally prefixed train_ or fit_"
        )
    if ambiguous:
        names = ", ".join(sorted(ambiguous))
        first = sorted(ambiguous)[0]
        raise ConfigError(f"option(s) {names} exist for training and for fitting: write train_{first} or fit_{first}")
    return train, fit


def _is_paths(data: Any) -> bool:
    """Log files (one path or a list of paths), as opposed to arrays."""
    if isinstance(data, (str, os.PathLike)):
        return True
    return isinstance(data, (list, tuple)) and bool(data) and all(isinstance(x, (str, os.PathLike)) for x in data)


def _paths(data: Any) -> list[str]:
    return [os.fspath(data)] if isinstance(data, (str, os.PathLike)) else [os.fspath(x) for x in data]


def _python_warning(text: str) -> None:
    warnings.warn(text, UserWarning, stacklevel=3)


@dataclass
class ScanResult:
    """One scanned log: per-episode arrays (when kept), spans and the per-file summary.

    Attributes:
        outcome: the scan, its summary lines and timings
            (:class:`~oodd_logs.scan.core.ScanOutcome`).
        file: the job's record when outputs were written (sidecar and Rerun paths), else None.
    """

    outcome: ScanOutcome
    file: FileResult | None = None

    @property
    def scan(self) -> FileScan:
        return self.outcome.scan

    @property
    def path(self) -> str:
        return self.outcome.scan.path

    @property
    def episodes(self) -> list[EpisodeScan]:
        """Per-episode arrays: snippet starts, errors, verdicts, scores, flags, spans."""
        return self.outcome.scan.episodes

    @property
    def summaries(self) -> list[EpisodeSummary]:
        return self.outcome.summaries

    @property
    def spans(self) -> list[Span]:
        """Flagged spans of steps, over all episodes."""
        return self.outcome.scan.spans

    @property
    def flagged(self) -> int:
        """Flagged snippets."""
        return self.outcome.flagged

    @property
    def snippets(self) -> int:
        return self.outcome.snippets

    @property
    def score(self) -> np.ndarray:
        """``(S,)`` combined score of every snippet, episodes in order (empty unless arrays were kept)."""
        return np.concatenate([e.score for e in self.episodes]) if self.episodes else np.zeros(0)

    @property
    def is_flagged(self) -> np.ndarray:
        """``(S,)`` bool combined verdict of every snippet, episodes in order."""
        return np.concatenate([e.flagged for e in self.episodes]) if self.episodes else np.zeros(0, dtype=bool)

    @property
    def sidecar(self) -> str | None:
        return None if self.file is None else self.file.sidecar

    @property
    def rerun(self) -> str | None:
        return None if self.file is None else self.file.rerun

    @property
    def warnings(self) -> list[str]:
        return self.outcome.scan.warnings

    def to_dict(self) -> dict[str, Any]:
        """The per-file summary, as ``oodd-logs scan --json`` prints it for one file."""
        return self.file.to_dict() if self.file is not None else self.outcome.to_dict()


class Detector:
    """An out-of-distribution dynamics detector: a dynamics model with its fitted masks and detectors.

    Args:
        preset: starting settings (``auto``: ``cpu-grid`` for discrete observations, else
            ``cpu-classic``; ``tiny`` for quick tries), see :mod:`oodd_logs.train.presets`.
        log_spec: how to read logs other tools recorded (:mod:`oodd_logs.io.logspec`); None for
            oodd-logs' own logs. Stored in the model, so later fits and scans read logs the same way.
        **overrides: training and fit options over the preset (:func:`split_overrides`), e.g.
            ``epochs=5, num_inf_masks=4, threshold="max"``.

    Attributes:
        artifact_: the trained (and fitted) model, :class:`~oodd_logs.model.artifact.Artifact`.
        fit_result_: what the last fit chose and measured, :class:`~oodd_logs.detect.fitting.FitResult`.
    """

    def __init__(self, preset: str = "auto", *, log_spec: Any = None, **overrides: Any) -> None:
        self.preset = preset
        self.log_spec = log_spec
        self.overrides = dict(overrides)
        self._train_overrides, self._fit_overrides = split_overrides(self.overrides)
        if preset != "auto":
            from oodd_logs.train.presets import get_preset

            get_preset(preset)  # an unknown name fails here, not after reading the logs
        self.artifact_: Artifact | None = None
        self.fit_result_: FitResult | None = None

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """The constructor's arguments (scikit-learn convention)."""
        return {"preset": self.preset, "log_spec": self.log_spec, **self.overrides}

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items() if v is not None)
        return f"Detector({args})"

    # ----------------------------------------------------------------- state
    def _artifact(self) -> Artifact:
        if self.artifact_ is None:
            raise ConfigError("the detector is not trained: call fit(train, val) or Detector.load(path) first")
        return self.artifact_

    @property
    def inference_(self) -> InferenceState:
        """The fitted masks and detectors (:class:`~oodd_logs.detect.inference.InferenceState`)."""
        from oodd_logs.detect.inference import fitted_state

        return fitted_state(self._artifact())

    @property
    def path_(self) -> str | None:
        """The model file this detector was loaded from or last saved to."""
        return None if self.artifact_ is None else self.artifact_.path

    @property
    def snippet_len_(self) -> int:
        """Δ: observations per snippet, the shortest episode that can be judged."""
        return int(self._artifact().snippet_len)

    # ----------------------------------------------------------------- fit
    def fit(
        self,
        train: Any,
        val: Any,
        *,
        train_actions: Any = None,
        val_actions: Any = None,
        dt: float = 1.0,
        observation_space: Any = None,
        action_space: Any = None,
        progress: Callable[[Any], None] | None = None,
        warn: Callable[[str], None] | None = _python_warning,
    ) -> Detector:
        """Train the dynamics model on ``train`` and fit the masks and detectors on ``val``.

        Args:
            train, val: episodes of normal operation: log paths (one or a list), or observations
                as a list of ``(T_i, obs_dim)`` arrays (or one ``(N, T, obs_dim)`` array).
            train_actions, val_actions: for arrays, the matching actions ``(T_i - 1, act_dim)``
                (or None); a model whose preset uses actions needs them.
            dt: for arrays, seconds between steps (used for the spans' times).
            observation_space, action_space: for arrays, the spaces (SpaceSpec or gymnasium
                space); default from the arrays (see :func:`oodd_logs.io.arrays.header_from_arrays`).
            progress: called with each epoch's statistics.
            warn: receives reader and fit warnings; default: Python warnings.

        Returns:
            self.
        """
        from oodd_logs.detect.fitting import FitConfig, fit_inference, fit_logs

        if _is_paths(train) != _is_paths(val):
            raise ConfigError("give train and val both as log paths or both as arrays")
        if self.preset != "auto":  # a bad fit option fails before the training, not after it
            FitConfig.from_preset(self.preset, None, **self._fit_overrides).validate()
        if _is_paths(train):
            from oodd_logs.train.loop import train_from_files

            val_files = _paths(val)
            artifact = train_from_files(
                _paths(train), val_files, preset=self.preset, overrides=self._train_overrides,
                progress=progress, warn=warn, spec=self.log_spec,
            )
            result = fit_logs(artifact, val_files, overrides=self._fit_overrides, warn=warn)
        else:
            from oodd_logs.io.arrays import episodes_from_arrays, header_from_arrays
            from oodd_logs.train.loop import train_model
            from oodd_logs.train.presets import default_preset_for, get_preset

            train_eps = episodes_from_arrays(train, train_actions, dt=dt)
            val_eps = episodes_from_arrays(val, val_actions, dt=dt)
            header = header_from_arrays(train_eps + val_eps, observation_space=observation_space,
                                        action_space=action_space, dt=dt)
            name = default_preset_for(header.observation_space) if self.preset == "auto" else self.preset
            config = get_preset(name).train_config(**self._train_overrides)
            if config.use_actions and header.action_space is None:
                raise ConfigError(f"preset {name!r} uses actions as inputs: give train_actions and val_actions, "
                                  "or use_actions=False")
            fit_config = FitConfig.from_preset(name, header.observation_space, config, **self._fit_overrides).validate()
            artifact = train_model(train_eps, val_eps, header, config, progress, preset=name)
            result = fit_inference(artifact, val_eps, fit_config, source="validation arrays")
        self.artifact_ = artifact
        self.fit_result_ = result
        return self

    def refit(
        self,
        val: Any,
        *,
        actions: Any = None,
        dt: float | None = None,
        log_spec: Any = None,
        calibrate: Any = None,
        warn: Callable[[str], None] | None = _python_warning,
        **fit_overrides: Any,
    ) -> Detector:
        """Choose the masks and fit the detectors again on ``val`` (log paths or arrays), keeping
        the trained model: what ``oodd-logs fit`` does. ``calibrate`` (log paths or arrays of
        nominal episodes) fits the alarm budget; None holds out part of ``val`` for it.

        ``fit_overrides`` are :class:`~oodd_logs.detect.fitting.FitConfig` fields over the
        model's preset and this detector's own fit options; ``log_spec`` fields go over the
        model's stored spec; ``dt`` (arrays) defaults to the model's step.
        """
        from oodd_logs.detect.fitting import FitConfig, fit_inference, fit_logs

        artifact = self._artifact()
        overrides = {**self._fit_overrides, **fit_overrides}
        if _is_paths(val):
            if calibrate is not None and not _is_paths(calibrate):
                raise ConfigError("give calibration episodes the way the validation ones are given: log paths")
            result = fit_logs(artifact, _paths(val), overrides=overrides, warn=warn, spec=log_spec,
                              calibrate_files=_paths(calibrate) if calibrate is not None else None)
        else:
            from oodd_logs.io.arrays import episodes_from_arrays

            config = FitConfig.from_preset(artifact.preset, artifact.header.observation_space, artifact.config, **overrides).validate()
            step = dt if dt is not None else artifact.header.dt_ns / 1e9
            cal = episodes_from_arrays(calibrate, None, dt=step) if calibrate is not None else None
            result = fit_inference(artifact, episodes_from_arrays(val, actions, dt=step), config,
                                   source="validation arrays", calibration_episodes=cal,
                                   calibration_source="calibration arrays" if cal is not None else None)
        self.fit_result_ = result
        return self

    # ----------------------------------------------------------------- files
    def save(self, path: str | os.PathLike[str]) -> str:
        """Write the model file (atomically); ``oodd-logs scan --model PATH`` reads it."""
        return self._artifact().save(path)

    @classmethod
    def load(cls, path: str | os.PathLike[str], *, device: str = "cpu") -> Detector:
        """A detector from a model file (trained, and usually fitted); ArtifactError naming the
        file if it is not one."""
        from oodd_logs.model.artifact import Artifact

        artifact = Artifact.load(path, device=device)
        det = cls()
        det.preset = artifact.preset or "auto"  # as recorded: fit falls back for names it does not know
        det.artifact_ = artifact
        return det

    # ----------------------------------------------------------------- scan and score
    def scan(
        self,
        log: str | os.PathLike[str],
        *,
        stride: int = 1,
        threshold: str | None = None,
        alarm_rule: str | None = None,
        batch_size: int = 512,
        device: str = "auto",
        precision: str = "auto",
        log_spec: dict[str, Any] | None = None,
        keep_arrays: bool = True,
        write: bool = False,
        out: str | None = None,
        out_dir: str | None = None,
        rerun: str = "none",
        sidecar_steps: bool = True,
        overwrite: bool = False,
    ) -> ScanResult:
        """Scan one log file: every snippet through every detector.

        Args:
            log: the log file.
            stride, threshold, alarm_rule, batch_size, device, precision, log_spec: as
                ``oodd-logs scan`` (:class:`~oodd_logs.scan.core.ScanConfig`).
            keep_arrays: keep each episode's per-snippet arrays in the result.
            write: also write the sidecar MCAP (beside the log, or ``out`` / in ``out_dir``)
                and the Rerun output ``rerun`` (``none``, ``save``, ``save:PATH.rrd``, ...), as
                ``oodd-logs scan`` does; the model must be saved first (the sidecar names it).
            overwrite: write over an existing file of another kind at an output path.
        """
        from oodd_logs.scan.core import ScanConfig, scan_file

        artifact = self._artifact()
        config = ScanConfig(stride=stride, threshold=threshold, batch_size=batch_size, device=device,
                            keep_arrays=keep_arrays, precision=precision, log_spec=log_spec, alarm_rule=alarm_rule)
        if not (write or out is not None or out_dir is not None):
            self.inference_  # noqa: B018 - an unfitted model is one clear error before the log is read
            return ScanResult(scan_file(log, artifact, config))
        from oodd_logs.scan.job import ScanJob, scan_one

        if artifact.path is None:
            raise ConfigError("save the detector (detector.save(PATH)) before scanning with outputs: "
                              "the sidecar records the model file it was made with")
        self.inference_  # noqa: B018
        job = ScanJob(model=artifact.path, config=config, out=out, out_dir=out_dir, rerun=rerun,
                      sidecar_steps=sidecar_steps, force=True, overwrite=overwrite)
        if out_dir is not None:
            os.makedirs(out_dir, exist_ok=True)
        result = scan_one(os.fspath(log), job, artifact, artifact.sha256(), raise_errors=True)
        assert result.outcome is not None  # force: never skipped
        return ScanResult(result.outcome, result)

    def score_episode(
        self,
        observations: Any,
        actions: Any = None,
        *,
        stride: int = 1,
        threshold: str | None = None,
        batch_size: int = 512,
        device: str = "auto",
    ) -> EpisodeScan:
        """Judge one episode given as arrays: observations ``(T, obs_dim)``, actions
        ``(T - 1, act_dim)`` or None.

        Returns:
            :class:`~oodd_logs.scan.results.EpisodeScan`: ``snippet_start (S,)``, ``errors``,
            ``verdicts`` and ``scores`` ``(S, M)``, ``flagged`` and ``score`` ``(S,)``, ``spans``;
            ``S = (T - Δ) // stride + 1``.
        """
        from oodd_logs.io.arrays import episode_from_arrays
        from oodd_logs.scan.core import ScanConfig, scan_episode

        artifact = self._artifact()
        if artifact.encoder.use_actions and actions is None:
            raise ConfigError("the model uses actions as inputs: give the episode's actions too")
        episode = episode_from_arrays(observations, actions, dt=artifact.header.dt_ns / 1e9)
        config = ScanConfig(stride=stride, threshold=threshold, batch_size=batch_size, device=device)
        return scan_episode(artifact, episode, config)

    def decision_function(self, observations: Any, actions: Any = None, **options: Any) -> np.ndarray:
        """``(S,)`` combined score of each snippet of one episode (higher = more OOD; >= 1 past a
        detector's final threshold); ``options`` as :meth:`score_episode`."""
        return self.score_episode(observations, actions, **options).score

    def predict(self, observations: Any, actions: Any = None, **options: Any) -> np.ndarray:
        """``(S,)`` bool: each snippet of one episode is OOD by any detector."""
        return self.score_episode(observations, actions, **options).flagged

    def score_episodes(self, episodes: Sequence[Any], actions: Sequence[Any] | None = None,
                       **options: Any) -> list[EpisodeScan]:
        """:meth:`score_episode` of each episode of a list."""
        acts = [None] * len(episodes) if actions is None else list(actions)
        if len(acts) != len(episodes):
            raise ConfigError(f"{len(episodes)} observation arrays but {len(acts)} action arrays")
        return [self.score_episode(o, a, **options) for o, a in zip(episodes, acts, strict=True)]
