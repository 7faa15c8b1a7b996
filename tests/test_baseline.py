"""The region baseline: each snippet judged against nominal snippets of the same state region."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch

from oodd_logs.detect.alarms import MIN_BASELINE_R2, CusumRule
from oodd_logs.detect.baseline import RegionBaseline, region_features
from oodd_logs.errors import ConfigError

L = 8  # snippet length of the synthetic episodes
HZ = 50.0
HARD = 3.0  # log-score excess of nominal windows in the thinly covered region


def _episode(rng, n=240, change_at=None, size=1.0, region_effect=HARD):
    """One episode's ``(tokens (n, 1), window scores (S,))``: the state swings with a random
    amplitude; windows that reach above 1.2 (the rare region) score ``e**region_effect`` times
    higher; after ``change_at`` every window scores ``e**size`` times higher (the change)."""
    amp = rng.uniform(0.3, 1.6)
    x = amp * np.sin(rng.uniform(0.02, 0.06) * np.arange(n) + rng.uniform(0, 2 * math.pi))
    tokens = x[:, None].astype(np.float32)
    starts = np.arange(n - L + 1)
    win_max = np.lib.stride_tricks.sliding_window_view(x, L)[starts].max(axis=1)
    noise = np.convolve(rng.normal(size=len(starts) + L - 1), np.ones(L) / math.sqrt(L), mode="valid")
    log_score = -1.5 + 0.5 * noise + region_effect * (win_max > 1.2)
    if change_at is not None:
        log_score = log_score + size * (starts + L - 1 >= change_at)
    return tokens, region_features(tokens, L, starts), np.exp(log_score)


def _set(seed, count, **kw):
    rng = np.random.default_rng(seed)
    return [_episode(rng, **kw) for _ in range(count)]


def _hours(eps):
    return sum(len(s) + L - 1 for _, _, s in eps) / HZ / 3600


def test_region_features_are_each_windows_minimum_maximum_and_mean():
    tokens = np.stack([np.arange(0, 20, 2), [3, 1, 4, 1, 5, 9, 2, 6, 5, 3]], axis=1).astype(np.float32)
    f = region_features(tokens, 4, np.array([0, 3, 6]))
    assert f.shape == (3, 6) and f.dtype == np.float32
    # window 3..6: column 0 is 6, 8, 10, 12; column 1 is 1, 5, 9, 2
    np.testing.assert_allclose(f[1], [6, 1, 12, 9, 9, 4.25])
    np.testing.assert_allclose(f[0], [0, 1, 6, 4, 3, 2.25])
    assert region_features(tokens, 4, np.zeros(0, np.int64)).shape == (0, 6)


def test_the_baseline_learns_where_nominal_scores_run_high():
    cal = _set(1, 60)
    base = RegionBaseline().fit([f for _, f, _ in cal], [s for _, _, s in cal])
    assert base.r2_ > 0.5 and 0.7 < base.weight_ <= 1.0
    assert [len(h) for h in base.held_out_] == [len(s) for _, _, s in cal]
    new = _set(2, 30)
    hard, easy, raw_hard, raw_easy = [], [], [], []
    for tokens, f, s in new:
        in_hard = np.lib.stride_tricks.sliding_window_view(tokens[:, 0], L).max(axis=1) > 1.2
        adj = np.log(base.adjust(s, f))
        hard.append(adj[in_hard]), easy.append(adj[~in_hard])
        raw_hard.append(np.log(s[in_hard])), raw_easy.append(np.log(s[~in_hard]))
    gap_raw = np.median(np.concatenate(raw_hard)) - np.median(np.concatenate(raw_easy))
    gap_adj = np.median(np.concatenate(hard)) - np.median(np.concatenate(easy))
    assert gap_raw > 2.5 and abs(gap_adj) < 0.6
    # a typical window keeps its scale: easy windows move by less than the region effect
    assert abs(np.median(np.concatenate(easy)) - np.median(np.concatenate(raw_easy))) < 1.0


def test_a_rule_keeps_no_baseline_where_regions_do_not_matter():
    cal = _set(3, 40, region_effect=0.0)
    rule = CusumRule(alarms_per_hour=5.0).fit([s for _, _, s in cal], _hours(cal), features=[f for _, f, _ in cal])
    assert rule.baseline_ is None and rule.baseline_r2_ < MIN_BASELINE_R2
    plain = CusumRule(alarms_per_hour=5.0).fit([s for _, _, s in cal], _hours(cal))
    assert (rule.k_, rule.h_) == (plain.k_, plain.h_)


def test_the_region_rule_meets_its_budget_and_catches_what_the_plain_rule_misses():
    cal = _set(4, 150)
    budget = 5.0
    region = CusumRule(alarms_per_hour=budget).fit([s for _, _, s in cal], _hours(cal), features=[f for _, f, _ in cal])
    plain = CusumRule(alarms_per_hour=budget).fit([s for _, _, s in cal], _hours(cal))
    assert region.baseline_ is not None and region.h_ < plain.h_ / 3

    def alarms(rule, eps, use):
        return [rule.events(0, np.arange(len(s)), s, L, 0, np.arange(len(s) + L), features=f if use else None)
                for _, f, s in eps]

    nominal = _set(5, 300)
    hours = _hours(nominal)
    fa = sum(len(a) for a in alarms(region, nominal, True))
    assert fa <= budget * hours * 2 + 2, (fa, hours)
    changed = _set(6, 60, change_at=120, size=1.5)
    found = [any(sp.detected_at >= 120 for sp in a) for a in alarms(region, changed, True)]
    missed = [any(sp.detected_at >= 120 for sp in a) for a in alarms(plain, changed, False)]
    assert np.mean(found) >= 0.9 and np.mean(missed) <= 0.5, (np.mean(found), np.mean(missed))


def test_the_rule_s_baseline_keeps_as_many_windows_as_asked():
    """``baseline_windows`` bounds the nominal windows the rule's baseline keeps; by default it
    keeps the baseline's own bound."""
    cal = _set(8, 60)
    scores, feats = [s for _, _, s in cal], [f for _, f, _ in cal]
    n = sum(len(s) for s in scores)
    small = CusumRule(alarms_per_hour=5.0).fit(scores, _hours(cal), features=feats, baseline_windows=512)
    default = CusumRule(alarms_per_hour=5.0).fit(scores, _hours(cal), features=feats)
    assert small.baseline_ is not None and default.baseline_ is not None
    assert small.baseline_.max_reference == 512 and len(small.baseline_.log_score_) <= 512
    assert default.baseline_.max_reference == RegionBaseline().max_reference
    assert len(default.baseline_.log_score_) == min(n, math.ceil(n / math.ceil(n / RegionBaseline().max_reference)))


