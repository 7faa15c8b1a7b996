"""The fit stage: choose inference masks and fit their detectors on validation episodes.

``fit`` runs after ``train`` and before ``scan`` (thesis 3.2.2-3.2.3):

1. cut the validation episodes into snippets with the model's own feature encoder;
2. draw candidate masks (:func:`oodd_logs.detect.masks.candidate_masks`) and compute every validation
   snippet's error under every candidate in ONE batched call of
   :func:`oodd_logs.model.dynamics.snippet_errors`;
3. keep the ``M`` candidates with the lowest ``N**β · ε`` (:func:`oodd_logs.detect.masks.select_masks`);
   their columns of that error matrix are the ``(S, M)`` validation errors of the chosen masks;
4. fit one detector per mask for EVERY threshold method (``intervals``, ``mean_std``, ``max``),
   so ``scan --threshold`` can switch without refitting;
5. store all of it as plain types and tensors in ``artifact.inference``.

:func:`load_detectors` is the inverse that ``scan`` uses; :func:`check_inference` is what
:meth:`oodd_logs.model.artifact.Artifact.load` checks a stored section with.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from oodd_logs.detect.detectors import (
    METHODS,
    IntervalDetector,
    MaxDetector,
    MeanStdDetector,
    combine,
    detector_from_dict,
)
from oodd_logs.errors import ArtifactError, ConfigError
from oodd_logs.detect.masks import MaskSelection, candidate_masks, mask_to_string, select_masks

if TYPE_CHECKING:
    from oodd_logs.model.artifact import Artifact
    from oodd_logs.io.reader import Episode

__all__ = [
    "FitConfig",
    "FitResult",
    "fit_inference",
    "fit_from_files",
    "load_detectors",
    "check_inference",
    "default_output_path",
    "rate_sweep",
    "calibrate_rate",
    "CALIBRATION_RATES",
]

#: Version of the ``artifact.inference`` layout written here.
INFERENCE_VERSION = 1


@dataclass
class FitConfig:
    """Everything that decides a fit. ``oodd-logs fit`` options map onto fields; unset ones come
    from the preset the model was trained with (:func:`oodd_logs.train.presets.fit_defaults_for`)."""

    #: M: inference masks kept, one detector each. More masks catch more kinds of deviation but
    #: every one adds its false alarms (the snippet is OOD if ANY detector says so). Thesis: 10.
    num_inf_masks: int = 10
    #: fewest visible steps N in the reconstruction window of a candidate mask. Visible steps pin
    #: the reconstruction down where the dynamics are noisy. Thesis: 2 (classic), 3 (grid world).
    min_unmasked: int = 2
    #: most visible steps N (inclusive). Too many and the model can interpolate even OOD dynamics.
    max_unmasked: int = 5
    #: random candidate masks drawn per N; the error call runs S x (#N x this) snippets.
    num_per_unmasked: int = 10
    #: β in ε_adj = N**β · ε; > 0 makes masks with more visible steps earn their lower error.
    pwr: float = 0.27
    #: share of validation errors taken as lying in low-density regions, per detector.
    detection_err_rate: float = 0.05
    #: when set, ``detection_err_rate`` is not taken as given but calibrated: the largest rate of
    #: :data:`CALIBRATION_RATES` whose M interval detectors TOGETHER flag at most this share of
    #: held-out validation snippets (:func:`calibrate_rate`). A scan flags a snippet if any
    #: detector does, so the per-detector rate alone understates the false alarms 2-5x
    #: (docs/results/false_alarms.md).
    false_alarm_rate: float | None = None
    #: minimum width of a finite OOD interval; see ``min_error_dist_mode``. Thesis: 0.05 (absolute).
    min_error_dist: float = 0.05
    #: "relative": ``min_error_dist`` is a fraction of the validation errors' central 90% range
    #: (scale-free across losses and models); "absolute": error units, as in the thesis.
    min_error_dist_mode: str = "relative"
    #: k of the mu + k*sigma baseline.
    mean_std_k: float = 3.0
    #: c of the c * max baseline.
    max_c: float = 1.0
    #: threshold method scan uses when not told otherwise: intervals, mean_std or max.
    threshold: str = "intervals"
    #: seeds the candidate masks (the only randomness of fit).
    seed: int = 0
    #: steps between validation snippet starts; None = the training config's ``val_stride``.
    stride: int | None = None
    #: (snippet, mask) pairs per forward pass of the candidate error call; bounds memory.
    batch_size: int = 2048
    #: "auto" (cuda when available), "cpu" or "cuda".
    device: str = "auto"
    #: torch intra-op threads for the fit (restored afterwards); None = leave torch's setting.
    num_threads: int | None = 2

    def validate(self) -> FitConfig:
        """Raise :class:`ConfigError` naming the first invalid field; returns self."""
        checks = [
            (self.num_inf_masks >= 1, "num_inf_masks must be >= 1"),
            (0 <= self.min_unmasked <= self.max_unmasked, "need 0 <= min_unmasked <= max_unmasked"),
            (self.num_per_unmasked >= 1, "num_per_unmasked must be >= 1"),
            (self.pwr >= 0, "pwr must be >= 0"),
            (0 < self.detection_err_rate < 1, "detection_err_rate must be in (0, 1)"),
            (self.false_alarm_rate is None or 0 < self.false_alarm_rate < 1, "false_alarm_rate must be in (0, 1)"),
            (self.min_error_dist >= 0, "min_error_dist must be >= 0"),
            (self.min_error_dist_mode in ("relative", "absolute"), "min_error_dist_mode must be relative or absolute"),
            (math.isfinite(self.mean_std_k), "mean_std_k must be finite"),
            (self.max_c > 0, "max_c must be > 0"),
            (self.threshold in METHODS, f"threshold must be one of {', '.join(METHODS)}"),
            (self.stride is None or self.stride >= 1, "stride must be >= 1"),
            (self.batch_size >= 1, "batch_size must be >= 1"),
            (self.device in ("auto", "cpu", "cuda"), "device must be auto, cpu or cuda"),
            (self.num_threads is None or self.num_threads >= 1, "num_threads must be >= 1"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ConfigError(f"invalid fit config: {msg}")
        return self

    @classmethod
    def from_preset(cls, preset: str, observation_space: Any = None, **overrides: Any) -> FitConfig:
        """The preset's fit defaults (:class:`oodd_logs.train.presets.FitDefaults`) with ``overrides``
        (None values ignored) on top."""
        from oodd_logs.train.presets import fit_defaults_for

        names = {f.name for f in fields(cls)}
        bad = set(overrides) - names
        if bad:
            raise ConfigError(f"unknown fit option(s): {', '.join(sorted(bad))}")
        base = {k: v for k, v in asdict(fit_defaults_for(preset, observation_space)).items() if k in names}
        base.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**base)


@dataclass
class FitResult:
    """What a fit produced.

    Attributes:
        selection: the chosen masks and every candidate's statistics.
        detectors: method -> one fitted detector per chosen mask.
        val_flag_share: method -> ``{"per_detector": [M floats], "combined": float}``, share of
            validation snippets flagged (combined = flagged by any detector).
        num_snippets: validation snippets ``S``.
        num_episodes: validation episodes given.
        too_short: ``(episode_index, num_observations)`` of validation episodes shorter than Δ.
        config: the config used (``stride`` resolved).
        inference: the dict stored in ``artifact.inference``.
        seconds: wall time, s (``error_seconds`` of it in the candidate error call).
        output: file written by :func:`fit_from_files`, else None.
        warnings: reader and compatibility warnings, each naming its file.
    """

    selection: MaskSelection
    detectors: dict[str, list[Any]]
    val_flag_share: dict[str, dict[str, Any]]
    num_snippets: int
    num_episodes: int
    too_short: list[tuple[int, int]]
    config: FitConfig
    inference: dict[str, Any]
    seconds: float = 0.0
    error_seconds: float = 0.0
    output: str | None = None
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (what ``oodd-logs fit --json`` prints)."""
        sel = self.selection
        return {
            "output": self.output,
            "config": asdict(self.config),
            "num_snippets": self.num_snippets,
            "num_episodes": self.num_episodes,
            "too_short": [{"episode": i, "observations": n} for i, n in self.too_short],
            "num_candidates": int(len(sel.candidates)),
            "masks": [
                {
                    "mask": text,
                    "visible": int(sel.visible_counts[m]),
                    "eps": float(sel.eps[m]),
                    "eps_adj": float(sel.eps_adj[m]),
                    "intervals": {meth: _json_intervals(self.detectors[meth][m].intervals_) for meth in METHODS},
                    "val_flag_share": {meth: self.val_flag_share[meth]["per_detector"][m] for meth in METHODS},
                }
                for m, text in enumerate(sel.strings())
            ],
            "default_method": self.config.threshold,
            "val_flag_share": {meth: self.val_flag_share[meth]["combined"] for meth in METHODS},
            "calibration": self.inference.get("calibration"),
            "seconds": self.seconds,
            "error_seconds": self.error_seconds,
            "warnings": list(self.warnings),
        }


