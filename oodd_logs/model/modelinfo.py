"""What a model artifact holds, for ``oodd-logs info MODEL.pt``: training, log spec, masks, detectors, alarms.

:func:`describe_model` loads the artifact (with torch, on the CPU) and returns a JSON-ready dict:
the file's hash, the preset and training config, the training summary with its first, best and
last epochs, the logs it was trained on (environment, spaces, step, recorder settings), the log
spec, and after ``fit`` the inference masks with each threshold method's OOD intervals, the
validation flag shares, the calibration and the alarm rule with its false-alarm budget.
"""

from __future__ import annotations

import math
import os
from typing import Any

__all__ = ["describe_model"]


def _finite(x: Any) -> Any:
    """A float for JSON: infinities become the strings ``"inf"`` / ``"-inf"`` (JSON has none)."""
    x = float(x)
    if math.isfinite(x):
        return x
    return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")


def _epoch(h: dict[str, Any] | None) -> dict[str, Any] | None:
    if not h:
        return None
    keys = ("epoch", "train_loss", "val_loss", "val_masked_error", "snippets_per_s")
    return {k: h.get(k) for k in keys}


def _training(artifact: Any) -> dict[str, Any]:
    s = dict(artifact.summary)
    hist = list(artifact.history)
    best_no = s.get("best_epoch")
    best = next((h for h in hist if h.get("epoch") == best_no), None)
    return {
        "summary": s,
        "epochs": {"first": _epoch(hist[0] if hist else None), "best": _epoch(best), "last": _epoch(hist[-1] if hist else None)},
        "history_epochs": len(hist),
    }


def _data(artifact: Any) -> dict[str, Any]:
    h = artifact.header
    md = dict(h.metadata)
    skip = {"observation_space", "action_space", "log_spec", "observation_names", "action_names"}
    return {
        "env_id": h.env_id,
        "observation_space": h.observation_space.to_dict(),
        "action_space": h.action_space.to_dict() if h.action_space is not None else None,
        "dt_ns": int(h.dt_ns),
        "recorder": {k: v for k, v in md.items() if k not in skip},
    }


def _inference(inf: Any) -> dict[str, Any]:
    methods = list(inf.detectors)
    masks = []
    for m, text in enumerate(inf.mask_strings):
        row: dict[str, Any] = {"mask": text, "visible": inf.visible_counts[m]}
        if inf.eps is not None:
            row["eps"] = float(inf.eps[m])
        if inf.eps_adj is not None:
            row["eps_adj"] = float(inf.eps_adj[m])
        row["intervals"] = {
            meth: [[_finite(lo), _finite(hi)] for lo, hi in inf.detectors[meth][m].intervals_] for meth in methods
        }
        row["threshold"] = {meth: _finite(inf.detectors[meth][m].threshold_) for meth in methods}
        if inf.val_flag_share is not None:
            row["val_flag_share"] = {meth: float(inf.val_flag_share[meth]["per_detector"][m]) for meth in methods
                                     if meth in inf.val_flag_share}
        masks.append(row)
    cusum = (inf.rules or {}).get("cusum")
    alarms = None
    if cusum:
        alarms = {
            "rule": inf.default_rule,
            "calibration_source": cusum.get("source"),
            "calibration_episodes": cusum.get("episodes"),
            "calibration_hours": cusum.get("hours"),
            "cusum": {
                meth: {**{k: r.get(k) for k in ("k", "h", "alarms_per_hour", "expected_per_hour", "calibration_alarms",
                                                "calibration_excursions", "tail_h", "point_h", "confidence", "design_score",
                                                "predicted_delay", "stride", "h_by_stride")},
                       "baseline": _baseline_summary(r.get("baseline"))}
                for meth, r in cusum.get("by_method", {}).items()
            },
        }
    return {
        "default_method": inf.default_method,
        "default_rule": inf.default_rule,
        "methods": methods,
        "num_masks": inf.num_masks,
        "fit_config": dict(inf.fit_config) if inf.fit_config is not None else None,
        "num_val_snippets": inf.num_val_snippets,
        "val_flag_share": {m: float(s["combined"]) for m, s in (inf.val_flag_share or {}).items()},
        "masks": masks,
        "calibration": (None if inf.calibration is None else
                        {"target": inf.calibration.get("target"), "rate": inf.calibration.get("rate")}),
        "alarms": alarms,
    }


def describe_model(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Summarise one model artifact as a JSON-ready dict (see the module text).

    Raises:
        ArtifactError: the file is not a readable oodd-logs model (one line naming it).
    """
    from oodd_logs.model.artifact import Artifact

    p = os.fspath(path)
    a = Artifact.load(p)
    params = sum(int(t.numel()) for t in a.model.parameters())
    return {
        "kind": "model",
        "file": p,
        "sha256": a.sha256(),
        "size_bytes": os.path.getsize(p),
        "software_version": a.software_version,
        "preset": a.preset,
        "fitted": a.inference is not None,
        "model": {"context_len": int(a.context_len), "snippet_len": int(a.snippet_len), "parameters": params},
        "config": a.config.to_dict(),
        "training": _training(a),
        "data": _data(a),
        "log_spec": a.log_spec,
        "inference": _inference(a.inference) if a.inference is not None else None,
    }


def _baseline_summary(stored: Any) -> dict[str, Any] | None:
    """A stored region baseline as its figures (:meth:`~oodd_logs.detect.baseline.RegionBaseline.summary`)."""
    from oodd_logs.detect.baseline import RegionBaseline

    return RegionBaseline.from_dict(stored).summary() if stored else None
