"""Alarm events: honest timing, and a CUSUM rule that meets its false-alarm budget."""

import math

import numpy as np
import pytest

from oodd_logs.detect.alarms import (
    CusumRule,
    alarm_groups,
    calibration_allowance,
    cusum_path,
    events_any_detector,
    onset_delay,
    tail_fit,
    tail_quantile,
    tail_survival,
)
from oodd_logs.errors import ConfigError
from oodd_logs.scan.results import Span

D = 8  # snippet length of the synthetic episodes
HZ = 50.0


def _nominal(rng, n, phi=0.9):
    """Autocorrelated log-normal scores, as overlapping windows give (mostly below 1)."""
    e = rng.normal(size=n) * math.sqrt(1 - phi**2)
    x = np.empty(n)
    acc = 0.0
    for i in range(n):
        acc = phi * acc + e[i]
        x[i] = acc
    return np.exp(0.5 * x - 1.5)


def _hours(episodes):
    return sum(len(s) + D - 1 for s in episodes) / HZ / 3600


def test_any_detector_event_is_detected_at_the_end_of_its_first_window():
    starts = np.arange(100, 140)
    flagged = np.zeros(40, dtype=bool)
    flagged[[10, 11, 12, 20, 30]] = True  # windows 10-12 and 20 touch/overlap (D=8): one event; 30 is apart
    verdicts = np.zeros((40, 3), dtype=bool)
    verdicts[[10, 12], 1] = True
    verdicts[[11, 20], 2] = True
    verdicts[30, 0] = True
    score = np.linspace(0.1, 4.0, 40)
    times = 1_000 + np.arange(100, 100 + 40 + D) * 20_000_000
    ev = events_any_detector(3, starts, flagged, score, D, 100, times, verdicts, ["m0", "m1", "m2"])
    assert len(ev) == 2
    a, b = ev
    assert (a.evidence_start, a.detected_at, a.last_step) == (110, 117, 127)
    assert a.detected_at_ns == times[117 - 100] and a.evidence_start_ns == times[10]
    assert a.detectors == ("m1", "m2") and a.num_snippets == 4
    assert a.peak_score == pytest.approx(score[20])
    assert (b.evidence_start, b.detected_at, b.detectors) == (130, 137, ("m0",))
    assert a.duration_steps == 18 and a.duration_s == pytest.approx(17 * 0.02)
    # the scan's one span type: evidence start is its first step, the rule is named
    assert isinstance(a, Span) and a.first_step == 110 and a.last_step == 127 and a.rule == "any-detector"
    assert a.start_ns == times[10] and a.end_ns == times[27]
    d = a.to_dict()
    assert (d["detected_at"], d["evidence_start"], d["detectors"], d["length"]) == (117, 110, ["m1", "m2"], 18)


def test_alarm_groups_do_not_depend_on_snippet_order():
    starts = np.array([30, 10, 12, 50, 11])
    flagged = np.array([True, True, True, False, True])
    groups = alarm_groups(starts, flagged, 8)
    assert [starts[g].tolist() for g in groups] == [[10, 11, 12], [30]]
    assert alarm_groups(starts, np.zeros(5, dtype=bool), 8) == []


def test_onset_delay_is_to_the_first_flagged_window_ending_at_or_after_the_onset():
    starts = np.arange(0, 40)
    flagged = np.isin(starts, [2, 16])  # windows 2-9 (before the onset) and 16-23
    assert onset_delay(starts, flagged, 8, 12) == 23 - 12
    assert onset_delay(starts, flagged, 8, 9) == 0  # the window ending at the onset step counts
    assert onset_delay(starts, flagged, 8, 30) is None and onset_delay(starts, flagged, 8, None) is None
    # equal to the alarm's detected_at when the alarm was raised after the onset
    (_, late) = events_any_detector(0, starts, flagged, flagged.astype(float), 8, 0, np.arange(48))
    assert onset_delay(starts, flagged, 8, 12) == late.detected_at - 12


def test_cusum_path_matches_its_recursion():
    rng = np.random.default_rng(0)
    s = np.exp(rng.normal(size=200))
    k = 0.3
    path = cusum_path(s, k)
    ref, acc = [], 0.0
    for v in s:
        acc = max(0.0, acc + math.log(v) - k)
        ref.append(acc)
    np.testing.assert_allclose(path, ref)
    np.testing.assert_allclose(cusum_path(s, k, weight=2.0), cusum_path(s**2, 2 * k))


