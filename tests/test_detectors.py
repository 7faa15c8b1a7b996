"""Detectors: the low-density interval detector and the mu+k*sigma / c*max baselines."""

from __future__ import annotations

import math

import numpy as np
import pytest

from oodd_logs.detect.detectors import (
    IntervalDetector,
    MaxDetector,
    MeanStdDetector,
    combine,
    combined_score,
    density_scores,
    detector_from_dict,
    find_intervals,
)
from oodd_logs.errors import ConfigError


def bimodal(seed: int, n_each: int = 1000) -> np.ndarray:
    """|N(0, 2)| and |N(10, 2)| mixed, as in the thesis's Fig 3.4."""
    rng = np.random.default_rng(seed)
    return np.abs(np.concatenate([rng.normal(0.0, 2.0, n_each), rng.normal(10.0, 2.0, n_each)]))


def assert_well_formed(intervals):
    assert intervals, "no intervals"
    assert intervals[-1][1] == math.inf
    for lo, hi in intervals:
        assert lo < hi
    for (_, hi0), (lo1, _) in zip(intervals, intervals[1:], strict=False):
        assert hi0 < lo1, f"intervals overlap or touch: {intervals}"


@pytest.mark.parametrize("seed", range(4))
def test_intervals_between_peaks_and_on_upper_tail(seed):
    x = bimodal(seed)
    det = IntervalDetector(rate=0.05).fit(x)
    assert_well_formed(det.intervals_)
    # nothing inside either peak: the densest parts of |N(0,2)| and |N(10,2)|
    for lo, hi in det.intervals_:
        assert not (lo < 2.5 and hi > 0.0), f"interval {lo, hi} inside the peak at 0"
        assert not (lo < 12.0 and hi > 8.0), f"interval {lo, hi} inside the peak at 10"
    finite = [(lo, hi) for lo, hi in det.intervals_ if hi < math.inf]
    assert any(2.5 <= lo and hi <= 8.0 for lo, hi in finite), f"no interval between the peaks: {det.intervals_}"
    assert 12.0 <= det.threshold_ <= float(x.max()), "final interval should start on the upper tail"


@pytest.mark.parametrize("rate", [0.01, 0.05, 0.1])
def test_flagged_share_of_fitting_errors_is_close_to_rate(rate):
    x = bimodal(7)
    det = IntervalDetector(rate=rate, min_dist=0.0).fit(x)
    share = det.predict(x).mean()
    # Exactly 2*max_win errors are low-density; lone ones form no interval, so at most that many.
    assert share <= 2 * det.max_win_ / len(x) + 1e-12
    assert share >= 0.7 * rate


def test_value_above_every_validation_error_is_ood():
    rng = np.random.default_rng(3)
    for mode in ("relative", "absolute"):
        for x in (rng.gamma(2.0, 1.0, 500), rng.uniform(0, 1, 300), bimodal(1, 300)):
            det = IntervalDetector(rate=0.02, min_dist=0.5, min_dist_mode=mode).fit(x)
            assert_well_formed(det.intervals_)
            above = np.array([np.nextafter(x.max(), np.inf), x.max() * 1.01 + 1e-9, 1e9])
            assert det.predict(above).all()
            assert (det.decision_function(above) >= 1.0).all()


def test_uniform_errors_end_with_interval_just_above_the_max():
    # A sharp upper edge: the largest error may be in a dense region, but above it is still OOD.
    x = np.linspace(0.0, 1.0, 201)
    det = IntervalDetector(rate=0.01).fit(x)
    assert det.intervals_[-1][1] == math.inf
    assert det.predict(np.array([1.0 + 1e-9]))[0]


def test_min_dist_drops_narrow_intervals():
    e = np.sort(bimodal(0, 200))
    # A hand-made set of low-density indices: a two-wide run in the middle (narrow) and the top.
    n = len(e)
    mid = n // 4
    ood = np.array([mid, mid + 1, n - 2, n - 1])
    width = e[mid + 2] - e[mid]
    kept = find_intervals(e, ood, min_dist=0.0)
    assert (float(e[mid]), float(e[mid + 2])) in kept
    dropped = find_intervals(e, ood, min_dist=width * 1.5)
    assert all(hi == math.inf or lo != e[mid] for lo, hi in dropped)
    assert dropped[-1] == (float(e[n - 2]), math.inf)  # the +inf interval is never dropped


def test_min_dist_relative_scales_with_the_errors():
    x = bimodal(2)
    a = IntervalDetector(rate=0.05).fit(x)
    b = IntervalDetector(rate=0.05).fit(x * 1000.0)
    assert len(a.intervals_) == len(b.intervals_)
    np.testing.assert_allclose(np.array(b.intervals_[:-1]), np.array(a.intervals_[:-1]) * 1000.0)
    assert b.min_dist_ == pytest.approx(a.min_dist_ * 1000.0)
    # the same absolute min_dist removes every finite interval once the errors are tiny
    c = IntervalDetector(rate=0.05, min_dist=0.05, min_dist_mode="absolute").fit(x / 1000.0)
    assert len(c.intervals_) == 1


