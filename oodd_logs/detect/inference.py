"""The fitted inference state: the masks and detectors ``fit`` chose, as one object.

:class:`InferenceState` is what ``artifact.inference`` holds. It is stored as a plain dict of
lists, numbers, strings and one tensor (:meth:`InferenceState.to_dict`), so an artifact loads with
``torch.load(weights_only=True)``; :meth:`InferenceState.from_dict` checks every stored field
before it becomes masks or detectors, since an edited file must never load as a model that
quietly flags nothing.

:func:`judge_errors` is the one place where ``M`` detectors judge ``(S, M)`` errors: scan,
evaluate and fit all go through it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from oodd_logs.detect.detectors import METHODS, combine, combined_score, detector_from_dict
from oodd_logs.detect.masks import mask_to_string
from oodd_logs.errors import ArtifactError, ConfigError

if TYPE_CHECKING:
    from collections.abc import Sequence

__all__ = ["INFERENCE_VERSION", "InferenceState", "Judgement", "judge_errors", "fitted_state"]

#: Version of the stored inference layout; a file with another version is refused (refit it).
INFERENCE_VERSION = 1


@dataclass
class Judgement:
    """What M detectors say about S snippets.

    Attributes:
        verdicts: ``(S, M)`` bool, each detector's OOD verdict.
        scores: ``(S, M)`` float64, each detector's score (``error / threshold``, higher = more OOD).
        flagged: ``(S,)`` bool, OOD by any detector.
        score: ``(S,)`` float64, the highest detector score (>= 1 where a final threshold is passed).
    """

    verdicts: np.ndarray
    scores: np.ndarray
    flagged: np.ndarray
    score: np.ndarray


def judge_errors(errors: Any, detectors: Sequence[Any]) -> Judgement:
    """Judge ``(S, M)`` errors with one fitted detector per mask, detector ``m`` judging column ``m``."""
    e = np.asarray(errors, dtype=np.float64)
    if not detectors:
        raise ConfigError("no detectors to judge with")
    if e.ndim != 2 or e.shape[1] != len(detectors):
        raise ConfigError(f"errors have shape {e.shape}; {len(detectors)} detector(s) need (snippets, {len(detectors)})")
    verdicts = np.stack([d.predict(e[:, m]) for m, d in enumerate(detectors)], axis=1)
    scores = np.stack([d.decision_function(e[:, m]) for m, d in enumerate(detectors)], axis=1)
    return Judgement(verdicts=verdicts, scores=scores, flagged=combine(verdicts), score=combined_score(scores))


@dataclass(eq=False)
class InferenceState:
    """The inference masks of a fitted model and their detectors for every threshold method.

    Attributes:
        context_len: C of the model the masks belong to.
        snippet_len: Δ of that model.
        masks: ``(M, Δ)`` bool, True = masked; the first C steps are never masked.
        detectors: threshold method -> M fitted detectors, detector ``m`` judging mask ``m``.
        default_method: the method scan uses when not told otherwise.
        eps, eps_adj: per mask, mean validation error and its ``N**β``-adjusted value.
        fit_config: the :class:`~oodd_logs.detect.fitting.FitConfig` fields the fit ran with,
            its ``precision`` among them (:attr:`precision`).
        val_flag_share: method -> ``{"per_detector": [M floats], "combined": float}``.
        num_val_snippets: validation snippets S.
        val_errors: ``(S, M)`` float32 validation errors of the masks (for refits and plots).
        calibration: ``{"target", "rate", "sweep"}`` when the rate was calibrated, else None.
        rules: alarm rules by name, plain types only; stored as given and passed through.
        feature_scale: per state variable, its mean error (masked positions, averaged over the
            masks) on nominal snippets; a variable's error divided by it is its level against
            normal, which makes attribution shares comparable across variables. None in models
            fitted before it was stored: every variable then has scale 1.
        whitening: per mask the mean and precision of nominal residual vectors
            (:func:`~oodd_logs.model.dynamics.fit_whitening`) when the errors are whitened
            (None for a mask whose error stays the plain mean square)
            (``fit --whiten``), else None.
        version: :data:`INFERENCE_VERSION`.
        source: the model file, which error messages start with (not stored).
    """

    context_len: int
    snippet_len: int
    masks: np.ndarray
    detectors: dict[str, list[Any]]
    default_method: str = "intervals"
    eps: list[float] | None = None
    eps_adj: list[float] | None = None
    fit_config: dict[str, Any] | None = None
    val_flag_share: dict[str, dict[str, Any]] | None = None
    num_val_snippets: int | None = None
    val_errors: np.ndarray | None = None
    calibration: dict[str, Any] | None = None
    rules: dict[str, dict[str, Any]] | None = None
    feature_scale: list[float] | None = None
    whitening: list[tuple[np.ndarray, np.ndarray] | None] | None = None
    version: int = INFERENCE_VERSION
    source: str | None = field(default=None, compare=False)

    # ----------------------------------------------------------------- views
    @property
    def num_masks(self) -> int:
        return int(len(self.masks))

    @property
    def mask_strings(self) -> list[str]:
        """Each mask as text: context ``c``, visible ``.``, masked ``#``."""
        return [mask_to_string(m, self.context_len) for m in self.masks]

    @property
    def visible_counts(self) -> list[int]:
        """Visible (unmasked) reconstruction steps N of each mask."""
        return [int(n) for n in (~self.masks[:, self.context_len:]).sum(axis=1)]

    @property
    def methods(self) -> list[str]:
        return list(self.detectors)

    def resolve_method(self, method: str | None = None) -> str:
        """``method``, or the default one when None; ConfigError if the model has no such detectors."""
        method = method or self.default_method
        if method not in self.detectors:
            raise ConfigError(
                f"{self.source or 'the model'}: threshold method {method!r} is not in the model; "
                f"it has {', '.join(self.detectors)} (refit to add others)"
            )
        return method

    def detectors_for(self, method: str | None = None) -> list[Any]:
        """The M fitted detectors of a threshold method (None = the default one)."""
        return self.detectors[self.resolve_method(method)]

    @property
    def precision(self) -> str:
        """The number format the errors were fitted at (``fp32`` or ``bf16``); models fitted
        before it was recorded are fp32."""
        return str((self.fit_config or {}).get("precision", "fp32"))

    @property
    def default_rule(self) -> str:
        """The alarm rule scan uses when not told otherwise: the fit's choice where the model has
        a fitted CUSUM rule, else the thesis's any-detector rule."""
        chosen = (self.fit_config or {}).get("alarm_rule", "cusum")
        return chosen if chosen != "cusum" or (self.rules or {}).get("cusum") else "any-detector"

    def cusum_rule(self, method: str | None = None) -> Any:
        """The fitted :class:`~oodd_logs.detect.alarms.CusumRule` of a threshold method, or None."""
        from oodd_logs.detect.alarms import CusumRule

        stored = ((self.rules or {}).get("cusum") or {}).get("by_method", {}).get(self.resolve_method(method))
        if stored is None:
            return None
        try:
            return CusumRule.from_dict(stored)
        except (KeyError, TypeError, ValueError) as exc:
            raise ArtifactError(f"{self.source or 'the model'}: damaged CUSUM alarm rule ({exc}); refit it") from None

    def judge(self, errors: Any, method: str | None = None) -> Judgement:
        """Judge ``(S, M)`` errors of this state's masks with one method's detectors."""
        return judge_errors(errors, self.detectors_for(method))

    # ----------------------------------------------------------------- plain types
    def to_dict(self) -> dict[str, Any]:
        """The stored layout: plain types and one float32 tensor, readable with ``weights_only=True``."""
        import torch

        d: dict[str, Any] = {
            "version": self.version,
            "context_len": int(self.context_len),
            "snippet_len": int(self.snippet_len),
            "masks": [[bool(b) for b in row] for row in self.masks],
            "mask_strings": self.mask_strings,
            "visible_counts": self.visible_counts,
        }
        for key in ("eps", "eps_adj"):
            value = getattr(self, key)
            if value is not None:
                d[key] = [float(x) for x in value]
        d["detectors"] = {method: [det.to_dict() for det in dets] for method, dets in self.detectors.items()}
        d["default_method"] = self.default_method
        if self.fit_config is not None:
            d["fit_config"] = dict(self.fit_config)
        if self.val_flag_share is not None:
            d["val_flag_share"] = {
                m: {"per_detector": [float(x) for x in s["per_detector"]], "combined": float(s["combined"])}
                for m, s in self.val_flag_share.items()
            }
        if self.num_val_snippets is not None:
            d["num_val_snippets"] = int(self.num_val_snippets)
        if self.val_errors is not None:
            d["val_errors"] = torch.from_numpy(np.ascontiguousarray(self.val_errors, dtype=np.float32))
        d["calibration"] = self.calibration
        if self.rules is not None:
            d["rules"] = self.rules
        if self.feature_scale is not None:
            d["feature_scale"] = [float(x) for x in self.feature_scale]
        if self.whitening is not None:
            d["whitening"] = [None if w is None else
                              {"mean": torch.from_numpy(np.ascontiguousarray(w[0], dtype=np.float32)),
                               "precision": torch.from_numpy(np.ascontiguousarray(w[1], dtype=np.float32))}
                              for w in self.whitening]
        return d

    def scale_for(self, num_variables: int) -> np.ndarray:
        """``(V,)`` float64 :attr:`feature_scale`, or ones when the model has none."""
        if self.feature_scale is None:
            return np.ones(num_variables, dtype=np.float64)
        scale = np.asarray(self.feature_scale, dtype=np.float64)
        if scale.shape != (num_variables,):
            raise ArtifactError(f"{self.source or 'the model'}: feature_scale has {scale.size} value(s) for "
                                f"{num_variables} state variable(s); refit it")
        return scale

    @classmethod
    def from_dict(
        cls, d: Any, *, context_len: int, snippet_len: int, source: str | None = None
    ) -> InferenceState:
        """Check a stored inference dict against the model (C, Δ) and build the state.

        Raises:
            ArtifactError: ``SOURCE: <first bad field>; refit or retrain it``, one line.
        """
        where = source or "the model"
        try:
            _check(d, context_len, snippet_len)
            masks = _masks(d["masks"])
            detectors = {m: [detector_from_dict(x) for x in dets] for m, dets in d["detectors"].items()}
            errors = d.get("val_errors")
            return cls(
                context_len=int(d["context_len"]),
                snippet_len=int(d["snippet_len"]),
                masks=masks,
                detectors=detectors,
                default_method=d["default_method"],
                eps=None if "eps" not in d else [float(x) for x in d["eps"]],
                eps_adj=None if "eps_adj" not in d else [float(x) for x in d["eps_adj"]],
                fit_config=None if d.get("fit_config") is None else dict(d["fit_config"]),
                val_flag_share=d.get("val_flag_share"),
                num_val_snippets=d.get("num_val_snippets"),
                val_errors=None if errors is None else errors.detach().cpu().float().numpy(),
                calibration=d.get("calibration"),
                rules=d.get("rules"),
                feature_scale=None if d.get("feature_scale") is None else [float(x) for x in d["feature_scale"]],
                whitening=_whitening(d.get("whitening"), masks, context_len),
                version=d["version"],
                source=source,
            )
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise ArtifactError(f"{where}: {_first_line(exc)}; refit or retrain it") from None

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, InferenceState):
            return NotImplemented
        a, b = self.to_dict(), other.to_dict()
        ta, tb = a.pop("val_errors", None), b.pop("val_errors", None)
        same_errors = (ta is None and tb is None) or (ta is not None and tb is not None and bool((ta == tb).all())
                                                      and ta.shape == tb.shape)
        wa, wb = a.pop("whitening", None), b.pop("whitening", None)
        same_white = (wa is None) == (wb is None) and (wa is None or (len(wa) == len(wb) and all(
            (x is None) == (y is None) and (x is None or all(x[k].shape == y[k].shape and bool((x[k] == y[k]).all())
                                                             for k in x))
            for x, y in zip(wa, wb, strict=True))))
        return a == b and same_errors and same_white

    __hash__ = None  # type: ignore[assignment]