def test_cusum_meets_its_budget_far_beyond_the_calibration_data():
    """Fitted on 0.25 h of nominal scores, the alarm rate on 5 fresh hours is near the budget."""
    ratios = []
    for seed in range(6):
        rng = np.random.default_rng(seed)
        cal = [_nominal(rng, 500) for _ in range(90)]  # 0.25 h at 50 Hz
        rule = CusumRule(alarms_per_hour=5.0).fit(cal, _hours(cal))
        # the tail model's rate is the budget, or below it where the floor raised h
        assert rule.expected_per_hour_ <= 5.0 + 1e-9 and rule.calibration_alarms_ <= calibration_allowance(5.0, _hours(cal))
        test = [_nominal(rng, 500) for _ in range(1800)]
        alarms = sum(len(rule.events(0, np.arange(len(s)), s, D, 0, np.arange(len(s) + D))) for s in test)
        ratios.append(alarms / _hours(test) / 5.0)
    assert 0.25 < np.median(ratios) < 4.0, ratios
    assert max(ratios) < 6.0, ratios


def _with_rare_runs(rng, n, share=0.1):
    """Nominal scores where a ``share`` of the episodes holds one rare run of ten windows far
    past the rest (a wall contact, say): the kind of nominal event a short calibration samples
    a handful of times."""
    s = _nominal(rng, n)
    if rng.random() < share:
        a = int(rng.integers(50, n - 60))
        s[a : a + 10] *= math.exp(rng.normal(1.5, 0.7))
    return s


def test_the_confidence_bound_keeps_the_budget_a_ceiling_on_fresh_hours():
    """On 0.25 h of calibration with rare runs, the tail model's point estimate puts most
    thresholds where fresh hours raise more alarms than the budget; its bootstrap bound over
    the calibration episodes keeps the median fresh rate within the budget and every rate near it."""
    budget = 5.0
    rates: dict[float, list[float]] = {0.0: [], 0.9: []}
    for seed in range(10):
        rng = np.random.default_rng(seed)
        cal = [_with_rare_runs(rng, 500) for _ in range(90)]  # 0.25 h at 50 Hz
        test = [_with_rare_runs(rng, 500) for _ in range(1800)]  # 5 h
        for confidence, out in rates.items():
            rule = CusumRule(alarms_per_hour=budget, design_score=4.0, confidence=confidence).fit(cal, _hours(cal))
            alarms = sum(len(rule.events(0, np.arange(len(s)), s, D, 0, np.arange(len(s) + D))) for s in test)
            out.append(alarms / _hours(test))
    assert np.median(rates[0.0]) > budget, rates[0.0]
    assert np.median(rates[0.9]) <= budget and max(rates[0.9]) < 1.5 * budget, rates[0.9]
    assert np.median(rates[0.9]) < 0.75 * np.median(rates[0.0])


def test_the_confidence_bound_only_raises_the_threshold_and_is_reproducible():
    rng = np.random.default_rng(11)
    cal = [_with_rare_runs(rng, 500) for _ in range(90)]
    hours = _hours(cal)
    plain = CusumRule(confidence=0.0).fit(cal, hours, reference_quantile=0.99)
    bound = CusumRule(confidence=0.9).fit(cal, hours, reference_quantile=0.99)
    assert bound.k_ == plain.k_ and bound.h_ >= plain.h_
    assert bound.expected_per_hour_ <= plain.expected_per_hour_ + 1e-12
    assert all(bound.h_by_stride_[s] >= plain.h_by_stride_[s] for s in plain.h_by_stride_)
    again = CusumRule(confidence=0.9).fit(cal, hours, reference_quantile=0.99)
    assert again.to_dict() == bound.to_dict()  # the resamples come from the rule's seed
    assert CusumRule.from_dict(bound.to_dict()).to_dict() == bound.to_dict()
    old = {k: v for k, v in bound.to_dict().items() if k not in ("confidence", "resamples", "seed")}
    assert CusumRule.from_dict(old).confidence == 0.0  # a rule stored before the bound
    with pytest.raises(ConfigError):
        CusumRule(confidence=1.0).fit(cal, hours)