def _json_intervals(intervals: list[tuple[float, float]]) -> list[list[float | str]]:
    """JSON has no infinity: write it as the strings "inf" / "-inf"."""
    return [[lo if math.isfinite(lo) else ("-inf" if lo < 0 else "inf"), hi if math.isfinite(hi) else "inf"]
            for lo, hi in intervals]


#: per-detector rates :func:`calibrate_rate` chooses from.
CALIBRATION_RATES = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1)


def rate_sweep(
    val_errors: np.ndarray, rates: Sequence[float], *, min_dist: float, min_dist_mode: str
) -> list[dict[str, Any]]:
    """Held-out false-alarm shares of interval detectors fitted at each rate.

    Args:
        val_errors: ``(S, M)`` validation errors of the M inference masks, snippets in episode
            order; the first half fits, the second half is judged (so the share is measured on
            snippets the detectors did not see, mostly of other episodes).
        rates: per-detector ``detection_err_rate`` values to try.
        min_dist, min_dist_mode: as in the fit.

    Returns:
        one dict per rate: ``rate``, ``per_detector`` (mean held-out share flagged by one detector),
        ``combined`` (held-out share flagged by any), ``independent`` (``1 - prod(1 - p_m)`` of the
        per-detector shares: what the combined share would be if the masks were independent).
    """
    e = np.asarray(val_errors, dtype=np.float64)
    half = len(e) // 2
    if half < 1:
        raise ConfigError(f"a rate sweep needs at least 2 validation snippets, got {len(e)}")
    fit, held = e[:half], e[half:]
    out = []
    for r in rates:
        v = np.stack([IntervalDetector(rate=r, min_dist=min_dist, min_dist_mode=min_dist_mode).fit(fit[:, m])
                      .predict(held[:, m]) for m in range(e.shape[1])], axis=1)  # (S - S/2, M)
        p = v.mean(axis=0)
        out.append({"rate": float(r), "per_detector": float(p.mean()), "combined": float(combine(v).mean()),
                    "independent": float(1 - np.prod(1 - p))})
    return out