def test_run_rules_lone_error_and_lower_end():
    e = np.arange(10, dtype=float)
    assert find_intervals(e, np.array([4]), 0.0) == [(9.0 + np.spacing(9.0), math.inf)]  # lone: no interval
    assert find_intervals(e, np.array([0, 1]), 0.0)[0] == (-math.inf, 2.0)
    assert find_intervals(e, np.array([3, 4, 9]), 0.0) == [(3.0, 5.0), (9.0, math.inf)]
    assert find_intervals(e, np.array([8, 9]), 0.0) == [(8.0, math.inf)]


def test_density_score_matches_the_definition():
    rng = np.random.default_rng(5)
    e = np.sort(rng.exponential(size=57))
    n, max_win = len(e), 9
    ref = np.zeros(n)
    for i in range(n):
        vals = []
        for k in range(1, max_win + 1):
            lo, hi = max(i - k, 0), min(i + k, n - 1)
            vals.append((e[hi] - e[lo]) / (hi - lo))
        ref[i] = np.mean(vals)
    np.testing.assert_allclose(density_scores(e, max_win), ref, rtol=1e-12)


def test_same_data_same_result_and_order_free():
    x = bimodal(4)
    a = IntervalDetector(rate=0.05).fit(x)
    b = IntervalDetector(rate=0.05).fit(np.random.default_rng(0).permutation(x))
    assert a.intervals_ == b.intervals_


def test_mean_std_and_max_thresholds():
    rng = np.random.default_rng(1)
    x = rng.normal(5.0, 2.0, 400)
    ms = MeanStdDetector(k=2.5).fit(x)
    assert ms.threshold_ == pytest.approx(x.mean() + 2.5 * x.std())
    assert ms.intervals_ == [(ms.threshold_, math.inf)]
    assert ms.predict(np.array([ms.threshold_ - 1e-9, ms.threshold_])).tolist() == [False, True]
    mx = MaxDetector(c=1.2).fit(x)
    assert mx.threshold_ == pytest.approx(1.2 * x.max())
    assert not mx.predict(x).any()
    assert mx.predict(np.array([1.2 * x.max() + 1e-6]))[0]
    np.testing.assert_allclose(mx.decision_function(x), x / (1.2 * x.max()))


@pytest.mark.parametrize(
    "det", [IntervalDetector(rate=0.05, min_dist=0.1), MeanStdDetector(k=2.0), MaxDetector(c=1.5)]
)
def test_to_dict_round_trip(det):
    x = bimodal(6, 300)
    det.fit(x)
    d = det.to_dict()
    # plain types only, so a weights_only checkpoint can hold it
    assert _plain(d)
    back = detector_from_dict(d)
    assert type(back) is type(det)
    assert back.get_params() == det.get_params()
    assert back.intervals_ == det.intervals_
    assert back.threshold_ == det.threshold_
    probe = np.linspace(0, 20, 501)
    np.testing.assert_array_equal(back.predict(probe), det.predict(probe))
    np.testing.assert_array_equal(back.decision_function(probe), det.decision_function(probe))


def _plain(obj) -> bool:
    if isinstance(obj, dict):
        return all(isinstance(k, str) and _plain(v) for k, v in obj.items())
    if isinstance(obj, list):
        return all(_plain(v) for v in obj)
    return type(obj) in (str, float, int, bool)


def test_decision_function_is_monotone_and_one_at_threshold():
    x = bimodal(0)
    det = IntervalDetector(rate=0.05).fit(x)
    probe = np.sort(np.random.default_rng(2).uniform(0, 30, 1000))
    s = det.decision_function(probe)
    assert np.all(np.diff(s) >= 0)
    assert det.decision_function(np.array([det.threshold_]))[0] == pytest.approx(1.0)


def test_combine_and_combined_score():
    v = np.array([[False, False], [True, False], [False, True]])
    assert combine(v).tolist() == [False, True, True]
    s = np.array([[0.1, 0.5], [2.0, 0.3]])
    assert combined_score(s).tolist() == [0.5, 2.0]


def test_bad_input_and_hyperparameters():
    with pytest.raises(ConfigError):
        IntervalDetector(rate=1.5).fit(np.arange(10.0))
    with pytest.raises(ConfigError):
        IntervalDetector(min_dist_mode="percent").fit(np.arange(10.0))
    with pytest.raises(ValueError, match="finite"):
        MeanStdDetector().fit(np.array([1.0, np.nan, 2.0]))
    with pytest.raises(ValueError, match="not fitted"):
        MaxDetector().predict(np.array([1.0]))
