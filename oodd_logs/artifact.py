"""The model artifact: one file holding everything scan needs, that never executes code on load.

The file is ``torch.save`` of a plain dict (strings, numbers, lists, dicts, tensors):

=================== ==========================================================================
``format``          :data:`FORMAT` marker
``format_version``  :data:`FORMAT_VERSION`; a different version is refused with a clear error
``software_version`` oodd-logs version that wrote it
``preset``          preset name the training config came from ("" if none)
``config``          ``TrainConfig.to_dict()``
``encoder``         ``FeatureEncoder.to_dict()`` (spaces, standardisation)
``header``          the training logs' ``oodd.log`` metadata (env id, spaces, dt, recorder)
``state_dict``      the model's weights (CPU tensors)
``history``         per-epoch training statistics
``summary``         training summary (epochs run, best validation loss, ...)
``inference``       what ``fit`` adds (masks, detectors), plain types and tensors; None before fit
``log_spec``        how the training logs were read when they were not oodd-logs' own (topics,
                    fields, rate: ``oodd_logs.sources.LogSpec.to_dict()``); None for our logs
=================== ==========================================================================

:meth:`Artifact.load` uses ``torch.load(weights_only=True)``, whose unpickler accepts only those
types: a crafted pickle cannot run code, it fails to load with :class:`ArtifactError`.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from oodd_logs.errors import ArtifactError, ConfigError
from oodd_logs.fileio import sha256_file, temp_beside
from oodd_logs.logformat import LogHeader
from oodd_logs.snippets import FeatureEncoder
from oodd_logs.spaces import SpaceSpec

if TYPE_CHECKING:
    from oodd_logs.dynamics import MaskedDynamics
    from oodd_logs.train import TrainConfig

__all__ = ["FORMAT", "FORMAT_VERSION", "Artifact", "spaces_compatible"]

FORMAT = "oodd-logs/artifact"
FORMAT_VERSION = 1


def _software_version() -> str:
    from oodd_logs import __version__

    return __version__


def spaces_compatible(a: SpaceSpec | None, b: SpaceSpec | None) -> bool:
    """Same encoding: same kind and shape, and same sizes for discrete spaces. Box bounds and dtypes
    do not enter the features, so they may differ."""
    if a is None or b is None:
        return a is None and b is None
    if a.kind != b.kind or tuple(a.shape) != tuple(b.shape):
        return False
    return a.kind == "box" or (a.n, a.start, tuple(a.nvec)) == (b.n, b.start, tuple(b.nvec))


def _describe(s: SpaceSpec | None) -> str:
    return "none" if s is None else s.describe()


def _check_payload(value: Any, where: str) -> None:
    """``inference`` must hold only what ``torch.load(weights_only=True)`` reads back."""
    import torch

    # Exact types: numpy scalars subclass float but pickle as numpy objects, which the safe
    # loader refuses, so they must be caught here, before a file that cannot be read is written.
    if value is None or type(value) in (bool, int, float, str) or isinstance(value, torch.Tensor):
        return
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_payload(v, f"{where}[{i}]")
        return
    if isinstance(value, dict):
        for k, v in value.items():
            if type(k) not in (str, int):
                raise ConfigError(f"{where} has a key of type {type(k).__name__}; use str keys")
            _check_payload(v, f"{where}[{k!r}]")
        return
    raise ConfigError(
        f"{where} is a {type(value).__module__}.{type(value).__name__}; an artifact stores only "
        "None/bool/int/float/str, lists, tuples, dicts and torch tensors (convert numpy arrays with torch.from_numpy)"
    )


@dataclass
class Artifact:
    """A trained dynamics model with everything needed to use it.

    Attributes:
        config: the training config.
        encoder: the fitted feature encoder.
        header: header of the training logs (env id, spaces, dt, recorder metadata).
        model: the dynamics model (eval mode).
        history: per-epoch statistics (:class:`~oodd_logs.train.EpochStats` dicts).
        software_version: oodd-logs version that trained it.
        inference: filled by ``fit`` (masks, detectors); opaque here, round-tripped as is.
        preset: preset the config came from, "" if none.
        summary: training summary (epochs run, best epoch, best validation loss, sizes, time).
        path: file it was loaded from or last saved to.
        log_spec: the log spec the training logs were read with (plain dict, rate fixed), so
            ``fit`` and ``scan`` read other logs the same way; None for oodd-logs' own logs.
    """

    config: TrainConfig
    encoder: FeatureEncoder
    header: LogHeader
    model: MaskedDynamics
    history: list[dict[str, Any]] = field(default_factory=list)
    software_version: str = field(default_factory=_software_version)
    inference: dict[str, Any] | None = None
    preset: str = ""
    summary: dict[str, Any] = field(default_factory=dict)
    path: str | None = None
    log_spec: dict[str, Any] | None = None

    @property
    def context_len(self) -> int:
        return self.model.context_len

    @property
    def snippet_len(self) -> int:
        return self.model.snippet_len

    # ----------------------------------------------------------------- save / load
    def to_dict(self) -> dict[str, Any]:
        if self.inference is not None:
            _check_payload(self.inference, "artifact inference")
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "software_version": self.software_version,
            "preset": self.preset,
            "config": self.config.to_dict(),
            "encoder": self.encoder.to_dict(),
            "header": self.header.to_metadata(),
            "state_dict": {k: v.detach().cpu().clone() for k, v in self.model.state_dict().items()},
            "history": list(self.history),
            "summary": dict(self.summary),
            "inference": self.inference,
            "log_spec": self.log_spec,
        }

    def save(self, path: str | os.PathLike[str]) -> str:
        """Write the artifact atomically (temporary file in the same folder, then rename)."""
        import torch

        path = os.fspath(path)
        doc = self.to_dict()
        folder = os.path.dirname(os.path.abspath(path))
        if not os.path.isdir(folder):
            raise ArtifactError(f"{path}: folder {folder} does not exist")
        fd, tmp = temp_beside(path)
        try:
            with os.fdopen(fd, "wb") as f:
                torch.save(doc, f)
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.remove(tmp)
            raise
        self.path = path
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str], device: str = "cpu") -> Artifact:
        """Read an artifact; never executes code from the file.

        Raises:
            ArtifactError: missing file, not an artifact (including crafted pickles), an
                incompatible format version, or weights that do not fit the stored config.
        """
        import pickle

        import torch

        from oodd_logs.dynamics import MaskedDynamics
        from oodd_logs.train import TrainConfig

        path = os.fspath(path)
        if not os.path.exists(path):
            raise ArtifactError(f"{path}: no such file")
        if os.path.isdir(path):
            raise ArtifactError(f"{path}: is a folder, not a model artifact")
        try:
            with warnings.catch_warnings():
                # torch warns about pickle protocols of foreign files; the error below says it all
                warnings.simplefilter("ignore", UserWarning)
                doc = torch.load(path, map_location="cpu", weights_only=True)
        except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, OSError, AttributeError, KeyError, TypeError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ArtifactError(f"{path}: not an oodd-logs model artifact ({first[:200]})") from None
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise ArtifactError(f"{path}: not an oodd-logs model artifact (no {FORMAT!r} marker)")
        version = doc.get("format_version")
        if version != FORMAT_VERSION:
            raise ArtifactError(
                f"{path}: artifact format version {version!r} (written by oodd-logs "
                f"{doc.get('software_version', '?')}); this build reads version {FORMAT_VERSION}. Retrain the model"
            )
        try:
            config = TrainConfig.from_dict(doc["config"])
            encoder = FeatureEncoder.from_dict(doc["encoder"])
            header = LogHeader.from_metadata(doc["header"], source=path)
            model = MaskedDynamics.from_config(encoder, config)
            model.load_state_dict(doc["state_dict"], strict=True)
        except (KeyError, TypeError, ValueError, RuntimeError, ConfigError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ArtifactError(f"{path}: damaged model artifact ({type(exc).__name__}: {first[:200]})") from None
        model.to(device).eval()
        return cls(
            config=config,
            encoder=encoder,
            header=header,
            model=model,
            history=list(doc.get("history", [])),
            software_version=str(doc.get("software_version", "")),
            inference=doc.get("inference"),
            preset=str(doc.get("preset", "")),
            summary=dict(doc.get("summary", {})),
            path=path,
            log_spec=doc.get("log_spec"),
        )

    def sha256(self) -> str:
        """Hex SHA-256 of the artifact file (saved or loaded)."""
        if self.path is None:
            raise ArtifactError("artifact has not been saved; no file to hash")
        return sha256_file(self.path)

    # ----------------------------------------------------------------- compatibility
    def check_compatible(self, header: LogHeader, source: str = "log") -> list[str]:
        """Raise :class:`ArtifactError` if a log's spaces cannot be encoded for this model.

        The observation spaces must match; the action spaces too when the model uses actions.

        Returns:
            warnings for differences that do not stop a scan (another env id).
        """
        where = f"{source}: " if source else ""
        model_src = self.path or "the model"
        if not spaces_compatible(header.observation_space, self.header.observation_space):
            raise ArtifactError(
                f"{where}observation space {_describe(header.observation_space)} does not match the one "
                f"{model_src} was trained on ({_describe(self.header.observation_space)})"
            )
        if self.encoder.use_actions and not spaces_compatible(header.action_space, self.header.action_space):
            raise ArtifactError(
                f"{where}action space {_describe(header.action_space)} does not match the one "
                f"{model_src} was trained on ({_describe(self.header.action_space)})"
            )
        warnings = []
        if header.env_id != self.header.env_id:
            warnings.append(f"{where}environment {header.env_id!r} differs from the model's {self.header.env_id!r}")
        return warnings
