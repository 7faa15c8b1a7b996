"""The fit stage's settings: one dataclass, stored with the fitted model."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

from oodd_logs.detect.detectors import METHODS
from oodd_logs.errors import ConfigError

__all__ = ["FitConfig"]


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
    #: most visible steps N (inclusive). The thesis's 5 leaves long hidden stretches; the CPU
    #: classic-control preset hides only the few steps its training masks hid.
    max_unmasked: int = 5
    #: random candidate masks drawn per N; the error call runs S x (#N x this) snippets.
    num_per_unmasked: int = 10
    #: when set, candidates are drawn for exactly these N (not the min-max range) and each N keeps
    #: its share of the M masks: detectors at several horizons (the CPU classic-control preset
    #: takes the counts its training masks left: short hidden stretches and a long one).
    visible_counts: tuple[int, ...] | None = None
    #: when set, these masks (text as ``info`` shows them: context ``c``, visible ``.``, masked
    #: ``#``) are the inference masks, one detector each, instead of the ones chosen from random
    #: candidates: e.g. prediction masks that hide only the last steps of the window.
    masks: tuple[str, ...] | None = None
    #: judge each mask's residuals by their Mahalanobis norm under the covariance of the
    #: validation windows' residuals instead of by their mean square: the offset a noisy last
    #: visible step gives a whole hidden stretch, which nominal windows share, then counts little.
    #: Meant for masks that hide a long stretch (``masks``, e.g. every step after the context);
    #: continuous states only.
    whiten: bool = False
    #: add one more detector whose mask hides every step after the context (a forecast from the
    #: context alone), judged by its whitened residuals while the chosen masks keep their plain
    #: errors: a long open-loop stretch sees a slow drift that a few hidden steps cannot, and
    #: whitening keeps the offset a noisy start gives it from counting. Continuous states only.
    forecast_detector: bool = False
    #: β in ε_adj = N**β · ε; > 0 makes masks with more visible steps earn their lower error.
    pwr: float = 0.27
    #: share of validation errors taken as lying in low-density regions, per detector.
    detection_err_rate: float = 0.05
    #: when set, ``detection_err_rate`` is not taken as given but calibrated: the largest rate of
    #: :data:`oodd_logs.detect.fitting.CALIBRATION_RATES` whose M interval detectors TOGETHER flag at most this share of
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
    #: alarm rule scan uses when not told otherwise: "cusum" (a sequential rule fitted to
    #: ``alarms_per_hour``) or "any-detector" (the thesis: every flagged window is an alarm).
    alarm_rule: str = "cusum"
    #: false-alarm budget of the CUSUM rule, per hour of nominal operation at the log's step rate.
    alarms_per_hour: float = 1.0
    #: combined score (error / threshold) of the change the CUSUM rule is tuned to catch fastest.
    alarm_design_score: float = 4.0
    #: confidence that the CUSUM rule's false alarms stay within the budget: its threshold is
    #: this quantile of the thresholds fitted on bootstrap resamples of the calibration episodes
    #: (0: the tail model's point estimate).
    alarm_confidence: float = 0.9
    #: let the CUSUM rule judge each snippet against nominal snippets of the same state region
    #: (:class:`~oodd_logs.detect.baseline.RegionBaseline`), kept only where that explains the
    #: held-out nominal scores: where a model errs more in thinly covered regions, their nominal
    #: runs no longer set the threshold for everything else.
    region_baseline: bool = True
    #: share of the validation episodes (the last ones, in file order) held out to fit the alarm
    #: budget when no calibration episodes are given: the budget must be met on episodes that did
    #: not choose the masks. 0 calibrates on the fitting episodes themselves (optimistic).
    calibration_share: float = 0.25
    #: seeds the candidate masks (the only randomness of fit).
    seed: int = 0
    #: steps between validation snippet starts; None = the training config's ``val_stride``.
    stride: int | None = None
    #: (snippet, mask) pairs per forward pass of the candidate error call; bounds memory.
    batch_size: int = 2048
    #: "auto" (cuda when available), "cpu" or "cuda".
    device: str = "auto"
    #: number format of the model's errors: "fp32", or "bf16" (needs bf16 units: AMX or
    #: AVX-512-bf16 on CPU, or CUDA). The intervals are fitted on these errors, so scans run at
    #: the same precision by default.
    precision: str = "fp32"
    #: torch intra-op threads for the fit (restored afterwards); None = leave torch's setting.
    num_threads: int | None = None

    def validate(self) -> FitConfig:
        """Raise :class:`ConfigError` naming the first invalid field; returns self."""
        checks = [
            (self.num_inf_masks >= 1, "num_inf_masks must be >= 1"),
            (0 <= self.min_unmasked <= self.max_unmasked, "need 0 <= min_unmasked <= max_unmasked"),
            (self.num_per_unmasked >= 1, "num_per_unmasked must be >= 1"),
            (self.visible_counts is None or (len(self.visible_counts) > 0 and all(
                isinstance(n, int) and n >= 0 for n in self.visible_counts)), "visible_counts must be counts >= 0"),
            (self.masks is None or len(self.masks) > 0, "masks must name at least one mask"),
            (self.pwr >= 0, "pwr must be >= 0"),
            (0 < self.detection_err_rate < 1, "detection_err_rate must be in (0, 1)"),
            (self.false_alarm_rate is None or 0 < self.false_alarm_rate < 1, "false_alarm_rate must be in (0, 1)"),
            (self.min_error_dist >= 0, "min_error_dist must be >= 0"),
            (self.min_error_dist_mode in ("relative", "absolute"), "min_error_dist_mode must be relative or absolute"),
            (math.isfinite(self.mean_std_k), "mean_std_k must be finite"),
            (self.max_c > 0, "max_c must be > 0"),
            (self.threshold in METHODS, f"threshold must be one of {', '.join(METHODS)}"),
            (self.alarm_rule in ("cusum", "any-detector"), "alarm_rule must be cusum or any-detector"),
            (math.isfinite(self.alarms_per_hour) and self.alarms_per_hour > 0, "alarms_per_hour must be > 0"),
            (math.isfinite(self.alarm_design_score) and self.alarm_design_score > 1, "alarm_design_score must be > 1"),
            (0 <= self.alarm_confidence < 1, "alarm_confidence must be in [0, 1)"),
            (0 <= self.calibration_share < 1, "calibration_share must be in [0, 1)"),
            (self.stride is None or self.stride >= 1, "stride must be >= 1"),
            (self.batch_size >= 1, "batch_size must be >= 1"),
            (self.device in ("auto", "cpu", "cuda"), "device must be auto, cpu or cuda"),
            (self.precision in ("fp32", "bf16"), "precision must be fp32 or bf16"),
            (self.num_threads is None or self.num_threads >= 1, "num_threads must be >= 1"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ConfigError(f"invalid fit config: {msg}")
        return self

    @classmethod
    def from_preset(cls, preset: str, observation_space: Any = None, train: Any = None, **overrides: Any) -> FitConfig:
        """The preset's fit defaults (:class:`oodd_logs.train.presets.FitDefaults`, a visible range
        left open following ``train``, the model's training config) with ``overrides`` (None values
        ignored) on top."""
        from oodd_logs.train.presets import fit_defaults_for

        names = {f.name for f in fields(cls)}
        bad = set(overrides) - names
        if bad:
            raise ConfigError(f"unknown fit option(s): {', '.join(sorted(bad))}")
        base = {k: v for k, v in asdict(fit_defaults_for(preset, observation_space, train)).items() if k in names}
        given = {k: v for k, v in overrides.items() if v is not None}
        if ("min_unmasked" in given or "max_unmasked" in given) and "visible_counts" not in given:
            base["visible_counts"] = None  # a range asked for replaces the preset's counts
        base.update(given)
        if base.get("visible_counts") is not None:
            base["visible_counts"] = tuple(int(n) for n in base["visible_counts"])
        return cls(**base)