def test_the_calibration_episodes_never_alarm_above_the_budget():
    """Six nominal windows far above the rest, too many for the tail model at some budgets: it
    alone would put h below them; the fitted rule raises no more alarms on its own calibration
    episodes than the budget's expected count there, rounded up, at every fitted stride."""
    assert [calibration_allowance(1.0, h) for h in (0.05, 0.557, 1.0, 2.13)] == [1, 1, 1, 3]
    rng = np.random.default_rng(7)
    cal = [_nominal(rng, 500) for _ in range(90)]  # 0.25 h at 50 Hz
    for i in range(0, 90, 3):  # moderate nominal spikes that shape the tail ...
        cal[i][100] = math.exp(5.0)
    for j in range(6):  # ... and six far beyond it
        cal[4 + 7 * j][250] = math.exp(30.0 + 0.2 * j)
    hours = _hours(cal)
    for budget in (1.0, 8.0, 20.0):
        rule = CusumRule(alarms_per_hour=budget).fit(cal, hours)
        assert rule.calibration_alarms_ <= calibration_allowance(budget, hours)
        raised = sum(len(rule.events(0, np.arange(len(s)), s, D, 0, np.arange(len(s) + D))) for s in cal)
        assert raised == rule.calibration_alarms_
        for s, h in rule.h_by_stride_.items():
            over = sum(len(rule.events(0, np.arange(o, len(x), s), x[o::s], D, 0, np.arange(len(x) + D), stride=s))
                       for x in cal for o in range(s))
            assert over <= calibration_allowance(budget, hours * s), (s, h, over)
    # at a budget of 8 per hour the 0.25 h allow three alarms, so at most three of the six
    # outliers alarm; the tail model alone put h below more of them, and the rule keeps that
    # figure to say why h is where it is (the point estimate: a confidence bound would lift h
    # above all six)
    rule = CusumRule(alarms_per_hour=8.0, confidence=0.0).fit(cal, hours)
    assert rule.calibration_alarms_ == 3 and rule.tail_h_ < rule.h_
    assert CusumRule.from_dict(rule.to_dict()).tail_h_ == rule.tail_h_


def test_cusum_detects_a_shift_after_it_and_quickly():
    rng = np.random.default_rng(2)
    cal = [_nominal(rng, 500) for _ in range(60)]
    rule = CusumRule(alarms_per_hour=1.0, design_score=2.0).fit(cal, _hours(cal))
    delays = []
    for _ in range(20):
        s = _nominal(rng, 400)
        s[250:] *= 6.0  # the change: scores well past the detectors' thresholds from snippet 250 on
        ev = rule.events(0, np.arange(400), s, D, 0, np.arange(400 + D))
        after = [e for e in ev if e.detected_at >= 250 + D - 1]
        assert after, "the change was missed"
        delays.append(after[0].detected_at - (250 + D - 1))
        for e in ev:
            assert e.evidence_start <= e.detected_at <= e.last_step
    assert np.median(delays) <= 10


def test_a_fixed_reference_quantile_sets_k_and_a_higher_k_reacts_to_a_strong_change_sooner():
    """``reference_quantile`` pins ``k`` to that quantile of the nominal log scores; the threshold
    is still fitted to the budget on the excursions at that ``k``, which grow rarer as it rises."""
    rng = np.random.default_rng(4)
    cal = [_nominal(rng, 500) for _ in range(360)]  # 1 h at 50 Hz
    hours = _hours(cal)
    x = np.log(np.concatenate(cal))
    low = CusumRule(alarms_per_hour=1.0).fit(cal, hours, reference_quantile=0.9)
    high = CusumRule(alarms_per_hour=1.0).fit(cal, hours, reference_quantile=0.995)
    assert low.k_ == pytest.approx(np.quantile(x, 0.9)) and high.k_ == pytest.approx(np.quantile(x, 0.995))
    assert high.calibration_excursions_ < low.calibration_excursions_
    assert high.h_ < low.h_ and high.calibration_alarms_ <= calibration_allowance(1.0, hours)
    assert CusumRule.from_dict(high.to_dict()).calibration_excursions_ == high.calibration_excursions_

    def delay(rule):
        out = []
        for _ in range(20):
            s = _nominal(rng, 400)
            s[250:] *= 40.0  # a strong change: scores far past every nominal one
            ev = [e for e in rule.events(0, np.arange(400), s, D, 0, np.arange(400 + D)) if e.detected_at >= 250 + D - 1]
            out.append(ev[0].detected_at - (250 + D - 1))
        return np.median(out)

    assert delay(high) < delay(low)
    with pytest.raises(ConfigError):
        CusumRule().fit(cal, hours, reference_quantile=1.0)


def test_round_trip_and_bad_values():
    rng = np.random.default_rng(3)
    cal = [_nominal(rng, 300) for _ in range(20)]
    rule = CusumRule().fit(cal, _hours(cal), stride=2)
    back = CusumRule.from_dict(rule.to_dict())
    assert back.to_dict() == rule.to_dict()
    s = _nominal(rng, 300) * 4
    assert back.events(0, np.arange(300), s, D, 0, np.arange(300 + D)) == rule.events(0, np.arange(300), s, D, 0, np.arange(300 + D))
    bad = rule.to_dict() | {"h": float("nan")}
    with pytest.raises(ValueError):
        CusumRule.from_dict(bad)
    with pytest.raises(ConfigError):
        CusumRule(alarms_per_hour=0).fit(cal, 1.0)
    with pytest.raises(ConfigError):
        CusumRule().fit([], 1.0)


