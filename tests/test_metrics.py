"""Metrics on hand-made cases whose answers are worked out by hand in the comments."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from oodd_logs.errors import ConfigError, LogFormatError
from oodd_logs.evaluation.metrics import (
    ID,
    MIXED,
    OOD,
    auroc,
    evaluate_arrays,
    evaluate_scans,
    precision_recall_f1,
    snippet_labels,
    step_scores_from_snippets,
)
from oodd_logs.scan.results import EpisodeScan, FileScan

DELTA, CTX = 4, 1


def _pert(n_obs: int, onset: int | None) -> np.ndarray:
    p = np.zeros(n_obs, dtype=bool)
    if onset is not None:
        p[onset:] = True
    return p


def _starts(n_obs: int, first_step: int = 0) -> np.ndarray:
    return np.arange(first_step, first_step + n_obs - DELTA + 1, dtype=np.int64)


# --------------------------------------------------------------------------- labels
def test_snippet_labels_id_ood_mixed():
    # Observations 10.. perturbed. Snippet s covers s..s+3, its window s+1..s+3.
    # ID: s+3 < 10 -> s <= 6. OOD: s+1 >= 10 -> s >= 9. Mixed: s = 7, 8.
    lab = snippet_labels(_pert(20, 10), _starts(20), DELTA, CTX)
    expect = np.array([ID] * 7 + [MIXED] * 2 + [OOD] * 8, dtype=np.int8)
    assert lab.dtype == np.int8
    np.testing.assert_array_equal(lab, expect)


def test_snippet_labels_perturbed_context_only_is_mixed_and_first_step_offset():
    # Only observation 5 perturbed: the snippet starting at 5 has it in its context window only.
    pert = np.zeros(12, dtype=bool)
    pert[5] = True
    lab = snippet_labels(pert, np.array([100, 101, 105, 106]), DELTA, CTX, first_step=100)
    np.testing.assert_array_equal(lab, [ID, ID, MIXED, ID])


def test_snippet_labels_rejects_snippets_outside_episode():
    with pytest.raises(ValueError, match="do not fit"):
        snippet_labels(_pert(10, None), np.array([7]), DELTA, CTX)
    with pytest.raises(ConfigError):
        snippet_labels(_pert(10, None), np.array([0]), 4, 4)


# --------------------------------------------------------------------------- AUROC
def test_auroc_perfect_inverted_ties_one_class():
    y = np.array([0, 0, 0, 1, 1], dtype=bool)
    s = np.array([0.1, 0.2, 0.3, 0.8, 0.9])
    assert auroc(s, y) == 1.0
    assert auroc(-s, y) == 0.0
    assert auroc(np.ones(5), y) == 0.5
    assert math.isnan(auroc(s, np.zeros(5, dtype=bool)))
    assert math.isnan(auroc(np.zeros(0), np.zeros(0, dtype=bool)))


def test_auroc_matches_pairwise_count_with_ties_and_inf():
    rng = np.random.default_rng(3)
    s = rng.integers(0, 6, size=200).astype(float)  # many ties
    s[:3] = np.inf
    y = rng.random(200) < 0.3
    pos, neg = s[y], s[~y]
    diff = pos[:, None] - neg[None, :]
    with np.errstate(invalid="ignore"):
        gt = (diff > 0) | ((pos[:, None] == np.inf) & (neg[None, :] < np.inf))
        eq = pos[:, None] == neg[None, :]
    expect = (gt.sum() + 0.5 * eq.sum()) / (len(pos) * len(neg))
    assert auroc(s, y) == pytest.approx(expect, abs=1e-12)


def test_auroc_rejects_nan():
    with pytest.raises(ValueError, match="NaN"):
        auroc(np.array([0.0, np.nan]), np.array([False, True]))


# --------------------------------------------------------------------------- counts
def test_precision_recall_f1_by_hand_and_conventions():
    r = precision_recall_f1(tp=3, fp=1, fn=2)
    assert (r.precision, r.recall) == (0.75, 0.6)
    assert r.f1 == pytest.approx(2 * 0.75 * 0.6 / 1.35)
    assert r.support == 5
    none = precision_recall_f1(0, 0, 0)  # class absent, never predicted
    assert math.isnan(none.precision) and math.isnan(none.recall) and math.isnan(none.f1)
    false_alarms = precision_recall_f1(0, 4, 0)  # class absent, predicted anyway: a failure
    assert false_alarms.precision == 0.0 and math.isnan(false_alarms.recall) and false_alarms.f1 == 0.0
    missed = precision_recall_f1(0, 0, 4)  # class present, never predicted
    assert math.isnan(missed.precision) and missed.recall == 0.0 and missed.f1 == 0.0


def test_step_scores_max_over_snippets_ending_there():
    starts = np.array([10, 10, 12])  # two snippets end at step 13, one at 15
    out = step_scores_from_snippets(starts, np.array([0.5, 2.0, 1.0]), DELTA, num_observations=8, first_step=10)
    assert np.isnan(out[[0, 1, 2, 4, 6, 7]]).all()
    assert out[3] == 2.0 and out[5] == 1.0


# --------------------------------------------------------------------------- evaluate
def _perfect(n_obs: int, onset: int | None):
    start = _starts(n_obs)
    pert = _pert(n_obs, onset)
    lab = snippet_labels(pert, start, DELTA, CTX)
    score = pert[start + DELTA - 1].astype(float)  # the last observation's ground truth
    return start, lab == OOD, score, pert


def test_perfect_detector_scores_one():
    eps = [_perfect(30, 12), _perfect(30, None), _perfect(25, 5)]
    rep = evaluate_arrays(*map(list, zip(*eps, strict=True)), snippet_len=DELTA, context_len=CTX)
    assert rep.ood.f1 == 1.0 and rep.ood.precision == 1.0 and rep.ood.recall == 1.0
    assert rep.id.precision == 1.0 and rep.id.recall == 1.0 and rep.id.f1 == 1.0
    assert rep.step_auroc == 1.0 and rep.snippet_auroc == 1.0
    assert rep.num_snippets == 27 + 27 + 22
    assert rep.num_id + rep.num_ood + rep.num_mixed == rep.num_snippets
    assert rep.num_mixed == 4  # two per perturbed episode (DELTA - CTX - 1)
    assert rep.mixed_flagged_share == 0.0
    assert rep.episode_false_alarm_rate == 0.0 and rep.snippet_false_alarm_rate == 0.0
    # The first OOD snippet starts at onset - CTX and ends at onset + DELTA - CTX - 1: delay 2.
    assert rep.num_detected == 2 and rep.detected_share == 1.0 and rep.delay_median == 2.0
    inverted = evaluate_arrays(
        [e[0] for e in eps],
        [e[1] for e in eps],
        [-e[2] for e in eps],
        [e[3] for e in eps],
        snippet_len=DELTA,
        context_len=CTX,
    )
    assert inverted.step_auroc == 0.0 and inverted.snippet_auroc == 0.0


def test_mixed_snippets_do_not_change_f1_and_counts_by_hand():
    start, flag, score, pert = _perfect(20, 10)  # labels: 7 ID, 2 mixed (s=7, 8), 8 OOD
    flag = flag.copy()
    flag[[7, 8]] = True  # flag both mixed snippets
    flag[[0]] = True  # one false alarm on an ID snippet
    flag[[15, 16]] = False  # miss two OOD snippets
    rep = evaluate_arrays([start], [flag], [score], [pert], snippet_len=DELTA, context_len=CTX)
    assert (rep.num_id, rep.num_mixed, rep.num_ood) == (7, 2, 8)
    assert (rep.ood.tp, rep.ood.fp, rep.ood.fn) == (6, 1, 2)
    assert rep.ood.precision == 6 / 7 and rep.ood.recall == 6 / 8
    # ID as positive: TN = 6 ID unflagged; FN (OOD left unflagged) = 2; FP (ID flagged) = 1.
    assert rep.id.precision == 6 / 8 and rep.id.recall == 6 / 7
    assert rep.mixed_flagged_share == 1.0
    unflag_mixed = flag.copy()
    unflag_mixed[[7, 8]] = False
    rep2 = evaluate_arrays([start], [unflag_mixed], [score], [pert], snippet_len=DELTA, context_len=CTX)
    assert rep2.ood == rep.ood and rep2.id == rep.id and rep2.mixed_flagged_share == 0.0


def test_detection_delay_by_hand():
    n_obs = 40

    def ep(onset, flagged_starts):
        start = _starts(n_obs)
        flag = np.isin(start, flagged_starts)
        return start, flag, flag.astype(float), _pert(n_obs, onset)

    eps = [
        ep(10, [2, 8, 12]),  # end 5 < onset (pre-onset alarm); first flagged end >= 10 is 11: delay 1
        ep(10, [9]),  # end 12: delay 2
        ep(20, [21]),  # end 24: delay 4
        ep(20, [30]),  # end 33: delay 13
        ep(15, []),  # undetected
        ep(15, [0]),  # undetected, pre-onset alarm
    ]
    rep = evaluate_arrays(*map(list, zip(*eps, strict=True)), snippet_len=DELTA, context_len=CTX)
    assert [r.delay for r in rep.episodes] == [1, 2, 4, 13, None, None]
    assert [r.pre_onset_alarm for r in rep.episodes] == [True, False, False, False, False, True]
    assert rep.num_perturbed_episodes == 6 and rep.num_detected == 4
    assert rep.detected_share == 4 / 6
    assert rep.delay_median == 3.0
    assert rep.delay_p90 == pytest.approx(4 + 0.7 * 9)  # position 0.9 * 3 = 2.7 between 4 and 13
    assert rep.delay_mean == 5.0
    assert rep.pre_onset_alarm_share == 2 / 6
    assert rep.num_unperturbed_episodes == 0 and math.isnan(rep.episode_false_alarm_rate)


def test_delay_of_an_alarm_raised_before_the_onset():
    """An alarm raised before the onset is a pre-onset alarm; where its span runs on past the
    onset, the delay is to its first window ending at or after the onset (as the scan says)."""
    from oodd_logs.detect.alarms import events_any_detector

    n_obs, onset = 40, 10
    start = _starts(n_obs)
    straddle = np.isin(start, [6, 8])  # windows 6-9 and 8-11: one alarm, detected at 9 < onset
    apart = np.isin(start, [2, 20])  # alarms detected at 5 and at 23
    eps = [(start, f, f.astype(float), _pert(n_obs, onset)) for f in (straddle, apart)]
    rep = evaluate_arrays(*map(list, zip(*eps, strict=True)), snippet_len=DELTA, context_len=CTX)
    assert [r.delay for r in rep.episodes] == [11 - onset, 23 - onset]
    assert [r.pre_onset_alarm for r in rep.episodes] == [True, True]
    times = np.arange(n_obs)
    (span,) = events_any_detector(0, start, straddle, straddle.astype(float), DELTA, 0, times)
    assert span.detected_at == 9 < onset <= span.last_step


def test_onset_after_last_snippet_is_unscorable():
    # 10 observations, Δ = 4: the last snippet ends at 9; an onset at 9 is scorable, none later.
    start = _starts(10)
    pert = np.zeros(10, dtype=bool)
    short = np.zeros(10, dtype=bool)
    pert[9] = True
    rep = evaluate_arrays(
        [start, start],
        [np.zeros(7, bool), np.zeros(7, bool)],
        [np.zeros(7), np.zeros(7)],
        [pert, short],
        snippet_len=DELTA,
        context_len=CTX,
    )
    assert rep.num_perturbed_episodes == 1 and rep.num_detected == 0 and rep.num_unscorable_perturbed == 0
    rep = evaluate_arrays([start[:3]], [np.ones(3, bool)], [np.zeros(3)], [pert], snippet_len=DELTA, context_len=CTX)
    assert rep.num_perturbed_episodes == 0 and rep.num_unscorable_perturbed == 1
    assert math.isnan(rep.detected_share)


def test_only_id_data_conventions_and_false_alarms():
    n_obs = 13  # 10 snippets per episode
    start = _starts(n_obs)
    quiet = np.zeros(10, dtype=bool)
    noisy = quiet.copy()
    noisy[[3, 4]] = True
    pert = _pert(n_obs, None)
    rep = evaluate_arrays(
        [start, start], [quiet, quiet], [np.zeros(10)] * 2, [pert, pert], snippet_len=DELTA, context_len=CTX
    )
    assert math.isnan(rep.ood.precision) and math.isnan(rep.ood.recall) and math.isnan(rep.ood.f1)
    assert rep.id.precision == 1.0 and rep.id.recall == 1.0
    assert math.isnan(rep.step_auroc) and math.isnan(rep.delay_median)
    doc = rep.to_dict()
    json.dumps(doc, allow_nan=False)  # NaN became None
    assert doc["ood"]["f1"] is None and doc["id"]["support"] == 20

    rep = evaluate_arrays(
        [start, start],
        [quiet, noisy],
        [np.zeros(10), noisy.astype(float)],
        [pert, pert],
        snippet_len=DELTA,
        context_len=CTX,
    )
    assert rep.ood.f1 == 0.0 and rep.ood.precision == 0.0 and math.isnan(rep.ood.recall)
    assert rep.id.recall == 18 / 20 and rep.id.precision == 1.0
    assert rep.num_unperturbed_episodes == 2
    assert rep.episode_false_alarm_rate == 0.5 and rep.snippet_false_alarm_rate == 0.1
    assert "episodes" not in rep.to_dict(episodes=False)


def _scan(path: str, n_obs: int, onset: int | None, first_step: int = 0, snippet_len: int = DELTA) -> FileScan:
    start, flag, score, pert = _perfect(n_obs, onset)
    ep = EpisodeScan(
        episode_id=7,
        first_step=first_step,
        observations=np.zeros((n_obs, 1)),
        actions=None,
        log_times_ns=np.arange(n_obs, dtype=np.int64),
        snippet_start=start + first_step,
        errors=score[:, None],
        verdicts=flag[:, None],
        scores=score[:, None],
        flagged=flag,
        score=score,
        observation_perturbed=pert,
    )
    return FileScan(path, snippet_len, CTX, ["mask0"], np.zeros((1, snippet_len), bool), [[]], [1.0], "intervals", [ep])


def test_evaluate_scans_pools_files_and_checks_inputs():
    rep = evaluate_scans([_scan("a.mcap", 30, 12, first_step=3), _scan("b.mcap", 20, None)])
    assert rep.ood.f1 == 1.0 and rep.step_auroc == 1.0
    assert [(r.source, r.episode_id, r.onset) for r in rep.episodes] == [("a.mcap", 7, 15), ("b.mcap", 7, None)]
    assert rep.episodes[0].delay == 2
    with pytest.raises(ConfigError, match="b.mcap"):
        evaluate_scans([_scan("a.mcap", 30, 12), _scan("b.mcap", 20, None, snippet_len=5)])
    unlabelled = _scan("c.mcap", 20, None)
    unlabelled.episodes[0].observation_perturbed = None
    with pytest.raises(LogFormatError, match="c.mcap"):
        evaluate_scans([unlabelled])
    with pytest.raises(ConfigError):
        evaluate_scans([])
