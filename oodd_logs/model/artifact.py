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
``inference``       what ``fit`` adds (masks, detectors): ``InferenceState.to_dict()``; None before fit
``log_spec``        how the training logs were read when they were not oodd-logs' own (topics,
                    fields, rate: ``oodd_logs.io.logspec.LogSpec.to_dict()``); None for our logs
=================== ==========================================================================

:meth:`Artifact.load` uses ``torch.load(weights_only=True)``, whose unpickler accepts only those
types: a crafted pickle cannot run code, it fails to load with :class:`ArtifactError`. It then checks
every field before it becomes an object, since an edit within those types (a zero std, NaN interval
bounds) would otherwise load as a model that flags nothing: any problem is an :class:`ArtifactError`
``MODEL_PATH: <problem>; refit or retrain it``.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from oodd_logs.checks import check_fields
from oodd_logs.errors import ArtifactError, ConfigError, OoddError
from oodd_logs.io.fileio import sha256_file, temp_beside
from oodd_logs.io.logformat import LogHeader
from oodd_logs.io.spaces import SpaceSpec
from oodd_logs.model.snippets import FeatureEncoder

if TYPE_CHECKING:
    from oodd_logs.detect.inference import InferenceState
    from oodd_logs.model.dynamics import MaskedDynamics
    from oodd_logs.train.config import TrainConfig

__all__ = ["FORMAT", "FORMAT_VERSION", "Artifact", "spaces_compatible", "check_fields"]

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


class _Invalid(Exception):
    """A stored field that fails its check; :meth:`Artifact.load` turns it into an ArtifactError."""


def _numbers(value: Any, n: int, where: str) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or not all(type(x) in (int, float) for x in value):
        raise _Invalid(f"{where} must be a list of numbers")
    if len(value) != n:
        raise _Invalid(f"{where} has {len(value)} value(s); the space needs {n}")
    arr = np.asarray(value, dtype=np.float64)
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise _Invalid(f"{where}[{int(bad[0])}] is {arr[bad[0]]}, not a finite number")
    return arr


def _check_space(d: Any, where: str) -> SpaceSpec:
    """A stored space description, checked field by field (no silent int() of a float size)."""
    from oodd_logs.errors import LogFormatError

    if not isinstance(d, dict):
        raise _Invalid(f"{where} is a {type(d).__name__}, not a space description")
    kind = d.get("type")
    ints = {"shape": d.get("shape"), "nvec": d.get("nvec")} if kind != "discrete" else {}
    for key, value in ints.items():
        if value is not None and (not isinstance(value, list) or not all(type(x) is int and x >= 1 for x in value)):
            raise _Invalid(f"{where} {key} must be a list of positive integers, got {value!r:.60}")
    if kind == "discrete" and (type(d.get("n")) is not int or d["n"] < 1 or type(d.get("start", 0)) is not int):
        raise _Invalid(f"{where} must have an integer size n >= 1 and an integer start")
    try:
        spec = SpaceSpec.from_dict(d)
    except LogFormatError as exc:
        raise _Invalid(f"{where}: {exc}") from None
    if spec.kind == "box":
        if len(spec.low) != spec.flat_size or len(spec.high) != spec.flat_size:
            raise _Invalid(f"{where} has {len(spec.low)}/{len(spec.high)} bounds for {spec.flat_size} values")
        try:
            ok = np.dtype(spec.dtype).kind in "biuf"
        except TypeError:
            ok = False
        if not ok:
            raise _Invalid(f"{where} dtype {spec.dtype!r:.40} is not a numeric dtype")
    elif spec.kind == "multi_discrete" and (not spec.nvec or spec.shape != (len(spec.nvec),)):
        raise _Invalid(f"{where} needs a non-empty nvec matching its shape")
    return spec


def _check_encoder(d: Any) -> FeatureEncoder:
    """The stored feature encoder: spaces, and standardisation statistics that fit them, finite,
    with every standard deviation > 0 (a 0 or NaN std turns every feature into NaN)."""
    if not isinstance(d, dict):
        raise _Invalid(f"encoder is a {type(d).__name__}, not a dict")
    for key in ("observation_space", "use_actions", "obs_mean", "obs_std", "act_mean", "act_std"):
        if key not in d:
            raise _Invalid(f"encoder lacks {key!r}")
    if type(d["use_actions"]) is not bool:
        raise _Invalid(f"encoder use_actions is {d['use_actions']!r:.40}, not true or false")
    obs = _check_space(d["observation_space"], "encoder observation_space")
    act = None if d.get("action_space") is None else _check_space(d["action_space"], "encoder action_space")
    if d["use_actions"] and act is None:
        raise _Invalid("encoder uses actions but has no action space")
    enc = FeatureEncoder(obs, act, use_actions=d["use_actions"])
    n_obs = obs.flat_size if obs.kind == "box" else 0
    n_act = act.flat_size if d["use_actions"] and act is not None and act.kind == "box" else 0
    for prefix, n in (("obs", n_obs), ("act", n_act)):
        mean = _numbers(d[f"{prefix}_mean"], n, f"encoder {prefix}_mean")
        std = _numbers(d[f"{prefix}_std"], n, f"encoder {prefix}_std")
        bad = np.flatnonzero(std <= 0)
        if bad.size:
            raise _Invalid(f"encoder {prefix}_std[{int(bad[0])}] is {std[bad[0]]}; a standard deviation must be > 0")
        setattr(enc, f"{prefix}_mean_", mean)
        setattr(enc, f"{prefix}_std_", std)
    return enc


