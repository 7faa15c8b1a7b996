"""Inference masks: candidates and the N**β-adjusted selection."""

from __future__ import annotations

import numpy as np
import pytest

from oodd_logs.detect.masks import candidate_masks, mask_from_string, mask_to_string, select_masks
from oodd_logs.errors import ConfigError


def test_candidates_keep_context_visible_and_exact_counts():
    rng = np.random.default_rng(0)
    cand = candidate_masks(5, 27, 2, 5, 6, rng)
    assert cand.dtype == bool and cand.shape == (4 * 6, 32)
    assert not cand[:, :5].any()
    visible = (~cand[:, 5:]).sum(axis=1)
    assert visible.tolist() == [n for n in range(2, 6) for _ in range(6)]
    assert len({row.tobytes() for row in cand}) == len(cand)  # distinct


def test_candidates_capped_by_number_of_placements():
    # R = 4, N = 3: only comb(4, 3) = 4 distinct masks exist; all of them, each once.
    cand = candidate_masks(2, 4, 3, 3, 10, np.random.default_rng(1))
    assert len(cand) == 4
    assert len({row.tobytes() for row in cand}) == 4


def test_candidates_large_space_uses_sampling():
    cand = candidate_masks(5, 60, 10, 10, 50, np.random.default_rng(2))  # comb(60, 10) is huge
    assert len({row.tobytes() for row in cand}) == 50
    assert ((~cand[:, 5:]).sum(axis=1) == 10).all()


def test_same_seed_same_masks_different_seed_different():
    a = candidate_masks(5, 8, 3, 6, 6, np.random.default_rng(42))
    b = candidate_masks(5, 8, 3, 6, 6, np.random.default_rng(42))
    c = candidate_masks(5, 8, 3, 6, 6, np.random.default_rng(43))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_bad_ranges():
    rng = np.random.default_rng(0)
    with pytest.raises(ConfigError):
        candidate_masks(5, 8, 4, 3, 6, rng)
    with pytest.raises(ConfigError, match="below the reconstruction window"):
        candidate_masks(5, 8, 3, 8, 6, rng)


def synthetic_errors_fn(context_len, rng_seed=0, s=40):
    """Errors fall with more visible steps, as a real model's would: ε ≈ 1 / (1 + N)."""
    rng = np.random.default_rng(rng_seed)

    def errors_fn(masks):
        n_vis = (~masks[:, context_len:]).sum(axis=1)  # (K,)
        base = 1.0 / (1.0 + n_vis)
        return base[None, :] * (1.0 + 0.01 * rng.standard_normal((s, len(masks))))  # (S, K)

    return errors_fn


def test_selection_prefers_fewer_visible_as_beta_grows():
    cand = candidate_masks(5, 27, 2, 5, 6, np.random.default_rng(0))
    means = []
    for beta in (0.0, 0.5, 1.0, 2.0, 4.0):
        sel = select_masks(cand, synthetic_errors_fn(5), num_masks=6, pwr=beta, context_len=5)
        means.append(sel.visible_counts.mean())
        np.testing.assert_allclose(sel.eps_adj, sel.visible_counts**beta * sel.eps)
        assert np.all(np.diff(sel.eps_adj) >= 0)
    assert means[0] == 5.0  # no adjustment: the most visible steps reconstruct best
    assert means[-1] == 2.0  # strong adjustment: the fewest visible steps win
    assert all(a >= b for a, b in zip(means, means[1:], strict=False))


def test_selection_result_is_consistent():
    cand = candidate_masks(3, 10, 1, 4, 5, np.random.default_rng(9))
    sel = select_masks(cand, synthetic_errors_fn(3, s=25), num_masks=4, pwr=0.27, context_len=3)
    assert sel.masks.shape == (4, 13) and sel.errors.shape == (25, 4)
    np.testing.assert_array_equal(sel.masks, cand[sel.index])
    np.testing.assert_allclose(sel.eps, sel.errors.mean(axis=0))
    np.testing.assert_allclose(sel.eps, sel.candidate_eps[sel.index])
    assert sel.candidate_eps_adj[sel.index].max() <= np.delete(sel.candidate_eps_adj, sel.index).min()
    for text in sel.strings():
        assert text.startswith("ccc") and len(text) == 13


def test_selection_checks():
    cand = candidate_masks(2, 6, 0, 2, 3, np.random.default_rng(0))
    with pytest.raises(ConfigError, match="at least one visible"):
        select_masks(cand, synthetic_errors_fn(2), num_masks=2, pwr=0.5, context_len=2)
    with pytest.raises(ConfigError, match="exceeds"):
        select_masks(cand, synthetic_errors_fn(2), num_masks=100, pwr=0.0, context_len=2)


def test_mask_strings_round_trip():
    mask = np.array([0, 0, 0, 1, 0, 1, 1], dtype=bool)
    text = mask_to_string(mask, 3)
    assert text == "ccc#.##"
    back, c = mask_from_string(text)
    assert c == 3
    np.testing.assert_array_equal(back, mask)


def test_visible_counts_draw_exactly_those_and_each_keeps_its_share():
    rng = np.random.default_rng(0)
    cand = candidate_masks(2, 10, 0, 0, 4, rng, counts=(8, 1, 5))
    visible = (~cand[:, 2:]).sum(axis=1)
    assert sorted(set(visible.tolist())) == [1, 5, 8] and len(cand) == 12
    # errors that favour many visible steps: the plain rule keeps only N=8, per count keeps 3/2/2
    def errors(m):
        return np.tile(1.0 / (~m[:, 2:]).sum(axis=1), (5, 1)) + np.arange(len(m)) * 1e-3
    plain = select_masks(cand, errors, 7, 0.0, 2)
    assert set(plain.visible_counts.tolist()) == {8, 5}
    split = select_masks(cand, errors, 7, 0.0, 2, per_count=True)
    assert sorted(split.visible_counts.tolist()) == [1, 1, 1, 5, 5, 8, 8]
    assert np.all(np.diff(split.eps_adj) >= 0)  # still ordered by adjusted error
    with pytest.raises(ConfigError, match="only 1 candidates"):
        select_masks(cand[:9], errors, 8, 0.0, 2, per_count=True)  # N=8 has 1 candidate left, wants 2
    with pytest.raises(ConfigError, match="must be below"):
        candidate_masks(2, 10, 0, 0, 4, rng, counts=(3, 10))