def test_stride_reweighting_keeps_the_detection_delay():
    rng = np.random.default_rng(4)
    cal = [_nominal(rng, 500) for _ in range(60)]
    rule = CusumRule().fit(cal, _hours(cal))
    s = _nominal(rng, 400)
    s[200:] *= 6.0
    full = rule.events(0, np.arange(400), s, D, 0, np.arange(400 + D))
    half = rule.events(0, np.arange(0, 400, 2), s[::2], D, 0, np.arange(400 + D), stride=2)
    at_full = [e.detected_at for e in full if e.detected_at >= 200]
    at_half = [e.detected_at for e in half if e.detected_at >= 200]
    assert at_full and at_half and abs(at_half[0] - at_full[0]) <= 6


def _spiky(rng, n):
    """Nominal scores with rare isolated windows far above them (a push burst, a contact)."""
    s = _nominal(rng, n)
    hit = rng.random(n) < 0.004
    s[hit] *= np.exp(rng.normal(2.5, 0.5, size=hit.sum()))
    return s


def test_a_coarser_scan_gets_its_own_threshold_and_keeps_the_budget():
    """Fitted on every snippet, the rule judges a stride-4 scan with the stride-4 threshold: its
    false alarms stay near the budget, where the stride-1 threshold with 4 steps' weight per
    snippet would raise several times as many."""
    rng = np.random.default_rng(5)
    cal = [_spiky(rng, 500) for _ in range(90)]
    rule = CusumRule(alarms_per_hour=5.0).fit(cal, _hours(cal))
    assert set(rule.h_by_stride_) >= {2, 4, 8} and rule.threshold(4) > rule.threshold(1) == rule.h_
    assert rule.threshold(7) == rule.h_by_stride_[6]  # between fitted strides: the one below
    plain = CusumRule.from_dict(rule.to_dict() | {"h_by_stride": []})  # as a rule fitted before strides
    test = [_spiky(rng, 500) for _ in range(1800)]
    hours = _hours(test)

    def rate(r):
        return sum(len(r.events(0, np.arange(0, len(s), 4), s[::4], D, 0, np.arange(len(s) + D), stride=4))
                   for s in test) / hours

    assert 0.2 < rate(rule) / 5.0 < 4.0, rate(rule)
    assert rate(plain) > 3 * rate(rule)
    assert CusumRule.from_dict(rule.to_dict()).to_dict() == rule.to_dict()


def test_the_tail_fit_tells_an_exponential_tail_from_a_heavy_one():
    """Exponential excesses fit a shape near 0 (the plain CUSUM tail); generalized Pareto ones of
    shape 0.5 a shape near it, lowered by about one standard error; quantile and survival invert."""
    rng = np.random.default_rng(3)
    shape, scale = tail_fit(rng.exponential(2.0, 4000))
    assert shape < 0.05 and scale == pytest.approx(2.0, rel=0.1)
    u = rng.uniform(size=4000)
    heavy = 1.5 / 0.5 * (u ** -0.5 - 1.0)  # GPD(ξ = 0.5, σ = 1.5) by inversion
    shape, scale = tail_fit(heavy)
    assert 0.35 < shape < 0.55, shape
    for xi in (0.0, 0.3, 0.8):
        x = tail_quantile(40.0, xi, 1.7)
        assert tail_survival(x, xi, 1.7) == pytest.approx(1 / 40.0)
    assert tail_fit(np.zeros(0)) == (0.0, 0.0)


def test_a_heavy_nominal_tail_still_meets_its_budget():
    """Nominal bursts of Pareto-distributed heights (a rare kind of nominal event): fitted on 0.25 h,
    the rule models a heavy tail and holds the budget on 5 fresh hours."""
    def episodes(rng, count):
        out = []
        for _ in range(count):
            s = _nominal(rng, 500)
            if rng.uniform() < 0.3:  # a burst of 20 windows, its height heavy-tailed
                at = int(rng.integers(50, 430))
                s[at : at + 20] *= math.exp(1.0 + rng.pareto(1.5))
            out.append(s)
        return out

    rates = []
    for seed in range(3):
        rng = np.random.default_rng(seed)
        cal = episodes(rng, 90)
        rule = CusumRule(alarms_per_hour=5.0).fit(cal, _hours(cal))
        assert rule.tail_shape_ > 0.15, rule.tail_shape_
        test = episodes(rng, 1800)
        alarms = sum(len(rule.events(0, np.arange(len(s)), s, D, 0, np.arange(len(s) + D))) for s in test)
        rates.append(alarms / _hours(test))
    assert np.median(rates) < 5.0 * 1.5 and max(rates) < 5.0 * 2.5, rates