def fitted_state(artifact: Any) -> InferenceState:
    """The artifact's inference state; ConfigError naming the model file if it was never fitted."""
    where = getattr(artifact, "path", None) or "the model"
    state = getattr(artifact, "inference", None)
    if state is None:
        raise ConfigError(
            f"{where}: the model has no inference masks or detectors yet; run `oodd-logs fit MODEL VAL.mcap` first"
        )
    if not isinstance(state, InferenceState):
        raise ConfigError(f"{where}: artifact.inference is a {type(state).__name__}, not an InferenceState")
    if getattr(artifact, "path", None):
        state.source = artifact.path
    return state


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    if isinstance(exc, KeyError) or not text:
        return f"damaged inference section ({type(exc).__name__}: {text[:200]})"
    return text.splitlines()[0][:300]


def _whitening(value: Any, masks: np.ndarray, context_len: int) -> list[tuple[np.ndarray, np.ndarray] | None] | None:
    """The stored whitening checked against the masks: per mask a finite mean of ``H·c`` values
    and an ``(H·c, H·c)`` precision, ``H`` its hidden steps and ``c`` the same for every mask, or
    None for a mask judged by its plain mean square."""
    import torch

    if value is None:
        return None
    if not isinstance(value, list) or len(value) != len(masks):
        raise ValueError(f"inference whitening must hold one entry per mask ({len(masks)})")
    out, width = [], None
    for j, entry in enumerate(value):
        if entry is None:
            out.append(None)
            continue
        if not isinstance(entry, dict) or not all(isinstance(entry.get(k), torch.Tensor) for k in ("mean", "precision")):
            raise ValueError(f"inference whitening entry {j} is not a mean and a precision tensor")
        mu = entry["mean"].detach().cpu().float().numpy()
        prec = entry["precision"].detach().cpu().float().numpy()
        hidden = int(masks[j].sum())
        d = mu.shape[0] if mu.ndim == 1 else -1
        if d <= 0 or d % hidden or prec.shape != (d, d) or not (np.isfinite(mu).all() and np.isfinite(prec).all()):
            raise ValueError(f"inference whitening entry {j} does not fit mask {j} ({hidden} hidden steps)")
        if width is not None and d // hidden != width:
            raise ValueError(f"inference whitening entry {j} has {d // hidden} variables per step, entry 0 {width}")
        width = d // hidden
        out.append((mu, prec))
    return out