#: TrainConfig fields that decide the network's shape: a model file must state them.
_ARCH_FIELDS = ("context_len", "recon_len", "n_blocks", "d_model", "d_ffn", "use_actions")


def _check_weights(state: Any, model: Any) -> None:
    """Keys and shapes of the stored weights against the network the config describes (built on the
    meta device, so a config that asks for a huge network allocates nothing), and every weight finite."""
    import torch

    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise _Invalid("state_dict must be a dict of tensors")
    want = model.state_dict()
    missing, unknown = sorted(set(want) - set(state)), sorted(set(state) - set(want), key=str)
    if missing or unknown:
        raise _Invalid(
            f"weights do not fit the stored config (missing {', '.join(missing[:3]) or 'none'}; "
            f"unexpected {', '.join(map(str, unknown[:3])) or 'none'})"
        )
    for name, t in state.items():
        if tuple(t.shape) != tuple(want[name].shape):
            raise _Invalid(f"weight {name} has shape {tuple(t.shape)}, the stored config needs {tuple(want[name].shape)}")
        if not t.is_floating_point():
            raise _Invalid(f"weight {name} is a {t.dtype} tensor, not floating point")
        if not bool(torch.isfinite(t).all()):
            raise _Invalid(f"weight {name} has {int((~torch.isfinite(t)).sum())} non-finite value(s)")