def test_a_region_rule_round_trips_and_needs_the_features():
    cal = _set(7, 60)
    rule = CusumRule(alarms_per_hour=5.0).fit([s for _, _, s in cal], _hours(cal), features=[f for _, f, _ in cal])
    buf = io.BytesIO()
    torch.save({"rule": rule.to_dict()}, buf)
    buf.seek(0)
    back = CusumRule.from_dict(torch.load(buf, weights_only=True)["rule"])
    _, f, s = _set(8, 1, change_at=100)[0]
    args = (0, np.arange(len(s)), s, L, 0, np.arange(len(s) + L))
    assert back.events(*args, features=f) == rule.events(*args, features=f)
    np.testing.assert_array_equal(back.statistic(s, features=f), rule.statistic(s, features=f))
    with pytest.raises(ConfigError, match="region features"):
        rule.events(*args)
    summary = rule.summary()["baseline"]
    assert summary["r2"] == pytest.approx(rule.baseline_.r2_) and summary["windows"] == len(rule.baseline_.log_score_)
    d = rule.to_dict()
    d["baseline"]["reference"] = d["baseline"]["reference"][:, :0]
    with pytest.raises(ValueError, match="region baseline"):
        CusumRule.from_dict(d)


def test_the_baseline_refuses_too_little_data():
    tokens, f, s = _episode(np.random.default_rng(9))
    with pytest.raises(ConfigError, match="two nominal episodes"):
        RegionBaseline().fit([f], [s])
    with pytest.raises(ConfigError, match="one per snippet"):
        RegionBaseline().fit([f, f[:-1]], [s, s])


def _spread_episode(rng, n=240, wide=4.0):
    """Like :func:`_episode` with no mean effect: windows that reach above 1.2 spread ``wide``
    times as far in log score as the others."""
    amp = rng.uniform(0.3, 1.6)
    x = amp * np.sin(rng.uniform(0.02, 0.06) * np.arange(n) + rng.uniform(0, 2 * math.pi))
    tokens = x[:, None].astype(np.float32)
    starts = np.arange(n - L + 1)
    rare = np.lib.stride_tricks.sliding_window_view(x, L)[starts].max(axis=1) > 1.2
    noise = np.convolve(rng.normal(size=len(starts) + L - 1), np.ones(L) / math.sqrt(L), mode="valid")
    log_score = -1.5 + 0.4 * noise * np.where(rare, wide, 1.0)
    return tokens, region_features(tokens, L, starts), np.exp(log_score), rare


def test_the_baseline_divides_by_the_spread_of_regions_that_spread_more():
    rng = np.random.default_rng(11)
    cal = [_spread_episode(rng) for _ in range(80)]
    base = RegionBaseline().fit([f for _, f, _, _ in cal], [s for _, _, s, _ in cal])
    assert base.spread_ and base.typical_sd_ > 0
    new = [_spread_episode(rng) for _ in range(40)]
    adj = np.concatenate([np.log(base.adjust(s, f)) for _, f, s, _ in new])
    raw = np.concatenate([np.log(s) for _, _, s, _ in new])
    rare = np.concatenate([r for *_, r in new])
    assert raw[rare].std() / raw[~rare].std() > 3.0
    assert adj[rare].std() / adj[~rare].std() < 1.6
    # a window of the typical region keeps its score
    assert np.median(np.abs(adj[~rare] - raw[~rare])) < 0.15
    # where every region spreads alike, one spread describes them and none is applied
    same = [_spread_episode(rng, wide=1.0) for _ in range(80)]
    assert not RegionBaseline().fit([f for _, f, _, _ in same], [s for _, _, s, _ in same]).spread_


def test_the_spread_round_trips_and_older_baselines_apply_none():
    rng = np.random.default_rng(12)
    cal = [_spread_episode(rng) for _ in range(40)]
    base = RegionBaseline().fit([f for _, f, _, _ in cal], [s for _, _, s, _ in cal])
    _, f, s, _ = _spread_episode(rng)
    back = RegionBaseline.from_dict(base.to_dict())
    np.testing.assert_array_equal(back.adjust(s, f), base.adjust(s, f))
    old = base.to_dict()
    del old["spread"]
    plain = RegionBaseline.from_dict(old)
    assert not plain.spread_
    expected = np.log(s) - plain.weight_ * (plain.expected(f) - plain.centre_)
    np.testing.assert_allclose(np.log(plain.adjust(s, f)), expected, atol=1e-9)
    assert base.summary()["spread"] is True