def _masks(value: Any) -> np.ndarray:
    import torch

    if isinstance(value, torch.Tensor):
        return value.cpu().numpy().astype(bool)
    return np.array(value, dtype=bool)


def _finite_list(value: Any, n: int, what: str, low: float = -math.inf, high: float = math.inf) -> None:
    if (not isinstance(value, (list, tuple)) or len(value) != n
            or not all(type(x) in (int, float) and math.isfinite(x) and low <= x <= high for x in value)):
        raise ValueError(f"{what} must be {n} finite number(s) in [{low}, {high}]")


def _check(inference: Any, context_len: int, snippet_len: int) -> None:
    """Raise ValueError naming the first field of a stored inference dict that is missing, of the
    wrong type or inconsistent with the model (``context_len`` C, ``snippet_len`` Δ)."""
    from oodd_logs.checks import check_fields
    from oodd_logs.detect.config import FitConfig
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
        from dataclasses import fields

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
    rules = inference.get("rules")
    if rules is not None and (not isinstance(rules, dict)
                              or not all(isinstance(k, str) and isinstance(v, dict) for k, v in rules.items())):
        raise ValueError("inference rules must map rule names to dicts")
    scale = inference.get("feature_scale")
    if scale is not None:
        if not isinstance(scale, (list, tuple)) or not scale:
            raise ValueError("inference feature_scale must be a non-empty list of numbers")
        _finite_list(scale, len(scale), "inference feature_scale", low=0.0)
    cusum = (rules or {}).get("cusum")
    if cusum is not None:
        from oodd_logs.detect.alarms import CusumRule

        by = cusum.get("by_method")
        if not isinstance(by, dict) or not set(by) <= set(saved):
            raise ValueError("inference rules cusum by_method must map threshold methods to rules")
        for method, rule in by.items():
            try:
                CusumRule.from_dict(rule)
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"inference CUSUM rule of {method}: {exc}") from None
