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
5. store all of it in ``artifact.inference``, an :class:`~oodd_logs.detect.inference.InferenceState`.

:func:`fit_logs` does the same from validation log files, :func:`fit_from_files` also loads the
model and writes the fitted one.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from oodd_logs.detect.config import FitConfig
from oodd_logs.detect.detectors import METHODS, IntervalDetector, MaxDetector, MeanStdDetector
from oodd_logs.detect.inference import INFERENCE_VERSION, InferenceState, judge_errors
from oodd_logs.detect.masks import MaskSelection, candidate_masks, select_masks
from oodd_logs.errors import ArtifactError, ConfigError

if TYPE_CHECKING:
    from oodd_logs.io.reader import Episode
    from oodd_logs.model.artifact import Artifact

__all__ = [
    "FitConfig",
    "FitResult",
    "fit_inference",
    "fit_logs",
    "fit_from_files",
    "read_validation_logs",
    "default_output_path",
    "rate_sweep",
    "calibrate_rate",
    "CALIBRATION_RATES",
]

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
        inference: the state stored in ``artifact.inference``.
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
    inference: InferenceState
    seconds: float = 0.0
    error_seconds: float = 0.0
    output: str | None = None
    warnings: list[str] = field(default_factory=list)
    #: the alarm budget's fit: rule parameters per method and which data calibrated them (or None)
    alarms: dict[str, Any] | None = None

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
            "calibration": self.inference.calibration,
            "alarms": self.alarms,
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
        dets = [IntervalDetector(rate=r, min_dist=min_dist, min_dist_mode=min_dist_mode).fit(fit[:, m])
                for m in range(e.shape[1])]
        judged = judge_errors(held, dets)  # (S - S/2, M)
        p = judged.verdicts.mean(axis=0)
        out.append({"rate": float(r), "per_detector": float(p.mean()), "combined": float(judged.flagged.mean()),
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
    calibration_episodes: Sequence[Episode] | None = None,
    calibration_source: str | None = None,
) -> FitResult:
    """Choose the inference masks, fit every detector and the alarm rule, and store them in
    ``artifact.inference``.

    Args:
        artifact: a trained model (``inference`` is replaced).
        val_episodes: episodes of normal operation not used for training.
        config: the fit settings; default :class:`FitConfig`.
        source: names the validation data in error messages (e.g. the files).
        calibration_episodes: nominal episodes that fit the alarm budget only; None holds out the
            last ``config.calibration_share`` of ``val_episodes`` for it instead.
        calibration_source: names the calibration data in the fit's report.

    Returns:
        :class:`FitResult`; ``artifact.inference`` then holds the new
        :class:`~oodd_logs.detect.inference.InferenceState`.
    """

    from oodd_logs.model.dynamics import snippet_errors
    from oodd_logs.model.snippets import build_snippets
    from oodd_logs.runtime.precision import bf16_units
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
    val_episodes, calibration_episodes, calibration_source = _calibration_split(
        val_episodes, calibration_episodes, calibration_source, config.calibration_share, source
    )
    val = build_snippets(val_episodes, artifact.encoder, D, stride)
    S = len(val)
    if S < 2:
        longest = max(e.num_observations for e in val_episodes)
        raise ConfigError(
            f"{source}: {S} validation snippet(s) of {D} steps (longest episode has {longest} observations); "
            "a detector needs at least 2: give more or longer validation episodes, or a smaller --stride"
        )

    rng = np.random.default_rng(config.seed)
    if config.masks:
        candidates = given_masks(config.masks, C, D)
    else:
        candidates = candidate_masks(C, R, config.min_unmasked, config.max_unmasked, config.num_per_unmasked, rng,
                                     counts=config.visible_counts)
    device = resolve_device(config.device)
    if config.precision == "bf16" and not bf16_units(device.type):
        raise ConfigError(f"this {device.type.upper()} has no bf16 units (AMX or AVX-512-bf16 on CPU, or CUDA), so it "
                          "cannot compute the errors a bf16 model is fitted on; fit with --precision fp32")
    timing = {"errors": 0.0}

    def errors_fn(masks: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        # batch_size counts (snippet, mask) pairs: each forward pass runs every candidate.
        per = max(1, config.batch_size // len(masks))
        errs = snippet_errors(artifact.model, val.snippets, masks, batch_size=per, device=device,
                              precision=config.precision)  # (S, K)
        timing["errors"] += time.perf_counter() - t0
        if not np.all(np.isfinite(errs)):
            where = artifact.path or "the model"
            raise ArtifactError(f"{where}: the model gives non-finite errors on {source}; retrain it")
        return errs

    with _torch_threads(config.num_threads):
        num = len(candidates) if config.masks else config.num_inf_masks
        selection = select_masks(candidates, errors_fn, num, config.pwr, C,
                                 per_count=config.visible_counts is not None and not config.masks)

    errors = selection.errors  # (S, M)
    whitening = None
    if config.whiten:
        from oodd_logs.model.dynamics import fit_whitening

        t0 = time.perf_counter()
        final = np.asarray(selection.masks, dtype=bool)
        with _torch_threads(config.num_threads):
            whitening = fit_whitening(artifact.model, val.snippets, final, device=device, precision=config.precision)
            errors = snippet_errors(artifact.model, val.snippets, final, batch_size=config.batch_size, device=device,
                                    precision=config.precision, whitening=whitening)
        timing["errors"] += time.perf_counter() - t0
    if config.forecast_detector:
        t0 = time.perf_counter()
        with _torch_threads(config.num_threads):
            selection, errors, whitening = _add_forecast_detector(artifact, val.snippets, selection, errors, whitening,
                                                                  config, device)
        timing["errors"] += time.perf_counter() - t0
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
        judged = judge_errors(errors, dets)  # (S, M)
        detectors[method] = dets
        shares[method] = {
            "per_detector": [float(v) for v in judged.verdicts.mean(axis=0)],
            "combined": float(judged.flagged.mean()),
        }

    with _torch_threads(config.num_threads):
        rules, alarms, feature_scale = _fit_alarm_rules(artifact, np.asarray(selection.masks, dtype=bool), detectors,
                                                        calibration_episodes, calibration_source, config, device,
                                                        whitening)
    artifact.model.to("cpu")  # the artifact is saved from CPU tensors; leave it where load puts it

    inference = InferenceState(
        version=INFERENCE_VERSION,
        context_len=C,
        snippet_len=D,
        masks=np.asarray(selection.masks, dtype=bool),
        eps=[float(x) for x in selection.eps],
        eps_adj=[float(x) for x in selection.eps_adj],
        detectors=detectors,
        default_method=config.threshold,
        fit_config=asdict(config),
        val_flag_share=shares,
        num_val_snippets=S,
        val_errors=errors.astype(np.float32),  # (S, M), for refits and plots
        calibration=calibration,
        rules=rules,
        feature_scale=feature_scale,
        whitening=whitening,
        source=artifact.path,
    )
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
        alarms=alarms,
    )


def _add_forecast_detector(
    artifact: Artifact, snippets: np.ndarray, selection: Any, errors: np.ndarray, whitening: Any,
    config: FitConfig, device: Any,
) -> tuple[Any, np.ndarray, list[Any]]:
    """The selection, errors and whitening with one more mask that hides every step after the
    context, its error the whitened norm of its residuals (the chosen masks keep theirs)."""
    from dataclasses import replace

    from oodd_logs.model.dynamics import fit_whitening, snippet_errors

    if artifact.model._groups:
        raise ConfigError("--forecast-detector judges whitened residuals: it needs continuous (Box) states only")
    C, D = int(artifact.config.context_len), int(artifact.config.context_len + artifact.config.recon_len)
    forecast = np.zeros((1, D), dtype=bool)
    forecast[0, C:] = True
    masks = np.asarray(selection.masks, dtype=bool)
    w = fit_whitening(artifact.model, snippets, forecast, device=device, precision=config.precision)
    err = snippet_errors(artifact.model, snippets, forecast, batch_size=config.batch_size, device=device,
                         precision=config.precision, whitening=w)  # (S, 1)
    eps = float(err.mean())
    selection = replace(
        selection,
        masks=np.concatenate([masks, forecast]),
        visible_counts=np.concatenate([np.asarray(selection.visible_counts), [0]]),
        eps=np.concatenate([np.asarray(selection.eps, dtype=np.float64), [eps]]),
        eps_adj=np.concatenate([np.asarray(selection.eps_adj, dtype=np.float64), [eps]]),
        errors=np.concatenate([selection.errors, err], axis=1),
        index=np.concatenate([np.asarray(selection.index), [-1]]),
    )
    return selection, np.concatenate([errors, err], axis=1), list(whitening or [None] * len(masks)) + [w[0]]


def given_masks(texts: Sequence[str], context_len: int, snippet_len: int) -> np.ndarray:
    """Masks given as text (``ccccc...#``) as ``(M, Δ)`` bool, or a ConfigError naming the bad one:
    each must be Δ steps long, with the model's C context steps, and hide at least one step."""
    from oodd_logs.detect.masks import mask_from_string

    rows = []
    for text in texts:
        try:
            mask, ctx = mask_from_string(text)
        except ValueError:
            raise ConfigError(f"mask {text!r}: use c for context, . for visible and # for masked steps") from None
        if len(mask) != snippet_len or ctx != context_len:
            raise ConfigError(f"mask {text!r}: the model's snippets have {context_len} context steps and "
                              f"{snippet_len} steps in all (e.g. {'c' * context_len + '.' * (snippet_len - context_len - 1) + '#'})")
        if not mask.any():
            raise ConfigError(f"mask {text!r} hides no step; a detector judges the error on hidden steps")
        rows.append(mask)
    return np.stack(rows)


@contextlib.contextmanager
def _torch_threads(n: int | None) -> Iterator[None]:
    """torch's intra-op threads set to ``n`` (None: left alone) for the block, restored after it."""
    import torch

    old = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _calibration_split(
    val_episodes: Sequence[Episode],
    calibration_episodes: Sequence[Episode] | None,
    calibration_source: str | None,
    share: float,
    source: str,
) -> tuple[list[Episode], list[Episode], str]:
    """``(episodes that fit masks and detectors, episodes that fit the alarm budget, their name)``.

    Given calibration episodes are used as they are. Otherwise the last ``share`` of the
    validation episodes (at least one, in file order) is held out, so the budget is met on episodes
    that chose neither the masks nor the intervals; with a single validation episode, or
    ``share`` 0, the fitting episodes calibrate too (the report says so).
    """
    val = list(val_episodes)
    if calibration_episodes is not None:
        if not calibration_episodes:
            raise ConfigError(f"{calibration_source or 'calibration logs'}: no episodes to calibrate the alarms on")
        return val, list(calibration_episodes), calibration_source or "calibration episodes"
    n = len(val)
    held = min(n - 1, max(1, round(share * n))) if share > 0 else 0
    if held == 0:
        return val, val, f"{source} (the fitting episodes themselves)"
    return val[: n - held], val[n - held :], f"the last {held} of {n} episodes of {source}, held out"


def _fit_alarm_rules(
    artifact: Artifact,
    masks: np.ndarray,
    detectors: dict[str, list[Any]],
    episodes: Sequence[Episode],
    source: str,
    config: FitConfig,
    device: str,
    whitening: Any = None,
) -> tuple[dict[str, Any], dict[str, Any], list[float]]:
    """Fit the CUSUM rule of every threshold method on the calibration episodes' combined scores
    (snippets at stride 1, as a scan makes them), to the budget ``config.alarms_per_hour``.

    The same forward passes give each state variable's mean error on these nominal snippets,
    the scale that attribution divides by (:attr:`InferenceState.feature_scale`); returned third.
    """
    from oodd_logs.detect.alarms import fit_cusum_rules, nominal_hours
    from oodd_logs.detect.baseline import episode_region_features
    from oodd_logs.model.dynamics import snippet_errors
    from oodd_logs.model.snippets import make_snippets, snippet_starts

    D = int(artifact.config.context_len + artifact.config.recon_len)
    scores: dict[str, list[np.ndarray]] = {m: [] for m in detectors}
    regions: list[np.ndarray] = []
    times = []
    var_sum = np.zeros(artifact.model.num_state_variables, dtype=np.float64)
    var_count = 0
    for ep in episodes:
        if ep.num_observations < D:
            continue
        encoded = artifact.encoder.encode(ep)
        tokens = make_snippets(encoded, D, 1)
        if config.region_baseline:
            regions.append(episode_region_features(artifact.encoder, ep, D, snippet_starts(ep.num_observations, D, 1),
                                                   tokens=encoded))
        errors, per_var = snippet_errors(artifact.model, tokens, masks, batch_size=max(1, config.batch_size // len(masks)),
                                         device=device, per_variable=True, precision=config.precision,
                                         whitening=whitening)
        var_sum += per_var.sum(axis=0)
        var_count += len(per_var)
        for method, dets in detectors.items():
            scores[method].append(judge_errors(errors, dets).score)
        times.append(ep.log_times_ns)
    hours = nominal_hours(times)
    if not times or hours <= 0:
        raise ConfigError(f"{source}: no calibration episode is long enough for a snippet ({D} observations)")
    rules = fit_cusum_rules(scores, hours, alarms_per_hour=config.alarms_per_hour,
                            design_score=config.alarm_design_score, confidence=config.alarm_confidence, stride=1,
                            features=regions if config.region_baseline else None)
    by_method = {m: r.to_dict() for m, r in rules.items()}
    stored = {"cusum": {"by_method": by_method, "source": source, "episodes": len(times), "hours": hours}}
    shown = {m: r.summary() for m, r in rules.items()}
    scale = var_sum / max(var_count, 1)
    if not np.all(np.isfinite(scale)):
        where = artifact.path or "the model"
        raise ArtifactError(f"{where}: the model gives non-finite errors on {source}; retrain it")
    return stored, {"rule": config.alarm_rule, "source": source, "episodes": len(times), "hours": hours,
                    "cusum": shown}, [float(x) for x in scale]


def default_output_path(model_path: str | os.PathLike[str]) -> str:
    """Where ``fit`` writes by default: ``model.pt`` -> ``model.fitted.pt`` (never the input)."""
    path = os.fspath(model_path)
    stem = path[:-3] if path.endswith(".pt") else path
    return stem + ".fitted.pt"


def read_validation_logs(
    artifact: Artifact,
    val_files: Sequence[str | os.PathLike[str]],
    *,
    warn: Callable[[str], None] | None = None,
    spec: Any = None,
) -> tuple[list[Episode], list[str]]:
    """The episodes of validation logs, checked against the model's spaces, and the warnings
    (damaged logs, another env id, perturbed steps), each naming its file and also sent to ``warn``."""
    from oodd_logs.io.foreign import read_any
    from oodd_logs.io.logspec import resolve_spec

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
    return episodes, notes


def fit_logs(
    artifact: Artifact,
    val_files: Sequence[str | os.PathLike[str]],
    *,
    overrides: dict[str, Any] | None = None,
    warn: Callable[[str], None] | None = None,
    spec: Any = None,
    calibrate_files: Sequence[str | os.PathLike[str]] | None = None,
) -> FitResult:
    """Read validation logs and fit ``artifact`` on them in memory (``artifact.inference`` is replaced);
    ``calibrate_files`` (nominal logs) fit the alarm budget, else part of the validation episodes does.

    Args:
        artifact: a trained model.
        val_files: validation logs of normal operation.
        overrides: :class:`FitConfig` fields over the preset's defaults (None values ignored).
        warn: receives warnings (damaged logs, other env id, perturbed validation steps).
        spec: log-spec fields over the model's stored spec (``oodd_logs.io.logspec``), for logs other
            tools recorded; None: the model's spec (None for models trained on oodd-logs' own logs).
    """
    if not val_files:
        raise ConfigError("no validation logs given")
    config = FitConfig.from_preset(artifact.preset, artifact.header.observation_space, artifact.config, **(overrides or {}))
    config.validate()
    episodes, notes = read_validation_logs(artifact, val_files, warn=warn, spec=spec)
    source = ", ".join(os.fspath(f) for f in val_files)
    cal_episodes, cal_source = None, None
    if calibrate_files:
        cal_episodes, cal_notes = read_validation_logs(artifact, calibrate_files, warn=warn, spec=spec)
        notes += cal_notes
        cal_source = ", ".join(os.fspath(f) for f in calibrate_files)
    result = fit_inference(artifact, episodes, config, source=source, calibration_episodes=cal_episodes,
                           calibration_source=cal_source)
    result.warnings = notes
    return result


def fit_from_files(
    model_path: str | os.PathLike[str],
    val_files: Sequence[str | os.PathLike[str]],
    output: str | os.PathLike[str] | None = None,
    *,
    overrides: dict[str, Any] | None = None,
    warn: Callable[[str], None] | None = None,
    spec: Any = None,
    calibrate_files: Sequence[str | os.PathLike[str]] | None = None,
) -> FitResult:
    """Load a model, fit it on validation logs (:func:`fit_logs`; ``calibrate_files`` fit the
    alarm budget), and write the fitted artifact to a NEW file: ``output``, default
    :func:`default_output_path` (never ``model_path`` itself unless given explicitly), written
    atomically."""
    from oodd_logs.model.artifact import Artifact

    if not val_files:
        raise ConfigError("no validation logs given")
    artifact = Artifact.load(model_path)
    out = os.fspath(output) if output is not None else default_output_path(model_path)
    result = fit_logs(artifact, val_files, overrides=overrides, warn=warn, spec=spec, calibrate_files=calibrate_files)
    artifact.save(out)
    result.output = out
    return result
