"""The evaluate stage: scan labelled logs once, judge them with every threshold method, score them.

The model's per-snippet errors do not depend on the threshold method (every method judges the
same masked-position errors of the same inference masks), so :func:`evaluate_files` runs the
model ONCE per file and re-judges those errors with each method's detectors
(:func:`rejudge`). Each method's judged scans then go through
:func:`oodd_logs.evaluation.metrics.evaluate_scans`, the one module that defines every metric
(``docs/metrics.md``). The result is the same as scanning each file once per method.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from oodd_logs.detect.detectors import METHODS
from oodd_logs.errors import ConfigError
from oodd_logs.evaluation.events import EventReport
from oodd_logs.evaluation.metrics import EvalReport, evaluate_scans
from oodd_logs.scan.results import EpisodeScan, FileScan

if TYPE_CHECKING:
    from oodd_logs.model.artifact import Artifact

__all__ = ["rejudge", "scan_for_evaluation", "evaluate_files", "evaluate_events", "files_without_truth",
           "report_rows", "event_rows"]


def _check_methods(methods: Sequence[str]) -> list[str]:
    out = list(dict.fromkeys(methods))  # keep order, drop repeats
    if not out:
        raise ConfigError("no threshold method to evaluate")
    bad = [m for m in out if m not in METHODS]
    if bad:
        raise ConfigError(f"unknown threshold method(s) {', '.join(bad)}; choose from {', '.join(METHODS)}")
    return out


def rejudge(
    scan: FileScan, method: str, detectors: Sequence[Any], *, rule: str | None = None, cusum: Any = None,
    stride: int = 1,
) -> FileScan:
    """The same scan judged by other detectors (fitted on the same masks), its alarms made by
    ``rule`` (default: the scan's own).

    Args:
        scan: a scan made with ``keep_arrays=True`` (per-snippet errors present).
        method: name of the detectors' threshold method, stored in the result.
        detectors: one fitted detector per mask of ``scan``, detector ``m`` judging column ``m``
            of every episode's ``errors``.
        rule: ``cusum`` or ``any-detector``; ``cusum`` needs that method's fitted ``cusum`` rule.
        stride: steps between the scan's snippet starts.

    Returns:
        A new :class:`FileScan` sharing the errors and observations (not copied) with new
        verdicts ``(S, M)``, scores ``(S, M)``, combined verdict / score ``(S,)``, spans,
        intervals and thresholds. ``scan`` is not modified.
    """
    from oodd_logs.detect.alarms import alarm_spans
    from oodd_logs.detect.inference import judge_errors
    from oodd_logs.scan.results import span_attribution

    if len(detectors) != len(scan.detector_names):
        raise ConfigError(
            f"{scan.path}: {len(detectors)} {method} detectors for {len(scan.detector_names)} masks; "
            "they must come from the same fit"
        )
    rule = rule or scan.alarm_rule
    episodes: list[EpisodeScan] = []
    for es in scan.episodes:
        # a scan without kept arrays has empty observations (every scanned episode has >= Δ of them)
        if len(es.observations) == 0 or es.errors.shape[0] != es.num_snippets:
            raise ConfigError(f"{scan.path}: episode {es.episode_id} was scanned without its arrays (keep_arrays=True)")
        judged = judge_errors(es.errors, detectors)  # errors (S, M)
        spans = alarm_spans(
            rule, cusum, es.episode_id, es.snippet_start, judged.flagged, judged.score, scan.snippet_len,
            es.first_step, es.log_times_ns, stride=stride, verdicts=judged.verdicts,
            detector_names=scan.detector_names, features=es.region,
        )
        if es.feature_errors is not None:  # the attribution follows the new spans
            spans = [replace(sp, attribution=span_attribution(scan.feature_names, es.feature_errors, es.snippet_start,
                                                              judged.flagged, sp, scan.snippet_len)) for sp in spans]
        episodes.append(
            replace(
                es,
                verdicts=judged.verdicts,
                scores=judged.scores,
                flagged=judged.flagged,
                score=judged.score,
                spans=spans,
            )
        )
    return replace(
        scan,
        threshold_method=method,
        alarm_rule=rule,
        intervals=[[(float(a), float(b)) for a, b in d.intervals_] for d in detectors],
        thresholds=[float(d.threshold_) for d in detectors],
        episodes=episodes,
        unscanned=list(scan.unscanned),
        warnings=list(scan.warnings),
        has_ground_truth=scan.has_ground_truth,
    )


def _load(artifact: Artifact | str | os.PathLike[str]) -> Artifact:
    from oodd_logs.model.artifact import Artifact

    if isinstance(artifact, str | os.PathLike):
        return Artifact.load(artifact)
    return artifact


def scan_for_evaluation(
    test_files: Sequence[str | os.PathLike[str]],
    artifact: Artifact | str | os.PathLike[str],
    *,
    methods: Sequence[str] = METHODS,
    stride: int = 1,
    batch_size: int = 512,
    device: str = "auto",
    warn: Callable[[str], None] | None = None,
    on_file: Callable[[str], None] | None = None,
    log_spec: Any = None,
    on_snippets: Callable[[str, int, int, int], None] | None = None,
) -> dict[str, list[FileScan]]:
    """Scan each labelled log once and judge it with every threshold method.

    Args:
        test_files: logs with ground truth (recorded with perturbation labels).
        artifact: a fitted artifact, or its path.
        methods: threshold methods to judge with (each must be in the artifact).
        stride: steps between snippet starts.
        batch_size: snippets per forward pass.
        device: ``auto``, ``cpu`` or ``cuda``.
        warn: receives reader / compatibility warnings and notes on unscanned short runs,
            each naming its file.
        on_file: called with each file's path after it is scanned.
        log_spec: log-spec fields overriding the spec stored in the artifact (logs another tool recorded).
        on_snippets: called with ``(path, episode_id, done, total)`` as an episode's snippets are scored.

    Returns:
        method -> one :class:`FileScan` per file (in ``test_files`` order), with arrays.
    """
    from oodd_logs.detect.inference import fitted_state
    from oodd_logs.scan.core import ScanConfig, scan_file

    methods = _check_methods(methods)
    if not test_files:
        raise ConfigError("no test logs to evaluate")
    art = _load(artifact)
    state = fitted_state(art)
    judges = {m: state.detectors_for(m) for m in methods}  # one fit: every method judges the same masks
    out: dict[str, list[FileScan]] = {m: [] for m in methods}
    # The model runs once, under the first method; the others only re-judge its errors.
    config = ScanConfig(stride=stride, threshold=methods[0], batch_size=batch_size, device=device, keep_arrays=True,
                        log_spec=log_spec)
    sha = art.sha256() if art.path else ""
    for path in test_files:
        name = os.fspath(path)
        progress = None if on_snippets is None else (
            lambda eid, done, total, _p=name: on_snippets(_p, eid, done, total))
        outcome = scan_file(path, art, config, artifact_sha256=sha, on_snippets=progress)
        scan = outcome.scan
        if warn is not None:
            for w in scan.warnings:
                warn(w if w.startswith(scan.path) else f"{scan.path}: {w}")
            if scan.unscanned:
                warn(f"{scan.path}: {len(scan.unscanned)} episode run(s) shorter than a snippet "
                     f"({scan.snippet_len} observations) were not scanned")
        out[methods[0]].append(scan)
        for m in methods[1:]:
            out[m].append(rejudge(scan, m, judges[m], cusum=state.cusum_rule(m) if scan.alarm_rule == "cusum" else None,
                                  stride=stride))
        if on_file is not None:
            on_file(os.fspath(path))
    return out


def evaluate_files(
    test_files: Sequence[str | os.PathLike[str]],
    artifact: Artifact | str | os.PathLike[str],
    *,
    methods: Sequence[str] = METHODS,
    stride: int = 1,
    batch_size: int = 512,
    device: str = "auto",
    warn: Callable[[str], None] | None = None,
    on_file: Callable[[str], None] | None = None,
    log_spec: Any = None,
) -> dict[str, EvalReport]:
    """Score a fitted artifact on labelled logs, for each threshold method.

    All files are pooled into one report per method (see :func:`oodd_logs.evaluation.metrics.evaluate_scans`).
    The model runs once per file; see :func:`scan_for_evaluation` for the arguments.

    Returns:
        method -> :class:`~oodd_logs.evaluation.metrics.EvalReport`, in ``methods`` order.

    Raises:
        LogFormatError: a file cannot be read, or an episode carries no ground truth.
        ArtifactError / ConfigError: the model is not fitted, a method is missing from it, or a
            log's spaces do not match the model's.
    """
    scans = scan_for_evaluation(
        test_files, artifact, methods=methods, stride=stride, batch_size=batch_size, device=device,
        warn=warn, on_file=on_file, log_spec=log_spec,
    )
    for files in scans.values():
        if not any(fs.episodes for fs in files):
            raise ConfigError(
                f"{', '.join(fs.path for fs in files)}: no episode is long enough for a snippet "
                f"({files[0].snippet_len} observations); nothing to evaluate"
            )
    return {m: evaluate_scans(files) for m, files in scans.items()}


def files_without_truth(scans: Sequence[FileScan]) -> list[str]:
    """The files whose episodes carry no ground truth: every alarm there would count as false."""
    return [fs.path for fs in scans if not fs.has_ground_truth]


def evaluate_events(
    scans: dict[str, list[FileScan]],
    artifact: Artifact | str | os.PathLike[str],
    *,
    stride: int = 1,
) -> dict[str, dict[str, EventReport]]:
    """Event metrics (false alarms per hour, detected share, delay) of every threshold method under
    every alarm rule the model has, from the scans :func:`scan_for_evaluation` made.

    Returns:
        method -> rule -> :class:`~oodd_logs.evaluation.events.EventReport` (``cusum`` first when
        the model has a fitted CUSUM rule, then ``any-detector``).
    """
    from oodd_logs.detect.alarms import alarm_spans
    from oodd_logs.detect.inference import fitted_state
    from oodd_logs.evaluation.events import event_report

    state = fitted_state(_load(artifact))
    out: dict[str, dict[str, EventReport]] = {}
    for method, files in scans.items():
        cusum = state.cusum_rule(method)
        rules = (["cusum"] if cusum is not None else []) + ["any-detector"]
        out[method] = {}
        for rule in rules:
            episodes = [es for fs in files for es in fs.episodes]
            names = files[0].detector_names if files else []
            length = files[0].snippet_len if files else 0

            def spans_of(es: EpisodeScan, rule: str = rule, cusum: Any = cusum, names: list = names,
                         length: int = length, scanned: bool = bool(files) and files[0].alarm_rule == rule) -> list:
                if scanned:  # the scan made these alarms already
                    return es.spans
                return alarm_spans(rule, cusum, es.episode_id, es.snippet_start, es.flagged, es.score, length,
                                   es.first_step, es.log_times_ns, stride=stride, verdicts=es.verdicts,
                                   detector_names=names, features=es.region)

            out[method][rule] = event_report(episodes, length, rule, spans_of)
    return out


#: (label, getter, format) of the event metrics, in table order.
_EVENT_ROWS: list[tuple[str, Callable[[EventReport], Any], str]] = [
    ("false alarms / hour", lambda r: r.false_alarms_per_hour, "f2"),
    ("false alarms", lambda r: (r.false_alarms, r.nominal_hours), "fa"),
    ("nominal episodes alarmed", lambda r: (r.nominal_episodes_alarmed, r.num_nominal_episodes), "frac"),
    ("perturbed detected", lambda r: (r.num_detected, r.num_perturbed_episodes), "frac"),
    ("pre-onset alarms", lambda r: r.pre_onset_alarm_share, "f3"),
    ("delay median, steps", lambda r: r.delay_steps_median, "f1"),
    ("delay p90, steps", lambda r: r.delay_steps_p90, "f1"),
    ("delay median, s", lambda r: r.delay_s_median, "f2"),
    ("delay p90, s", lambda r: r.delay_s_p90, "f2"),
]


def event_rows(events: dict[str, dict[str, EventReport]]) -> tuple[list[str], list[tuple[str, list[str]]]]:
    """The event metrics as printable rows: ``(column names "method/rule", [(label, values)])``."""
    cols = [(m, r) for m, by in events.items() for r in by]
    rows = []
    for label, get, kind in _EVENT_ROWS:
        vals = []
        for m, r in cols:
            v = get(events[m][r])
            vals.append(f"{v[0]} in {v[1]:.3g} h" if kind == "fa" else _fmt(v, kind))
        rows.append((label, vals))
    return [f"{m}/{r}" for m, r in cols], rows


#: (label, getter, format) of the headline metrics, in table order; shared by the CLI and the
#: benchmark tables so both print the same numbers the same way.
_ROWS: list[tuple[str, Callable[[EvalReport], Any], str]] = [
    ("OOD precision", lambda r: r.ood.precision, "f3"),
    ("OOD recall", lambda r: r.ood.recall, "f3"),
    ("OOD F1", lambda r: r.ood.f1, "f3"),
    ("ID precision", lambda r: r.id.precision, "f3"),
    ("ID recall", lambda r: r.id.recall, "f3"),
    ("mixed flagged", lambda r: r.mixed_flagged_share, "f3"),
    ("snippet AUROC", lambda r: r.snippet_auroc, "f3"),
    ("per-step AUROC", lambda r: r.step_auroc, "f3"),
    ("detected", lambda r: (r.num_detected, r.num_perturbed_episodes), "frac"),
    ("delay median, steps", lambda r: r.delay_median, "f1"),
    ("delay p90, steps", lambda r: r.delay_p90, "f1"),
    ("pre-onset alarms", lambda r: r.pre_onset_alarm_share, "f3"),
    ("false alarms, episodes", lambda r: r.episode_false_alarm_rate, "f3"),
    ("false alarms, snippets", lambda r: r.snippet_false_alarm_rate, "f4"),
    ("snippets id/ood/mixed", lambda r: (r.num_id, r.num_ood, r.num_mixed), "counts"),
]


def _fmt(value: Any, kind: str) -> str:
    if kind == "frac":
        a, b = value
        return f"{a}/{b}" if b else "n/a"
    if kind == "counts":
        return "/".join(str(v) for v in value)
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return "n/a"
    return f"{value:.{kind[1:]}f}"


def report_rows(reports: dict[str, EvalReport]) -> list[tuple[str, list[str]]]:
    """The headline metrics as printable rows: ``[(label, [value per method]), ...]``."""
    return [(label, [_fmt(get(r), kind) for r in reports.values()]) for label, get, kind in _ROWS]