def calibrate_rate(
    val_errors: np.ndarray, target: float, *, min_dist: float, min_dist_mode: str,
    rates: Sequence[float] = CALIBRATION_RATES,
) -> tuple[float, list[dict[str, Any]]]:
    """The largest per-detector rate whose detectors together flag at most ``target`` of
    held-out validation snippets (:func:`rate_sweep`); the smallest rate if none does.

    Returns ``(rate, sweep)``. The rule uses validation data only; the detectors are then refit
    at that rate on all validation errors.
    """
    sweep = rate_sweep(val_errors, sorted(rates), min_dist=min_dist, min_dist_mode=min_dist_mode)
    ok = [row["rate"] for row in sweep if row["combined"] <= target]
    return (max(ok) if ok else float(min(rates))), sweep


def _make_detectors(config: FitConfig) -> dict[str, Callable[[], Any]]:
    return {
        "intervals": lambda: IntervalDetector(
            rate=config.detection_err_rate, min_dist=config.min_error_dist, min_dist_mode=config.min_error_dist_mode
        ),
        "mean_std": lambda: MeanStdDetector(k=config.mean_std_k),
        "max": lambda: MaxDetector(c=config.max_c),
    }


def fit_inference(
    artifact: Artifact,
    val_episodes: Sequence[Episode],
    config: FitConfig | None = None,
    *,
    source: str = "validation episodes",
) -> FitResult:
    """Choose the inference masks, fit every detector, and store them in ``artifact.inference``.

    Args:
        artifact: a trained model (``inference`` is replaced).
        val_episodes: episodes of normal operation not used for training.
        config: the fit settings; default :class:`FitConfig`.
        source: names the validation data in error messages (e.g. the files).

    Returns:
        :class:`FitResult`. ``artifact.inference`` then holds, as plain types and tensors,
        ``masks`` (M x Δ bools), ``mask_strings``, ``visible_counts``, ``eps``, ``eps_adj``,
        ``detectors`` (method -> list of ``to_dict()``), ``default_method``, ``fit_config``,
        ``val_flag_share``, ``val_errors`` (float32 tensor (S, M)), ``context_len``,
        ``snippet_len``, ``num_val_snippets``, ``version``.
    """
    import torch

    from oodd_logs.model.dynamics import snippet_errors
    from oodd_logs.model.snippets import build_snippets
    from oodd_logs.train.loop import resolve_device

    config = config or FitConfig()
    config.validate()
    t_start = time.perf_counter()
    C, R = int(artifact.config.context_len), int(artifact.config.recon_len)
    D = C + R
    stride = config.stride if config.stride is not None else int(getattr(artifact.config, "val_stride", 1))
    config = FitConfig(**{**asdict(config), "stride": stride})
    if not val_episodes:
        raise ConfigError(f"{source}: no validation episodes to fit on")
    val = build_snippets(val_episodes, artifact.encoder, D, stride)
    S = len(val)
    if S < 2:
        longest = max(e.num_observations for e in val_episodes)
        raise ConfigError(
            f"{source}: {S} validation snippet(s) of {D} steps (longest episode has {longest} observations); "
            "a detector needs at least 2: give more or longer validation episodes, or a smaller --stride"
        )

    rng = np.random.default_rng(config.seed)
    candidates = candidate_masks(C, R, config.min_unmasked, config.max_unmasked, config.num_per_unmasked, rng)
    device = resolve_device(config.device)
    old_threads = torch.get_num_threads()
    if config.num_threads is not None:
        torch.set_num_threads(config.num_threads)
    timing = {"errors": 0.0}

    def errors_fn(masks: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        # batch_size counts (snippet, mask) pairs: each forward pass runs every candidate.
        per = max(1, config.batch_size // len(masks))
        errs = snippet_errors(artifact.model, val.snippets, masks, batch_size=per, device=device)  # (S, K)
        timing["errors"] += time.perf_counter() - t0
        if not np.all(np.isfinite(errs)):
            where = artifact.path or "the model"
            raise ArtifactError(f"{where}: the model gives non-finite errors on {source}; retrain it")
        return errs

    try:
        selection = select_masks(candidates, errors_fn, config.num_inf_masks, config.pwr, C)
    finally:
        torch.set_num_threads(old_threads)
    artifact.model.to("cpu")  # the artifact is saved from CPU tensors; leave it where load puts it

    errors = selection.errors  # (S, M)
    calibration = None
    if config.false_alarm_rate is not None:
        rate, sweep = calibrate_rate(
            errors, config.false_alarm_rate, min_dist=config.min_error_dist, min_dist_mode=config.min_error_dist_mode
        )
        calibration = {"target": config.false_alarm_rate, "rate": rate, "sweep": sweep}
        config = FitConfig(**{**asdict(config), "detection_err_rate": rate})
    factories = _make_detectors(config)
    detectors: dict[str, list[Any]] = {}
    shares: dict[str, dict[str, Any]] = {}
    for method in METHODS:
        dets = [factories[method]().fit(errors[:, m]) for m in range(errors.shape[1])]
        verdicts = np.stack([d.predict(errors[:, m]) for m, d in enumerate(dets)], axis=1)  # (S, M)
        detectors[method] = dets
        shares[method] = {
            "per_detector": [float(v) for v in verdicts.mean(axis=0)],
            "combined": float(combine(verdicts).mean()),
        }

    inference = {
        "version": INFERENCE_VERSION,
        "context_len": C,
        "snippet_len": D,
        "masks": [[bool(b) for b in row] for row in selection.masks],
        "mask_strings": [mask_to_string(m, C) for m in selection.masks],
        "visible_counts": [int(n) for n in selection.visible_counts],
        "eps": [float(x) for x in selection.eps],
        "eps_adj": [float(x) for x in selection.eps_adj],
        "detectors": {method: [d.to_dict() for d in dets] for method, dets in detectors.items()},
        "default_method": config.threshold,
        "fit_config": asdict(config),
        "val_flag_share": shares,
        "num_val_snippets": S,
        "val_errors": torch.from_numpy(errors.astype(np.float32)),  # (S, M), for refits and plots
        "calibration": calibration,
    }
    artifact.inference = inference
    return FitResult(
        selection=selection,
        detectors=detectors,
        val_flag_share=shares,
        num_snippets=S,
        num_episodes=len(val_episodes),
        too_short=list(val.too_short),
        config=config,
        inference=inference,
        seconds=time.perf_counter() - t_start,
        error_seconds=timing["errors"],
    )


def _finite_list(value: Any, n: int, what: str, low: float = -math.inf, high: float = math.inf) -> None:
    if (not isinstance(value, (list, tuple)) or len(value) != n
            or not all(type(x) in (int, float) and math.isfinite(x) and low <= x <= high for x in value)):
        raise ValueError(f"{what} must be {n} finite number(s) in [{low}, {high}]")


def check_inference(inference: Any, context_len: int, snippet_len: int) -> None:
    """Raise ValueError naming the first field of a stored ``artifact.inference`` that is missing,
    of the wrong type or inconsistent with the model (``context_len`` C, ``snippet_len`` Δ).

    Everything :func:`fit_inference` writes is checked, so a damaged or edited file is refused
    when it is loaded, never turned into masks or detectors that quietly flag nothing.
    """
    from oodd_logs.model.artifact import check_fields
    from oodd_logs.detect.masks import check_saved_masks

    if not isinstance(inference, dict):
        raise ValueError(f"inference is a {type(inference).__name__}, not a dict")
    for key in ("version", "context_len", "snippet_len", "masks", "detectors", "default_method"):
        if key not in inference:
            raise ValueError(f"inference lacks {key!r}")
    if inference["version"] != INFERENCE_VERSION or type(inference["version"]) is not int:
        raise ValueError(f"inference version {inference['version']!r:.40}; this build reads {INFERENCE_VERSION}")
    for key, want in (("context_len", context_len), ("snippet_len", snippet_len)):
        if type(inference[key]) is not int or inference[key] != want:
            raise ValueError(f"inference {key} is {inference[key]!r:.40}, the model's is {want}")
    try:
        masks = check_saved_masks(inference["masks"], context_len, snippet_len)
    except ValueError as exc:
        raise ValueError(f"inference {exc}") from None
    M = len(masks)
    if "mask_strings" in inference and inference["mask_strings"] != [mask_to_string(m, context_len) for m in masks]:
        raise ValueError("inference mask_strings do not describe its masks")
    if "visible_counts" in inference:
        visible = [int(n) for n in (~masks[:, context_len:]).sum(axis=1)]
        if inference["visible_counts"] != visible or not all(type(n) is int for n in inference["visible_counts"]):
            raise ValueError("inference visible_counts do not match its masks")
    for key in ("eps", "eps_adj"):
        if key in inference:
            _finite_list(inference[key], M, f"inference {key}", low=0.0)

    saved = inference["detectors"]
    if not isinstance(saved, dict) or not saved:
        raise ValueError("inference detectors must be a non-empty dict of threshold method -> detectors")
    for method, dets in saved.items():
        if method not in METHODS:
            raise ValueError(f"inference detectors hold unknown threshold method {method!r:.40}")
        if not isinstance(dets, (list, tuple)) or len(dets) != M:
            n = len(dets) if isinstance(dets, (list, tuple)) else type(dets).__name__
            raise ValueError(f"inference has {n} {method} detector(s) for {M} mask(s); it needs one per mask")
        for i, d in enumerate(dets):
            try:
                det = detector_from_dict(d)
            except ValueError as exc:
                raise ValueError(f"inference {method} detector {i}: {exc}") from None
            if det.kind != method:
                raise ValueError(f"inference {method} detector {i} is a {det.kind} detector")
    default = inference["default_method"]
    if not isinstance(default, str) or default not in saved:
        raise ValueError(f"inference default_method {default!r:.40} is not one of its methods ({', '.join(saved)})")

    if "fit_config" in inference:
        cfg = inference["fit_config"]
        check_fields(FitConfig, cfg, "inference fit_config")
        names = {f.name for f in fields(FitConfig)}
        try:
            FitConfig(**{k: v for k, v in cfg.items() if k in names}).validate()
        except ConfigError as exc:
            raise ValueError(f"inference fit_config: {exc}") from None
    if "val_flag_share" in inference:
        shares = inference["val_flag_share"]
        if not isinstance(shares, dict) or set(shares) != set(saved):
            raise ValueError("inference val_flag_share must have one entry per threshold method")
        for method, share in shares.items():
            if not isinstance(share, dict) or set(share) != {"per_detector", "combined"}:
                raise ValueError(f"inference val_flag_share[{method!r}] must hold per_detector and combined")
            _finite_list(share["per_detector"], M, f"inference val_flag_share[{method!r}] per_detector", 0.0, 1.0)
            _finite_list([share["combined"]], 1, f"inference val_flag_share[{method!r}] combined", 0.0, 1.0)
    num = inference.get("num_val_snippets")
    if "num_val_snippets" in inference and (type(num) is not int or num < 2):
        raise ValueError(f"inference num_val_snippets is {num!r:.40}, not an integer >= 2")
    errors = inference.get("val_errors")
    if errors is not None:
        import torch

        if not isinstance(errors, torch.Tensor) or not errors.is_floating_point() or errors.ndim != 2:
            raise ValueError("inference val_errors must be a 2-d float tensor (snippets, masks)")
        if errors.shape[1] != M or (num is not None and errors.shape[0] != num):
            raise ValueError(f"inference val_errors have shape {tuple(errors.shape)}, expected ({num}, {M})")
        if not bool(torch.isfinite(errors).all()):
            raise ValueError("inference val_errors hold non-finite values")
    cal = inference.get("calibration")
    if cal is not None:
        if not isinstance(cal, dict) or not {"target", "rate", "sweep"} <= set(cal) or not isinstance(cal["sweep"], list):
            raise ValueError("inference calibration must hold target, rate and sweep")
        _finite_list([cal["target"], cal["rate"]], 2, "inference calibration target and rate", 0.0, 1.0)


def load_detectors(
    inference: dict[str, Any] | None, method: str | None = None, *, source: str | None = None
) -> tuple[np.ndarray, list[Any]]:
    """The masks and fitted detectors saved by :func:`fit_inference`, for ``scan``.

    Args:
        inference: ``artifact.inference``.
        method: ``intervals``, ``mean_std`` or ``max``; None = the fit's default method.
        source: the model file, which every error message starts with.

    Returns:
        ``(masks (M, Δ) bool, [M detectors])``, detector ``m`` judging mask ``m``'s errors.
    """
    where = source or "the model"
    if not inference:
        raise ConfigError(f"{where}: the model has no inference masks or detectors yet; "
                          "run `oodd-logs fit MODEL VAL.mcap` first")
    try:
        method = method or inference["default_method"]
        saved = inference["detectors"]
        if not isinstance(saved, dict):
            raise TypeError(f"detectors is a {type(saved).__name__}, not a table of methods")
        if method not in saved:
            raise ConfigError(
                f"{where}: threshold method {method!r} is not in the model; it has {', '.join(saved)} "
                "(refit to add others)"
            )
        masks = np.asarray(inference["masks"], dtype=bool)
        dets = [detector_from_dict(d) for d in saved[method]]
    except (KeyError, TypeError, ValueError) as exc:
        raise ArtifactError(
            f"{where}: damaged inference section ({type(exc).__name__}: {exc}); refit or retrain it"
        ) from None
    if masks.ndim != 2 or len(dets) != len(masks):
        raise ArtifactError(
            f"{where}: damaged inference section: {len(dets)} detectors for masks of shape {masks.shape}; "
            "refit or retrain it"
        )
    return masks, dets


def default_output_path(model_path: str | os.PathLike[str]) -> str:
    """Where ``fit`` writes by default: ``model.pt`` -> ``model.fitted.pt`` (never the input)."""
    path = os.fspath(model_path)
    stem = path[:-3] if path.endswith(".pt") else path
    return stem + ".fitted.pt"


def fit_from_files(
    model_path: str | os.PathLike[str],
    val_files: Sequence[str | os.PathLike[str]],
    output: str | os.PathLike[str] | None = None,
    *,
    overrides: dict[str, Any] | None = None,
    warn: Callable[[str], None] | None = None,
    spec: Any = None,
) -> FitResult:
    """Load a model, read validation logs, fit, and write the fitted artifact to a NEW file.

    Args:
        model_path: a trained artifact.
        val_files: validation logs of normal operation.
        output: file to write; default :func:`default_output_path` (never ``model_path`` itself
            unless given explicitly). Written atomically.
        overrides: :class:`FitConfig` fields over the preset's defaults (None values ignored).
        warn: receives warnings (damaged logs, other env id, perturbed validation steps).
        spec: log-spec fields over the model's stored spec (``oodd_logs.io.logspec``), for logs other
            tools recorded; None: the model's spec (None for models trained on oodd-logs' own logs).
    """
    from oodd_logs.model.artifact import Artifact
    from oodd_logs.io.foreign import read_any
    from oodd_logs.io.logspec import resolve_spec

    if not val_files:
        raise ConfigError("no validation logs given")
    artifact = Artifact.load(model_path)
    config = FitConfig.from_preset(artifact.preset, artifact.header.observation_space, **(overrides or {}))
    config.validate()
    out = os.fspath(output) if output is not None else default_output_path(model_path)

    notes: list[str] = []

    def note(text: str) -> None:
        notes.append(text)
        if warn is not None:
            warn(text)

    log_spec = resolve_spec(spec, artifact.log_spec)
    episodes: list[Episode] = []
    for f in val_files:
        f = os.fspath(f)
        log = read_any(f, log_spec)
        for w in log.report.warnings:
            note(w if w.startswith(f) else f"{f}: {w}")
        for w in artifact.check_compatible(log.header, source=f):
            note(w)
        if not log.episodes:
            raise ConfigError(f"{f}: no episodes to fit on")
        perturbed = sum(1 for e in log.episodes if e.perturbed.any())
        if perturbed:
            # The detectors learn what normal errors look like; perturbed steps widen that picture.
            note(f"{f}: {perturbed} of {len(log.episodes)} episode(s) have perturbed steps; "
                 "validation logs should hold normal operation only")
        episodes.extend(log.episodes)
    source = ", ".join(os.fspath(f) for f in val_files)
    result = fit_inference(artifact, episodes, config, source=source)
    artifact.save(out)
    result.output = out
    result.warnings = notes
    return result