@dataclass
class Artifact:
    """A trained dynamics model with everything needed to use it.

    Attributes:
        config: the training config.
        encoder: the fitted feature encoder.
        header: header of the training logs (env id, spaces, dt, recorder metadata).
        model: the dynamics model (eval mode).
        history: per-epoch statistics (:class:`~oodd_logs.train.loop.EpochStats` dicts).
        software_version: oodd-logs version that trained it.
        inference: filled by ``fit``: the masks and detectors
            (:class:`~oodd_logs.detect.inference.InferenceState`, checked field by field on load).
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
    inference: InferenceState | None = None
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

    @property
    def feature_names(self) -> list[str]:
        """The model's input features by name, in order: the state variables, then the action
        components when actions are inputs (the training logs' names, see
        :attr:`oodd_logs.io.logformat.LogHeader.component_names`)."""
        obs, act = self.header.component_names
        return obs + (act if self.encoder.use_actions else [])

    @property
    def num_state_variables(self) -> int:
        """The state variables among :attr:`feature_names` (the reconstructed ones, first)."""
        return self.model.num_state_variables

    # ----------------------------------------------------------------- save / load
    def to_dict(self) -> dict[str, Any]:
        inference = None if self.inference is None else self.inference.to_dict()
        if inference is not None:
            _check_payload(inference, "artifact inference")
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
            "inference": inference,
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
        if self.inference is not None:
            self.inference.source = path
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str], device: str = "cpu") -> Artifact:
        """Read an artifact; never executes code from the file.

        Every stored field is checked before it becomes an object: config values in range,
        standardisation finite with std > 0, spaces consistent with the weights, weights finite,
        and the fitted masks and detectors (:meth:`oodd_logs.detect.inference.InferenceState.from_dict`).

        Raises:
            ArtifactError: starting with the file's path: missing file, not an artifact
                (including crafted pickles), an incompatible format version, or any stored field
                that is missing, of the wrong type, out of range or inconsistent.
        """
        import pickle

        import torch

        path = os.fspath(path)
        if not os.path.exists(path):
            raise ArtifactError(f"{path}: no such file")
        if os.path.isdir(path):
            raise ArtifactError(f"{path}: is a folder, not a model artifact")
        if not os.path.isfile(path):  # a FIFO or a device: reading one could block or never end
            raise ArtifactError(f"{path}: is not a regular file, not a model artifact; only regular files are read")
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
            return cls._from_doc(doc, path, device)
        except _Invalid as exc:
            raise ArtifactError(f"{path}: {exc}; refit or retrain it") from None
        except ArtifactError:  # already one line naming the file (the inference section)
            raise
        except (KeyError, TypeError, ValueError, AttributeError, IndexError, OverflowError, RuntimeError,
                OoddError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ArtifactError(
                f"{path}: damaged model artifact ({type(exc).__name__}: {first[:200]}); refit or retrain it"
            ) from None

    @classmethod
    def _from_doc(cls, doc: dict[str, Any], path: str, device: str) -> Artifact:
        """Check every stored field and build the artifact; :class:`_Invalid` names the first bad one.

        A model file is data a user may have been handed: an edit that keeps to the types the safe
        loader accepts (a zero std, NaN interval bounds) must not load as a model that flags nothing.
        """
        import torch

        from oodd_logs.detect.inference import InferenceState
        from oodd_logs.model.dynamics import MaskedDynamics
        from oodd_logs.train.config import TrainConfig

        kinds = {"config": dict, "encoder": dict, "header": dict, "state_dict": dict}
        optional = {"software_version": str, "preset": str, "history": list, "summary": dict,
                    "inference": (dict, type(None)), "log_spec": (dict, type(None))}
        for key in kinds:
            if key not in doc:
                raise _Invalid(f"lacks {key!r}")
        for key, want in {**kinds, **optional}.items():
            if key in doc and not isinstance(doc[key], want):
                raise _Invalid(f"{key!r} is a {type(doc[key]).__name__}, not the expected "
                               f"{getattr(want, '__name__', 'dict or None')}")
        if not all(isinstance(h, dict) for h in doc.get("history", [])):
            raise _Invalid("'history' must be a list of dicts")

        raw = doc["config"]
        missing = [k for k in _ARCH_FIELDS if k not in raw]
        if missing:
            raise _Invalid(f"config lacks {', '.join(missing)}")
        try:
            check_fields(TrainConfig, raw, "config")
            config = TrainConfig.from_dict(raw).validate()
        except (ValueError, ConfigError) as exc:
            raise _Invalid(str(exc)) from None
        encoder = _check_encoder(doc["encoder"])
        if encoder.use_actions != config.use_actions:
            raise _Invalid(f"encoder use_actions {encoder.use_actions} differs from the config's {config.use_actions}")
        header_md = doc["header"]
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in header_md.items()):
            raise _Invalid("header must map strings to strings")
        try:
            header = LogHeader.from_metadata(header_md, source="header")
        except OoddError as exc:
            raise _Invalid(str(exc)) from None
        if header.dt_ns <= 0:
            raise _Invalid(f"header dt_ns is {header.dt_ns}, not > 0")
        if not spaces_compatible(header.observation_space, encoder.observation_space) or (
            encoder.use_actions and not spaces_compatible(header.action_space, encoder.action_space)
        ):
            raise _Invalid("the header's spaces differ from the ones the encoder encodes")
        if doc.get("log_spec") is not None:
            from oodd_logs.io.logspec import LogSpec

            try:
                LogSpec.from_dict(doc["log_spec"], source="log_spec")
            except (OoddError, TypeError, ValueError) as exc:
                raise _Invalid(str(exc)) from None

        state = doc["state_dict"]
        if config.n_blocks > len(state):  # each block has several tensors
            raise _Invalid(f"config n_blocks {config.n_blocks} does not fit the {len(state)} stored weights")
        with torch.device("meta"):
            model = MaskedDynamics.from_config(encoder, config)
        _check_weights(state, model)
        model.to_empty(device="cpu")
        model.reset_column_buffers()
        model.load_state_dict(state, strict=True)

        inference = doc.get("inference")
        if inference is not None:
            inference = InferenceState.from_dict(
                inference, context_len=config.context_len, snippet_len=config.snippet_len, source=path
            )
            scale = inference.feature_scale
            if scale is not None and len(scale) != model.num_state_variables:
                raise _Invalid(f"inference feature_scale has {len(scale)} value(s); the model has "
                               f"{model.num_state_variables} state variable(s)")
        model.to(device).eval()
        return cls(
            config=config,
            encoder=encoder,
            header=header,
            model=model,
            history=list(doc.get("history", [])),
            software_version=str(doc.get("software_version", "")),
            inference=inference,
            preset=str(doc.get("preset", "")),
            summary=dict(doc.get("summary", {})),
            path=path,
            log_spec=doc.get("log_spec"),
        )

    def sha256(self) -> str:
        """Hex SHA-256 of the artifact file (saved or loaded)."""
        if self.path is None:
            raise ArtifactError("the model artifact has not been saved; no file to hash")
        return sha256_file(self.path)

    # ----------------------------------------------------------------- compatibility
    def check_compatible(self, header: LogHeader, source: str = "log") -> list[str]:
        """Raise :class:`ArtifactError` if a log's spaces cannot be encoded for this model.

        The observation spaces must match; the action spaces too when the model uses actions. The
        message starts with the model file and names the log (``source``).

        Returns:
            warnings for differences that do not stop a scan (another env id).
        """
        where = f"{source}: " if source else ""
        trained = f"{self.path}: trained on" if self.path else "the model was trained on"
        log = source or "the log"
        if not spaces_compatible(header.observation_space, self.header.observation_space):
            raise ArtifactError(
                f"{trained} observation space {_describe(self.header.observation_space)}, "
                f"but {log} has {_describe(header.observation_space)}"
            )
        if self.encoder.use_actions and not spaces_compatible(header.action_space, self.header.action_space):
            raise ArtifactError(
                f"{trained} action space {_describe(self.header.action_space)}, "
                f"but {log} has {_describe(header.action_space)}"
            )
        warnings = []
        if header.env_id != self.header.env_id:
            warnings.append(f"{where}environment {header.env_id!r} differs from the model's {self.header.env_id!r}")
        return warnings
